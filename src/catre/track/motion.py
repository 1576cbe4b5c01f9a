"""Predict each tracked object's pose in the next frame from the camera's motion (ego-motion).

CATRE refines a pose it is given; in a tracker that is the previous frame's estimate. When the
camera moves around a static object, the object turns in the camera frame, and a network that
does not correct a turn about the object's up axis (MODEL_CARD.md, "Rotation about the up axis")
then trails the object frame after frame. The camera's own motion between two frames is
measurable without any model: the whole depth image (table, walls, other objects) of the
previous frame is registered onto the current one by point-to-plane ICP
(:func:`catre.geometry.registration.icp_projective`), and ``T`` moves every static object's
pose, ``R <- T_R R``, ``t <- T_R t + T_t``, before the refinement.

Objects that move on their own do not follow the camera's motion. Each object's own depth decides:
the prediction is used only when it brings the object's previous points (moved by ``T``) closer to
its current ones than leaving them in place does (:func:`object_follows`). The prediction is also
dropped when the registration is not trusted (too few inliers, a step beyond the limits).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..data.camera import Intrinsics
from ..data.depth import depth_metres, intrinsics_params
from ..geometry.registration import grid_normals, icp_projective, project_pairs, voxel_downsample
from ..geometry.rotations import geodesic_angle

__all__ = ["CameraMotion", "MotionEstimate", "object_follows", "scene_cloud", "scene_target"]

#: The previous frame is registered as a cloud of one point per 1 cm voxel (about ten thousand
#: points for a table-top view) onto the current frame's every 4th pixel. A coarser cloud keeps
#: fewer points on the objects, which pin down the motion along the table (measured on the
#: synthetic sequences, mean error per frame and scene: 0.02-0.38 deg with 1 cm, 0.04-0.45 deg
#: with 1.5 cm, for a true turn of about 0.5 deg). The
#: current frame is not voxelised: two clouds averaged on the same camera-fixed grid look alike
#: when left in place, which biases the registration towards no motion.
SOURCE_VOXEL = 0.01
TARGET_STRIDE = 4
#: voxel of an object's previous points, for :func:`object_follows`.
OBJECT_VOXEL = 0.004


def _grid(z: np.ndarray, intr: tuple[float, float, float, float], stride: int) -> np.ndarray:
    fx, fy, cx, cy = intr
    v, u = np.mgrid[0 : z.shape[0] : stride, 0 : z.shape[1] : stride]
    zz = z[v, u]
    return np.stack([(u - cx) * zz / fx, (v - cy) * zz / fy, zz], axis=-1)


def scene_cloud(
    depth: np.ndarray, K: np.ndarray | Intrinsics, depth_scale: float = 1000.0, voxel: float = SOURCE_VOXEL
) -> np.ndarray:
    """The depth image as a voxel-down-sampled cloud (every 2nd pixel): ``(H, W)`` -> ``(M, 3)`` m."""
    return _scene_cloud(depth_metres(depth, depth_scale), intrinsics_params(K), voxel)


def _scene_cloud(z: np.ndarray, intr: tuple[float, float, float, float], voxel: float) -> np.ndarray:
    g = _grid(z, intr, 2)
    return voxel_downsample(g[g[..., 2] > 0], voxel)


def scene_target(
    depth: np.ndarray, K: np.ndarray | Intrinsics, depth_scale: float = 1000.0, stride: int = TARGET_STRIDE
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every ``stride``-th pixel of the depth image as an organised cloud: ``(H', W', 3)`` points,
    their ``(H', W', 3)`` normals and ``(H', W')`` bool where both exist (:func:`grid_normals`)."""
    return _scene_target(depth_metres(depth, depth_scale), intrinsics_params(K), stride)


