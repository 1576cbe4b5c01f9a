"""The fit score, and refinement through leaking masks: finite results, failures reported."""

from __future__ import annotations

import math

import numpy as np
import pytest

import catre
from catre.data.priors import bundled_prior
from catre.data.sim.masks import MaskNoise, corrupt_mask
from catre.data.sim.synth import SynthConfig, make_scene, render_frame
from catre.geometry.fit import fit_score
from catre.geometry.rotations import axis_angle_to_matrix
from catre.model.pretrained import load_pretrained


def test_a_correct_pose_fits_better_than_a_20_degree_wrong_one() -> None:
    prior = bundled_prior("camera")
    R, t, s = np.eye(3), np.array([0.02, -0.01, 0.7]), np.array([0.12, 0.09, 0.1])
    rng = np.random.default_rng(0)
    visible = prior[prior[:, 2] < 0.1]  # a partial view: the near half
    obs = (visible * s) @ R.T + t + rng.normal(scale=0.001, size=visible.shape)
    wrong = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), math.radians(20)) @ R
    good, bad = fit_score(obs, prior, R, t, s), fit_score(obs, prior, wrong, t, s)
    assert good > 0.95 and bad < good - 0.1
    # batched: the same numbers, NaN for a non-finite pose
    both = fit_score(
        np.stack([obs, obs]), prior, np.stack([R, R]), np.stack([t, t * np.nan]), np.stack([s, s])
    )
    assert both[0] == pytest.approx(good) and np.isnan(both[1])
    with pytest.raises(ValueError, match="tol"):
        fit_score(obs, prior, R, t, s, tol=0.0)


def _labels(frame):
    """Instance ids, categories and ground-truth ``R (B, 3, 3)``, ``t (B, 3)``, ``s (B, 3)``."""
    lab = frame.label
    ids = [int(i) for i in lab["instance_ids"]]
    cats = [catre.CATEGORIES[int(c) - 1] for c in lab["class_ids"]]
    R = np.asarray(lab["rotations"], np.float64)
    t = np.asarray(lab["translations"], np.float64)
    s = np.asarray(lab["size"], np.float64) * np.asarray(lab["scales"], np.float64)[:, None]
    return ids, cats, R, t, s


@pytest.fixture(scope="module")
def scene():
    cfg = SynthConfig(min_objects=3, max_objects=3, distance_range=(0.7, 0.9))
    return render_frame(make_scene(8, 1, cfg), 0, 8, cfg), cfg.intrinsics


def test_refine_frame_reports_fit_and_survives_leaking_masks(scene) -> None:
    frame, K = scene
    ids, cats, R, t, s = _labels(frame)
    ref = catre.Refiner.from_pretrained(options="fast")
    leak = MaskNoise(leak=(0.2, 0.2), morph_px=(3, 3))
    masks = np.stack(
        [corrupt_mask(frame.mask, i, leak, np.random.default_rng(i), depth=frame.depth_mm) for i in ids]
    )
    # the last object sees only a sliver: fewer valid points than the refiner accepts
    sliver = np.zeros_like(masks[-1])
    ys, xs = np.nonzero((frame.mask == ids[-1]) & (frame.depth_mm > 0))
    sliver[ys[:3], xs[:3]] = True
    masks[-1] = sliver
    out = ref.refine_frame(frame.depth_mm, K, masks, cats, R, t + 0.01, s * 1.1, min_points=8)
    assert np.all(np.isfinite(out.R)) and np.all(np.isfinite(out.t)) and np.all(out.s > 0)
    assert out.ok[:-1].all() and not out.ok[-1]
    assert out.reasons[-1] == "too_few_points" and "observed point" in out.errors[-1]
    np.testing.assert_array_equal(out.t[-1], (t + 0.01)[-1].astype(np.float32))  # kept, not guessed
    assert np.all((out.fit[:-1] >= 0) & (out.fit[:-1] <= 1)) and np.isnan(out.fit[-1])


def test_support_plane_is_the_table(scene) -> None:
    from catre.data.observation import fit_support_plane

    frame, K = scene
    plane = fit_support_plane(frame.depth_mm, K, rng=0)
    assert plane is not None and plane[3] > 0 and abs(np.linalg.norm(plane[:3]) - 1) < 1e-9
    from catre.data.depth import backproject

    bg = backproject(frame.depth_mm, K, frame.mask == 255)
    objs = backproject(frame.depth_mm, K, frame.mask != 255)
    d_bg, d_obj = bg @ plane[:3] + plane[3], objs @ plane[:3] + plane[3]
    assert np.mean(np.abs(d_bg) < 0.008) > 0.8  # the background is mostly table
    assert np.median(d_obj) > 0.02  # objects stand on the camera's side of it


