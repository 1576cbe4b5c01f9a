"""``catre refine --format bop`` on a tiny rendered BOP set, and its pieces."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from _bop_helpers import IMAGES, SCENE_ID, make_bop_dataset, perturbed_estimates
from _refine_helpers import identity_model
from catre.cli.main import main
from catre.data.formats.bop import (
    bop_instance_prior,
    box_to_model_translation,
    load_bop_mesh,
    load_models_info,
    model_to_box_translation,
    read_bop_frame,
    read_bop_scene,
)
from catre.data.formats.bop_results import BopEstimate, read_bop_results, write_bop_results
from catre.data.inits.sources import InitObject, assign_gt
from catre.geometry.rotations import random_rotation
from catre.model.checkpoint import save_checkpoint
from catre.pipeline import parse_categories

SMALL = ["--random-weights", "--config", "catre_256", "--no-progress"]


@pytest.fixture(scope="module")
def bop(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """(split, models, init CSV): the gt perturbed, plus an init of an object the image lacks."""
    root = tmp_path_factory.mktemp("bop")
    split, models = make_bop_dataset(root)
    ests = perturbed_estimates()
    ests.append(BopEstimate(SCENE_ID, 2, 1, 0.3, np.eye(3), [0.0, 0.0, 500.0]))  # image 2 has no obj 1
    return split, models, write_bop_results(root / "init.csv", ests)


def _args(bop: tuple[Path, Path, Path], out: Path, *extra: str) -> list[str]:
    split, models, init = bop
    return ["refine", "--format", "bop", "--data", str(split), "--models", str(models), "--init", str(init),
            "--out", str(out), *extra]  # fmt: skip


def test_translation_conversion_round_trip() -> None:
    rng = np.random.default_rng(0)
    R = random_rotation(5, rng=rng)
    t_m2c, center = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    t = model_to_box_translation(R, t_m2c, center)
    np.testing.assert_allclose(t, t_m2c + np.einsum("bij,bj->bi", R, center))
    np.testing.assert_allclose(box_to_model_translation(R, t, center), t_m2c, atol=1e-12)
    # one pose, one (3,) centre shared by a batch
    np.testing.assert_allclose(model_to_box_translation(np.eye(3), [1, 2, 3], [1, 0, 0]), [2, 2, 3])
    np.testing.assert_allclose(box_to_model_translation(R, t, center[0])[0], t_m2c[0], atol=1e-12)


def test_frame_objects_sit_at_the_converted_box_centre(bop: tuple[Path, Path, Path]) -> None:
    split, models, _ = bop
    infos = load_models_info(models / "models_info.json")
    frame = read_bop_frame(read_bop_scene(split / "000001"), 1, infos)
    for o, (oid, R, t) in zip(frame.objects, IMAGES[1], strict=True):
        np.testing.assert_allclose(o.t, model_to_box_translation(R, t / 1000, infos[oid].center))
    # two instances of obj 1: each init takes the mask of the nearest one
    t_a, t_b = frame.objects[0].t, frame.objects[1].t
    inits = [InitObject(f"obj_{o:06d}", o, np.eye(3), t, np.ones(3)) for o, t in
             zip([1, 1, 2, 3], [t_b + 0.01, t_a, t_a, t_a], strict=True)]  # fmt: skip
    ids, how, _ = assign_gt(inits, frame.objects)
    assert ids == [1, 0, 2, None] and how == ["nearest", "nearest", "nearest", None]


def test_instance_prior_in_unit_box(bop: tuple[Path, Path, Path]) -> None:
    _, models, _ = bop
    infos = load_models_info(models / "models_info.json")
    mesh = load_bop_mesh(models / "obj_000001.ply")
    p = bop_instance_prior(mesh, infos[1], 256, seed=0)
    assert p.shape == (256, 3) and p.dtype == np.float32
    assert np.all(np.abs(p) <= 0.5 + 1e-6) and np.all(p.max(0) - p.min(0) > 0.9)  # fills the box
    np.testing.assert_array_equal(p, bop_instance_prior(mesh, infos[1], 256, seed=0))  # seeded
    few = bop_instance_prior(np.asarray(mesh.vertices), infos[1], 64)  # 8 vertices: repeated
    assert few.shape == (64, 3) and len(np.unique(few, axis=0)) == 8


def test_refine_bop_cli_writes_results(bop: tuple[Path, Path, Path], tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    assert main(_args(bop, out, *SMALL)) == 0
    assert "objects/s" in capsys.readouterr().out
    init = read_bop_results(bop[2])
    got = read_bop_results(out / "results.csv")
    key = [(e.scene_id, e.im_id, e.obj_id, e.score) for e in init]
    assert [(e.scene_id, e.im_id, e.obj_id, e.score) for e in got] == key  # same rows, same order
    for im in IMAGES:
        times = {e.time for e in got if e.im_id == im}
        assert len(times) == 1 and times.pop() > 0  # this image's refinement seconds
    info = json.loads((out / "refine_info.json").read_text())
    assert info["prior"] == "instance" and info["counts"]["init_rows"] == len(init)
    last = info["objects"][-1]
    assert not last["ok"] and "no visible gt instance of class id 1" in last["error"]
    np.testing.assert_array_equal(got[-1].R, init[-1].R)  # not refined: the init, exactly
    np.testing.assert_array_equal(got[-1].t, init[-1].t)
    assert info["counts"]["not_refined_reasons"]["no_mask"] == 1
    assert [o["gt_index"] for o in info["objects"][2:5]] == [0, 1, 2]  # image 1: both obj-1 instances


def test_refine_bop_identity_model_keeps_the_init(bop: tuple[Path, Path, Path], tmp_path: Path) -> None:
    # a network that changes nothing: model origin -> box centre -> model origin is the identity
    ckpt = save_checkpoint(tmp_path / "identity.pt", identity_model())
    out = tmp_path / "out"
    extra = ["--ckpt", str(ckpt), "--iters", "1", "--no-progress", "--prior", "category", "--vis", "1"]
    assert main(_args(bop, out, *extra, "--category", "1=camera", "2=can")) == 0
    info = json.loads((out / "refine_info.json").read_text())
    assert sum(o["ok"] for o in info["objects"]) == len(info["objects"]) - 1
    assert info["categories"] == {"1": "camera", "2": "can"}
    for a, b in zip(read_bop_results(out / "results.csv"), read_bop_results(bop[2]), strict=True):
        np.testing.assert_allclose(a.R, b.R, atol=1e-6)
        np.testing.assert_allclose(a.t, b.t, atol=1e-3)  # mm, float32 refinement


def test_refine_bop_skips_images_that_are_not_in_the_split(
    bop: tuple[Path, Path, Path], tmp_path: Path, capsys
) -> None:
    init = read_bop_results(bop[2])[:2]
    init.append(BopEstimate(SCENE_ID, 99, 1, 0.5, np.eye(3), [0.0, 0.0, 500.0]))
    p = write_bop_results(tmp_path / "init.csv", init)
    out = tmp_path / "out"
    assert main(_args((bop[0], bop[1], p), out, *SMALL)) == 0
    assert "skipped 1 broken image(s)" in capsys.readouterr().out
    assert len(read_bop_results(out / "results.csv")) == 2
    info = json.loads((out / "refine_info.json").read_text())
    assert "000001/000099" in info["broken_images"]


def test_refine_bop_bad_inputs(bop: tuple[Path, Path, Path], tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    assert main(_args(bop, out, *SMALL, "--category", "7=mug")) == 1
    assert "obj_id 7 is not in models_info" in capsys.readouterr().err
    assert main(_args(bop, out, *SMALL, "--category", "1=banana")) == 1
    assert "unknown category 'banana'" in capsys.readouterr().err
    assert main(_args(bop, out, *SMALL, "--prior", "category", "--category", "1=mug")) == 1
    assert "missing obj_id(s) [2]" in capsys.readouterr().err
    assert main(_args((bop[0], tmp_path, bop[2]), out, *SMALL)) == 1
    assert "models_info.json not found" in capsys.readouterr().err
    nocs = ["refine", "--data", str(bop[0]), "--init", str(bop[2]), "--out", str(out), "--models", "m"]
    assert main([*nocs, *SMALL]) == 1
    assert "--models: only used with --format bop" in capsys.readouterr().err
    with pytest.raises(ValueError, match="expected OBJ_ID=NAME"):
        parse_categories(["mug"], [1])


def test_refine_bop_never_writes_into_its_inputs(
    bop: tuple[Path, Path, Path], tmp_path: Path, capsys
) -> None:
    """--out inside --data or --models, or holding --init, is refused before anything is read."""
    split, models, init = bop
    before = {p: p.read_bytes() for p in (init, models / "models_info.json")}
    for out, flag, how in ((split / "o", "--data", "lies inside"), (models, "--models", "is"),
                           (init.parent, "--init", "contains")):  # fmt: skip
        assert main(_args(bop, out, "--method", "none", "--overwrite", "--no-progress")) == 1
        err = capsys.readouterr().err
        assert f"--out {out} {how} the input {flag} " in err and "Traceback" not in err
    assert not (split / "o").exists() and not (models / "results.csv").exists()
    assert {p: p.read_bytes() for p in before} == before
