"""``catre.Refiner``: the public, numpy-in numpy-out refinement API."""

from __future__ import annotations

import abc
import copy
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch

from .checks import MAX_DISTANCE, as_finite_array, check_count, check_device, check_model_points, check_pose
from .data.camera import Intrinsics
from .data.observation import FailReason, fit_support_plane, observe_frame, sample_points
from .data.priors import bundled_prior, instance_prior, resolve_prior
from .geometry.boxes import model_box
from .geometry.fit import fit_score
from .geometry.rotations import mean_rotation
from .geometry.symmetry import CATEGORIES
from .model.catre import CATRE, Pose, auto_chunk, bf16_copy
from .model.checkpoint import load_checkpoint, load_official
from .model.config import CatreConfig, get_config

Precision = Literal["fp32", "bf16"]
ArrayLike = np.ndarray | torch.Tensor | Sequence[Any]

#: Fewer observed points than this carry no usable shape evidence.
MIN_POINTS = 8

#: Observed points per object that :meth:`FrameRefiner.refine_frame` keeps for the extra draws of
#: :attr:`Refiner.draws` (the whole ball cloud of a typical object at 640x480).
POOL_POINTS = 2048


@dataclass
class RefineResult:
    """Refined poses, numpy, with the batch shape of the input.

    ``R: (B, 3, 3)``, ``t: (B, 3)``, ``s: (B, 3)`` (or without ``B`` for one object),
    ``history``: one ``(R, t, s)`` per iteration, the last equal to ``(R, t, s)``, and ``fit``:
    ``(B,)`` (or a float) the share of observed points near the refined, posed prior
    (:func:`catre.geometry.fit.fit_score`): high when the refinement explains the observation.
    """

    R: np.ndarray
    t: np.ndarray
    s: np.ndarray
    history: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)
    fit: np.ndarray | float = float("nan")

    def __len__(self) -> int:
        return 1 if self.R.ndim == 2 else len(self.R)


@dataclass
class FrameRefineResult:
    """Refined poses of the B objects of one frame (:meth:`Refiner.refine_frame`).

    Objects whose observation failed, or whose refinement diverged (a non-positive or non-finite
    size), are not refined: their ``R, t, s`` (and every ``history`` entry) are the initial pose
    unchanged, ``ok`` is False and ``errors`` says why. Callers decide what to do with them;
    nothing is guessed.

    Attributes:
        R: (B, 3, 3), t: (B, 3), s: (B, 3) refined (or, where ``ok`` is False, initial) poses.
        history: one ``(R (B, 3, 3), t (B, 3), s (B, 3))`` per iteration, the last equal to
            ``(R, t, s)``.
        ok: (B,) bool, True where the object was refined.
        errors: B entries, None for refined objects, else the reason (empty mask, too few points).
        n_valid: (B,) observed points available to each object before resampling (0 when failed).
        init: ``(R, t, s)`` the initial poses, ``(B, 3, 3), (B, 3), (B, 3)``.
        points: (B, N_o, 3) the sampled observed clouds (zeros where the observation failed).
        reasons: B entries, None for refined objects, else the :class:`FailReason` code.
        fit: (B,) the fit score of each refined pose (:attr:`RefineResult.fit`), NaN where
            ``ok`` is False.
    """

    R: np.ndarray
    t: np.ndarray
    s: np.ndarray
    history: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    ok: np.ndarray
    errors: list[str | None]
    n_valid: np.ndarray
    init: tuple[np.ndarray, np.ndarray, np.ndarray]
    points: np.ndarray
    reasons: list[FailReason | None] = field(default_factory=list)
    fit: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __len__(self) -> int:
        return len(self.R)

    @property
    def n_failed(self) -> int:
        """Objects that were not refined."""
        return int((~self.ok).sum())


def prepare_points(points: Any, B: int, single: bool, n_obs: int, seed: int) -> np.ndarray:
    """Points as ``(B, n_obs, 3)``: used as given when N == n_obs, else resampled (each cloud
    with a fresh generator of ``seed``)."""
    clouds = _as_clouds(points, B, single)
    out = np.empty((B, n_obs, 3), dtype=np.float32)
    for i, c in enumerate(clouds):
        # each cloud from its own generator: a pose must not depend on its batch-mates
        out[i] = c if len(c) == n_obs else sample_points(c, n_obs, np.random.default_rng(seed))
    return out


def check_rot_iters(rot_iters: Mapping[str, int] | None, instance: bool = False) -> dict[str, int] | None:
    """:attr:`Refiner.rot_iters` checked: known category names, whole numbers >= 0, and none at
    the instance level (no categories there); returned as a dict (None stays None)."""
    if rot_iters is None:
        return None
    if not isinstance(rot_iters, Mapping):
        raise ValueError(f"rot_iters must map category names to iteration counts, got {rot_iters!r}")
    unknown = sorted(str(c) for c in rot_iters if c not in CATEGORIES)
    if unknown:
        raise ValueError(f"rot_iters: unknown categor{'y' if len(unknown) == 1 else 'ies'} {unknown} "
                         f"(known: {list(CATEGORIES)})")  # fmt: skip
    out = {str(c): check_count(k, f"rot_iters[{c!r}]", minimum=0) for c, k in rot_iters.items()}
    if out and instance:
        raise ValueError("rot_iters: an instance-level refiner has no categories to hold")
    return out


