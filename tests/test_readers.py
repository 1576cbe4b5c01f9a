"""Readers of the users' formats: NOCS frames, results pickles, init JSON, BOP scenes."""

from __future__ import annotations

import json
import pickle
import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from pycocotools import mask as mask_utils
from scipy.spatial.transform import Rotation

from _reader_helpers import default_objects, make_bop, make_nocs_frame, seeded_rotation
from catre.data.camera import CAMERA25, REAL275, Intrinsics
from catre.data.depth import backproject
from catre.data.formats.bop import (
    load_bop_mesh,
    load_bop_model,
    load_bop_prior_source,
    load_models_info,
    read_bop_frame,
    read_bop_scene,
)
from catre.data.formats.nocs import (
    default_intrinsics,
    list_frames,
    read_annotations,
    read_frame,
    read_label,
    read_mask,
)
from catre.data.formats.results import (
    ImageResult,
    decode_rle,
    encode_rle,
    read_init_json,
    read_results_dir,
    read_results_pkl,
    result_to_dict,
    write_init_json,
    write_results_pkl,
)
from catre.data.types import ObjectAnnotation, ReadReport

# ----------------------------------------------------------------------------- NOCS fixture
H, W = 480, 640


@pytest.fixture
def real_root(tmp_path: Path) -> Path:
    root = tmp_path / "Real" / "test"
    make_nocs_frame(root)
    return root


# ----------------------------------------------------------------------------- NOCS frames
def test_read_frame_returns_the_written_objects(real_root: Path) -> None:
    objs = default_objects()
    report = ReadReport()
    fr = read_frame(real_root, "scene_1/0000", report=report)
    assert report.n_skipped == 0
    assert fr.frame_id == "scene_1/0000"
    assert fr.intrinsics == REAL275
    assert fr.depth.dtype == np.uint16 and fr.depth.shape == (H, W)
    assert fr.mask is not None and fr.mask.dtype == np.uint8 and fr.background_id == 255
    assert len(fr.objects) == 2
    for o, a in zip(objs, fr.objects, strict=True):
        assert a.inst_id == o["inst_id"] and a.class_id == o["class_id"]
        np.testing.assert_allclose(a.R, o["R"], atol=1e-6)
        np.testing.assert_allclose(a.t, o["t"], atol=1e-6)
        np.testing.assert_allclose(a.size, o["size"] * o["scale"], rtol=1e-6)
        assert a.model_name == o["model"]
        assert a.handle_visible == bool(o["handle"])
        assert a.extra["nocs_scale"] == pytest.approx(o["scale"], rel=1e-6)
    assert [a.category for a in fr.objects] == ["mug", "bottle"]
    # The depth inside the object's mask is its centre depth (mm).
    m = fr.instance_mask(3)
    assert m.any() and np.all(fr.depth[m] == 800)
    assert fr.color.shape == (H, W, 3)
    assert read_annotations(real_root, "scene_1/0000")[1].inst_id == 3


def test_three_channel_mask_uses_the_opencv_channel_2(tmp_path: Path) -> None:
    root = tmp_path / "real_test"
    make_nocs_frame(root, mask_rgb=True)
    m = read_mask(root / "scene_1/0000_mask.png")
    assert m.ndim == 2 and set(np.unique(m).tolist()) == {1, 3, 255}
    assert len(read_frame(root, "scene_1/0000").objects) == 2


def test_list_frames_walk_and_split_file(tmp_path: Path) -> None:
    root = tmp_path / "real_test"
    for fid in ["scene_10/0000", "scene_2/0001", "scene_2/0000"]:
        make_nocs_frame(root, fid)
    assert list_frames(root) == ["scene_2/0000", "scene_2/0001", "scene_10/0000"]
    split = tmp_path / "test_list.txt"
    split.write_text("real_test/scene_10/0000\nscene_2/0001_color.png\n\n")
    assert list_frames(root, split) == ["scene_10/0000", "scene_2/0001"]
    split.write_text("scene_3/0000\n")
    with pytest.raises(FileNotFoundError, match=r"test_list.txt:1"):
        list_frames(root, split)


