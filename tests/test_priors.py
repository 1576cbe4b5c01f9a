"""Shape priors: mean-shape files, normalisation, box / axis / FPS priors, resolution (DESIGN.md §3, §8)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import catre.data.priors as priors_mod
from catre.data.priors import (
    axes_prior,
    box_prior,
    bundled_prior,
    fps_prior,
    load_mean_shapes,
    normalize_prior,
    resolve_prior,
)
from catre.geometry.symmetry import CATEGORIES


def _raw_shapes(seed: int = 0, m: int = 1024) -> np.ndarray:
    """(6, m, 3) un-normalised shapes with different extents and off-centre boxes, like SPD's."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(-1.0, 1.0, size=(6, m, 3))
    extents = rng.uniform(0.1, 0.4, size=(6, 1, 3))
    offsets = rng.uniform(-0.02, 0.02, size=(6, 1, 3))
    return base * extents + offsets


# --------------------------------------------------------------------------- mean-shape files


def test_load_shared_mean_shapes(shared_nocs):
    path = shared_nocs / "cr_normed_mean_model_points_spd.pkl"
    shapes = load_mean_shapes(path)
    assert tuple(shapes) == CATEGORIES
    with path.open("rb") as f:
        raw = pickle.load(f)
    for c, p in shapes.items():
        assert p.shape == (1024, 3) and p.dtype == np.float32
        # the reference file is already normalised: loading it changes nothing
        np.testing.assert_allclose(p, raw[c], atol=1e-6)
        np.testing.assert_allclose(np.abs(p).max(axis=0), 0.5, atol=1e-6)


def test_load_spd_npy_is_normalised_on_load(tmp_path):
    raw = _raw_shapes()
    path = tmp_path / "mean_points_emb.npy"
    np.save(path, raw.astype(np.float32))
    shapes = load_mean_shapes(path)
    assert tuple(shapes) == CATEGORIES
    for i, c in enumerate(CATEGORIES):
        p = shapes[c]
        assert p.shape == (1024, 3) and p.dtype == np.float32
        np.testing.assert_allclose(np.abs(p).max(axis=0), 0.5, atol=1e-6)
        # per-axis scaling only: the origin and the shape are kept
        scale = 2 * np.abs(raw[i]).max(axis=0)
        np.testing.assert_allclose(p * scale, raw[i], atol=1e-5)


def test_load_pickle_with_a_subset_of_categories(tmp_path):
    raw = _raw_shapes()
    path = tmp_path / "priors.pkl"
    with path.open("wb") as f:
        pickle.dump({"mug": raw[5], "bowl": raw[1].tolist()}, f, protocol=2)
    shapes = load_mean_shapes(path)
    assert list(shapes) == ["bowl", "mug"]
    np.testing.assert_allclose(shapes["mug"], normalize_prior(raw[5]), atol=1e-7)


def _dump(path, obj):
    with path.open("wb") as f:
        pickle.dump(obj, f)
    return path


def test_load_mean_shapes_malformed_files(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"missing\.pkl"):
        load_mean_shapes(tmp_path / "missing.pkl")
    bad_npy = tmp_path / "bad.npy"
    np.save(bad_npy, np.zeros((5, 1024, 3)))
    with pytest.raises(ValueError, match=r"bad\.npy.*\(6, M, 3\)"):
        load_mean_shapes(bad_npy)
    garbage = tmp_path / "garbage.npy"
    garbage.write_bytes(b"definitely not numpy")
    with pytest.raises(ValueError, match=r"garbage\.npy"):
        load_mean_shapes(garbage)
    garbage_pkl = tmp_path / "garbage.pkl"
    garbage_pkl.write_bytes(b"definitely not a pickle")
    with pytest.raises(ValueError, match=r"garbage\.pkl"):
        load_mean_shapes(garbage_pkl)
    with pytest.raises(ValueError, match="expected a dict"):
        load_mean_shapes(_dump(tmp_path / "list.pkl", [np.zeros((4, 3))]))
    with pytest.raises(ValueError, match=r"unknown categories.*'teapot'"):
        load_mean_shapes(_dump(tmp_path / "teapot.pkl", {"teapot": _raw_shapes()[0]}))
    with pytest.raises(ValueError, match=r"shape\.pkl \[can\].*\(M, 3\)"):
        load_mean_shapes(_dump(tmp_path / "shape.pkl", {"can": np.zeros((1024, 4))}))
    with pytest.raises(ValueError, match="empty"):
        load_mean_shapes(_dump(tmp_path / "empty.pkl", {}))
    with pytest.raises(ValueError, match=r"flat\.pkl \[can\]: .*flat"):
        load_mean_shapes(_dump(tmp_path / "flat.pkl", {"can": np.zeros((10, 3))}))


