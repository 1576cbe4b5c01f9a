"""Predict each tracked object's pose in the next frame from the camera's motion (ego-motion).

CATRE refines a pose it is given; in a tracker that is the previous frame's estimate. When the
camera moves around a static object, the object turns in the camera frame, and a network that
does not correct a turn about the object's up axis (docs/experiments/up_axis_rotation.md)
then trails the object frame after frame. The camera's own motion between two frames is
measurable without any model: the whole depth image (table, walls, other objects) of the
previous frame is registered onto the current one by point-to-plane ICP
(:func:`catre.geometry.registration.icp_projective`), and ``T`` moves every static object's
pose, ``R <- T_R R``, ``t <- T_R t + T_t``, before the refinement.

Both frames enter as the means of ``TARGET_STRIDE`` x ``TARGET_STRIDE`` pixel blocks
(:func:`scene_target`; the previous frame as every second block that has a normal,
:func:`scene_cloud`): a block mean has a quarter of a pixel's depth noise, which the normals and
the point-to-plane residuals inherit, and costs a few additions per pixel, where the voxel
average it replaces sorted the cloud.

Objects that move on their own do not follow the camera's motion. Each object's own depth decides:
the prediction is used only when it brings the object's previous points (moved by ``T``) closer to
its current ones than leaving them in place does (:func:`object_follows`). The prediction is also
dropped when the registration is not trusted (too few inliers, a step beyond the limits).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..data.camera import Intrinsics
from ..data.depth import depth_metres, intrinsics_params
from ..geometry.registration import grid_normals, icp_projective, project_pairs
from ..geometry.rotations import geodesic_angle

__all__ = [
    "CameraMotion",
    "MotionEstimate",
    "block_intrinsics",
    "object_follows",
    "scene_cloud",
    "scene_target",
]

#: The current frame is registered as its ``TARGET_STRIDE`` x ``TARGET_STRIDE`` block means, the
#: previous one as every ``SOURCE_STRIDE // TARGET_STRIDE``-th of its own (scripts/bench_motion.py
#: measures the error against the synthetic sequences' true camera motion).
SOURCE_STRIDE = 8
TARGET_STRIDE = 4
#: a block whose depths spread more than this (standard deviation, metres) straddles a depth
#: edge: its mean would lie between the surfaces, so it has no point.
MAX_BLOCK_STD = 0.0075
#: a previous-frame point's weight is its depth to this power: a block's surface area grows
#: with its depth squared, so each part of the scene counts by its area (as in a voxel grid)
#: rather than by its pixels, which favour the objects near the camera (a higher power did not
#: carry over to held-out sequences)
DEPTH_WEIGHT = 2.0
#: voxel of an object's previous points, for :func:`object_follows`.
OBJECT_VOXEL = 0.004
#: object_follows compares at most this many of an object's previous points.
FOLLOW_POINTS = 1024


def block_intrinsics(
    K: np.ndarray | Intrinsics, stride: int = TARGET_STRIDE
) -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` of the grid of ``stride`` x ``stride`` block means (:func:`scene_target`).

    Args:
        K: (3, 3) camera matrix or :class:`~catre.data.camera.Intrinsics` of the full image.
        stride: the block side (pixels).

    Returns:
        The intrinsics under which a point projects to the grid cell of its block (cell ``(i, j)``
        is the block whose centre is pixel ``(stride j + (stride - 1) / 2, stride i + ...)``);
        :func:`~catre.geometry.registration.icp_projective` takes them with ``stride=1``.
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    return _block_intr(intrinsics_params(K), stride)


def _block_intr(intr: tuple[float, float, float, float], b: int) -> tuple[float, float, float, float]:
    fx, fy, cx, cy = intr
    o = (b - 1) / 2
    return fx / b, fy / b, (cx - o) / b, (cy - o) / b


def _block_sums(a: np.ndarray, b: int) -> np.ndarray:
    """(H, W) -> (H // b, W // b) sums of ``b`` x ``b`` blocks (partial blocks dropped), in ``a``'s
    dtype; slices added one at a time, several times faster than a reduction over reshaped axes."""
    H, W = (a.shape[0] // b) * b, (a.shape[1] // b) * b
    rows = a[0:H:b, :W].copy()
    for i in range(1, b):
        rows += a[i:H:b, :W]
    out = rows[:, 0::b].copy()
    for j in range(1, b):
        out += rows[:, j::b]
    return out


_RAYS: dict[tuple, np.ndarray] = {}


def _block_rays(shape: tuple[int, int], intr: tuple[float, float, float, float], b: int) -> np.ndarray:
    """(H // b, W // b, 2) ``((u - cx) / fx, (v - cy) / fy)`` of the block centres, cached per camera."""
    key = (shape[0] // b, shape[1] // b, intr, b)
    r = _RAYS.get(key)
    if r is None:
        fx, fy, cx, cy = _block_intr(intr, b)
        v, u = np.mgrid[0 : key[0], 0 : key[1]]
        r = np.stack([(u - cx) / fx, (v - cy) / fy], axis=-1)
        if len(_RAYS) >= 8:
            _RAYS.clear()
        _RAYS[key] = r
    return r


def _block_grid(z: np.ndarray, intr: tuple[float, float, float, float], b: int) -> np.ndarray:
    """(H, W) metres -> (H // b, W // b, 3) the blocks' mean points, zeros for blocks with less
    than half of their pixels measured or spread over a depth edge (``MAX_BLOCK_STD``)."""
    # counts in uint8 (a block has at most 15 x 15 = 225 pixels): summing bytes is the cheapest pass
    n = _block_sums((z > 0).view(np.uint8), b).astype(np.float64)
    s = _block_sums(z, b)
    q = _block_sums(z * z, b)
    nn = np.maximum(n, 1.0)
    mean = s / nn
    keep = (n >= b * b / 2) & (q / nn - mean * mean < MAX_BLOCK_STD**2)
    zz = np.where(keep, mean, 0.0)
    r = _block_rays(z.shape, intr, b)
    return np.stack([r[..., 0] * zz, r[..., 1] * zz, zz], axis=-1)


def scene_target(
    depth: np.ndarray, K: np.ndarray | Intrinsics, depth_scale: float = 1000.0, stride: int = TARGET_STRIDE
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The depth image as an organised cloud of ``stride`` x ``stride`` block means: ``(H, W)`` ->
    ``(H', W', 3)`` points (zeros where a block has none), their ``(H', W', 3)`` normals and
    ``(H', W')`` bool where both exist (:func:`grid_normals`); points project into it under
    :func:`block_intrinsics`."""
    if not 1 <= stride <= 15:
        raise ValueError(f"stride must be in [1, 15], got {stride}")
    return _scene_target(depth_metres(depth, depth_scale), intrinsics_params(K), stride)


def _scene_target(
    z: np.ndarray, intr: tuple[float, float, float, float], stride: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    g = _block_grid(z, intr, stride)
    n, ok = grid_normals(g)
    return g, n, ok


def scene_cloud(
    depth: np.ndarray, K: np.ndarray | Intrinsics, depth_scale: float = 1000.0, stride: int = SOURCE_STRIDE
) -> np.ndarray:
    """The previous frame as :class:`CameraMotion` registers it: ``(H, W)`` -> ``(M, 3)`` m, the
    points of :func:`scene_target` (``TARGET_STRIDE``) with a normal, every
    ``stride // TARGET_STRIDE``-th cell in each direction."""
    if stride < TARGET_STRIDE or stride % TARGET_STRIDE:
        raise ValueError(f"stride must be a multiple of TARGET_STRIDE={TARGET_STRIDE}, got {stride}")
    g, _, ok = scene_target(depth, K, depth_scale, TARGET_STRIDE)
    return _source(g, ok, stride // TARGET_STRIDE)


def _source(grid: np.ndarray, valid: np.ndarray, step: int) -> np.ndarray:
    return grid[::step, ::step][valid[::step, ::step]]


@dataclass(frozen=True)
class MotionEstimate:
    """The camera's motion from the previous frame to the current one.

    Attributes:
        T: (4, 4) maps points in the previous camera frame to the current camera frame.
        inlier_share: share of the previous cloud within the coarsest ICP distance of the current
            frame's points after the registration.
        rmse: point-to-plane residual (metres).
        ok: trusted (enough inliers, rotation and translation within the limits).
    """

    T: np.ndarray
    inlier_share: float
    rmse: float
    ok: bool


class CameraMotion:
    """Frame-to-frame camera motion of a depth stream (module doc).

    Args:
        max_dists: ICP distance thresholds (metres), coarse to fine; each stage starts from the
            last one's transform.
        min_inliers: a registration leaving less of the previous cloud within ``max_dists[0]`` of
            the current one is not trusted.
        max_rot_deg, max_trans: a larger frame-to-frame motion is not trusted (a registration that
            slid, or frames that are not consecutive).
        max_iters: ICP steps per stage at most.
        source_stride: the previous frame's cells: every ``source_stride // target_stride``-th
            block mean (a multiple of ``target_stride``).
        target_stride: the block side of both frames' block means (pixels).
        predict: start the registration from the last trusted motion (a camera moves smoothly:
            fewer steps to converge) instead of from no motion.
        tol: an ICP stage stops once a step moves less than this (radians + metres).
    """

    def __init__(
        self,
        max_dists: tuple[float, ...] = (0.03, 0.01),
        min_inliers: float = 0.5,
        max_rot_deg: float = 15.0,
        max_trans: float = 0.1,
        max_iters: int = 8,
        source_stride: int = SOURCE_STRIDE,
        target_stride: int = TARGET_STRIDE,
        predict: bool = True,
        tol: float = 1e-4,
    ) -> None:
        if not max_dists or any(not d > 0 for d in max_dists):
            raise ValueError(f"max_dists must be positive distances, got {max_dists}")
        if not 0 <= min_inliers <= 1:
            raise ValueError(f"min_inliers must be in [0, 1], got {min_inliers}")
        if max_iters < 1:
            raise ValueError(f"max_iters must be >= 1, got {max_iters}")
        if not tol >= 0:
            raise ValueError(f"tol must be >= 0, got {tol}")
        if not 1 <= target_stride <= 15:
            raise ValueError(f"target_stride must be in [1, 15], got {target_stride}")
        if source_stride < target_stride or source_stride % target_stride:
            raise ValueError(
                f"source_stride must be a multiple of target_stride={target_stride}, got {source_stride}"
            )
        self.max_dists = tuple(float(d) for d in max_dists)
        self.min_inliers = float(min_inliers)
        self.max_rot_deg = float(max_rot_deg)
        self.max_trans = float(max_trans)
        self.max_iters = int(max_iters)
        self.source_stride = int(source_stride)
        self.target_stride = int(target_stride)
        self.predict = bool(predict)
        self.tol = float(tol)
        self._prev: np.ndarray | None = None
        self._prev_frame: int | None = None
        self._last: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the previous frame."""
        self._prev, self._prev_frame, self._last = None, None, None

    def update(
        self, frame: int, depth: np.ndarray, K: np.ndarray | Intrinsics, depth_scale: float = 1000.0
    ) -> MotionEstimate | None:
        """Register the previous frame onto this one; remember this one.

        Args:
            frame: frame index; without the frame ``frame - 1`` before it there is no estimate.
            depth: (H, W) depth (uint16 in ``depth_scale`` units per metre, or float metres).
            K: (3, 3) camera matrix or :class:`~catre.data.camera.Intrinsics`.

        Returns:
            The :class:`MotionEstimate`, or None for the first frame (or after a gap).
        """
        z, intr = depth_metres(depth, depth_scale), intrinsics_params(K)
        b = self.target_stride
        grid, normals, valid = _scene_target(z, intr, b)  # this frame's target, the next one's source
        prev, consecutive = self._prev, self._prev_frame == int(frame) - 1
        self._prev, self._prev_frame = _source(grid, valid, self.source_stride // b), int(frame)
        last, self._last = self._last, None
        if prev is None or not consecutive:
            return None
        if valid.sum() < 100 or len(prev) < 100:
            return MotionEstimate(np.eye(4), 0.0, np.inf, False)
        gi = _block_intr(intr, b)
        T0 = last if self.predict else None
        fit = icp_projective(
            prev, grid, normals, valid, gi, 1, self.max_dists, T0, self.max_iters, self.tol,
            weights=prev[:, 2] ** DEPTH_WEIGHT,
        )  # fmt: skip
        T = fit.T
        angle = float(np.degrees(geodesic_angle(T[:3, :3], np.eye(3))))
        # trust is judged against every cell with depth (far surfaces seen at a grazing angle
        # have no normal) at the coarse distance
        moved = prev @ T[:3, :3].T + T[:3, 3]
        i, _, _ = project_pairs(moved, grid, grid[..., 2] > 0, gi, 1, self.max_dists[0])
        share = len(i) / len(prev)
        ok = (
            share >= self.min_inliers
            and angle <= self.max_rot_deg
            and float(np.linalg.norm(T[:3, 3])) <= self.max_trans
        )
        if ok:
            self._last = T
        return MotionEstimate(T, share, fit.rmse, bool(ok))


def object_follows(prev_points: np.ndarray, cur_points: np.ndarray, T: np.ndarray) -> bool:
    """Does an object's depth follow the camera's motion ``T``?

    Each of (at most ``FOLLOW_POINTS`` of) the previous points is moved by ``T`` and also left in
    place, and both copies are paired with the nearest current point seen on or beside their ray
    (:class:`_RayLookup`: the depth image rebuilt from ``cur_points``, no neighbour search). The
    comparison is per point (which copy lies closer), steadier than comparing two medians.

    Args:
        prev_points: (N, 3) the object's points in the previous frame (camera frame).
        cur_points: (M, 3) its points in the current frame, one per pixel (a back-projected depth
            image's).
        T: (4, 4) the camera's motion (previous -> current camera frame).

    Returns:
        True when at least half of the previous points that pair at all lie closer to
        ``cur_points`` moved by ``T`` than left in place: the object is static in the scene.
    """
    prev = np.asarray(prev_points, np.float64)
    cur = np.asarray(cur_points)  # float32 as the tracker's clouds: no copy of a large cloud
    Tm = np.asarray(T, np.float64)
    for name, a in (("prev_points", prev), ("cur_points", cur)):
        if a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    if Tm.shape != (4, 4) or not np.all(np.isfinite(Tm)):
        raise ValueError(f"T must be a finite (4, 4) transform, got shape {Tm.shape}")
    if len(prev) > FOLLOW_POINTS:  # evenly through the cloud
        prev = prev[np.linspace(0, len(prev) - 1, FOLLOW_POINTS).astype(np.intp)]
    if not np.all(np.isfinite(prev)):
        raise ValueError("prev_points contains NaN or inf")
    look = _RayLookup(cur)
    if look.empty or len(prev) == 0:
        return False
    d = look.distances(np.concatenate([prev @ Tm[:3, :3].T + Tm[:3, 3], prev]))
    moved, still = d[: len(prev)], d[len(prev) :]
    paired = np.isfinite(moved) | np.isfinite(still)
    return bool(paired.any() and 2 * np.count_nonzero((moved <= still) & paired) >= np.count_nonzero(paired))


class _RayLookup:
    """The points of a back-projected depth image, found again by their ray.

    The points' normalised image coordinates ``(x / z, y / z)`` are binned into square cells of
    the side at which the cloud's bounding box holds one point per cell: as large as a pixel at
    least, so no cell inside the object is empty, and a cell holds one of its points. A query
    pairs with the nearest of the points of the four cells around it (about the nearest point of
    the cloud, at a pixel's spacing); building costs a few passes over the points, with no
    intrinsics and no neighbour search.
    """

    def __init__(self, points: np.ndarray) -> None:
        p = points if points.dtype in (np.float32, np.float64) else points.astype(np.float64)
        if len(p) and not p[:, 2].min() > 1e-6:  # behind the camera: on no ray
            p = p[p[:, 2] > 1e-6]
        self.px, self.py, self.pz = p[:, 0], p[:, 1], p[:, 2]  # views: gathers of one coordinate
        self.empty = len(p) == 0
        if self.empty:
            return
        iz = 1.0 / self.pz
        a, b = self.px * iz, self.py * iz
        self.lo = (float(a.min()), float(b.min()))
        ra, rb = float(a.max()) - self.lo[0], float(b.max()) - self.lo[1]
        if not np.isfinite(ra + rb):  # NaN or inf anywhere reaches the extremes
            raise ValueError("cur_points contains NaN or inf")
        # at least the longer side / M: at most 3 M + 2 cells, also for a cloud on a line
        h = max(np.sqrt(ra * rb / len(p)), max(ra, rb) / len(p), 1e-9)
        self.inv_h = 1.0 / h
        self.W, self.H = int(ra * self.inv_h) + 1, int(rb * self.inv_h) + 1
        # a border of empty cells all round (every query's four cells exist) and, after the
        # rows, a block of them for queries off the image: no bounds checks per cell
        self.row = self.W + 2
        self.off = (self.H + 2) * self.row
        self.index = np.full(self.off + self.row + 2, -1, np.intp)
        self.near = np.array([[0], [1], [self.row], [self.row + 1]])
        i = ((a - self.lo[0]) * self.inv_h).astype(np.intp)  # non-negative: truncation floors
        j = ((b - self.lo[1]) * self.inv_h).astype(np.intp)
        cell = (np.minimum(j, self.H - 1) + 1) * self.row + np.minimum(i, self.W - 1) + 1
        self.index[cell] = np.arange(len(p))  # one point per cell, whichever

    def distances(self, q: np.ndarray) -> np.ndarray:
        """Distances of ``q: (N, 3)`` to their nearest points on or beside their rays (inf where
        there is none)."""
        x, y, z = q[:, 0], q[:, 1], q[:, 2]
        front = z > 1e-6
        iz = 1.0 / np.where(front, z, 1.0)
        # the lower of the two cells whose centres enclose the query, per direction
        i = np.floor((x * iz - self.lo[0]) * self.inv_h - 0.5)
        j = np.floor((y * iz - self.lo[1]) * self.inv_h - 0.5)
        ok = front & (i >= -1) & (i < self.W) & (j >= -1) & (j < self.H)
        base = np.where(ok, (j + 1) * self.row + i + 1, self.off).astype(np.intp)
        # (4, N): numpy reduces over a short last axis an order of magnitude slower
        k = self.index.take(base + self.near)
        d2 = (x - self.px.take(k)) ** 2 + (y - self.py.take(k)) ** 2 + (z - self.pz.take(k)) ** 2
        return np.sqrt(np.where(k >= 0, d2, np.inf).min(axis=0))