def test_intrinsics_defaults_and_overrides(tmp_path: Path) -> None:
    assert default_intrinsics(tmp_path / "data" / "Real" / "train") == REAL275
    assert default_intrinsics(tmp_path / "CAMERA" / "val") == CAMERA25
    assert default_intrinsics(tmp_path / "x" / "val") == CAMERA25
    with pytest.raises(ValueError, match="intrinsics="):
        default_intrinsics(tmp_path / "somewhere")
    synth = tmp_path / "synth"
    make_nocs_frame(synth, K=Intrinsics(500.0, 501.0, 160.0, 120.0, 320, 240))
    (synth / "intrinsics.json").write_text(
        json.dumps(dict(fx=500, fy=501, cx=160, cy=120, width=320, height=240))
    )
    fr = read_frame(synth, "scene_1/0000")
    assert fr.intrinsics == Intrinsics(500.0, 501.0, 160.0, 120.0, 320, 240)
    assert read_frame(synth, "scene_1/0000", intrinsics=fr.intrinsics).intrinsics == fr.intrinsics
    with pytest.raises(ValueError, match="intrinsics are for 640x480"):
        read_frame(synth, "scene_1/0000", intrinsics="camera25")


def test_camera_meta_with_background_lines(tmp_path: Path) -> None:
    root = tmp_path / "CAMERA" / "val"
    objs = default_objects()
    for o in objs:
        o["model"] = f"{o['inst_id']:040x}"
    make_nocs_frame(root, "00000/0000", objs, K=CAMERA25, meta_extra=("5 0 04379243 aabbcc",))
    fr = read_frame(root, "00000/0000")
    assert fr.intrinsics == CAMERA25
    assert [o.model_name for o in fr.objects] == [o["model"] for o in objs]


def test_camera_meta_four_columns(tmp_path: Path) -> None:
    root = tmp_path / "camera_val"
    make_nocs_frame(root)
    meta = root / "scene_1/0000_meta.txt"
    meta.write_text("1 6 03797390 mugmodel\n3 1 02876657 bottlemodel\n2 0 0 floor\n")
    label = pickle.loads((root / "scene_1/0000_label.pkl").read_bytes())
    del label["model_list"], label["size"]
    (root / "scene_1/0000_label.pkl").write_bytes(pickle.dumps(label))
    with pytest.raises(ValueError, match="no 'size'"):
        read_frame(root, "scene_1/0000")
    sizes = {"mugmodel": np.array([1.0, 0.5, 0.5]), "bottlemodel": np.array([0.3, 0.9, 0.3])}
    fr = read_frame(root, "scene_1/0000", model_sizes=sizes)
    assert fr.objects[0].model_name == "mugmodel"
    np.testing.assert_allclose(fr.objects[0].size, np.array([1.0, 0.5, 0.5]) * 0.15, rtol=1e-6)


