"""The frame front end every refiner shares: observations from depth + masks, failures kept at
their init and reported (:class:`FrameRefiner`), and the observed batch a method refines
(:class:`ObservedBatch`)."""

from __future__ import annotations

import abc
import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..checks import as_whole_array, check_count, check_model_points, check_pose
from ..data.camera import Intrinsics
from ..data.observation import FailReason, FrameObservation, fit_support_plane, observe_frame
from ..geometry.boxes import model_box
from .inputs import MIN_POINTS, POOL_POINTS, ArrayLike, named_priors, prepare_points, prepare_prior
from .options import MAX_ITERS
from .results import FrameRefineResult, RefineResult

__all__ = ["FrameRefiner", "ObservedBatch"]


def _check_seed_entropy(seed: Any, name: str) -> None:
    """A seed entropy: a whole number >= 0 or a non-empty sequence of them (what
    ``numpy.random.SeedSequence`` takes); None (fresh OS entropy, not reproducible) refused."""
    try:
        a = np.asarray(seed) if seed is not None else None
    except (TypeError, ValueError):
        a = None
    if a is None or a.dtype.kind not in "iu" or a.ndim > 1 or a.size == 0 or np.any(a < 0):
        raise ValueError(
            f"{name} must be a whole number >= 0 or a sequence of them (seed entropy), got {seed!r}"
        )


@dataclass(frozen=True)
class ObservedBatch:
    """The objects of one frame whose observation succeeded, as a method refines them.

    Attributes:
        points: (B, N_o, 3) sampled observed points (camera frame, metres).
        prior: (B, M, 3) the priors (category level: box of side 1; instance level: each
            object's model points in metres).
        R: (B, 3, 3), t: (B, 3), s: (B, 3) initial poses (``s`` None at the instance level).
        categories: B category names.
        gate_init: (B,) bool, where the init is a previous estimate that may compete with the
            refinement (the tracker's); methods that do not gate ignore it.
        pool: returns each object's whole observed cloud (B ``(N_b, 3)``) for methods that draw
            more points than ``points`` holds; None: only ``points``.
        first_iter: iterations already run on these objects (one call per iteration with
            ``recrop``).
        full_prior: returns the priors at full resolution (``(B, M, 3)``, category level: the
            bundled 1024 points) for methods that judge points by the prior's shape; None: ``prior``.
    """

    points: np.ndarray
    prior: np.ndarray
    R: np.ndarray
    t: np.ndarray
    s: np.ndarray | None
    categories: list[str]
    gate_init: np.ndarray
    pool: Callable[[], list[np.ndarray]] | None = None
    first_iter: int = 0
    full_prior: Callable[[], np.ndarray] | None = None