def test_recrop_and_plane_removal_switches(scene) -> None:
    frame, K = scene
    ids, cats, R, t, s = _labels(frame)
    t = t + 0.01
    leak = MaskNoise(leak=(0.2, 0.2))
    masks = np.stack(
        [corrupt_mask(frame.mask, i, leak, np.random.default_rng(i), depth=frame.depth_mm) for i in ids]
    )
    model = load_pretrained()

    def refined(**switches: bool) -> catre.FrameRefineResult:
        ref = catre.Refiner(model, "fast", **switches)
        return ref.refine_frame(frame.depth_mm, K, masks, cats, R, t, s)

    base, plane, recrop = (
        refined(),
        refined(remove_plane=True),
        refined(recrop=True, fit_gate=False, early_exit=None),
    )
    for out in (base, plane, recrop):
        assert out.ok.all() and len(out.history) == 4 and np.all(np.isfinite(out.t))
    # without the table's points the cloud changes: fewer valid points, all off the plane
    assert np.all(plane.n_valid < base.n_valid)
    assert not np.allclose(recrop.t, base.t)  # re-cropping changes what later iterations see
    assert not np.allclose(refined(fit_gate=False).t, recrop.t)


def test_given_category_priors_replace_the_bundled_ones(scene, tmp_path) -> None:
    from catre.data.priors import load_mean_shapes
    from catre.pipeline import make_refiner

    frame, K = scene
    ids, cats, R, t, s = _labels(frame)
    t = t + 0.01
    masks = np.stack([frame.mask == i for i in ids])
    model = load_pretrained()
    base = make_refiner("catre", model).refine_frame(frame.depth_mm, K, masks, cats, R, t, s)
    # the bundled priors given as a file: the same poses, bit for bit
    path = tmp_path / "same.npz"
    np.savez(path, **{c: bundled_prior(c) for c in catre.CATEGORIES})
    same = make_refiner("catre", model, priors=load_mean_shapes(path))
    np.testing.assert_array_equal(same.refine_frame(frame.depth_mm, K, masks, cats, R, t, s).R, base.R)
    # other priors: other poses, and every method sees them (ICP included)
    boxes = {c: np.asarray(np.random.default_rng(0).uniform(-0.5, 0.5, (500, 3)), np.float32)
             for c in catre.CATEGORIES}  # fmt: skip
    other = make_refiner("catre", model, priors=boxes).refine_frame(frame.depth_mm, K, masks, cats, R, t, s)
    assert not np.allclose(other.R, base.R)  # (the TS-Head reads the observation only: t is the same)
    icp = make_refiner("icp", model, priors=boxes)
    assert icp.priors is not None and icp.refine_frame(frame.depth_mm, K, masks, cats, R, t, s).ok.all()
    with pytest.raises(ValueError, match=r"priors: no prior for \['.*'\]"):
        make_refiner("catre", model, priors={"teapot": boxes["mug"]}).refine_frame(
            frame.depth_mm, K, masks, cats, R, t, s
        )


@pytest.mark.parametrize("level", ["category", "instance"])
def test_half_background_points_still_give_finite_reported_poses(level: str) -> None:
    """Half of every cloud is table (a plane under the object): the shipped refiners return finite
    poses with a fit score in [0, 1] for every object, and the fit tells the mess apart."""
    rng = np.random.default_rng(4)
    prior = bundled_prior("mug").astype(np.float64)
    s = np.array([0.12, 0.09, 0.1])
    R = axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), math.radians(-30))
    t = np.array([0.02, 0.05, 0.7])
    surface = (prior * s) @ R.T + t
    obj = surface[surface[:, 2] < t[2]][:300]
    u, v = rng.uniform(-0.15, 0.15, (2, 300))
    table = t + np.outer(u, R[:, 0]) + np.outer(v, R[:, 2]) - 0.5 * s[1] * R[:, 1]
    clean = np.stack([obj, obj])
    leaky = np.stack([np.concatenate([obj[:150], table[:150]]), np.concatenate([obj[150:], table[150:]])])
    R0 = np.stack([axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), math.radians(d)) @ R for d in (5, -8)])
    t0 = np.stack([t + 0.01, t - 0.01])
    if level == "category":
        ref = catre.Refiner.from_pretrained()
        args = (["mug", "mug"], R0, t0, np.stack([s * 1.1, s * 0.9]))
    else:
        ref = catre.Refiner.from_pretrained("catre_instance")
        args = (np.stack([prior * s, prior * s]), R0, t0)  # the model's origin is its box centre
    good, bad = ref.refine(clean, *args), ref.refine(leaky, *args)
    for out in (good, bad):
        assert np.all(np.isfinite(out.R)) and np.all(np.isfinite(out.t)) and np.all(np.isfinite(out.s))
        assert np.all((out.fit >= 0) & (out.fit <= 1))
    assert np.all(bad.fit < good.fit)  # half the points are off the object: the fit says so