# ----------------------------------------------------------------------------- NOCS malformed input
def test_missing_file_is_named(real_root: Path) -> None:
    (real_root / "scene_1/0000_depth.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"0000_depth\.png"):
        read_frame(real_root, "scene_1/0000")
    with pytest.raises(FileNotFoundError, match=r"scene_9/0000_meta\.txt"):
        read_frame(real_root, "scene_9/0000")


def test_corrupt_files_are_named(real_root: Path) -> None:
    (real_root / "scene_1/0000_label.pkl").write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match=r"0000_label\.pkl"):
        read_frame(real_root, "scene_1/0000")
    make_nocs_frame(real_root)
    (real_root / "scene_1/0000_mask.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(ValueError, match=r"0000_mask\.png"):
        read_frame(real_root, "scene_1/0000")
    make_nocs_frame(real_root)
    (real_root / "scene_1/0000_meta.txt").write_text("1 six mug\n")
    with pytest.raises(ValueError, match=r"0000_meta\.txt:1"):
        read_frame(real_root, "scene_1/0000")


def test_empty_mask_is_skipped_and_counted(tmp_path: Path) -> None:
    root = tmp_path / "real_test"
    make_nocs_frame(root, empty_mask_ids=(1,))
    report = ReadReport()
    fr = read_frame(root, "scene_1/0000", report=report)
    assert [o.inst_id for o in fr.objects] == [3]
    assert report.skipped["empty_mask"] == 1 and "instance 1" in report.messages[0]


def test_unknown_class_id_is_skipped_and_counted(tmp_path: Path) -> None:
    root = tmp_path / "real_test"
    objs = default_objects()
    objs[1]["class_id"] = 9
    make_nocs_frame(root, objects=objs)
    report = ReadReport()
    fr = read_frame(root, "scene_1/0000", report=report)
    assert [o.inst_id for o in fr.objects] == [1]
    assert report.skipped == {"unknown_class": 1}


def test_all_zero_depth_raises(real_root: Path) -> None:
    Image.fromarray(np.zeros((H, W), np.uint16)).save(real_root / "scene_1/0000_depth.png")
    with pytest.raises(ValueError, match=r"0000_depth\.png is zero everywhere"):
        read_frame(real_root, "scene_1/0000")


def test_meta_mask_label_id_mismatch(tmp_path: Path) -> None:
    root = tmp_path / "real_test"
    make_nocs_frame(root)
    (root / "scene_1/0000_meta.txt").write_text("1 6 mug\n")  # instance 3 missing from meta
    with pytest.raises(ValueError, match=r"instance 3\).*not listed in .*meta\.txt"):
        read_frame(root, "scene_1/0000")
    (root / "scene_1/0000_meta.txt").write_text("1 6 mug\n3 2 bowl\n")  # class disagrees
    with pytest.raises(ValueError, match=r"class id 1 but .*meta\.txt says 2"):
        read_frame(root, "scene_1/0000")
    # A mask id that meta does not list is reported, the listed objects are still read.
    (root / "scene_1/0000_meta.txt").write_text("1 6 mug\n3 1 bottle\n")
    m = np.asarray(Image.open(root / "scene_1/0000_mask.png")).copy()
    m[:5, :5] = 42
    Image.fromarray(m).save(root / "scene_1/0000_mask.png")
    report = ReadReport()
    assert len(read_frame(root, "scene_1/0000", report=report).objects) == 2
    assert report.skipped == {"mask_id_not_in_meta": 1}


def test_bad_rotation_and_shape_mismatch(tmp_path: Path) -> None:
    root = tmp_path / "real_test"
    objs = default_objects()
    rots = np.array([o["R"] for o in objs], np.float32)
    rots[0] *= 1.1
    make_nocs_frame(root, objects=objs, label_overrides={"rotations": rots})
    with pytest.raises(ValueError, match=r"label\.pkl \(instance 1\): rotation is not a rotation matrix"):
        read_frame(root, "scene_1/0000")
    make_nocs_frame(root, label_overrides={"scales": np.array([0.1, 0.2, 0.3], np.float32)})
    with pytest.raises(ValueError, match=r"label\.pkl: arrays do not agree"):
        read_frame(root, "scene_1/0000")


# ----------------------------------------------------------------------------- results pickles
def _spd_like_result(n_gt: int = 2, n_pred: int = 3, seed: int = 0) -> dict:
    """A dict the way SPD's evaluation writes it (float32 / int32 arrays)."""
    rng = np.random.default_rng(seed)

    def rts(n: int) -> np.ndarray:
        out = np.zeros((n, 4, 4))
        for i in range(n):
            out[i, :3, :3] = rng.uniform(0.1, 0.3) * Rotation.random(random_state=seed + i).as_matrix()
            out[i, :3, 3] = rng.uniform(-0.2, 0.2, 3) + np.array([0, 0, 0.8])
            out[i, 3, 3] = 1
        return out

    return {
        "image_path": "data/real/test/scene_3/0042",
        "gt_class_ids": np.array([6, 1][:n_gt], np.int32),
        "gt_bboxes": rng.integers(0, 400, (n_gt, 4)).astype(np.int32),
        "gt_RTs": rts(n_gt),
        "gt_scales": rng.uniform(0.3, 0.9, (n_gt, 3)).astype(np.float32),
        "gt_handle_visibility": np.array([0, 1][:n_gt], np.int64),
        "pred_class_ids": np.array([6, 1, 2][:n_pred], np.int32),
        "pred_bboxes": rng.integers(0, 400, (n_pred, 4)).astype(np.int32),
        "pred_scores": rng.uniform(0, 1, n_pred).astype(np.float32),
        "pred_RTs": rts(n_pred).astype(np.float32),
        "pred_scales": rng.uniform(0.3, 0.9, (n_pred, 3)),
        "per_iter_RTs": rng.normal(size=(4, n_pred, 4, 4)),
    }


def _assert_same_dict(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    for k in a:
        if isinstance(a[k], np.ndarray):
            assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
            assert np.array_equal(a[k], b[k]), k
        else:
            assert a[k] == b[k], k


def test_results_pkl_read_sizes_and_round_trip(tmp_path: Path) -> None:
    d = _spd_like_result()
    src = tmp_path / "results_real_test_scene_3_0042.pkl"
    src.write_bytes(pickle.dumps(d))
    r = read_results_pkl(src)
    assert r.frame_id == "scene_3/0042" and len(r.gt) == 2 and len(r.pred) == 3
    for i, o in enumerate(r.pred):
        s = np.cbrt(np.linalg.det(d["pred_RTs"][i, :3, :3].astype(np.float64)))
        np.testing.assert_allclose(o.size, d["pred_scales"][i] * s, rtol=1e-12)
        np.testing.assert_allclose(o.R @ o.R.T, np.eye(3), atol=1e-5)
        assert o.score == pytest.approx(float(d["pred_scores"][i]))
    assert [o.handle_visible for o in r.gt] == [False, True]
    assert [o.category for o in r.gt] == ["mug", "bottle"]
    # write -> read -> write gives identical arrays, dtypes, key order and bytes.
    a = tmp_path / "a" / "results_a.pkl"
    b = tmp_path / "b" / "results_a.pkl"
    write_results_pkl(a, r)
    _assert_same_dict(pickle.loads(a.read_bytes()), d)
    write_results_pkl(b, read_results_pkl(a))
    assert a.read_bytes() == b.read_bytes()


def test_results_write_modified_and_fresh(tmp_path: Path) -> None:
    r = read_results_pkl(_write(tmp_path / "results_x.pkl", _spd_like_result()))
    new_R = seeded_rotation(7)
    r.pred[0].R = new_R
    r.pred[0].size = np.array([0.1, 0.2, 0.05])
    out = pickle.loads(write_results_pkl(tmp_path / "o.pkl", r, extra={"refined": True}).read_bytes())
    assert out["refined"] is True and out["pred_RTs"].dtype == np.float32
    RT, sc = out["pred_RTs"][0].astype(np.float64), out["pred_scales"][0]
    s = np.cbrt(np.linalg.det(RT[:3, :3]))
    np.testing.assert_allclose(RT[:3, :3] / s, new_R, atol=1e-6)
    np.testing.assert_allclose(sc * s, [0.1, 0.2, 0.05], rtol=1e-6)
    with pytest.raises(ValueError, match="standard keys"):
        result_to_dict(r, extra={"pred_RTs": 0})
    # A fresh, empty result has the shapes SPD's compute_mAP expects.
    e = result_to_dict(ImageResult())
    assert e["gt_RTs"].shape == (0, 4, 4) and e["pred_RTs"].shape == (0, 4, 4)
    assert e["gt_scales"].shape == (0, 3) and e["pred_bboxes"].shape == (0, 4)
    assert e["pred_scores"].shape == (0,) and e["gt_class_ids"].dtype == np.int32
    # Empty arrays read back as no objects.
    d0 = _spd_like_result(0, 0)
    r0 = read_results_pkl(_write(tmp_path / "results_0.pkl", d0))
    assert r0.gt == [] and r0.pred == []
    _assert_same_dict(result_to_dict(r0), d0)


def _write(p: Path, obj: object) -> Path:
    p.write_bytes(pickle.dumps(obj))
    return p


def test_results_dir_and_list_pickle(tmp_path: Path) -> None:
    items = [_spd_like_result(seed=s) for s in range(3)]
    one = _write(tmp_path / "all.pkl", items)
    rs = read_results_dir(one)
    assert len(rs) == 3
    d = tmp_path / "dir"
    d.mkdir()
    for k in (10, 2):
        _write(d / f"results_real_test_scene_{k}_0000.pkl", _spd_like_result(seed=k))
    rs = read_results_dir(d)
    assert [r.source.name for r in rs if r.source] == [
        "results_real_test_scene_2_0000.pkl",
        "results_real_test_scene_10_0000.pkl",
    ]
    with pytest.raises(ValueError, match="read_results_dir"):
        read_results_pkl(one)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no results_"):
        read_results_dir(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="not found"):
        read_results_dir(tmp_path / "missing")


def test_results_invalid_entries(tmp_path: Path) -> None:
    d = _spd_like_result()
    d["pred_RTs"][1] = 0.0
    p = _write(tmp_path / "results_bad.pkl", d)
    with pytest.raises(ValueError, match=r"results_bad\.pkl: pred entry 1: .*det"):
        read_results_pkl(p)
    report = ReadReport()
    r = read_results_pkl(p, report=report)
    assert len(r.pred) == 2 and report.skipped == {"invalid_pred": 1}
    d = _spd_like_result()
    d["gt_scales"] = d["gt_scales"][:1]
    with pytest.raises(ValueError, match=r"gt_scales has shape \(1, 3\)"):
        read_results_pkl(_write(tmp_path / "results_b.pkl", d))
    d = _spd_like_result()
    d["gt_class_ids"][0] = 8
    with pytest.raises(ValueError, match="gt entry 0: class id 8"):
        read_results_pkl(_write(tmp_path / "results_c.pkl", d))


# ----------------------------------------------------------------------------- init JSON
def _init_objects() -> list[ObjectAnnotation]:
    rng = np.random.default_rng(3)
    out = []
    for i in range(3):
        m = np.zeros((48, 64), bool)
        m[5 + i : 20 + 3 * i, 7 : 30 + i] = True
        m[0, 0] = i == 1  # a mask starting with a foreground pixel
        out.append(
            ObjectAnnotation(
                inst_id=i,
                category=["mug", "bowl", "laptop"][i],
                class_id=[6, 2, 5][i],
                R=seeded_rotation(10 + i),
                t=rng.normal(size=3),
                size=rng.uniform(0.05, 0.3, 3),
                handle_visible=i != 0,
                bbox=(5 + i, 7, 20 + 3 * i, 30 + i),
                score=float(rng.uniform()),
                mask=m,
            )
        )
    return out


@pytest.mark.parametrize("rle", ["compressed", "uncompressed"])
def test_init_json_round_trip(tmp_path: Path, rle: str) -> None:
    objs = _init_objects()
    p = write_init_json(tmp_path / "init.json", {"scene_1/0000": objs, "scene_2/0003": []}, rle=rle)
    raw = json.loads(p.read_text())
    seg = raw["scene_1/0000"][0]["segmentation"]
    assert isinstance(seg["counts"], str if rle == "compressed" else list)
    assert raw["scene_1/0000"][0]["bbox_est"] == [7, 5, 30, 20]  # x1, y1, x2, y2
    back = read_init_json(p)
    assert list(back) == ["scene_1/0000", "scene_2/0003"] and back["scene_2/0003"] == []
    for a, b in zip(objs, back["scene_1/0000"], strict=True):
        assert (a.class_id, a.category, a.handle_visible, a.bbox, a.score) == (
            b.class_id,
            b.category,
            b.handle_visible,
            b.bbox,
            b.score,
        )
        assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t) and np.array_equal(a.size, b.size)
        assert b.mask is not None and b.mask.dtype == bool and np.array_equal(a.mask, b.mask)
    write_init_json(tmp_path / "again.json", back, rle=rle)
    assert (tmp_path / "again.json").read_text() == p.read_text()


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # pycocotools vs numpy 2
def test_rle_decoding_matches_pycocotools() -> None:
    m = np.zeros((7, 5), bool)
    m[0, 0] = m[2:5, 1:4] = m[6, 4] = True
    un = encode_rle(m, compressed=False)
    assert un["counts"][0] == 0 and sum(un["counts"]) == 35
    ref = mask_utils.decode(mask_utils.frPyObjects(un, 7, 5)).astype(bool)
    assert np.array_equal(ref, m) and np.array_equal(decode_rle(un), m)
    comp = encode_rle(m)
    assert np.array_equal(decode_rle(comp), m)
    with pytest.raises(ValueError, match="sum to"):
        decode_rle({"size": [7, 5], "counts": [1, 2]})


def test_init_json_validation(tmp_path: Path) -> None:
    good = {
        "obj_id": 6,
        "pose_est": np.concatenate([seeded_rotation(0), [[0.0], [0.0], [0.5]]], 1).tolist(),
        "scale_est": [0.1, 0.1, 0.1],
        "bbox_est": [1, 2, 3, 4],
        "score": 0.9,
        "mug_handle": 0,
    }
    cases = {
        "NaN": {**good, "pose_est": [[float("nan")] * 4] * 3},
        "not orthonormal": {**good, "pose_est": (np.array(good["pose_est"]) * 1.05).tolist()},
        "must be positive": {**good, "scale_est": [0.1, -0.1, 0.1]},
        "obj_id 9": {**good, "obj_id": 9},
        "3x4": {**good, "pose_est": [[1, 0, 0]]},
    }
    for msg, entry in cases.items():
        p = tmp_path / "bad.json"
        p.write_text(json.dumps({"scene_1/0000": [good, entry]}))
        with pytest.raises(ValueError, match=rf"bad\.json: 'scene_1/0000' entry 1: .*{msg}"):
            read_init_json(p)
    p.write_text(json.dumps({"scene_1/0000": [good]}))
    (o,) = read_init_json(p)["scene_1/0000"]
    assert o.mask is None and o.bbox == (2, 1, 4, 3) and not o.handle_visible and o.category == "mug"
    with pytest.raises(FileNotFoundError, match=r"nope\.json"):
        read_init_json(tmp_path / "nope.json")


# ----------------------------------------------------------------------------- BOP


def test_bop_prior_source_mesh_or_points(tmp_path: Path) -> None:
    import trimesh

    _, models, _ = make_bop(tmp_path)
    mesh = load_bop_prior_source(models / "obj_000001.ply")
    assert isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) == 12
    np.testing.assert_allclose(mesh.extents, [0.04, 0.06, 0.02], atol=1e-9)
    pts = np.random.default_rng(0).uniform(-10, 10, (30, 3))
    trimesh.PointCloud(pts).export(models / "obj_000002.ply")  # a PLY without faces
    v = load_bop_prior_source(models / "obj_000002.ply")
    assert isinstance(v, np.ndarray) and v.shape == (30, 3)
    np.testing.assert_allclose(np.sort(v, axis=0), np.sort(pts, axis=0) * 1e-3, atol=1e-7)
    np.testing.assert_allclose(load_bop_model(models / "obj_000002.ply"), v)
    with pytest.raises(ValueError, match="no triangles"):
        load_bop_mesh(models / "obj_000002.ply")
    with pytest.raises(FileNotFoundError):
        load_bop_prior_source(models / "obj_000003.ply")