class FrameRefiner(abc.ABC):
    """A pose refiner behind the one interface the pipelines call: CATRE (:class:`~catre.Refiner`)
    and the baselines (:mod:`catre.baselines`: ICP, no refinement).

    A subclass implements :meth:`refine` on sampled clouds (and may override
    :meth:`refine_observed` to use what a frame adds: categories, the whole clouds, the tracker's
    ``gate_init``); :meth:`refine_frame` (observations from depth + masks, failed objects kept at
    their init and reported) is shared, so every method sees the same observed points for the
    same seed.

    Attributes:
        name: the method's name in reports (``"catre"``, ``"icp-point"``, ...).
        instance: instance level: the prior is each object's own model (metres, any origin), no
            size input.
        n_obs: observed points per object (N_o); ``n_prior``: prior points per object, or None to
            use the prior as given (bundled: 1024); ``iters``: default iterations; ``seed``: seed
            of the point sampling.
        recrop, remove_plane: the observation switches (:meth:`refine_frame`), every method alike.
        priors: category -> prior points (box side 1) used instead of the bundled priors when
            :meth:`refine_frame` gets category names (e.g. SPD's mean shapes through
            :func:`catre.data.priors.load_mean_shapes`); None: the bundled ones.
    """

    name: str = "refiner"
    instance: bool = False
    recrop: bool = False
    remove_plane: bool = False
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
        """Refine one object ``(N, 3)`` or a batch ``(B, N, 3)`` (see :meth:`catre.Refiner.refine`)."""

    def refine_observed(self, batch: ObservedBatch, iters: int) -> RefineResult:
        """Refine a frame's observed objects (:class:`ObservedBatch`); by default :meth:`refine`
        on its points, prior and poses."""
        return self.refine(batch.points, batch.prior, batch.R, batch.t, batch.s, iters=iters)

    def settings(self) -> dict[str, Any]:
        """What this refiner runs with, as plain values (results files and reports record it)."""
        return {
            "method": self.name,
            "n_obs": self.n_obs,
            "seed": self.seed,
            "recrop": self.recrop,
            "remove_plane": self.remove_plane,
            "priors": "bundled" if self.priors is None else "given (FrameRefiner.priors)",
            "device": "cpu",
            "precision": "fp32",
        }

    # -- checks shared by every method ----------------------------------------------------------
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

    def resolve_iters(self, iters: int | float | None) -> int:
        """``iters`` checked (a whole number >= 1), or the refiner's default when None."""
        if iters is None:
            return self.iters
        real = isinstance(iters, (int, float, np.integer, np.floating)) and not isinstance(iters, bool)
        if not real or not math.isfinite(iters) or int(iters) != iters:
            raise ValueError(f"iters must be a whole number, got {iters!r}")
        if int(iters) < 1:
            raise ValueError(f"iters must be >= 1, got {iters}")
        if int(iters) > MAX_ITERS:
            raise ValueError(f"iters must be at most {MAX_ITERS}, got {iters}")
        return int(iters)

    def prepare_prior(self, prior: Any, B: int) -> np.ndarray:
        """The category-level priors of B objects, ``(B, M, 3)`` float32 (:func:`prepare_prior`)."""
        return prepare_prior(prior, B, self.n_prior, self.seed)

    def instance_inputs(
        self, points: ArrayLike, model_points: ArrayLike, R: ArrayLike, t: ArrayLike
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
        """Instance level, checked: ``(obs (B, N_o, 3), models (B, M, 3), centre (B, 3), size (B, 3),
        R (B, 3, 3), t_box (B, 3), single)``; ``t_box = t + R centre`` poses the model's box centre
        (a result goes back to the model origin with ``t - R centre``)."""
        single = np.ndim(R) == 2
        models = check_model_points(model_points, 1 if single else np.shape(R)[0])
        if not single and len(models) != np.shape(R)[0]:
            raise ValueError(f"prior holds {len(models)} model(s) but R holds {np.shape(R)[0]} pose(s)")
        centre, size = model_box(models)
        R0, t0, _, _ = check_pose(R, t, size[0] if single else size)
        if len(models) != len(R0):
            raise ValueError(f"prior holds {len(models)} model(s) but R holds {len(R0)} pose(s)")
        obs = prepare_points(points, len(R0), single, self.n_obs, self.seed)
        return obs, models, centre, size, R0, t0 + np.einsum("bij,bj->bi", R0, centre), single

    # -- whole frames ---------------------------------------------------------------------------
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
        gate_init: bool | Sequence[bool] | np.ndarray | None = None,
    ) -> FrameRefineResult:
        """Refine every object of one RGB-D frame in one batch (observations built here).

        Each object's cloud is back-projected inside its mask and ball-sampled around its initial
        translation (:func:`catre.data.observation.observe_frame`, DESIGN.md §2), then all objects
        whose observation succeeded are refined together (:meth:`refine_observed`).

        Args:
            depth: (H, W) uint16 depth (``depth_scale`` units per metre, NOCS mm) or float metres.
            K: (3, 3) camera matrix or :class:`~catre.data.camera.Intrinsics`.
            masks: (B, H, W) bool masks, or an (H, W) integer instance image with ``instance_ids``.
            categories: B category names (the bundled priors), unless ``prior`` is given.
            R: (B, 3, 3) initial rotations; ``t``: (B, 3) translations (m); ``s``: (B, 3) sizes (m),
                None for an instance-level refiner (the box of each model, which ``prior`` gives).
            iters: iterations (default: the refiner's).
            instance_ids: (B,) value of each object in an (H, W) instance image.
            prior: optional ``(M, 3)`` / ``(B, M, 3)`` prior points instead of the bundled ones;
                for an instance-level refiner, required: each object's model points in metres in
                the frame that ``R, t`` place (the ball is centred on the model's box).
            min_points: objects with fewer observed points than this are not refined (failed).
            ball: ball sampling on (off only for the ablation).
            object_seeds: B seed entropies, one per object (e.g.
                :func:`catre.data.inits.sources.object_seed`); default: the refiner's ``seed`` for each.
                Every object draws its points from its own generator, so its pose does not depend
                on the other objects of the batch or on its position in it.
            gate_init: which inits may compete with the refinement, for all objects or per object
                ``(B,)`` bool (None: all); CATRE lets them compete where its options'
                ``gate_init`` is on (the tracker passes its tracked objects); the baselines ignore it.

        Raises:
            ValueError: frame-level problems (shapes, depth, K, non-rotations); a failing *object*
                does not raise, it is reported in ``ok`` / ``errors``.
        """
        iters = self.resolve_iters(iters)
        if isinstance(categories, str):
            raise ValueError(
                f"categories must list one category name per object, got the string {categories!r}"
            )
        cats = list(categories)
        B = len(cats)
        if B == 0:  # a frame without objects: nothing to observe, nothing to refine
            return self._empty_result(iters)
        R0, t0, s0, models, centre = self._frame_poses(cats, R, t, s, prior)
        gated = np.asarray(True if gate_init is None else gate_init)
        if gated.dtype != bool or gated.shape not in ((), (B,)):
            raise ValueError(f"gate_init must be a bool or one bool per object ({B}), got {gate_init!r}")
        gated = np.broadcast_to(gated, (B,))
        self._check_frame_args(B, masks, instance_ids, object_seeds, min_points)
        seeds = list(object_seeds) if object_seeds is not None else [self.seed] * B
        plane = self._support_plane(depth, K, depth_scale, masks, instance_ids) if self.remove_plane else None

        def observe(
            sel: np.ndarray, R_c: np.ndarray, t_c: np.ndarray, s_c: np.ndarray, n_points: int = self.n_obs
        ) -> FrameObservation:
            m = np.asarray(masks)
            if centre is not None:  # instance level: the ball is centred on the model's box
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
                plane=plane,
                instance_ids=None if instance_ids is None else np.asarray(instance_ids)[sel],
            )

        obs = observe(np.arange(B), R0, t0, s0)
        ok, errors, reasons = obs.ok.copy(), list(obs.errors), list(obs.reasons)
        for b in np.flatnonzero(ok & (obs.n_valid < min_points)):
            ok[b] = False
            errors[b] = f"only {int(obs.n_valid[b])} observed point(s); at least {min_points} are needed"
            reasons[b] = FailReason.TOO_FEW_POINTS
        full: Any = None
        if self.instance:
            pri = models
        else:
            pri = self.prepare_prior(
                prior if prior is not None else named_priors(cats, self.priors, self.n_prior, self.seed), B
            )
            full = prior if prior is not None else named_priors(cats, self.priors, None, self.seed)

        hist = [np.broadcast_to(x.astype(np.float32), (iters, *x.shape)).copy() for x in (R0, t0, s0)]
        fit = np.full(B, np.nan)
        icp = trimmed = None
        idx = np.flatnonzero(ok)
        if len(idx):
            batch = ObservedBatch(
                obs.points[idx],
                pri[idx],
                R0[idx],
                t0[idx],
                None if self.instance else s0[idx],
                [cats[i] for i in idx],
                gated[idx],
                pool=lambda: [
                    np.unique(c, axis=0)
                    for c in observe(
                        idx, R0[idx], t0[idx], s0[idx], n_points=max(POOL_POINTS, self.n_obs)
                    ).points
                ],
                full_prior=None if full is None else lambda: prepare_prior(full, B, None, self.seed)[idx],
            )
            if self.recrop and iters > 1:
                out = self._refine_recropped(observe, batch, idx, iters)
            else:
                out = self.refine_observed(batch, iters)
            fit[idx] = self._keep_refined(out, idx, iters, hist, ok, errors, reasons)
            icp = None if out.icp is None else out.icp.take(idx, B)
            if out.trimmed is not None:
                trimmed = np.full(B, np.nan)
                trimmed[idx] = np.where(ok[idx], out.trimmed, np.nan)
        history = [(hist[0][k], hist[1][k], hist[2][k]) for k in range(iters)]
        n_valid = np.where(ok, obs.n_valid, 0)
        init = (R0.astype(np.float32), t0.astype(np.float32), s0.astype(np.float32))
        return FrameRefineResult(
            *history[-1],
            history,
            ok,
            errors,
            n_valid,
            init,
            obs.points,
            reasons,
            fit,
            getattr(out, "options", None) if len(idx) else None,
            icp,
            trimmed,
        )

    def _empty_result(self, iters: int) -> FrameRefineResult:
        e3, e33 = np.zeros((0, 3), np.float32), np.zeros((0, 3, 3), np.float32)
        return FrameRefineResult(
            e33,
            e3,
            e3,
            [(e33, e3, e3) for _ in range(iters)],
            np.zeros(0, bool),
            [],
            np.zeros(0, np.int64),
            (e33, e3, e3),
            np.zeros((0, self.n_obs, 3), np.float32),
        )

    def _frame_poses(
        self, cats: list[str], R: ArrayLike, t: ArrayLike, s: ArrayLike | None, prior: ArrayLike | None
    ) -> tuple[np.ndarray, ...]:
        """The checked inits ``(R0, t0, s0)`` and, at the instance level, the models ``(B, M, 3)``
        and their box centres ``(B, 3)`` (the size is the model's box); else None, None."""
        B = len(cats)
        self.check_level(prior if self.instance else cats, s)
        models = centre = None
        if self.instance:
            models = check_model_points(prior, np.shape(R)[0] if np.ndim(R) == 3 else 1)
            centre, s = model_box(models)
        R0, t0, s0, single = check_pose(R, t, s)
        if single or len(R0) != B:
            raise ValueError(f"R, t, s must hold one pose per category ({B}), got {len(R0)}")
        if centre is not None and len(centre) != B:
            raise ValueError(f"prior holds {len(centre)} model(s) for {B} objects")
        return R0, t0, s0, models, centre

    @staticmethod
    def _check_frame_args(B: int, masks: Any, instance_ids: Any, object_seeds: Any, min_points: int) -> None:
        if object_seeds is not None and len(object_seeds) != B:
            raise ValueError(f"object_seeds holds {len(object_seeds)} seeds for {B} objects")
        for k, seed in enumerate(object_seeds if object_seeds is not None else []):
            _check_seed_entropy(seed, f"object_seeds[{k}]")
        if instance_ids is not None:
            if np.shape(instance_ids) != (B,):
                got = np.shape(instance_ids)
                raise ValueError(f"instance_ids must hold one id per object ({B}), got shape {got}")
            as_whole_array(instance_ids, "instance_ids")  # a string or fraction matches no pixel
        m_shape = np.shape(masks)
        if len(m_shape) == 3 and m_shape[0] != B:
            raise ValueError(f"masks holds {m_shape[0]} masks for {B} objects")
        check_count(min_points, "min_points")

    def _support_plane(
        self, depth: np.ndarray, K: Any, depth_scale: float, masks: Any, instance_ids: Any
    ) -> Any:
        """The frame's support plane, fitted on the pixels outside every mask (an object's face is
        no table)."""
        m_all = np.asarray(masks)
        inside = m_all.any(axis=0) if m_all.ndim == 3 else np.isin(m_all, np.asarray(instance_ids))
        return fit_support_plane(depth, K, depth_scale, rng=self.seed, exclude=inside)

    @staticmethod
    def _keep_refined(
        out: RefineResult,
        idx: np.ndarray,
        iters: int,
        hist: list[np.ndarray],
        ok: np.ndarray,
        errors: list[str | None],
        reasons: list[FailReason | None],
    ) -> np.ndarray:
        """Write the refined objects ``idx`` into ``hist`` (in place); a pose with a non-finite
        rotation or translation, or a size that is no longer positive, is no pose: it is reported
        and keeps its init rather than hand out a wrong box. Returns the fits ``(len(idx),)``
        (NaN where diverged)."""
        bad_R = ~np.all(np.isfinite(out.R), axis=(1, 2))
        bad_s = ~np.all(np.isfinite(out.s) & (out.s > 0), axis=1)
        bad = bad_R | bad_s | ~np.all(np.isfinite(out.t), axis=1)
        for j in np.flatnonzero(bad):
            ok[idx[j]] = False
            size = [round(float(v), 4) for v in out.s[j]]
            errors[idx[j]] = (
                f"refinement diverged: {'rotation is not finite' if bad_R[j] else f'size {size} m'}"
            )
            reasons[idx[j]] = FailReason.DIVERGED
        good = ~bad
        sel = idx[good]
        for k in range(iters):  # a method without iterations (ICP) repeats its one result
            for h, x in zip(hist, out.history[min(k, len(out.history) - 1)], strict=True):
                h[k, sel] = x[good]
        return np.where(good, np.asarray(out.fit, np.float64).reshape(-1), np.nan)

    def _refine_recropped(
        self, observe: Callable[..., FrameObservation], batch: ObservedBatch, idx: np.ndarray, iters: int
    ) -> RefineResult:
        """One iteration at a time, the cloud re-sampled in the ball around each new estimate (an
        object whose new ball holds no point keeps its previous cloud). No init in any gate: each
        iteration sees another cloud."""
        history = []
        points, R, t, s = batch.points, batch.R, batch.t, batch.s
        for k in range(iters):
            step = dataclasses.replace(
                batch,
                points=points,
                R=R,
                t=t,
                s=s,
                pool=None,
                first_iter=k,
                gate_init=np.zeros(len(points), bool),
            )
            out = self.refine_observed(step, 1)
            R, t = (np.asarray(x, np.float64) for x in (out.R, out.t))
            s_new = np.asarray(out.s, np.float64)
            s = None if self.instance else s_new
            history.append((out.R, out.t, out.s))
            if k + 1 < iters and np.all(np.isfinite(t)) and np.all(np.isfinite(s_new) & (s_new > 0)):
                again = observe(idx, R, t, s_new)
                points = np.where(again.ok[:, None, None], again.points, points)
        Rf, tf, sf = history[-1]
        # the last call's fit (on these points) and ICP finish
        return RefineResult(Rf, tf, sf, history, out.fit, out.options, icp=out.icp, trimmed=out.trimmed)
