"""Pose errors, ADD / ADD-S / AUC (catre.eval.pose), BOP errors (catre.eval.bop), tracking."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from catre.eval.bop import (
    ar_mspd,
    ar_mssd,
    ar_vsd,
    mspd,
    mssd,
    symmetry_transformations,
    vsd,
)
from catre.eval.pose import (
    add,
    add_accuracy,
    add_summary,
    adds,
    auc_add,
    pose_accuracy,
    pose_errors,
    rotation_error_deg,
    translation_error_cm,
)
from catre.eval.tracking import evaluate_tracking
from catre.geometry.rotations import random_rotation, rotation_about_axis

I3 = np.eye(3)


def ring(n: int = 36, r: float = 0.05) -> np.ndarray:
    """Points on a circle about the y axis: symmetric under rotations by 2 pi / n about y."""
    a = 2 * np.pi * np.arange(n) / n
    return np.stack([r * np.cos(a), np.zeros(n), r * np.sin(a)], 1)


# ----------------------------------------------------------------------------- pose errors
def test_rotation_and_translation_errors():
    R = random_rotation(rng=0)
    Ry = R @ rotation_about_axis("y", 0.5)
    assert rotation_error_deg(Ry, R) == pytest.approx(np.degrees(0.5))
    assert rotation_error_deg(Ry, R, symmetric=True) == pytest.approx(0.0, abs=1e-6)
    both = rotation_error_deg(np.stack([Ry, Ry]), np.stack([R, R]), symmetric=np.array([False, True]))
    np.testing.assert_allclose(both, [np.degrees(0.5), 0.0], atol=1e-6)
    assert translation_error_cm([0.03, 0.04, 1.0], [0, 0, 1.0]) == pytest.approx(5.0)
    e = pose_errors(Ry, [0.01, -0.02, 1.0], R, [0, 0, 1.0])
    np.testing.assert_allclose(e.trans_axis_cm, [1.0, 2.0, 0.0], atol=1e-9)
    assert e.axis_deg[1] == pytest.approx(0.0, abs=1e-5)  # rotation about y keeps the y axis
    assert e.axis_deg[0] == pytest.approx(np.degrees(0.5))


def test_add_and_adds_on_a_symmetric_shape():
    pts = ring()
    R, t = random_rotation(rng=1), np.array([0.1, 0.0, 0.8])
    R_sym = R @ rotation_about_axis("y", 2 * np.pi / 36 * 5)  # maps the ring onto itself
    assert add(R, t, R, t, pts) == pytest.approx(0.0, abs=1e-12)
    assert add(R, t + np.array([0.01, 0, 0]), R, t, pts) == pytest.approx(0.01)
    assert add(R_sym, t, R, t, pts) > 0.02
    assert adds(R_sym, t, R, t, pts) == pytest.approx(0.0, abs=1e-9)
    assert adds(R, t + np.array([0.01, 0, 0]), R, t, pts) <= 0.01 + 1e-12
    with pytest.raises(ValueError, match="pts"):
        add(R, t, R, t, np.zeros((0, 3)))


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_adds_never_exceeds_add(seed):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(50, 3)) * 0.05
    R1, R2 = random_rotation(rng=rng), random_rotation(rng=rng)
    t1, t2 = rng.normal(size=3) * 0.05, rng.normal(size=3) * 0.05
    assert adds(R1, t1, R2, t2, pts) <= add(R1, t1, R2, t2, pts) + 1e-12


def test_add_accuracy_and_auc_on_known_errors():
    assert add_accuracy([0.001, 0.02, np.nan], diameter=0.1) == pytest.approx(1 / 3)  # < 0.01
    assert add_accuracy([0.009, 0.011], diameter=[0.1, 0.2]) == 1.0
    # exact area: mean of max(0, 1 - e / 0.1)
    assert auc_add([0.0, 0.05, 0.2]) == pytest.approx((1 + 0.5 + 0) / 3)
    assert auc_add([0.0, 0.05, 0.2, np.nan]) == pytest.approx(1.5 / 4)
    assert auc_add([0.05], steps=11) == pytest.approx(6 / 11)  # thresholds 0.05 .. 0.10 pass
    assert auc_add(np.full(10, 0.03), steps=100001) == pytest.approx(0.7, abs=1e-4)
    with pytest.raises(ValueError):
        auc_add([])


def test_add_summary_pools_groups_as_their_gt_weighted_mean():
    rng = np.random.default_rng(3)
    err = np.concatenate([rng.uniform(0, 40, 7), [np.inf], rng.uniform(0, 200, 5)])
    dia = np.concatenate([np.full(8, 120.0), np.full(5, 300.0)])
    whole, a, b = add_summary(err, dia), add_summary(err[:8], dia[:8]), add_summary(err[8:], dia[8:])
    assert whole["n_gt"] == 13 and whole["n_missing"] == 1 and a["n_missing"] == 1
    for key in ("add_01d", "auc"):
        assert whole[key] == pytest.approx((a[key] * 8 + b[key] * 5) / 13)
    assert a["median_mm"] == pytest.approx(np.median(err[:7]))
    assert np.isnan(add_summary([np.inf], [100.0])["median_mm"])
    with pytest.raises(ValueError, match="diameters_mm"):
        add_summary(err, dia[:3])


def test_pose_accuracy_counts_objects_within_both_thresholds():
    r = np.array([1.0, 5.0, 5.0, 9.0, 12.0, np.nan])
    t = np.array([1.0, 2.0, 2.5, 4.0, 1.0, 1.0])
    assert pose_accuracy(r, t, 5, 2) == pytest.approx(100 * 2 / 6)  # thresholds are inclusive
    assert pose_accuracy(r, t, 5, 5) == pytest.approx(100 * 3 / 6)
    assert pose_accuracy(r, t, 10, 5) == pytest.approx(100 * 4 / 6)  # NaN is a failure
    assert pose_accuracy(np.float32(r), np.float32(t), 180, 100) == pytest.approx(100 * 5 / 6)
    with pytest.raises(ValueError, match="rot_err_deg"):
        pose_accuracy([], [], 5, 2)
    with pytest.raises(ValueError, match="same shape"):
        pose_accuracy(r, t[:3], 5, 2)
    with pytest.raises(ValueError, match="cm"):
        pose_accuracy(r, t, 5, -1)


# ----------------------------------------------------------------------------- BOP
def test_symmetry_transformations():
    info = {"diameter": 100.0, "symmetries_discrete": [list(np.diag([-1.0, -1, 1, 1]).ravel())]}
    syms = symmetry_transformations(info)
    assert syms.shape == (2, 4, 4) and np.allclose(syms[0], np.eye(4))
    info = {"diameter": 100.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    syms = symmetry_transformations(info)
    assert syms.shape == (315, 4, 4)  # ceil(pi / 0.01) steps over the full turn, identity first
    assert np.allclose(syms[0], np.eye(4))
    assert symmetry_transformations({"diameter": 1.0}).shape == (1, 4, 4)


def test_mssd_mspd():
    pts = np.random.default_rng(0).normal(size=(200, 3)) * 30.0  # mm
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    R, t = random_rotation(rng=2), np.array([0.0, 0.0, 600.0])
    assert mssd(R, t, R, t, pts) == 0.0 and mspd(R, t, R, t, K, pts) == 0.0
    assert mssd(R, t + np.array([5, 0, 0]), R, t, pts) == pytest.approx(5.0)
    flat = pts * [1, 1, 0]  # all at depth 600 mm with R = I: a 6 mm shift is 6 px
    assert mspd(I3, t + np.array([6, 0, 0]), I3, t, K, flat) == pytest.approx(6.0)
    flip = np.diag([-1.0, -1, 1, 1])  # a 180 degree symmetry about z
    R_flip = R @ flip[:3, :3]
    syms = symmetry_transformations({"symmetries_discrete": [list(flip.ravel())]})
    assert mssd(R_flip, t, R, t, pts) > 10
    assert mssd(R_flip, t, R, t, pts, syms) == pytest.approx(0.0, abs=1e-9)
    d = 100.0
    # recall over 5, 10, .., 50 mm (0.05..0.5 x diameter): 5.5 mm passes 9 of 10, 26 mm 5
    assert ar_mssd([5.5, 26.0], d) == pytest.approx((0.9 + 0.5) / 2)
    assert ar_mspd([4.9, 100.0]) == pytest.approx(0.5)
    assert ar_mspd([15.0], image_width=1280) == pytest.approx(0.9)  # thresholds 10..100 px


def test_vsd_is_zero_for_identical_poses_and_one_far_off():
    mesh = trimesh.creation.box(extents=(60.0, 40.0, 50.0))
    K = np.array([[200.0, 0, 32], [0, 200, 24], [0, 0, 1]])
    R, t = rotation_about_axis("y", 0.3) @ rotation_about_axis("x", 0.2), np.array([0.0, 0.0, 500.0])
    from catre.eval.bop import render_depth

    depth = render_depth(mesh, R, t, K, (48, 64))
    assert (depth > 0).sum() > 50
    e = vsd(R, t, R, t, depth, K, mesh, diameter=90.0)
    assert e.shape == (10,) and np.all(e == 0)
    e = vsd(R, t + np.array([0, 0, 200.0]), R, t, depth, K, mesh, diameter=90.0)
    assert np.all(e > 0.9)
    assert ar_vsd(np.zeros((3, 10))) == 1.0 and ar_vsd(np.ones((2, 10))) == 0.0


# ----------------------------------------------------------------------------- tracking
def test_tracking_perfect_and_symmetric():
    rng = np.random.default_rng(3)
    n = 6
    R = random_rotation(n, rng=rng)
    t = rng.normal(size=(n, 3)) * 0.1 + [0, 0, 1]
    s = rng.uniform(0.05, 0.2, (n, 3))
    cats = ["bottle", "bottle", "camera", "camera", "mug", "mug"]
    rep = evaluate_tracking(R, t, s, R, t, s, cats)
    assert rep.overall["miou"] == pytest.approx(100) and rep.overall["acc_5deg_5cm"] == 100
    assert rep.overall["rot_err_deg"] == pytest.approx(0, abs=1e-5)
    assert set(rep.per_class) == {"bottle", "camera", "mug"}
    R_y = R @ rotation_about_axis("y", 0.7)
    rep = evaluate_tracking(R_y, t, s, R, t, s, cats, handle_visible=[1, 1, 1, 1, 0, 1])
    assert rep.per_class["bottle"]["rot_err_deg"] == pytest.approx(0, abs=1e-5)
    assert rep.per_class["camera"]["rot_err_deg"] == pytest.approx(np.degrees(0.7))
    assert rep.iou[4] > rep.iou[5]  # the handle-less mug searches about y, the other does not
    assert rep.per_class["camera"]["acc_5deg_5cm"] == 0.0
    with pytest.raises(ValueError, match="t_pred"):
        evaluate_tracking(R, t[:2], s, R, t, s, cats)
