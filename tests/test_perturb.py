"""catre.data.inits.perturb / ``catre perturb``: init poses from ground truth."""

from __future__ import annotations

import math
import pickle
from pathlib import Path

import numpy as np
import pytest

from catre.cli.main import main
from catre.data.formats import nocs
from catre.data.formats.results import read_init_json, read_results_dir
from catre.data.inits.perturb import (
    PROFILES,
    NoiseProfile,
    perturb_dataset,
    perturb_mask,
    perturb_objects,
    profile_by_name,
)
from catre.data.sim.synth import SynthConfig, generate_dataset
from catre.data.types import ObjectAnnotation
from catre.geometry.rotations import geodesic_angle, random_rotation


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    generate_dataset(
        out, 3, seed=5, config=SynthConfig(min_objects=3, max_objects=4), workers=1, progress=False
    )
    return out


def _objects(n: int, seed: int = 0, category: str = "camera") -> list[ObjectAnnotation]:
    """``n`` gt objects at random poses 0.5-1 m in front of the camera, sides >= 0.1 m."""
    rng = np.random.default_rng(seed)
    Rs = random_rotation(n, rng)
    ts = np.c_[rng.uniform(-0.2, 0.2, (n, 2)), rng.uniform(0.5, 1.0, n)]
    ss = rng.uniform(0.1, 0.3, (n, 3))
    return [ObjectAnnotation(i, category, 3, Rs[i], ts[i], ss[i], bbox=(10, 10, 50, 50)) for i in range(n)]


def _errors(gt: list[ObjectAnnotation], pred: list[ObjectAnnotation]) -> tuple[np.ndarray, ...]:
    by_id = {o.inst_id: o for o in gt}
    g = [by_id[p.extra["gt_inst_id"]] for p in pred]
    rot = np.degrees(geodesic_angle(np.stack([p.R for p in pred]), np.stack([o.R for o in g])))
    dt = np.stack([p.t - o.t for p, o in zip(pred, g, strict=True)])
    ds = np.stack([p.size - o.size for p, o in zip(pred, g, strict=True)])
    return rot, dt, ds


def test_gt_noise_matches_the_training_tables() -> None:
    gt = _objects(6000)
    pred = perturb_objects(gt, "gt-noise", seed=1, frame_id="scene_1/0000")
    assert len(pred) == len(gt)  # gt-noise misses nothing
    rot, dt, ds = _errors(gt, pred)
    # One std per object from each table: the RMS is the root of the mean of the squared stds.
    rms_rot = math.sqrt(np.mean(np.square([10.0, 5.0, 2.5, 1.25])))
    rms_t = math.sqrt(np.mean(np.square([0.02, 0.01, 0.005])))
    rms_s = math.sqrt(np.mean(np.square([0.01, 0.005, 0.002])))
    # geodesic angle = |N(0, std)|, so its RMS is the std's RMS (the 45° cap almost never binds).
    assert np.sqrt(np.mean(rot**2)) == pytest.approx(rms_rot, rel=0.05)
    assert rot.max() <= 45.0 + 1e-6
    assert np.sqrt(np.mean(dt**2, axis=0)) == pytest.approx([rms_t] * 3, rel=0.06)
    assert np.sqrt(np.mean(ds**2, axis=0)) == pytest.approx([rms_s] * 3, rel=0.06)


def test_multiplier_scales_the_errors() -> None:
    gt = _objects(3000)
    for profile in ("gt-noise", "spd"):
        e1 = _errors(gt, perturb_objects(gt, profile, 3, "scene_1/0000"))
        e2 = _errors(gt, perturb_objects(gt, profile, 3, "scene_1/0000", multiplier=2.0))
        # Same draws, twice the stds: every error doubles (up to the caps / the z >= 0.1 clip).
        assert np.median(e2[0] / np.maximum(e1[0], 1e-9)) == pytest.approx(2.0, rel=1e-3)
        ratio_t = np.linalg.norm(e2[1], axis=1) / np.linalg.norm(e1[1], axis=1)
        assert np.median(ratio_t) == pytest.approx(2.0, rel=1e-3)
    assert profile_by_name("gt-noise", 2.0).max_rot_deg == 90.0
    with pytest.raises(ValueError, match="multiplier"):
        profile_by_name("spd", -1.0)
    with pytest.raises(ValueError, match="profile"):
        profile_by_name("posecnn")


def test_detector_effects() -> None:
    gt = _objects(4000, category="mug")
    pred = perturb_objects(gt, "spd", 0, "scene_1/0000")
    # Missed objects are absent; the rest keep gt order and name their source.
    ids = [p.extra["gt_inst_id"] for p in pred]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    assert 1 - len(pred) / len(gt) == pytest.approx(PROFILES["spd"].miss_rate, abs=0.015)
    assert [p.inst_id for p in pred] == list(range(len(pred)))
    # Scores rank better estimates higher (noisily).
    rot, dt, _ = _errors(gt, pred)
    scores = np.array([p.score for p in pred])
    assert np.all((scores > 0) & (scores < 1))
    good = (rot < 5) & (np.linalg.norm(dt, axis=1) < 0.02)
    assert scores[good].mean() > scores[~good].mean() + 0.1
    flipped = np.mean([not p.handle_visible for p in pred])
    assert flipped == pytest.approx(PROFILES["spd"].handle_flip, abs=0.02)
    none = NoiseProfile("none", 1.0, 0.0, (1.0, 1.0), (1.0, 1.0), 1.0, (0.1, 0.1))
    assert perturb_objects(gt[:10], none, 0, "scene_1/0000") == []


