"""The category-level base trim (``RefineOptions.base_trim``, :func:`catre.refiner.loop.trim_base`):
a clean view of the prior itself keeps every point, table points around the base are replaced by
the draw's own kept points, an object never depends on its batch-mates, and the option is
resolved, reported and set from the command line."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from _refine_helpers import identity_model
from catre import Refiner
from catre.cli.common import add_refine_args, refine_options
from catre.data.priors import bundled_prior
from catre.data.sim.masks import MaskNoise, corrupt_mask
from catre.data.sim.synth import SynthConfig, make_scene, render_frame
from catre.geometry.rotations import axis_angle_to_matrix, random_rotation
from catre.geometry.symmetry import CATEGORIES
from catre.refiner import get_options
from catre.refiner.loop import trim_base

TOL = 0.03


def _view(cat: str, R: np.ndarray, t: np.ndarray, s: np.ndarray, n: int, rng: np.random.Generator):
    """``n`` points of the camera-facing half of the posed bundled prior (its visible surface)."""
    cam = (bundled_prior(cat) * s) @ R.T + t
    facing = cam[cam[:, 2] < t[2]]
    return facing[rng.choice(len(facing), n)].astype(np.float32)


def _table_ring(R: np.ndarray, t: np.ndarray, s: np.ndarray, n: int, rng: np.random.Generator, gap: float):
    """``n`` points on the support plane under the object, ``gap`` metres beyond its box footprint."""
    ang = rng.uniform(0, 2 * np.pi, n)
    r = np.hypot(s[0], s[2]) / 2 + gap + rng.uniform(0, 0.01, n)
    local = np.stack([r * np.cos(ang), np.full(n, -s[1] / 2 + 0.002), r * np.sin(ang)], 1)
    return (local @ R.T + t).astype(np.float32)


@settings(max_examples=40, deadline=None)
@given(
    cat=st.sampled_from(CATEGORIES),
    seed=st.integers(0, 2**31 - 1),
    noise=st.floats(0.0, 0.001),
)
def test_clean_views_of_the_prior_keep_every_point(cat: str, seed: int, noise: float) -> None:
    rng = np.random.default_rng(seed)
    R = random_rotation(rng=rng)
    t = np.array([0.0, 0.0, 0.8]) + rng.normal(scale=0.1, size=3)
    s = rng.uniform(0.05, 0.4, 3)
    pts = _view(cat, R, t, s, 256, rng) + rng.normal(scale=noise, size=(256, 3)).astype(np.float32)
    draws = pts[None, None]
    out, replaced = trim_base(draws, bundled_prior(cat)[None], (R[None], t[None], s[None]), TOL, (0, 0))
    assert replaced.tolist() == [0]
    np.testing.assert_array_equal(out, draws)


def test_table_points_at_the_base_are_replaced_by_kept_points() -> None:
    rng = np.random.default_rng(1)
    R = axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), np.radians(-30))  # seen from above
    t, s = np.array([0.02, 0.05, 0.7]), np.array([0.08, 0.12, 0.08])
    obj = _view("can", R, t, s, 200, rng)
    table = _table_ring(R, t, s, 56, rng, gap=0.02)
    pts = np.concatenate([obj, table])[rng.permutation(256)]
    is_table = np.isin(pts, table).all(axis=1)
    out, replaced = trim_base(
        pts[None, None], bundled_prior("can")[None], (R[None], t[None], s[None]), TOL, (0, 0)
    )
    assert replaced.tolist() == [56]
    kept = out[0, 0]
    np.testing.assert_array_equal(kept[~is_table], pts[~is_table])  # kept points keep their slots
    assert not np.isin(kept[is_table], table).all(axis=1).any()  # every table slot refilled ...
    assert np.isin(kept[is_table], obj).all(axis=1).all()  # ... with one of the object's own points


def test_a_draw_losing_more_than_half_is_left_alone_and_batch_mates_do_not_matter() -> None:
    rng = np.random.default_rng(2)
    R, t, s = np.eye(3), np.array([0.0, 0.0, 0.8]), np.array([0.1, 0.1, 0.1])
    swamped = np.concatenate([_view("bowl", R, t, s, 100, rng), _table_ring(R, t, s, 156, rng, 0.03)])
    leaky = np.concatenate([_view("bowl", R, t, s, 220, rng), _table_ring(R, t, s, 36, rng, 0.03)])
    dense = np.stack([bundled_prior("bowl")] * 2)
    pose = (np.stack([R, R]), np.stack([t, t]), np.stack([s, s]))
    out, replaced = trim_base(np.stack([swamped, leaky])[None], dense, pose, TOL, (5, 1))
    assert replaced.tolist() == [0, 36]
    np.testing.assert_array_equal(out[0, 0], swamped)
    alone, _ = trim_base(leaky[None, None], dense[:1], tuple(x[:1] for x in pose), TOL, (5, 1))
    np.testing.assert_array_equal(out[0, 1], alone[0, 0])


def test_refiner_reports_the_trim_and_equals_the_untrimmed_run_on_clean_views() -> None:
    rng = np.random.default_rng(3)
    cats = ["mug", "can", "bowl"]
    Rs = np.stack([axis_angle_to_matrix(np.array([1.0, 0, 0]), np.radians(-20))] * 3)
    ts = np.array([[0.0, 0.0, 0.7], [0.1, 0.0, 0.8], [-0.1, 0.05, 0.9]])
    ss = np.array([[0.1, 0.09, 0.1], [0.07, 0.12, 0.07], [0.15, 0.07, 0.15]])
    pts = np.stack([_view(c, R, t, s, 256, rng) for c, R, t, s in zip(cats, Rs, ts, ss, strict=True)])
    model = identity_model()
    plain = Refiner(model, get_options("fast", precision="fp32")).refine(pts, cats, Rs, ts, ss)
    trimmed = Refiner(model, get_options("fast", precision="fp32", base_trim=TOL)).refine(
        pts, cats, Rs, ts, ss
    )
    assert plain.trimmed is None
    np.testing.assert_array_equal(trimmed.trimmed, np.zeros(3))
    for a, b in zip((plain.R, plain.t, plain.s), (trimmed.R, trimmed.t, trimmed.s), strict=True):
        np.testing.assert_array_equal(a, b)
    # with table points the trim replaces them in the network's input, and says how many
    table = np.stack([_table_ring(R, t, s, 40, rng, 0.02) for R, t, s in zip(Rs, ts, ss, strict=True)])
    leaky = np.concatenate([pts[:, :216], table], axis=1)
    out = Refiner(model, get_options("fast", precision="fp32", base_trim=TOL)).refine(leaky, cats, Rs, ts, ss)
    assert np.all(out.trimmed > 0.1) and np.all(out.trimmed <= 40 / 256 + 1e-9)


def test_frame_refinement_reports_the_trim_per_object() -> None:
    cfg = SynthConfig(min_objects=3, max_objects=3, distance_range=(0.7, 0.9))
    frame = render_frame(make_scene(8, 1, cfg), 0, 8, cfg)
    lab = frame.label
    ids = [int(i) for i in lab["instance_ids"]]
    cats = [CATEGORIES[int(c) - 1] for c in lab["class_ids"]]
    R, t = np.asarray(lab["rotations"], np.float64), np.asarray(lab["translations"], np.float64)
    s = np.asarray(lab["size"], np.float64) * np.asarray(lab["scales"], np.float64)[:, None]
    leak = MaskNoise(leak=(0.2, 0.2), morph_px=(3, 3))
    masks = np.stack(
        [corrupt_mask(frame.mask, i, leak, np.random.default_rng(i), depth=frame.depth_mm) for i in ids]
    )
    masks[-1] = False  # an object without pixels: not refined, nothing trimmed
    ref = Refiner(identity_model(), get_options("fast", precision="fp32", base_trim=TOL))
    out = ref.refine_frame(frame.depth_mm, cfg.intrinsics, masks, cats, R, t, s)
    assert out.ok.tolist() == [True, True, False]
    assert np.all((out.trimmed[:2] >= 0) & (out.trimmed[:2] < 0.5)) and np.isnan(out.trimmed[2])
    assert out.trimmed[:2].max() > 0  # a leaking mask brings table points at the base
    plain = Refiner(identity_model(), get_options("fast", precision="fp32")).refine_frame(
        frame.depth_mm, cfg.intrinsics, masks, cats, R, t, s
    )
    assert plain.trimmed is None


def test_option_resolution_and_command_line() -> None:
    with pytest.raises(ValueError, match="base_trim"):
        get_options("fast", base_trim=1.5)
    with pytest.raises(ValueError, match="base_trim"):
        get_options("fast", base_trim=True)
    inst = Refiner(identity_model("catre_instance_256"), get_options("fast", base_trim=TOL, icp_finish=None))
    assert inst.options.base_trim is None  # no category prior to judge the base by
    p = argparse.ArgumentParser()
    add_refine_args(p, "fast")
    assert refine_options(p.parse_args(["--base-trim", "0.05"]), "fast").base_trim == 0.05
    assert refine_options(p.parse_args(["--preset", "fast", "--no-base-trim"]), "fast").base_trim is None
