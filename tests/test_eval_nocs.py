"""The NOCS protocol (catre.eval.nocs): hand-worked cases and matching properties."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from catre.cli.main import main
from catre.eval.nocs import (
    NocsReport,
    evaluate_nocs,
    iou_3d_nocs,
    match_iou,
    match_pose,
    rt_errors,
    voc_ap,
)
from catre.geometry.rotations import random_rotation, rotation_about_axis
from catre.geometry.symmetry import CATEGORIES, category_id

KEYS = ("iou_25", "iou_50", "iou_75", "5deg_2cm", "5deg_5cm", "10deg_2cm", "10deg_5cm", "5deg", "2cm")


def RT(R=None, t=(0.0, 0.0, 1.0), s=0.25) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = s * (np.eye(3) if R is None else R)
    out[:3, 3] = t
    return out


def image(gt=(), pred=()) -> dict:
    """gt: (class_id, RT, scales[, handle]) tuples; pred: (class_id, RT, scales, score)."""
    gt, pred = list(gt), list(pred)
    return {
        "gt_class_ids": np.array([g[0] for g in gt], dtype=np.int32),
        "gt_RTs": np.array([g[1] for g in gt]).reshape(-1, 4, 4),
        "gt_scales": np.array([g[2] for g in gt], dtype=float).reshape(-1, 3),
        "gt_handle_visibility": np.array([g[3] if len(g) > 3 else 1 for g in gt], dtype=np.int32),
        "pred_class_ids": np.array([p[0] for p in pred], dtype=np.int32),
        "pred_bboxes": np.zeros((len(pred), 4), dtype=np.int32) + 1,
        "pred_RTs": np.array([p[1] for p in pred]).reshape(-1, 4, 4),
        "pred_scales": np.array([p[2] for p in pred], dtype=float).reshape(-1, 3),
        "pred_scores": np.array([p[3] for p in pred], dtype=np.float32),
    }


SC = (0.6, 1.0, 0.8)  # non-square so that rotations about y change the box


def perfect_all_classes(seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(3):
        gts = [(c + 1, RT(random_rotation(rng=rng), (0.3 * c, 0.1 * k, 1.0)), SC) for c in range(6)]
        out.append(image(gts, [(g[0], g[1].copy(), g[2], 0.5 + 0.05 * i) for i, g in enumerate(gts)]))
    return out


# ----------------------------------------------------------------------------- IoU / errors
def test_iou_identical_and_disjoint():
    A = RT(random_rotation(rng=1))
    assert iou_3d_nocs(A, A, SC, SC, symmetric=False) == 1.0
    assert iou_3d_nocs(A, A, SC, SC, symmetric=True) == 1.0
    far = A.copy()
    far[:3, 3] += [5.0, 0, 0]
    assert iou_3d_nocs(far, A, SC, SC, symmetric=False) == 0.0
    assert iou_3d_nocs(far, A, SC, SC, symmetric=True) == 0.0


def test_iou_half_box_is_exactly_one_half():
    # same centre, half the x extent: intersection 1/2 of the union, exact in binary
    assert iou_3d_nocs(RT(s=1.0), RT(s=1.0), (0.5, 1, 1), (1, 1, 1), symmetric=False) == 0.5


def test_iou_symmetric_search_about_own_y():
    gt = RT(random_rotation(rng=2))
    pred = gt.copy()
    pred[:3, :3] = gt[:3, :3] @ rotation_about_axis("y", np.pi / 2)
    assert iou_3d_nocs(pred, gt, SC, SC, symmetric=False) < 0.9
    assert iou_3d_nocs(pred, gt, SC, SC, symmetric=True) == pytest.approx(1.0, abs=1e-9)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.0, 0.5))
def test_iou_properties(seed, shift):
    rng = np.random.default_rng(seed)
    a, b = RT(random_rotation(rng=rng)), RT(random_rotation(rng=rng), (shift, 0, 1))
    s1, s2 = rng.uniform(0.3, 1, 3), rng.uniform(0.3, 1, 3)
    plain, sym = iou_3d_nocs(a, b, s1, s2, False), iou_3d_nocs(a, b, s1, s2, True)
    assert 0.0 <= plain <= sym <= 1.0  # rotation 0 is among the 20 tried


def test_rt_errors_symmetry_and_scale_removal():
    R = random_rotation(rng=3)
    gt = RT(R, (0, 0, 1), s=0.2)
    pred = RT(R @ rotation_about_axis("y", 1.0), (0.03, 0, 1), s=0.35)  # scale differs: removed
    deg, cm = rt_errors(pred, gt, symmetric=False)
    assert deg == pytest.approx(np.degrees(1.0), abs=1e-6) and cm == pytest.approx(3.0)
    deg_sym, _ = rt_errors(pred, gt, symmetric=True, variant="spd")
    assert deg_sym == pytest.approx(0.0, abs=1e-5)
    # CATRE's reference leaves the y-axis cosine unclipped: 0 or NaN (which passes thresholds)
    d, _ = rt_errors(gt, gt, symmetric=True)
    assert d == 0.0 or np.isnan(d)
    with pytest.raises(ValueError, match="variant"):
        rt_errors(gt, gt, True, variant="nocs")


# ----------------------------------------------------------------------------- AP
def test_voc_ap_hand_computed():
    # ranked TP FP TP FP TP with 4 gts: precision 1, .5, .667, .5, .6 at recall .25 .25 .5 .5 .75
    m = np.array([0, -1, 1, -1, 2.0])
    s = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    assert voc_ap(m, s, 4) == pytest.approx(0.25 * (1 + 2 / 3 + 0.6), abs=1e-6)
    assert voc_ap(m[::-1], s[::-1], 4) == pytest.approx(0.25 * (1 + 2 / 3 + 0.6), abs=1e-6)  # ranked by score
    assert voc_ap(np.zeros(0), np.zeros(0), 3) == 0.0
    assert voc_ap(np.zeros(0), np.zeros(0), 0) == 0.0
    assert np.isnan(voc_ap(np.array([-1.0]), np.array([0.5]), 0))  # predictions, no gt: 0/0


# ----------------------------------------------------------------------------- matching
def _naive_match_iou(ov, thr):
    P, G = ov.shape
    pm, gm = -np.ones((len(thr), P)), -np.ones((len(thr), G))
    for s, t in enumerate(thr):
        for i in range(P):
            for j in np.argsort(ov[i])[::-1]:
                if gm[s, j] > -1:
                    continue
                if ov[i, j] < t:
                    break
                if ov[i, j] > t:
                    gm[s, j], pm[s, i] = i, j
                    break
    return pm, gm


def _naive_match_pose(err, degs, cms):
    P, G = err.shape[:2]
    pm, gm = -np.ones((len(degs), len(cms), P)), -np.ones((len(degs), len(cms), G))
    for d, dt in enumerate(degs):
        for s, ct in enumerate(cms):
            for i in range(P):
                for j in np.argsort(err[i].sum(-1)):
                    if gm[d, s, j] > -1 or err[i, j, 0] > dt or err[i, j, 1] > ct:
                        continue
                    gm[d, s, j], pm[d, s, i] = i, j
                    break
    return pm, gm


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 5), st.integers(0, 5), st.integers(0, 10_000))
def test_match_iou_equals_per_threshold_loop(P, G, seed):
    rng = np.random.default_rng(seed)
    ov = (rng.integers(0, 9, (P, G)) / 8).astype(np.float32)  # many ties and exact thresholds
    thr = [0.0, 0.125, 0.25, 0.5, 0.75]
    for got, want in zip(match_iou(ov, thr), _naive_match_iou(ov, thr), strict=True):
        np.testing.assert_array_equal(got, want)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 4), st.integers(0, 4), st.integers(0, 10_000))
def test_match_pose_equals_per_threshold_loop(P, G, seed):
    rng = np.random.default_rng(seed)
    err = rng.integers(0, 12, (P, G, 2)).astype(float)
    degs, cms = [2, 5, 10, 360], [2, 5, 100]
    for got, want in zip(match_pose(err, degs, cms), _naive_match_pose(err, degs, cms), strict=True):
        np.testing.assert_array_equal(got, want)


def test_match_iou_threshold_is_strict_and_taken_gts_are_skipped():
    ov = np.array([[0.5, 0.3], [0.5, 0.3]], dtype=np.float32)
    pm, gm = match_iou(ov, [0.25, 0.5])
    np.testing.assert_array_equal(pm, [[0, 1], [-1, -1]])  # pred 1 skips taken gt 0, takes gt 1
    np.testing.assert_array_equal(gm, [[0, 1], [-1, -1]])  # IoU == 0.5 never matches at 0.5


# ----------------------------------------------------------------------------- the protocol
def test_perfect_predictions_give_100_everywhere():
    s = evaluate_nocs(perfect_all_classes()).summary()
    for k in KEYS:
        assert s[k] == pytest.approx(100.0), k
        for c in CATEGORIES:
            assert s["per_class"][c][k] == pytest.approx(100.0), (c, k)


def test_float32_inputs_and_spd_variant():
    res = perfect_all_classes(1)
    for d in res:
        for k in ("gt_RTs", "pred_RTs", "gt_scales", "pred_scales"):
            d[k] = d[k].astype(np.float32)
    for variant in ("catre", "spd"):
        s = evaluate_nocs(res, variant=variant).summary()
        assert all(s[k] == pytest.approx(100.0) for k in KEYS)


@pytest.mark.parametrize(
    ("category", "handle", "symmetric"),
    [("bottle", 1, True), ("mug", 0, True), ("mug", 1, False), ("camera", 1, False)],
)
def test_rotation_about_y(category, handle, symmetric):
    cid = category_id(category)
    gt = RT(random_rotation(rng=4))
    pred = gt.copy()
    pred[:3, :3] = gt[:3, :3] @ rotation_about_axis("y", np.pi / 2)
    rep = evaluate_nocs([image([(cid, gt, SC, handle)], [(cid, pred, SC, 0.9)])])
    pc = rep.summary()["per_class"][category]
    if symmetric:  # still 0 degrees and full IoU
        assert pc["iou_75"] == pytest.approx(100) and pc["5deg_2cm"] == pytest.approx(100)
    else:  # 90 degrees off: a match only at "any rotation"
        assert pc["5deg"] == 0 and pc["2cm"] == pytest.approx(100)
        assert rep.pose_ap(360, 100, category) == pytest.approx(1.0)


def test_duplicate_prediction_is_a_false_positive():
    A, B = RT(t=(0, 0, 1)), RT(t=(1, 0, 1))
    cam = category_id("camera")
    rep = evaluate_nocs(
        [image([(cam, A, SC), (cam, B, SC)], [(cam, A, SC, 0.9), (cam, A, SC, 0.8), (cam, B, SC, 0.7)])]
    )
    # ranked TP FP TP: AP = 0.5 * 1 + 0.5 * 2/3
    assert rep.iou_ap(0.25, "camera") == pytest.approx(0.5 + 1 / 3, abs=1e-6)
    # the pose stage sees only the IoU-matched pairs: the duplicate is gone
    assert rep.pose_ap(5, 2, "camera") == pytest.approx(1.0)
    assert rep.n_pred[CATEGORIES.index("camera")] == 3 and rep.n_gt[CATEGORIES.index("camera")] == 2


def test_missed_detection_caps_recall_but_not_pose_ap():
    cam = category_id("camera")
    A, B = RT(t=(0, 0, 1)), RT(t=(1, 0, 1))
    rep = evaluate_nocs([image([(cam, A, SC), (cam, B, SC)], [(cam, A, SC, 0.9)])])
    assert rep.iou_ap(0.5, "camera") == pytest.approx(0.5)  # recall stops at 1/2
    # pose recall counts only gts detected at IoU 0.1 (the reference's use_matches_for_pose)
    assert rep.pose_ap(5, 2, "camera") == pytest.approx(1.0)


def test_spurious_detection_of_a_class():
    cam, lap = category_id("camera"), category_id("laptop")
    A = RT()
    far = RT(t=(3, 0, 1))
    imgs = [
        image([(cam, A, SC)], [(cam, far, SC, 0.95), (cam, A, SC, 0.5)]),  # ranked FP, TP
        image([(lap, A, SC)], [(lap, A, SC, 0.9)]),
        image([], [(lap, far, SC, 0.1)]),  # a laptop where there is none: lowest score, FP
    ]
    rep = evaluate_nocs(imgs)
    assert rep.iou_ap(0.5, "camera") == pytest.approx(0.5)
    assert rep.iou_ap(0.5, "laptop") == pytest.approx(1.0)  # the FP ranks after full recall


def test_empty_images_change_nothing():
    base = perfect_all_classes(2)
    empty = image()
    a = evaluate_nocs(base)
    b = evaluate_nocs([empty, *base, empty])
    np.testing.assert_array_equal(a.iou_aps, b.iou_aps)
    np.testing.assert_array_equal(a.pose_aps, b.pose_aps)
    assert b.n_images == len(base) + 2
    r = evaluate_nocs([empty])  # nothing at all: every AP 0
    assert np.all(r.iou_aps == 0) and np.all(r.pose_aps == 0)


def test_classes_without_ground_truth_follow_the_reference():
    bottle, lap = category_id("bottle"), category_id("laptop")
    A = RT()
    rep = evaluate_nocs([image([(bottle, A, SC)], [(bottle, A, SC, 0.9)])])
    s = rep.summary()
    assert s["per_class"]["bottle"]["iou_50"] == pytest.approx(100)
    assert s["per_class"]["camera"]["iou_50"] == 0.0  # no gt, no predictions: AP 0
    assert s["iou_50"] == pytest.approx(100 / 6)  # ... and it counts in the mean
    rep = evaluate_nocs([image([(bottle, A, SC)], [(bottle, A, SC, 0.9), (lap, A, SC, 0.5)])])
    s = rep.summary()
    assert np.isnan(s["per_class"]["laptop"]["iou_50"]) and np.isnan(s["iou_50"])  # 0/0 recall
    assert s["per_class"]["laptop"]["5deg_2cm"] == 0.0  # no pair survives the IoU filter


def test_thresholds_on_the_boundary():
    cam = category_id("camera")
    gt = RT(s=1.0, t=(0, 0, 1))
    half = image([(cam, gt, (1, 1, 1))], [(cam, gt, (0.5, 1, 1), 0.9)])  # IoU exactly 0.5
    rep = evaluate_nocs([half], iou_thresholds=(0.1, 0.25, 0.5))
    assert rep.iou_ap(0.25, "camera") == 1.0 and rep.iou_ap(0.5, "camera") == 0.0  # IoU > thr
    shifted = gt.copy()
    shifted[0, 3] += 2.0**-5  # 3.125 cm, exact in binary
    rep = evaluate_nocs(
        [image([(cam, gt, (1, 1, 1))], [(cam, shifted, (1, 1, 1), 0.9)])], shift_thresholds=(3.0, 3.125)
    )
    assert rep.pose_ap(5, 3.0, "camera") == 0.0 and rep.pose_ap(5, 3.125, "camera") == 1.0  # err <= thr


def test_report_lookups_and_validation():
    rep = evaluate_nocs(perfect_all_classes())
    assert (
        isinstance(rep, NocsReport) and rep.degree_thresholds[-1] == 360 and rep.shift_thresholds[-1] == 100
    )
    with pytest.raises(ValueError, match="not evaluated"):
        rep.iou_ap(0.3)
    with pytest.raises(ValueError, match="category"):
        rep.pose_ap(5, 2, "cup")
    bad = perfect_all_classes()[:1]
    del bad[0]["pred_scores"]
    with pytest.raises(ValueError, match="pred_scores"):
        evaluate_nocs(bad)
    bad = perfect_all_classes()[:1]
    bad[0]["gt_RTs"][0, 3, 0] = 1.0
    with pytest.raises(ValueError, match=r"\[0, 0, 0, 1\]"):
        evaluate_nocs(bad)
    bad = perfect_all_classes()[:1]
    bad[0]["pred_scales"][0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        evaluate_nocs(bad)


# ----------------------------------------------------------------------------- CLI
def _write_results(tmp_path, name, imgs):
    d = tmp_path / name
    d.mkdir()
    for i, img in enumerate(imgs):
        with (d / f"results_real_test_scene_1_{i:04d}.pkl").open("wb") as f:
            pickle.dump(img, f)
    return d


def test_cli_writes_json_markdown_and_plots(tmp_path, capsys):
    good = perfect_all_classes(3)
    bad = [dict(d) for d in good]
    for d in bad:
        d["pred_RTs"] = d["pred_RTs"].copy()
        d["pred_RTs"][:, 0, 3] += 0.03  # 3 cm off
        K = 2
        d["pred_RTs_iter"] = np.stack([d["pred_RTs"], good[0]["pred_RTs"][: len(d["pred_RTs"])]])[:K]
        d["pred_scales_iter"] = np.stack([d["pred_scales"]] * K)
    res_dir = _write_results(tmp_path, "catre", good)
    init_dir = _write_results(tmp_path, "init", bad)
    out = tmp_path / "out.json"
    md = tmp_path / "table.md"
    assert main(["eval", "nocs", str(res_dir), "--json", str(out), "--per-class", "--markdown", str(md)]) == 0
    s = json.loads(out.read_text())
    assert set(KEYS) <= set(s) and set(s["per_class"]) == set(CATEGORIES)
    assert all(s[k] == pytest.approx(100) for k in KEYS)
    assert "IoU75" in md.read_text() and "catre / mug" in md.read_text()
    assert "5°2cm" in capsys.readouterr().out

    plots = tmp_path / "plots"
    argv = ["eval", "nocs", str(res_dir), "--compare", str(init_dir), "--labels", "CATRE", "init"]
    assert main([*argv, "--json", str(out), "--plot-dir", str(plots)]) == 0
    s = json.loads(out.read_text())
    assert (
        set(s) == {"CATRE", "init"}
        and s["init"]["5deg_2cm"] == 0.0
        and s["init"]["5deg_5cm"] == pytest.approx(100)
    )
    assert (plots / "ap_curves.png").stat().st_size > 0
    assert "init" in (plots / "iterations_init.md").read_text()


def test_compare_refuses_results_of_other_frames(tmp_path, capsys):
    imgs = perfect_all_classes(3)
    for i, d in enumerate(imgs):
        d["image_path"] = f"data/real/test/scene_1/{i:04d}"
    a = _write_results(tmp_path, "a", imgs[:2])
    b = _write_results(tmp_path, "b", imgs[1:])
    assert main(["eval", "nocs", str(a), "--compare", str(b)]) == 1
    err = capsys.readouterr().err
    assert f"--compare: {b} and {a} cover different frames" in err and "Traceback" not in err
    assert main(["eval", "nocs", str(a), "--compare", str(a)]) == 0  # the same frames compare


def test_cli_rejects_a_bad_file(tmp_path, capsys):
    d = perfect_all_classes()[0]
    d["gt_scales"] = d["gt_scales"][:1]
    res_dir = _write_results(tmp_path, "bad", [d])
    assert main(["eval", "nocs", str(res_dir)]) == 1
    assert "gt_scales" in capsys.readouterr().err
    assert main(["eval", "nocs", str(tmp_path / "missing")]) == 1


def test_cli_never_writes_its_outputs_into_or_over_the_results(tmp_path, capsys):
    res = _write_results(tmp_path, "res", perfect_all_classes(2))
    other = _write_results(tmp_path, "other", perfect_all_classes(2))
    one = res / "results_real_test_scene_1_0000.pkl"
    before = {p: p.read_bytes() for p in sorted(tmp_path.rglob("*.pkl"))}
    cases = [
        (["--json", str(one)], f"--json {one} lies inside the input RESULTS {res}"),
        (["--markdown", str(res / "t.md")], f"--markdown {res / 't.md'} lies inside the input RESULTS"),
        (["--plot-dir", str(res)], f"--plot-dir {res} is the input RESULTS {res}"),
        (["--compare", str(other), "--json", str(other / "s.json")], "lies inside the input --compare"),
    ]
    for extra, words in cases:
        assert main(["eval", "nocs", str(res), *extra]) == 1
        err = capsys.readouterr().err
        assert words in err and "Traceback" not in err
    assert main(["eval", "nocs", str(one), "--json", str(one)]) == 1
    assert f"--json {one} is the input RESULTS {one}" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in sorted(tmp_path.rglob("*.pkl"))} == before
    assert sorted(p.name for p in res.iterdir()) == sorted(p.name for p in other.iterdir())
