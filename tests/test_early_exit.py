"""Early exit (``RefineOptions.early_exit``): an object whose last update was below the threshold
stops iterating; the objects it does not stop get what full iterations give them."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import catre
from _refine_helpers import front_views, turning_model
from catre.data.priors import bundled_prior
from catre.geometry.rotations import axis_angle_to_matrix, geodesic_angle
from catre.model.catre import Pose
from catre.refiner import RefineOptions
from catre.refiner.loop import converged

#: the network's output for one object depends on its batch-mates' count only through the
#: matrix-product kernels' choice (measured: at most 6e-8), never through their values
ATOL = 1e-6


@pytest.fixture(scope="module")
def shipped() -> catre.CATRE:
    return catre.Refiner.from_pretrained(options="paper").model


def _updates(res, init) -> tuple[np.ndarray, np.ndarray]:
    """Per iteration and object, the turn (deg) and the larger of the centre's and the size's
    change over the box diagonal: ``(iters, B)`` each."""
    prev = [np.asarray(x, np.float64) for x in init]
    turns, moves = [], []
    for R, t, s in res.history:
        turns.append(np.degrees(geodesic_angle(R, prev[0])))
        diag = np.linalg.norm(prev[2], axis=-1)
        moved = np.maximum(np.linalg.norm(t - prev[1], axis=-1), np.linalg.norm(s - prev[2], axis=-1))
        moves.append(moved / diag)
        prev = [np.asarray(x, np.float64) for x in (R, t, s)]
    return np.array(turns), np.array(moves)


@pytest.mark.parametrize("fit_gate", [False, True])
def test_objects_not_stopped_get_the_full_iterations_and_stopped_ones_only_below_the_threshold(
    shipped, fit_gate
) -> None:
    pts, cats, R0, t0, s0 = front_views()
    tol = (2.0, 0.02)
    full = catre.Refiner(shipped, "paper", fit_gate=fit_gate).refine(pts, cats, R0, t0, s0)
    early = catre.Refiner(shipped, "paper", fit_gate=fit_gate, early_exit=tol).refine(pts, cats, R0, t0, s0)
    ran = early.iters_run
    assert full.iters_run.tolist() == [4] * 12
    assert 0 < (ran < 4).sum() < 12  # the set has both kinds
    # the objects it did not stop: what full iterations give them
    for a, b in zip((early.R, early.t, early.s), (full.R, full.t, full.s), strict=True):
        np.testing.assert_allclose(a[ran == 4], b[ran == 4], atol=ATOL, rtol=0)
    np.testing.assert_allclose(early.fit[ran == 4], full.fit[ran == 4], atol=ATOL, rtol=0)
    if fit_gate:
        return  # the history below is the gate's pick per iteration, not the updates
    # every object: the same iterations up to its stop, then its pose repeated
    turns, moves = _updates(early, (R0, t0, s0))
    for b, k in enumerate(ran):
        for i in range(k):
            for x, y in zip(early.history[i], full.history[i], strict=True):
                np.testing.assert_allclose(x[b], y[b], atol=ATOL, rtol=0)
        for i in range(k, 4):
            for x, y in zip(early.history[i], early.history[k - 1], strict=True):
                np.testing.assert_array_equal(x[b], y[b])
        below = (turns[:, b] < tol[0]) & (moves[:, b] < tol[1])
        # stopped only by an update below the threshold, at the first one
        assert not below[: k - 1].any()
        if k < 4:
            assert below[k - 1]


def test_a_network_that_always_turns_stops_at_once_only_when_its_turn_is_below_the_threshold() -> None:
    model = turning_model(2.0)
    pts, cats, R0, t0, s0 = front_views(4)
    pri = [bundled_prior(c)[::4] for c in cats]
    pri = np.stack([p[:256] for p in pri])
    stops = catre.Refiner(model, "paper", early_exit=(3.0, 0.01)).refine(pts, pri, R0, t0, s0)
    assert stops.iters_run.tolist() == [1, 1, 1, 1]
    for R, _, _ in stops.history:
        np.testing.assert_array_equal(R, stops.history[0][0])
    goes_on = catre.Refiner(model, "paper", early_exit=(1.0, 0.01)).refine(pts, pri, R0, t0, s0)
    assert goes_on.iters_run.tolist() == [4, 4, 4, 4]
    np.testing.assert_allclose(np.degrees(geodesic_angle(goes_on.R, R0)), 8.0, atol=1e-3)


@settings(max_examples=40, deadline=None)
@given(
    deg=st.floats(0.0, 30.0),
    move=st.floats(0.0, 0.05),
    tol_deg=st.floats(0.1, 10.0),
    tol_frac=st.floats(0.001, 0.1),
    seed=st.integers(0, 2**31 - 1),
)
def test_converged_compares_the_turn_and_the_moves_with_the_threshold(deg, move, tol_deg, tol_frac, seed):
    rng = np.random.default_rng(seed)
    R = axis_angle_to_matrix(rng.normal(size=3), rng.uniform(0, math.pi))
    turn = axis_angle_to_matrix(rng.normal(size=3), math.radians(deg))
    s = rng.uniform(0.05, 0.3, 3)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    diag = np.linalg.norm(s)
    prev = Pose(*(torch.tensor(x[None], dtype=torch.float64) for x in (R, np.zeros(3), s)))
    new = Pose(*(torch.tensor(x[None], dtype=torch.float64) for x in (turn @ R, move * diag * direction, s)))
    got = bool(converged(prev, new, (tol_deg, tol_frac))[0])
    margin = 1e-6
    if deg < tol_deg - 1e-3 and move < tol_frac - margin:
        assert got
    if deg > tol_deg + 1e-3 or move > tol_frac + margin:
        assert not got


BAD_EXITS = [(1.0,), (1.0, 2.0, 3.0), "1,1", (-1.0, 0.01), (1.0, 1.5), (float("nan"), 0.01)]


@pytest.mark.parametrize("bad", BAD_EXITS)
def test_early_exit_values_are_checked(bad) -> None:
    with pytest.raises(ValueError, match="early_exit"):
        RefineOptions(early_exit=bad)


def test_early_exit_with_recrop_is_refused_naming_both() -> None:
    with pytest.raises(ValueError, match="recrop with early_exit"):
        RefineOptions(fit_gate=False, recrop=True, early_exit=(1.0, 0.01))
    assert RefineOptions(early_exit=[1, 0.01]).early_exit == (1.0, 0.01)
    assert RefineOptions(early_exit=(1, 0.01)).to_dict()["early_exit"] == [1.0, 0.01]


def test_the_command_line_sets_and_clears_early_exit(tmp_path, capsys) -> None:
    from catre.cli.common import refine_options
    from catre.cli.main import build_parser, main

    parser = build_parser()
    refine = ["refine", "--data", "d", "--init", "i", "--out", "o"]
    on = refine_options(parser.parse_args([*refine, "--early-exit", "2", "0.02"]), "refine")
    assert on.early_exit == (2.0, 0.02)
    preset = refine_options(parser.parse_args(refine), "refine").early_exit
    assert preset == catre.refiner.PRESETS["refine"].early_exit
    assert refine_options(parser.parse_args([*refine, "--no-early-exit"]), "refine").early_exit is None
    # --recrop clears the preset's early exit as it clears its fit gate; given together it is refused
    assert refine_options(parser.parse_args([*refine, "--recrop"]), "refine").early_exit is None
    with pytest.raises(ValueError, match="recrop with early_exit"):
        refine_options(parser.parse_args([*refine, "--recrop", "--early-exit", "1", "0.01"]), "refine")
    with pytest.raises(SystemExit):
        parser.parse_args([*refine, "--early-exit", "1", "0.01", "--no-early-exit"])
    code = main(["refine", "--data", str(tmp_path), "--init", str(tmp_path), "--out", str(tmp_path / "o"),
                 "--method", "icp", "--early-exit", "1", "0.01"])  # fmt: skip
    assert code == 1 and "--early-exit" in capsys.readouterr().err
