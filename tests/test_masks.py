"""catre.data.sim.masks: detector-like masks whose statistics follow their parameters."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from catre.data.sim.masks import MASK_PROFILES, MaskNoise, corrupt_depth, corrupt_mask, mask_profile
from catre.data.sim.synth import SynthConfig, make_scene, render_frame


@pytest.fixture(scope="module")
def frame():
    cfg = SynthConfig(min_objects=4, max_objects=4, distance_range=(0.6, 0.8))
    return render_frame(make_scene(3, 1, cfg), 0, 3, cfg)


def _ids(frame) -> list[int]:
    return [int(i) for i in frame.label["instance_ids"]]


def test_clean_profile_is_the_exact_mask(frame) -> None:
    for i in _ids(frame):
        m = corrupt_mask(frame.mask, i, "clean", np.random.default_rng(0))
        np.testing.assert_array_equal(m, frame.mask == i)


@pytest.mark.parametrize("leak", [0.05, 0.1, 0.2])
def test_leak_share_matches_its_parameter(frame, leak: float) -> None:
    noise = MaskNoise(leak=(leak, leak))
    depth = frame.depth_mm
    for i in _ids(frame):
        exact = frame.mask == i
        m = corrupt_mask(frame.mask, i, noise, np.random.default_rng(1), depth=depth)
        assert (m & exact).sum() == exact.sum()  # leakage only adds
        added = m & ~exact
        assert added.sum() == round(leak * exact.sum())
        assert np.all(frame.mask[added] == 255) and np.all(depth[added] > 0)  # background with depth
        # the leak hugs the object: nothing farther than needed for a band of that area
        dist = ndimage.distance_transform_edt(~exact)
        assert dist[added].max() <= 3 + leak * exact.sum() ** 0.5


@pytest.mark.parametrize("k", [-2, 1, 3])
def test_border_shift_is_k_pixels(frame, k: int) -> None:
    noise = MaskNoise(morph_px=(k, k))
    for i in _ids(frame):
        exact = frame.mask == i
        if exact.sum() < 400:
            continue
        m = corrupt_mask(frame.mask, i, noise, np.random.default_rng(2))
        if k > 0:
            assert m[exact].all()
            outside = ndimage.distance_transform_edt(~exact)[m & ~exact]
            assert 0 < outside.max() <= k + 1e-9 and outside.max() > k - 1
        else:
            assert not m[~exact].any()
            inside = ndimage.distance_transform_edt(exact)[exact & ~m]
            assert inside.max() <= -k + 1e-9


def test_profiles_are_deterministic_and_stay_near_the_object(frame) -> None:
    for name in MASK_PROFILES:
        for i in _ids(frame):
            a = corrupt_mask(frame.mask, i, name, np.random.default_rng(5), depth=frame.depth_mm)
            b = corrupt_mask(frame.mask, i, name, np.random.default_rng(5), depth=frame.depth_mm)
            np.testing.assert_array_equal(a, b)
            exact = frame.mask == i
            assert a.any() and (a & exact).sum() >= 0.5 * exact.sum()
    with pytest.raises(ValueError, match="unknown mask profile"):
        mask_profile("yolo")
    with pytest.raises(ValueError, match="leak"):
        MaskNoise(leak=(0.3, 0.1))


def test_bleed_at_an_occlusion_border() -> None:
    labels = np.full((60, 80), 255, np.uint8)
    labels[10:50, 10:40] = 1
    labels[10:50, 40:70] = 2  # instance 2 borders instance 1 along x = 40
    noise = MaskNoise(bleed_prob=1.0, bleed_px=3)
    into = from_ = 0
    for seed in range(20):
        m = corrupt_mask(labels, 1, noise, np.random.default_rng(seed))
        if m[:, 40:].any():  # took the neighbour's border
            into += 1
            assert not m[:, 44:].any() and m[10:50, 40:43].all() and m[labels == 1].all()
        else:  # gave its own border to the neighbour
            from_ += 1
            assert not m[:, 37:40].any() and m[10:50, 10:36].all()
    assert into > 0 and from_ > 0


def test_depth_artefacts(frame) -> None:
    z = frame.depth_mm.astype(np.float32) / 1000.0
    i = _ids(frame)[0]
    m = corrupt_mask(frame.mask, i, MaskNoise(morph_px=(2, 2)), np.random.default_rng(0))
    fly = corrupt_depth(z, m, MaskNoise(flying_prob=1.0), np.random.default_rng(0))
    changed = fly != z
    assert changed.any() and not changed[~m].any()
    zmax = ndimage.maximum_filter(np.where(z > 0, z, -np.inf), size=3)
    zmin = ndimage.minimum_filter(np.where(z > 0, z, np.inf), size=3)
    assert np.all((fly[changed] >= zmin[changed] - 1e-6) & (fly[changed] <= zmax[changed] + 1e-6))
    holes = corrupt_depth(z, m, MaskNoise(hole_frac=(0.1, 0.1)), np.random.default_rng(0))
    lost = (holes == 0) & (z > 0) & m
    valid = (m & (z > 0)).sum()
    assert 0.1 * valid <= lost.sum() <= 0.2 * valid
    assert not ((holes == 0) & (z > 0) & ~m).any()
