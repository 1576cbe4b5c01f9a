"""One init that is no pose (a NaN, a reflection, a rotation that is not orthonormal) among a run's
inits (issue #29): it is reported (reason ``bad_init``, its file and entry named), its row is kept
with the values as given, ``catre eval nocs`` counts it as a detection that matches nothing, and
every other object is refined exactly as it would be without it."""

from __future__ import annotations

import json
import pickle
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from catre import build_model
from catre.cli.main import main
from catre.data.formats.nocs import list_frames, load_pickle, read_frame
from catre.data.formats.results import (
    POSE_ERROR_KEY,
    ImageResult,
    bad_init_flags,
    read_init_json,
    read_raw_results,
    read_results_dir,
    result_from_dict,
    result_to_dict,
    write_init_json,
    write_results_pkl,
)
from catre.data.inits.sources import read_inits
from catre.data.sim.synth import SynthConfig, generate_dataset
from catre.data.types import ObjectAnnotation
from catre.eval.nocs import evaluate_nocs
from catre.geometry.rotations import perturb_rotation
from catre.model.checkpoint import save_checkpoint

ITERS = ["--iters", "2", "--no-progress"]
PRED_ROW_KEYS = ("pred_class_ids", "pred_bboxes", "pred_scores", "pred_RTs", "pred_scales", "pred_inst_ids")
POSE_KEYS = ("pred_RTs", "pred_scales", "pred_RTs_iter", "pred_scales_iter", "refine_ok", "refine_fit")


@pytest.fixture(scope="module")
def net(tmp_path_factory: pytest.TempPathFactory) -> list[str]:
    """The flags of one untrained network, the same in every run (``--random-weights`` draws anew)."""
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path_factory.mktemp("net") / "net.pt", build_model("catre_256"))
    return ["--ckpt", str(ckpt), *ITERS]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """(data, results-pkl init dir, init JSON): 2 frames of 3 objects, inits a little off the gt."""
    root = tmp_path_factory.mktemp("bad_rows")
    data = root / "data"
    generate_dataset(data, 1, seed=11, config=SynthConfig(frames_per_scene=2, min_objects=3, max_objects=3),
                     progress=False)  # fmt: skip
    rng = np.random.default_rng(0)
    init_dir, inits = root / "init", {}
    for fid in list_frames(data):
        frame = read_frame(data, fid)
        preds = [
            ObjectAnnotation(inst_id=i, category=o.category, class_id=o.class_id,
                             R=perturb_rotation(o.R, np.deg2rad(5.0), rng), t=o.t + rng.normal(0, 0.01, 3),
                             size=o.size * 1.05, bbox=o.bbox, score=0.9 - 0.1 * i)
            for i, o in enumerate(frame.objects)
        ]  # fmt: skip
        res = ImageResult(gt=list(frame.objects), pred=preds, image_path=f"data/real/test/{fid}")
        ids = np.array([o.inst_id for o in frame.objects], np.int32)
        write_results_pkl(init_dir / f"results_{fid.replace('/', '_')}.pkl", res, {"pred_inst_ids": ids})
        for p, o in zip(preds, frame.objects, strict=True):
            p.mask = frame.mask == o.inst_id
        inits[fid] = preds
    return data, init_dir, write_init_json(root / "init.json", inits)


def _nan(RT: np.ndarray) -> None:
    RT[0, 0] = np.nan


def _reflection(RT: np.ndarray) -> None:
    RT[:3, 0] *= -1.0  # det < 0


def _skew(RT: np.ndarray) -> None:
    RT[0, 1] += 0.3 * np.cbrt(np.linalg.det(RT[:3, :3]))  # det > 0, not a scaled rotation