def _as_clouds(points: Any, B: int, single: bool) -> list[np.ndarray]:
    """The given points as B checked ``(N_i, 3)`` clouds (finite, enough points, metres)."""
    if isinstance(points, (list, tuple)) and len(points) and not np.isscalar(points[0]):
        clouds = [as_finite_array(p, f"points[{i}]") for i, p in enumerate(points)]
        if single and len(clouds) != 1:
            clouds = [np.asarray(np.stack(clouds))]  # a nested list that is one (N, 3) cloud
    else:
        arr = as_finite_array(points, "points")
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3:
            raise ValueError(f"points must have shape (N, 3) or (B, N, 3), got {arr.shape}")
        clouds = list(arr)
    if len(clouds) != B:
        raise ValueError(f"points holds {len(clouds)} cloud(s) but R holds {B} pose(s)")
    for i, c in enumerate(clouds):
        if c.ndim != 2 or c.shape[-1] != 3:
            raise ValueError(f"points[{i}] must have shape (N, 3), got {c.shape}")
        if len(c) < MIN_POINTS:
            raise ValueError(f"points[{i}] has {len(c)} point(s); at least {MIN_POINTS} are needed")
        if np.abs(c).max() > MAX_DISTANCE:
            raise ValueError(
                f"points[{i}] reach {np.abs(c).max():.4g} m from the camera (more than {MAX_DISTANCE:g} m): "
                "give them in metres"
            )
        if np.ptp(c, axis=0).max() < 1e-4:
            raise ValueError(f"points[{i}] is degenerate: all its points lie within 0.1 mm of each other")
    return clouds


