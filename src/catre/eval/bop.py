"""BOP pose-error functions (MSSD, MSPD, VSD) and their average recalls (BOP 2019+ protocol).

Definitions and thresholds follow the BOP toolkit (``bop_toolkit_lib/pose_error.py``,
``misc.get_symmetry_transformations``, ``scripts/eval_bop19_pose.py``):

- MSSD: max distance of the model points, minimised over the object's symmetries; correct
  when ``< th * diameter`` for ``th`` in 0.05..0.50 step 0.05.
- MSPD: max 2D distance of the projected model points, minimised over the symmetries; correct
  when ``< th * image_width / 640`` px for ``th`` in 5..50 step 5.
- VSD: visible-surface discrepancy on distance images (distance from the camera centre, not z)
  of the model rendered at both poses against the test depth; visibility with tolerance
  ``delta`` (15 mm by default), the "bop19" visibility rules, misalignment tolerances ``tau`` in
  0.05..0.50 step 0.05 times the diameter, step cost; correct when ``< th`` for ``th`` in
  0.05..0.50 step 0.05. AR_VSD averages over all tau x th.
- AR = mean of AR_MSSD, AR_MSPD, AR_VSD.

Units: lengths in the model's unit (BOP models, ``t`` and depth are mm), ``K`` in pixels.
Symmetries: ``symmetries_discrete`` (flattened 4x4, translation in model units) and
``symmetries_continuous`` (``axis``, ``offset``) discretised so that a surface point at the
diameter's distance from the axis moves by at most ``max_sym_disc_step`` x diameter
(``ceil(pi / step)`` rotations over the full turn, identity included, as in the current toolkit).
Rendering is catre's embree ray caster (:func:`catre.data.sim.render.render_scene`). Matching
estimates to gt instances and averaging over a data set: :mod:`catre.eval.bop_protocol`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import trimesh

from ..data.camera import Intrinsics
from ..data.sim.render import render_scene
from ..geometry.symmetry import symmetry_transforms
from ..geometry.transforms import compose_rt, object_to_camera

__all__ = [
    "MSPD_THRESHOLDS_PX",
    "MSSD_THRESHOLDS",
    "VSD_DELTA_MM",
    "VSD_TAUS",
    "VSD_THRESHOLDS",
    "ar_bop",
    "ar_mspd",
    "ar_mssd",
    "ar_vsd",
    "depth_to_distance",
    "mspd",
    "mssd",
    "render_depth",
    "symmetry_transformations",
    "symmetry_transforms",
    "vsd",
]

#: Fractions of the diameter (MSSD) / of the diameter for tau and the error (VSD).
MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
VSD_TAUS = np.arange(0.05, 0.51, 0.05)
VSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
#: Pixels at image width 640 (scaled by ``image_width / 640``).
MSPD_THRESHOLDS_PX = np.arange(5, 51, 5).astype(np.float64)
#: VSD visibility tolerance of the BOP datasets (mm; 5 mm for ITODD).
VSD_DELTA_MM = 15.0


def symmetry_transformations(model_info: Mapping[str, Any], max_sym_disc_step: float = 0.01) -> np.ndarray:
    """Symmetry transformations of one ``models_info.json`` entry -> ``(K, 4, 4)``, identity first.

    ``model_info``: ``diameter`` and optional ``symmetries_discrete`` (list of 16 numbers, row-major
    4x4) and ``symmetries_continuous`` (list of ``{"axis": [3], "offset": [3]}``).
    """
    disc = []
    for k, sym in enumerate(model_info.get("symmetries_discrete") or []):
        m = np.asarray(sym, dtype=np.float64)
        if m.size != 16:
            raise ValueError(f"symmetries_discrete[{k}] must have 16 numbers, got {m.size}")
        disc.append(m.reshape(4, 4))
    cont = []
    for k, sym in enumerate(model_info.get("symmetries_continuous") or []):
        try:
            cont.append((np.asarray(sym["axis"], np.float64), np.asarray(sym["offset"], np.float64)))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"symmetries_continuous[{k}] needs 'axis' and 'offset': {exc}") from exc
    return symmetry_transforms(np.reshape(disc, (-1, 4, 4)), cont, max_sym_disc_step)


def _syms(syms: np.ndarray | None) -> np.ndarray:
    if syms is None:
        return np.eye(4)[None]
    s = np.asarray(syms, dtype=np.float64)
    if s.ndim != 3 or s.shape[1:] != (4, 4) or len(s) == 0:
        raise ValueError(f"syms must have shape (K, 4, 4) with K >= 1, got {s.shape}")
    return s


def _gt_sym_poses(R_gt: np.ndarray, t_gt: np.ndarray, syms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses ``[R_gt | t_gt] @ S`` for every symmetry ``S``: ``(K, 3, 3)``, ``(K, 3)``."""
    R_gt, t_gt = np.asarray(R_gt, np.float64), np.asarray(t_gt, np.float64).reshape(3)
    return R_gt @ syms[:, :3, :3], syms[:, :3, 3] @ R_gt.T + t_gt