def test_bop_scene_in_metres(tmp_path: Path) -> None:
    sd, models, truth = make_bop(tmp_path)
    info = load_models_info(models / "models_info.json")
    assert info[1].diameter == pytest.approx(0.07483)
    np.testing.assert_allclose(info[1].size, [0.04, 0.06, 0.02])
    np.testing.assert_allclose(info[1].center, [0.005, -0.003, 0.002])
    axis, offset = info[1].symmetries_continuous[0]
    np.testing.assert_allclose(axis, [0, 0, 1])
    np.testing.assert_allclose(offset, [0, 0, 0.01])
    assert info[1].symmetric and not info[2].symmetric
    v = load_bop_model(models / "obj_000001.ply")
    np.testing.assert_allclose(v.max(0) - v.min(0), [0.04, 0.06, 0.02], atol=1e-9)
    np.testing.assert_allclose((v.max(0) + v.min(0)) / 2, [0.005, -0.003, 0.002], atol=1e-9)

    scene = read_bop_scene(sd)
    report = ReadReport()
    fr = read_bop_frame(scene, 0, info, names={1: "ape"}, report=report)
    assert report.skipped == {"empty_mask": 1}
    assert fr.frame_id == "000002/000000" and fr.intrinsics == Intrinsics(500.0, 500.0, 80.0, 60.0, 160, 120)
    (o,) = fr.objects
    assert o.category == "ape" and o.class_id == 1 and o.bbox == (40, 60, 60, 90)
    np.testing.assert_allclose(o.R, truth["R"])
    np.testing.assert_allclose(o.extra["t_m2c"], truth["t_mm"] / 1000)
    np.testing.assert_allclose(o.t, truth["t_mm"] / 1000 + truth["R"] @ [0.005, -0.003, 0.002])
    np.testing.assert_allclose(o.size, [0.04, 0.06, 0.02])
    assert fr.mask is not None and fr.mask[50, 70] == 0 and fr.mask[0, 0] == fr.background_id
    pts = backproject(fr.depth, fr.intrinsics, fr.instance_mask(0), fr.depth_scale)
    np.testing.assert_allclose(pts[:, 2], 0.6, rtol=1e-6)
    with pytest.raises(FileNotFoundError, match=r"scene_camera\.json"):
        read_bop_scene(tmp_path)


