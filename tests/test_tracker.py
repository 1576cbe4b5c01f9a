"""Synthetic sequences, the multi-object tracker (state carry-over, re-initialisation), ``catre track``
(``--init``) and ``catre eval tracking``."""

from __future__ import annotations

import dataclasses
import itertools
import json
from pathlib import Path

import numpy as np
import pytest

import catre
from _refine_helpers import identity_model, turning_model
from catre.cli.main import main
from catre.data.formats.nocs import list_frames, read_frame
from catre.data.formats.results import (
    ImageResult,
    read_raw_results,
    read_results_pkl,
    write_init_json,
    write_results_pkl,
)
from catre.data.inits.sources import match_nearest, read_inits
from catre.data.sim.synth import SynthConfig, generate_dataset
from catre.eval.tracking import pair_tracking_results
from catre.geometry.rotations import geodesic_angle
from catre.model.checkpoint import save_checkpoint
from catre.track import CAPTRA_JITTER, Tracker, jitter_pose

N_FRAMES = 4


@pytest.fixture(scope="module")
def sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("seq") / "data"
    cfg = SynthConfig(
        frames_per_scene=N_FRAMES, min_objects=2, max_objects=3, sequence=True, moving_objects=True
    )
    generate_dataset(root, 1, seed=2, config=cfg, progress=False)
    return root


def _frames(root: Path, n: int | None = None) -> list:
    return [read_frame(root, fid) for fid in list_frames(root)[:n]]


def test_sequence_is_consecutive_and_smooth(sequence: Path) -> None:
    fids = list_frames(sequence)
    assert fids == [f"scene_1/{i:04d}" for i in range(N_FRAMES)]
    frames = _frames(sequence)
    for a, b in itertools.pairwise(frames):
        pa = {o.inst_id: o for o in a.objects}
        for o in b.objects:
            if o.inst_id in pa:  # same object, one frame later: a small motion in the camera frame
                assert np.linalg.norm(o.t - pa[o.inst_id].t) < 0.03
                assert np.degrees(geodesic_angle(o.R, pa[o.inst_id].R)) < 5.0
                np.testing.assert_allclose(o.size, pa[o.inst_id].size, rtol=1e-5)
    # but the views are not all the same
    assert np.linalg.norm(frames[-1].objects[0].t - frames[0].objects[0].t) > 1e-3


def test_tracker_carries_state_over_several_objects(sequence: Path) -> None:
    frames = _frames(sequence, 2)
    tr = Tracker(catre.Refiner(identity_model()), iters=1, motion="none")  # the paper's protocol
    f0 = frames[0]
    masks = {o.inst_id: f0.mask == o.inst_id for o in f0.objects}
    cats = {o.inst_id: o.category for o in f0.objects}
    inits = {o.inst_id: jitter_pose(o.R, o.t, o.size, rng=o.inst_id) for o in f0.objects}
    out0 = tr.step(0, f0.depth, f0.intrinsics, masks, cats, inits)
    assert len(out0) == len(f0.objects) >= 2
    assert {u.status for u in out0.values()} == {"initialized"}
    f1 = frames[1]
    masks1 = {o.inst_id: f1.mask == o.inst_id for o in f1.objects}
    out1 = tr.step(1, f1.depth, f1.intrinsics, masks1)  # no inits needed: previous estimates
    for key, u in out1.items():
        assert u.status == "tracked" and not u.reinit
        np.testing.assert_allclose(u.init[1], out0[key].t)  # previous estimate = next init
        np.testing.assert_allclose(u.t, out0[key].t, atol=1e-5)  # identity network
    assert tr.states[next(iter(out1))].n_updates == 2