def test_load_npz_mean_shapes_and_its_errors(tmp_path):
    raw = _raw_shapes(3)
    good = tmp_path / "priors.npz"
    np.savez(good, **{c: raw[i] for i, c in enumerate(CATEGORIES[:2])})
    shapes = load_mean_shapes(good)
    assert list(shapes) == list(CATEGORIES[:2])
    np.testing.assert_allclose(shapes["bowl"], normalize_prior(raw[1]), atol=1e-6)
    with pytest.raises(ValueError, match=r"teapot\.npz: unknown categories.*'teapot'"):
        np.savez(tmp_path / "teapot.npz", teapot=raw[0])
        load_mean_shapes(tmp_path / "teapot.npz")
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip archive")
    with pytest.raises(ValueError, match=r"garbage\.npz"):
        load_mean_shapes(garbage)
    objects = tmp_path / "objects.npz"  # object arrays need pickles: refused, not run
    np.savez(objects, mug=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match=r"objects\.npz"):
        load_mean_shapes(objects)


# --------------------------------------------------------------------------- normalisation


@given(st.integers(0, 2**32 - 1), st.booleans())
@settings(max_examples=30, deadline=None)
def test_normalize_prior_side_one_and_idempotent(seed, center):
    raw = _raw_shapes(seed, m=64)
    p = normalize_prior(raw, center=center)
    assert p.shape == raw.shape and p.dtype == np.float32
    if center:
        np.testing.assert_allclose(p.max(axis=-2) - p.min(axis=-2), 1.0, atol=1e-6)
        np.testing.assert_allclose(p.max(axis=-2) + p.min(axis=-2), 0.0, atol=1e-6)
    else:
        np.testing.assert_allclose(np.abs(p).max(axis=-2), 0.5, atol=1e-6)
    np.testing.assert_allclose(normalize_prior(p, center=center), p, atol=1e-6)


def test_normalize_prior_rejects_bad_input():
    with pytest.raises(ValueError, match="points"):
        normalize_prior(np.zeros((10, 2)))
    with pytest.raises(ValueError, match="points"):
        normalize_prior(np.full((4, 3), np.nan))


# --------------------------------------------------------------------------- box / axes / fps


def test_box_and_axes_priors():
    box = box_prior()
    assert box.shape == (8, 3) and box.dtype == np.float32
    np.testing.assert_array_equal(np.abs(box), 0.5)
    assert len(np.unique(box, axis=0)) == 8
    axes = axes_prior()
    np.testing.assert_array_equal(axes, np.vstack([np.zeros(3), 0.5 * np.eye(3)]).astype(np.float32))
    np.testing.assert_array_equal(axes_prior(1.0)[1:], np.eye(3))


@given(st.integers(0, 2**32 - 1), st.integers(1, 200))
@settings(max_examples=30, deadline=None)
def test_fps_prior_is_a_subset_without_repeats(seed, n):
    pts = np.random.default_rng(seed).normal(size=(200, 3)).astype(np.float32)
    out = fps_prior(pts, n, seed=seed)
    assert out.shape == (n, 3) and out.dtype == np.float32
    # every output row is an input row, each at most once
    rows = {tuple(r) for r in pts}
    assert all(tuple(r) in rows for r in out)
    assert len(np.unique(out, axis=0)) == n
    np.testing.assert_array_equal(out, fps_prior(pts, n, seed=seed))


def test_fps_prior_spreads_points_and_validates():
    # a dense blob plus 8 far-away corners: FPS of 9 points must take all the corners
    rng = np.random.default_rng(0)
    pts = np.vstack([rng.normal(scale=0.01, size=(500, 3)), 10 * box_prior()])
    out = fps_prior(pts, 9, seed=0)
    assert np.sum(np.linalg.norm(out, axis=1) > 1) == 8
    with pytest.raises(ValueError, match="n must be"):
        fps_prior(pts, len(pts) + 1)
    with pytest.raises(ValueError, match="points"):
        fps_prior(np.zeros((5, 2)), 2)


# --------------------------------------------------------------------------- bundled / resolve