def _scene_target(
    z: np.ndarray, intr: tuple[float, float, float, float], stride: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    g = _grid(z, intr, stride)
    n, ok = grid_normals(g)
    return g, n, ok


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
        voxel: voxel of the previous frame's cloud (metres).
        max_dists: ICP distance thresholds (metres), coarse to fine; each stage starts from the
            last one's transform.
        min_inliers: a registration leaving less of the previous cloud within ``max_dists[0]`` of
            the current one is not trusted.
        max_rot_deg, max_trans: a larger frame-to-frame motion is not trusted (a registration that
            slid, or frames that are not consecutive).
        max_iters: ICP steps per stage at most (on the synthetic sequences 5, 8 and 15 steps
            leave the same error).
    """

    def __init__(
        self,
        voxel: float = SOURCE_VOXEL,
        max_dists: tuple[float, ...] = (0.03, 0.01),
        min_inliers: float = 0.5,
        max_rot_deg: float = 15.0,
        max_trans: float = 0.1,
        max_iters: int = 8,
    ) -> None:
        if not max_dists or any(not d > 0 for d in max_dists):
            raise ValueError(f"max_dists must be positive distances, got {max_dists}")
        if not 0 <= min_inliers <= 1:
            raise ValueError(f"min_inliers must be in [0, 1], got {min_inliers}")
        self.voxel = float(voxel)
        self.max_dists = tuple(float(d) for d in max_dists)
        self.min_inliers = float(min_inliers)
        self.max_rot_deg = float(max_rot_deg)
        self.max_trans = float(max_trans)
        self.max_iters = int(max_iters)
        self._prev: np.ndarray | None = None
        self._prev_frame: int | None = None

    def reset(self) -> None:
        """Forget the previous frame."""
        self._prev, self._prev_frame = None, None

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
        z, intr = depth_metres(depth, depth_scale), intrinsics_params(K)  # once for both clouds
        prev, consecutive = self._prev, self._prev_frame == int(frame) - 1
        self._prev, self._prev_frame = _scene_cloud(z, intr, self.voxel), int(frame)
        if prev is None or not consecutive:
            return None
        grid, normals, valid = _scene_target(z, intr, TARGET_STRIDE)
        if valid.sum() < 100 or len(prev) < 100:
            return MotionEstimate(np.eye(4), 0.0, np.inf, False)
        fit = icp_projective(
            prev, grid, normals, valid, intr, TARGET_STRIDE, self.max_dists, max_iters=self.max_iters
        )
        T = fit.T
        angle = float(np.degrees(geodesic_angle(T[:3, :3], np.eye(3))))
        # trust is judged against every pixel with depth (far surfaces seen at a grazing angle
        # have no normal) at the coarse distance
        moved = prev @ T[:3, :3].T + T[:3, 3]
        i, _, _ = project_pairs(moved, grid, grid[..., 2] > 0, intr, TARGET_STRIDE, self.max_dists[0])
        share = len(i) / len(prev)
        ok = (
            share >= self.min_inliers
            and angle <= self.max_rot_deg
            and float(np.linalg.norm(T[:3, 3])) <= self.max_trans
        )
        return MotionEstimate(T, share, fit.rmse, bool(ok))


def object_follows(prev_points: np.ndarray, cur_points: np.ndarray, T: np.ndarray) -> bool:
    """Does an object's depth follow the camera's motion ``T``?

    Args:
        prev_points: (N, 3) the object's points in the previous frame (camera frame).
        cur_points: (M, 3) its points in the current frame.
        T: (4, 4) the camera's motion (previous -> current camera frame).

    Returns:
        True when ``prev_points`` moved by ``T`` lie closer to ``cur_points`` (median distance)
        than ``prev_points`` left in place: the object is static in the scene.
    """
    if len(prev_points) == 0 or len(cur_points) == 0:
        return False
    prev = np.asarray(prev_points, np.float64)
    # an unbalanced tree builds twice as fast and answers the same exact nearest neighbours
    tree = cKDTree(np.asarray(cur_points, np.float64), balanced_tree=False, compact_nodes=False)
    moved = np.median(tree.query(prev @ T[:3, :3].T + T[:3, 3])[0])
    still = np.median(tree.query(prev)[0])
    return bool(moved <= still)
