"""BOP19 matching and AR (catre.eval.bop_protocol) and ``catre eval bop``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from _bop_helpers import IMAGES, SCENE_ID, K, gt_estimates, make_bop_dataset
from catre.cli.main import main
from catre.data.formats.bop_results import BopEstimate, write_bop_results
from catre.eval.bop_protocol import BopObjectModel, BopReport, evaluate_image, match_greedy, valid_gts


@pytest.fixture(scope="module")
def bop(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return make_bop_dataset(tmp_path_factory.mktemp("bop"))


def _eval(bop: tuple[Path, Path], ests: list[BopEstimate], tmp_path: Path, *extra: str) -> dict:
    res = write_bop_results(tmp_path / "res.csv", ests)
    out = tmp_path / "ar.json"
    cmd = ["eval", "bop", str(res), "--data", str(bop[0]), "--models", str(bop[1]), "--json", str(out)]
    assert main([*cmd, "--no-progress", *extra]) == 0
    return json.loads(out.read_text())


def test_match_greedy_by_score_and_error() -> None:
    th = np.array([10.0])
    # the best-scored estimate takes its nearest gt; the next one may not take it again
    m = match_greedy(np.array([[0.0, 50.0], [1.0, 60.0]]), np.array([0.9, 0.8]), th)
    assert m.shape == (2, 1, 1) and m[:, 0, 0].tolist() == [True, False]
    # the first takes gt 1 (smaller error), which leaves gt 0 to the second
    m = match_greedy(np.array([[2.0, 1.0], [3.0, 100.0]]), np.array([0.9, 0.8]), th)
    assert m[:, 0, 0].tolist() == [True, True]
    # scores decide the order, not the row order: the high-scored row takes gt 0
    m = match_greedy(np.array([[5.0, 50.0], [1.0, 50.0]]), np.array([0.1, 0.9]), np.array([3.0, 10.0]))
    assert m[0, 0].tolist() == [True, True] and m[1, 0].tolist() == [False, False]
    # per threshold: at 3 only the second estimate is correct for gt 0; at 10 both are
    m = match_greedy(np.array([[5.0], [1.0]]), np.array([0.9, 0.1]), np.array([3.0, 10.0]))
    assert m[0, 0].tolist() == [True, True]
    # (E, G, K) errors, NaN is never correct, no gt
    m = match_greedy(np.full((1, 2, 3), np.nan), np.ones(1), th)
    assert m.shape == (2, 3, 1) and not m.any()
    assert match_greedy(np.zeros((1, 0)), np.ones(1), th).shape == (0, 1, 1)


def test_valid_gts() -> None:
    assert valid_gts([0.5, 0.05, None]).tolist() == [True, False, True]
    assert valid_gts([0.2, 0.9, 0.5], inst_count=2).tolist() == [False, True, True]


def _model(oid: int = 1) -> BopObjectModel:
    pts = np.random.default_rng(0).uniform(-20, 20, (50, 3))
    return BopObjectModel(oid, pts, np.eye(4)[None], 60.0)


def test_evaluate_image_two_instances_and_top_n() -> None:
    R = np.stack([np.eye(3)] * 2)
    t_gt = np.array([[-60.0, 0, 500], [60.0, 0, 500]])
    kw = dict(models={1: _model()}, K=K, image_width=640, errors=("mssd", "mspd"))
    # two estimates, both near instance 0: instance 1 is missed
    t_est = np.array([[-60.0, 0, 500], [-59.0, 0, 500]])
    (r,) = evaluate_image(1, 0, [1, 1], [0.9, 0.8], R, t_est, [1, 1], R, t_gt, [1.0, 1.0], **kw)
    assert r.n_gt == 2 and r.correct["mssd"].shape == (2, 10)
    assert r.correct["mssd"][0].all() and not r.correct["mssd"][1].any()
    # swapped order and scores: both found
    (r,) = evaluate_image(1, 0, [1, 1], [0.2, 0.8], R, t_gt[::-1], [1, 1], R, t_gt, [1.0, 1.0], **kw)
    assert r.correct["mssd"].all() and r.correct["mspd"].all()
    # one instance: only the best-scored estimate counts (BOP19 top-n), a perfect low-scored one not
    (r,) = evaluate_image(
        1, 0, [1, 1], [0.9, 0.1], R, [[0, 0, 900.0], t_gt[0]], [1], R[:1], t_gt[:1], [1.0], **kw
    )
    assert r.n_est == 1 and r.n_est_all == 2 and not r.correct["mssd"].any()
    # a gt below the visibility limit is not counted, nor is the estimate that finds it a hit
    res = evaluate_image(1, 0, [1], [0.9], R[:1], t_gt[:1], [1, 1], R, t_gt, [0.05, 1.0], **kw)
    assert res[0].n_gt == 1 and not res[0].correct["mssd"].any()
    rep = BopReport(res, ("mssd", "mspd"))
    assert rep.ar("mssd") == 0.0 and np.isnan(rep.ar("vsd")) and np.isnan(rep.ar_all())


def test_eval_bop_cli_gt_is_perfect(bop: tuple[Path, Path], tmp_path: Path, capsys) -> None:
    s = _eval(bop, gt_estimates(), tmp_path, "--per-object")
    assert s["AR_MSSD"] == s["AR_MSPD"] == s["AR_VSD"] == s["AR"] == 1.0
    assert s["n_gt"] == sum(len(v) for v in IMAGES.values()) and s["n_images"] == len(IMAGES)
    assert set(s["per_object"]) == {"1", "2"} and s["per_object"]["1"]["n_gt"] == 3
    assert "AR_MSSD" in capsys.readouterr().out


def test_eval_bop_cli_far_off_and_missing(bop: tuple[Path, Path], tmp_path: Path) -> None:
    shift = np.array([500.0, 0, 0])  # mm: out of the image
    far = [BopEstimate(e.scene_id, e.im_id, e.obj_id, e.score, e.R, e.t + shift) for e in gt_estimates()]
    s = _eval(bop, far, tmp_path)
    assert s["AR_MSSD"] == s["AR_MSPD"] == s["AR_VSD"] == s["AR"] == 0.0
    # image 2 without an estimate: its gt counts as a miss
    some = [e for e in gt_estimates() if e.im_id != 2]
    s = _eval(bop, some, tmp_path, "--errors", "mssd", "mspd")
    n = sum(len(v) for v in IMAGES.values())
    assert s["AR_MSSD"] == pytest.approx((n - 1) / n) and s["AR_VSD"] is None and s["AR"] is None
    # estimates of an image outside the split are reported, not used
    extra = [*some, BopEstimate(SCENE_ID + 1, 0, 1, 1.0, np.eye(3), [0, 0, 500.0])]
    assert _eval(bop, extra, tmp_path, "--errors", "mssd")["n_estimates_outside_evaluated_images"] == 1


def test_eval_bop_cli_targets(bop: tuple[Path, Path], tmp_path: Path) -> None:
    targets = tmp_path / "targets.json"
    targets.write_text(json.dumps([{"scene_id": SCENE_ID, "im_id": 1, "obj_id": 1, "inst_count": 2}]))
    ests = [e for e in gt_estimates() if e.im_id == 1 and e.obj_id == 1][:1]
    s = _eval(bop, ests, tmp_path, "--errors", "mssd", "--targets", str(targets))
    assert s["n_gt"] == 2 and s["AR_MSSD"] == 0.5


def test_eval_bop_symmetries_match_the_raw_models_info(tmp_path):
    """`catre eval bop` takes the symmetries from the validated info: same transforms as the file's."""
    from catre.data.formats.bop import load_models_info
    from catre.eval.bop import symmetry_transformations, symmetry_transforms

    flip = np.diag([-1.0, 1.0, -1.0, 1.0])
    flip[:3, 3] = [2.0, 0.0, -3.0]  # mm
    entry = {"diameter": 100.0, "min_x": -50.0, "min_y": -40.0, "min_z": -30.0, "size_x": 100.0,
             "size_y": 80.0, "size_z": 60.0, "symmetries_discrete": [list(flip.ravel())],
             "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [1.0, 2.0, 0.0]}]}  # fmt: skip
    path = tmp_path / "models_info.json"
    path.write_text(json.dumps({"1": entry}))
    info = load_models_info(path)[1]
    mm = symmetry_transforms(info.symmetries_discrete, info.symmetries_continuous, unit_scale=1000.0)
    np.testing.assert_allclose(mm, symmetry_transformations(entry), atol=1e-9)
