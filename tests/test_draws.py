"""Point draws (``Refiner(draws=K)``): at every iteration the network runs on K independent samples
of each observed cloud and the next pose is their mean; draw 0 is the sample of ``draws=1``."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import catre
from _refine_helpers import identity_model, turning_model
from catre.data.priors import bundled_prior
from catre.geometry.rotations import axis_angle_to_matrix, geodesic_angle, mean_rotation, random_rotation
from catre.pipeline import make_refiner
from catre.refiner import PRESETS, prepare_points


def _object(n: int = 600, seed: int = 0):
    """A mug's near half, ``n`` noisy points (more than N_o: the refiner samples them)."""
    rng = np.random.default_rng(seed)
    prior = bundled_prior("mug")
    R, t, s = np.eye(3), np.array([0.02, -0.01, 0.7]), np.array([0.12, 0.09, 0.1])
    visible = prior[prior[:, 2] < 0.1]
    pts = visible[rng.choice(len(visible), n)] * s @ R.T + t + rng.normal(scale=0.001, size=(n, 3))
    return pts, R, t, s


def _spy_on_clouds(ref: catre.Refiner, monkeypatch) -> list[np.ndarray]:
    """The observed clouds of every network call of ``ref``, as numpy, in call order."""
    seen: list[np.ndarray] = []
    iterate = ref.iterate

    def spy(obs, prior, pose, iters=None):
        seen.append(obs.numpy().copy())
        return iterate(obs, prior, pose, iters=iters)

    monkeypatch.setattr(ref, "iterate", spy)
    return seen


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), deg=st.floats(0.0, 60.0))
def test_the_chordal_mean_of_offsets_in_opposite_directions_is_their_centre(seed: int, deg: float) -> None:
    rng = np.random.default_rng(seed)
    R = random_rotation(rng=rng)
    axis = rng.normal(size=3)
    turn = [axis_angle_to_matrix(axis, sign * math.radians(deg)) for sign in (1, -1)]
    mean = mean_rotation(np.stack([R @ d for d in turn]))
    assert geodesic_angle(mean, R) < 1e-5
    np.testing.assert_allclose(mean_rotation(R[None]), R, atol=1e-9)


def test_mean_rotation_keeps_a_non_finite_estimate_visible_and_checks_its_shape() -> None:
    R = np.stack([np.eye(3), np.eye(3)])[:, None].repeat(2, axis=1)  # (D=2, B=2, 3, 3)
    R[1, 1, 0, 0] = np.nan
    out = mean_rotation(R)
    np.testing.assert_allclose(out[0], np.eye(3))
    assert np.isnan(out[1]).all()
    for bad in (np.eye(3), np.zeros((0, 3, 3)), np.zeros((2, 3, 4))):
        with pytest.raises(ValueError, match="R"):
            mean_rotation(bad)


def test_draws_of_a_network_that_ignores_its_points_change_nothing() -> None:
    """Every draw of a network that turns 8° whatever it sees gives the same pose, so their mean is
    that pose: the averaging itself adds nothing."""
    pts, R, t, s = _object()
    one = catre.Refiner(turning_model(8.0), fit_gate=False).refine(pts, "mug", R, t, s, iters=3)
    four = catre.Refiner(turning_model(8.0), fit_gate=False, draws=4).refine(pts, "mug", R, t, s, iters=3)
    for (R1, t1, s1), (R4, t4, s4) in zip(one.history, four.history, strict=True):
        np.testing.assert_allclose(R4, R1, atol=1e-5)
        np.testing.assert_allclose(t4, t1, atol=1e-6)
        np.testing.assert_allclose(s4, s1, atol=1e-6)
    assert round(math.degrees(float(geodesic_angle(four.R, R)))) == 24


def test_each_iteration_sees_draw_zero_and_independent_draws_of_the_given_cloud(monkeypatch) -> None:
    pts, R, t, s = _object()
    ref = catre.Refiner(identity_model(), fit_gate=False, draws=3, early_exit=None)
    seen = _spy_on_clouds(ref, monkeypatch)
    ref.refine(pts, "mug", R, t, s, iters=2)
    n_o = ref.n_obs
    assert len(seen) == 2 and all(o.shape == (3, n_o, 3) for o in seen)  # one object, three draws
    obs = seen[0]
    np.testing.assert_array_equal(obs[0], prepare_points(pts, 1, True, n_o, ref.seed)[0])
    given_rows = {tuple(p) for p in pts.astype(np.float32)}
    assert all(tuple(p) in given_rows for p in obs.reshape(-1, 3))  # every draw from the given cloud
    assert not np.array_equal(obs[1], obs[0]) and not np.array_equal(obs[2], obs[1])
    np.testing.assert_array_equal(seen[1], obs)  # the same draws every iteration


def test_with_draws_an_object_does_not_depend_on_its_batch_mates() -> None:
    ref = catre.Refiner.from_pretrained(options="fast", draws=3)
    a, R, t, s = _object(seed=1)
    b, *_ = _object(n=400, seed=2)
    alone = ref.refine(a, "mug", R, t, s)
    pair = ref.refine([a, b], ["mug", "mug"], np.stack([R, R]), np.stack([t, t + 0.01]), np.stack([s, s]))
    np.testing.assert_allclose(pair.R[0], alone.R, atol=1e-5)
    np.testing.assert_allclose(pair.t[0], alone.t, atol=1e-6)
    assert np.isfinite(alone.fit) and pair.fit[0] == pytest.approx(alone.fit)


