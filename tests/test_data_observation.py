"""Depth loading / back-projection and observed-point sampling (DESIGN.md §2)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from catre.data.camera import CAMERA25, REAL275, Intrinsics
from catre.data.depth import backproject, backproject_pixels, load_depth
from catre.data.observation import (
    FailReason,
    ObservationError,
    ball_filter,
    ball_mask,
    observe_frame,
    observe_object,
    sample_points,
)

H, W = 48, 64
SMALL = Intrinsics(60.0, 58.0, 31.5, 23.25, width=W, height=H)


def plane_depth_m() -> np.ndarray:
    """A tilted plane z = 0.5 + 0.002 u + 0.003 v (metres), (H, W) float64."""
    v, u = np.mgrid[0:H, 0:W]
    return 0.5 + 0.002 * u + 0.003 * v


# --------------------------------------------------------------------------- back-projection


def test_backproject_plane_matches_analytic_points_pixel_exact():
    z = plane_depth_m()
    pts, pix = backproject_pixels(z, SMALL.K)
    assert pts.dtype == np.float32 and pts.shape == (H * W, 3)
    v, u = pix[:, 0], pix[:, 1]
    zz = 0.5 + 0.002 * u + 0.003 * v
    expected = np.stack([(u - SMALL.cx) * zz / SMALL.fx, (v - SMALL.cy) * zz / SMALL.fy, zz], axis=-1)
    np.testing.assert_allclose(pts, expected, rtol=1e-6, atol=1e-7)
    # row-major order: pixel (v, u) = divmod(index, W)
    np.testing.assert_array_equal(pix, np.stack(np.divmod(np.arange(H * W), W), axis=-1))


def test_uint16_and_float_depth_are_equivalent():
    mm = np.round(plane_depth_m() * 1000).astype(np.uint16)
    mm[::7, ::5] = 0  # holes
    a = backproject(mm, REAL275.K)
    b = backproject(mm.astype(np.float64) / 1000.0, REAL275.K, depth_scale=123.0)  # scale ignored
    c = backproject(mm, Intrinsics.from_matrix(REAL275.K, width=W, height=H))  # Intrinsics accepted as K
    assert len(a) == int((mm > 0).sum())
    np.testing.assert_allclose(a, b, rtol=1e-6)
    np.testing.assert_array_equal(a, c)
    # a custom scale: tenths of a millimetre
    d = backproject((mm.astype(np.uint32) * 10).astype(np.uint32), REAL275.K, depth_scale=10000.0)
    np.testing.assert_allclose(a, d, rtol=1e-6)


def test_backproject_skips_zero_depth_and_applies_mask():
    z = plane_depth_m()
    z[10, 20] = 0.0
    mask = np.zeros((H, W), dtype=np.uint8)
    mask[5:15, 15:25] = 3  # integer masks: nonzero = inside
    pts, pix = backproject_pixels(z, SMALL.K, mask)
    assert len(pts) == 10 * 10 - 1
    assert not np.any((pix[:, 0] == 10) & (pix[:, 1] == 20))
    assert np.all(mask[pix[:, 0], pix[:, 1]] > 0)
    np.testing.assert_array_equal(backproject(z, SMALL.K, mask.astype(bool)), pts)


@given(st.integers(0, 2**32 - 1), st.sampled_from(["empty", "pixel", "blob", "edges", "scattered", "all"]))
@settings(max_examples=60, deadline=None)
def test_backproject_in_the_mask_box_equals_the_whole_image_scan(seed, kind):
    # backproject_metres scans only the mask's bounding box: the same points, pixels and order as
    # the plain row-major scan of the whole image, for any mask
    rng = np.random.default_rng(seed)
    z = plane_depth_m()
    z[rng.random((H, W)) < 0.2] = 0.0  # holes, also inside the masks
    mask = np.zeros((H, W), bool)
    if kind == "pixel":
        mask[rng.integers(H), rng.integers(W)] = True
    elif kind == "blob":
        v0, u0 = rng.integers(0, H - 1), rng.integers(0, W - 1)
        mask[v0 : v0 + rng.integers(1, H), u0 : u0 + rng.integers(1, W)] = True
    elif kind == "edges":  # the box spans the whole image
        mask[0, rng.integers(W)] = mask[H - 1, rng.integers(W)] = True
        mask[rng.integers(H), 0] = mask[rng.integers(H), W - 1] = True
    elif kind == "scattered":
        mask = rng.random((H, W)) < 0.05
    elif kind == "all":
        mask[:] = True
    pts, pix = backproject_pixels(z, SMALL.K, mask, depth_scale=1.0)
    v, u = np.nonzero((z > 0) & mask)
    zz = z[v, u]
    ref = np.stack([(u - SMALL.cx) * zz / SMALL.fx, (v - SMALL.cy) * zz / SMALL.fy, zz], axis=-1)
    np.testing.assert_array_equal(pts, ref.astype(np.float32))
    np.testing.assert_array_equal(pix, np.stack([v, u], axis=-1))
    assert pts.shape == (len(v), 3) and pix.dtype == np.int64 and pts.dtype == np.float32


@given(
    st.integers(0, H - 1),
    st.integers(0, W - 1),
    st.floats(0.05, 10.0, allow_nan=False),
)
@settings(max_examples=50, deadline=None)
def test_backproject_then_project_returns_the_pixel(v, u, z):
    depth = np.zeros((H, W))
    depth[v, u] = z
    pts = backproject(depth, CAMERA25.K)
    assert pts.shape == (1, 3)
    np.testing.assert_allclose(CAMERA25.project(pts.astype(np.float64))[0], [u, v], atol=1e-3)
    assert pts[0, 2] == pytest.approx(z, rel=1e-6)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_backproject_rejects_nan_inf(bad):
    z = plane_depth_m()
    z[3, 4] = bad
    with pytest.raises(ValueError, match="depth"):
        backproject(z, SMALL.K)


def test_backproject_validates_arguments():
    z = plane_depth_m()
    with pytest.raises(ValueError, match="mask"):
        backproject(z, SMALL.K, np.ones((H, W + 1), bool))
    with pytest.raises(ValueError, match="mask"):
        backproject(z, SMALL.K, np.ones((H, W), np.float32))
    with pytest.raises(ValueError, match="K"):
        backproject(z, np.eye(4))
    with pytest.raises(ValueError, match="K"):
        backproject(z, np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="depth"):
        backproject(z[None], SMALL.K)
    with pytest.raises(ValueError, match="depth"):
        backproject(-z, SMALL.K)
    with pytest.raises(ValueError, match="depth_scale"):
        backproject(np.ones((H, W), np.uint16), SMALL.K, depth_scale=0.0)


# --------------------------------------------------------------------------- load_depth


def test_load_depth_16bit_roundtrip(tmp_path):
    mm = np.round(plane_depth_m() * 1000).astype(np.uint16)
    mm[0, 0] = 65535
    p = tmp_path / "0000_depth.png"
    Image.fromarray(mm).save(p)
    out = load_depth(p)
    assert out.dtype == np.uint16
    np.testing.assert_array_equal(out, mm)


def test_load_depth_nocs_three_channel_encoding(tmp_path):
    mm = np.round(plane_depth_m() * 1000).astype(np.uint16) + 300
    # NOCS (OpenCV, BGR) decodes ch1*256 + ch2, i.e. G high byte, R low byte.
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 1] = mm >> 8
    rgb[..., 0] = mm & 0xFF
    rgb[..., 2] = 77  # B is ignored
    p = tmp_path / "0000_depth.png"
    Image.fromarray(rgb).save(p)
    np.testing.assert_array_equal(load_depth(p), mm)


def test_load_depth_errors_name_the_file(tmp_path):
    missing = tmp_path / "nope_depth.png"
    with pytest.raises(FileNotFoundError, match=r"nope_depth\.png"):
        load_depth(missing)
    corrupt = tmp_path / "corrupt_depth.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\nnot really a png")
    with pytest.raises(ValueError, match=r"corrupt_depth\.png"):
        load_depth(corrupt)
    eight = tmp_path / "eight_depth.png"
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(eight)
    with pytest.raises(ValueError, match=r"eight_depth\.png"):
        load_depth(eight)


# --------------------------------------------------------------------------- ball filter


def _line_points(dists):
    return np.stack([np.asarray(dists, float), np.zeros(len(dists)), np.zeros(len(dists))], axis=-1)


def test_ball_filter_keeps_points_within_ratio_times_diagonal():
    size = np.array([0.3, 0.4, 0.0])  # diagonal 0.5 -> radius 0.3
    pts = _line_points([0.0, 0.1, 0.29, 0.31, 1.0])
    out = ball_filter(pts, np.zeros(3), size)
    np.testing.assert_array_equal(out, pts[:3])


def test_ball_filter_grows_ratio_when_empty():
    size = np.array([0.3, 0.4, 0.0])
    pts = _line_points([0.35, 0.40, 0.5])  # none within 0.3; 0.3*1.2 = 0.36 keeps one
    keep, ratio = ball_mask(pts, np.zeros(3), size)
    np.testing.assert_array_equal(keep, [True, False, False])
    assert ratio == pytest.approx(0.6 * 1.2)
    # radius 0.5 * 0.6 * 1.2^k: k=2 gives 0.432 < 0.44, k=3 gives 0.518
    pts_far = _line_points([0.44])
    keep, ratio = ball_mask(pts_far, np.zeros(3), size)
    assert keep.all() and ratio == pytest.approx(0.6 * 1.2**3)


def test_ball_filter_bounded_retries_raise():
    size = np.array([0.3, 0.4, 0.0])
    pts = _line_points([100.0])
    with pytest.raises(ValueError, match="after 10 tries"):
        ball_filter(pts, np.zeros(3), size)
    with pytest.raises(ValueError, match="after 3 tries"):
        ball_filter(_line_points([0.44]), np.zeros(3), size, max_tries=3)
    assert len(ball_filter(_line_points([0.44]), np.zeros(3), size, max_tries=4)) == 1


def test_ball_filter_validates_arguments():
    pts = _line_points([0.1])
    with pytest.raises(ValueError, match="points"):
        ball_filter(np.zeros((0, 3)), np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="points"):
        ball_filter(np.zeros((4, 2)), np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="center"):
        ball_filter(pts, np.full(3, np.nan), np.ones(3))
    with pytest.raises(ValueError, match="size"):
        ball_filter(pts, np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="max_tries"):
        ball_filter(pts, np.zeros(3), np.ones(3), max_tries=0)


@given(
    st.integers(0, 2**32 - 1),
    st.floats(0.01, 1.0),
    st.floats(0.0, 3.0),
)
@settings(max_examples=40, deadline=None)
def test_ball_filter_property_nonempty_and_inside(seed, diag_scale, offset):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(50, 3)) * 0.1
    center = np.array([offset, 0.0, 0.0])
    size = np.array([1.0, 1.0, 1.0]) * diag_scale
    keep, ratio = ball_mask(pts, center, size, max_tries=60)
    assert keep.any()
    d = np.linalg.norm(pts - center, axis=1)
    r = ratio * np.linalg.norm(size)
    assert np.all(d[keep] <= r) and np.all(d[~keep] > r)
    # the ratio is the first one of the growth sequence that keeps something
    if ratio > 0.6 + 1e-12:
        assert not np.any(d <= ratio / 1.2 * np.linalg.norm(size))


# --------------------------------------------------------------------------- sampling


def test_sample_points_without_replacement_when_enough():
    pts = np.arange(300, dtype=float).reshape(100, 3)
    out = sample_points(pts, 64, np.random.default_rng(0))
    assert out.shape == (64, 3)
    assert len(np.unique(out[:, 0])) == 64
    assert set(out[:, 0]) <= set(pts[:, 0])
    full = sample_points(pts, 100, 1)
    assert sorted(full[:, 0]) == sorted(pts[:, 0])


def test_sample_points_with_replacement_when_few():
    pts = np.arange(30, dtype=float).reshape(10, 3)
    out = sample_points(pts, 1024, 0)
    assert out.shape == (1024, 3)
    assert set(out[:, 0]) == set(pts[:, 0])  # every available point is used


@given(st.integers(0, 2**32 - 1), st.integers(1, 40), st.integers(1, 80))
@settings(max_examples=40, deadline=None)
def test_sample_points_deterministic_per_seed(seed, N, n):
    pts = np.random.default_rng(1).normal(size=(N, 3))
    a = sample_points(pts, n, np.random.default_rng(seed))
    b = sample_points(pts, n, seed)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (n, 3)


def test_sample_points_differs_across_seeds_and_rejects_empty():
    pts = np.random.default_rng(1).normal(size=(500, 3))
    assert not np.array_equal(sample_points(pts, 100, 0), sample_points(pts, 100, 1))
    with pytest.raises(ValueError, match="empty"):
        sample_points(np.zeros((0, 3)), 10, 0)
    with pytest.raises(ValueError, match="n must"):
        sample_points(pts, 0, 0)


# --------------------------------------------------------------------------- observe


def _scene():
    """Depth (uint16 mm) with a fronto-parallel patch at 0.6 m and background at 2 m; label image."""
    depth = np.full((H, W), 2000, np.uint16)
    depth[10:30, 10:30] = 600
    label = np.full((H, W), 255, np.uint8)
    label[8:32, 8:32] = 1  # mask bleeds onto the background: the ball must remove that
    label[35:45, 40:60] = 2
    depth[35:45, 40:60] = 0  # object 2 has no depth at all
    pts = backproject(depth, SMALL.K, label == 1)
    patch = pts[np.isclose(pts[:, 2], 0.6)]
    t = patch.mean(axis=0)
    return depth, label, t, np.array([0.2, 0.2, 0.1])


def test_observe_object_ball_removes_background_bleed():
    depth, label, t, s = _scene()
    obs = observe_object(depth, SMALL.K, label == 1, t, s, n_points=256, rng=0)
    assert obs.points.shape == (256, 3) and obs.points.dtype == np.float32
    assert obs.n_backprojected == 24 * 24 and obs.n_valid == 20 * 20
    assert obs.ball_ratio == pytest.approx(0.6)
    np.testing.assert_allclose(obs.points[:, 2], 0.6, rtol=1e-6)
    no_ball = observe_object(depth, SMALL.K, label == 1, t, s, n_points=256, rng=0, ball=False)
    assert no_ball.n_valid == 24 * 24 and np.isnan(no_ball.ball_ratio)
    assert np.any(no_ball.points[:, 2] > 1.0)


def test_observe_object_errors():
    depth, label, t, s = _scene()
    with pytest.raises(ValueError, match="mask has no pixels"):
        observe_object(depth, SMALL.K, label == 7, t, s)
    with pytest.raises(ValueError, match="depth is zero"):
        observe_object(depth, SMALL.K, label == 2, t, s)
    with pytest.raises(ValueError, match="no point within"):
        observe_object(depth, SMALL.K, label == 1, t + np.array([0, 0, 50.0]), s)
    with pytest.raises(ValueError, match="t_init"):
        observe_object(depth, SMALL.K, label == 1, np.zeros(2), s)
    with pytest.raises(ValueError, match="n_points"):
        observe_object(depth, SMALL.K, label == 1, t, s, n_points=0)


def test_observe_frame_reports_failures_per_object():
    depth, label, t, s = _scene()
    ts = np.stack([t, t, t])
    ss = np.stack([s, s, s])
    res = observe_frame(depth, SMALL.K, label, ts, ss, n_points=128, rng=3, instance_ids=[1, 2, 9])
    assert res.points.shape == (3, 128, 3)
    np.testing.assert_array_equal(res.ok, [True, False, False])
    assert res.errors[0] is None
    assert "depth is zero" in res.errors[1]
    assert "mask has no pixels" in res.errors[2]
    assert res.reasons == [None, FailReason.NO_DEPTH, FailReason.EMPTY_MASK]
    np.testing.assert_array_equal(res.n_valid, [400, 0, 0])
    assert not res.points[1:].any()
    with pytest.raises(ValueError, match=r"object 1: .*object 2: "):
        res.raise_if_failed()
    # same result from a (B, H, W) mask stack and the same seed; single object == observe_object
    stack = np.stack([label == i for i in (1, 2, 9)])
    res2 = observe_frame(depth, SMALL.K, stack, ts, ss, n_points=128, rng=3)
    np.testing.assert_array_equal(res.points, res2.points)
    single = observe_object(depth, SMALL.K, label == 1, t, s, n_points=128, rng=3)
    np.testing.assert_array_equal(res.points[0], single.points)


def test_failure_reasons_are_typed():
    depth, label, t, s = _scene()
    far = t + np.array([0, 0, 50.0])
    with pytest.raises(ObservationError) as info:
        observe_object(depth, SMALL.K, label == 1, far, s)
    assert info.value.reason is FailReason.NO_POINT_NEAR_INIT and "no point within" in str(info.value)
    # a bad init of one object fails that object only, typed, the message naming the argument
    ts = np.stack([t, far, np.full(3, np.nan)])
    res = observe_frame(depth, SMALL.K, label, ts, np.stack([s, s, s]), n_points=64, instance_ids=[1, 1, 1])
    assert res.reasons == [None, FailReason.NO_POINT_NEAR_INIT, FailReason.BAD_INIT]
    assert "t_init contains NaN" in res.errors[2]
    assert FailReason.DIVERGED == "diverged" and str(FailReason.NO_MASK) == "no_mask"
    import pickle

    back = pickle.loads(pickle.dumps(info.value))
    assert back.reason is FailReason.NO_POINT_NEAR_INIT and str(back) == str(info.value)


def test_observe_frame_frame_level_errors_raise():
    depth, label, t, s = _scene()
    ts, ss = t[None], s[None]
    with pytest.raises(ValueError, match="instance_ids"):
        observe_frame(depth, SMALL.K, label, ts, ss)
    with pytest.raises(ValueError, match="instance_ids"):
        observe_frame(depth, SMALL.K, (label == 1)[None], ts, ss, instance_ids=[1])
    with pytest.raises(ValueError, match="t_inits"):
        observe_frame(depth, SMALL.K, label, np.zeros((2, 3)), ss, instance_ids=[1])
    with pytest.raises(ValueError, match="masks"):
        observe_frame(depth, SMALL.K, label[:, :10], ts, ss, instance_ids=[1])
    with pytest.raises(ValueError, match="ratio"):
        observe_frame(depth, SMALL.K, label, ts, ss, instance_ids=[1], ball_ratio=-1.0)


def test_intrinsics_of_another_image_size_are_refused_naming_K():
    depth = np.full((H, W), 600, np.uint16)
    other = Intrinsics(60.0, 58.0, 31.5, 23.25, width=2 * W, height=2 * H)
    assert backproject(depth, SMALL).shape == (H * W, 3)
    assert backproject(depth, other.K).shape == (H * W, 3)  # a bare matrix has no image size
    with pytest.raises(
        ValueError, match=rf"^K is the camera of a {2 * W} x {2 * H} image, the depth image is"
    ):
        backproject(depth, other)
    masks = np.zeros((1, H, W), bool)
    masks[0, 10:30, 10:40] = True
    args = dict(t_inits=np.array([[0.0, 0.0, 0.6]]), s_inits=np.array([[0.1, 0.1, 0.1]]), n_points=64)
    assert observe_frame(depth, SMALL, masks, **args).ok.all()
    with pytest.raises(ValueError, match=r"^K is the camera of a 128 x 96 image, the depth image is 64 x 48"):
        observe_frame(depth, other, masks, **args)
