"""Rigid registration of depth images: voxel down-sampling, normals, point-to-plane ICP.

The tracker uses it to predict how the camera moved between two consecutive frames
(:mod:`catre.track.motion`). It is a few vectorised numpy steps instead of Open3D's ICP
(:mod:`catre.baselines.icp`) so that the tracker's default does not need that optional extra.

Point-to-plane ICP (Chen & Medioni 1992) minimises ``sum_i (n_i . (T p_i - q_i))^2`` over the
rigid motion ``T``, ``q_i`` the target point paired with the moved source point ``p_i`` and
``n_i`` its normal; pairs further apart than a threshold are dropped. Each Gauss-Newton step
linearises the rotation (``R ~ I + [w]x``), solves the 6 x 6 normal equations and is applied as
an exact rotation (Rodrigues). It slides along flat surfaces far less than point-to-point ICP,
which is why a table top and a few objects pin the camera's motion down. The target is an
organised cloud (a depth image), so pairs are found by projecting into it (KinectFusion,
Newcombe et al. 2011) instead of by a neighbour search.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["IcpFit", "grid_normals", "icp_projective", "project_pairs", "voxel_downsample"]


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per occupied voxel, the mean of the points in it.

    Args:
        points: (N, 3) points (metres).
        voxel: voxel side (metres), positive.

    Returns:
        (M, 3) float64, M <= N, in the order of the voxels' first points.
    """
    if not (np.isfinite(voxel) and voxel > 0):
        raise ValueError(f"voxel must be positive, got {voxel}")
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if len(p) == 0:
        return p
    cells = np.floor(p / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    dims = cells.max(axis=0) + 1
    keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]  # one integer per voxel
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    counts = np.bincount(inverse)
    sums = np.stack([np.bincount(inverse, weights=p[:, i]) for i in range(3)], axis=1)
    order = np.argsort(first)  # keep a stable, input-like order
    return (sums / counts[:, None])[order]