def test_refine_frame_draws_from_the_whole_ball_cloud(monkeypatch) -> None:
    """In a frame the extra draws come from every observed point of the object, not only the N_o
    that draw 0 holds; a network whose estimates are NaN is still reported as diverged."""
    H, W = 48, 64
    K = np.array([[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]])
    depth = np.full((H, W), 0.7, np.float32)  # a wall of 3,072 points at the object's depth
    masks = np.ones((1, H, W), bool)
    R, t, s = np.eye(3)[None], np.array([[0.0, 0.0, 0.7]]), np.array([[0.3, 0.3, 0.3]])
    ref = catre.Refiner(identity_model(), fit_gate=True, draws=4)
    seen = _spy_on_clouds(ref, monkeypatch)
    out = ref.refine_frame(depth, K, masks, ["mug"], R, t, s, iters=2)
    assert out.ok.all() and np.isfinite(out.t).all()
    draws = seen[0].reshape(4, ref.n_obs, 3)
    np.testing.assert_array_equal(draws[0], out.points[0])  # draw 0: the frame's sampled cloud
    first = {tuple(p) for p in draws[0]}
    assert sum(tuple(p) not in first for p in draws[1:].reshape(-1, 3)) > 100  # from the whole cloud

    broken = identity_model()
    with torch.no_grad():
        broken.ts_head.fc_t.bias.fill_(float("nan"))
    bad = catre.Refiner(broken, draws=2).refine_frame(depth, K, masks, ["mug"], R, t, s, iters=2)
    assert not bad.ok[0] and "diverged" in bad.errors[0]
    np.testing.assert_allclose(bad.t, t)  # kept at its init, reported


def test_draws_is_checked_recorded_and_refused_where_it_cannot_act(tmp_path: Path, capsys) -> None:
    from catre.cli.main import build_parser, main

    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="draws"):
            catre.Refiner(identity_model(), draws=bad)
    with pytest.raises(ValueError, match="draws"):
        make_refiner("icp", identity_model(), draws=2)
    assert make_refiner("catre", identity_model(), draws=5).options.draws == 5
    # dataset refinement (the refine preset): 4 draws at the category level, 1 at the instance level
    assert make_refiner("catre", identity_model()).options.draws == PRESETS["refine"].draws == 4
    assert make_refiner("catre", identity_model("catre_instance_256")).options.draws == 1
    assert catre.Refiner(identity_model()).options.draws == 1  # the class itself (fast), track, demo
    parser = build_parser()
    refine = ["refine", "--data", "d", "--init", "i", "--out", "o"]
    assert parser.parse_args(refine).draws is None  # the preset's
    from catre.cli.common import refine_options

    assert refine_options(parser.parse_args(refine), "refine").draws == 4
    assert refine_options(parser.parse_args([*refine, "--official", "x.pth"]), "refine").draws == 1  # paper
    official = parser.parse_args([*refine, "--official", "x.pth", "--draws", "3"])
    assert refine_options(official, "refine").draws == 3
    for cmd in (refine, ["track", "--data", "d", "--out", "o"], ["demo"]):
        assert parser.parse_args([*cmd, "--draws", "3"]).draws == 3
    code = main(["refine", "--data", str(tmp_path), "--init", str(tmp_path), "--out", str(tmp_path / "o"),
                 "--method", "icp", "--draws", "2"])  # fmt: skip
    assert code == 1 and "--draws" in capsys.readouterr().err


@pytest.mark.parametrize("chunk", [None, 2, 5])
def test_the_prior_encoded_once_for_every_draw_gives_what_the_repeated_prior_gives(chunk) -> None:
    """D draws of B objects (draw-major) against one prior each: the same poses as the prior
    repeated D times (the prior does not depend on the draw), in any chunking of the objects."""
    torch.manual_seed(3)
    net = catre.CATRE("catre_256").eval()
    D, B = 3, 4
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(D * B, 256, 3, generator=g) * 0.05 + torch.tensor([0.0, 0.0, 0.7])
    prior = torch.randn(B, 256, 3, generator=g) * 0.3
    pose = catre.Pose(
        torch.eye(3).expand(B, 3, 3).repeat(D, 1, 1),
        torch.tensor([[0.0, 0.0, 0.7]]).expand(D * B, 3),
        torch.full((D * B, 3), 0.15),
    )
    with torch.inference_mode():
        shared = net.iterate(obs, prior, pose, iters=1, chunk=chunk)[0]
        repeated = net.iterate(obs, prior.repeat(D, 1, 1), pose, iters=1)[0]
        with pytest.raises(ValueError, match="one iteration per call"):
            net.iterate(obs, prior, pose, iters=2)
        with pytest.raises(ValueError, match="whole number of draws"):
            net(obs[:5], prior, pose.s[:5])
    for a, b in zip(shared, repeated, strict=True):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
