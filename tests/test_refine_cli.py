"""``catre refine`` and ``Refiner.refine_frame`` on a tiny synthetic set."""

from __future__ import annotations

import dataclasses
import pickle
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import catre
from _reader_helpers import assert_copied_through, assert_json_copied_through
from _refine_helpers import identity_model
from catre.cli.main import main
from catre.data.formats.nocs import list_frames, load_pickle, read_frame
from catre.data.formats.results import (
    ImageResult,
    read_init_json,
    read_results_dir,
    result_from_dict,
    write_init_json,
    write_results_pkl,
)
from catre.data.sim.synth import SynthConfig, generate_dataset
from catre.data.types import ObjectAnnotation
from catre.eval.nocs import evaluate_nocs
from catre.geometry.rotations import perturb_rotation
from catre.geometry.symmetry import CATEGORIES
from catre.model.checkpoint import save_checkpoint

SMALL = ["--random-weights", "--config", "catre_256", "--no-progress"]


def _perturbed(objs: list[ObjectAnnotation], rng: np.random.Generator) -> list[ObjectAnnotation]:
    return [
        ObjectAnnotation(
            inst_id=i,
            category=o.category,
            class_id=o.class_id,
            R=perturb_rotation(o.R, np.deg2rad(5.0), rng),
            t=o.t + rng.normal(0, 0.01, 3),
            size=o.size * 1.05,
            bbox=o.bbox,
            score=0.9,
        )
        for i, o in enumerate(objs)
    ]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """(data, results-pkl init dir, init JSON) for 2 frames."""
    root = tmp_path_factory.mktemp("refine")
    data = root / "data"
    cfg = SynthConfig(frames_per_scene=2, min_objects=2, max_objects=3)
    generate_dataset(data, 1, seed=5, config=cfg, progress=False)
    rng = np.random.default_rng(0)
    init_dir, inits = root / "init", {}
    for fid in list_frames(data):
        frame = read_frame(data, fid)
        preds = _perturbed(frame.objects, rng)
        res = ImageResult(gt=list(frame.objects), pred=preds, image_path=f"data/real/test/{fid}")
        ids = np.array([o.inst_id for o in frame.objects], np.int32)
        write_results_pkl(init_dir / f"results_test_{fid.replace('/', '_')}.pkl", res, {"pred_inst_ids": ids})
        for p, o in zip(preds, frame.objects, strict=True):
            p.mask = frame.mask == o.inst_id
        inits[fid] = preds
    js = write_init_json(root / "init.json", inits)
    return data, init_dir, js


def test_refine_frame_batches_and_reports_failures(dataset: tuple[Path, Path, Path]) -> None:
    data, _, _ = dataset
    frame = read_frame(data, list_frames(data)[0])
    objs = frame.objects
    R, t, s = (np.stack([getattr(o, k) for o in objs]) for k in ("R", "t", "size"))
    ids = np.array([o.inst_id for o in objs])
    t_bad = t.copy()
    t_bad[0] += 10.0  # no depth point anywhere near: the ball is empty
    ref = catre.Refiner(identity_model())
    out = ref.refine_frame(
        frame.depth, frame.intrinsics, frame.mask, [o.category for o in objs], R, t_bad, s, instance_ids=ids
    )
    assert out.ok.tolist() == [False] + [True] * (len(objs) - 1)
    assert "ball" in out.errors[0] and out.errors[1] is None
    np.testing.assert_allclose(out.t, t_bad, atol=1e-5)  # failed: the init; identity net: unchanged
    assert len(out.history) == ref.config.iters and out.points.shape == (len(objs), 256, 3)
    # (B, H, W) masks give the same result as the label image
    masks = np.stack([frame.mask == i for i in ids])
    out2 = ref.refine_frame(frame.depth, frame.intrinsics, masks, [o.category for o in objs], R, t_bad, s)
    np.testing.assert_array_equal(out2.ok, out.ok)


GT_KEYS = ("gt_class_ids", "gt_RTs", "gt_scales", "gt_handle_visibility", "gt_bboxes")
COPIED_PRED_KEYS = ("pred_class_ids", "pred_scores", "pred_bboxes", "pred_inst_ids", "image_path")


