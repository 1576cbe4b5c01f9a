"""``catre refine`` and ``Refiner.refine_frame`` on a tiny synthetic set."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

import catre
from _refine_helpers import identity_model
from catre.cli.main import main
from catre.data.nocs import list_frames, read_frame
from catre.data.results import ImageResult, read_results_dir, write_init_json, write_results_pkl
from catre.data.synth import SynthConfig, generate_dataset
from catre.data.types import ObjectAnnotation
from catre.eval.nocs import evaluate_nocs
from catre.geometry.rotations import perturb_rotation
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


def test_refine_cli_results(dataset: tuple[Path, Path, Path], tmp_path: Path, capsys) -> None:
    data, init_dir, _ = dataset
    out = tmp_path / "out"
    assert main(["refine", "--data", str(data), "--init", str(init_dir), "--out", str(out), *SMALL]) == 0
    text = capsys.readouterr().out
    assert "objects/s" in text
    src = {r.frame_id: r for r in read_results_dir(init_dir)}
    got = read_results_dir(out)
    assert sorted(p.name for p in out.glob("results_*.pkl")) == sorted(p.name for p in init_dir.glob("*.pkl"))
    for r in got:
        s = src[r.frame_id]
        for a, b in zip(r.gt, s.gt, strict=True):  # gt copied bit for bit
            np.testing.assert_array_equal(a.extra["RT"], b.extra["RT"])
        n = len(r.pred)
        assert r.extra["pred_RTs_iter"].shape == (5, n, 4, 4)
        assert r.extra["pred_scales_iter"].shape == (5, n, 3)
        assert r.extra["refine_ok"].shape == (n,)
        assert [p.score for p in r.pred] == [p.score for p in s.pred]
        # iteration 0 is the init, exactly
        np.testing.assert_array_equal(r.extra["pred_RTs_iter"][0], [p.extra["RT"] for p in s.pred])
    assert evaluate_nocs([_dict(p) for p in sorted(out.glob("*.pkl"))]) is not None


def _dict(path: Path) -> dict:
    from catre.data.nocs import load_pickle

    return load_pickle(path)


def test_refine_cli_identity_model_keeps_poses(dataset: tuple[Path, Path, Path], tmp_path: Path) -> None:
    data, init_dir, _ = dataset
    ckpt = save_checkpoint(tmp_path / "identity.pt", identity_model())
    out = tmp_path / "out"
    assert main(["refine", "--data", str(data), "--init", str(init_dir), "--out", str(out), "--ckpt",
                 str(ckpt), "--iters", "2", "--no-progress", "--vis", "1"]) == 0  # fmt: skip
    src = {r.frame_id: r for r in read_results_dir(init_dir)}
    for r in read_results_dir(out):
        assert r.extra["refine_ok"].all()
        assert r.extra["pred_RTs_iter"].shape[0] == 3
        for a, b in zip(r.pred, src[r.frame_id].pred, strict=True):
            np.testing.assert_allclose(a.t, b.t, atol=1e-6)
            np.testing.assert_allclose(a.size, b.size, rtol=1e-5)
    assert len(list((out / "vis").glob("*.png"))) == 1


def test_refine_cli_skips_broken_frame(dataset: tuple[Path, Path, Path], tmp_path: Path, capsys) -> None:
    data, init_dir, _ = dataset
    broken = tmp_path / "data"
    shutil.copytree(data, broken)
    bad = list_frames(broken)[0]
    (broken / f"{bad}_depth.png").write_bytes(b"not a png")
    out = tmp_path / "out"
    assert main(["refine", "--data", str(broken), "--init", str(init_dir), "--out", str(out), *SMALL]) == 0
    text = capsys.readouterr().out
    assert "skipped 1 broken frame" in text and bad in text
    assert len(list(out.glob("results_*.pkl"))) == len(list_frames(data)) - 1


def test_refine_cli_json_init(dataset: tuple[Path, Path, Path], tmp_path: Path) -> None:
    data, _, js = dataset
    out = tmp_path / "out"
    assert main(["refine", "--data", str(data), "--init", str(js), "--out", str(out), *SMALL]) == 0
    got = read_results_dir(out)
    assert sorted(r.frame_id for r in got) == list_frames(data)
    for r in got:
        assert len(r.gt) == len(r.pred) > 0  # gt from the frame's label
        assert set(r.extra["refine_mask_source"]) == {"segmentation"}


def test_run_summary_lists_20_broken_inputs_and_counts_the_rest(capsys) -> None:
    from catre.cli.common import RunSummary, print_run_summary

    broken = {f"scene_1/{i:04d}": "zero depth" for i in range(25)}
    run = RunSummary("frame", "data/test", n_obj=30, done=10, t_refine=2.0, wall=4.0, broken=broken,
                     n_without_init=3)  # fmt: skip
    print_run_summary(run, iters=4, device="cpu", precision="fp32")
    out = capsys.readouterr().out
    assert "skipped 25 broken frame(s):" in out
    assert out.count(": zero depth") == 20 and "... and 5 more" in out
    assert "3 frame(s) of data/test have no init and were not written" in out
    assert "15.0 objects/s" in out and "2.50 frames/s" in out
