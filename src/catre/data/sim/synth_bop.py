"""Synthetic scenes written in the BOP layout (``catre synth --format bop``), for instance-level work.

The scenes and frames are those of :mod:`catre.data.sim.synth` (same seeds, same renders); only the
files differ. Every object of every scene is its own BOP object (procedural shapes are drawn per
scene, so no two scenes share one): ``obj_id = 10 * scene + inst_id``. Layout under ``OUT``:

- ``test/{scene:06d}/``: ``scene_camera.json`` (``cam_K``, ``depth_scale`` 1: depth PNGs are mm),
  ``scene_gt.json`` (``cam_R_m2c``, ``cam_t_m2c`` in mm, ``obj_id``), ``scene_gt_info.json``
  (``bbox_obj``, ``bbox_visib``, ``px_count_all``, ``px_count_valid``, ``px_count_visib``,
  ``visib_fract``), ``depth/{im:06d}.png``, ``rgb/{im:06d}.png``, ``mask_visib/{im:06d}_{gt:06d}.png``
  (exact visible masks) and ``mask_det/{im:06d}_{gt:06d}.png`` (detector-like masks of the
  ``mask_profile``, :mod:`catre.data.sim.masks`: what a real detector would hand the refiner);
- ``models/obj_{id:06d}.ply`` (mm) and ``models/models_info.json`` (``diameter``, box,
  ``symmetries_continuous`` about the model y axis for bottles, bowls and cans).

Ground truth lists the objects with at least ``min_visible_pixels`` visible pixels. Every frame
first writes its images, then a fragment ``test/{scene}/.parts/{im:06d}.json`` (its JSON entries,
written last, so a frame is complete once it exists); :func:`finish_bop` merges the fragments
into the scene files, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from PIL import Image

from ...geometry.symmetry import SYMMETRIC_CATEGORIES
from ..camera import Intrinsics
from ..io import atomic_write_text
from .masks import corrupt_mask
from .render import render_scene

__all__ = [
    "BOP_SPLIT",
    "bop_frame_done",
    "bop_obj_id",
    "finish_bop",
    "model_info",
    "write_bop_frame",
    "write_bop_models",
]

#: The split directory written under the output root.
BOP_SPLIT = "test"


def bop_obj_id(scene_index: int, inst_id: int) -> int:
    """The BOP ``obj_id`` of object ``inst_id`` (1..9) of scene ``scene_index``."""
    if not 1 <= inst_id <= 9:
        raise ValueError(f"inst_id must be in 1..9, got {inst_id}")
    return 10 * int(scene_index) + int(inst_id)


def model_info(mesh_mm: trimesh.Trimesh, category: str) -> dict[str, Any]:
    """One ``models_info.json`` entry of a mesh in mm (BOP keys; symmetric categories get the
    continuous symmetry about the model y axis, their revolution axis)."""
    v = np.asarray(mesh_mm.vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    hull = np.asarray(trimesh.convex.convex_hull(mesh_mm).vertices) if len(v) > 4 else v
    # the diameter (largest vertex distance) is reached on the convex hull
    d = max(float(np.linalg.norm(hull[i:i + 512, None] - hull[None], axis=-1).max())
            for i in range(0, len(hull), 512))  # fmt: skip
    info: dict[str, Any] = {"diameter": d}
    info.update({f"min_{a}": float(lo[i]) for i, a in enumerate("xyz")})
    info.update({f"size_{a}": float(hi[i] - lo[i]) for i, a in enumerate("xyz")})
    if category in SYMMETRIC_CATEGORIES:
        info["symmetries_continuous"] = [{"axis": [0, 1, 0], "offset": [0, 0, 0]}]
    return info


def write_bop_models(out: Path, scene_index: int, objects: Sequence[Any]) -> None:
    """Write the PLY meshes (mm) of one scene's objects and their ``models_info`` fragment."""
    models = out / "models"
    parts = models / ".parts"
    parts.mkdir(parents=True, exist_ok=True)
    infos = {}
    for o in objects:
        oid = bop_obj_id(scene_index, o.inst_id)
        mesh = trimesh.Trimesh(np.asarray(o.shape.mesh.vertices) * 1000.0, o.shape.mesh.faces, process=False)
        tmp = models / f".obj_{oid:06d}.ply.tmp"
        tmp.write_bytes(trimesh.exchange.ply.export_ply(mesh, encoding="binary"))
        os.replace(tmp, models / f"obj_{oid:06d}.ply")
        infos[str(oid)] = {**model_info(mesh, o.shape.category), "category": o.shape.category,
                           "model_name": o.shape.model_name}  # fmt: skip
    atomic_write_text(parts / f"{scene_index:06d}.json", json.dumps(infos) + "\n")


