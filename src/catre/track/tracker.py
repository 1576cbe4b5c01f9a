"""Category-level 9-DoF tracking with CATRE: the previous frame's estimate is the next frame's init.

:class:`Tracker` keeps one state per object key (any hashable: a NOCS instance id, a track id)
and updates all objects of a frame in one batch with :meth:`catre.Refiner.refine_frame`. An
object is (re-)initialised from a caller-supplied pose (``inits`` / ``initializer``) when

- it has no state yet,
- its last update was not the previous frame (frames skipped, or the sequence restarted), or
- it was lost in its last update: its observation failed (mask empty, fewer than ``min_points``
  observed points) or its pose diverged (the refinement moved it further than ``max_step`` metres
  in one frame, changed its size by more than the factor ``max_size_change`` or gave a
  non-positive size).

Before a tracked object is refined, its previous estimate is moved by the camera's motion between
the two frames (``motion="camera"``, :mod:`catre.track.motion`: the previous depth image
registered onto the current one), unless its own depth shows that it did not move with the scene.

The tracking protocol of CAPTRA / CATRE starts every track from the ground truth perturbed with
CAPTRA's jitter (:data:`CAPTRA_JITTER`, :func:`jitter_pose`). CAPTRA's values, from its tracking
config (``configs/all_config/config_track.yml``, ``pose_perturb: {type: normal, r: 5.0, t: 0.03,
s: 0.02}``) and its ``jitter_obj_pose``: rotation by an angle ~ N(0, 5°) about a uniformly random
axis; translation by a shift of norm ~ N(0, 3 cm) along a uniformly random direction; the NOCS
scale (box diagonal, metres) plus N(0, 2 cm), applied here to the three sides proportionally.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ..checks import check_pose
from ..data.camera import Intrinsics
from ..data.depth import as_mask, backproject_metres, depth_metres, intrinsics_params
from ..geometry.registration import voxel_downsample
from ..geometry.rotations import perturb_rotation
from ..refiner import Refiner
from .motion import OBJECT_VOXEL, CameraMotion, object_follows

__all__ = [
    "CAPTRA_JITTER",
    "Jitter",
    "TrackState",
    "TrackUpdate",
    "Tracker",
    "jitter_pose",
]

PoseTuple = tuple[np.ndarray, np.ndarray, np.ndarray]
Status = Literal["tracked", "initialized", "lost", "no_init"]
Motion = Literal["camera", "none"]
MOTIONS: tuple[str, ...] = ("camera", "none")


@dataclass(frozen=True)
class Jitter:
    """Init noise of a track (CAPTRA's ``pose_perturb``, type ``normal``).

    Attributes:
        rot_deg: std of the rotation angle (degrees) about a uniformly random axis.
        trans_m: std of the translation shift's norm (metres), uniformly random direction.
        scale_m: std of the additive change of the box diagonal (metres); all sides scale with it.
    """

    rot_deg: float = 5.0
    trans_m: float = 0.03
    scale_m: float = 0.02


#: CAPTRA's tracking jitter (5°, 3 cm, 2 cm), used for the first frame in CAPTRA and CATRE.
CAPTRA_JITTER = Jitter()
#: Sizes never shrink below this fraction of the truth (CAPTRA does not clip; a negative box
#: diagonal would be no box).
MIN_SCALE_FACTOR = 0.2


def jitter_pose(
    R: np.ndarray,
    t: np.ndarray,
    s: np.ndarray,
    jitter: Jitter = CAPTRA_JITTER,
    rng: np.random.Generator | int | None = None,
) -> PoseTuple:
    """A perturbed copy of one pose: ``R (3, 3)``, ``t (3,)`` m, ``s (3,)`` m -> the same shapes.

    See the module doc for the distribution (CAPTRA's jitter by default).
    """
    g = np.random.default_rng(rng)
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)
    R1 = perturb_rotation(R, np.deg2rad(jitter.rot_deg), g)
    direction = g.normal(size=3)
    direction /= max(float(np.linalg.norm(direction)), 1e-12)
    t1 = t + g.normal() * jitter.trans_m * direction
    diag = float(np.linalg.norm(s))
    factor = max((diag + g.normal() * jitter.scale_m) / diag, MIN_SCALE_FACTOR)
    return R1, t1, s * factor


@dataclass
class TrackState:
    """What the tracker knows about one object: its category, its latest pose (``R (3, 3)``,
    ``t (3,)``, ``s (3,)``), the frame of that pose, whether it was lost there and its depth
    points in that frame (``(N, 3)``, voxel-down-sampled; for :func:`catre.track.motion.object_follows`)."""

    category: str
    R: np.ndarray
    t: np.ndarray
    s: np.ndarray
    frame: int
    lost: bool = False
    n_updates: int = 0
    n_inits: int = 0
    points: np.ndarray | None = None


@dataclass
class TrackUpdate:
    """The result of one object in one frame.

    Attributes:
        status: ``"initialized"`` (refined from a supplied init), ``"tracked"`` (refined from the
            previous frame's estimate), ``"lost"`` (observation failed or the pose diverged: the
            pose is the init of this frame, not refined; the next frame re-initialises) or
            ``"no_init"`` (needed an init and none was supplied, or the one supplied is no pose
            (NaN, a reflection...; the message names its key): no pose at all).
        R, t, s: (3, 3), (3,), (3,) the estimate (None for ``no_init``).
        init: the init this frame started from (None for ``no_init``).
        history: per-iteration ``(R, t, s)`` (empty unless refined).
        message: why the object was lost / re-initialised, else None.
        reinit: this frame started from a supplied init.
        predicted: the init is the previous estimate moved by the camera's motion.
    """

    status: Status
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    s: np.ndarray | None = None
    init: PoseTuple | None = None
    history: list[PoseTuple] = field(default_factory=list)
    message: str | None = None
    reinit: bool = False
    predicted: bool = False

    @property
    def ok(self) -> bool:
        """Refined successfully in this frame."""
        return self.status in ("tracked", "initialized")


class Tracker:
    """Track several objects at once through a sequence of RGB-D frames.

    >>> tracker = Tracker(Refiner.from_pretrained(options="track"))                    # doctest: +SKIP
    >>> out = tracker.step(0, depth, K, {1: mask1, 2: mask2}, {1: "mug", 2: "bowl"},
    ...                    inits={1: (R1, t1, s1), 2: (R2, t2, s2)})                   # doctest: +SKIP
    >>> out = tracker.step(1, depth1, K, {1: mask1b, 2: mask2b})                       # doctest: +SKIP

    Args:
        refiner: the :class:`~catre.Refiner`; its options decide how a frame is refined (the
            ``track`` preset: a tracked object's previous estimate competes in the fit gate, so its
            pose changes only when a refinement explains the frame better).
        iters: refinement iterations per frame (default: the model's).
        min_points: fewer observed points than this and the object is lost.
        max_step: a refinement that moves an object further than this (metres) in one frame has
            diverged (objects and cameras move far less between consecutive frames).
        max_size_change: a refinement that changes a box side by more than this factor (either
            way) has diverged.
        initializer: called as ``initializer(key)`` for objects that need an init and have none
            in ``inits``; returns ``(R, t, s)`` or None.
        motion: ``"camera"`` moves each tracked object's previous estimate by the camera's motion
            since the previous frame before refining it (:mod:`catre.track.motion`); ``"none"``
            refines the previous estimate as it is (CATRE's tracking protocol).
    """

    def __init__(
        self,
        refiner: Refiner,
        iters: int | None = None,
        min_points: int = 32,
        max_step: float = 0.1,
        max_size_change: float = 1.5,
        initializer: Callable[[Hashable], PoseTuple | None] | None = None,
        motion: Motion = "camera",
    ) -> None:
        if min_points < 1:
            raise ValueError(f"min_points must be >= 1, got {min_points}")
        if not max_step > 0:
            raise ValueError(f"max_step must be positive, got {max_step}")
        if not max_size_change > 1:
            raise ValueError(f"max_size_change must be > 1, got {max_size_change}")
        if motion not in MOTIONS:
            raise ValueError(f"motion must be one of {MOTIONS}, got {motion!r}")
        self.refiner = refiner
        self.iters = iters
        self.min_points = int(min_points)
        self.max_step = float(max_step)
        self.max_size_change = float(max_size_change)
        self.initializer = initializer
        self.motion = motion
        self.camera = CameraMotion() if motion == "camera" else None
        self.states: dict[Hashable, TrackState] = {}

    def reset(self, key: Hashable | None = None) -> None:
        """Forget one object (or all with ``key=None``, and the previous frame's depth); it is
        re-initialised when seen again."""
        if key is None:
            self.states.clear()
            if self.camera is not None:
                self.camera.reset()
        else:
            self.states.pop(key, None)

    def needs_init(self, key: Hashable, frame: int) -> str | None:
        """Why ``key`` must be (re-)initialised at ``frame``, or None when it can be tracked."""
        st = self.states.get(key)
        if st is None:
            return "new object"
        if st.lost:
            return f"lost at frame {st.frame}"
        if st.frame != frame - 1:
            return f"frames not consecutive (last update at frame {st.frame})"
        return None

    def step(
        self,
        frame: int,
        depth: np.ndarray,
        K: np.ndarray | Intrinsics,
        masks: Mapping[Hashable, np.ndarray],
        categories: Mapping[Hashable, str] | None = None,
        inits: Mapping[Hashable, PoseTuple] | None = None,
        depth_scale: float = 1000.0,
    ) -> dict[Hashable, TrackUpdate]:
        """Update every object observed in ``frame`` (all in one batch).

        Args:
            frame: frame index (consecutive frames differ by 1).
            depth: (H, W) depth (uint16 in ``depth_scale`` units per metre, or float metres).
            K: (3, 3) camera matrix or :class:`~catre.data.camera.Intrinsics`.
            masks: ``{key: (H, W) bool}`` the objects seen in this frame.
            categories: ``{key: category}``; needed for objects without a state.
            inits: ``{key: (R (3, 3), t (3,), s (3,))}`` poses for objects that need an init (an
                object with a valid state ignores its entry). Otherwise ``initializer`` is asked.

        Returns:
            ``{key: TrackUpdate}`` for every key of ``masks``.
        """
        if isinstance(frame, bool) or not isinstance(frame, (int, np.integer)):
            raise ValueError(f"frame must be a whole-number frame index, got {frame!r}")
        frame = int(frame)
        out: dict[Hashable, TrackUpdate] = {}
        keys: list[Hashable] = []
        cats: list[str] = []
        poses: list[PoseTuple] = []
        why: list[str | None] = []
        moved: list[bool] = []
        seen: dict[Hashable, np.ndarray] = {}
        motion = None
        if self.camera is not None:
            z = depth_metres(depth, depth_scale)
            intr = intrinsics_params(K, z.shape)
            # every object's depth now, for the motion check of this frame and the next (every
            # pixel: with every 2nd, 9 % fewer static objects passed the check on seq_val)
            seen = {k: backproject_metres(z, intr, as_mask(masks[k], z.shape))[0] for k in masks}
            motion = self.camera.update(frame, z, K)
        for key in masks:
            reason = self.needs_init(key, frame)
            follows = False
            if reason is None:
                st = self.states[key]
                pose: PoseTuple | None = (st.R, st.t, st.s)
                cat = st.category
                if motion is not None and motion.ok and st.points is not None:
                    follows = object_follows(st.points, seen[key], motion.T)
                if follows:
                    Rm, tm = motion.T[:3, :3], motion.T[:3, 3]  # type: ignore[union-attr]
                    pose = (Rm @ st.R, Rm @ st.t + tm, st.s)
            else:
                pose = inits.get(key) if inits is not None else None
                if pose is None and self.initializer is not None:
                    pose = self.initializer(key)
                cat = (categories or {}).get(key) or (
                    self.states[key].category if key in self.states else None
                )
                if pose is None or cat is None:
                    missing = "init pose" if pose is None else "category"
                    out[key] = TrackUpdate("no_init", message=f"{reason}; no {missing} supplied")
                    self.states.pop(key, None)
                    continue
                try:  # one bad init is that object's failure, not the frame's
                    check_pose(*pose)
                except (TypeError, ValueError) as exc:
                    msg = f"{reason}; inits[{key!r}] is no usable pose: {exc}"
                    out[key] = TrackUpdate("no_init", message=msg)
                    self.states.pop(key, None)
                    continue
            keys.append(key)
            cats.append(cat)
            poses.append(tuple(np.asarray(v, dtype=np.float64) for v in pose))  # type: ignore[arg-type]
            why.append(reason)
            moved.append(follows)
        if not keys:
            return out

        R0 = np.stack([p[0] for p in poses])
        t0 = np.stack([p[1] for p in poses])
        s0 = np.stack([p[2] for p in poses])
        m = np.stack([np.asarray(masks[k], dtype=bool) for k in keys])
        res = self.refiner.refine_frame(
            depth,
            K,
            m,
            cats,
            R0,
            t0,
            s0,
            self.iters,
            depth_scale=depth_scale,
            min_points=self.min_points,
            # a tracked object's previous estimate may compete in the fit gate (the refiner's
            # options decide: the track preset); a (re-)initialised one is refined as a single shot
            gate_init=[w is None for w in why],
        )
        for i, key in enumerate(keys):
            init = (R0[i], t0[i], s0[i])
            R, t, s = (np.asarray(x[i], dtype=np.float64) for x in (res.R, res.t, res.s))
            message = res.errors[i]
            if res.ok[i]:
                step = float(np.linalg.norm(t - t0[i]))
                ratio = s / s0[i]
                if step > self.max_step:
                    message = f"pose diverged: moved {step:.3f} m in one frame (> {self.max_step} m)"
                elif np.any(ratio > self.max_size_change) or np.any(ratio < 1 / self.max_size_change):
                    message = f"pose diverged: size changed by x{np.round(ratio, 2).tolist()}"
            lost = message is not None
            if lost:
                R, t, s = init  # not refined: the init of this frame, flagged
                status: Status = "lost"
            else:
                status = "initialized" if why[i] is not None else "tracked"
            st = self.states.get(key)
            n_up, n_init = (st.n_updates, st.n_inits) if st is not None else (0, 0)
            pts = voxel_downsample(seen[key], OBJECT_VOXEL) if key in seen else None
            self.states[key] = TrackState(
                cats[i], R, t, s, frame, lost, n_up + 1, n_init + (why[i] is not None), pts
            )
            hist = [] if lost else [(h[0][i], h[1][i], h[2][i]) for h in res.history]
            note = message if lost else why[i]
            out[key] = TrackUpdate(status, R, t, s, init, hist, note, why[i] is not None, moved[i])
        return out

    def poses(self) -> dict[Hashable, PoseTuple]:
        """The latest ``(R, t, s)`` of every object with a state."""
        return {k: (st.R, st.t, st.s) for k, st in self.states.items()}
