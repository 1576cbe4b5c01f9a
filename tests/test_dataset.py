"""The per-object training Dataset: shapes, dtypes, determinism, workers, skip-and-count."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from _reader_helpers import default_objects, make_bop, make_nocs_frame
from catre.data.dataset import BopFrames, InitNoise, NocsFrames, ObjectSampleDataset, collate
from catre.data.formats.bop import load_models_info
from catre.data.formats.nocs import read_frame


@pytest.fixture
def nocs_root(tmp_path: Path) -> Path:
    root = tmp_path / "real_test"
    for fid in ("scene_1/0000", "scene_1/0001", "scene_2/0000"):
        make_nocs_frame(root, fid)
    return root


def _stack(ds: ObjectSampleDataset, num_workers: int) -> dict:
    dl = DataLoader(ds, batch_size=2, num_workers=num_workers, collate_fn=collate, shuffle=False)
    batches = list(dl)
    return {
        k: torch.cat([b[k] for b in batches]) if isinstance(batches[0][k], torch.Tensor) else None
        for k in batches[0]
    }


def test_items_have_the_right_shapes_and_dtypes(nocs_root: Path) -> None:
    ds = ObjectSampleDataset(NocsFrames(nocs_root), n_obs=256, n_prior=128, prior="box", seed=1)
    assert len(ds) == 6
    it = ds[1]
    assert it["points"].shape == (256, 3) and it["points"].dtype == torch.float32
    assert it["prior"].shape == (128, 3) and it["prior"].dtype == torch.float32
    assert it["R"].shape == (3, 3) and it["t"].shape == (3,) and it["size"].shape == (3,)
    assert it["category"].dtype == torch.int64 and ds.categories[int(it["category"])] == "bottle"
    assert it["class_id"] == 1 and it["symmetric"].dtype == torch.bool and bool(it["symmetric"])
    assert it["frame_id"] == "scene_1/0000" and "R_init" not in it
    mug = ds[0]
    assert not bool(mug["handle_visible"]) and bool(mug["symmetric"])  # handle hidden -> symmetric
    # Points lie on the object's depth plane, inside the ball around the gt centre.
    o = default_objects()[1]
    assert torch.allclose(it["points"][:, 2], torch.tensor(0.8))
    radius = 0.6 * np.linalg.norm(o["size"] * o["scale"])
    assert float((it["points"] - it["t"]).norm(dim=1).max()) <= radius + 1e-6
    batch = collate([ds[0], ds[1]])
    assert batch["points"].shape == (2, 256, 3) and batch["frame_id"] == ["scene_1/0000"] * 2


def test_deterministic_for_a_seed(nocs_root: Path) -> None:
    kw = dict(n_obs=64, n_prior=32, prior="box", init_noise=True)
    a = ObjectSampleDataset(NocsFrames(nocs_root), seed=5, **kw)
    b = ObjectSampleDataset(NocsFrames(nocs_root), seed=5, **kw)
    c = ObjectSampleDataset(NocsFrames(nocs_root), seed=6, **kw)
    for i in range(len(a)):
        for k in ("points", "R_init", "t_init", "size_init"):
            assert torch.equal(a[i][k], b[i][k])
    assert not torch.equal(a[2]["points"], c[2]["points"])
    a.set_epoch(1)
    assert not torch.equal(a[2]["t_init"], b[2]["t_init"])


def test_same_samples_with_and_without_workers(nocs_root: Path) -> None:
    ds = ObjectSampleDataset(
        NocsFrames(nocs_root), n_obs=64, n_prior=32, prior="axes", seed=3, init_noise=True
    )
    s0, s2 = _stack(ds, 0), _stack(ds, 2)
    for k, v in s0.items():
        if v is not None:
            assert torch.equal(v, s2[k]), k


def test_init_noise_moves_the_ball(nocs_root: Path) -> None:
    noise = InitNoise(rot_std_deg=(5.0,), trans_std=(0.01,), size_std=(0.005,))
    ds = ObjectSampleDataset(NocsFrames(nocs_root), n_obs=64, n_prior=32, prior="box", init_noise=noise)
    it = ds[3]
    assert not torch.equal(it["t_init"], it["t"]) and float((it["t_init"] - it["t"]).abs().max()) < 0.1
    R = it["R_init"].double()
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-5)
    assert bool((it["size_init"] >= 0.04).all())


def test_yaw_noise_turns_about_the_objects_up_axis() -> None:
    rng = np.random.default_rng(0)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.linalg.det(R)  # a proper rotation
    t, s = np.array([0.0, 0.0, 0.7]), np.array([0.1, 0.2, 0.1])
    yaw = InitNoise(rot_std_deg=(10.0,), yaw_prob=1.0)
    angles = []
    for _ in range(50):
        Ri, _, _ = yaw.sample(R, t, s, rng)
        rel = R.T @ Ri  # in the object frame: a rotation about y only
        np.testing.assert_allclose(rel[:, 1], [0.0, 1.0, 0.0], atol=1e-12)
        angles.append(np.degrees(np.arctan2(rel[0, 2], rel[0, 0])))
    assert 5.0 < np.std(angles) < 15.0  # N(0, 10 deg)
    some = InitNoise(rot_std_deg=(10.0,), yaw_prob=0.0)
    tilted = [np.abs((R.T @ some.sample(R, t, s, rng)[0])[:, 1] - [0, 1, 0]).max() > 1e-6 for _ in range(20)]
    assert all(tilted)  # random axes also tilt the up axis
    with pytest.raises(ValueError, match="yaw_prob"):
        InitNoise(yaw_prob=1.5)


def test_failed_observation_is_skipped_and_counted(tmp_path: Path) -> None:
    root = tmp_path / "real_test"
    make_nocs_frame(root, "scene_1/0000", zero_depth_ids=(1,))  # mug: no depth inside its mask
    make_nocs_frame(root, "scene_1/0001")
    ds = ObjectSampleDataset(NocsFrames(root), n_obs=32, n_prior=16, prior="box")
    it = ds[0]
    assert int(it["index"]) == 1 and it["class_id"] == 1  # fell back to the next object
    assert ds.report.skipped == {"observation_failed": 1}


def test_priors_from_dict_mean_shapes_and_frames(nocs_root: Path, shared_nocs: Path) -> None:
    frames = [read_frame(nocs_root, "scene_1/0000")]
    table = {"mug": np.random.default_rng(0).uniform(-0.5, 0.5, (500, 3)), "bottle": np.zeros((3, 3))}
    ds = ObjectSampleDataset(frames, n_obs=16, n_prior=64, prior=table)
    assert ds[0]["prior"].shape == (64, 3) and torch.all(ds[1]["prior"] == 0)
    with pytest.raises(ValueError, match="no entry for category 'bottle'"):
        ObjectSampleDataset(frames, prior={"mug": table["mug"]})
    with pytest.raises(ValueError, match="mean_shape_path"):
        ObjectSampleDataset(frames)
    ms = ObjectSampleDataset(
        frames, n_obs=16, mean_shape_path=shared_nocs / "cr_normed_mean_model_points_spd.pkl"
    )
    p = ms[0]["prior"]
    assert p.shape == (1024, 3)
    # The reference's normalisation: max |p| = 0.5 on every axis (the mug handle is off-centre).
    np.testing.assert_allclose(p.abs().max(0).values.numpy(), 0.5, atol=1e-5)


def test_bop_source(tmp_path: Path) -> None:
    sd, models, _ = make_bop(tmp_path)
    info = load_models_info(models / "models_info.json")
    ds = ObjectSampleDataset(BopFrames(sd.parent, info), n_obs=32, n_prior=8, prior="box")
    assert len(ds) == 2 and ds.categories == ("obj_000001", "obj_000002")
    it = ds[0]
    assert it["frame_id"] == "000002/000000" and bool(it["symmetric"]) and it["class_id"] == 1
    assert torch.allclose(it["points"][:, 2], torch.tensor(0.6))
    ds[1]  # obj 2 is fully occluded: dropped by the reader, counted, next sample returned
    assert ds.report.skipped["observation_failed"] == 1
