"""Per-category rotation iterations (``Refiner(rot_iters=...)``): after a category's first K
iterations its rotation is held while the network keeps refining translation and size."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import catre
from _refine_helpers import identity_model, turning_model
from catre.data.priors import bundled_prior
from catre.geometry.rotations import geodesic_angle
from catre.pipeline import make_refiner


def _turning_and_shifting(deg: float = 8.0) -> catre.CATRE:
    """Turns every estimate by ``deg`` and moves it along x at every iteration, whatever it sees."""
    model = turning_model(deg)
    with torch.no_grad():
        model.ts_head.fc_t.bias.copy_(torch.tensor([0.2, 0.0, 0.0]))
    return model


def _objects():
    """A camera and a mug, 256 points each (N_o: used as given), both at the same pose."""
    R, t, s = np.eye(3), np.array([0.02, -0.01, 0.7]), np.array([0.12, 0.09, 0.1])
    pts = []
    for c in ("camera", "mug"):
        visible = bundled_prior(c)
        visible = visible[visible[:, 2] < 0.1][:256]
        pts.append(visible * s @ R.T + t)
    return np.stack(pts), np.stack([R, R]), np.stack([t, t]), np.stack([s, s])


def _degrees(history, b: int, R0: np.ndarray) -> list[int]:
    return [round(math.degrees(float(geodesic_angle(h[0][b], R0)))) for h in history]


@pytest.mark.parametrize("draws", [1, 2])
def test_a_held_category_keeps_its_rotation_while_translation_and_size_are_refined(draws: int) -> None:
    pts, R, t, s = _objects()
    ref = catre.Refiner(_turning_and_shifting(), fit_gate=False, draws=draws, rot_iters={"camera": 1})
    out = ref.refine(pts, ["camera", "mug"], R, t, s, iters=4)
    assert _degrees(out.history, 0, R[0]) == [8, 8, 8, 8]  # the camera turns in iteration 1 only
    assert _degrees(out.history, 1, R[1]) == [8, 16, 24, 32]  # the mug every iteration
    xs = [float(t[0, 0])] + [float(h[1][0, 0]) for h in out.history]
    assert all(np.diff(xs) > 1e-3)  # its translation still moves every iteration
    # the same network without the hold turns both
    free = catre.Refiner(_turning_and_shifting(), fit_gate=False, draws=draws).refine(
        pts, ["camera", "mug"], R, t, s, iters=4
    )
    assert _degrees(free.history, 0, R[0]) == [8, 16, 24, 32]
    np.testing.assert_allclose(free.history[-1][0][1], out.history[-1][0][1], atol=1e-5)  # mug alike


def test_the_hold_needs_the_category_and_zero_never_turns() -> None:
    pts, R, t, s = _objects()
    ref = catre.Refiner(_turning_and_shifting(), fit_gate=False, rot_iters={"camera": 0})
    named = ref.refine(pts[0], "camera", R[0], t[0], s[0], iters=3)
    np.testing.assert_allclose(named.R, R[0], atol=1e-6)  # 0: the camera's box never turns
    assert named.t[0] > t[0, 0] + 1e-3
    # prior points instead of a name: the category is unknown, nothing is held
    points = ref.refine(pts[0], bundled_prior("camera"), R[0], t[0], s[0], iters=3)
    assert round(math.degrees(float(geodesic_angle(points.R, R[0])))) == 24  # 3 x 8°


def test_refine_frame_holds_by_category_with_and_without_recrop() -> None:
    H, W = 48, 64
    K = np.array([[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]])
    depth = np.full((H, W), 0.7, np.float32)
    masks = np.ones((2, H, W), bool)
    R, t, s = np.stack([np.eye(3)] * 2), np.array([[0.0, 0.0, 0.7]] * 2), np.array([[0.3, 0.3, 0.3]] * 2)
    for recrop in (False, True):
        ref = catre.Refiner(
            turning_model(8.0), fit_gate=False, rot_iters={"camera": 2}, recrop=recrop, early_exit=None
        )
        out = ref.refine_frame(depth, K, masks, ["camera", "bowl"], R, t, s, iters=3)
        assert out.ok.all()
        assert _degrees(out.history, 0, R[0]) == [8, 16, 16]
        assert _degrees(out.history, 1, R[1]) == [8, 16, 24]


def test_rot_iters_is_checked_defaulted_and_refused_where_it_cannot_act() -> None:
    from catre.cli.common import refine_options
    from catre.cli.main import build_parser
    from catre.model.pretrained import get_entry

    for bad, what in (({"cat": 1}, "unknown"), ({"camera": -1}, "camera"), ({"camera": 1.5}, "camera"),
                      (["camera"], "map")):  # fmt: skip
        with pytest.raises(ValueError, match=f"rot_iters.*{what}|{what}.*rot_iters"):
            catre.Refiner(identity_model(), rot_iters=bad)
    with pytest.raises(ValueError, match="rot_iters: an instance-level"):
        catre.Refiner(identity_model("catre_instance_256"), rot_iters={"camera": 1})
    with pytest.raises(ValueError, match="rot_iters"):
        make_refiner("icp", identity_model(), rot_iters={"camera": 1})
    assert catre.Refiner(identity_model()).options.rot_iters == {}  # the class itself: every iteration
    # the hold belongs to the shipped weights' registry entry: other weights get none unless asked
    entry = get_entry("catre_synth_256")
    assert make_refiner("catre", identity_model(), entry=entry).options.rot_iters == {"camera": 2}
    assert make_refiner("catre", identity_model()).options.rot_iters == {}
    assert make_refiner("catre", identity_model(), rot_iters={}, entry=entry).options.rot_iters == {}
    assert make_refiner("catre", identity_model("catre_instance_256")).options.rot_iters == {}
    parser = build_parser()
    refine = ["refine", "--data", "d", "--init", "i", "--out", "o"]

    def hold(*args: str) -> object:
        return refine_options(parser.parse_args([*refine, *args]), "refine").rot_iters

    assert hold() is None  # the weights' own
    assert hold("--official", "x.pth") == {}  # the paper preset: as the reference
    assert hold("--rot-iters", "none") == {}
    assert hold("--rot-iters", "camera=1", "mug=3") == {"camera": 1, "mug": 3}
    with pytest.raises(ValueError, match="--rot-iters"):
        hold("--rot-iters", "camera")