def _raw(directory: Path) -> dict[str, dict]:
    """``{file name: raw results dict}`` of a results directory."""
    return {p.name: load_pickle(p) for p in sorted(directory.glob("results_*.pkl"))}


def _summary_counts(text: str) -> tuple[int, int]:
    """(objects refined, frames) of ``catre refine``'s ``refined N of M objects in F frames`` line."""
    m = re.search(r"refined (\d+) of \d+ objects in (\d+) frames", text)
    assert m, text
    return int(m[1]), int(m[2])


def _check_copied(got: dict, src: dict) -> None:
    """The gt arrays and the non-pose pred arrays are the source's, bit for bit (and dtype)."""
    for k in (*GT_KEYS, *COPIED_PRED_KEYS):
        assert k in got, k
        if isinstance(src[k], np.ndarray):
            assert got[k].dtype == src[k].dtype, k
            np.testing.assert_array_equal(got[k], src[k], err_msg=k)
        else:
            assert got[k] == src[k], k


def _check_refined_layout(d: dict, src: dict, iters: int) -> None:
    """``pred_RTs_iter[0]`` is the init, ``[-1]`` the written pose; refine_ok False keeps the init."""
    n = len(src["pred_class_ids"])
    RTs, scales, ok = d["pred_RTs_iter"], d["pred_scales_iter"], d["refine_ok"]
    assert RTs.shape == (iters + 1, n, 4, 4) and scales.shape == (iters + 1, n, 3)
    assert ok.shape == (n,) and ok.dtype == bool
    np.testing.assert_array_equal(RTs[0], src["pred_RTs"])
    np.testing.assert_array_equal(scales[0], src["pred_scales"])
    np.testing.assert_array_equal(RTs[-1], d["pred_RTs"])
    np.testing.assert_array_equal(scales[-1], d["pred_scales"])
    assert np.isfinite(d["pred_RTs"]).all() and (d["pred_scales"] > 0).all()
    assert len(d["refine_errors"]) == len(d["refine_mask_source"]) == n
    for i in range(n):
        if ok[i]:
            assert d["refine_errors"][i] == ""
        else:  # not refined: the init, exactly, at every iteration, and the reason
            assert d["refine_errors"][i]
            for k in range(iters + 1):
                np.testing.assert_array_equal(RTs[k, i], src["pred_RTs"][i])
                np.testing.assert_array_equal(scales[k, i], src["pred_scales"][i])
            np.testing.assert_array_equal(d["pred_RTs"][i], src["pred_RTs"][i])
            np.testing.assert_array_equal(d["pred_scales"][i], src["pred_scales"][i])


def test_refine_cli_results(dataset: tuple[Path, Path, Path], tmp_path: Path, capsys) -> None:
    data, init_dir, _ = dataset
    out = tmp_path / "out"
    assert main(["refine", "--data", str(data), "--init", str(init_dir), "--out", str(out), *SMALL]) == 0
    text = capsys.readouterr().out
    assert "objects/s" in text
    src, got = _raw(init_dir), _raw(out)
    # one file per frame, under the init's names
    assert sorted(got) == sorted(src) and len(got) == len(list_frames(data))
    n_ok = 0
    for name, d in got.items():
        _check_copied(d, src[name])
        _check_refined_layout(d, src[name], iters=4)
        # random weights may diverge (refine_ok False, init kept: checked above); every object got
        # a mask, all from the same source (the gt instance named by pred_inst_ids)
        src_names = set(d["refine_mask_source"])
        assert len(src_names) == 1 and all(src_names)
        assert d["refine_info"]["iters"] == 4 and d["refine_info"]["n_obs"] == 256
        assert d["refine_info"]["draws"] == 4  # catre refine's preset (refine) at the category level
        # the camera hold is the shipped weights' policy (their registry entry): random weights get none
        assert d["refine_info"]["rot_iters"] == {} and d["refine_info"]["weights"] is None
        n_ok += int(d["refine_ok"].sum())
    assert _summary_counts(text) == (n_ok, len(list_frames(data)))
    # the written files evaluate: every gt and prediction is counted, the APs are fractions
    rep = evaluate_nocs(list(got.values()))
    ref = evaluate_nocs(list(src.values()))
    assert rep.n_images == len(list_frames(data))
    np.testing.assert_array_equal(rep.n_gt, ref.n_gt)
    np.testing.assert_array_equal(rep.n_pred, ref.n_pred)
    assert rep.n_gt.sum() == sum(len(d["gt_class_ids"]) for d in src.values())
    present = rep.n_gt > 0
    assert ((rep.iou_aps[:6][present] >= 0) & (rep.iou_aps[:6][present] <= 1)).all()
    assert (rep.iou_aps[:6][~present] == 0).all()  # no gt and no prediction: AP 0


