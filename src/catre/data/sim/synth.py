"""Synthetic table-top scenes written in the NOCS / REAL275 layout (``catre synth``).

A scene is a table (and a floor below it) with 2-6 upright objects of random categories placed
without interpenetration (rejection sampling of their convex x-z footprints). Each frame views
the scene from a random camera looking at the objects (0.4-1.2 m, varied elevation and azimuth).
With ``SynthConfig(sequence=True)`` the frames of a scene are instead a video-like sequence: the
camera orbits the objects smoothly (steady azimuth rate, slowly varying elevation and distance,
``fps`` frames per second, constant lighting), and with ``moving_objects=True`` the objects also
slide and turn slowly on the table; frames are written as consecutive ``scene_k/XXXX``.

Layout written under ``OUT`` (DESIGN.md §8):

- ``scene_{k}/{XXXX}_color.png`` 8-bit RGB, ``_depth.png`` uint16 mm (noisy, 0 = missing),
  ``_mask.png`` uint8 instance id (255 = background), ``_coord.png`` NOCS map as NOCS stores
  it (R = x, G = y, B = 1 - z, 8 bit; NOCS readers flip z back), ``_meta.txt``
  (``inst_id class_id model_name``, every object of the scene) and the SPD-style
  ``_label.pkl`` (objects whose visible mask has at least ``min_visible_pixels`` pixels).
- ``intrinsics.json`` (the camera), ``synth_info.json`` (seed, settings, counts),
  ``obj_models.pkl`` (model name -> (1024, 3) surface points / NOCS scale, the format of
  ``real_train_spd.pkl``) and ``abs_scales.pkl`` (model name -> (3,) box sides in metres).

Ground truth: ``x_cam = R @ (size * p) + t`` with ``p`` in the unit box, ``size = scales * size``
of the label (NOCS scale times normalised extents). Frame ``f`` of scene ``k`` is drawn from
``SeedSequence(seed, spawn_key=(1, k, f))`` and the scene itself from ``(0, k)``, so any
split of the work over processes gives identical files.
"""

from __future__ import annotations

import colorsys
import ctypes
import json
import logging
import os
import pickle
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from PIL import Image
from scipy.spatial import ConvexHull
from tqdm import tqdm

from catre.checks import check_count
from catre.geometry.symmetry import CATEGORIES, category_id

from ..camera import REAL275, Intrinsics
from ..io import atomic_write_bytes, atomic_write_text, claim_output
from ..pickles import load_pickle
from .render import RenderResult, apply_depth_noise, nocs_map, render_scene, rotate_points, shade_lambertian
from .shapes import ShapeModel, make_shape
from .synth_bop import bop_frame_done, finish_bop, write_bop_frame, write_bop_models