@pytest.mark.parametrize(
    "change,match",
    [
        ({"class_ids": [1.0, 2.7]}, r"class_ids must hold whole numbers"),
        ({"instance_ids": [1.5, 2.0]}, r"instance_ids must hold whole numbers"),
        ({"class_ids": ["1", "6"]}, r"class_ids must hold whole numbers"),
        ({"handle_visibility": ["no", "yes"]}, r"handle_visibility must hold 0 / 1"),
        ({"handle_visibility": [2, 1]}, r"handle_visibility must hold 0 / 1"),
    ],
)
def test_label_ids_are_whole_numbers_and_handles_booleans(tmp_path: Path, change: dict, match: str) -> None:
    """A float class id is not truncated and a handle flag "no" is not read as True: refused,
    naming the file and the key."""
    raw = dict(instance_ids=[1, 2], class_ids=[1, 6], rotations=np.stack([np.eye(3)] * 2),
               translations=np.zeros((2, 3)), scales=[0.1, 0.2])  # fmt: skip
    path = tmp_path / "0000_label.pkl"
    path.write_bytes(pickle.dumps({**raw, **change}))
    with pytest.raises(ValueError, match=f"label file {re.escape(str(path))}: {match}"):
        read_label(path)
    path.write_bytes(pickle.dumps({**raw, "class_ids": [1.0, 6.0], "handle_visibility": [1, 0]}))
    out = read_label(path)
    assert out["class_ids"].tolist() == [1, 6] and out["handle_visibility"].tolist() == [True, False]
