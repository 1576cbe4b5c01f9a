"""A tiny rendered BOP data set (2 objects, 3 images, 160 x 120) for the BOP refine / eval tests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from catre.data.camera import Intrinsics
from catre.data.formats.bop_results import BopEstimate
from catre.data.sim.render import render_scene
from catre.geometry.rotations import perturb_rotation, rotation_about_axis

H, W = 120, 160
K = np.array([[300.0, 0, 80], [0, 300, 60], [0, 0, 1]])
DEPTH_SCALE = 0.1  # raw * 0.1 = mm
SCENE_ID = 1


def _models() -> tuple[dict[int, trimesh.Trimesh], dict]:
    box = trimesh.creation.box(extents=(40.0, 60.0, 30.0))
    box.apply_translation((5.0, -3.0, 2.0))  # the model origin is not the box centre
    cyl = trimesh.creation.cylinder(radius=15.0, height=50.0, sections=24)
    cyl.apply_translation((0.0, 0.0, 10.0))
    info = {}
    for oid, m in ((1, box), (2, cyl)):
        lo, hi = m.bounds
        info[str(oid)] = {
            "diameter": float(np.linalg.norm(hi - lo)),
            **{f"min_{a}": float(lo[i]) for i, a in enumerate("xyz")},
            **{f"size_{a}": float(hi[i] - lo[i]) for i, a in enumerate("xyz")},
        }
    info["2"]["symmetries_continuous"] = [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
    return {1: box, 2: cyl}, info


def _pose(ax: float, ay: float, t: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    R = rotation_about_axis("x", ax) @ rotation_about_axis("y", ay)
    return R, np.array(t, dtype=np.float64)


#: Per image: (obj_id, R, t mm). Image 1 has two instances of object 1.
IMAGES: dict[int, list[tuple[int, np.ndarray, np.ndarray]]] = {
    0: [(1, *_pose(0.3, 0.2, (-30, 0, 500))), (2, *_pose(0.4, 0.0, (40, 5, 550)))],
    1: [
        (1, *_pose(0.1, 0.5, (-60, -10, 520))),
        (1, *_pose(-0.2, 0.3, (55, 10, 540))),
        (2, *_pose(1.2, 0.2, (0, 30, 600))),
    ],
    2: [(2, *_pose(0.2, 0.6, (0, 0, 480)))],
}


def make_bop_dataset(root: Path) -> tuple[Path, Path]:
    """Write ``root/models`` and ``root/test/000001`` -> ``(split_dir, models_dir)``."""
    meshes, info = _models()
    models = root / "models"
    models.mkdir(parents=True)
    for oid, m in meshes.items():
        m.export(models / f"obj_{oid:06d}.ply")
    (models / "models_info.json").write_text(json.dumps(info))
    sd = root / "test" / f"{SCENE_ID:06d}"
    for sub in ("depth", "mask_visib"):
        (sd / sub).mkdir(parents=True)
    cam = Intrinsics.from_matrix(K, width=W, height=H)
    camera, gt, gt_info = {}, {}, {}
    for im, objs in IMAGES.items():
        posed = []
        for oid, R, t in objs:
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, t
            posed.append((meshes[oid], T))
        scene = render_scene(posed, cam)  # mesh units are mm, so the depth is mm
        Image.fromarray(np.round(scene.depth / DEPTH_SCALE).astype(np.uint16)).save(
            sd / "depth" / f"{im:06d}.png"
        )
        infos = []
        for g, (_, _, _) in enumerate(objs):
            visible = scene.instance == g
            alone = (render_scene([posed[g]], cam).instance == 0).sum()
            Image.fromarray(visible.astype(np.uint8) * 255).save(sd / "mask_visib" / f"{im:06d}_{g:06d}.png")
            ys, xs = np.nonzero(visible)
            bbox = (
                [int(xs.min()), int(ys.min()), int(np.ptp(xs)) + 1, int(np.ptp(ys)) + 1]
                if len(ys)
                else [-1] * 4
            )
            infos.append({"bbox_visib": bbox, "visib_fract": float(visible.sum() / max(alone, 1))})
        camera[str(im)] = {"cam_K": K.reshape(-1).tolist(), "depth_scale": DEPTH_SCALE}
        gt[str(im)] = [
            {"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": t.tolist(), "obj_id": oid}
            for oid, R, t in objs
        ]
        gt_info[str(im)] = infos
    for name, d in (("scene_camera", camera), ("scene_gt", gt), ("scene_gt_info", gt_info)):
        (sd / f"{name}.json").write_text(json.dumps(d))
    return root / "test", models


def gt_estimates(score: float = 1.0, time: float = -1.0) -> list[BopEstimate]:
    """The ground truth as BOP estimates (one row per gt instance)."""
    return [
        BopEstimate(SCENE_ID, im, oid, score, R, t, time) for im, objs in IMAGES.items() for oid, R, t in objs
    ]


def perturbed_estimates(seed: int = 1) -> list[BopEstimate]:
    """The ground truth as BOP estimates, each turned by 4 deg about a random axis and moved by
    N(0, 3 mm) per axis, scores 0.5, 0.6, ... (a BOP19 init CSV's rows)."""
    rng = np.random.default_rng(seed)
    return [
        BopEstimate(e.scene_id, e.im_id, e.obj_id, 0.5 + 0.1 * i, perturb_rotation(e.R, np.deg2rad(4), rng),
                    e.t + rng.normal(0, 3.0, 3), -1.0)
        for i, e in enumerate(gt_estimates())
    ]  # fmt: skip