def grid_normals(grid: np.ndarray, max_jump: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Normals of an organised cloud (a back-projected depth image) from its grid neighbours.

    The normal at a pixel is the cross product of the differences between its right and left,
    and its lower and upper neighbours: no neighbour search, as in KinectFusion.

    Args:
        grid: (H, W, 3) points, zeros where there is no depth.
        max_jump: a pixel whose neighbours' depths differ from its own by more than this
            (metres) lies on a depth edge, or on a surface seen nearly edge-on, and gets no
            normal: both pair badly by projection (an absolute threshold also drops most of the
            noisy far background; measured on the synthetic sequences, 5 % of the depth instead
            left two to three times the error in the camera's motion).

    Returns:
        normals (H, W, 3) unit, facing the camera; valid (H, W) bool where a normal exists.
    """
    g = np.asarray(grid, np.float64)
    if g.ndim != 3 or g.shape[2] != 3 or min(g.shape[:2]) < 3:
        raise ValueError(f"grid must have shape (H >= 3, W >= 3, 3), got {g.shape}")
    z = g[..., 2]
    valid = np.zeros(z.shape, bool)
    c = z[1:-1, 1:-1]
    near = [z[1:-1, 2:], z[1:-1, :-2], z[2:, 1:-1], z[:-2, 1:-1]]
    valid[1:-1, 1:-1] = (c > 0) & np.all([(n > 0) & (np.abs(n - c) < max_jump) for n in near], axis=0)
    du = g[1:-1, 2:] - g[1:-1, :-2]
    dv = g[2:, 1:-1] - g[:-2, 1:-1]
    n = np.zeros_like(g)
    n[1:-1, 1:-1] = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1)
    valid &= norm > 0
    n[valid] /= norm[valid][:, None]
    flip = np.einsum("hwi,hwi->hw", n, g) > 0
    n[flip] *= -1
    return n, valid


@dataclass(frozen=True)
class IcpFit:
    """The result of :func:`icp_projective`.

    Attributes:
        T: (4, 4) rigid transform taking source points onto the target.
        inlier_share: share of source points paired within the last distance at ``T``.
        rmse: point-to-plane RMS residual of those pairs (metres).
        iters: Gauss-Newton steps taken.
    """

    T: np.ndarray
    inlier_share: float
    rmse: float
    iters: int


def project_pairs(
    points: np.ndarray,
    grid: np.ndarray,
    valid: np.ndarray,
    intrinsics: tuple[float, float, float, float],
    stride: int,
    max_dist: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pair points with the organised cloud's point at the pixel they project to.

    Args:
        points: (N, 3) points in the camera frame of ``grid``.
        grid: (H, W, 3) every ``stride``-th pixel of a depth image, back-projected;
            ``valid``: (H, W) bool, the pixels that may be paired.
        intrinsics: ``(fx, fy, cx, cy)`` of the full-resolution image.
        max_dist: pairs further apart than this (metres) are dropped.

    Returns:
        ``(i, v, u)`` int arrays: point ``i`` pairs with ``grid[v, u]``.
    """
    fx, fy, cx, cy = (float(x) for x in intrinsics)
    H, W = valid.shape
    z = points[:, 2]
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    u = np.rint((fx * points[:, 0] / zs + cx) / stride).astype(np.int64)
    v = np.rint((fy * points[:, 1] / zs + cy) / stride).astype(np.int64)
    i = np.flatnonzero(front & (u >= 0) & (u < W) & (v >= 0) & (v < H))
    i = i[valid[v[i], u[i]]]
    close = np.linalg.norm(points[i] - grid[v[i], u[i]], axis=1) < max_dist
    i = i[close]
    return i, v[i], u[i]


def icp_projective(
    source: np.ndarray,
    grid: np.ndarray,
    normals: np.ndarray,
    valid: np.ndarray,
    intrinsics: tuple[float, float, float, float],
    stride: int = 1,
    max_dists: tuple[float, ...] = (0.03, 0.01),
    T0: np.ndarray | None = None,
    max_iters: int = 15,
    tol: float = 1e-5,
) -> IcpFit:
    """Point-to-plane ICP of a cloud onto an organised cloud, pairs found by projection.

    Each moved source point is projected into the target's image and paired with the target
    point at that pixel (KinectFusion's projective association: no neighbour search, so a step
    costs a few vectorised operations).

    Args:
        source: (N, 3) points (metres).
        grid: (H, W, 3) target points, the back-projection of every ``stride``-th pixel of a
            depth image; ``normals``: (H, W, 3) its unit normals; ``valid``: (H, W) bool, pixels
            with a point and a normal (:func:`grid_normals`).
        intrinsics: ``(fx, fy, cx, cy)`` of the full-resolution image.
        stride: the pixel step of ``grid``.
        max_dists: pair distance thresholds (metres), coarse to fine, one ICP stage each.
        T0: (4, 4) initial transform (identity by default).
        max_iters: Gauss-Newton steps per stage at most; a stage stops once a step moves less
            than ``tol`` (radians + metres).

    Returns:
        :class:`IcpFit` (``inlier_share``, ``rmse`` from the pairs of the last step).
    """
    src = np.asarray(source, np.float64)
    g, n, ok = np.asarray(grid, np.float64), np.asarray(normals, np.float64), np.asarray(valid, bool)
    if src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"source must have shape (N, 3), got {src.shape}")
    if g.ndim != 3 or g.shape[2] != 3 or n.shape != g.shape or ok.shape != g.shape[:2]:
        raise ValueError(
            f"grid {g.shape}, normals {n.shape}, valid {ok.shape}: need (H, W, 3), (H, W, 3), (H, W)"
        )
    if not max_dists or any(not (np.isfinite(d) and d > 0) for d in max_dists):
        raise ValueError(f"max_dists must be positive distances, got {max_dists}")
    T = np.eye(4) if T0 is None else np.array(T0, np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T0 must have shape (4, 4), got {T.shape}")

    def pairs(T: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = src @ T[:3, :3].T + T[:3, 3]
        i, v, u = project_pairs(p, g, ok, intrinsics, stride, d)
        return p[i], g[v, u], n[v, u]

    steps = 0
    for d in max_dists:
        for _ in range(max_iters):
            p, q, m = pairs(T, d)
            if len(p) < 6:
                break
            steps += 1
            r = np.einsum("ni,ni->n", m, p - q)
            J = np.concatenate([np.cross(p, m), m], axis=1)  # d r / d (w, v)
            x = np.linalg.lstsq(J.T @ J, -J.T @ r, rcond=None)[0]
            dT = np.eye(4)
            dT[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
            dT[:3, 3] = x[3:]
            T = dT @ T
            if np.abs(x).sum() < tol:
                break
    p, q, m = pairs(T, max_dists[-1])
    share = len(p) / len(src) if len(src) else 0.0
    rmse = float(np.sqrt(np.mean(np.einsum("ni,ni->n", m, p - q) ** 2))) if len(p) else float("inf")
    return IcpFit(T, share, rmse, steps)
