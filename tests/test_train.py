"""Training: config files, schedule, augmentations, sampler, a real kill + resume, 2-process DDP."""

from __future__ import annotations

import itertools
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from catre.geometry.rotations import random_rotation
from catre.model import load_checkpoint
from catre.train.augment import DepthAugment, augment_batch
from catre.train.config import apply_overrides, config_from_dict, load_config
from catre.train.sampler import EpochBatchSampler
from catre.train.schedule import lr_factor, train_iterations


# ----------------------------------------------------------------------------- config
def test_shipped_configs_load():
    for name in ("synth_cpu", "real275", "camera25"):
        cfg = load_config(name)
        assert cfg.optim.batch_size == 16 and cfg.optim.iters == 4
    paper = load_config("real275")
    assert paper.model.name == "catre" and paper.optim.epochs == 120 and paper.optim.lr == 1e-4
    # Stage 2 of the shipped model differs from stage 1 only where docs/experiments/training.md says it does.
    one, two = load_config("synth_cpu"), load_config("synth_cpu_rot")
    assert two.model.init and two.noise.rot_std_deg == [20, 10, 5, 2.5] and two.optim.iters == 2
    assert two.data == one.data and two.augment == one.augment and two.model.name == one.model.name


def test_overrides_and_unknown_keys(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump({"optim": {"lr": 1e-4}, "data": {"train": {"root": "x"}}}))
    cfg = load_config(str(p), ["optim.lr=3e-4", "model.overrides.n_obs=64", "log.tensorboard=false"])
    assert cfg.optim.lr == 3e-4 and cfg.model.overrides == {"n_obs": 64} and cfg.log.tensorboard is False
    with pytest.raises(ValueError, match=r"unknown config key.*'optim'.*lrr"):
        config_from_dict({"optim": {"lrr": 1}})
    with pytest.raises(ValueError, match=r"section\.key=value"):
        apply_overrides({}, ["optim.lr"])
    with pytest.raises(FileNotFoundError, match="shipped configs"):
        load_config("no_such_config")


# ----------------------------------------------------------------------------- schedule
def test_lr_schedule_shape():
    total = 10_000
    assert math.isclose(lr_factor(0, total), 0.001)
    assert math.isclose(lr_factor(500, total), 0.001 * 0.5 + 0.5)
    assert lr_factor(1000, total) == 1.0 and lr_factor(7000, total) == 1.0
    assert 0 < lr_factor(8600, total) < 1.0 and lr_factor(total, total) < 1e-12
    vals = [lr_factor(s, total) for s in range(7200, total, 100)]
    assert all(a >= b for a, b in itertools.pairwise(vals))


def test_iterations_grow_from_one_to_four():
    assert [train_iterations(e) for e in (0, 0.9, 1, 2.5, 3, 4, 50)] == [1, 1, 2, 3, 4, 4, 4]
    assert [train_iterations(e, warmup_epochs=8) for e in (0, 1, 2, 7)] == [1, 1, 1, 4]


# ----------------------------------------------------------------------------- sampler
def test_sampler_shards_are_disjoint_and_resumable():
    a = list(EpochBatchSampler(50, 4, seed=1, epoch=3, rank=0, world=2))
    b = list(EpochBatchSampler(50, 4, seed=1, epoch=3, rank=1, world=2))
    assert len(a) == len(b) == 6
    assert not {i for x in a for i in x} & {i for x in b for i in x}
    assert list(EpochBatchSampler(50, 4, seed=1, epoch=3, rank=0, world=2, start=4)) == a[4:]
    assert list(EpochBatchSampler(50, 4, seed=1, epoch=4)) != list(EpochBatchSampler(50, 4, seed=1, epoch=3))
    with pytest.raises(ValueError, match="fewer than one batch"):
        EpochBatchSampler(3, 4, seed=0, epoch=0)