def test_eval_warns_on_a_partial_run_and_refuses_a_frame_twice(
    dataset: tuple[Path, Path, Path], tmp_path: Path, capsys
) -> None:
    data, init_dir, _ = dataset
    out = tmp_path / "out"
    assert main(["refine", "--data", str(data), "--init", str(init_dir), "--out", str(out), *SMALL]) == 0
    capsys.readouterr()
    assert main(["eval", "nocs", str(out)]) == 0
    assert "warning" not in capsys.readouterr().err
    files = sorted(out.glob("results_*.pkl"))
    assert len(files) >= 2
    files[0].unlink()  # a run stopped before its first frame was written
    assert main(["eval", "nocs", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"warning: {out} has no results for 1 of the {len(files)} frames of {init_dir}" in err
    assert files[0].name in err
    shutil.copy(files[1], out / "results_copy.pkl")  # the same frame under a second name
    assert main(["eval", "nocs", str(out)]) == 1
    err = capsys.readouterr().err
    assert "is already in" in err and "results_copy.pkl" in err and files[1].name in err


def _edit_first_pose(init_dir: Path, init: Path, edit) -> tuple[Path, Path, dict]:
    """A copy of ``init_dir`` at ``init`` whose first file's first ``pred_RTs`` went through
    ``edit`` (in place): ``(init, that file, its dict)``."""
    shutil.copytree(init_dir, init)
    first = sorted(init.glob("results_*.pkl"))[0]
    d = load_pickle(first)
    d["pred_RTs"] = d["pred_RTs"].copy()
    edit(d["pred_RTs"][0])
    first.write_bytes(pickle.dumps(d))
    return init, first, d


def _ten_metres_away(RT: np.ndarray) -> None:
    RT[2, 3] += 10.0


def _metres_box(RT: np.ndarray) -> None:
    RT[:3, :3] *= 80.0  # the scale block: a box several metres on a side


def test_refine_cli_failed_object_keeps_init(
    dataset: tuple[Path, Path, Path], tmp_path: Path, capsys
) -> None:
    """An init 10 m off its object has no depth point in its ball: not refined, init kept exactly.

    The identity network refines the others to their init up to a float32 round trip, so only the
    failed object is bit-exact by construction of the output (checked by _check_refined_layout)."""
    data, init_dir, _ = dataset
    ckpt = save_checkpoint(tmp_path / "identity.pt", identity_model())
    init, first, _ = _edit_first_pose(init_dir, tmp_path / "init", _ten_metres_away)
    out = tmp_path / "out"
    assert main(["refine", "--data", str(data), "--init", str(init), "--out", str(out), "--ckpt", str(ckpt),
                 "--iters", "2", "--no-progress"]) == 0  # fmt: skip
    text = capsys.readouterr().out
    src, got = _raw(init), _raw(out)
    assert sorted(got) == sorted(src)
    for name, g in got.items():
        _check_copied(g, src[name])
        _check_refined_layout(g, src[name], iters=2)
    bad = got[first.name]
    n = len(bad["refine_ok"])
    assert bad["refine_ok"].tolist() == [False] + [True] * (n - 1)
    assert "ball" in bad["refine_errors"][0]
    # the refined ones moved by no more than float32 rounding (identity network)
    np.testing.assert_allclose(bad["pred_RTs"][1:], src[first.name]["pred_RTs"][1:], atol=1e-5)
    n_obj = sum(len(g["refine_ok"]) for g in got.values())
    assert _summary_counts(text) == (n_obj - 1, len(got))
    assert "1 object(s) not refined, kept at their init" in text
    assert re.search(r"\n  \S+, object 0: .*ball", text), text  # named, with its reason


@pytest.fixture(scope="module")
def gt_init(dataset: tuple[Path, Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A results init directory whose predictions are the ground truth itself."""
    data, _, _ = dataset
    init = tmp_path_factory.mktemp("gt_init")
    for fid in list_frames(data):
        frame = read_frame(data, fid)
        preds = [dataclasses.replace(o, score=1.0 - 0.01 * i, extra={}) for i, o in enumerate(frame.objects)]
        res = ImageResult(gt=list(frame.objects), pred=preds, image_path=f"data/real/test/{fid}")
        ids = np.array([o.inst_id for o in frame.objects], np.int32)
        write_results_pkl(init / f"results_test_{fid.replace('/', '_')}.pkl", res, {"pred_inst_ids": ids})
    return init


def test_refine_cli_gt_init_identity_model_scores_100(
    dataset: tuple[Path, Path, Path], gt_init: Path, tmp_path: Path
) -> None:
    """Predictions equal to the gt, refined by a network that changes nothing: 100 on every metric."""
    data, _, _ = dataset
    ckpt = save_checkpoint(tmp_path / "identity.pt", identity_model())
    out = tmp_path / "out"
    assert main(["refine", "--data", str(data), "--init", str(gt_init), "--out", str(out), "--ckpt",
                 str(ckpt), "--iters", "2", "--no-progress"]) == 0  # fmt: skip
    src, got = _raw(gt_init), _raw(out)
    assert sorted(got) == sorted(src) and len(got) == len(list_frames(data))
    for name, d in got.items():
        _check_copied(d, src[name])
        _check_refined_layout(d, src[name], iters=2)
        assert d["refine_ok"].all()
    rep, ref = evaluate_nocs(list(got.values())), evaluate_nocs(list(src.values()))
    present = [c for c, n in zip(CATEGORIES, rep.n_gt, strict=True) if n > 0]
    assert present
    for c in CATEGORIES:
        s = rep.summary()["per_class"][c]
        want = 100.0 if c in present else 0.0  # a class without gt and predictions: AP 0
        for k in ("iou_25", "iou_50", "iou_75", "5deg_2cm", "5deg_5cm", "10deg_5cm"):
            assert s[k] == pytest.approx(want), (c, k, s[k])
    # the same report as the gt init itself (every threshold decision the same)
    np.testing.assert_array_equal(rep.iou_aps, ref.iou_aps)
    np.testing.assert_array_equal(rep.pose_aps, ref.pose_aps)


def test_refine_cli_identity_model_keeps_poses(dataset: tuple[Path, Path, Path], tmp_path: Path) -> None:
    data, init_dir, _ = dataset
    ckpt = save_checkpoint(tmp_path / "identity.pt", identity_model())
    out = tmp_path / "out"
    assert main(["refine", "--data", str(data), "--init", str(init_dir), "--out", str(out), "--ckpt",
                 str(ckpt), "--iters", "2", "--no-progress", "--vis", "1"]) == 0  # fmt: skip
    src = {r.frame_id: r for r in read_results_dir(init_dir)}
    got = read_results_dir(out)
    assert sorted(r.frame_id for r in got) == list_frames(data)
    for r in got:
        assert r.extra["refine_ok"].all()
        assert r.extra["pred_RTs_iter"].shape[0] == 3
        for a, b in zip(r.pred, src[r.frame_id].pred, strict=True):
            assert (a.class_id, a.score, a.bbox) == (b.class_id, b.score, b.bbox)
            np.testing.assert_allclose(a.R, b.R, atol=1e-5)
            np.testing.assert_allclose(a.t, b.t, atol=1e-6)
            np.testing.assert_allclose(a.size, b.size, rtol=1e-5)
    # unchanged poses, unchanged IoU APs (no IoU lies within float32 rounding of a threshold here)
    rep = evaluate_nocs(list(_raw(out).values()))
    ref = evaluate_nocs(list(_raw(init_dir).values()))
    np.testing.assert_array_equal(rep.iou_aps, ref.iou_aps)
    # --vis 1: the first frame, annotated at the frame's size
    first = list_frames(data)[0]
    vis = sorted((out / "vis").glob("*.png"))
    assert [p.name for p in vis] == [first.replace("/", "_") + ".png"]
    with Image.open(vis[0]) as im:
        assert im.format == "PNG"
        assert im.size[::-1] == read_frame(data, first).depth.shape


def test_refine_cli_skips_broken_frame(dataset: tuple[Path, Path, Path], tmp_path: Path, capsys) -> None:
    data, init_dir, _ = dataset
    broken = tmp_path / "data"
    shutil.copytree(data, broken)
    bad, *good = list_frames(broken)
    (broken / f"{bad}_depth.png").write_bytes(b"not a png")
    out = tmp_path / "out"
    assert main(["refine", "--data", str(broken), "--init", str(init_dir), "--out", str(out), *SMALL]) == 0
    text = capsys.readouterr().out
    assert "skipped 1 broken frame" in text and bad in text
    # exactly the broken frame is missing; the others are written
    assert sorted(r.frame_id for r in read_results_dir(out)) == good
    assert len(list(out.glob("results_*.pkl"))) == len(list_frames(data)) - 1
    assert _summary_counts(text)[1] == len(good)
    # all frames broken: nothing done, exit status 1
    for fid in good:
        (broken / f"{fid}_depth.png").write_bytes(b"not a png")
    assert main(["refine", "--data", str(broken), "--init", str(init_dir), "--out", str(tmp_path / "o2"),
                 *SMALL]) == 1  # fmt: skip
    assert f"skipped {len(list_frames(data))} broken frame" in capsys.readouterr().out


def test_refine_cli_json_init(dataset: tuple[Path, Path, Path], tmp_path: Path) -> None:
    data, _, js = dataset
    out = tmp_path / "out"
    assert main(["refine", "--data", str(data), "--init", str(js), "--out", str(out), *SMALL]) == 0
    inits = read_init_json(js)
    got = read_results_dir(out)
    assert sorted(r.frame_id for r in got) == list_frames(data) == sorted(inits)
    for r in got:
        frame = read_frame(data, r.frame_id)
        # gt from the frame's label
        assert len(r.gt) == len(frame.objects) == len(r.pred) > 0
        for g, o in zip(r.gt, frame.objects, strict=True):
            assert g.class_id == o.class_id and g.handle_visible == o.handle_visible
            np.testing.assert_allclose(g.R, o.R, atol=1e-6)
            np.testing.assert_allclose(g.t, o.t, atol=1e-6)
            np.testing.assert_allclose(g.size, o.size, rtol=1e-6)
        assert set(r.extra["refine_mask_source"]) == {"own"}  # the JSON's segmentation
        # iteration 0 is the JSON's init pose; the JSON's score and class are kept
        d = _raw(out)[r.source.name]
        init0 = result_from_dict(
            {**d, "pred_RTs": d["pred_RTs_iter"][0], "pred_scales": d["pred_scales_iter"][0]}
        )
        for p, q, j in zip(init0.pred, r.pred, inits[r.frame_id], strict=True):
            assert p.class_id == q.class_id == j.class_id
            assert q.score == pytest.approx(j.score) and j.score == pytest.approx(0.9)
            np.testing.assert_allclose(p.R, j.R, atol=1e-6)
            np.testing.assert_allclose(p.t, j.t, atol=1e-6)
            np.testing.assert_allclose(p.size, j.size, rtol=1e-6)


def test_run_summary_lists_20_broken_inputs_and_counts_the_rest(capsys) -> None:
    from catre.cli.common import print_refine_report
    from catre.pipeline import RefineReport

    broken = {f"scene_1/{i:04d}": "zero depth" for i in range(25)}
    run = RefineReport("catre", "frame", Path("out"), Path("data/test"), n_obj=30, done=10, t_refine=2.0,
                       wall=4.0, broken=broken, n_without_init=3, iters=4)  # fmt: skip
    print_refine_report(run)
    out = capsys.readouterr().out
    assert "skipped 25 broken frame(s):" in out
    assert out.count(": zero depth") == 20 and "... and 5 more" in out
    assert "3 frame(s) of data/test have no init and were not written" in out
    assert "15.0 objects/s" in out and "2.50 frames/s" in out


def test_refine_cli_priors_file_and_fit_gate(
    dataset: tuple[Path, Path, Path], tmp_path: Path, shared_nocs: Path
) -> None:
    """``--priors`` takes the reference's own mean shapes (the released weights' prior) and
    ``--fit-gate`` is recorded; a bad priors file is refused by name."""
    data, init_dir, _ = dataset
    spd = shared_nocs / "cr_normed_mean_model_points_spd.pkl"
    out = tmp_path / "spd"
    args = ["refine", "--data", str(data), "--init", str(init_dir), *SMALL]
    assert main([*args, "--out", str(out), "--priors", str(spd), "--fit-gate"]) == 0
    for d in _raw(out).values():
        assert d["refine_info"]["fit_gate"] is True and d["refine_info"]["priors"] != "bundled"
    plain = tmp_path / "plain"
    assert main([*args, "--out", str(plain)]) == 0
    a, b = _raw(out), _raw(plain)
    assert all(v["refine_info"]["priors"] == "bundled" for v in b.values())
    assert any(not np.allclose(a[k]["pred_RTs"][:, :3, :3], b[k]["pred_RTs"][:, :3, :3]) for k in a)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"no archive")
    assert main([*args, "--out", str(tmp_path / "x"), "--priors", str(bad)]) == 1


def test_one_unusable_init_is_reported_and_the_frame_refined(
    dataset: tuple[Path, Path, Path], tmp_path: Path, capsys
) -> None:
    """A 9 m box among a frame's inits: that object keeps its init with reason bad_init, the
    others of its frame are refined (the frame is not skipped)."""
    data, init_dir, _ = dataset
    ckpt = save_checkpoint(tmp_path / "identity.pt", identity_model())
    init, first, d = _edit_first_pose(init_dir, tmp_path / "init", _metres_box)
    before = first.read_bytes()
    out = tmp_path / "out"
    assert main(["refine", "--data", str(data), "--init", str(init), "--out", str(out), "--ckpt", str(ckpt),
                 "--iters", "1", "--no-progress"]) == 0  # fmt: skip
    text = capsys.readouterr().out
    got = _raw(out)[first.name]
    assert got["refine_ok"].tolist() == [False] + [True] * (len(got["refine_ok"]) - 1)
    assert got["refine_reasons"][0] == "bad_init"
    # the message names the init's file and entry, then why
    assert re.search(
        rf"unusable init: .*{first.name}: prediction 0: s must be box sides", got["refine_errors"][0]
    )
    np.testing.assert_array_equal(got["pred_RTs"][0], d["pred_RTs"][0])  # kept, bit for bit
    assert "skipped" not in text and "object 0: unusable init" in text
    assert first.read_bytes() == before


# ----------------------------------------------------------------------------- --method icp / none
# (what `catre baseline icp|none` ran: that command is gone, tests/test_baseline_stub.py)


def test_refine_method_none_reproduces_the_init(
    dataset: tuple[Path, Path, Path], tmp_path: Path, capsys
) -> None:
    """A results-format init needs no --data and comes back array for array; a JSON init takes its
    ground truth from --data, and without it is refused naming it."""
    data, init_dir, js = dataset
    out = tmp_path / "none"
    assert (
        main(["refine", "--method", "none", "--init", str(init_dir), "--out", str(out), "--no-progress"]) == 0
    )
    assert "copied the inits of 2 frames" in capsys.readouterr().out
    src, got = _raw(init_dir), _raw(out)
    assert sorted(got) == sorted(src)
    for name, d in got.items():
        assert_copied_through(src[name], d)
        assert d["refine_ok"].all()
    out_js = tmp_path / "none_js"
    assert main(["refine", "--method", "none", "--data", str(data), "--init", str(js), "--out", str(out_js),
                 "--no-progress"]) == 0  # fmt: skip
    assert_json_copied_through(js, out_js, size_rtol=1e-7)
    capsys.readouterr()
    assert main(["refine", "--method", "none", "--init", str(js), "--out", str(tmp_path / "x"),
                 "--no-progress"]) == 1  # fmt: skip
    err = capsys.readouterr().err
    assert "catre refine: error: none needs data" in err and "JSON init" in err and "Traceback" not in err


def test_refine_method_icp_takes_the_icp_options_and_n_points(
    dataset: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    pytest.importorskip("open3d")
    data, init_dir, js = dataset
    for init, method in ((js, "point"), (init_dir, "point-scale"), (init_dir, "plane")):
        out = tmp_path / f"{method}_{init.suffix or 'dir'}"
        icp = ["--method", "icp", "--icp-method", method, "--icp-max-iter", "20", "--n-points", "128"]
        io = ["--data", str(data), "--init", str(init), "--out", str(out), "--no-progress"]
        assert main(["refine", *icp, "--seed", "3", *io]) == 0
        got = _raw(out)
        assert len(got) == len(list_frames(data))
        for d in got.values():
            assert d["refine_info"]["method"] == f"icp-{method}"
            assert d["refine_info"]["n_obs"] == 128 and d["refine_info"]["seed"] == 3
            assert d["refine_ok"].all()
            assert not np.array_equal(d["pred_RTs"], d["pred_RTs_iter"][0])  # ICP moved them


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--method", "catre", "--n-points", "64"], "--n-points: only for --method icp, not --method catre"),
        (["--method", "none", "--n-points", "64"], "--n-points: only for --method icp"),
        (["--method", "none", "--ckpt", "net.pt"], "--ckpt: a model option; --method none uses no model"),
        (["--method", "icp", "--n-points", "0"], "--n-points must be >= 1"),
        (["--method", "icp", "--icp-max-iter", "0"], "--icp-max-iter must be >= 1"),
        (["--method", "icp", "--no-data"], "--data is required with --method icp"),
        (["--method", "catre", "--no-data"], "--data is required with --method catre"),
        (
            ["--method", "none", "--preset", "fast"],
            "--preset: CATRE options; --method none does not take them",
        ),
    ],
)
def test_refine_method_flags_that_mean_nothing_are_refused(
    tmp_path: Path, extra: list[str], message: str, capsys
) -> None:
    data = [] if "--no-data" in extra else ["--data", str(tmp_path)]
    extra = [x for x in extra if x != "--no-data"]
    argv = ["refine", *data, "--init", str(tmp_path), "--out", str(tmp_path / "o"), *extra]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert f"catre refine: error: {message}" in err and "Traceback" not in err


def test_refine_help_says_what_the_model_options_are_for(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["refine", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "The model and refinement options apply to --method catre" in text
    assert "--method none uses no model" in text and "--n-points N" in text


def test_refine_dataset_never_writes_into_or_over_its_inputs(dataset: tuple[Path, Path, Path]) -> None:
    from catre.baselines import NoRefiner
    from catre.pipeline import refine_dataset

    data, init_dir, js = dataset
    files = [p for p in sorted(data.parent.rglob("*")) if p.is_file()]
    before = {p: p.read_bytes() for p in files}
    cases = [(init_dir, init_dir, "is the input --init"), (init_dir, data, "is the input --data"),
             (init_dir, data / "scene_1" / "o", "lies inside the input --data"),
             (js, js.parent, "contains the input --init")]  # fmt: skip
    for init, out, words in cases:
        for flags in ({"overwrite": True}, {"resume": True}, {}):
            with pytest.raises(ValueError, match=rf"^--out {re.escape(str(out))} {words} "):
                refine_dataset(data, init, out, NoRefiner(), progress=False, **flags)
    assert not (data / "scene_1" / "o").exists()
    assert {p: p.read_bytes() for p in files} == before
    assert [p for p in sorted(data.parent.rglob("*")) if p.is_file()] == files


def test_resume_refuses_results_of_other_settings(
    dataset: tuple[Path, Path, Path], tmp_path: Path, capsys
) -> None:
    """--resume after a run of another method (or options) is refused, naming the file and the
    setting; nothing in --out changes. The same settings resume."""
    data, init_dir, _ = dataset
    out = tmp_path / "out"
    base = ["refine", "--data", str(data), "--init", str(init_dir), "--out", str(out), "--no-progress"]
    assert main([*base, "--method", "none"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    assert main([*base, *SMALL[:3], "--resume"]) == 1
    err = capsys.readouterr().err
    assert "--resume: " in err and "results_test_" in err and "method 'none' (now 'catre')" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert main([*base, "--method", "none", "--resume"]) == 0  # the same settings: kept, counted
