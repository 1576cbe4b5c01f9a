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
    # per column: numpy reduces an (N, 3) array along axis 0 an order of magnitude slower
    cols = [cells[:, i] - cells[:, i].min() for i in range(3)]
    dims = [int(c.max()) + 1 for c in cols]
    keys = (cols[0] * dims[1] + cols[1]) * dims[2] + cols[2]  # one integer per voxel
    index_bits = max(len(p) - 1, 1).bit_length()
    if (dims[0] * dims[1] * dims[2]).bit_length() + index_bits <= 62:
        # each point's voxel and index in one integer: a plain sort of values (several times
        # faster than the stable argsort np.unique needs) puts every voxel's points together,
        # in input order
        packed = np.sort((keys << index_bits) | np.arange(len(p)))
        order = packed & ((1 << index_bits) - 1)
        voxel_of = packed >> index_bits
        starts = np.flatnonzero(np.concatenate([[True], voxel_of[1:] != voxel_of[:-1]]))
        first = order[starts]
    else:  # too many voxels to pack (a cloud kilometres wide at a millimetre voxel)
        _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
        order = np.argsort(inverse.reshape(-1), kind="stable")
        starts = np.concatenate([[0], np.cumsum(np.bincount(inverse.reshape(-1)))[:-1]])
    counts = np.diff(np.append(starts, len(p)))
    means = np.add.reduceat(np.take(p, order, axis=0), starts, axis=0) / counts[:, None]
    return means[np.argsort(first)]  # voxels in the order of their first points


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
        normals (H, W, 3) unit, facing the camera (zeros where there is none); valid (H, W)
        bool where a normal exists.
    """
    g = np.asarray(grid, np.float64)
    if g.ndim != 3 or g.shape[2] != 3 or min(g.shape[:2]) < 3:
        raise ValueError(f"grid must have shape (H >= 3, W >= 3, 3), got {g.shape}")
    # one contiguous plane per coordinate: the steps below run on (H - 2, W - 2) views of them
    x, y, z = (np.ascontiguousarray(g[..., i]) for i in range(3))
    c = z[1:-1, 1:-1]
    ok = c > 0
    for nb in (z[1:-1, 2:], z[1:-1, :-2], z[2:, 1:-1], z[:-2, 1:-1]):
        ok &= (nb > 0) & (np.abs(nb - c) < max_jump)
    ux, uy, uz = (a[1:-1, 2:] - a[1:-1, :-2] for a in (x, y, z))
    vx, vy, vz = (a[2:, 1:-1] - a[:-2, 1:-1] for a in (x, y, z))
    nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    ok &= norm > 0
    scale = np.divide(1.0, norm, out=np.zeros_like(norm), where=ok)
    facing = nx * x[1:-1, 1:-1] + ny * y[1:-1, 1:-1] + nz * c
    scale[facing > 0] *= -1  # towards the camera
    n = np.zeros_like(g)
    n[1:-1, 1:-1, 0], n[1:-1, 1:-1, 1], n[1:-1, 1:-1, 2] = nx * scale, ny * scale, nz * scale
    valid = np.zeros(z.shape, bool)
    valid[1:-1, 1:-1] = ok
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
    g = np.asarray(grid, np.float64)
    ok = np.asarray(valid, bool)
    if g.ndim != 3 or g.shape[2] != 3 or ok.shape != g.shape[:2]:
        raise ValueError(f"grid {g.shape}, valid {ok.shape}: need (H, W, 3), (H, W)")
    p = np.asarray(points, np.float64).reshape(-1, 3)
    i, k = _project(p, ok.ravel(), ok.shape, intrinsics, stride)
    d = p[i] - g.reshape(-1, 3)[k]
    close = np.einsum("ni,ni->n", d, d) < max_dist**2
    i, k = i[close], k[close]
    return i, k // ok.shape[1], k % ok.shape[1]


def _project(
    p: np.ndarray,
    valid_flat: np.ndarray,
    shape: tuple[int, int],
    intrinsics: tuple[float, float, float, float],
    stride: int,
) -> tuple[np.ndarray, np.ndarray]:
    """``(i, k)``: point ``p[i]`` projects to the valid grid cell of flat index ``k``."""
    fx, fy, cx, cy = (float(x) / stride for x in intrinsics)
    H, W = shape
    z = p[:, 2]
    front = z > 1e-6
    iz = 1.0 / np.where(front, z, 1.0)
    u = np.rint(fx * p[:, 0] * iz + cx)
    v = np.rint(fy * p[:, 1] * iz + cy)
    i = np.flatnonzero(front & (u >= 0) & (u < W) & (v >= 0) & (v < H))
    k = v[i].astype(np.int64) * W + u[i].astype(np.int64)
    keep = valid_flat[k]
    return i[keep], k[keep]


def _rotvec_matrix(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, (3,) rotation vector -> (3, 3); scipy's Rotation costs more per call
    than the rest of an ICP step on a few thousand points."""
    theta = float(np.sqrt(w @ w))
    if theta < 1e-12:
        return np.eye(3)
    x, y, z = w / theta
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)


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
    weights: np.ndarray | None = None,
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
        weights: (N,) non-negative weight of each source point's residual (all 1 by default).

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
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    if w.shape != (len(src),) or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError(f"weights must be {len(src)} finite non-negative numbers, got shape {w.shape}")
    # one row per coordinate (structure of arrays): the per-step work is row operations and
    # one-dimensional gathers, several times faster than fancy indexing of (N, 3) rows
    S = np.ascontiguousarray(src.T)
    H, W = ok.shape
    fx, fy, cx, cy = (float(x) / stride for x in intrinsics)
    # the target's points and normals, one row each, and a last, invalid cell that every
    # point outside the image is sent to (no bounds checks on the gathers)
    tgt = np.zeros((6, H * W + 1))
    tgt[:3, :-1], tgt[3:, :-1] = g.reshape(-1, 3).T, n.reshape(-1, 3).T
    ok_flat = np.append(ok.ravel(), False)

    def pairs(T: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Moved source (3, N), its offsets from the paired target points (3, N), their normals
        (3, N) and (N,) bool: paired within ``d``."""
        P = T[:3, :3] @ S + T[:3, 3:]
        front = P[2] > 1e-6
        iz = 1.0 / np.where(front, P[2], 1.0)
        u = np.rint(fx * P[0] * iz + cx)
        v = np.rint(fy * P[1] * iz + cy)
        inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        k = np.where(inside, v * W + u, H * W).astype(np.intp)
        Q = tgt.take(k, axis=1)
        D = P - Q[:3]
        use = ok_flat[k] & (np.einsum("ij,ij->j", D, D) < d * d)
        return P, D, Q[3:], use

    steps = 0
    for d in max_dists:
        for _ in range(max_iters):
            P, D, M, use = pairs(T, d)
            if np.count_nonzero(use) < 6:
                break
            steps += 1
            r = np.einsum("ij,ij->j", M, D)
            x, y, z = P
            nx, ny, nz = M
            J = np.stack([y * nz - z * ny, z * nx - x * nz, x * ny - y * nx, nx, ny, nz])  # dr/d(w, v)
            Jw = J * (w * use)
            A, b = Jw @ J.T, -(Jw @ r)
            try:
                step = np.linalg.solve(A, b)
            except np.linalg.LinAlgError:  # a degenerate view (one plane): least squares
                step = np.linalg.lstsq(A, b, rcond=None)[0]
            dT = np.eye(4)
            dT[:3, :3] = _rotvec_matrix(step[:3])
            dT[:3, 3] = step[3:]
            T = dT @ T
            if np.abs(step).sum() < tol:
                break
    _, D, M, use = pairs(T, max_dists[-1])
    n_use = int(np.count_nonzero(use))
    share = n_use / len(src) if len(src) else 0.0
    r = np.einsum("ij,ij->j", M, D)[use]
    rmse = float(np.sqrt(np.mean(r**2))) if n_use else float("inf")
    return IcpFit(T, share, rmse, steps)