__all__ = [
    "FrameData",
    "Scene",
    "SceneObject",
    "SynthConfig",
    "SynthReport",
    "encode_coord_png",
    "generate_dataset",
    "make_scene",
    "render_frame",
    "write_frame",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SynthConfig:
    """Settings of a synthetic data set (lengths in metres, angles in degrees where named so)."""

    intrinsics: Intrinsics = REAL275
    frames_per_scene: int = 1
    min_objects: int = 2
    max_objects: int = 6
    categories: tuple[str, ...] = CATEGORIES
    distance_range: tuple[float, float] = (0.4, 1.2)
    elevation_deg_range: tuple[float, float] = (15.0, 75.0)
    placement_radius_range: tuple[float, float] = (0.12, 0.30)
    footprint_margin: float = 0.005
    min_visible_pixels: int = 50
    #: a mug's handle counts as visible when this fraction of its unoccluded pixels is seen
    handle_visible_fraction: float = 0.1
    noise: bool = True
    #: extra models (user meshes, real point clouds) drawn instead of a procedural one of the
    #: same category with probability ``user_model_prob``
    user_models: tuple[ShapeModel, ...] = field(default=(), repr=False)
    user_model_prob: float = 0.5
    #: frames of a scene form a sequence: a smoothly moving camera (orbit with varying elevation
    #: and distance) sampled at ``fps``, instead of independent random views
    sequence: bool = False
    #: in a sequence, objects also slide and turn slowly on the table
    moving_objects: bool = False
    fps: float = 30.0
    #: files written: "nocs" (REAL275 layout) or "bop" (:mod:`catre.data.sim.synth_bop`)
    layout: str = "nocs"
    #: the detector-like masks of the BOP layout's ``mask_det`` (a :mod:`catre.data.sim.masks` profile)
    mask_profile: str = "maskrcnn"

    def __post_init__(self) -> None:
        if self.frames_per_scene < 1:
            raise ValueError(f"frames_per_scene must be >= 1, got {self.frames_per_scene}")
        if not 1 <= self.min_objects <= self.max_objects:
            raise ValueError(
                f"need 1 <= min_objects <= max_objects, got {self.min_objects}, {self.max_objects}"
            )
        bad = [c for c in self.categories if c not in CATEGORIES]
        if bad or not self.categories:
            raise ValueError(f"categories must be a non-empty subset of {CATEGORIES}, got {self.categories}")
        lo, hi = self.distance_range
        if not 0 < lo <= hi:
            raise ValueError(f"distance_range must satisfy 0 < lo <= hi, got {self.distance_range}")
        if not 0.0 <= self.user_model_prob <= 1.0:
            raise ValueError(f"user_model_prob must be in [0, 1], got {self.user_model_prob}")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be positive, got {self.fps}")
        if self.moving_objects and not self.sequence:
            raise ValueError("moving_objects needs sequence=True")
        if self.layout not in ("nocs", "bop"):
            raise ValueError(f"layout must be 'nocs' or 'bop', got {self.layout!r}")
        if self.layout == "bop" and self.max_objects > 9:
            raise ValueError(f"the BOP layout numbers objects 1..9 per scene; max_objects={self.max_objects}")


@dataclass
class SceneObject:
    """One object of a scene: ``x_world = R_world @ v + t_world`` for mesh vertices ``v``."""

    shape: ShapeModel
    R_world: np.ndarray
    t_world: np.ndarray
    inst_id: int
    part_colors: np.ndarray  # (n_parts, 3) albedo in [0, 1]
    handle_mesh: trimesh.Trimesh | None = None


@dataclass
class Scene:
    """A table-top scene (world frame: y up, table top at y = 0)."""

    index: int
    objects: list[SceneObject]
    table: trimesh.Trimesh
    floor: trimesh.Trimesh
    table_pose: np.ndarray  # (4, 4) table frame -> world
    table_color: np.ndarray  # (3,)
    table_grain: float  # grain frequency (1/m), 0 = plain


@dataclass
class FrameData:
    """One rendered frame, ready to be written (arrays as they go into the files)."""

    color: np.ndarray  # (H, W, 3) uint8
    depth_mm: np.ndarray  # (H, W) uint16
    mask: np.ndarray  # (H, W) uint8, 255 = background
    coord: np.ndarray  # (H, W, 3) uint8, NOCS file encoding
    meta: list[tuple[int, int, str]]
    label: dict[str, Any]
    depth_clean: np.ndarray  # (H, W) float32 metres, noiseless
    n_skipped_small: int


@dataclass
class SynthReport:
    """Summary of :func:`generate_dataset`."""

    out_dir: Path
    scenes: int
    frames: int
    seconds: float
    objects_labelled: int
    objects_skipped_small: int

    @property
    def frames_per_minute(self) -> float:
        return 60.0 * self.frames / max(self.seconds, 1e-9)


# ----------------------------------------------------------------------------- scene layout


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=tuple(int(k) for k in key)))


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _overlap(p: np.ndarray, q: np.ndarray) -> bool:
    """Separating-axis test for two convex polygons ``(n, 2)``, ``(m, 2)`` (vertices in order)."""
    for poly in (p, q):
        edges = np.roll(poly, -1, axis=0) - poly
        axes = np.stack([-edges[:, 1], edges[:, 0]], 1)
        pa, qa = p @ axes.T, q @ axes.T
        if np.any((pa.max(0) < qa.min(0)) | (qa.max(0) < pa.min(0))):
            return False
    return True


def _footprint(mesh: trimesh.Trimesh, margin: float) -> np.ndarray:
    """Convex x-z footprint ``(n, 2)`` of a mesh, grown by ``margin`` (metres)."""
    xz = mesh.vertices[:, [0, 2]]
    hull = xz[ConvexHull(xz).vertices]
    c = hull.mean(axis=0)
    d = hull - c
    return c + d * (1 + margin / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9))