def _pickle_init(init_dir: Path, dst: Path, edit=None, k: int = -1, drop: bool = False) -> tuple[Path, dict]:
    """A copy of ``init_dir`` whose first file's prediction ``k`` went through ``edit`` (or, with
    ``drop``, is removed): ``(first file, its source dict)``."""
    shutil.copytree(init_dir, dst)
    first = sorted(dst.glob("results_*.pkl"))[0]
    d = load_pickle(first)
    k = k % len(d["pred_class_ids"])
    if drop:
        for key in PRED_ROW_KEYS:
            d[key] = np.delete(d[key], k, axis=0)
    else:
        d["pred_RTs"] = d["pred_RTs"].copy()
        edit(d["pred_RTs"][k])
    first.write_bytes(pickle.dumps(d))
    return first, d


def _raw(directory: Path) -> dict[str, dict]:
    return {p.name: load_pickle(p) for p in sorted(directory.glob("results_*.pkl"))}


def _refine(data: Path | None, init: Path, out: Path, *extra: str) -> int:
    argv = ["refine", *(["--data", str(data)] if data else []), "--init", str(init), "--out", str(out)]
    return main([*argv, *extra])


def _same_rows(a: dict, b: dict, rows_a: list[int], rows_b: list[int]) -> None:
    """Rows ``rows_a`` of results ``a`` are rows ``rows_b`` of ``b``, bit for bit."""
    for key in POSE_KEYS:
        x, y = np.asarray(a[key]), np.asarray(b[key])
        if key.endswith("_iter"):
            np.testing.assert_array_equal(x[:, rows_a], y[:, rows_b], err_msg=key)
        else:
            np.testing.assert_array_equal(x[rows_a], y[rows_b], err_msg=key)
    for key in ("refine_errors", "refine_reasons", "refine_mask_source"):
        assert [a[key][i] for i in rows_a] == [b[key][i] for i in rows_b], key


def test_a_nan_init_in_a_results_pickle_is_kept_reported_and_counted_unmatched(
    dataset: tuple[Path, Path, Path], net: list[str], tmp_path: Path, capsys
) -> None:
    data, init_dir, _ = dataset
    first, src = _pickle_init(init_dir, tmp_path / "init", _nan)
    assert _refine(data, tmp_path / "init", tmp_path / "out", *net, "--vis", "2") == 0
    text = capsys.readouterr().out
    assert len(list((tmp_path / "out" / "vis").glob("*.png"))) == 2  # drawn without the one that is no pose
    got = _raw(tmp_path / "out")
    d, n = got[first.name], len(src["pred_class_ids"])
    k = n - 1
    # kept with the values as given (NaN included, bit for bit), flagged, and named with its reason
    np.testing.assert_array_equal(d["pred_RTs"][k], src["pred_RTs"][k])
    np.testing.assert_array_equal(d["pred_scales"][k], src["pred_scales"][k])
    assert np.isnan(d["pred_RTs"][k]).any() and np.isnan(d["pred_RTs_iter"][:, k]).any()
    assert not d["refine_ok"][k] and d["refine_reasons"][k] == "bad_init"
    why = rf"unusable init: .*{first.name}: pred entry {k}: pred_RTs / pred_scales contain NaN or inf"
    assert re.fullmatch(why, d["refine_errors"][k]), d["refine_errors"][k]
    assert re.search(rf"object {k}: unusable init: .*{first.name}: pred entry {k}", text), text
    assert "skipped" not in text  # the frame is refined, not refused
    # the others of the frame and of the run: what a run without the bad object gives, bit for bit
    _pickle_init(init_dir, tmp_path / "init_without", k=k, drop=True)
    assert _refine(data, tmp_path / "init_without", tmp_path / "out_without", *net) == 0
    capsys.readouterr()
    ref = _raw(tmp_path / "out_without")
    assert sorted(ref) == sorted(got)
    for name in got:
        rows = list(range(len(ref[name]["pred_class_ids"])))
        _same_rows(got[name], ref[name], rows, rows)
    moved = [not np.array_equal(v["pred_RTs"][v["refine_ok"]], v["pred_RTs_iter"][0][v["refine_ok"]])
             for v in ref.values()]  # fmt: skip
    assert any(moved)  # the comparison is of refined poses, not of inits kept
    # eval: the row is an unrefined detection that matches nothing, one more false positive
    assert main(["eval", "nocs", str(tmp_path / "out")]) == 0
    assert "1 prediction(s) are inits that catre refine could not use" in capsys.readouterr().out
    rep = evaluate_nocs(read_raw_results(tmp_path / "out"))
    far = {name: dict(v) for name, v in got.items()}
    far[first.name]["pred_RTs"] = v = far[first.name]["pred_RTs"].copy()
    v[k] = np.eye(4)
    v[k, 2, 3] = 50.0  # a box 50 m away: a detection that matches nothing, as SPD counts a NaN box
    far[first.name]["pred_scales"] = np.where(np.isnan(d["pred_scales"]), 1.0, d["pred_scales"])
    ref_far = evaluate_nocs([far[name] for name in sorted(far)], iou_thresholds=rep.iou_thresholds)
    assert rep.n_unposed == 1 and rep.n_pred.sum() == ref_far.n_pred.sum() == sum(
        len(v["pred_class_ids"]) for v in got.values()
    )
    np.testing.assert_array_equal(rep.iou_aps, ref_far.iou_aps)
    np.testing.assert_array_equal(rep.pose_aps, ref_far.pose_aps)