def _box(m: np.ndarray) -> list[int]:
    ys, xs = np.nonzero(m)
    if len(ys) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def _png(path: Path, arr: np.ndarray, mode: str | None = None) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    Image.fromarray(arr, mode).save(tmp, format="PNG", compress_level=1)
    os.replace(tmp, path)


def write_bop_frame(
    out: Path,
    scene: Any,
    frame: Any,
    frame_index: int,
    intrinsics: Intrinsics,
    rng: np.random.Generator,
    mask_profile: str = "maskrcnn",
) -> int:
    """Write one rendered frame (:class:`catre.data.sim.synth.FrameData`) of ``scene`` as BOP image
    ``frame_index``; returns the number of gt objects written."""
    d = out / BOP_SPLIT / f"{scene.index:06d}"
    for sub in ("depth", "rgb", "mask_visib", "mask_det", ".parts"):
        (d / sub).mkdir(parents=True, exist_ok=True)
    im = f"{frame_index:06d}"
    _png(d / "depth" / f"{im}.png", frame.depth_mm)
    _png(d / "rgb" / f"{im}.png", frame.color, "RGB")
    by_inst = {o.inst_id: o for o in scene.objects}
    lab = frame.label
    gts, infos = [], []
    K = intrinsics
    for g, inst in enumerate(lab["instance_ids"]):
        o = by_inst[int(inst)]
        R = np.asarray(lab["rotations"][g], np.float64)
        t = np.asarray(lab["translations"][g], np.float64)
        visib = frame.mask == inst
        det = corrupt_mask(frame.mask, int(inst), mask_profile, rng, depth=frame.depth_mm, background_id=255)
        _png(d / "mask_visib" / f"{im}_{g:06d}.png", visib.astype(np.uint8) * 255, "L")
        _png(d / "mask_det" / f"{im}_{g:06d}.png", det.astype(np.uint8) * 255, "L")
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        alone = render_scene([(o.shape.mesh, T)], K).instance == 0
        n_all, n_vis = int(alone.sum()), int(visib.sum())
        gts.append({"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": (t * 1000.0).tolist(),
                    "obj_id": bop_obj_id(scene.index, int(inst))})  # fmt: skip
        infos.append({
            "bbox_obj": _box(alone), "bbox_visib": _box(visib), "px_count_all": n_all,
            "px_count_valid": int((visib & (frame.depth_mm > 0)).sum()), "px_count_visib": n_vis,
            "visib_fract": float(n_vis / n_all) if n_all else 0.0,
        })  # fmt: skip
    cam = {"cam_K": K.K.reshape(-1).tolist(), "depth_scale": 1.0}
    part = json.dumps({"gt": gts, "gt_info": infos, "camera": cam})
    atomic_write_text(d / ".parts" / f"{im}.json", part + "\n")
    return len(gts)


def bop_frame_done(out: Path, scene_index: int, frame_index: int) -> Path:
    """The fragment whose existence marks BOP image ``frame_index`` of a scene as complete."""
    return out / BOP_SPLIT / f"{scene_index:06d}" / ".parts" / f"{frame_index:06d}.json"


def finish_bop(out: Path, n_scenes: int, frames: int) -> None:
    """Merge the per-frame and per-scene fragments into ``scene_*.json`` and ``models_info.json``."""
    for k in range(1, n_scenes + 1):
        d = out / BOP_SPLIT / f"{k:06d}"
        gt, info, cam = {}, {}, {}
        for f in range(frames):
            part = json.loads(bop_frame_done(out, k, f).read_text())
            gt[str(f)], info[str(f)], cam[str(f)] = part["gt"], part["gt_info"], part["camera"]
        atomic_write_text(d / "scene_gt.json", json.dumps(gt) + "\n")
        atomic_write_text(d / "scene_gt_info.json", json.dumps(info) + "\n")
        atomic_write_text(d / "scene_camera.json", json.dumps(cam) + "\n")
    models: dict[str, Any] = {}
    for k in range(1, n_scenes + 1):
        models.update(json.loads((out / "models" / ".parts" / f"{k:06d}.json").read_text()))
    ordered = dict(sorted(models.items(), key=lambda kv: int(kv[0])))
    atomic_write_text(out / "models" / "models_info.json", json.dumps(ordered, indent=1) + "\n")
