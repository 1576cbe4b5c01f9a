"""The fit gate (``Refiner(fit_gate=True)``): a refinement that walks away from a good fit keeps
the better estimate, the kept fits never decrease, and the switch reaches every entry point."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import catre
from _refine_helpers import identity_model, turning_model
from catre.data.priors import bundled_prior
from catre.geometry.fit import fit_score
from catre.geometry.rotations import axis_angle_to_matrix
from catre.pipeline import make_refiner


def _object(category: str = "camera"):
    """256 observed points (N_o of catre_256: used as given), the pose, and a 256-point prior."""
    prior = bundled_prior(category)
    R, t, s = np.eye(3), np.array([0.02, -0.01, 0.7]), np.array([0.12, 0.09, 0.1])
    visible = prior[prior[:, 2] < 0.1][:256]  # the near half of the shape, as a depth camera sees it
    obs = (visible * s) @ R.T + t + np.random.default_rng(0).normal(scale=0.001, size=visible.shape)
    return obs, R, t, s, prior[::4]


def _angle(R1: np.ndarray, R2: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(R1 @ R2.T) - 1) / 2, -1, 1)))


def test_the_gate_keeps_the_estimate_that_fits_before_the_network_walks_away() -> None:
    obs, R, t, s, prior = _object()
    model = turning_model(8.0)
    plain = catre.Refiner(model, fit_gate=False).refine(obs, prior, R, t, s, iters=4)
    gated = catre.Refiner(model, fit_gate=True).refine(obs, prior, R, t, s, iters=4)
    # without the gate each iteration turns 8° further: 32° off after 4
    assert [round(_angle(h[0], R)) for h in plain.history] == [8, 16, 24, 32]
    # with it, iteration 1 (8° off, the best fit) is kept to the end
    assert all(round(_angle(h[0], R)) == 8 for h in gated.history)
    np.testing.assert_allclose(gated.R, plain.history[0][0], atol=1e-6)
    assert gated.fit > plain.fit
    assert gated.fit == pytest.approx(fit_score(obs, prior, gated.R, gated.t, gated.s))


def test_an_improving_refinement_passes_the_gate_unchanged() -> None:
    obs, R, t, s, _ = _object()
    start = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), math.radians(24)) @ R
    model = turning_model(-8.0)  # turns back towards the truth: every iteration fits better
    plain = catre.Refiner(model, fit_gate=False).refine(obs, "camera", start, t, s, iters=3)
    gated = catre.Refiner(model, fit_gate=True).refine(obs, "camera", start, t, s, iters=3)
    for before, after in zip(plain.history, gated.history, strict=True):
        np.testing.assert_array_equal(before[0], after[0])
    assert _angle(gated.R, R) < 1.0


@settings(max_examples=15, deadline=None)
@given(
    turn=st.floats(-15.0, 15.0),
    start_deg=st.floats(0.0, 30.0),
    iters=st.integers(1, 5),
)
def test_kept_fits_never_decrease(turn: float, start_deg: float, iters: int) -> None:
    obs, R, t, s, prior = _object("mug")
    start = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), math.radians(start_deg)) @ R
    out = catre.Refiner(turning_model(turn), fit_gate=True).refine(
        np.stack([obs, obs]), prior, np.stack([start, R]), np.stack([t, t]), np.stack([s, s]), iters=iters
    )
    fits = np.array([fit_score(obs[None].repeat(2, 0), prior, *h) for h in out.history])  # (iters, 2)
    assert len(out.history) == iters
    assert np.all(np.diff(fits, axis=0) >= 0)
    np.testing.assert_allclose(out.fit, fits[-1])


def test_with_gate_init_a_right_init_is_never_walked_away_from() -> None:
    _, R, t, s, prior = _object()
    obs = (prior[prior[:, 2] < 0.1] * s) @ R.T + t  # on the prior's own points: it fits best at the truth
    ref = catre.Refiner(turning_model(8.0), fit_gate=True, gate_init=True)
    for iters in (1, 3):  # iteration 1 competes with the init too
        out = ref.refine(obs, prior, R, t, s, iters=iters)
        assert len(out.history) == iters
        assert all(_angle(h[0], R) < 0.1 for h in out.history)  # float32 history
        np.testing.assert_allclose(out.t, t, atol=1e-6)
        assert out.fit == pytest.approx(fit_score(obs, prior, R, t, s))
    # an init 24° off is left as soon as an iteration fits better
    start = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), math.radians(24)) @ R
    back = catre.Refiner(turning_model(-8.0), fit_gate=True, gate_init=True)
    out = back.refine(obs, prior, start, t, s, iters=3)
    assert [round(_angle(h[0], R)) for h in out.history] == [16, 8, 0]
    # without the fit gate there is nothing to compete with (and gate_init alone is refused)
    plain = catre.Refiner(turning_model(8.0), fit_gate=False)
    assert round(_angle(plain.refine(obs, prior, R, t, s, iters=1).R, R)) == 8


def test_gate_init_at_the_instance_level_and_with_a_diverging_network() -> None:
    _, R, t, s, prior = _object()
    model_points = prior * s + np.array([0.03, -0.02, 0.05])  # the model's origin is off its box centre
    obs = (model_points[prior[:, 2] < 0.1]) @ R.T + t
    ref = catre.Refiner(turning_model(8.0, "catre_instance_256"), fit_gate=True, gate_init=True)
    out = ref.refine(obs, model_points, R, t, iters=2)
    assert _angle(out.R, R) < 0.1
    np.testing.assert_allclose(out.t, t, atol=1e-5)  # back at the model's origin
    # a network whose every estimate is NaN is not rescued by its init: the failure stays visible
    broken = identity_model()
    with torch.no_grad():
        broken.ts_head.fc_t.bias.fill_(float("nan"))
    bad = catre.Refiner(broken, fit_gate=True, gate_init=True)
    assert np.isnan(bad.refine(obs, "camera", R, t, s, iters=2).t).all()


def test_a_per_object_gate_init_holds_for_the_call_only(monkeypatch) -> None:
    """refine_frame's per-object choice reaches the gate for this call only (the refiner's options
    are frozen: a refiner can be shared by threads), and only the competing inits are scored."""
    _, R, t, s, prior = _object()
    H, W = 48, 64
    K = np.array([[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]])
    depth = np.full((H, W), 0.7, np.float32)  # a wall of points at the object's depth
    masks = np.zeros((2, H, W), bool)
    masks[0, :, : W // 2], masks[1, :, W // 2 :] = True, True
    Rs, ts, ss = np.stack([R, R]), np.stack([t, t]), np.stack([s, s])
    ref = catre.Refiner(turning_model(8.0), "track")
    options = ref.options
    import catre.refiner.catre as refiner_mod

    scored: list[int] = []
    real_fit = refiner_mod.fit_score

    def counting_fit(points, *args, **kwargs):
        scored.append(len(points))
        return real_fit(points, *args, **kwargs)

    monkeypatch.setattr(refiner_mod, "fit_score", counting_fit)
    out = ref.refine_frame(depth, K, masks, ["camera"] * 2, Rs, ts, ss, iters=2, gate_init=[True, False],
                           prior=prior)  # fmt: skip
    assert ref.options is options and ref.options.gate_init
    assert scored == [2, 2, 1]  # two iterations of both objects, then the one competing init
    assert out.ok.all()
    # the object whose init competed keeps it (a wall fits no better turned); the other turned
    assert _angle(out.R[0], R) < 0.1 and round(_angle(out.R[1], R)) == 8


def test_the_gate_at_the_instance_level() -> None:
    obs, R, t, _, _ = _object()
    model_points = (bundled_prior("camera") * np.array([0.12, 0.09, 0.1])).astype(np.float64)
    net = turning_model(8.0, "catre_instance_256")
    plain = catre.Refiner(net, fit_gate=False, icp_finish=None).refine(obs, model_points, R, t, iters=3)
    gated = catre.Refiner(net, fit_gate=True, icp_finish=None).refine(obs, model_points, R, t, iters=3)
    assert round(_angle(plain.R, R)) == 24
    assert round(_angle(gated.R, R)) == 8 and gated.fit > plain.fit


def test_the_switch_defaults_and_is_refused_where_it_cannot_act() -> None:
    ref = make_refiner("catre", identity_model(), fit_gate=True)
    assert isinstance(ref, catre.Refiner) and ref.options.fit_gate
    assert make_refiner("catre", identity_model()).options.fit_gate is True
    assert make_refiner("catre", identity_model(), fit_gate=False).options.fit_gate is False
    assert make_refiner("catre", identity_model(), gate_init=True).options.gate_init is True
    with pytest.raises(ValueError, match="gate_init"):
        make_refiner("icp", identity_model(), gate_init=True)
    with pytest.raises(ValueError, match=r"gate_init.*fit_gate"):
        make_refiner("catre", identity_model(), gate_init=True, fit_gate=False)
    with pytest.raises(ValueError, match="recrop with fit_gate"):
        make_refiner("catre", identity_model(), recrop=True)


def test_the_cli_passes_the_switch_and_refuses_it_for_baselines(tmp_path, capsys) -> None:
    from catre.cli.main import build_parser, main

    parser = build_parser()
    refine = ["refine", "--data", "d", "--init", "i", "--out", "o"]
    for cmd in (refine, ["track", "--data", "d", "--out", "o"], ["demo"]):
        assert parser.parse_args([*cmd, "--fit-gate"]).fit_gate is True
        assert parser.parse_args([*cmd, "--no-fit-gate"]).fit_gate is False
        assert parser.parse_args(cmd).fit_gate is None  # default: the preset's
    from catre.cli.common import refine_options

    track = ["track", "--data", "d", "--out", "o"]
    assert refine_options(parser.parse_args(track), "track").gate_init is True  # the tracker's preset
    assert refine_options(parser.parse_args([*track, "--no-gate-init"]), "track").gate_init is False
    assert refine_options(parser.parse_args([*track, "--no-fit-gate"]), "track").gate_init is False
    recrop = refine_options(parser.parse_args([*refine, "--recrop"]), "refine")
    assert recrop.recrop and not recrop.fit_gate  # each iteration sees another cloud: no gate
    code = main(["refine", "--data", str(tmp_path), "--init", str(tmp_path), "--out", str(tmp_path / "o"),
                 "--method", "icp", "--fit-gate"])  # fmt: skip
    assert code == 1 and "--fit-gate" in capsys.readouterr().err
