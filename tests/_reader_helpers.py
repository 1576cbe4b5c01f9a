"""Shared by the reader / dataset tests: a NOCS-layout frame and a tiny BOP set written to disk."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from catre.data.camera import REAL275, Intrinsics
from catre.data.formats.results import read_init_json, read_results_dir


def assert_copied_through(src: dict, got: dict) -> None:
    """A results dict written back by ``catre refine --method none``: every key of ``src`` in its
    order, array for array (dtype too); only the refinement's own keys added."""
    added = ("refine_", "pred_RTs_iter", "pred_scales_iter")
    assert list(src) == [k for k in got if not k.startswith(added)]
    for k in src:
        if isinstance(src[k], np.ndarray):
            np.testing.assert_array_equal(src[k], got[k])
            assert src[k].dtype == got[k].dtype
        else:
            assert src[k] == got[k]
    assert got["refine_info"]["method"] == "none"


def assert_json_copied_through(init_json: Path, out: Path, size_rtol: float) -> None:
    """The results ``catre refine --method none`` wrote to ``out`` from ``init_json``: every frame
    holds its init objects in order, poses to 1e-12, sizes to ``size_rtol`` (the size is read back
    as ``cbrt(det(sR))`` of float32 rotations), scores to float32, and its ground truth."""
    inits = read_init_json(init_json)
    for r in read_results_dir(out):
        objs = inits[r.frame_id]
        assert len(r.pred) == len(objs) and len(r.gt) > 0
        for p, o in zip(r.pred, objs, strict=True):
            np.testing.assert_allclose(p.R, o.R, atol=1e-12)
            np.testing.assert_allclose(p.t, o.t, atol=1e-12)
            np.testing.assert_allclose(p.size, o.size, rtol=size_rtol)
            assert p.score == pytest.approx(o.score, rel=1e-6)


def seeded_rotation(seed: int) -> np.ndarray:
    return Rotation.random(random_state=seed).as_matrix()


def default_objects() -> list[dict]:
    """Two objects with known poses: a mug (handle hidden) and a bottle."""
    return [
        dict(
            inst_id=1,
            class_id=6,
            model="mug_brown_starbucks_norm",
            R=seeded_rotation(1),
            t=np.array([-0.08, 0.02, 0.7]),
            scale=0.15,
            size=np.array([0.8, 0.55, 0.6]),
            handle=0,
        ),
        dict(
            inst_id=3,
            class_id=1,
            model="bottle_red_stanford_norm",
            R=seeded_rotation(2),
            t=np.array([0.1, -0.03, 0.8]),
            scale=0.25,
            size=np.array([0.3, 0.9, 0.3]),
            handle=1,
        ),
    ]


def _rect(o: dict, K: Intrinsics) -> tuple[int, int, int, int]:
    """Image rectangle (y1, x1, y2, x2) around the projection of the object's centre."""
    u, v = K.project(o["t"])
    half = K.fx * 0.35 * float(np.min(o["size"] * o["scale"])) / o["t"][2]
    return int(v - half), int(u - half), int(v + half) + 1, int(u + half) + 1