def _object_colors(category: str, n_parts: int, rng: np.random.Generator) -> np.ndarray:
    def hsv(h: float, s: float, v: float) -> list[float]:
        return list(colorsys.hsv_to_rgb(h % 1.0, s, v))

    base = hsv(rng.random(), rng.uniform(0.15, 0.9), rng.uniform(0.35, 0.95))
    if category in ("laptop", "camera"):  # mostly black / grey / silver
        g = rng.choice([0.08, 0.15, 0.35, 0.6, 0.75])
        base = hsv(rng.random(), rng.uniform(0.0, 0.15), g)
    cols = [base]
    for i in range(1, n_parts):
        if category == "camera" and i == 1:  # lens
            cols.append(hsv(0, 0, rng.uniform(0.05, 0.2)))
        elif category == "laptop":  # screen darker
            cols.append([c * rng.uniform(0.3, 0.9) for c in base])
        elif rng.random() < 0.7:
            cols.append(base)
        else:
            cols.append(hsv(rng.random(), rng.uniform(0.2, 0.9), rng.uniform(0.3, 0.95)))
    return np.asarray(cols, dtype=float)


def make_scene(seed: int, scene_index: int, config: SynthConfig | None = None) -> Scene:
    """Lay out scene ``scene_index`` of a data set with ``seed`` (deterministic).

    Objects stand upright (object y = world y) at random yaw; placements whose convex
    footprints overlap (grown by ``footprint_margin``) are redrawn, up to 200 times per object,
    after which the object is left out.
    """
    cfg = config or SynthConfig()
    rng = _rng(seed, 0, scene_index)
    n = int(rng.integers(cfg.min_objects, cfg.max_objects + 1))
    user: dict[str, list[ShapeModel]] = {}
    for m in cfg.user_models:
        user.setdefault(m.category, []).append(m)
    radius = rng.uniform(*cfg.placement_radius_range)
    objects: list[SceneObject] = []
    placed: list[np.ndarray] = []
    used: set[str] = set()
    for _ in range(n):
        cat = str(rng.choice(cfg.categories))
        free = [m for m in user.get(cat, ()) if m.model_name not in used]  # no duplicates
        if free and rng.random() < cfg.user_model_prob:
            shape = free[int(rng.integers(len(free)))]
            used.add(shape.model_name)
        else:
            shape = make_shape(cat, rng)
        fp = _footprint(shape.mesh, cfg.footprint_margin)
        fp3 = np.stack([fp[:, 0], np.zeros(len(fp)), fp[:, 1]], 1)
        for _try in range(200):
            yaw = rng.uniform(0, 2 * np.pi)
            r, phi = radius * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
            c = np.array([r * np.cos(phi), r * np.sin(phi)])
            R = _rot_y(yaw)
            fw = (fp3 @ R.T)[:, [0, 2]] + c  # world x-z of the footprint
            if not any(_overlap(fw, q) for q in placed):
                break
        else:
            log.debug("scene %d: no room for a %s, left out", scene_index, cat)
            continue
        placed.append(fw)
        t = np.array([c[0], -shape.mesh.bounds[0, 1], c[1]])  # bottom on the table
        handle = None
        hf = shape.part_faces("handle")
        if hf.any():
            handle = shape.mesh.submesh([np.flatnonzero(hf)], append=True)
        cols = _object_colors(cat, len(shape.part_names), rng)
        objects.append(SceneObject(shape, R, t, len(objects) + 1, cols, handle))

    tx, tz = rng.uniform(1.2, 2.0), rng.uniform(0.9, 1.4)
    T_table = np.eye(4)
    T_table[:3, :3] = _rot_y(rng.uniform(0, np.pi))
    T_table[:3, 3] = [*rng.uniform(-0.1, 0.1, 1), -0.02, *rng.uniform(-0.1, 0.1, 1)]
    table = trimesh.creation.box((tx, 0.04, tz))
    table.apply_transform(T_table)
    floor = trimesh.creation.box((8.0, 0.02, 8.0), trimesh.transformations.translation_matrix([0, -0.76, 0]))
    if rng.random() < 0.5:  # wood-like
        tcol = np.array(
            colorsys.hsv_to_rgb(rng.uniform(0.05, 0.11), rng.uniform(0.3, 0.7), rng.uniform(0.35, 0.8))
        )
        grain = rng.uniform(15.0, 60.0)
    else:
        g = rng.uniform(0.4, 0.9)
        tcol = np.array(colorsys.hsv_to_rgb(rng.random(), rng.uniform(0.0, 0.2), g))
        grain = 0.0
    return Scene(scene_index, objects, table, floor, T_table, tcol, grain)


# ----------------------------------------------------------------------------- frames