class FrameRefiner(abc.ABC):
    """A pose refiner behind the one interface the pipelines call: CATRE (:class:`Refiner`) and
    the baselines (:mod:`catre.baselines`: ICP, no refinement).

    A subclass implements :meth:`refine` on sampled clouds; :meth:`refine_frame` (observations from
    depth + masks, failed objects kept at their init and reported) is shared, so every method sees
    the same observed points for the same seed.

    Attributes:
        name: the method's name in reports (``"catre"``, ``"icp-point"``, ...).
        n_obs: observed points per object (N_o).
        n_prior: prior points per object, or None to use the prior as given (bundled: 1024).
        iters: default iterations.
        seed: seed of the point sampling.
    """

    name: str = "refiner"
    #: instance level: the prior is each object's own model (metres, any origin), no size input
    instance: bool = False
    #: observation switches (the robustness ablations); :meth:`refine_frame` can override them
    recrop: bool = False
    remove_plane: bool = False
    #: CATRE's fit gate (:attr:`Refiner.fit_gate`, :attr:`Refiner.gate_init`); the baselines have
    #: no iterations to gate
    fit_gate: bool = False
    gate_init: bool = False
    #: CATRE's point draws per iteration (:attr:`Refiner.draws`); 1 for the baselines
    draws: int = 1
    #: CATRE's per-category rotation iterations (:attr:`Refiner.rot_iters`); none for the baselines
    rot_iters: Mapping[str, int] | None = None
    #: category -> prior points (box side 1) used instead of the bundled priors when
    #: :meth:`refine_frame` gets category names (e.g. :func:`catre.data.priors.load_mean_shapes`
    #: of SPD's mean shapes); None: the bundled ones
    priors: Mapping[str, np.ndarray] | None = None
    n_obs: int
    n_prior: int | None
    iters: int
    seed: int

    @abc.abstractmethod
    def refine(
        self,
        points: ArrayLike,
        prior: ArrayLike | str | Sequence[str],
        R: ArrayLike,
        t: ArrayLike,
        s: ArrayLike | None = None,
        iters: int | None = None,
    ) -> RefineResult:
        """Refine one object ``(N, 3)`` or a batch ``(B, N, 3)`` (see :meth:`Refiner.refine`)."""

    def _refine_call(self, points: np.ndarray, prior: np.ndarray, R: np.ndarray, t: np.ndarray,
                     s: np.ndarray | None, iters: int, gate_init: np.ndarray,
                     pool: Sequence[np.ndarray] | None = None,
                     rot_until: np.ndarray | None = None) -> RefineResult:  # fmt: skip
        """:meth:`refine` with a per-object ``gate_init (B,)`` for this call only (no attribute is
        changed, so one refiner can serve several threads), ``pool``, each object's observed
        cloud for the extra draws of :attr:`Refiner.draws`, and ``rot_until (B,)``, the
        iterations whose rotation each object takes (:attr:`Refiner.rot_iters`; None: all).
        Methods without them ignore all three."""
        return self.refine(points, prior, R, t, s, iters=iters)

    def _rot_until(self, categories: Sequence[str], iters: int) -> np.ndarray | None:
        """``(B,)`` int: how many of the ``iters`` iterations update each object's rotation
        (:attr:`Refiner.rot_iters` of its category; ``iters`` for the others), or None when every
        object's rotation takes every iteration."""
        if not self.rot_iters:
            return None
        until = np.array([min(self.rot_iters.get(c, iters), iters) for c in categories], np.int64)
        return until if np.any(until < iters) else None

    def check_level(self, prior: Any, s: Any) -> None:
        """Refuse a prior or size that does not fit the refiner's level (category / instance)."""
        names = isinstance(prior, str) or (
            isinstance(prior, (list, tuple)) and len(prior) > 0 and all(isinstance(p, str) for p in prior)
        )
        if self.instance:
            if s is not None:
                raise ValueError(
                    f"s: {self.name} is an instance-level refiner, which has no size input; omit s "
                    "(the result's s is the box of the given model points)"
                )
            if names or prior is None:
                raise ValueError(
                    f"prior: {self.name} is an instance-level refiner; give the object's model points "
                    "(M, 3) or (B, M, 3) in metres, not a category prior"
                )
        elif s is None:
            raise ValueError(f"s: {self.name} is a category-level refiner and needs the initial box size")

    def _instance_inputs(
        self, points: ArrayLike, model_points: ArrayLike, R: ArrayLike, t: ArrayLike
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
        """Instance level, checked: ``(obs (B, N_o, 3), models (B, M, 3), centre (B, 3), size (B, 3),
        R (B, 3, 3), t_box (B, 3), single)``; ``t_box = t + R centre`` poses the model's box centre
        (a result goes back to the model origin with ``t - R centre``)."""
        single = np.ndim(R) == 2
        models = check_model_points(model_points, 1 if single else np.shape(R)[0])
        centre, size = model_box(models)
        R0, t0, _, _ = check_pose(R, t, size[0] if single else size)
        if len(models) != len(R0):
            raise ValueError(f"prior holds {len(models)} model(s) but R holds {len(R0)} pose(s)")
        obs = prepare_points(points, len(R0), single, self.n_obs, self.seed)
        return obs, models, centre, size, R0, t0 + np.einsum("bij,bj->bi", R0, centre), single

    def resolve_iters(self, iters: int | float | None) -> int:
        """``iters`` checked (a whole number >= 1), or the refiner's default when None."""
        if iters is None:
            return self.iters
        if isinstance(iters, bool) or int(iters) != iters:
            raise ValueError(f"iters must be a whole number, got {iters!r}")
        if int(iters) < 1:
            raise ValueError(f"iters must be >= 1, got {iters}")
        return int(iters)

    def refine_frame(
        self,
        depth: np.ndarray,
        K: np.ndarray | Intrinsics,
        masks: np.ndarray,
        categories: Sequence[str],
        R: ArrayLike,
        t: ArrayLike,
        s: ArrayLike | None,
        iters: int | None = None,
        depth_scale: float = 1000.0,
        instance_ids: Sequence[int] | np.ndarray | None = None,
        prior: ArrayLike | None = None,
        min_points: int = MIN_POINTS,
        ball: bool = True,
        object_seeds: Sequence[Any] | None = None,
        recrop: bool | None = None,
        remove_plane: bool | None = None,
        gate_init: bool | Sequence[bool] | np.ndarray | None = None,
    ) -> FrameRefineResult:
        """Refine every object of one RGB-D frame in one batch (observations built here).

        Each object's cloud is back-projected inside its mask and ball-sampled around its initial
        translation (:func:`catre.data.observation.observe_frame`, DESIGN.md §2), then all objects whose
        observation succeeded are refined together.

        Args:
            depth: (H, W) uint16 depth (``depth_scale`` units per metre, NOCS mm) or float metres.
            K: (3, 3) camera matrix or :class:`~catre.data.camera.Intrinsics`.
            masks: (B, H, W) bool masks, or an (H, W) integer instance image with ``instance_ids``.
            categories: B category names (the bundled priors), unless ``prior`` is given.
            R: (B, 3, 3) initial rotations; ``t``: (B, 3) translations (m); ``s``: (B, 3) sizes (m),
                None for an instance-level refiner (the box of each model, which ``prior`` gives).
            iters: iterations (default: the model's).
            instance_ids: (B,) value of each object in an (H, W) instance image.
            prior: optional ``(M, 3)`` / ``(B, M, 3)`` prior points instead of the bundled ones;
                for an instance-level refiner, required: each object's model points in metres in
                the frame that ``R, t`` place (the ball is centred on the model's box).
            min_points: objects with fewer observed points than this are not refined (failed).
            ball: ball sampling on (off only for the ablation).
            object_seeds: B seed entropies, one per object (e.g.
                :func:`catre.data.inits.object_seed`); default: the refiner's ``seed`` for each.
                Every object draws its points from its own generator, so its pose does not depend
                on the other objects of the batch or on its position in it.
            recrop: re-apply the ball filter around each iteration's estimate (one observation
                per iteration) instead of only around the init; default :attr:`recrop`.
            remove_plane: drop the mask points on (or behind) the frame's support plane
                (:func:`catre.data.observation.fit_support_plane`); default :attr:`remove_plane`.
            gate_init: the init competes in the fit gate (:attr:`Refiner.gate_init`; the
                tracker's previous estimate), for all objects or per object ``(B,)`` bool;
                default :attr:`gate_init`. Not applied with ``recrop``.

        Raises:
            ValueError: frame-level problems (shapes, depth, K, non-rotations); a failing *object*
                does not raise, it is reported in ``ok`` / ``errors``.
        """
        iters = self.resolve_iters(iters)
        cats = list(categories)
        B = len(cats)
        if B == 0:  # a frame without objects: nothing to observe, nothing to refine
            e3, e33 = np.zeros((0, 3), np.float32), np.zeros((0, 3, 3), np.float32)
            hist = [(e33, e3, e3) for _ in range(iters)]
            return FrameRefineResult(
                e33,
                e3,
                e3,
                hist,
                np.zeros(0, bool),
                [],
                np.zeros(0, np.int64),
                (e33, e3, e3),
                np.zeros((0, self.n_obs, 3), np.float32),
            )
        self.check_level(prior if self.instance else cats, s)
        if self.instance:
            models = check_model_points(prior, np.shape(R)[0] if np.ndim(R) == 3 else 1)
            centre, size = model_box(models)
            s = size
        R0, t0, s0, single = check_pose(R, t, s)
        if single or len(R0) != B:
            raise ValueError(f"R, t, s must hold one pose per category ({B}), got {len(R0)}")
        if self.instance and len(models) != B:
            raise ValueError(f"prior holds {len(models)} model(s) for {B} objects")
        if object_seeds is not None and len(object_seeds) != B:
            raise ValueError(f"object_seeds holds {len(object_seeds)} seeds for {B} objects")
        m_shape = np.shape(masks)
        if instance_ids is not None and np.shape(instance_ids) != (B,):
            got = np.shape(instance_ids)
            raise ValueError(f"instance_ids must hold one id per object ({B}), got shape {got}")
        if len(m_shape) == 3 and m_shape[0] != B:
            raise ValueError(f"masks holds {m_shape[0]} masks for {B} objects")
        check_count(min_points, "min_points")
        seeds = list(object_seeds) if object_seeds is not None else [self.seed] * B
        recrop = self.recrop if recrop is None else bool(recrop)
        remove_plane = self.remove_plane if remove_plane is None else bool(remove_plane)
        plane = None
        if remove_plane:  # fitted on the pixels outside every mask: an object's face is no table
            m_all = np.asarray(masks)
            inside = m_all.any(axis=0) if m_all.ndim == 3 else np.isin(m_all, np.asarray(instance_ids))
            plane = fit_support_plane(depth, K, depth_scale, rng=self.seed, exclude=inside)

        def observe(sel: np.ndarray, R_c: np.ndarray, t_c: np.ndarray, s_c: np.ndarray,
                    n_points: int = self.n_obs) -> Any:  # fmt: skip
            m = np.asarray(masks)
            if self.instance:  # the ball is centred on the model's box, wherever its origin is
                t_c = t_c + np.einsum("bij,bj->bi", R_c, centre[sel])
            return observe_frame(
                depth,
                K,
                m[sel] if m.ndim == 3 else m,
                t_c,
                s_c,
                n_points=n_points,
                rng=[np.random.default_rng(seeds[i]) for i in sel],
                ball=ball,
                depth_scale=depth_scale,
                instance_ids=None if instance_ids is None else np.asarray(instance_ids)[sel],
                plane=plane,
            )

        obs = observe(np.arange(B), R0, t0, s0)
        ok = obs.ok.copy()
        errors = list(obs.errors)
        reasons = list(obs.reasons)
        for b in np.flatnonzero(ok & (obs.n_valid < min_points)):
            ok[b] = False
            errors[b] = f"only {int(obs.n_valid[b])} observed point(s); at least {min_points} are needed"
            reasons[b] = FailReason.TOO_FEW_POINTS
        if self.instance:
            pri = models
        else:
            pri = self._prepare_prior(prior if prior is not None else self._named_priors(cats), B)

        hist_R = np.broadcast_to(R0.astype(np.float32), (iters, B, 3, 3)).copy()
        hist_t = np.broadcast_to(t0.astype(np.float32), (iters, B, 3)).copy()
        hist_s = np.broadcast_to(s0.astype(np.float32), (iters, B, 3)).copy()
        idx = np.flatnonzero(ok)
        fit = np.full(B, np.nan)
        gated = np.broadcast_to(np.asarray(self.gate_init if gate_init is None else gate_init, bool), (B,))
        if len(idx):
            rot_until = self._rot_until([cats[i] for i in idx], iters)  # none at the instance level
            if recrop and iters > 1:  # no init in the gate with recrop (each iteration sees another cloud)
                out = self._refine_recropped(observe, obs.points[idx], pri[idx], R0[idx], t0[idx],
                                             s0[idx], idx, iters, rot_until)  # fmt: skip
            else:
                s_in = None if self.instance else s0[idx]
                pool = None
                if self.draws > 1:  # the draws beyond the first come from the whole ball cloud
                    big = observe(idx, R0[idx], t0[idx], s0[idx], n_points=max(POOL_POINTS, self.n_obs))
                    pool = [np.unique(c, axis=0) for c in big.points]
                out = self._refine_call(obs.points[idx], pri[idx], R0[idx], t0[idx], s_in, iters, gated[idx],
                                        pool, rot_until)  # fmt: skip
            # A pose with a non-finite rotation or translation, or a size that is no longer
            # positive, is no pose: report it and keep the init rather than hand out a wrong box.
            bad_R = ~np.all(np.isfinite(out.R), axis=(1, 2))
            bad_s = ~np.all(np.isfinite(out.s) & (out.s > 0), axis=1)
            bad = bad_R | bad_s | ~np.all(np.isfinite(out.t), axis=1)
            for j in np.flatnonzero(bad):
                ok[idx[j]] = False
                size = [round(float(v), 4) for v in out.s[j]]
                what = "rotation is not finite" if bad_R[j] else f"size {size} m"
                errors[idx[j]] = f"refinement diverged: {what}"
                reasons[idx[j]] = FailReason.DIVERGED
            good = ~bad
            sel = idx[good]
            for k in range(iters):  # a method without iterations (ICP) repeats its one result
                Rk, tk, sk = out.history[min(k, len(out.history) - 1)]
                hist_R[k, sel], hist_t[k, sel], hist_s[k, sel] = Rk[good], tk[good], sk[good]
            fit[sel] = np.asarray(out.fit, np.float64).reshape(-1)[good]
        history = [(hist_R[k], hist_t[k], hist_s[k]) for k in range(iters)]
        n_valid = np.where(ok, obs.n_valid, 0)
        init = (R0.astype(np.float32), t0.astype(np.float32), s0.astype(np.float32))
        return FrameRefineResult(*history[-1], history, ok, errors, n_valid, init, obs.points, reasons, fit)

    def _refine_recropped(
        self,
        observe: Any,
        points: np.ndarray,
        pri: np.ndarray,
        R: np.ndarray,
        t: np.ndarray,
        s: np.ndarray,
        idx: np.ndarray,
        iters: int,
        rot_until: np.ndarray | None,
    ) -> RefineResult:
        """One iteration at a time, the cloud re-sampled in the ball around each new estimate
        (an object whose new ball holds no point keeps its previous cloud); ``rot_until`` as in
        :meth:`_refine_call`."""
        history = []
        no_init = np.zeros(len(points), bool)
        for k in range(iters):
            hold = None if rot_until is None else (rot_until > k).astype(np.int64)  # this 1 iteration
            out = self._refine_call(points, pri, R, t, None if self.instance else s, 1, no_init,
                                    rot_until=hold)  # fmt: skip
            R, t, s = (np.asarray(x, np.float64) for x in (out.R, out.t, out.s))
            history.append((out.R, out.t, out.s))
            if k + 1 < iters and np.all(np.isfinite(t)) and np.all(np.isfinite(s) & (s > 0)):
                again = observe(idx, R, t, s)
                points = np.where(again.ok[:, None, None], again.points, points)
        Rf, tf, sf = history[-1]
        return RefineResult(Rf, tf, sf, history, out.fit)  # the last call's fit: on these points

    def _named_priors(self, cats: list[str]) -> list[str] | np.ndarray:
        """The priors of category names: the names themselves (bundled priors), or with
        :attr:`priors` set, ``(B, n, 3)`` from it (n = :attr:`n_prior`, or 1024 as bundled)."""
        if self.priors is None:
            return cats
        missing = sorted({c for c in cats if c not in self.priors})
        if missing:
            raise ValueError(f"priors: no prior for {missing} (it has {sorted(self.priors)})")
        n = self.n_prior or 1024
        cache = {c: resolve_prior(np.asarray(self.priors[c]), n, seed=self.seed)[0]
                 for c in dict.fromkeys(cats)}  # fmt: skip
        return np.stack([cache[c] for c in cats])

    def _prepare_prior(self, prior: Any, B: int) -> np.ndarray:
        if isinstance(prior, torch.Tensor):
            prior = prior.detach().cpu().numpy()
        if isinstance(prior, (list, tuple)) and len(prior) != B and all(isinstance(p, str) for p in prior):
            raise ValueError(f"prior lists {len(prior)} categories but there are {B} objects")
        if self.n_prior is None and not isinstance(prior, (str, list, tuple)):
            pri = as_finite_array(prior, "prior")
            pri = pri[None] if pri.ndim == 2 else pri
            if pri.ndim != 3 or pri.shape[-1] != 3:
                raise ValueError(f"prior must have shape (M, 3) or (B, M, 3), got {pri.shape}")
        elif self.n_prior is None:  # category names, at their full bundled resolution
            names = [prior] if isinstance(prior, str) else list(prior)
            pri = np.stack([bundled_prior(c) for c in names]) if names else np.zeros((0, 1, 3))
        else:
            pri = resolve_prior(prior, self.n_prior, seed=self.seed)
        extent = np.ptp(pri, axis=1).max(axis=1)  # (B,)
        if np.any(extent < 1e-3):
            raise ValueError(
                f"prior is degenerate (zero extent) for item(s) {np.flatnonzero(extent < 1e-3)[:10].tolist()}"
            )
        if np.abs(pri).max() > 2.0:
            raise ValueError(
                f"prior must be normalised to a box of side 1 (coordinates within +-0.5), "
                f"got coordinates up to {np.abs(pri).max():.4g}"
            )
        if len(pri) == 1 and B > 1:
            pri = np.broadcast_to(pri, (B, *pri.shape[1:]))
        if len(pri) != B:
            raise ValueError(f"prior holds {len(pri)} shape(s) but there are {B} objects")
        return np.ascontiguousarray(pri, dtype=np.float32)


class Refiner(FrameRefiner):
    """Refine 9-DoF poses (R, t, size) of objects from their depth points and a shape prior.

    >>> ref = Refiner.from_official("model_final_wo_optim-82cf930e.pth")  # doctest: +SKIP
    >>> out = ref.refine(points, "mug", R, t, s)                           # doctest: +SKIP

    Args:
        model: a :class:`~catre.model.CATRE` network, or a config name / config for random
            weights (useful for tests and training).
        device: ``"cpu"``, ``"cuda"`` or a ``torch.device``.
        precision: ``"fp32"`` or ``"bf16"`` (a bf16 copy of the network; poses are composed in fp32).
        chunk_size: objects per forward pass (default: about 4096 points per chunk, the fastest
            on a CPU); any batch size works, larger batches are processed in chunks.
        seed: seed of the point resampling, so a call is reproducible.
        compile: compile the network with ``torch.compile`` (first call per batch shape is
            slow). On a GPU this uses inductor's ``"reduce-overhead"`` mode, which replays each
            batch shape as a CUDA graph (no per-kernel launch cost at batch 1).
        fit_gate: keep an iteration's estimate only when it explains the observation better
            (:attr:`fit_gate`; on by default, ``False`` returns the last iteration as the reference
            implementation does).
        draws: independent N_o-point draws of each observed cloud whose network outputs are
            averaged at every iteration (:attr:`draws`; 1, the paper's, by default).
        rot_iters: category -> the iterations whose rotation that category takes
            (:attr:`rot_iters`; None, the paper's: every iteration).
    """

    #: The fit gate: iteration 1's estimate is always taken; each later iteration's estimate
    #: replaces the kept one only when its fit score (:func:`catre.geometry.fit.fit_score`) is
    #: higher, so the returned pose never fits worse than an earlier one and ``history[k]`` is the
    #: pose kept after iteration ``k + 1``. The network keeps iterating from its own estimates
    #: either way. Why: the trained networks do not stop at the truth (started there, every
    #: iteration walks further away) and leaked background pulls the translation a little further
    #: each time (MODEL_CARD.md, "Iterations"). Not applied with :attr:`recrop` (each iteration
    #: then sees another cloud, so the fits do not compare).
    fit_gate: bool = True
    #: With the fit gate, the init competes too: it is kept until an iteration fits better
    #: (``history[k]`` may be the init). Meant for tracking (:class:`catre.Tracker` turns it on),
    #: where the init is the previous frame's estimate and often already right: tracking rotation
    #: error 5.7° -> 4.6° (MODEL_CARD.md, "Tracking"). Off for single-shot refinement, where the
    #: mean-shape fit cannot tell a rough init from a refined pose well enough (real-shape test
    #: 5°2cm -3 points). Ties keep the init. Set per call, per object, by
    #: :meth:`refine_frame`'s ``gate_init``.
    gate_init: bool = False
    #: Point draws per iteration: the network runs on ``draws`` independent samples of N_o points
    #: of each observed cloud, and the next pose is their mean (rotation: the chordal mean, the
    #: nearest rotation to the mean matrix; translation and size: the mean). Draw 0 is the sample
    #: that ``draws=1`` uses, and the fit gate scores on it. The others come from the whole
    #: observed cloud: the frame's ball cloud in :meth:`refine_frame`, the given points in
    #: :meth:`refine` (when they are exactly N_o, the same points in other orders). Why: one
    #: draw's output depends on which points were drawn and in which order (``conv_p`` weighs
    #: every point index differently), and the mean removes that part of the error; it costs
    #: ``draws`` times the network's work (MODEL_CARD.md, "Point draws").
    draws: int = 1
    #: Category -> how many iterations update its rotation: from the next iteration on that
    #: category's rotation is held and the network refines only translation and size (its input
    #: pose keeps the held rotation). Categories not named take every iteration; 0 never turns
    #: the box. Applies where the category is known: :meth:`refine_frame`, or :meth:`refine` with
    #: category names as the prior. Why: a network whose rotation corrections below a few degrees
    #: are a bias makes a correct rotation worse with every iteration; the shipped weights do so
    #: for the camera (MODEL_CARD.md, "Iterations over point seeds, and the camera's rotation hold").
    rot_iters: Mapping[str, int] | None = None

    def __init__(
        self,
        model: CATRE | CatreConfig | str = "catre",
        *,
        device: str | torch.device = "cpu",
        precision: Precision = "fp32",
        chunk_size: int | None = None,
        seed: int = 0,
        compile: bool = False,
        fit_gate: bool = True,
        draws: int = 1,
        rot_iters: Mapping[str, int] | None = None,
    ) -> None:
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be 'fp32' or 'bf16', got {precision!r}")
        if chunk_size is not None and chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        self.device = check_device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError("device='cuda' was requested but CUDA is not available")
        if not isinstance(model, CATRE):
            model = CATRE(get_config(model))
        self.model = model.to(self.device).eval()
        self.precision: Precision = precision
        # bf16 runs a bf16 copy of the network: weights are cast once, not on every call as
        # under autocast, and every activation stays bf16 (GroupNorm accumulates in fp32).
        self._net = bf16_copy(self.model) if precision == "bf16" else self.model
        # Objects are independent: small chunks keep activations in cache (see CATRE.iterate).
        self.chunk_size = chunk_size or auto_chunk(self.model.config)
        self.seed = seed
        self.fit_gate = bool(fit_gate)
        self.draws = check_count(draws, "draws")
        self.rot_iters = check_rot_iters(rot_iters, self.config.instance)
        if compile:
            # One iteration's network is compiled (inductor); the loop and pose maths stay eager.
            # Measured no faster than eager on the 2-core CPU here; meant for GPUs.
            if self._net is self.model:
                self._net = copy.deepcopy(self.model)
            mode = "reduce-overhead" if self.device.type == "cuda" else None
            self._net.forward = torch.compile(self._net.forward, dynamic=False, mode=mode)

    # -- constructors ---------------------------------------------------------------------------
    @classmethod
    def from_official(cls, path: str | os.PathLike, **kwargs: Any) -> Refiner:
        """Load the released CATRE checkpoint (state dict under ``"model"`` or bare). Unless
        ``fit_gate=True`` is passed, it runs as the reference does (the last iteration is
        returned), so that the paper's numbers can be reproduced."""
        kwargs.setdefault("fit_gate", False)
        return cls(load_official(path), **kwargs)

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, **kwargs: Any) -> Refiner:
        """Load a checkpoint written by catre (``catre train`` or ``catre convert-official``)."""
        model, _ = load_checkpoint(path)
        return cls(model, **kwargs)

    @classmethod
    def from_pretrained(cls, name: str | None = None, **kwargs: Any) -> Refiner:
        """Load shipped weights from the registry (:mod:`catre.model.pretrained`), checksum-verified."""
        from .model.pretrained import load_pretrained

        return cls(load_pretrained(name), **kwargs)

    # -- properties -----------------------------------------------------------------------------
    name = "catre"

    @property
    def config(self) -> CatreConfig:
        return self.model.config

    @property
    def instance(self) -> bool:  # type: ignore[override]
        return self.config.instance

    @property
    def n_obs(self) -> int:  # type: ignore[override]
        return self.config.n_obs

    @property
    def n_prior(self) -> int:  # type: ignore[override]
        return self.config.n_prior

    @property
    def iters(self) -> int:  # type: ignore[override]
        return self.config.iters

    # -- refinement -----------------------------------------------------------------------------
    def refine(
        self,
        points: ArrayLike,
        prior: ArrayLike | str | Sequence[str],
        R: ArrayLike,
        t: ArrayLike,
        s: ArrayLike | None = None,
        iters: int | None = None,
    ) -> RefineResult:
        """Refine one object or a batch.

        Args:
            points: observed points, camera frame, metres: ``(N, 3)``, ``(B, N, 3)`` or a list of
                ``(N_i, 3)``. Used as given when N equals the model's N_o, else resampled.
            prior: normalised prior points ``(M, 3)`` / ``(B, M, 3)``, a category name or a list
                of names (bundled priors). Instance-level models (``catre_instance``): the
                object's model points ``(M, 3)`` / ``(B, M, 3)`` in metres, in the model frame
                (any origin); the refiner derives the FPS or box prior from them.
            R: ``(3, 3)`` / ``(B, 3, 3)`` initial rotation; ``t``: ``(3,)`` / ``(B, 3)`` initial
                translation (m); ``s``: ``(3,)`` / ``(B, 3)`` initial box size (m). Instance
                level: ``R, t`` map the model frame to the camera, ``s`` is omitted (passing it
                raises) and the result's ``s`` is the model's box.
            iters: iterations (default: the model's, 4).
        """
        iters = self.resolve_iters(iters)
        rot_until = None
        names = [prior] if isinstance(prior, str) else prior
        if isinstance(names, (list, tuple)) and all(isinstance(c, str) for c in names):
            B = 1 if np.ndim(R) == 2 else len(R)
            if names and len(names) in (1, B):  # else _prepare_prior names the mismatch
                rot_until = self._rot_until(list(names) * (B // len(names)), iters)
        return self._refine_call(points, prior, R, t, s, iters, None, rot_until=rot_until)

    def _refine_call(self, points: Any, prior: Any, R: Any, t: Any, s: Any, iters: int,
                     gate_init: Any, pool: Sequence[np.ndarray] | None = None,
                     rot_until: np.ndarray | None = None) -> RefineResult:  # fmt: skip
        """:meth:`refine` with ``gate_init`` (None: :attr:`gate_init`; a bool or ``(B,)``), the
        clouds of the extra draws (``pool``: B ``(N_i, 3)``; None: ``points``) and each object's
        rotation iterations (``rot_until (B,)``, :meth:`_rot_until`; None: all) for this call only."""
        iters = self.resolve_iters(iters)
        self.check_level(prior, s)
        gate_init = self.gate_init if gate_init is None else gate_init
        if self.instance:
            return self._refine_instance(points, prior, R, t, iters, gate_init, pool)
        R0, t0, s0, single = check_pose(R, t, s)
        B = len(R0)
        obs = prepare_points(points, B, single, self.config.n_obs, self.seed)
        pri = self._prepare_prior(prior, B)

        hist_R, hist_t, hist_s = self._run(self._draw(obs, points, pool, single), pri, R0, t0, s0, iters,
                                           rot_until)  # fmt: skip
        fits = self._fits(lambda k: fit_score(obs, pri, hist_R[k], hist_t[k], hist_s[k]), iters)
        hist_R, hist_t, hist_s, fit = self._gate(
            fits,
            (hist_R, hist_t, hist_s),
            (R0, t0, s0),
            lambda b: fit_score(obs[b], pri[b], R0[b], t0[b], s0[b]),
            gate_init,
        )

        if single:
            history = [(hist_R[k, 0], hist_t[k, 0], hist_s[k, 0]) for k in range(iters)]
        else:
            history = [(hist_R[k], hist_t[k], hist_s[k]) for k in range(iters)]
        R_out, t_out, s_out = history[-1]
        return RefineResult(R_out, t_out, s_out, history, fit[0] if single else fit)

    def _refine_instance(self, points: ArrayLike, model_points: ArrayLike, R: ArrayLike, t: ArrayLike,
                         iters: int, gate_init: Any,
                         pool: Sequence[np.ndarray] | None) -> RefineResult:  # fmt: skip
        """Instance level: pose the model's box centre, run the network, move back to the origin."""
        obs, models, centre, size, R0, t_box, single = self._instance_inputs(points, model_points, R, t)
        cfg = self.config
        pri = np.stack([instance_prior(m - c, cfg.instance_prior, cfg.n_prior, seed=self.seed)
                        for m, c in zip(models, centre, strict=True)])  # fmt: skip
        hist_R, hist_t, hist_s = self._run(self._draw(obs, points, pool, single), pri, R0, t_box, size, iters)
        # fit on the model's surface (box-corner priors have no surface), normalised by the box as
        # every prior of fit_score (its tolerance scales with the size); t_box poses that box
        surf = np.stack([instance_prior(m - c, "fps", min(256, len(m)), seed=self.seed)
                         for m, c in zip(models, centre, strict=True)]) / size[:, None]  # fmt: skip
        fits = self._fits(lambda k: fit_score(obs, surf, hist_R[k], hist_t[k], size), iters)
        hist_R, hist_t, _, fit = self._gate(
            fits, (hist_R, hist_t, hist_s), (R0, t_box, size),
            lambda b: fit_score(obs[b], surf[b], R0[b], t_box[b], size[b]), gate_init,
        )  # fmt: skip
        hist_t -= np.einsum("kbij,bj->kbi", hist_R, centre)  # box centre -> model origin
        s_out = size.astype(np.float32)
        if single:
            history = [(hist_R[k, 0], hist_t[k, 0], s_out[0]) for k in range(iters)]
        else:
            history = [(hist_R[k], hist_t[k], s_out) for k in range(iters)]
        R_out, t_out, s_res = history[-1]
        return RefineResult(R_out, t_out, s_res, history, fit[0] if single else fit)

    def _fits(self, score: Any, iters: int) -> np.ndarray:
        """``(iters, B)`` fit scores: every iteration's with the fit gate, else the last one's only."""
        return np.stack([score(k) for k in (range(iters) if self.fit_gate else [iters - 1])])

    def _gate(self, fits: np.ndarray, hist: tuple[np.ndarray, ...], init: tuple[np.ndarray, ...],
              init_fit: Any, gate_init: Any) -> tuple[np.ndarray, ...]:  # fmt: skip
        """The per-iteration estimates kept by the fit gate (:attr:`fit_gate`) and the kept
        estimates' fit ``(B,)``: ``fits (K, B)`` (K = 1 without the gate), ``hist`` arrays
        ``(iters, B, ...)``, ``init`` their ``(B, ...)`` starting values, ``init_fit(sel)`` the fit
        of the inits ``sel`` (integer indices; called for the objects whose init competes,
        ``gate_init``: a bool or ``(B,)``) -> the ``hist`` arrays, then the fit. Ties keep the
        earlier estimate; a NaN fit (no points, a non-finite pose) never replaces a kept one."""
        B = fits.shape[1]
        gated = np.broadcast_to(np.asarray(gate_init, bool), (B,)) & self.fit_gate
        # an object none of whose iterations has a fit (diverged) is not rescued by its init:
        # its last pose stays, and refine_frame reports the divergence
        gated = gated & np.isfinite(fits).any(axis=0)
        if len(fits) == 1 and not gated.any():
            return (*hist, fits[0])
        with_init = bool(gated.any())
        if with_init:  # the init as iteration 0, dropped again below
            sel = np.flatnonzero(gated)
            first = np.full((1, B), np.nan)  # objects without the init in the gate take iteration 1
            first[0, sel] = np.asarray(init_fit(sel), np.float64).reshape(-1)
            fits = np.concatenate([first, fits])
            hist = tuple(
                np.concatenate([np.asarray(x, h.dtype)[None], h]) for h, x in zip(hist, init, strict=True)
            )
        cols = np.arange(B)
        score = np.where(np.isfinite(fits), fits, -np.inf)
        keep = np.zeros(fits.shape, dtype=np.int64)
        for k in range(1, len(fits)):
            keep[k] = np.where(score[k] > score[keep[k - 1], cols], k, keep[k - 1])
            if with_init and k == 1:  # an object without the init in the gate takes iteration 1
                keep[1] = np.where(gated, keep[1], 1)
        if with_init:
            keep = keep[1:]
        return (*(h[keep, cols] for h in hist), fits[keep[-1], cols])

    def _draw(self, obs: np.ndarray, points: Any, pool: Sequence[np.ndarray] | None,
              single: bool) -> np.ndarray:  # fmt: skip
        """``(draws, B, N_o, 3)``: ``obs`` then :attr:`draws` - 1 more samples of each object's
        ``pool`` cloud (default: the given ``points``), each object with its own generators."""
        if self.draws == 1:
            return obs[None]
        clouds = (
            [np.asarray(c, np.float32) for c in pool]
            if pool is not None
            else _as_clouds(points, len(obs), single)
        )
        if len(clouds) != len(obs):
            raise ValueError(f"pool holds {len(clouds)} cloud(s) for {len(obs)} objects")
        out = np.empty((self.draws, *obs.shape), np.float32)
        out[0] = obs
        for j in range(1, self.draws):
            for b, c in enumerate(clouds):  # each object its own generator, as prepare_points
                out[j, b] = sample_points(c, obs.shape[1], np.random.default_rng((self.seed, j)))
        return out

    def _run(self, obs: np.ndarray, pri: np.ndarray, R: np.ndarray, t: np.ndarray, s: np.ndarray, iters: int,
             rot_until: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """Every iteration's ``(R (iters, B, 3, 3), t (iters, B, 3), s (iters, B, 3))``, chunk by
        chunk, from ``obs (D, B, N_o, 3)``: D point draws whose outputs are averaged (:attr:`draws`);
        iteration k turns object b only while ``k < rot_until[b]`` (None: always)."""
        D, B = obs.shape[:2]
        hist_R = np.empty((iters, B, 3, 3), dtype=np.float32)
        hist_t = np.empty((iters, B, 3), dtype=np.float32)
        hist_s = np.empty((iters, B, 3), dtype=np.float32)
        chunk = max(1, self.chunk_size // D)  # a chunk holds D draws of each of its objects
        with torch.inference_mode():
            for lo in range(0, B, chunk):
                sl = slice(lo, min(lo + chunk, B))
                if D == 1 and rot_until is None:  # all iterations in one call
                    pose = Pose(*(self._tensor(x[sl]) for x in (R, t, s)))
                    poses = self.iterate(self._tensor(obs[0, sl]), self._tensor(pri[sl]), pose, iters=iters)
                    for k, p in enumerate(poses):
                        hist_R[k, sl], hist_t[k, sl], hist_s[k, sl] = (x.float().cpu().numpy() for x in p)
                    continue
                n = sl.stop - sl.start  # draw-major: row j * n + i is draw j of object i
                o = self._tensor(obs[:, sl].reshape(D * n, *obs.shape[2:]))
                p_ = self._tensor(np.concatenate([pri[sl]] * D))
                cur = [np.asarray(x[sl], np.float32) for x in (R, t, s)]
                for k in range(iters):
                    pose = Pose(*(self._tensor(np.concatenate([x] * D)) for x in cur))
                    out = self.iterate(o, p_, pose, iters=1)[0]
                    Rk, tk, sk = (x.float().cpu().numpy().reshape(D, n, *x.shape[1:]) for x in out)
                    R_new = mean_rotation(Rk).astype(np.float32) if D > 1 else Rk[0]
                    if rot_until is not None:  # a held rotation stays as it is
                        held = k >= rot_until[sl]
                        R_new[held] = cur[0][held]
                    cur = [R_new, tk.mean(axis=0), sk.mean(axis=0)]
                    hist_R[k, sl], hist_t[k, sl], hist_s[k, sl] = cur
        return hist_R, hist_t, hist_s

    def iterate(
        self, obs: torch.Tensor, prior: torch.Tensor, pose: Pose, iters: int | None = None
    ) -> list[Pose]:
        """The network iterations behind :meth:`refine`, on tensors: no checks, no resampling.

        ``obs: (B, N_o, 3)`` sampled observed points, ``prior: (B, N_p, 3)`` and the initial
        ``pose = Pose(R (B, 3, 3), t (B, 3), s (B, 3))``, float32 on :attr:`device`. Runs this
        refiner's network (precision, ``compile``) in chunks of ``chunk_size`` objects without
        gradients and returns one ``Pose`` per iteration (default: the model's iterations);
        ``catre bench`` times it.
        """
        with torch.inference_mode():
            return self._net.iterate(obs, prior, pose, iters=iters, chunk=self.chunk_size)

    def _tensor(self, x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(x, dtype=torch.float32, device=self.device)

    def __repr__(self) -> str:
        return (
            f"Refiner(config=n_obs={self.config.n_obs}, n_prior={self.config.n_prior}, "
            f"device={self.device}, precision={self.precision})"
        )