@pytest.fixture
def fake_bundle(monkeypatch):
    raw = normalize_prior(_raw_shapes(1))
    data = {c: raw[i] for i, c in enumerate(CATEGORIES)}
    monkeypatch.setattr(priors_mod, "_bundled", lambda: data)
    return data


def test_bundled_prior_absent_or_present():
    priors_mod._bundled.cache_clear()
    with pytest.raises(ValueError, match="unknown category 'teapot'"):
        bundled_prior("teapot")
    try:
        p = bundled_prior("mug")
    except FileNotFoundError as exc:
        assert "bundled priors not found" in str(exc)
    else:
        assert p.shape == (1024, 3) and p.dtype == np.float32


def test_bundled_prior_returns_copies(fake_bundle):
    p = bundled_prior("can")
    p[:] = 0
    np.testing.assert_array_equal(bundled_prior("can"), fake_bundle["can"])


def test_resolve_prior_arrays():
    pts = normalize_prior(_raw_shapes(2, m=1024)[0])
    out = resolve_prior(pts, 1024)
    assert out.shape == (1, 1024, 3) and out.dtype == np.float32
    np.testing.assert_array_equal(out[0], pts)
    # more points than wanted: FPS subset
    batch = normalize_prior(_raw_shapes(3, m=300)[:2])
    out = resolve_prior(batch, 128, seed=5)
    assert out.shape == (2, 128, 3)
    for b in range(2):
        rows = {tuple(r) for r in batch[b]}
        assert all(tuple(r) in rows for r in out[b])
    np.testing.assert_array_equal(out, resolve_prior(batch, 128, seed=5))
    # fewer points than wanted: every point kept, rest drawn with replacement
    out = resolve_prior(box_prior(), 20)
    assert out.shape == (1, 20, 3)
    assert len(np.unique(out[0], axis=0)) == 8
    with pytest.raises(ValueError, match="prior must have shape"):
        resolve_prior(np.zeros((2, 3, 4, 3)), 8)
    with pytest.raises(ValueError, match="NaN"):
        resolve_prior(np.full((8, 3), np.nan), 8)
    with pytest.raises(ValueError, match="n_points"):
        resolve_prior(box_prior(), 0)


def test_resolve_prior_category_names(fake_bundle):
    out = resolve_prior("mug", 1024)
    np.testing.assert_array_equal(out[0], fake_bundle["mug"])
    out = resolve_prior(["bottle", "laptop", "bottle"], 1024)
    assert out.shape == (3, 1024, 3)
    np.testing.assert_array_equal(out[2], fake_bundle["bottle"])
    np.testing.assert_array_equal(out[1], fake_bundle["laptop"])
    assert resolve_prior(("can", "bowl"), 256).shape == (2, 256, 3)
    with pytest.raises(ValueError, match=r"unknown categories \['chair', 'teapot'\]"):
        resolve_prior(["mug", "teapot", "chair"], 1024)
    with pytest.raises(ValueError, match="unknown category"):
        resolve_prior("teapot", 1024)
    with pytest.raises(ValueError, match="empty"):
        resolve_prior([], 1024)


def test_named_priors_are_resampled_once_per_bundle(fake_bundle, monkeypatch) -> None:
    calls: list[int] = []
    real = priors_mod._resample

    def counting(points, n, rng):
        calls.append(n)
        return real(points, n, rng)

    monkeypatch.setattr(priors_mod, "_resample", counting)
    a = resolve_prior(["mug", "can", "mug"], 128, seed=3)
    b = resolve_prior(["can", "mug"], 128, seed=3)
    assert len(calls) == 2  # one per (category, n, seed), not one per object and call
    np.testing.assert_array_equal(a[0], a[2])
    np.testing.assert_array_equal(a[1], b[0])
    # the same points as the arrays themselves give, and fresh (writable) output
    np.testing.assert_array_equal(
        a, resolve_prior(np.stack([fake_bundle[c] for c in ("mug", "can", "mug")]), 128, 3)
    )
    a[:] = 0
    assert np.abs(resolve_prior("mug", 128, seed=3)).max() > 0
    # another bundle (a new installation, a test's fake) is not served from the cache
    other = {c: v[::-1].copy() for c, v in fake_bundle.items()}
    monkeypatch.setattr(priors_mod, "_bundled", lambda: other)
    np.testing.assert_array_equal(
        resolve_prior("mug", 128, seed=3)[0], real(other["mug"], 128, np.random.default_rng(3))
    )
