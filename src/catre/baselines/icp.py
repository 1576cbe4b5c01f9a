"""The ICP baseline (Open3D) behind the refiner's interface (:class:`IcpRefiner`).

ICP aligns the category prior placed at the init pose (``x = R (s * p) + t``, the bundled prior
of :func:`catre.data.priors.bundled_prior` at its full 1024 points) to the observed points. Run
through :meth:`catre.refiner.FrameRefiner.refine_frame` (``catre refine --method icp``), those are
exactly the points CATRE sees: the same mask, back-projected and ball-sampled around the init
(the paper's Sec. 3.2), the same N_o and the same per-object seeds.

- ``point``: rigid point-to-point ICP;
- ``point-scale``: point-to-point with a uniform scale (Umeyama similarity); the similarity
  ``y = c Q x + u`` that moves the prior becomes ``R' = Q R``, ``t' = c Q t + u``, ``s' = c s``;
- ``plane``: rigid point-to-plane, normals estimated on the ICP target.

By default the observed points are the ICP source and the placed prior the target
(``direction="scene-to-prior"``; the transform is inverted): the view is partial, so every
observed point has a true counterpart on the prior but the prior's hidden side has none, and
matching prior -> scene drags the hidden side onto the visible surface (on the synthetic test set
with the SPD-profile init, rigid point-to-point reaches 5°2cm 64 scene-to-prior against 19
prior-to-scene). ``"prior-to-scene"`` (normals then on the observed points) is kept for
comparison.

Open3D is an optional extra (``pip install "catre[icp]"``); :func:`require_open3d` says how to
install it when it is missing.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ..checks import check_pose
from ..geometry.fit import fit_score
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
ICP_METHODS: tuple[str, ...] = ("point", "plane", "point-scale")
IcpDirection = Literal["scene-to-prior", "prior-to-scene"]
ICP_DIRECTIONS: tuple[str, ...] = ("scene-to-prior", "prior-to-scene")

_INSTALL = (
    "Open3D is needed for the ICP baseline: pip install 'open3d>=0.18' (or pip install "
    "'catre[icp]'); on Debian/Ubuntu it also needs libusb: apt-get install -y libusb-1.0-0"
)


def require_open3d() -> Any:
    """The ``open3d`` module, or ``ValueError`` with the install commands when it is missing."""
    try:
        import open3d
    except ImportError as exc:  # also OSError-like ImportErrors such as a missing libusb-1.0.so
        raise ValueError(f"{_INSTALL} (import failed: {exc})") from exc
    return open3d


@dataclass(frozen=True)
class IcpResult:
    """One ICP alignment.

    Attributes:
        R: (3, 3) refined rotation; t: (3,) translation (m); s: (3,) size (m).
        fitness: Open3D's fraction of source points with a correspondence.
        rmse: inlier RMSE (m).
    """

    R: np.ndarray
    t: np.ndarray
    s: np.ndarray
    fitness: float
    rmse: float


def _cloud(o3d: Any, points: np.ndarray) -> Any:
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64))
    return pc


def icp_refine(
    observed: np.ndarray,
    prior: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    s: np.ndarray,
    method: IcpMethod = "point",
    direction: IcpDirection = "scene-to-prior",
    max_distance: float = 0.25,
    max_iter: int = 50,
) -> IcpResult:
    """Align ``prior`` at the pose ``(R, t, s)`` with the ``observed`` points (Open3D ICP).

    Args:
        observed: (N, 3) camera-frame points (metres).
        prior: (M, 3) object-frame prior normalised to side 1 (placed as ``R (s * p) + t``).
        R: (3, 3) init rotation; t: (3,) init translation; s: (3,) init size (metres).
        method: ``"point"``, ``"plane"`` or ``"point-scale"`` (module doc).
        direction: ``"scene-to-prior"`` (default): the observed points are the ICP source and
            each finds its nearest prior point, which suits a partial view (every observed point
            has a counterpart on the full prior, not the other way round); the transform is then
            inverted. ``"prior-to-scene"``: the placed prior is the source. Point-to-plane uses
            normals of the target (the prior, resp. the observed points).
        max_distance: correspondence cut-off as a fraction of the init box diagonal ``||s||``
            (0.25: wide enough for init errors of a few cm, narrow enough to ignore most of the
            background that the ball sampling lets in).
        max_iter: ICP iterations.

    Returns:
        An :class:`IcpResult`; the size changes only with ``point-scale`` (uniformly). When ICP
        returns a degenerate transform the init is returned with ``fitness`` 0.
    """
    o3d = require_open3d()
    if method not in ICP_METHODS:
        raise ValueError(f"method must be one of {ICP_METHODS}, got {method!r}")
    if direction not in ICP_DIRECTIONS:
        raise ValueError(f"direction must be one of {ICP_DIRECTIONS}, got {direction!r}")
    obs = np.asarray(observed, dtype=np.float64)
    pri = np.asarray(prior, dtype=np.float64)
    for name, a in (("observed", obs), ("prior", pri)):
        if a.ndim != 2 or a.shape[1] != 3 or len(a) < 3:
            raise ValueError(f"{name} must have shape (N, 3) with N >= 3, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} contains NaN or inf")
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    s = np.asarray(s, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(s)) and np.all(s > 0)):
        raise ValueError(f"s must be positive, got {s.tolist()}")
    if not (np.isfinite(max_distance) and max_distance > 0):
        raise ValueError(f"max_distance must be positive, got {max_distance}")
    diag = float(np.linalg.norm(s))

    reg = o3d.pipelines.registration
    placed = _cloud(o3d, (pri * s) @ R.T + t)
    scene = _cloud(o3d, obs)
    source, target = (scene, placed) if direction == "scene-to-prior" else (placed, scene)
    if method == "plane":
        # Normals from a neighbourhood of ~1/10 of the object, facing the camera (at the origin).
        target.estimate_normals(
            o3d.geometry.KDTreeSearchParamHybrid(radius=max(0.1 * diag, 0.005), max_nn=30)
        )
        target.orient_normals_towards_camera_location(np.zeros(3))
        estimation = reg.TransformationEstimationPointToPlane()
    else:
        estimation = reg.TransformationEstimationPointToPoint(with_scaling=method == "point-scale")
    criteria = reg.ICPConvergenceCriteria(max_iteration=int(max_iter))
    res = reg.registration_icp(source, target, max_distance * diag, np.eye(4), estimation, criteria)
    T = np.asarray(res.transformation, dtype=np.float64)
    failed = IcpResult(R.copy(), t.copy(), s.copy(), 0.0, float("nan"))
    if not np.all(np.isfinite(T)):
        return failed
    # T = [c Q | u] (c = 1 for the rigid methods up to rounding); it maps the source onto the
    # target, so scene-to-prior needs its inverse to move the prior.
    c = float(np.cbrt(np.linalg.det(T[:3, :3])))
    if not (np.isfinite(c) and c > 1e-6):
        return failed
    Q, u = T[:3, :3] / c, T[:3, 3]
    # Re-orthonormalise: Open3D's SVD result is a rotation to ~1e-15, but readers check it.
    U, _, Vt = np.linalg.svd(Q)
    Q = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    if direction == "scene-to-prior":
        Q, u, c = Q.T, -(Q.T @ u) / c, 1.0 / c
    if method != "point-scale":
        c = 1.0
    return IcpResult(Q @ R, c * (Q @ t) + u, c * s, float(res.fitness), float(res.inlier_rmse))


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
