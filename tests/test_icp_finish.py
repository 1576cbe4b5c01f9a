"""The instance-level ICP finish (``RefineOptions.icp_finish``): never a worse fit than CATRE's,
on by default at the instance level, off in ``paper`` and at the category level, reported."""

from __future__ import annotations

import numpy as np
import pytest

from _refine_helpers import identity_model, turning_model
from catre import PRESETS, RefineOptions, Refiner
from catre.cli.common import add_refine_args, refine_options
from catre.geometry.rotations import axis_angle_to_matrix, geodesic_angle, random_rotation

pytest.importorskip("open3d")


def _model_and_views(n: int = 6, seed: int = 0) -> tuple[np.ndarray, ...]:
    """An irregular model (a wavy cylinder, 1500 points, metres) and ``n`` partial views of it with
    ground-truth poses, plus inits 3-8 degrees and 5-10 mm off."""
    rng = np.random.default_rng(seed)
    th, h = rng.uniform(0, 2 * np.pi, 1500), rng.uniform(-0.06, 0.06, 1500)
    r = 0.035 + 0.008 * np.sin(3 * th) + 0.01 * h
    model = np.stack([r * np.cos(th), h, r * np.sin(th)], 1)
    pts, R_gt, t_gt, R0, t0 = [], [], [], [], []
    for _ in range(n):
        R = random_rotation(rng=rng)
        t = np.array([0.0, 0.0, 0.7]) + rng.normal(scale=0.05, size=3)
        cam = model @ R.T + t
        visible = cam[:, 2] < t[2]  # the half facing the camera
        pts.append(cam[visible][:400] + rng.normal(scale=0.001, size=(min(400, visible.sum()), 3)))
        axis = rng.normal(size=3)
        R0.append(axis_angle_to_matrix(axis / np.linalg.norm(axis), np.radians(rng.uniform(3, 8))) @ R)
        d = rng.normal(size=3)
        t0.append(t + d / np.linalg.norm(d) * rng.uniform(0.005, 0.01))
        R_gt.append(R)
        t_gt.append(t)
    n_min = min(len(p) for p in pts)
    obs = np.stack([p[:n_min] for p in pts])
    models = np.broadcast_to(model, (n, *model.shape)).copy()
    return obs, models, np.stack(R0), np.stack(t0), np.stack(R_gt), np.stack(t_gt)


def test_presets_finish_at_the_instance_level_only_and_never_in_paper() -> None:
    assert PRESETS["paper"].icp_finish is None
    assert all(PRESETS[p].icp_finish is not None for p in ("refine", "fast", "track"))
    cat = Refiner(identity_model("catre_256"), "fast")
    assert cat.options.icp_finish is None  # resolved: no model to align
    inst = Refiner(identity_model("catre_instance_256"), "fast")
    assert inst.options.icp_finish == PRESETS["fast"].icp_finish
    assert inst.settings()["icp_finish"] == PRESETS["fast"].icp_finish


@pytest.mark.parametrize("bad", [True, 0, 0.0, 1.0, -0.1, "0.1", float("nan"), [0.1]])
def test_icp_finish_must_be_a_fraction(bad: object) -> None:
    with pytest.raises(ValueError, match="icp_finish"):
        RefineOptions(icp_finish=bad)  # type: ignore[arg-type]


def test_the_finish_moves_a_still_init_onto_the_model_and_never_fits_worse() -> None:
    obs, models, R0, t0, R_gt, t_gt = _model_and_views()
    still = identity_model("catre_instance_256")  # CATRE leaves every init where it is
    off = Refiner(still, "fast", icp_finish=None).refine(obs, models, R0, t0)
    on = Refiner(still, "fast").refine(obs, models, R0, t0)
    assert off.icp is None and on.icp is not None
    np.testing.assert_allclose(off.R, R0, atol=1e-5)  # the network did nothing
    assert np.all(on.fit >= off.fit)  # the fit gate's rule holds for the finish
    np.testing.assert_allclose(on.icp.fit_before, off.fit)
    kept = on.icp.kept
    assert kept.sum() >= len(kept) - 1
    err_off = np.degrees(geodesic_angle(off.R, R_gt))
    err_on = np.degrees(geodesic_angle(on.R, R_gt))
    assert np.all(err_on[kept] < err_off[kept])
    assert np.all(np.linalg.norm(on.t - t_gt, axis=1)[kept] < np.linalg.norm(off.t - t_gt, axis=1)[kept])
    # where ICP's pose is not kept, the result is CATRE's, bit for bit
    np.testing.assert_array_equal(on.R[~kept], off.R[~kept])
    # the history's last entry is the result
    np.testing.assert_array_equal(on.history[-1][0], on.R)
    assert np.all(on.icp.rot_deg[kept] > 0) and np.all(np.isfinite(on.icp.trans_mm))