def _look_at(eye: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """Camera-to-world rotation (OpenCV camera: x right, y down, z forward; world y up)."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], 1)
    c, s = np.cos(roll), np.sin(roll)
    return R @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _camera_pose(scene: Scene, cfg: SynthConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Random camera (R_wc, eye) looking at the objects, not inside any of them."""
    if scene.objects:
        centres = np.array([o.t_world + o.R_world @ o.shape.mesh.bounds.mean(0) for o in scene.objects])
        radii = np.array([np.linalg.norm(o.shape.mesh.extents) / 2 for o in scene.objects])
    else:
        centres, radii = np.zeros((1, 3)), np.zeros(1)
    for _ in range(100):
        target = centres.mean(0) + np.array([rng.normal(0, 0.04), 0.0, rng.normal(0, 0.04)])
        target[1] = rng.uniform(0.0, 0.08)
        dist = rng.uniform(*cfg.distance_range)
        el = np.deg2rad(rng.uniform(*cfg.elevation_deg_range))
        az = rng.uniform(0, 2 * np.pi)
        eye = target + dist * np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
        if np.all(np.linalg.norm(centres - eye, axis=1) > radii + 0.08):
            break
    return _look_at(eye, target, np.deg2rad(rng.normal(0.0, 4.0))), eye


def _scene_centre(scene: Scene) -> np.ndarray:
    if not scene.objects:
        return np.zeros(3)
    return np.array([o.t_world + o.R_world @ o.shape.mesh.bounds.mean(0) for o in scene.objects]).mean(0)


def _sequence_camera(
    scene: Scene, cfg: SynthConfig, frame_index: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Camera (R_wc, eye) of frame ``frame_index`` of a sequence: an orbit around the objects at
    a steady azimuth rate (8-20 deg/s), with elevation and distance oscillating slowly (periods of
    4-10 s), sampled at ``cfg.fps``. The trajectory is drawn once per scene, so consecutive frames
    differ by a small, smooth motion (about 0.5 deg and a few mm at 30 fps)."""
    g = _rng(seed, 4, scene.index)
    az0, az_rate = g.uniform(0, 2 * np.pi), np.deg2rad(g.uniform(8.0, 20.0)) * g.choice([-1.0, 1.0])
    el_lo, el_hi = cfg.elevation_deg_range
    el_amp = min(10.0, (el_hi - el_lo) / 4)
    el_mid = g.uniform(el_lo + el_amp, el_hi - el_amp)
    d_lo, d_hi = cfg.distance_range
    d_amp = min(0.08, (d_hi - d_lo) / 4)
    d_mid = g.uniform(d_lo + d_amp, min(d_hi - d_amp, max(d_lo + d_amp, 0.9)))  # keep objects large
    el_period, d_period = g.uniform(4.0, 8.0), g.uniform(5.0, 10.0)
    el_phase, d_phase = g.uniform(0, 2 * np.pi, 2)
    roll_amp = np.deg2rad(g.uniform(0.0, 3.0))
    time_s = frame_index / cfg.fps
    el = np.deg2rad(el_mid + el_amp * np.sin(2 * np.pi * time_s / el_period + el_phase))
    dist = d_mid + d_amp * np.sin(2 * np.pi * time_s / d_period + d_phase)
    az = az0 + az_rate * time_s
    target = _scene_centre(scene)
    target[1] = 0.04
    eye = target + dist * np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
    roll = roll_amp * np.sin(2 * np.pi * time_s / el_period)
    return _look_at(eye, target, roll), eye


def _moved_scene(scene: Scene, frame_index: int, seed: int, cfg: SynthConfig) -> Scene:
    """The scene at frame ``frame_index`` with objects sliding on the table (1-3 cm sinusoidal
    paths, periods 3-6 s) and turning about the vertical (up to 20 deg/s). Motions are small and
    not collision-checked: objects placed close together may touch."""
    time_s = frame_index / cfg.fps
    moved = []
    for o in scene.objects:
        g = _rng(seed, 5, scene.index, o.inst_id)
        amp, period, phase = g.uniform(0.01, 0.03), g.uniform(3.0, 6.0), g.uniform(0, 2 * np.pi)
        heading = g.uniform(0, 2 * np.pi)
        yaw_rate = np.deg2rad(g.uniform(-20.0, 20.0))
        shift = amp * (np.sin(2 * np.pi * time_s / period + phase) - np.sin(phase))  # 0 at frame 0
        t = o.t_world + shift * np.array([np.cos(heading), 0.0, np.sin(heading)])
        moved.append(replace(o, R_world=_rot_y(yaw_rate * time_s) @ o.R_world, t_world=t))
    return replace(scene, objects=moved)


def _bbox(m: np.ndarray) -> np.ndarray:
    """(y1, x1, y2, x2) of a mask, end exclusive (the Mask R-CNN / SPD convention)."""
    rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
    return np.array([rows[0], cols[0], rows[-1] + 1, cols[-1] + 1], dtype=np.int32)


def _albedo(
    scene: Scene, res: RenderResult, R_wc: np.ndarray, eye: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    n_obj = len(scene.objects)
    alb = np.zeros((*res.depth.shape, 3))
    for i, o in enumerate(scene.objects):
        m = res.instance == i
        alb[m] = o.part_colors[o.shape.face_parts[res.face[m]]]
    m = res.instance == n_obj  # table: grain along its local x, in table coordinates
    pw = rotate_points(R_wc, res.points[m]) + eye
    pt = rotate_points(scene.table_pose[:3, :3].T, pw - scene.table_pose[:3, 3])
    if scene.table_grain > 0:
        g = scene.table_grain
        shade = 1 + 0.12 * np.sin(2 * np.pi * g * (pt[:, 2] + 0.01 * np.sin(2 * np.pi * 3 * pt[:, 0])))
    else:
        shade = np.ones(len(pt))
    alb[m] = scene.table_color * (shade * (1 + 0.03 * rng.standard_normal(len(pt))))[:, None]
    alb[res.instance == n_obj + 1] = 0.45  # floor
    return np.clip(alb, 0, 1)


def encode_coord_png(coord: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """NOCS coordinates ``(H, W, 3)`` in [0, 1] -> the uint8 RGB of a NOCS ``_coord.png``.

    NOCS stores z flipped (its readers do ``z = 1 - B / 255``); pixels outside ``mask`` are 0.
    """
    c = np.clip(np.asarray(coord, dtype=np.float64), 0.0, 1.0).copy()
    c[..., 2] = 1.0 - c[..., 2]
    out = np.round(c * 255).astype(np.uint8)
    out[~mask] = 0
    return out


def render_frame(scene: Scene, frame_index: int, seed: int, config: SynthConfig | None = None) -> FrameData:
    """Render frame ``frame_index`` of ``scene`` (deterministic for ``seed``)."""
    cfg = config or SynthConfig()
    K = cfg.intrinsics
    rng = _rng(seed, 1, scene.index, frame_index)
    if cfg.sequence:
        if cfg.moving_objects:
            scene = _moved_scene(scene, frame_index, seed, cfg)
        R_wc, eye = _sequence_camera(scene, cfg, frame_index, seed)
    else:
        R_wc, eye = _camera_pose(scene, cfg, rng)
    lrng = _rng(seed, 2, scene.index) if cfg.sequence else rng  # a sequence keeps its lighting
    T_cw = np.eye(4)
    T_cw[:3, :3], T_cw[:3, 3] = R_wc.T, -R_wc.T @ eye
    poses = []
    for o in scene.objects:
        T_wo = np.eye(4)
        T_wo[:3, :3], T_wo[:3, 3] = o.R_world, o.t_world
        poses.append(T_cw @ T_wo)
    items = [(o.shape.mesh, T) for o, T in zip(scene.objects, poses, strict=True)]
    items += [(scene.table, T_cw), (scene.floor, T_cw)]
    res = render_scene(items, K)

    n_obj = len(scene.objects)
    depth = apply_depth_noise(res.depth, res.incidence, rng) if cfg.noise else res.depth.copy()
    depth_mm = np.clip(np.round(depth.astype(np.float64) * 1000.0), 0, 65535).astype(np.uint16)
    mask = np.full(res.depth.shape, 255, np.uint8)
    for i, o in enumerate(scene.objects):
        mask[res.instance == i] = o.inst_id
    obj_pix = (res.instance >= 0) & (res.instance < n_obj)
    coord = nocs_map(res, [*poses, None, None], [*(o.shape.nocs_scale for o in scene.objects), None, None])
    light = np.array([lrng.uniform(-0.4, 0.4), lrng.uniform(-0.6, -0.1), lrng.uniform(-0.2, 0.2)])
    albedo = _albedo(scene, res, R_wc, eye, rng)
    color = shade_lambertian(albedo, res, light, ambient=lrng.uniform(0.2, 0.45), rng=rng)

    keys = ("instance_ids", "class_ids", "bboxes", "scales", "rotations", "translations", "size")
    lab: dict[str, list[Any]] = {k: [] for k in (*keys, "handle_visibility", "handle_fraction", "model_list")}
    lab["visible_pixels"] = []
    skipped = 0
    for i, (o, T) in enumerate(zip(scene.objects, poses, strict=True)):
        m = res.instance == i
        n_vis = int(m.sum())
        if n_vis < cfg.min_visible_pixels:
            skipped += 1
            continue
        frac = _handle_fraction(o, T, res, i, K) if o.handle_mesh is not None else 1.0
        s = o.shape.nocs_scale
        lab["instance_ids"].append(o.inst_id)
        lab["class_ids"].append(category_id(o.shape.category))
        lab["bboxes"].append(_bbox(m))
        lab["scales"].append(s)
        lab["rotations"].append(T[:3, :3])
        lab["translations"].append(T[:3, 3])
        lab["size"].append(o.shape.size / s)
        lab["handle_visibility"].append(int(frac >= cfg.handle_visible_fraction))
        lab["handle_fraction"].append(frac)
        lab["model_list"].append(o.shape.model_name)
        lab["visible_pixels"].append(n_vis)
    n = len(lab["instance_ids"])
    label: dict[str, Any] = {
        "instance_ids": lab["instance_ids"],
        "class_ids": lab["class_ids"],
        "bboxes": np.asarray(lab["bboxes"], np.int32).reshape(n, 4),
        "scales": np.asarray(lab["scales"], np.float32).reshape(n),
        "rotations": np.asarray(lab["rotations"], np.float32).reshape(n, 3, 3),
        "translations": np.asarray(lab["translations"], np.float32).reshape(n, 3),
        "size": np.asarray(lab["size"], np.float32).reshape(n, 3),
        "handle_visibility": lab["handle_visibility"],
        "model_list": lab["model_list"],
        # extras (not in SPD's files): visible handle fraction, visible pixel count
        "handle_fraction": np.asarray(lab["handle_fraction"], np.float32).reshape(n),
        "visible_pixels": np.asarray(lab["visible_pixels"], np.int32).reshape(n),
    }
    meta = [(o.inst_id, category_id(o.shape.category), o.shape.model_name) for o in scene.objects]
    return FrameData(
        color, depth_mm, mask, encode_coord_png(coord, obj_pix), meta, label, res.depth, int(skipped)
    )


def _handle_fraction(o: SceneObject, T: np.ndarray, res: RenderResult, i: int, K: Intrinsics) -> float:
    """Visible handle pixels / handle pixels of the handle rendered alone (no occluders)."""
    assert o.handle_mesh is not None
    x = rotate_points(T[:3, :3], o.handle_mesh.vertices) + T[:3, 3]
    if np.any(x[:, 2] <= 1e-3):
        window = None
    else:
        uv = K.project(x)
        window = (
            int(np.floor(uv[:, 1].min())),
            int(np.floor(uv[:, 0].min())),
            int(np.ceil(uv[:, 1].max())) + 1,
            int(np.ceil(uv[:, 0].max())) + 1,
        )
    alone = int((render_scene([(o.handle_mesh, T)], K, window).instance == 0).sum())
    if alone == 0:
        return 0.0
    hid = o.shape.part_names.index("handle")
    m = res.instance == i
    visible = int((o.shape.face_parts[res.face[m]] == hid).sum())
    return min(1.0, visible / alone)


def write_frame(frame: FrameData, scene_dir: str | os.PathLike[str], frame_index: int) -> None:
    """Write one frame's files ``{XXXX}_color/_depth/_mask/_coord.png, _label.pkl, _meta.txt``.

    Each file is written under a temporary name and renamed, ``_meta.txt`` last: readers list
    frames by their meta file, so a frame interrupted half-way is never seen (and is redone by
    :func:`generate_dataset`).
    """
    d = Path(scene_dir)
    d.mkdir(parents=True, exist_ok=True)
    stem = d / f"{frame_index:04d}"
    level = 1  # fast zlib level: ~2x faster than the default for ~10% larger files
    done: list[tuple[Path, Path]] = []

    def tmp(suffix: str) -> Path:
        final = Path(f"{stem}{suffix}")
        t = final.with_name(f".{final.name}.tmp")
        done.append((t, final))
        return t

    try:
        Image.fromarray(frame.color, "RGB").save(tmp("_color.png"), format="PNG", compress_level=level)
        # uint16 -> 16-bit grayscale PNG (Pillow mode "I;16")
        Image.fromarray(frame.depth_mm).save(tmp("_depth.png"), format="PNG", compress_level=level)
        Image.fromarray(frame.mask, "L").save(tmp("_mask.png"), format="PNG", compress_level=level)
        Image.fromarray(frame.coord, "RGB").save(tmp("_coord.png"), format="PNG", compress_level=level)
        tmp("_label.pkl").write_bytes(pickle.dumps(frame.label, protocol=4))
        tmp("_meta.txt").write_text("".join(f"{i} {c} {name}\n" for i, c, name in frame.meta))
        for t, final in done:  # the meta file last: it is what marks the frame as present
            os.replace(t, final)
    finally:  # interrupted (Ctrl-C, a full disk): no temporary file is left behind
        for t, _ in done:
            t.unlink(missing_ok=True)


# ----------------------------------------------------------------------------- data sets

_STATE: dict[str, Any] = {}


def _die_with_parent() -> None:
    """Ask Linux to end this worker when its parent dies (a killed run leaves no orphans)."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL("libc.so.6").prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        except OSError:  # another libc: workers then end when their task queue closes
            pass


def _init_worker(out_dir: str, seed: int, config: SynthConfig) -> None:
    _die_with_parent()
    _STATE.clear()
    _STATE.update(out=Path(out_dir), seed=seed, config=config, scenes={})


def _scene(k: int) -> Scene:
    cache: dict[int, Scene] = _STATE["scenes"]
    if k not in cache:
        cache.clear()  # tasks arrive in scene order: keep one scene
        cache[k] = make_scene(_STATE["seed"], k, _STATE["config"])
    return cache[k]


def _model_points(shape: ShapeModel, seed: int, n: int = 1024) -> np.ndarray:
    pts, _ = trimesh.sample.sample_surface(shape.mesh, n, seed=seed)
    return (np.asarray(pts) / shape.nocs_scale).astype(np.float32)


def _work_bop(task: tuple[int, int]) -> dict[str, Any]:
    k, f = task
    out, seed, cfg = _STATE["out"], _STATE["seed"], _STATE["config"]
    if bop_frame_done(out, k, f).is_file():
        part = json.loads(bop_frame_done(out, k, f).read_text())
        return {"labelled": len(part["gt"]), "skipped": 0, "resumed": 1, "models": {}}
    scene = _scene(k)
    if f == 0:  # the meshes before the frame: a complete frame 0 means complete models
        write_bop_models(out, k, scene.objects)
    frame = render_frame(scene, f, seed, cfg)
    rng = _rng(seed, 3, k, f)
    n = write_bop_frame(out, scene, frame, f, cfg.intrinsics, rng, cfg.mask_profile)
    return {"labelled": n, "skipped": frame.n_skipped_small, "resumed": 0, "models": {}}


def _work(task: tuple[int, int]) -> dict[str, Any]:
    if _STATE["config"].layout == "bop":
        return _work_bop(task)
    k, f = task
    scene = _scene(k)
    done = _STATE["out"] / f"scene_{k}" / f"{f:04d}_meta.txt"
    if done.is_file():  # written by an earlier, interrupted run: the same seed gives the same frame
        labelled = len(load_pickle(done.with_name(f"{f:04d}_label.pkl"))["instance_ids"])
        frame_counts = {"labelled": labelled, "skipped": 0, "resumed": 1}
    else:
        frame = render_frame(scene, f, _STATE["seed"], _STATE["config"])
        write_frame(frame, _STATE["out"] / f"scene_{k}", f)
        frame_counts = {
            "labelled": len(frame.label["instance_ids"]),
            "skipped": frame.n_skipped_small,
            "resumed": 0,
        }
    models = {}
    if f == 0:
        for o in scene.objects:
            models[o.shape.model_name] = (_model_points(o.shape, k), o.shape.size.astype(np.float64))
    return {**frame_counts, "models": models}


def generate_dataset(
    out_dir: str | os.PathLike[str],
    n_scenes: int,
    seed: int = 0,
    config: SynthConfig | None = None,
    workers: int = 1,
    progress: bool = True,
) -> SynthReport:
    """Generate ``n_scenes`` scenes x ``config.frames_per_scene`` frames under ``out_dir``.

    Args:
        out_dir: output root (created); scenes go to ``scene_1 ... scene_{n_scenes}``.
        n_scenes: number of scenes (>= 1).
        seed: data-set seed; the same seed gives byte-identical files for any ``workers``.
        config: generation settings.
        workers: processes (1 = in this process).
        progress: show a tqdm progress bar.

    Resumable: frames already complete in ``out_dir`` (their ``_meta.txt`` exists, written last)
    are kept and the rest rendered, with the same files as an uninterrupted run;
    ``synth_info.json`` is written last and marks the data set as complete. A second run into
    ``out_dir`` at the same time is refused (:func:`catre.data.io.claim_output`).
    """
    cfg = config or SynthConfig()
    if n_scenes < 1:
        raise ValueError(f"n_scenes must be >= 1, got {n_scenes}")
    check_count(seed, "seed", 0)  # before anything is written
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out_dir {out} is a file; a directory is needed")
    with claim_output(out, what="out_dir"):  # two runs into one folder at once: the second refused
        return _generate_into(out, n_scenes, seed, cfg, workers, progress)


def _generate_into(
    out: Path, n_scenes: int, seed: int, cfg: SynthConfig, workers: int, progress: bool
) -> SynthReport:
    """:func:`generate_dataset` once its arguments are checked and ``out`` is claimed."""
    K = cfg.intrinsics
    cam = {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy, "width": K.width, "height": K.height}
    # What the frames depend on: a resumed run must be the same data set, never a mixture.
    job = {f.name: getattr(cfg, f.name) for f in fields(cfg) if f.name not in ("user_models", "intrinsics")}
    if cfg.layout == "nocs":  # NOCS runs of earlier versions, which had no layout, still resume
        job.pop("layout")
        job.pop("mask_profile")
    job.update(seed=seed, intrinsics=cam, user_models=[m.model_name for m in cfg.user_models])
    job.update(scenes=n_scenes)
    job_text = json.dumps(job, indent=2, sort_keys=True, default=list) + "\n"
    job_file = out / "synth_job.json"
    if job_file.is_file() and job_file.read_text() != job_text:
        raise ValueError(
            f"{out} holds frames of another synthetic data set (other seed, scene count or settings); "
            "use another out_dir"
        )
    complete = job_file.is_file() and (out / "synth_info.json").is_file()
    if not job_file.is_file() and (any(out.glob("scene_*/*_meta.txt")) or (out / "models").exists()):
        raise ValueError(f"{out} already holds frames that catre synth cannot resume; use another out_dir")
    (out / "synth_info.json").unlink(missing_ok=True)  # written again, last, when complete
    atomic_write_text(job_file, job_text)
    atomic_write_text(out / "intrinsics.json", json.dumps(cam, indent=2) + "\n")
    tasks = [(k, f) for k in range(1, n_scenes + 1) for f in range(cfg.frames_per_scene)]
    t0 = time.perf_counter()
    results: list[dict[str, Any]] = []
    bar = tqdm(total=len(tasks), unit="frame", disable=not progress, desc="catre synth")
    if workers == 1:
        _init_worker(str(out), seed, cfg)
        for task in tasks:
            results.append(_work(task))
            bar.update()
    else:
        with ProcessPoolExecutor(workers, initializer=_init_worker, initargs=(str(out), seed, cfg)) as ex:
            for fut in as_completed([ex.submit(_work, t) for t in tasks]):
                results.append(fut.result())
                bar.update()
    bar.close()
    seconds = time.perf_counter() - t0
    models: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for r in results:
        models.update(r["models"])
    names = sorted(models)
    if cfg.layout == "bop":
        finish_bop(out, n_scenes, cfg.frames_per_scene)

    def fresh(a: np.ndarray, dtype: type) -> np.ndarray:
        # arrays that crossed a process boundary carry their own dtype objects, which pickle
        # memoises differently: rebuild them so the files are byte-identical for any `workers`
        return (
            np.frombuffer(np.ascontiguousarray(a, dtype=dtype).tobytes(), dtype=dtype).reshape(a.shape).copy()
        )

    if cfg.layout == "nocs":
        pts = {n: fresh(models[n][0], np.float32) for n in names}
        ext = {n: fresh(models[n][1], np.float64) for n in names}
        atomic_write_bytes(out / "obj_models.pkl", pickle.dumps(pts, protocol=4))
        atomic_write_bytes(out / "abs_scales.pkl", pickle.dumps(ext, protocol=4))
    labelled = sum(r["labelled"] for r in results)
    skipped = sum(r["skipped"] for r in results)
    if skipped:
        log.info(
            "left %d objects with fewer than %d visible pixels out of the labels",
            skipped,
            cfg.min_visible_pixels,
        )
    info = {f.name: getattr(cfg, f.name) for f in fields(cfg) if f.name not in ("user_models", "intrinsics")}
    info.update(
        seed=seed,
        scenes=n_scenes,
        frames=len(tasks),
        objects_labelled=labelled,
        objects_skipped_small=skipped,
        user_models=[m.model_name for m in cfg.user_models],
        intrinsics=cam,
    )
    resumed = sum(r["resumed"] for r in results)
    if complete:
        log.info("%s was already complete: kept its %d frames", out, resumed)
    elif resumed:
        log.info("kept %d frames of an earlier run that stopped before it finished", resumed)
    atomic_write_text(out / "synth_info.json", json.dumps(info, indent=2, default=list) + "\n")
    return SynthReport(out, n_scenes, len(tasks), seconds, labelled, skipped)
