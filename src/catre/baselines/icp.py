"""The ICP baseline (Open3D) behind the refiner's interface (:class:`IcpRefiner`).

ICP (:func:`catre.geometry.icp.icp_refine`) aligns the category prior placed at the init pose
(``x = R (s * p) + t``, the bundled prior of :func:`catre.data.priors.bundled_prior` at its full
1024 points) to the observed points. Run through :meth:`catre.refiner.FrameRefiner.refine_frame`
(``catre refine --method icp``), those are exactly the points CATRE sees: the same mask,
back-projected and ball-sampled around the init (the paper's Sec. 3.2), the same N_o and the same
per-object seeds. On the synthetic test set with the SPD-profile init, rigid point-to-point
reaches 5°2cm 64 scene-to-prior against 19 prior-to-scene (the default direction's reason).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Literal

import numpy as np

from ..checks import check_pose
from ..geometry.fit import fit_score
from ..geometry.icp import ICP_DIRECTIONS, ICP_METHODS, IcpResult, icp_refine, require_open3d
from ..refiner import ArrayLike, FrameRefiner, RefineResult, prepare_points

__all__ = [
    "ICP_DIRECTIONS",
    "ICP_METHODS",
    "IcpRefiner",
    "IcpResult",
    "NoRefiner",
    "icp_refine",
    "require_open3d",
]

IcpMethod = Literal["point", "plane", "point-scale"]
IcpDirection = Literal["scene-to-prior", "prior-to-scene"]


def _frame_switches(recrop: bool, remove_plane: bool, priors: Mapping[str, np.ndarray] | None,
                    instance: bool) -> tuple[bool, bool, dict[str, np.ndarray] | None]:  # fmt: skip
    """The front end's switches checked: real bools, no category priors at the instance level."""
    for name, v in (("recrop", recrop), ("remove_plane", remove_plane)):
        if not isinstance(v, bool):
            raise ValueError(f"{name} must be True or False, got {v!r}")
    if priors is not None and instance:
        raise ValueError("priors: category priors do not apply to an instance-level refiner")
    return recrop, remove_plane, None if priors is None else dict(priors)