@pytest.mark.parametrize(("edit", "words"), [(_reflection, "det -"), (_skew, "not a scaled rotation")])
def test_a_reflection_or_skew_first_in_its_frame_leaves_the_others_as_they_were(
    dataset: tuple[Path, Path, Path], net: list[str], tmp_path: Path, edit, words: str
) -> None:
    """Object 0 is no pose; the reference run has object 0 valid but without a mask (it names an
    instance the frame lacks): the same objects reach the refiner, with the same seeds."""
    data, init_dir, _ = dataset
    first, src = _pickle_init(init_dir, tmp_path / "init", edit, k=0)
    assert _refine(data, tmp_path / "init", tmp_path / "out", *net) == 0
    shutil.copytree(init_dir, tmp_path / "init_ref")
    d_ref = load_pickle(tmp_path / "init_ref" / first.name)
    d_ref["pred_inst_ids"] = d_ref["pred_inst_ids"].copy()
    d_ref["pred_inst_ids"][0] = 99
    (tmp_path / "init_ref" / first.name).write_bytes(pickle.dumps(d_ref))
    assert _refine(data, tmp_path / "init_ref", tmp_path / "out_ref", *net) == 0
    got, ref = _raw(tmp_path / "out"), _raw(tmp_path / "out_ref")
    d = got[first.name]
    assert d["refine_reasons"][0] == "bad_init" and words in d["refine_errors"][0]
    assert ref[first.name]["refine_reasons"][0] == "no_mask"
    np.testing.assert_array_equal(d["pred_RTs"][0], src["pred_RTs"][0])  # as given
    for name in got:
        rows = list(range(1 if name == first.name else 0, len(got[name]["pred_class_ids"])))
        _same_rows(got[name], ref[name], rows, rows)
    rep = evaluate_nocs(read_raw_results(tmp_path / "out"))
    assert rep.n_unposed == 1