def mssd(
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    pts: np.ndarray,
    syms: np.ndarray | None = None,
) -> float:
    """Maximum Symmetry-aware Surface Distance: ``R: (3, 3)``, ``t: (3,)``, model points
    ``pts: (N, 3)``, ``syms: (K, 4, 4)`` from :func:`symmetry_transformations` (None = none)."""
    pts = np.asarray(pts, dtype=np.float64)
    est = object_to_camera(pts, R_est, np.asarray(t_est, np.float64).reshape(3))
    Rs, ts = _gt_sym_poses(R_gt, t_gt, _syms(syms))
    gt = object_to_camera(pts[None], Rs, ts)  # (K, N, 3)
    return float(np.linalg.norm(gt - est[None], axis=-1).max(axis=-1).min())


def _project(x: np.ndarray, K: np.ndarray) -> np.ndarray:
    p = x @ np.asarray(K, np.float64).T
    return p[..., :2] / p[..., 2:3]


def mspd(
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    K: np.ndarray,
    pts: np.ndarray,
    syms: np.ndarray | None = None,
) -> float:
    """Maximum Symmetry-aware Projection Distance (pixels); ``K: (3, 3)``, rest as :func:`mssd`."""
    pts = np.asarray(pts, dtype=np.float64)
    est = _project(object_to_camera(pts, R_est, np.asarray(t_est, np.float64).reshape(3)), K)
    Rs, ts = _gt_sym_poses(R_gt, t_gt, _syms(syms))
    gt = _project(object_to_camera(pts[None], Rs, ts), K)
    return float(np.linalg.norm(gt - est[None], axis=-1).max(axis=-1).min())


