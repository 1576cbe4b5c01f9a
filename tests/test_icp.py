"""catre.baselines / ``catre baseline``: the ICP and no-refinement baselines."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from _reader_helpers import assert_copied_through, assert_json_copied_through
from _refine_helpers import identity_model
from catre.baselines import IcpRefiner, NoRefiner, icp_refine, require_open3d
from catre.cli.main import main
from catre.data.formats.nocs import load_pickle
from catre.data.formats.results import read_init_json, read_results_dir
from catre.data.inits.perturb import perturb_dataset
from catre.data.priors import bundled_prior
from catre.data.sim.synth import SynthConfig, generate_dataset
from catre.geometry.rotations import axis_angle_to_matrix, geodesic_angle, random_rotation
from catre.model import build_model
from catre.pipeline import make_refiner, refine_dataset, refine_inits


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    generate_dataset(
        out, 2, seed=11, config=SynthConfig(min_objects=3, max_objects=3), workers=1, progress=False
    )
    return out


def _pose(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return random_rotation(None, rng), np.array([0.05, -0.03, 0.8]), np.array([0.12, 0.08, 0.15])


def _observe(prior: np.ndarray, R: np.ndarray, t: np.ndarray, s: np.ndarray, seed: int = 0) -> np.ndarray:
    """The prior itself seen at ``(R, t, s)``: its points with 1 mm noise."""
    rng = np.random.default_rng(seed)
    return (prior * s) @ R.T + t + rng.normal(scale=0.001, size=prior.shape)


@pytest.mark.parametrize(
    ("method", "direction"),
    [("point", "scene-to-prior"), ("plane", "scene-to-prior"), ("point", "prior-to-scene")],
)
def test_icp_recovers_a_small_perturbation(method: str, direction: str) -> None:
    pytest.importorskip("open3d")
    prior = bundled_prior("camera")  # not symmetric: the rotation is fully observable
    R, t, s = _pose(0)
    obs = _observe(prior, R, t, s)
    R0 = axis_angle_to_matrix(np.array([1.0, 2.0, 0.5]) / math.sqrt(5.25), math.radians(6)) @ R
    t0 = t + np.array([0.008, -0.006, 0.01])
    out = icp_refine(obs, prior, R0, t0, s, method, direction)  # type: ignore[arg-type]
    assert math.degrees(float(geodesic_angle(out.R, R))) < 1.0
    assert np.linalg.norm(out.t - t) < 0.003
    np.testing.assert_array_equal(out.s, s)  # rigid methods keep the size
    assert out.fitness > 0.9


def test_icp_point_scale_recovers_the_size() -> None:
    pytest.importorskip("open3d")
    prior = bundled_prior("laptop")
    R, t, s = _pose(1)
    obs = _observe(prior, R, t, s)
    # prior-to-scene: with scene-to-prior an observed cloud lying inside a too large prior is
    # already near "its" surface, so the scale barely moves (a known local minimum of scaled ICP)
    out = icp_refine(obs, prior, R, t + 0.005, 1.15 * s, "point-scale", "prior-to-scene")
    np.testing.assert_allclose(out.s, s, rtol=0.03)
    assert np.linalg.norm(out.t - t) < 0.003
    assert math.degrees(float(geodesic_angle(out.R, R))) < 1.0


def test_icp_bad_input() -> None:
    pytest.importorskip("open3d")
    prior = bundled_prior("mug")
    R, t, s = _pose(2)
    with pytest.raises(ValueError, match="method"):
        icp_refine(prior, prior, R, t, s, "affine")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="observed"):
        icp_refine(np.zeros((2, 3)), prior, R, t, s)
    with pytest.raises(ValueError, match="s must be positive"):
        icp_refine(prior, prior, R, t, -s)


def test_missing_open3d_is_explained(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "open3d", None)  # makes `import open3d` raise ImportError
    with pytest.raises(ValueError, match=r"pip install .*open3d.*libusb-1\.0-0"):
        require_open3d()


def _pred_arrays(path: Path) -> list[dict]:
    return [load_pickle(f) for f in sorted(path.glob("results_*.pkl"))]


def test_method_none_reproduces_the_init(data: Path, tmp_path: Path) -> None:
    init = tmp_path / "init"
    perturb_dataset(data, "spd", init, seed=0, progress=False)
    out = tmp_path / "none"
    assert main(["refine", "--method", "none", "--init", str(init), "--out", str(out), "--no-progress"]) == 0
    a, b = _pred_arrays(init), _pred_arrays(out)
    assert len(a) == len(b) and sorted(p.name for p in init.iterdir()) == sorted(
        p.name for p in out.iterdir()
    )
    for da, db in zip(a, b, strict=True):
        assert_copied_through(da, db)

    js = tmp_path / "init.json"
    perturb_dataset(data, "spd", js, seed=0, fmt="json", progress=False)
    out_js = tmp_path / "none_js"
    rep = refine_dataset(data, js, out_js, NoRefiner(), progress=False)
    assert rep.done == 2 and rep.method == "none"
    assert_json_copied_through(js, out_js, size_rtol=1e-8)


def test_baseline_icp_on_synthetic_frames(data: Path, tmp_path: Path) -> None:
    pytest.importorskip("open3d")
    init = tmp_path / "init.json"
    perturb_dataset(data, "gt-noise", init, seed=0, fmt="json", progress=False)
    out = tmp_path / "icp"
    rep = refine_dataset(data, init, out, IcpRefiner("point", n_obs=256), progress=False)
    assert rep.done == 2 and rep.n_obj > 0 and rep.n_failed == 0
    res = read_results_dir(out)
    inits = read_init_json(init)
    moved = 0
    for r in res:
        assert len(r.pred) == len(inits[r.frame_id])
        moved += sum(not np.allclose(p.t, o.t) for p, o in zip(r.pred, inits[r.frame_id], strict=True))
    assert moved == rep.n_obj
    # results-format init, via the CLI, every method
    init_dir = tmp_path / "init_dir"
    perturb_dataset(data, "gt-noise", init_dir, seed=0, progress=False)
    for method in ("point-scale", "plane"):
        args = ["refine", "--method", "icp", "--data", str(data), "--init", str(init_dir)]
        args += ["--icp-method", method]
        assert main([*args, "--out", str(tmp_path / method), "--no-progress"]) == 0
        got = read_results_dir(tmp_path / method)
        assert len(got) == 2
        assert all(load_pickle(f)["refine_info"]["method"] == f"icp-{method}"
                   for f in (tmp_path / method).glob("results_*.pkl"))  # fmt: skip


def test_icp_and_catre_see_identical_inputs(data: Path, tmp_path: Path) -> None:
    """The baseline gets CATRE's masks, sampled points and seeds, object by object."""
    pytest.importorskip("open3d")
    from catre.data.formats import nocs
    from catre.data.inits.sources import read_inits

    init = tmp_path / "init"
    perturb_dataset(data, "spd", init, seed=0, progress=False)
    catre_ref = make_refiner("catre", identity_model("catre_256"), seed=3)  # never diverges
    icp_ref = make_refiner("icp", build_model("catre_256"), seed=3)
    assert icp_ref.n_obs == catre_ref.n_obs == 256
    for f in read_inits(init):
        frame = nocs.read_frame(data, f.frame_id)
        a = refine_inits(catre_ref, f, frame, iters=1)
        b = refine_inits(icp_ref, f, frame)
        assert a.mask_source == b.mask_source and all(a.mask_source)
        assert a.result is not None and b.result is not None
        np.testing.assert_array_equal(a.result.points, b.result.points)
        np.testing.assert_array_equal(a.n_valid, b.n_valid)
        assert (a.result.points != 0).any()