def test_bad_entries_of_an_init_json_are_kept_and_the_rest_refined(
    dataset: tuple[Path, Path, Path], net: list[str], tmp_path: Path, capsys
) -> None:
    data, _, js = dataset
    raw = json.loads(js.read_text())
    fid = sorted(raw)[0]
    bad = json.loads(js.read_text())
    bad[fid][-1]["pose_est"][0][0] = -bad[fid][-1]["pose_est"][0][0]  # a column flipped: not a rotation
    bad[fid][-1]["pose_est"][1][0] *= -1
    bad[fid][-1]["pose_est"][2][0] *= -1
    bad[fid][-2]["scale_est"][1] = float("nan")  # written as NaN by json.dumps
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    without = json.loads(js.read_text())
    without[fid] = without[fid][:-2]
    (tmp_path / "without.json").write_text(json.dumps(without))
    assert _refine(data, tmp_path / "bad.json", tmp_path / "out", *net) == 0
    text = capsys.readouterr().out
    assert _refine(data, tmp_path / "without.json", tmp_path / "out_without", *net) == 0
    got, ref = _raw(tmp_path / "out"), _raw(tmp_path / "out_without")
    name = "results_" + fid.replace("/", "_") + ".pkl"
    d, n = got[name], len(bad[fid])
    assert d["refine_reasons"][n - 2 :] == ["bad_init", "bad_init"] and not d["refine_ok"][n - 2 :].any()
    assert (
        f"{tmp_path / 'bad.json'}: {fid!r} entry {n - 1}: pose_est rotation is not orthonormal"
        in (d["refine_errors"][n - 1])
    )
    assert f"entry {n - 2}: pose_est / scale_est contain NaN" in d["refine_errors"][n - 2]
    assert f"object {n - 1}: unusable init" in text and f"object {n - 2}: unusable init" in text
    # the values as given: the reflection is written as one, the NaN size as NaN
    assert np.linalg.det(d["pred_RTs"][n - 1][:3, :3]) < 0 and np.isnan(d["pred_scales"][n - 2]).any()
    assert len(d["pred_class_ids"]) == n  # the rows are kept
    for key in got:
        rows = list(range(len(ref[key]["pred_class_ids"])))
        _same_rows(got[key], ref[key], rows, rows)
    rep = evaluate_nocs(read_raw_results(tmp_path / "out"))
    assert rep.n_unposed == 2


def test_method_none_flags_a_bad_init_too(dataset: tuple[Path, Path, Path], tmp_path: Path, capsys) -> None:
    _, init_dir, _ = dataset
    first, src = _pickle_init(init_dir, tmp_path / "init", _nan, k=1)
    assert _refine(None, tmp_path / "init", tmp_path / "out", "--method", "none", "--no-progress") == 0
    text = capsys.readouterr().out
    d = _raw(tmp_path / "out")[first.name]
    assert d["refine_ok"].tolist() == [True, False, True] and d["refine_reasons"][1] == "bad_init"
    for key in ("pred_RTs", "pred_scales"):
        np.testing.assert_array_equal(d[key], src[key])
    assert "copied the inits" in text and "object 1: unusable init" in text
    assert main(["eval", "nocs", str(tmp_path / "out")]) == 0


def test_eval_takes_a_bad_pose_only_where_the_file_flags_it(dataset: tuple[Path, Path, Path]) -> None:
    _, init_dir, _ = dataset
    d = dict(load_pickle(sorted(init_dir.glob("results_*.pkl"))[0]))
    n = len(d["pred_class_ids"])
    d["pred_RTs"] = d["pred_RTs"].copy()
    d["pred_RTs"][0, 0, 0] = np.nan
    with pytest.raises(ValueError, match=r"pred_RTs contains NaN"):
        evaluate_nocs([d])
    with pytest.raises(ValueError, match=r"pred entry 0: pred_RTs / pred_scales contain NaN"):
        result_from_dict(d)
    d["refine_reasons"] = ["bad_init"] + [""] * (n - 1)
    assert bad_init_flags(d, n).tolist() == [True] + [False] * (n - 1)
    assert evaluate_nocs([d]).n_unposed == 1
    assert result_from_dict(d, bad_poses="flagged").pred[0].extra[POSE_ERROR_KEY]
    d["pred_RTs"][1, 0, 0] = np.nan  # a second one the file does not flag
    with pytest.raises(ValueError, match=r"pred_RTs contains NaN"):
        evaluate_nocs([d])
    with pytest.raises(ValueError, match=r"pred entry 1"):
        result_from_dict(d, bad_poses="flagged")
    d["refine_reasons"] = ["bad_init"]  # not one per prediction: nothing is trusted
    assert not bad_init_flags(d, n).any()
    with pytest.raises(ValueError, match="bad_poses must be"):
        result_from_dict(d, bad_poses="ignore")  # type: ignore[arg-type]