def test_objects_are_independent_and_seeded() -> None:
    gt = _objects(20)
    a = perturb_objects(gt, "nocs", 7, "scene_1/0000")
    b = perturb_objects(gt[5:], "nocs", 7, "scene_1/0000")
    c = perturb_objects(gt, "nocs", 8, "scene_1/0000")
    by_src = {p.extra["gt_inst_id"]: p for p in a}
    for p in b:  # dropping other objects changes nothing about this one
        np.testing.assert_array_equal(p.R, by_src[p.extra["gt_inst_id"]].R)
    assert not np.allclose(a[0].t, c[0].t)


def test_perturb_mask() -> None:
    m = np.zeros((40, 40), bool)
    m[10:20, 10:20] = True
    assert perturb_mask(m, 2).sum() > m.sum()
    assert perturb_mask(m, -2).sum() == 36  # 10x10 eroded by 2 on each side
    assert perturb_mask(m, -6).sum() == m.sum()  # would vanish: kept
    np.testing.assert_array_equal(perturb_mask(m, 0), m)


def test_dataset_both_formats(data: Path, tmp_path: Path) -> None:
    frames = {f: nocs.read_frame(data, f) for f in nocs.list_frames(data)}
    out = tmp_path / "res"
    rep = perturb_dataset(data, "spd", out, seed=3, progress=False)
    assert rep.frames == len(frames)
    results = read_results_dir(out)
    assert len(results) == len(frames)
    for r in results:
        fr = frames[r.frame_id]
        assert r.image_path == fr.frame_id
        assert [g.inst_id for g in r.gt] == list(range(len(fr.objects)))
        for g, o in zip(r.gt, fr.objects, strict=True):
            np.testing.assert_allclose(g.size, o.size, rtol=1e-6)
            np.testing.assert_allclose(g.R, o.R, atol=1e-6)
        ids = r.extra["pred_inst_ids"]
        assert set(ids.tolist()) <= {o.inst_id for o in fr.objects}
        for p in r.pred:
            assert p.bbox is not None and 0 < p.score < 1
            # pred_RTs carry sR with s = ||size||: normalised scales have unit diagonal
            assert np.linalg.norm(p.extra["scales"]) == pytest.approx(1.0)

    js = tmp_path / "init.json"
    perturb_dataset(data, "spd", js, seed=3, fmt="json", progress=False)
    inits = read_init_json(js)
    assert sorted(inits) == sorted(frames)
    by_frame = {r.frame_id: r for r in results}
    for fid, objs in inits.items():
        fr = frames[fid]
        assert len(objs) == len(by_frame[fid].pred)
        for o, p in zip(objs, by_frame[fid].pred, strict=True):
            np.testing.assert_allclose(o.t, p.t, atol=1e-9)
            np.testing.assert_allclose(o.size, p.size, rtol=1e-6)
            assert o.mask is not None and o.mask.shape == fr.depth.shape
            gt_mask = fr.instance_mask(o.extra["init_json"]["inst_id"])
            iou = (o.mask & gt_mask).sum() / (o.mask | gt_mask).sum()
            assert iou > 0.3  # eroded / dilated by a few pixels, same object


def test_dataset_is_deterministic(data: Path, tmp_path: Path) -> None:
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for out, seed in ((a, 1), (b, 1), (c, 2)):
        perturb_dataset(data, "nocs", out, seed=seed, progress=False)
    files = sorted(p.name for p in a.iterdir())
    assert files == sorted(p.name for p in b.iterdir())
    assert all((a / f).read_bytes() == (b / f).read_bytes() for f in files)
    assert any((a / f).read_bytes() != (c / f).read_bytes() for f in files)
    with pytest.raises(ValueError, match="overwrite"):
        perturb_dataset(data, "nocs", a, seed=1, progress=False)
    perturb_dataset(data, "nocs", a, seed=1, overwrite=True, progress=False)


def test_cli(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "gt"
    common = ["perturb", "--data", str(data), "--no-progress"]
    assert main([*common, "--profile", "gt-noise", "--multiplier", "0.5", "--out", str(out)]) == 0
    with open(sorted(out.glob("results_*.pkl"))[0], "rb") as f:
        d = pickle.load(f)
    assert {"gt_RTs", "pred_RTs", "pred_scores", "pred_bboxes", "image_path"} <= set(d)
    js = tmp_path / "i.json"
    assert main([*common, "--profile", "dualposenet", "--format", "json", "--out", str(js)]) == 0
    assert read_init_json(js)
    assert main([*common, "--profile", "spd", "--out", str(out)]) == 1  # refuses to mix files


def test_perturb_never_writes_into_its_data_and_checks_the_seed_first(data: Path, tmp_path: Path) -> None:
    before = {p: p.read_bytes() for p in sorted(data.rglob("*")) if p.is_file()}
    for out, how in ((data, "is"), (data / "scene_1", "lies inside"), (data.parent, "contains")):
        with pytest.raises(ValueError, match=rf"^--out {out} {how} the input --data {data}"):
            perturb_dataset(data, "spd", out, overwrite=True, progress=False)
    with pytest.raises(ValueError, match=r"^seed must be a whole number >= 0, got -1$"):
        perturb_dataset(data, "spd", tmp_path / "p", seed=-1, progress=False)
    assert not (tmp_path / "p").exists()
    assert {p: p.read_bytes() for p in sorted(data.rglob("*")) if p.is_file()} == before
