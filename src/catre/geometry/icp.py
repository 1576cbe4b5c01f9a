"""Rigid and similarity ICP on Open3D: the one alignment behind the ICP baseline
(:class:`catre.baselines.IcpRefiner`) and the instance-level ICP finish of
:class:`catre.Refiner` (``RefineOptions.icp_finish``).

A prior (object frame, normalised to a box of side 1) is placed at a pose as ``R (s * p) + t`` and
aligned with the observed points:

- ``point``: rigid point-to-point ICP;
- ``point-scale``: point-to-point with a uniform scale (Umeyama similarity); the similarity
  ``y = c Q x + u`` that moves the prior becomes ``R' = Q R``, ``t' = c Q t + u``, ``s' = c s``;
- ``plane``: rigid point-to-plane, normals estimated on the ICP target.

By default the observed points are the ICP source and the placed prior the target
(``direction="scene-to-prior"``; the transform is inverted): the view is partial, so every
observed point has a true counterpart on the prior but the prior's hidden side has none, and
matching prior -> scene drags the hidden side onto the visible surface (docs/experiments/
real_shapes.md). ``"prior-to-scene"`` (normals then on the observed points) is kept for comparison.

Open3D is an optional extra (``pip install "catre[icp]"``); :func:`require_open3d` says how to
install it when it is missing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

__all__ = ["ICP_DIRECTIONS", "ICP_METHODS", "IcpResult", "icp_refine", "require_open3d"]

IcpMethod = Literal["point", "plane", "point-scale"]
ICP_METHODS: tuple[str, ...] = ("point", "plane", "point-scale")
IcpDirection = Literal["scene-to-prior", "prior-to-scene"]
ICP_DIRECTIONS: tuple[str, ...] = ("scene-to-prior", "prior-to-scene")

_INSTALL = (
    "Open3D is needed for ICP (the ICP baseline, the instance-level ICP finish): pip install "
    "'open3d-cpu>=0.18' (the CPU wheel scripts/setup.sh installs; or 'open3d>=0.18', or "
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