def test_the_readers_keep_a_bad_pose_as_given_only_when_asked(
    dataset: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    _, init_dir, js = dataset
    first, src = _pickle_init(init_dir, tmp_path / "init", _reflection, k=0)
    with pytest.raises(ValueError, match=rf"{first.name}: pred entry 0: pred_RTs rotation block has det -"):
        read_inits(tmp_path / "init")
    frames = read_inits(tmp_path / "init", bad_poses="keep")
    o = next(f for f in frames if f.source == first).objects[0]
    assert o.error.startswith(f"{first}: pred entry 0: pred_RTs rotation block has det -")
    assert [bool(x.error) for f in frames for x in f.objects].count(True) == 1
    # written back as read: the source's arrays, bit for bit
    r = read_results_dir(first, bad_poses="keep")[0]
    back = result_to_dict(r)
    for key in ("pred_RTs", "pred_scales"):
        np.testing.assert_array_equal(back[key], src[key])
    assert np.linalg.det(r.pred[0].R) < 0  # a reflection stays one
    # the JSON: only the pose checks give way; a bad box still refuses the file
    raw = json.loads(js.read_text())
    fid = sorted(raw)[0]
    raw[fid][0]["pose_est"][0][0] = float("inf")
    (tmp_path / "bad.json").write_text(json.dumps(raw))
    with pytest.raises(ValueError, match=r"entry 0: pose_est / scale_est contain NaN or inf"):
        read_init_json(tmp_path / "bad.json")
    kept = read_init_json(tmp_path / "bad.json", bad_poses="keep")[fid][0]
    assert np.isinf(kept.R[0, 0]) and "entry 0: pose_est" in kept.extra[POSE_ERROR_KEY]
    raw[fid][0]["bbox_est"] = [1, 2, 3]
    (tmp_path / "bad_box.json").write_text(json.dumps(raw))
    with pytest.raises(ValueError, match="bbox_est must be 4 finite numbers"):
        read_init_json(tmp_path / "bad_box.json", bad_poses="keep")


def test_a_bop_row_without_a_pose_is_reported_and_left_out_of_the_csv(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    """The BOP19 CSV reader refuses such a row today; should it hand one over (``InitObject.error``),
    the run reports it and writes the others: a BOP19 CSV has no form for it, and an estimate that
    matches nothing scores as a missing one there."""
    import catre.pipeline.bop as bop_pipeline
    from _bop_helpers import gt_estimates, make_bop_dataset
    from catre.data.formats.bop_results import read_bop_results, write_bop_results

    split, models = make_bop_dataset(tmp_path / "bop")
    init = write_bop_results(tmp_path / "init.csv", gt_estimates())
    read = bop_pipeline.read_bop_inits

    def one_bad(*args, **kwargs):
        frames, rows = read(*args, **kwargs)
        o = frames[0].objects[0]
        o.R, o.error = np.full((3, 3), np.nan), f"{init}: line 2: R contains NaN or inf"
        return frames, rows

    monkeypatch.setattr(bop_pipeline, "read_bop_inits", one_bad)
    out = tmp_path / "out"
    argv = ["refine", "--format", "bop", "--data", str(split), "--models", str(models), "--init", str(init)]
    assert main([*argv, "--out", str(out), "--method", "none", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "(init row 0): unusable init: " in text and "line 2: R contains NaN" in text
    info = json.loads((out / "refine_info.json").read_text())
    entry = info["objects"][0]
    assert not entry["ok"] and entry["reason"] == "bad_init"
    assert info["counts"]["rows_written"] == info["counts"]["init_rows"] - 1
    written = read_bop_results(out / "results.csv")
    assert len(written) == len(gt_estimates()) - 1
    for e, g in zip(written, gt_estimates()[1:], strict=True):  # the others: their inits (mm round trip)
        np.testing.assert_array_equal(e.R, g.R)
        np.testing.assert_allclose(e.t, g.t, atol=1e-9)