def test_a_worse_icp_pose_is_not_returned(monkeypatch: pytest.MonkeyPatch) -> None:
    """An ICP that throws the object 20 degrees off is scored and dropped: the result stays CATRE's."""
    from catre.geometry.icp import IcpResult
    from catre.refiner import loop

    def wild(obs, prior, R, t, s, *args, **kwargs):
        return IcpResult(axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), np.radians(20)) @ R, t + 0.02, s,
                         1.0, 0.0)  # fmt: skip

    monkeypatch.setattr(loop, "icp_refine", wild)
    obs, models, R0, t0, *_ = _model_and_views(4, seed=1)
    still = identity_model("catre_instance_256")
    off = Refiner(still, "fast", icp_finish=None).refine(obs, models, R0, t0)
    on = Refiner(still, "fast").refine(obs, models, R0, t0)
    assert not on.icp.kept.any()
    np.testing.assert_array_equal(on.R, off.R)
    np.testing.assert_array_equal(on.t, off.t)
    np.testing.assert_array_equal(on.fit, off.fit)
    assert np.all(on.icp.fit_icp < on.icp.fit_before)
    np.testing.assert_allclose(on.icp.rot_deg, 20.0, atol=1e-3)


def test_the_finish_runs_after_the_gate_on_a_wandering_network() -> None:
    """A network that turns every estimate 10 degrees: the gate keeps the best iteration, the finish
    starts from it; a single object gives scalars."""
    obs, models, R0, t0, R_gt, _ = _model_and_views(1, seed=2)
    ref = Refiner(turning_model(10.0, "catre_instance_256"), "fast")
    out = ref.refine(obs[0], models[0], R0[0], t0[0])
    assert out.R.shape == (3, 3) and np.ndim(out.icp.kept) == 0
    assert float(np.degrees(geodesic_angle(out.R, R_gt[0]))) < 3.0


def test_the_command_line_sets_and_clears_the_finish() -> None:
    import argparse

    p = argparse.ArgumentParser()
    add_refine_args(p, "fast")
    assert refine_options(p.parse_args([]), "fast").icp_finish == PRESETS["fast"].icp_finish
    assert refine_options(p.parse_args(["--no-icp-finish"]), "fast").icp_finish is None
    assert refine_options(p.parse_args(["--icp-finish", "0.2"]), "fast").icp_finish == 0.2
    assert refine_options(p.parse_args(["--preset", "paper"]), "fast").icp_finish is None
    with pytest.raises(SystemExit):
        p.parse_args(["--icp-finish", "0.2", "--no-icp-finish"])


def test_a_missing_open3d_is_explained_naming_the_option(monkeypatch: pytest.MonkeyPatch) -> None:
    from catre.refiner import catre as catre_mod

    def missing() -> None:
        raise ValueError("Open3D is needed for the ICP baseline: pip install 'open3d>=0.18'")

    monkeypatch.setattr(catre_mod, "require_open3d", missing)
    with pytest.raises(ValueError, match=r"icp_finish: Open3D .* --no-icp-finish"):
        Refiner(identity_model("catre_instance_256"), "fast")
    Refiner(identity_model("catre_instance_256"), "fast", icp_finish=None)  # off: no Open3D needed
    Refiner(identity_model("catre_256"), "fast")  # category level: never needs it
