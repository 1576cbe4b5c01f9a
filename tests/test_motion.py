"""Registration of depth images (``catre.geometry.registration``) and the tracker's camera-motion
prediction (``catre.track.motion``, ``Tracker(motion=...)``)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import catre
from _refine_helpers import identity_model
from catre.data.camera import Intrinsics
from catre.data.depth import intrinsics_params
from catre.geometry.registration import grid_normals, icp_projective, voxel_downsample
from catre.geometry.rotations import geodesic_angle
from catre.track import Tracker
from catre.track.motion import (
    CameraMotion,
    _RayLookup,
    block_intrinsics,
    object_follows,
    scene_cloud,
    scene_target,
)

K = Intrinsics(320.0, 320.0, 160.0, 120.0, 320, 240)
#: the inside of a pyramid (four walls meeting ahead of the camera), camera frame of the first
#: view: n . x = d. Every wall faces the camera at about 45°: a view of one or two planes would
#: leave the motion along them free, walls seen edge-on pair badly by projection.
ROOM = [(np.array(n, float) / np.linalg.norm(n), d) for n, d in [
    ((1, 0, 1), 1.2), ((-1, 0, 1), 1.3), ((0, 1, 1), 1.0), ((0, -1, 1), 1.4),
]]  # fmt: skip


def _motion(deg: float, axis: tuple[float, float, float], shift: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(deg) * np.array(axis) / np.linalg.norm(axis)).as_matrix()
    T[:3, 3] = shift
    return T


def _render(T: np.ndarray | None = None, cube: tuple[np.ndarray, float] | None = None) -> np.ndarray:
    """Depth (metres) of the room (and an optional axis-aligned cube: centre, half side) seen by a
    camera that maps first-view points x to T x."""
    T = np.eye(4) if T is None else T
    v, u = np.mgrid[0 : K.height, 0 : K.width]
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, float)], -1)  # z = 1
    R, t = T[:3, :3], T[:3, 3]
    z = np.full(u.shape, np.inf)
    for n, d in ROOM:  # plane in the new frame: (R n) . x = d + (R n) . t
        n2 = R @ n
        with np.errstate(divide="ignore"):
            lam = (d + n2 @ t) / (rays @ n2)
        z = np.where((lam > 0) & (lam < z), lam, z)
    if cube is not None:  # slabs of the cube, in the first view's frame
        c, h = cube
        o = -R.T @ t  # camera centre in the first frame
        dirs = rays @ R  # R^T r per pixel
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (c - h - o) / dirs, (c + h - o) / dirs
        near = np.minimum(t0, t1).max(-1)
        far = np.maximum(t0, t1).min(-1)
        hit = (near <= far) & (near > 0)
        z = np.where(hit & (near < z), near, z)
    return np.where(np.isfinite(z), z, 0.0)


# ----------------------------------------------------------------------------- registration
@settings(max_examples=25, deadline=None)
@given(
    st.lists(st.tuples(*[st.floats(-1, 1)] * 3), min_size=1, max_size=60),
    st.floats(0.05, 0.5),
)
def test_voxel_downsample_keeps_one_mean_per_voxel(pts: list, voxel: float) -> None:
    p = np.array(pts)
    out = voxel_downsample(p, voxel)
    groups: dict[tuple, list] = {}  # voxel -> its points, voxels in the order of their first point
    for pt, key in zip(p, map(tuple, np.floor(p / voxel).astype(int)), strict=True):
        groups.setdefault(key, []).append(pt)
    np.testing.assert_allclose(out, [np.mean(g, axis=0) for g in groups.values()], atol=1e-9)


def test_voxel_downsample_bad_voxel() -> None:
    with pytest.raises(ValueError, match="voxel"):
        voxel_downsample(np.zeros((3, 3)), 0.0)


def test_voxel_downsample_of_a_cloud_too_wide_to_pack() -> None:
    # kilometres apart at a millimetre voxel: more voxels than one integer holds with the indices
    p = np.array([[0, 0, 0], [2e6, 2e6, 2e6], [1e-4, 0, 0], [2e6, 2e6, 2e6 + 1e-4], [0.5, 0, 0]])
    np.testing.assert_allclose(
        voxel_downsample(p, 1e-3), [[5e-5, 0, 0], [2e6, 2e6, 2e6 + 5e-5], [0.5, 0, 0]], atol=1e-9
    )


def test_grid_normals_are_the_walls_normals() -> None:
    z = _render()[::4, ::4]  # every 4th pixel, as the tracker's target
    fx, fy, cx, cy = intrinsics_params(K)
    v, u = np.mgrid[0 : K.height : 4, 0 : K.width : 4]
    g = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], -1)
    n, ok = grid_normals(g)
    assert ok.mean() > 0.8
    walls = np.stack([-w for w, _ in ROOM])  # each wall's normal towards the camera
    off = np.linalg.norm(n[ok][:, None] - walls[None], axis=-1).min(axis=1)
    assert np.mean(off < 1e-6) > 0.9  # all but the pixels where two walls meet
    assert np.all(np.einsum("ni,ni->n", n[ok], g[ok]) < 0)  # every normal faces the camera
    assert not ok[0].any() and not ok[:, -1].any()  # border pixels have no neighbours on one side


@pytest.mark.parametrize(
    ("deg", "axis", "shift"), [(1.0, (0, 1, 0), (0.005, 0, 0.002)), (3.0, (1, 2, 0.5), (-0.01, 0.004, 0.01))]
)
def test_projective_icp_recovers_a_camera_motion(deg: float, axis: tuple, shift: tuple) -> None:
    T = _motion(deg, axis, shift)
    prev = scene_cloud(_render(), K, 1.0)
    grid, normals, valid = scene_target(_render(T), K, 1.0)
    fit = icp_projective(prev, grid, normals, valid, block_intrinsics(K, 4), 1)
    assert np.degrees(geodesic_angle(fit.T[:3, :3], T[:3, :3])) < 0.02
    assert np.linalg.norm(fit.T[:3, 3] - T[:3, 3]) < 5e-4
    assert fit.inlier_share > 0.5 and fit.rmse < 1e-3  # pairs within 1 cm of a 4-pixel grid


def test_projective_icp_weights() -> None:
    T = _motion(1.0, (0, 1, 0), (0.005, 0, 0.002))
    prev = scene_cloud(_render(), K, 1.0)
    grid, normals, valid = scene_target(_render(T), K, 1.0)
    gi = block_intrinsics(K, 4)
    plain = icp_projective(prev, grid, normals, valid, gi, 1)
    ones = icp_projective(prev, grid, normals, valid, gi, 1, weights=np.ones(len(prev)))
    np.testing.assert_allclose(ones.T, plain.T, atol=1e-12)
    # points weighted 0 do not count: wrong points among them change nothing
    bad = np.concatenate([prev, prev[:50] + np.array([0.004, 0.0, 0.0])])
    w = np.concatenate([np.ones(len(prev)), np.zeros(50)])
    fit = icp_projective(bad, grid, normals, valid, gi, 1, weights=w)
    np.testing.assert_allclose(fit.T, plain.T, atol=1e-9)
    with pytest.raises(ValueError, match="weights"):
        icp_projective(prev, grid, normals, valid, gi, 1, weights=-np.ones(len(prev)))
    with pytest.raises(ValueError, match="weights"):
        icp_projective(prev, grid, normals, valid, gi, 1, weights=np.ones(3))


def test_projective_icp_bad_inputs() -> None:
    grid, normals, valid = scene_target(_render(), K, 1.0)
    gi = block_intrinsics(K, 4)
    with pytest.raises(ValueError, match="source"):
        icp_projective(np.zeros((4, 2)), grid, normals, valid, gi, 1)
    with pytest.raises(ValueError, match="normals"):
        icp_projective(np.zeros((4, 3)), grid, normals[:-1], valid, gi, 1)
    with pytest.raises(ValueError, match="max_dists"):
        icp_projective(np.zeros((4, 3)), grid, normals, valid, gi, 1, max_dists=(0.0,))


def test_scene_target_block_means_lie_on_the_walls() -> None:
    grid, _, valid = scene_target(_render(), K, 1.0)
    assert grid.shape == (K.height // 4, K.width // 4, 3) and valid.mean() > 0.8
    p = grid[valid]
    off = np.min([np.abs(p @ n - d) for n, d in ROOM], axis=0)  # distance to the nearest wall
    assert np.mean(off < 1e-4) > 0.95  # all but the blocks where two walls meet
    # each block mean projects to its own cell under block_intrinsics
    fx, fy, cx, cy = block_intrinsics(K, 4)
    v, u = np.nonzero(valid)
    np.testing.assert_allclose(fx * p[:, 0] / p[:, 2] + cx, u, atol=0.05)
    np.testing.assert_allclose(fy * p[:, 1] / p[:, 2] + cy, v, atol=0.05)


def test_scene_target_drops_blocks_on_a_depth_edge() -> None:
    z = np.full((K.height, K.width), 1.0)
    z[:, 162:] = 1.3  # a step inside the blocks of columns 160-163 (cell 40)
    z[:50, :] = 0.0  # rows 48-51: half of cell 12's pixels measured, 0-47 none
    z[51, :] = 0.0  # cell 12: less than half now
    grid, _, _ = scene_target(z, K, 1.0)
    has = grid[..., 2] > 0
    assert not has[:, 40].any() and has[13:, 39].all() and has[13:, 41].all()
    assert not has[:13].any()
    np.testing.assert_allclose(grid[13:, 39, 2], 1.0)
    np.testing.assert_allclose(grid[13:, 41, 2], 1.3)
    with pytest.raises(ValueError, match="stride"):
        scene_target(z, K, 1.0, stride=0)
    with pytest.raises(ValueError, match="stride"):
        scene_cloud(z, K, 1.0, stride=6)
    with pytest.raises(ValueError, match="stride"):
        block_intrinsics(K, 0)


# ----------------------------------------------------------------------------- camera motion
def test_camera_motion_needs_consecutive_frames() -> None:
    T = _motion(2.0, (0, 1, 0), (0.01, 0, 0))
    cm = CameraMotion()
    assert cm.update(0, _render(), K) is None  # nothing to compare with
    m = cm.update(1, _render(T), K)
    assert m is not None and m.ok and m.inlier_share > 0.9
    assert np.degrees(geodesic_angle(m.T[:3, :3], T[:3, :3])) < 0.02
    assert cm.update(3, _render(), K) is None  # frame 2 missing
    cm.reset()
    assert cm.update(4, _render(), K) is None
    # a jump far beyond a frame's motion is not trusted
    far = cm.update(5, _render(_motion(25.0, (0, 1, 0), (0, 0, 0))), K)
    assert far is not None and not far.ok
    with pytest.raises(ValueError, match="max_dists"):
        CameraMotion(max_dists=())
    with pytest.raises(ValueError, match="source_stride"):
        CameraMotion(source_stride=6)
    with pytest.raises(ValueError, match="target_stride"):
        CameraMotion(target_stride=0)
    with pytest.raises(ValueError, match="max_iters"):
        CameraMotion(max_iters=0)


def test_camera_motion_starts_from_the_last_motion() -> None:
    # a steady motion: the third frame's registration starts from the second's estimate
    T = _motion(1.5, (0.2, 1, 0), (0.008, 0.002, 0))
    fits = {}
    for predict in (True, False):
        cm = CameraMotion(predict=predict)
        cm.update(0, _render(), K, 1.0)
        cm.update(1, _render(T), K, 1.0)
        fits[predict] = cm.update(2, _render(T @ T), K, 1.0)
    for m in fits.values():
        assert m is not None and m.ok
        assert np.degrees(geodesic_angle(m.T[:3, :3], T[:3, :3])) < 0.02
        assert np.linalg.norm(m.T[:3, 3] - T[:3, 3]) < 5e-4


def test_object_follows_the_camera_only_when_static() -> None:
    T = _motion(4.0, (0, 1, 0), (0.02, 0, 0))
    g = np.random.default_rng(0)
    pts = g.uniform(-0.05, 0.05, (600, 3)) * [1, 1, 0.2] + [0.1, 0, 0.8]  # a slab of an object
    moved = pts @ T[:3, :3].T + T[:3, 3]
    assert object_follows(pts, moved, T)  # static in the scene: it moved with the camera
    assert not object_follows(pts, pts, T)  # held in front of the camera: it did not
    assert not object_follows(pts[:0], moved, T)
    assert not object_follows(pts, moved[:0], T)
    assert not object_follows(pts, -moved, T)  # behind the camera: seen on no ray
    with pytest.raises(ValueError, match="cur_points"):
        object_follows(pts, moved[:, :2], T)
    with pytest.raises(ValueError, match="prev_points"):
        object_follows(pts.ravel(), moved, T)
    with pytest.raises(ValueError, match="T"):
        object_follows(pts, moved, T[:3])
    with pytest.raises(ValueError, match="cur_points"):
        object_follows(pts, np.concatenate([moved, [[np.nan, 0.0, 1.0]]]), T)
    with pytest.raises(ValueError, match="prev_points"):
        object_follows(np.concatenate([pts, [[0.0, np.inf, 1.0]]]), moved, T)


def test_object_follows_on_depth_images() -> None:
    # a cube on the floor of the room, its pixels back-projected as the tracker does
    c, h = np.array([0.1, 0.3, 1.2]), 0.08
    T = _motion(2.0, (0, 1, 0), (0.01, 0.0, 0.0))
    depth0 = _render(cube=(c, h))
    prev = _cloud(depth0, _cube_mask(depth0, np.eye(4), c, h))
    static = _render(T, cube=(c, h))
    cur = _cloud(static, _cube_mask(static, T, c, h))
    assert object_follows(prev, cur, T)
    # the cube carried with the camera: in the camera frame it stays where it was
    c_held = T[:3, :3].T @ (c - T[:3, 3])  # = T^-1 c: the same camera-frame position afterwards
    held = _render(T, cube=(c_held, h))
    assert not object_follows(prev, _cloud(held, _cube_mask(held, T, c_held, h)), T)
    # a cloud on a line (one pixel row) gets a cell row, not a square of cells
    line = cur[:1] + np.linspace(0.0, 0.05, 400)[:, None] * np.array([1.0, 0.0, 0.0])
    look = _RayLookup(line)
    assert look.W * look.H <= 3 * len(line) + 2
    assert object_follows(line, line, np.eye(4))


def test_tracker_moves_the_previous_estimate_by_the_camera_motion() -> None:
    # a cube on the floor of the room; the camera turns 2° and shifts 1 cm between the frames
    c, h = np.array([0.1, 0.3, 1.2]), 0.08
    T = _motion(2.0, (0, 1, 0), (0.01, 0.0, 0.0))
    depth0, depth1 = _render(cube=(c, h)), _render(T, cube=(c, h))
    mask0 = _cube_mask(depth0, np.eye(4), c, h)
    mask1 = _cube_mask(depth1, T, c, h)
    pose = (np.eye(3), c, np.full(3, 2 * h))
    ref = catre.Refiner(identity_model())  # keeps its init: the init is what the tracker predicted
    updates = {}
    for motion in ("camera", "none"):
        tr = Tracker(ref, iters=1, motion=motion)
        tr.step(0, depth0, K, {1: mask0}, {1: "can"}, {1: pose}, depth_scale=1.0)
        updates[motion] = tr.step(1, depth1, K, {1: mask1}, depth_scale=1.0)[1]
    cam, none = updates["camera"], updates["none"]
    assert cam.status == "tracked" and cam.predicted and not none.predicted
    truth_R, truth_t = T[:3, :3], T[:3, :3] @ c + T[:3, 3]
    assert np.degrees(geodesic_angle(cam.init[0], truth_R)) < 0.05
    assert np.linalg.norm(cam.init[1] - truth_t) < 1e-3
    np.testing.assert_allclose(none.init[1], c)  # the paper's protocol: the previous estimate as is
    with pytest.raises(ValueError, match="motion"):
        Tracker(ref, motion="imu")  # type: ignore[arg-type]


def _cloud(depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The masked pixels' points (float32, as catre.data.depth.backproject_metres gives them)."""
    fx, fy, cx, cy = intrinsics_params(K)
    v, u = np.nonzero(mask)
    z = depth[v, u]
    return np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], -1).astype(np.float32)


def _cube_mask(depth: np.ndarray, T: np.ndarray, c: np.ndarray, h: float) -> np.ndarray:
    """Pixels whose depth point lies on the cube (first-view frame: ``T^-1`` of the camera point)."""
    fx, fy, cx, cy = intrinsics_params(K)
    v, u = np.mgrid[0 : K.height, 0 : K.width]
    p = np.stack([(u - cx) * depth / fx, (v - cy) * depth / fy, depth], -1)
    q = (p - T[:3, 3]) @ T[:3, :3]  # back to the first view's frame
    return (depth > 0) & np.all(np.abs(q - c) < h + 1e-6, axis=-1)