def depth_to_distance(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth (z) image ``(H, W)`` -> distance from the camera centre per pixel ``(H, W)``
    (pixel ``(u, v)`` at integer coordinates, as the BOP toolkit); 0 stays 0."""
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {depth.shape}")
    K = np.asarray(K, dtype=np.float64)
    v, u = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]]
    x = (u - K[0, 2]) * depth / K[0, 0]
    y = (v - K[1, 2]) * depth / K[1, 1]
    return np.sqrt(x**2 + y**2 + depth**2)


def render_depth(
    mesh: trimesh.Trimesh, R: np.ndarray, t: np.ndarray, K: np.ndarray, shape: tuple[int, int]
) -> np.ndarray:
    """Depth ``(H, W)`` float64 of ``mesh`` (model units) at pose ``R: (3, 3)``, ``t: (3,)``;
    0 where the model is not seen. ``shape`` = ``(H, W)``."""
    H, W = int(shape[0]), int(shape[1])
    cam = Intrinsics.from_matrix(np.asarray(K, np.float64), width=W, height=H)
    T = compose_rt(np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3))
    return render_scene([(mesh, T)], cam).depth.astype(np.float64)


def _visible(d_test: np.ndarray, d_model: np.ndarray, delta: float) -> np.ndarray:
    # "bop19": a model pixel is visible where it is not behind the test surface by more than
    # delta, or where the test depth is missing
    return ((d_model - d_test <= delta) | (d_test == 0)) & (d_model > 0)


def vsd(
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    depth_test: np.ndarray,
    K: np.ndarray,
    mesh: trimesh.Trimesh,
    diameter: float,
    delta: float = VSD_DELTA_MM,
    taus: Sequence[float] | np.ndarray = VSD_TAUS,
    normalized_by_diameter: bool = True,
) -> np.ndarray:
    """Visible Surface Discrepancy per tau -> ``(len(taus),)`` in [0, 1].

    Args:
        R_est, t_est, R_gt, t_gt: poses ``(3, 3)`` / ``(3,)`` (model units, BOP: mm).
        depth_test: (H, W) the test depth image in model units (0 = missing).
        K: (3, 3) intrinsics.
        mesh: the object model.
        diameter: the model diameter (``models_info.json``).
        delta: visibility tolerance; taus: misalignment tolerances (fractions of the diameter
            when ``normalized_by_diameter``, else absolute).

    Returns:
        Per tau ``(#inconsistent visible pixels) / |visible union|``, 1 when nothing is visible.
    """
    depth_test = np.asarray(depth_test, dtype=np.float64)
    if depth_test.ndim != 2:
        raise ValueError(f"depth_test must have shape (H, W), got {depth_test.shape}")
    if not diameter > 0:
        raise ValueError(f"diameter must be positive, got {diameter}")
    taus = np.asarray(taus, dtype=np.float64).reshape(-1)
    dist_test = depth_to_distance(depth_test, K)
    dist_gt = depth_to_distance(render_depth(mesh, R_gt, t_gt, K, depth_test.shape), K)
    dist_est = depth_to_distance(render_depth(mesh, R_est, t_est, K, depth_test.shape), K)
    visib_gt = _visible(dist_test, dist_gt, delta)
    visib_est = _visible(dist_test, dist_est, delta) | (visib_gt & (dist_est > 0))
    inter = visib_gt & visib_est
    union_count = int(np.count_nonzero(visib_gt | visib_est))
    if union_count == 0:
        return np.ones(len(taus))
    comp_count = union_count - int(np.count_nonzero(inter))
    dists = np.abs(dist_gt[inter] - dist_est[inter])
    if normalized_by_diameter:
        dists = dists / diameter
    costs = (dists[None, :] >= taus[:, None]).sum(axis=1)  # step cost
    return (costs + comp_count) / float(union_count)


def _recall(errors: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """``errors: (N, ...)``, ``thresholds`` broadcasting against them -> recall per threshold."""
    e = np.nan_to_num(np.asarray(errors, dtype=np.float64), nan=np.inf)  # missing = wrong
    return np.mean(e < thresholds, axis=0)


def ar_mssd(errors: np.ndarray, diameters: float | np.ndarray) -> float:
    """AR_MSSD of ``errors: (N,)`` with ``diameters`` scalar or ``(N,)``: mean recall over
    :data:`MSSD_THRESHOLDS` x diameter."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if e.size == 0:
        raise ValueError("errors must not be empty")
    d = np.broadcast_to(np.asarray(diameters, dtype=np.float64), e.shape)
    return float(_recall(e[:, None], MSSD_THRESHOLDS[None, :] * d[:, None]).mean())


def ar_mspd(errors: np.ndarray, image_width: int = 640) -> float:
    """AR_MSPD of ``errors: (N,)`` pixels: mean recall over :data:`MSPD_THRESHOLDS_PX` x width/640."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if e.size == 0:
        raise ValueError("errors must not be empty")
    return float(_recall(e[:, None], MSPD_THRESHOLDS_PX[None, :] * (image_width / 640.0)).mean())


def ar_vsd(errors: np.ndarray) -> float:
    """AR_VSD of ``errors: (N, n_tau)`` (one row per gt, one column per tau from :func:`vsd`):
    mean recall over the taus and :data:`VSD_THRESHOLDS`."""
    e = np.asarray(errors, dtype=np.float64)
    if e.ndim != 2 or e.shape[0] == 0:
        raise ValueError(f"errors must have shape (N, n_tau) with N >= 1, got {e.shape}")
    return float(_recall(e[:, :, None], VSD_THRESHOLDS[None, None, :]).mean())


def ar_bop(ar_vsd_value: float, ar_mssd_value: float, ar_mspd_value: float) -> float:
    """The BOP score: mean of AR_VSD, AR_MSSD, AR_MSPD."""
    vals = [float(ar_vsd_value), float(ar_mssd_value), float(ar_mspd_value)]
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"AR values must be finite, got {vals}")
    return sum(vals) / 3.0