def test_one_bad_init_is_that_objects_no_init_naming_its_key(sequence: Path) -> None:
    """A NaN init (or a reflection) fails that object only, and its message names the key; the
    other objects are initialised as usual and the Intrinsics of another image size is refused."""
    f0 = _frames(sequence, 1)[0]
    tr = Tracker(catre.Refiner(identity_model()), iters=1, motion="none")
    masks = {o.inst_id: f0.mask == o.inst_id for o in f0.objects}
    cats = {o.inst_id: o.category for o in f0.objects}
    inits = {o.inst_id: (o.R, o.t, o.size) for o in f0.objects}
    bad, good = f0.objects[0].inst_id, f0.objects[1].inst_id
    inits[bad] = (f0.objects[0].R, f0.objects[0].t * np.nan, f0.objects[0].size)
    out = tr.step(0, f0.depth, f0.intrinsics, masks, cats, inits)
    assert out[bad].status == "no_init" and out[bad].R is None
    assert f"inits[{bad!r}] is no usable pose: t contains NaN or inf" in out[bad].message
    assert out[good].status == "initialized" and bad not in tr.states
    other = dataclasses.replace(f0.intrinsics, width=f0.intrinsics.width * 2)
    with pytest.raises(ValueError, match=r"^K is the camera of a"):
        Tracker(tr.refiner, iters=1).step(0, f0.depth, other, masks, cats, inits)


def test_tracker_reinitialises(sequence: Path) -> None:
    frames = _frames(sequence)
    f0, f3 = frames[0], frames[3]
    gt3 = {o.inst_id: o for o in f3.objects}
    init3 = lambda k: (gt3[k].R, gt3[k].t, gt3[k].size)  # noqa: E731
    tr = Tracker(catre.Refiner(identity_model()), iters=1, initializer=init3)
    masks0 = {o.inst_id: f0.mask == o.inst_id for o in f0.objects}
    tr.step(0, f0.depth, f0.intrinsics, masks0, {o.inst_id: o.category for o in f0.objects},
            {o.inst_id: (o.R, o.t, o.size) for o in f0.objects})  # fmt: skip
    key = f0.objects[0].inst_id
    assert tr.needs_init(key, 1) is None
    assert "not consecutive" in tr.needs_init(key, 3)
    masks3 = {o.inst_id: f3.mask == o.inst_id for o in f3.objects}
    out3 = tr.step(3, f3.depth, f3.intrinsics, masks3)  # frames 1, 2 skipped
    for k, u in out3.items():
        assert u.reinit and u.status == "initialized" and "not consecutive" in u.message
        np.testing.assert_allclose(u.init[1], gt3[k].t)
    # an empty mask: lost, pose kept (flagged), then re-initialised on the next frame
    empty = {k: np.zeros_like(m) for k, m in masks3.items()}
    lost = tr.step(4, f3.depth, f3.intrinsics, empty)
    assert {u.status for u in lost.values()} == {"lost"}
    assert all("no pixels" in u.message for u in lost.values())
    assert all("lost" in tr.needs_init(k, 5) for k in lost)
    # nothing to start from: reported, no pose
    tr2 = Tracker(tr.refiner)
    none = tr2.step(0, f3.depth, f3.intrinsics, masks3, {k: o.category for k, o in gt3.items()})
    assert {u.status for u in none.values()} == {"no_init"} and all(u.R is None for u in none.values())


def test_the_previous_estimate_competes_in_the_fit_gate(sequence: Path) -> None:
    f0 = _frames(sequence, 1)[0]
    masks = {o.inst_id: f0.mask == o.inst_id for o in f0.objects}
    cats = {o.inst_id: o.category for o in f0.objects}
    gt = {o.inst_id: (o.R, o.t, o.size) for o in f0.objects}
    err = {}
    for hold in (True, False):  # the track preset, and the same without the init in the gate
        ref = catre.Refiner(turning_model(8.0), "track", gate_init=hold)  # turns 8° whatever it sees
        tr = Tracker(ref, iters=2)
        for frame in range(3):  # a still scene: the right pose stays right
            out = tr.step(frame, f0.depth, f0.intrinsics, masks, cats, gt if frame == 0 else None)
        err[hold] = {k: np.degrees(geodesic_angle(u.R, gt[k][0])) for k, u in out.items()}
    assert all(round(e) == 24 for e in err[False].values())  # 8° a frame: iteration 1 always kept
    # frame 0 refines its supplied init as a single shot would (8°); then the pose holds
    assert all(round(e) == 8 for e in err[True].values()), err