class IcpRefiner(FrameRefiner):
    """ICP (:func:`icp_refine`) per object, behind :class:`~catre.refiner.FrameRefiner`.

    Args:
        method, direction, max_distance, max_iter: see :func:`icp_refine`.
        n_obs: observed points per object; give CATRE's N_o so both see the same points.
        n_prior: prior points (None: the bundled prior as it is, 1024 points).
        seed: seed of the point sampling (as :class:`~catre.Refiner`'s).
        instance: the model-based baseline of instance-level refinement: the prior is each
            object's own model points in metres (any origin), ``s`` is omitted, as for an
            instance-level :class:`~catre.Refiner` (with ``method="plane"``: point-to-plane ICP
            against the CAD model).
        recrop, remove_plane, priors: the frame front end's switches
            (:class:`~catre.refiner.FrameRefiner`), as CATRE's.

    :meth:`refine` returns one history entry (ICP runs to convergence, it has no iterations to
    report); ``iters`` is accepted and ignored. A degenerate ICP transform keeps the init.
    """

    def __init__(
        self,
        method: IcpMethod = "point",
        *,
        direction: IcpDirection = "scene-to-prior",
        max_distance: float = 0.25,
        max_iter: int = 50,
        n_obs: int = 1024,
        n_prior: int | None = None,
        seed: int = 0,
        instance: bool = False,
        recrop: bool = False,
        remove_plane: bool = False,
        priors: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        require_open3d()
        if method not in ICP_METHODS:
            raise ValueError(f"method must be one of {ICP_METHODS}, got {method!r}")
        if direction not in ICP_DIRECTIONS:
            raise ValueError(f"direction must be one of {ICP_DIRECTIONS}, got {direction!r}")
        if int(max_iter) != max_iter or max_iter < 1:
            raise ValueError(f"max_iter must be a whole number >= 1, got {max_iter}")
        if n_obs < 1:
            raise ValueError(f"n_obs must be >= 1, got {n_obs}")
        self.method: IcpMethod = method
        self.direction: IcpDirection = direction
        self.max_distance = float(max_distance)
        self.max_iter = int(max_iter)
        self.n_obs, self.n_prior, self.seed, self.iters = int(n_obs), n_prior, int(seed), 1
        self.name = f"icp-{method}"
        self.instance = bool(instance)
        if self.instance and method == "point-scale":
            raise ValueError("method='point-scale' rescales the prior; an instance model's size is fixed")
        switches = _frame_switches(recrop, remove_plane, priors, self.instance)
        self.recrop, self.remove_plane, self.priors = switches

    def refine(
        self,
        points: ArrayLike,
        prior: ArrayLike | str | Sequence[str],
        R: ArrayLike,
        t: ArrayLike,
        s: ArrayLike | None = None,
        iters: int | None = None,
    ) -> RefineResult:
        """Align each object's prior to its points: shapes as :meth:`catre.Refiner.refine`."""
        self.resolve_iters(iters)
        self.check_level(prior, s)
        if self.instance:
            return self._refine_instance(points, prior, R, t)
        R0, t0, s0, single = check_pose(R, t, s)
        B = len(R0)
        obs = prepare_points(points, B, single, self.n_obs, self.seed)
        pri = self.prepare_prior(prior, B)
        return self._run(obs, pri, R0, t0, s0, single)

    def _refine_instance(
        self, points: ArrayLike, model_points: ArrayLike, R: ArrayLike, t: ArrayLike
    ) -> RefineResult:
        # The model, centred on its box and divided by it, is a side-1 prior posed at the box centre.
        obs, models, centre, size, R0, t_box, single = self.instance_inputs(points, model_points, R, t)
        B = len(R0)
        pri = (models - centre[:, None]) / size[:, None]
        out = self._run(obs, pri, R0, t_box, size, single)
        Rs, ts = out.R.reshape(B, 3, 3), out.t.reshape(B, 3)
        ts = (ts - np.einsum("bij,bj->bi", Rs, centre)).astype(np.float32)
        ts = ts[0] if single else ts
        return RefineResult(out.R, ts, out.s, [(out.R, ts, out.s)], out.fit)

    def _run(self, obs: np.ndarray, pri: np.ndarray, R0: np.ndarray, t0: np.ndarray, s0: np.ndarray,
             single: bool) -> RefineResult:  # fmt: skip
        B = len(R0)
        out = [
            icp_refine(obs[i], pri[i], R0[i], t0[i], s0[i], self.method, self.direction,
                       self.max_distance, self.max_iter)
            for i in range(B)
        ]  # fmt: skip
        Rs = np.stack([r.R for r in out]).astype(np.float32)
        ts = np.stack([r.t for r in out]).astype(np.float32)
        ss = np.stack([r.s for r in out]).astype(np.float32)
        fit = fit_score(obs, pri, Rs, ts, ss)
        if single:
            Rs, ts, ss, fit = Rs[0], ts[0], ss[0], fit[0]
        return RefineResult(Rs, ts, ss, [(Rs, ts, ss)], fit)


class NoRefiner(FrameRefiner):
    """The "no refinement" row: every pose is returned as given (one history entry)."""

    name = "none"

    def __init__(self, n_obs: int = 1024, seed: int = 0, *, recrop: bool = False, remove_plane: bool = False,
                 priors: Mapping[str, np.ndarray] | None = None) -> None:  # fmt: skip
        self.n_obs, self.n_prior, self.seed, self.iters = int(n_obs), None, int(seed), 1
        self.recrop, self.remove_plane, self.priors = _frame_switches(recrop, remove_plane, priors, False)

    def refine(
        self,
        points: ArrayLike,
        prior: ArrayLike | str | Sequence[str],
        R: ArrayLike,
        t: ArrayLike,
        s: ArrayLike,
        iters: int | None = None,
    ) -> RefineResult:
        """The init ``(R, t, s)`` unchanged (float32, as every refiner returns)."""
        R0, t0, s0, single = check_pose(R, t, s)
        Rs, ts, ss = (x.astype(np.float32) for x in (R0, t0, s0))
        if single:
            Rs, ts, ss = Rs[0], ts[0], ss[0]
        return RefineResult(Rs, ts, ss, [(Rs, ts, ss)])