# ----------------------------------------------------------------------------- augmentations
def _batch(B=6, seed=0):
    rng = np.random.default_rng(seed)
    R = torch.as_tensor(random_rotation(B, rng=rng), dtype=torch.float32)
    t = torch.as_tensor(rng.normal([0, 0, 0.7], 0.1, (B, 3)), dtype=torch.float32)
    s = torch.as_tensor(rng.uniform(0.05, 0.2, (B, 3)), dtype=torch.float32)
    local = torch.rand(B, 50, 3) - 0.5
    pts = torch.einsum("bij,bnj->bni", R, local * s[:, None]) + t[:, None]
    return {
        "points": pts, "R": R, "t": t, "size": s,
        "R_init": R @ torch.as_tensor(random_rotation(B, rng=rng), dtype=torch.float32),
        "t_init": t + 0.01, "size_init": s * 1.1,
        "symmetric": torch.tensor([True, False] * (B // 2)),
    }  # fmt: skip


def test_pose_augmentation_keeps_points_in_their_box_and_init_relative_pose():
    b = _batch()
    out = augment_batch(b, torch.Generator().manual_seed(0), stretch_prob=1.0, rt_prob=1.0)
    local = torch.einsum("bji,bnj->bni", out["R"], out["points"] - out["t"][:, None]) / out["size"][:, None]
    assert local.abs().max() <= 0.5 + 1e-5  # points stay inside the (stretched) gt box
    f = out["size"] / b["size"]
    torch.testing.assert_close(f[b["symmetric"], 0], f[b["symmetric"], 2])  # x, z share the factor
    torch.testing.assert_close(out["size_init"] / out["size"], b["size_init"] / b["size"])

    # the init keeps its pose relative to the ground truth
    def rel(d):
        return d["R"].transpose(1, 2) @ d["R_init"], torch.einsum("bji,bj->bi", d["R"], d["t_init"] - d["t"])

    for x, y in zip(rel(b), rel(out), strict=True):
        torch.testing.assert_close(x, y, atol=1e-5, rtol=0)
    again = augment_batch(b, torch.Generator().manual_seed(0), stretch_prob=1.0, rt_prob=1.0)
    assert torch.equal(again["points"], out["points"])


def test_pose_augmentation_off_is_identity():
    b = _batch()
    out = augment_batch(b, torch.Generator().manual_seed(0), stretch_prob=0.0, rt_prob=0.0)
    for k in ("points", "R", "t", "size", "R_init", "t_init", "size_init"):
        torch.testing.assert_close(out[k], b[k], atol=1e-6, rtol=0)


def test_depth_augmentation_touches_the_mask_box_only():
    depth = np.full((40, 50), 0.8, np.float32)
    depth[10:20, 10:30:3] = 0.0
    mask = np.zeros((40, 50), bool)
    mask[8:22, 9:31] = True
    aug = DepthAugment(drop_prob=1.0, noise_prob=1.0)
    out = aug(depth, mask, np.random.default_rng(0))
    outside = np.ones_like(mask)
    outside[8:22, 9:31] = False
    assert np.array_equal(out[outside], depth[outside]) and out.min() >= 0
    assert not np.array_equal(out[mask], depth[mask])
    assert 0.1 < (out[mask] == 0).mean() < 0.4  # about 20% dropped (plus some fills at zero)
    assert np.array_equal(out, aug(depth, mask, np.random.default_rng(0)))


# ----------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory) -> Path:
    from catre.data.sim.synth import SynthConfig, generate_dataset

    root = tmp_path_factory.mktemp("train_data")
    generate_dataset(
        root, 3, seed=5, config=SynthConfig(min_objects=3, max_objects=4), workers=1, progress=False
    )
    return root


def _tiny_config(tmp_path: Path, data: Path, steps: int, **log) -> Path:
    cfg = {
        "model": {"name": "catre", "overrides": {"n_obs": 32, "n_prior": 32}},
        "data": {"train": {"root": str(data)}, "workers": 0},
        "optim": {"batch_size": 4, "max_steps": steps, "warmup_iters": 2, "iters_warmup_epochs": 1},
        "log": {"checkpoint_every_steps": 2, "tensorboard": False, **log},
    }
    p = tmp_path / "tiny.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def _train(args: list[str], **kw) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "catre", "train", *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, **kw)  # fmt: skip


def _checkpoint_step(path: Path) -> int:
    try:
        return int(torch.load(path, map_location="cpu", weights_only=True)["step"])
    except (FileNotFoundError, RuntimeError, EOFError, KeyError):
        return -1


def test_killed_run_resumes_exactly(tmp_path, tiny_data):
    cfg = _tiny_config(tmp_path, tiny_data, steps=10)
    ref = _train([str(cfg), "--out", str(tmp_path / "ref")])
    assert ref.wait(timeout=300) == 0, ref.stdout.read()

    run = tmp_path / "killed"
    proc = _train([str(cfg), "--out", str(run)])
    deadline = time.time() + 300
    while _checkpoint_step(run / "last.pt") < 4 and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    killed_at = _checkpoint_step(run / "last.pt")
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert 4 <= killed_at < 10, "the run finished before it could be killed"
    assert not list(run.glob(".*.tmp"))  # no torn checkpoint left behind
    resumed = _train([str(cfg), "--out", str(run), "--resume"])
    out, _ = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, out
    assert "resumed from" in out and "finished at step 10/10" in out

    a, _ = load_checkpoint(tmp_path / "ref" / "model_final.pt")
    b, _ = load_checkpoint(run / "model_final.pt")
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(x, y), f"{k} differs after kill + resume"


def test_two_process_ddp_keeps_replicas_identical(tmp_path, tiny_data):
    cfg = _tiny_config(tmp_path, tiny_data, steps=3)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "catre", "train", str(cfg), "--out", str(tmp_path / "ddp")]  # fmt: skip
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    digests = yaml.safe_load((tmp_path / "ddp" / "replicas.json").read_text())["digests"]
    assert len(digests) == 2 and digests[0] == digests[1]
    assert (tmp_path / "ddp" / "model_final.pt").is_file()