def make_nocs_frame(
    root: Path,
    frame_id: str = "scene_1/0000",
    objects: list[dict] | None = None,
    K: Intrinsics = REAL275,
    meta_extra: tuple[str, ...] = (),
    label_overrides: dict | None = None,
    mask_rgb: bool = False,
    empty_mask_ids: tuple[int, ...] = (),
    zero_depth_ids: tuple[int, ...] = (),
) -> list[dict]:
    """Write one REAL275-format frame (uint16 mm depth, 255-background mask, meta, SPD label)."""
    objects = default_objects() if objects is None else objects
    base = root / frame_id
    base.parent.mkdir(parents=True, exist_ok=True)
    depth = np.full((K.height, K.width), 1500, np.uint16)
    mask = np.full((K.height, K.width), 255, np.uint8)
    for o in objects:
        y1, x1, y2, x2 = _rect(o, K)
        o["bbox"] = (y1, x1, y2, x2)
        if o["inst_id"] not in zero_depth_ids:
            depth[y1:y2, x1:x2] = round(o["t"][2] * 1000)
        else:
            depth[y1:y2, x1:x2] = 0
        if o["inst_id"] not in empty_mask_ids:
            mask[y1:y2, x1:x2] = o["inst_id"]
    Image.fromarray(depth).save(f"{base}_depth.png")
    m = np.stack([mask, np.zeros_like(mask), np.full_like(mask, 7)], -1) if mask_rgb else mask
    Image.fromarray(m).save(f"{base}_mask.png")
    Image.fromarray(np.zeros((K.height, K.width, 3), np.uint8)).save(f"{base}_color.png")
    lines = [f"{o['inst_id']} {o['class_id']} {o['model']}" for o in objects] + list(meta_extra)
    Path(f"{base}_meta.txt").write_text("\n".join(lines) + "\n")
    label = {
        "class_ids": np.array([o["class_id"] for o in objects], np.int64),
        "bboxes": np.array([o["bbox"] for o in objects], np.int32).reshape(-1, 4),
        "instance_ids": [o["inst_id"] for o in objects],
        "translations": np.array([o["t"] for o in objects], np.float32).reshape(-1, 3),
        "rotations": np.array([o["R"] for o in objects], np.float32).reshape(-1, 3, 3),
        "scales": np.array([o["scale"] for o in objects], np.float32),
        "size": np.array([o["size"] for o in objects], np.float32).reshape(-1, 3),
        "model_list": [o["model"] for o in objects],
        "handle_visibility": np.array([o["handle"] for o in objects], np.int64),
    }
    label.update(label_overrides or {})
    with open(f"{base}_label.pkl", "wb") as f:
        pickle.dump(label, f)
    return objects


def make_bop(tmp_path: Path) -> tuple[Path, Path, dict]:
    import trimesh

    root = tmp_path / "lm"
    models = root / "models"
    models.mkdir(parents=True)
    box = trimesh.creation.box(extents=(40.0, 60.0, 20.0))
    box.apply_translation((5.0, -3.0, 2.0))  # model origin is not the box centre
    box.export(models / "obj_000001.ply")
    info = {
        "1": {
            "diameter": 74.83,
            "min_x": -15.0,
            "min_y": -33.0,
            "min_z": -8.0,
            "size_x": 40.0,
            "size_y": 60.0,
            "size_z": 20.0,
            "symmetries_continuous": [{"axis": [0, 0, 2], "offset": [0, 0, 10]}],
        },
        "2": {"diameter": 10.0, "min_x": -1, "min_y": -1, "min_z": -1, "size_x": 2, "size_y": 2, "size_z": 2},
    }
    (models / "models_info.json").write_text(json.dumps(info))
    sd = root / "test" / "000002"
    (sd / "depth").mkdir(parents=True)
    (sd / "mask_visib").mkdir()
    R = seeded_rotation(4)
    t_mm = np.array([20.0, -10.0, 600.0])
    K = [500.0, 0, 80, 0, 500, 60, 0, 0, 1]
    depth_scale = 0.1
    (sd / "scene_camera.json").write_text(json.dumps({"0": {"cam_K": K, "depth_scale": depth_scale}}))
    gt = [
        {"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": t_mm.tolist(), "obj_id": 1},
        {"cam_R_m2c": np.eye(3).reshape(-1).tolist(), "cam_t_m2c": [0, 0, 500], "obj_id": 2},
    ]
    (sd / "scene_gt.json").write_text(json.dumps({"0": gt}))
    gt_info = [
        {"bbox_visib": [60, 40, 30, 20], "visib_fract": 0.9},
        {"bbox_visib": [-1, -1, -1, -1], "visib_fract": 0.0},
    ]
    (sd / "scene_gt_info.json").write_text(json.dumps({"0": gt_info}))
    depth = np.zeros((120, 160), np.uint16)
    depth[40:60, 60:90] = round(600 / depth_scale)
    Image.fromarray(depth).save(sd / "depth" / "000000.png")
    m = np.zeros((120, 160), np.uint8)
    m[40:60, 60:90] = 255
    Image.fromarray(m).save(sd / "mask_visib" / "000000_000000.png")
    Image.fromarray(np.zeros_like(m)).save(sd / "mask_visib" / "000000_000001.png")  # fully occluded
    return sd, models, {"R": R, "t_mm": t_mm}
