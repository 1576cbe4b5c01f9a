"""``catre eval`` refuses inputs that do not belong together instead of scoring them: ``nocs --compare``
of two results sets whose ground truth differs for a frame id, ``tracking`` of a ``catre track`` folder
that lacks frames its run wrote (issue "Hostile inputs, round two": no silent wrong result)."""

from __future__ import annotations

import hashlib
import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from _refine_helpers import identity_model
from catre.cli.main import main
from catre.data.formats.results import read_raw_results
from catre.eval.nocs import evaluate_nocs, ground_truth_difference
from catre.eval.tracking import check_track_run
from catre.geometry.rotations import random_rotation

KEYS = ("iou_25", "iou_50", "iou_75", "5deg_2cm", "5deg_5cm", "10deg_2cm", "10deg_5cm", "5deg", "2cm")
TRACK_KEYS = ("miou", "rot_err_deg", "trans_err_cm", "acc_5deg_5cm", "n_frames", "per_class", "all_frames")


def _tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


# ----------------------------------------------------------------------------- nocs --compare
def _frames(seed: int, n: int = 3) -> list[dict]:
    """``n`` frames ``scene_1/000k`` of three objects (classes 1, 4, 6), predictions near the gt."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        gt_RTs = np.stack([np.eye(4) for _ in range(3)])
        for i in range(3):
            gt_RTs[i, :3, :3] = 0.3 * random_rotation(rng=rng)
            gt_RTs[i, :3, 3] = (0.3 * i - 0.3, 0.05 * k, 1.0)
        pred_RTs = gt_RTs.copy()
        pred_RTs[:, :3, 3] += rng.normal(0, 0.02, (3, 3))
        out.append({
            "image_path": f"scene_1/{k:04d}",
            "gt_class_ids": np.array([1, 4, 6], dtype=np.int32),
            "gt_RTs": gt_RTs,
            "gt_scales": np.array([[0.6, 1.0, 0.8]] * 3),
            "gt_handle_visibility": np.array([1, 1, 1], dtype=np.int32),
            "pred_class_ids": np.array([1, 4, 6], dtype=np.int32),
            "pred_bboxes": np.ones((3, 4), dtype=np.int32),
            "pred_RTs": pred_RTs,
            "pred_scales": np.array([[0.6, 1.0, 0.8]] * 3),
            "pred_scores": np.array([0.9, 0.8, 0.7], dtype=np.float32),
        })  # fmt: skip
    return out


def _write(d: Path, imgs: list[dict]) -> Path:
    d.mkdir()
    for img in imgs:
        name = img["image_path"].replace("/", "_")
        with (d / f"results_{name}.pkl").open("wb") as f:
            pickle.dump(img, f)
    return d


def _other_gt(key: str):
    def edit(d: dict) -> None:
        if key == "gt_class_ids":
            d[key] = np.array([1, 4, 5], dtype=np.int32)  # a laptop where the other set has a mug
        elif key == "gt_RTs":
            d[key] = d[key].copy()
            d[key][2, 0, 3] += 0.01  # 1 cm
        elif key == "gt_scales":
            d[key] = d[key] * 1.1
        elif key == "gt_handle_visibility":
            d[key] = np.array([1, 1, 0], dtype=np.int32)  # the mug's handle: hidden, so symmetric
        elif key == "one object less":
            for k in ("gt_class_ids", "gt_RTs", "gt_scales", "gt_handle_visibility"):
                d[k] = d[k][:2]

    return edit


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ("gt_class_ids", "gt_class_ids[2]: 5 vs 6"),  # OTHER first, as the message names it
        ("gt_RTs", "gt_RTs[2, 0, 3]"),
        ("gt_scales", "gt_scales[0, 0]"),
        ("gt_handle_visibility", "gt_handle_visibility[2]: 0 vs 1"),
        ("one object less", "gt_class_ids: shape (2,) vs (3,)"),
    ],
)
def test_compare_refuses_other_ground_truth_for_a_frame(tmp_path: Path, capsys, change: str, words: str):
    ours = _frames(1)
    theirs = _frames(1)
    _other_gt(change)(theirs[1])
    a, b = _write(tmp_path / "a", ours), _write(tmp_path / "b", theirs)
    before = _tree_digest(tmp_path)
    out = tmp_path / "s.json"
    assert main(["eval", "nocs", str(a), "--compare", str(b), "--json", str(out)]) == 1
    err = capsys.readouterr().err
    assert (
        f"--compare: {b / 'results_scene_1_0001.pkl'} and {a / 'results_scene_1_0001.pkl'} hold different "
        f"ground truth for frame 'scene_1/0001' ({words}" in err
    ), err
    assert "1 of the 3 shared frames differ" in err and "Traceback" not in err
    assert _tree_digest(tmp_path) == before and not out.exists()  # nothing read changed, nothing written


def test_compare_of_the_same_ground_truth_scores_as_before(tmp_path: Path, capsys):
    ours = _frames(2)
    theirs = _frames(2)
    for d in theirs:  # other predictions; the same gt written another way (float32, no handle key)
        d["pred_RTs"] = d["pred_RTs"].copy()
        d["pred_RTs"][:, 1, 3] += 0.03
        d["gt_RTs"] = d["gt_RTs"].astype(np.float32)
        del d["gt_handle_visibility"]
    a, b = _write(tmp_path / "a", ours), _write(tmp_path / "b", theirs)
    out = tmp_path / "s.json"
    assert main(["eval", "nocs", str(a), "--compare", str(b), "--labels", "A", "B", "--json", str(out)]) == 0
    assert "Traceback" not in capsys.readouterr().err
    s = json.loads(out.read_text())
    for label, imgs in (("A", ours), ("B", theirs)):  # each set's own numbers, as without --compare
        ref = evaluate_nocs(imgs).summary()
        assert all(s[label][k] == pytest.approx(ref[k], abs=1e-9) for k in KEYS), label
    assert s["A"]["5deg_2cm"] != s["B"]["5deg_2cm"]  # the two sets do differ


def test_ground_truth_difference_tolerance_and_keys():
    a = _frames(3, n=1)[0]
    b = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in a.items()}
    assert ground_truth_difference(a, b) is None
    b["gt_RTs"][0, 0, 3] += 5e-7  # float32 rounding of metres: the same gt
    b["pred_RTs"][:] = 0  # predictions are not ground truth
    assert ground_truth_difference(a, b) is None
    b["gt_RTs"][0, 0, 3] += 1e-5
    assert ground_truth_difference(a, b).startswith("gt_RTs[0, 0, 3]: ")
    c = dict(a, gt_bboxes=np.array([[1, 2, 3, 4]] * 3))
    assert ground_truth_difference(a, c) is None  # a key only one has cannot be compared
    d = dict(c, gt_bboxes=np.array([[1, 2, 3, 5]] * 3))
    assert ground_truth_difference(c, d) is None  # nor one the score does not read
    e = dict(a, gt_handle_visibility=np.array([1, 1, 0]))
    f = {k: v for k, v in a.items() if k != "gt_handle_visibility"}  # absent: all visible
    assert ground_truth_difference(a, f) is None
    assert ground_truth_difference(e, f).startswith("gt_handle_visibility[2]: 0 vs 1")


# ----------------------------------------------------------------------------- eval tracking
N_FRAMES = 4


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """``catre track`` outputs of one 4-frame sequence with an identity network (tracks go on from
    frame to frame): ``full``; ``broken`` (frame 0001's depth is unreadable: skipped by the run);
    ``data_gap`` (the data has no frame 0001)."""
    from catre.data.camera import Intrinsics
    from catre.data.sim.synth import SynthConfig, generate_dataset
    from catre.model.checkpoint import save_checkpoint

    root = tmp_path_factory.mktemp("track_runs")
    small = Intrinsics(295.5, 295.1, 161.3, 122.1, width=320, height=240)  # REAL275's at half size: faster
    cfg = SynthConfig(
        intrinsics=small, frames_per_scene=N_FRAMES, min_objects=2, max_objects=2, sequence=True,
        moving_objects=True,
    )  # fmt: skip
    generate_dataset(root / "data", 1, seed=2, config=cfg, progress=False)
    ckpt = save_checkpoint(root / "identity.pt", identity_model())
    shutil.copytree(root / "data", root / "data_broken")
    (root / "data_broken" / "scene_1" / "0001_depth.png").write_bytes(b"not a png")
    shutil.copytree(root / "data", root / "data_gap")
    for f in (root / "data_gap" / "scene_1").glob("0001_*"):
        f.unlink()
    out = {}
    for name, data in (("full", "data"), ("broken", "data_broken"), ("data_gap", "data_gap")):
        out[name] = root / "out" / name
        args = ["track", "--data", str(root / data), "--out", str(out[name]), "--ckpt", str(ckpt)]
        assert main([*args, "--iters", "1", "--no-progress"]) == 0
    return out


def _copy(run: Path, tmp_path: Path, *drop: str) -> Path:
    d = tmp_path / run.name
    shutil.copytree(run, d)
    for name in drop:
        (d / name).unlink()
    return d


def _eval_refused(d: Path, capsys) -> str:
    """Run ``catre eval tracking d --json``: refused (exit 1, no traceback), inputs unchanged."""
    before = _tree_digest(d)
    out = d.parent / "m.json"
    capsys.readouterr()
    assert main(["eval", "tracking", str(d), "--json", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("catre eval: error: ") and "Traceback" not in err, err
    assert _tree_digest(d) == before and not out.exists()
    return err


def test_a_complete_run_scores_as_catre_track_did(runs: dict[str, Path], tmp_path: Path, capsys):
    for name in ("full", "broken", "data_gap"):  # frames the run skipped, or the data lacks, are no gap
        js = tmp_path / f"{name}.json"
        capsys.readouterr()
        assert main(["eval", "tracking", str(runs[name]), "--json", str(js)]) == 0
        assert "warning" not in capsys.readouterr().err
        tm = json.loads((runs[name] / "tracking_metrics.json").read_text())
        ev = json.loads(js.read_text())
        assert all(ev[k] == tm[k] for k in TRACK_KEYS), name  # exactly
    assert check_track_run(runs["full"], read_raw_results(runs["full"])) == []


def test_a_frame_gone_is_refused_naming_it(runs: dict[str, Path], tmp_path: Path, capsys):
    for k, gone in enumerate(("0003", "0001", "0000")):  # the last, a middle and the first frame
        d = _copy(runs["full"], tmp_path / str(k), f"results_scene_1_{gone}.pkl")
        err = _eval_refused(d, capsys)
        assert (
            f"{d}: the folder's frames are not the 4 that {d / 'tracking_metrics.json'} records (missing: "
            f"scene_1/{gone}) (files deleted or added after the run" in err
        ), err
        with pytest.raises(ValueError, match=rf"missing: scene_1/{gone}\)"):
            check_track_run(d, read_raw_results(d))
    # a frame the run skipped as broken is not one it wrote: not missing
    d = _copy(runs["broken"], tmp_path / "b", "results_scene_1_0003.pkl")
    err = _eval_refused(d, capsys)
    assert "the folder's frames are not the 3 that" in err and "(missing: scene_1/0003)" in err, err


def test_a_frame_of_another_run_is_refused(runs: dict[str, Path], tmp_path: Path, capsys):
    d = _copy(runs["data_gap"], tmp_path)  # its data had no frame 0001
    shutil.copy(runs["full"] / "results_scene_1_0001.pkl", d)  # a frame of another run mixed in
    err = _eval_refused(d, capsys)
    assert "records (not the run's: scene_1/0001)" in err, err


def test_without_metrics_a_warning_and_the_frames_present_are_scored(
    runs: dict[str, Path], tmp_path: Path, capsys
):
    d = _copy(runs["full"], tmp_path, "results_scene_1_0001.pkl", "tracking_metrics.json")
    before = _tree_digest(d)
    capsys.readouterr()
    assert main(["eval", "tracking", str(d)]) == 0
    err = capsys.readouterr().err
    assert f"warning: {d} has no tracking_metrics.json" in err and "Traceback" not in err
    assert _tree_digest(d) == before
    assert len(check_track_run(d, read_raw_results(d))) == 1


def test_metrics_that_do_not_match_the_files_are_refused(runs: dict[str, Path], tmp_path: Path, capsys):
    d = _copy(runs["full"], tmp_path)
    metrics = d / "tracking_metrics.json"
    m = json.loads(metrics.read_text())
    assert m["frame_ids"] == [f"scene_1/{i:04d}" for i in range(N_FRAMES)]
    old = {k: v for k, v in m.items() if k != "frame_ids"}  # written by an older version: a count only
    metrics.write_text(json.dumps({**old, "frames": 3}))
    err = _eval_refused(d, capsys)
    words = "records 3 frames written by the catre track run, but the folder holds the results of 4"
    assert f"{metrics} {words}" in err, err
    metrics.write_text(json.dumps(old))
    assert check_track_run(d, read_raw_results(d)) == []  # the count agrees
    metrics.write_text("{not json")
    err = _eval_refused(d, capsys)
    assert f"{metrics}: not a readable catre track metrics file" in err
    metrics.write_text(json.dumps({**m, "frames": "four"}))
    err = _eval_refused(d, capsys)
    assert f"{metrics}: 'frames' must be a whole number >= 0, got 'four'" in err
    metrics.write_text(json.dumps({**m, "frame_ids": "scene_1/0000"}))
    err = _eval_refused(d, capsys)
    assert f"{metrics}: 'frame_ids' must be a list of frame ids" in err