def test_jitter_matches_captra_magnitudes() -> None:
    R, t, s = np.eye(3), np.zeros(3), np.array([0.1, 0.2, 0.1])
    draws = [jitter_pose(R, t, s, rng=i) for i in range(400)]
    ang = np.degrees([geodesic_angle(d[0], R) for d in draws])
    shift = np.array([np.linalg.norm(d[1]) for d in draws])
    dscale = np.array([np.linalg.norm(d[2]) - np.linalg.norm(s) for d in draws])
    # |N(0, sigma)| has mean sigma * sqrt(2 / pi)
    k = np.sqrt(2 / np.pi)
    assert abs(ang.mean() - CAPTRA_JITTER.rot_deg * k) < 0.6
    assert abs(shift.mean() - CAPTRA_JITTER.trans_m * k) < 0.004
    assert abs(np.abs(dscale).mean() - CAPTRA_JITTER.scale_m * k) < 0.003
    for d in draws:  # the box keeps its proportions
        np.testing.assert_allclose(d[2] / d[2][0], s / s[0])


def test_track_cli(sequence: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "track"
    args = ["track", "--data", str(sequence), "--out", str(out), "--random-weights", "--config", "catre_256"]
    assert main([*args, "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "Hz" in text and "overall" in text and "5°5cm" in text
    assert len(list(out.glob("results_*.pkl"))) == N_FRAMES
    m = json.loads((out / "tracking_metrics.json").read_text())
    assert {"miou", "rot_err_deg", "trans_err_cm", "acc_5deg_5cm", "per_class", "hz"} <= set(m)
    opts = m["refiner"]  # the track preset, recorded as resolved
    assert opts["fit_gate"] is True and opts["gate_init"] is True and opts["draws"] == 1
    assert opts["rot_iters"] == {} and opts["weights"] is None  # random weights: no registry policy
    assert m["motion"] == "camera" and 0 <= m["predicted_updates"] <= m["n_frames"]


# ----------------------------------------------------------------------------- eval tracking, --init
SUMMARY_KEYS = ("miou", "rot_err_deg", "trans_err_cm", "acc_5deg_5cm", "n_frames", "per_class", "all_frames")


@pytest.fixture(scope="module")
def identity_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # an identity network keeps every init: the tracked poses are known exactly
    return save_checkpoint(tmp_path_factory.mktemp("ck") / "identity.pt", identity_model())


@pytest.fixture(scope="module")
def tracked(sequence: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("tracked") / "track"
    args = ["track", "--data", str(sequence), "--out", str(out), "--random-weights", "--config", "catre_256"]
    assert main([*args, "--iters", "1", "--no-progress"]) == 0
    return out


def test_eval_tracking_warns_on_an_unfinished_run(tracked: Path, tmp_path: Path, capsys) -> None:
    import shutil

    partial = tmp_path / "partial"
    shutil.copytree(tracked, partial)
    (partial / "tracking_metrics.json").unlink()  # what a killed catre track leaves
    sorted(partial.glob("results_*.pkl"))[-1].unlink()
    capsys.readouterr()
    assert main(["eval", "tracking", str(partial)]) == 0
    err = capsys.readouterr().err
    assert f"warning: {partial} has no tracking_metrics.json" in err
    assert main(["eval", "tracking", str(tracked)]) == 0
    assert "warning" not in capsys.readouterr().err


def test_eval_tracking_equals_track_metrics(tracked: Path, tmp_path: Path, capsys) -> None:
    capsys.readouterr()
    js, md = tmp_path / "m.json", tmp_path / "m.md"
    assert (
        main(["eval", "tracking", str(tracked), "--json", str(js), "--per-class", "--markdown", str(md)]) == 0
    )
    text = capsys.readouterr().out
    assert "overall" in text and "all frames" in text and "5°5cm" in text
    ev = json.loads(js.read_text())
    tm = json.loads((tracked / "tracking_metrics.json").read_text())
    for k in SUMMARY_KEYS:
        assert ev[k] == tm[k], k  # exactly, not approximately
    assert ev["pairing"]["pairs"] == ev["n_frames"] == ev["pairing"]["paired_by_track_inst_ids"]
    assert ev["pairing"]["unpaired_predictions"] == 0
    cats = set(tm["per_class"])
    assert md.read_text().startswith("| category |") and all(f"| {c} |" in md.read_text() for c in cats)


def test_pairing_without_instance_ids_uses_nearest(tracked: Path) -> None:
    raw = read_raw_results(tracked)
    ref = pair_tracking_results(raw).evaluate()
    shuffled = []
    for d in raw:
        d = {k: v for k, v in d.items() if k not in ("gt_inst_ids", "track_inst_ids")}
        order = np.arange(len(d["gt_class_ids"]))[::-1]  # gt in another order: pairing must not care
        for k in ("gt_class_ids", "gt_bboxes", "gt_RTs", "gt_scales", "gt_handle_visibility"):
            d[k] = d[k][order]
        shuffled.append(d)
    pairs = pair_tracking_results(shuffled[::-1])  # and the files in another order
    assert set(pairs.paired_by) == {"nearest"}
    rep = pairs.evaluate()
    assert rep.summary() == ref.summary()


def test_match_nearest_is_one_to_one_within_class() -> None:
    ta = np.array([[0.0, 0, 1], [0.5, 0, 1], [0, 0, 2]])
    tb = np.array([[0.45, 0, 1], [0.05, 0, 1], [9, 9, 9]])
    assert match_nearest(["mug", "mug", "can"], ta, ["mug", "mug", "bowl"], tb) == [(0, 1), (1, 0)]
    assert match_nearest([], np.zeros((0, 3)), ["mug"], tb[:1]) == []


def _track_init(sequence: Path, out: Path, init: Path, ckpt: Path, capsys) -> tuple[str, dict]:
    capsys.readouterr()
    args = ["track", "--data", str(sequence), "--out", str(out), "--init", str(init), "--ckpt", str(ckpt)]
    assert main([*args, "--iters", "1", "--no-progress"]) == 0
    return capsys.readouterr().out, json.loads((out / "tracking_metrics.json").read_text())


def test_track_init_from_results_file(sequence: Path, identity_ckpt: Path, tmp_path: Path, capsys) -> None:
    f0 = read_frame(sequence, "scene_1/0000")
    keep, drop = f0.objects[:-1], f0.objects[-1]
    preds = [dataclasses.replace(o, inst_id=i, score=1.0) for i, o in enumerate(keep)]
    init = tmp_path / "init"
    res = ImageResult(gt=list(f0.objects), pred=preds, image_path="scene_1/0000", frame_id="scene_1/0000")
    res.pred.append(dataclasses.replace(preds[0], inst_id=len(preds)))  # names no labelled object
    ids = [o.inst_id for o in keep] + [99]
    write_results_pkl(init / "results_scene_1_0000.pkl", res, {"pred_inst_ids": ids})
    ghost = ImageResult(gt=[], pred=preds[:1], image_path="scene_9/0007")  # a frame not in the data
    write_results_pkl(init / "results_scene_9_0007.pkl", ghost)
    out = tmp_path / "track"
    text, m = _track_init(sequence, out, init, identity_ckpt, capsys)
    assert "scene_9/0007" in text and m["init_frames_not_in_data"] == ["scene_9/0007"]
    assert f"instance(s) {drop.inst_id}" in text and m["untracked_objects"] == {"scene_1": [drop.inst_id]}
    assert m["init"] == str(init) and m["reinits"] == len(keep)
    assert len(m["init_entries_unmatched"]) == 1 and "instance 99" in m["init_entries_unmatched"][0]
    raw = sorted(read_raw_results(out), key=lambda d: d["image_path"])
    assert len(raw) == N_FRAMES
    for k, d in enumerate(raw):
        ids = d["track_inst_ids"].tolist()
        assert drop.inst_id not in ids and sorted(ids) == sorted(o.inst_id for o in keep)
        assert d["track_status"] == ["initialized" if k == 0 else "tracked"] * len(keep)
    # frame 0 starts from the file's poses (= the gt), and the identity network keeps them
    first = read_results_pkl(out / "results_scene_1_0000.pkl")
    gt = {o.inst_id: o for o in f0.objects}
    for p, tid in zip(first.pred, raw[0]["track_inst_ids"], strict=True):
        np.testing.assert_allclose(p.t, gt[int(tid)].t, atol=1e-6)
        np.testing.assert_allclose(p.size, gt[int(tid)].size, rtol=1e-6)
    assert m["miou"] > 50 and m["n_frames"] == N_FRAMES * len(keep)


def test_track_init_json_matched_by_nearest(
    sequence: Path, identity_ckpt: Path, tmp_path: Path, capsys
) -> None:
    # starts at frame 1 (nothing before), entries without inst_id: matched by class + translation
    f1 = read_frame(sequence, "scene_1/0001")
    init = write_init_json(tmp_path / "init.json", {"scene_1/0001": list(f1.objects)[::-1]})
    _, m = _track_init(sequence, tmp_path / "track", init, identity_ckpt, capsys)
    assert m["untracked_objects"] == {} and m["no_init_updates"] == len(
        read_frame(sequence, "scene_1/0000").objects
    )
    first = read_results_pkl(tmp_path / "track" / "results_scene_1_0001.pkl")
    d = read_raw_results(tmp_path / "track" / "results_scene_1_0001.pkl")[0]
    gt = {o.inst_id: o for o in f1.objects}
    for p, tid in zip(first.pred, d["track_inst_ids"], strict=True):
        np.testing.assert_allclose(p.t, gt[int(tid)].t, atol=1e-6)  # each init found its own object
    assert read_raw_results(tmp_path / "track" / "results_scene_1_0000.pkl")[0]["pred_RTs"].shape == (0, 4, 4)


@pytest.mark.parametrize("name, content", [("bad.json", b"{not json"), ("bad.pkl", b"\x00garbage")])
def test_track_init_malformed_file(sequence: Path, tmp_path: Path, capsys, name: str, content: bytes) -> None:
    bad = tmp_path / name
    bad.write_bytes(content)
    with pytest.raises(ValueError, match=str(bad)):
        read_inits(bad)
    args = [
        "track",
        "--data",
        str(sequence),
        "--out",
        str(tmp_path / "o"),
        "--init",
        str(bad),
        "--random-weights",
    ]
    capsys.readouterr()
    assert main(args) == 1
    assert str(bad) in capsys.readouterr().err
    with pytest.raises(SystemExit):  # --init and --jitter exclude each other
        main([*args, "--jitter", "none"])


def test_one_reflection_in_the_init_json_is_reported_and_the_others_tracked(
    sequence: Path, identity_ckpt: Path, tmp_path: Path, capsys
) -> None:
    f0 = read_frame(sequence, "scene_1/0000")
    objs = list(f0.objects)
    flipped = dataclasses.replace(objs[0], R=objs[0].R @ np.diag([1.0, 1.0, -1.0]))  # det -1
    init = write_init_json(tmp_path / "init.json", {"scene_1/0000": [flipped, *objs[1:]]})
    before = init.read_bytes()
    text, m = _track_init(sequence, tmp_path / "track", init, identity_ckpt, capsys)
    assert "init entries that are no pose (ignored, not tracked from): 1" in text
    assert len(m["init_entries_no_pose"]) == 1 and "init.json" in m["init_entries_no_pose"][0]
    assert "orthonormal" in m["init_entries_no_pose"][0]
    raw = read_raw_results(tmp_path / "track" / "results_scene_1_0000.pkl")[0]
    assert sorted(raw["track_inst_ids"].tolist()) == sorted(o.inst_id for o in objs[1:])
    assert init.read_bytes() == before
