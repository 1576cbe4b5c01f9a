"""Procedural object models for the six NOCS categories, and loaders for user models.

Object frame (the NOCS convention, checked on the REAL275 training instances in
``real_train_spd.pkl``; metres):

- **y is up** for every category; an object stands on the plane ``y = min_y`` of its mesh.
- **bottle, bowl, can, mug**: y is the revolution axis of the body.
- **mug**: the handle points along **+x**. The origin is on the *body axis*, not at the centre
  of the tight box: NOCS mug boxes are symmetric about the origin (``±max|p|`` per axis), so
  their x side is twice the handle reach. This is why the REAL275 mugs' absolute x extent
  (0.16 m on average) exceeds their diameter (0.10 m), and why their NOCS-normalised clouds have
  x in ``[-0.25, 0.39]``. Keeping the origin on the body axis is also what makes the y-axis
  symmetry of a mug with a hidden handle a rotation about its body.
- **camera**: the lens points along **+x**, the body's width runs along z (in
  ``camera_dslr_len`` the narrow lens barrel fills ``x > 0.04`` while the body spans z).
- **laptop**: opened; keyboard base in the x-z plane at the bottom with its front edge at +x;
  the hinge runs along z at the back (-x) and the screen rises from it leaning back towards -x.
- Every other category is centred on its tight bounding box.

``ShapeModel.size`` is the NOCS box: ``2 * max|v|`` per axis over the mesh vertices (equal to
the tight extents except for mugs), and the NOCS scale is its diagonal. So
``x_cam = R @ (size * p) + t`` with ``p`` in ``[-0.5, 0.5]^3`` covers the whole object.

Sizes are drawn around the REAL275 training-instance statistics (:data:`REAL275_SIZE_STATS`,
derived once from ``abs_scale_real_train.pkl``; embedded so that generated data does not depend
on whether that file is present). Only three instances per category exist, so the standard
deviation is floored at 8% of the mean to give real intra-class variation.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from catre.geometry.symmetry import CATEGORIES

from ..pickles import load_pickle

__all__ = [
    "REAL275_SIZE_STATS",
    "PointModel",
    "ShapeModel",
    "category_from_name",
    "load_point_models",
    "load_user_model",
    "make_shape",
    "point_model_to_shape",
    "size_statistics",
]

log = logging.getLogger(__name__)

#: Per-category (mean, std) of the absolute NOCS box sides (x, y, z) in metres of the 18 REAL275
#: training instances (``abs_scale_real_train.pkl``; 3 instances per category, population std).
REAL275_SIZE_STATS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "bottle": ((0.0818, 0.2394, 0.0822), (0.0052, 0.0134, 0.0058)),
    "bowl": ((0.1669, 0.0818, 0.1670), (0.0028, 0.0062, 0.0038)),
    "camera": ((0.0887, 0.1071, 0.1343), (0.0381, 0.0278, 0.0295)),
    "can": ((0.0688, 0.1215, 0.0727), (0.0008, 0.0212, 0.0004)),
    "laptop": ((0.3540, 0.1757, 0.3292), (0.0252, 0.0179, 0.0093)),
    "mug": ((0.1605, 0.0915, 0.1004), (0.0151, 0.0080, 0.0127)),
}

_STD_FLOOR = 0.08  # relative; 3 instances per class under-estimate the spread
_SECTIONS = 64  # revolution sections: chord error 0.12% of the radius
# trimesh.creation.revolve turns about z; NOCS wants y up: rotate -90° about x (z -> y, y -> -z).
_Z_TO_Y = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, -1.0, 0, 0], [0, 0, 0, 1.0]])


@dataclass
class ShapeModel:
    """An object model in the NOCS object frame (see the module docstring).

    Attributes:
        mesh: triangle mesh, vertices in metres.
        category: one of :data:`catre.geometry.symmetry.CATEGORIES`.
        size: (3,) NOCS box sides in metres, ``2 * max|v|`` per axis.
        params: the drawn generation parameters (metres / radians / flags).
        model_name: unique, deterministic name (written to ``_meta.txt``).
        face_parts: (F,) int index into ``part_names`` per mesh face.
        part_names: names of the parts, e.g. ``("body", "handle")``.
    """

    mesh: trimesh.Trimesh
    category: str
    size: np.ndarray
    params: dict[str, Any]
    model_name: str
    face_parts: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int8))
    part_names: tuple[str, ...] = ("body",)

    @property
    def nocs_scale(self) -> float:
        """NOCS normalisation factor: the diagonal of the NOCS box (metres)."""
        return float(np.linalg.norm(self.size))

    def part_faces(self, part: str) -> np.ndarray:
        """(F,) bool mask of the faces of ``part`` (all False when the model has no such part)."""
        if part not in self.part_names:
            return np.zeros(len(self.mesh.faces), dtype=bool)
        return self.face_parts == self.part_names.index(part)


@dataclass
class PointModel:
    """A NOCS-normalised point-cloud model (e.g. one entry of ``real_train_spd.pkl``).

    Attributes:
        name: the model name (key in the file).
        category: inferred from the name prefix.
        points: (N, 3) float32 object-frame points, normalised by the NOCS scale (box diagonal 1).
        abs_size: (3,) absolute NOCS box sides in metres when known (``abs_scale`` file), else None.
    """

    name: str
    category: str
    points: np.ndarray
    abs_size: np.ndarray | None = None


# ----------------------------------------------------------------------------- size statistics


def size_statistics(path: str | os.PathLike[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per-category (mean (3,), std (3,)) of absolute box sides from an ``abs_scale`` pickle.

    The file maps model names (category prefix, e.g. ``mug2_scene3_norm``) to (3,) sides in metres.
    This is how :data:`REAL275_SIZE_STATS` was derived.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"abs-scale file not found: {p}")
    data = load_pickle(p)
    if not isinstance(data, Mapping):
        raise ValueError(f"{p}: expected a dict name -> (3,) size, got {type(data).__name__}")
    groups: dict[str, list[np.ndarray]] = {}
    for name, s in data.items():
        groups.setdefault(category_from_name(str(name)), []).append(np.asarray(s, dtype=float).reshape(3))
    return {c: (np.mean(v, axis=0), np.std(v, axis=0)) for c, v in groups.items()}


def category_from_name(name: str) -> str:
    """Category of a model from its name prefix (``"mug2_scene3_norm"`` -> ``"mug"``)."""
    head = re.split(r"[_\-\s/]", Path(name).name.lower(), maxsplit=1)[0].rstrip("0123456789")
    if head not in CATEGORIES:
        raise ValueError(f"model name {name!r}: cannot infer a category from its prefix {head!r}")
    return head


def _draw_sizes(category: str, rng: np.random.Generator) -> np.ndarray:
    """(3,) box sides drawn around the REAL275 statistics (clipped at 2 sigma)."""
    mean, std = (np.asarray(a) for a in REAL275_SIZE_STATS[category])
    sigma = np.maximum(std, _STD_FLOOR * mean)
    return mean + sigma * np.clip(rng.standard_normal(3), -2.0, 2.0)


# ----------------------------------------------------------------------------- mesh helpers


def _revolve(profile: np.ndarray) -> trimesh.Trimesh:
    """Solid of revolution about y from a (n, 2) (radius, height) outline running axis -> axis."""
    mesh = trimesh.creation.revolve(np.asarray(profile, dtype=float), sections=_SECTIONS)
    if mesh.volume < 0:  # outline given clockwise: flip so normals face outwards
        mesh.invert()
    mesh.apply_transform(_Z_TO_Y)
    return mesh


def _tube(path: np.ndarray, a: float, b: float, n_ring: int = 14) -> trimesh.Trimesh:
    """Closed tube with an elliptic cross-section swept along a path in the x-y plane.

    Args:
        path: (n, 3) points with z = 0, no repeated consecutive points.
        a: semi-axis in the path plane; b: semi-axis along z (metres).
    """
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0], np.zeros(len(path))], axis=1)
    phi = 2 * np.pi * np.arange(n_ring) / n_ring
    ring = (
        path[:, None, :]
        + a * np.cos(phi)[None, :, None] * normal[:, None, :]
        + b * np.sin(phi)[None, :, None] * np.array([0.0, 0.0, 1.0])
    )
    n = len(path)
    verts = np.concatenate([ring.reshape(-1, 3), path[[0, -1]]])
    i, k = np.meshgrid(np.arange(n - 1), np.arange(n_ring), indexing="ij")
    a0, a1 = i * n_ring + k, i * n_ring + (k + 1) % n_ring
    b0, b1 = a0 + n_ring, a1 + n_ring
    side = np.concatenate([np.stack([a0, a1, b1], -1), np.stack([a0, b1, b0], -1)]).reshape(-1, 3)
    kk = np.arange(n_ring)
    c0, c1 = n * n_ring, n * n_ring + 1
    cap0 = np.stack([np.full(n_ring, c0), (kk + 1) % n_ring, kk], -1)
    cap1 = np.stack([np.full(n_ring, c1), (n - 1) * n_ring + kk, (n - 1) * n_ring + (kk + 1) % n_ring], -1)
    mesh = trimesh.Trimesh(verts, np.concatenate([side, cap0, cap1]), process=True)
    mesh.fix_normals()
    return mesh


def _box(extents: tuple[float, float, float], center: tuple[float, float, float]) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(center))


def _cylinder_x(radius: float, x0: float, x1: float, y: float, z: float) -> trimesh.Trimesh:
    """Cylinder along x from ``x0`` to ``x1`` with its axis through (y, z)."""
    T = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0])  # z -> x
    T[:3, 3] = [(x0 + x1) / 2, y, z]
    return trimesh.creation.cylinder(radius=radius, height=x1 - x0, sections=48, transform=T)


def _assemble(
    parts: list[tuple[trimesh.Trimesh, int]],
    category: str,
    params: dict[str, Any],
    part_names: tuple[str, ...],
    rng: np.random.Generator,
    center: str = "box",
) -> ShapeModel:
    """Concatenate part meshes (they may overlap: no booleans), set the origin, measure the box.

    ``center="box"`` centres the tight box; ``"axis"`` keeps x = z = 0 (the body axis) and
    centres y only (mugs).
    """
    verts, faces, fparts, off = [], [], [], 0
    for m, pid in parts:
        verts.append(m.vertices)
        faces.append(m.faces + off)
        fparts.append(np.full(len(m.faces), pid, dtype=np.int8))
        off += len(m.vertices)
    mesh = trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)
    lo, hi = mesh.bounds
    shift = -(lo + hi) / 2
    if center == "axis":
        shift[[0, 2]] = 0.0
    mesh.apply_translation(shift)
    size = np.asarray(2 * np.abs(mesh.vertices).max(axis=0), dtype=np.float64)
    name = f"synth_{category}_{int(rng.integers(2**32)):08x}"
    return ShapeModel(mesh, category, size, params, name, np.concatenate(fparts), part_names)


# ----------------------------------------------------------------------------- categories


def _bottle(rng: np.random.Generator) -> ShapeModel:
    sx, sy, sz = _draw_sizes("bottle", rng)
    R, H = (sx + sz) / 4, sy
    f_body = rng.uniform(0.40, 0.65)
    f_sh = rng.uniform(0.10, 0.25)
    f_cap = rng.uniform(0.04, 0.09)
    r_neck = R * rng.uniform(0.25, 0.50)
    r_cap = r_neck * rng.uniform(1.0, 1.25)
    e_sh = rng.uniform(1.0, 3.5)  # shoulder shape: 1 conical, 2 round, >2 square
    waist = rng.uniform(0.0, 0.08) if rng.random() < 0.4 else 0.0
    c = R * rng.uniform(0.05, 0.15)  # bottom bevel
    y_body = f_body * H
    y_neck = min(y_body + f_sh * H, H * (1 - f_cap) - 0.05 * H)
    y_cap = H * (1 - f_cap)
    yb = np.linspace(c, y_body, 12)
    rb = R * (1 - waist * np.sin(np.pi * (yb - c) / (y_body - c)))
    u = np.linspace(0, 1, 14)[1:]
    rs = r_neck + (R - r_neck) * np.cos(np.pi * u / 2) ** (2 / e_sh)
    ys = y_body + (y_neck - y_body) * np.sin(np.pi * u / 2) ** (2 / e_sh)
    prof = [[0, 0], [R - c, 0], *zip(rb, yb, strict=True), *zip(rs, ys, strict=True), [r_neck, y_cap]]
    if r_cap > r_neck * 1.01:
        prof.append([r_cap, y_cap])
    prof += [[r_cap, H], [0, H]]
    params = dict(radius=R, height=H, body_frac=f_body, shoulder_frac=f_sh, shoulder_shape=e_sh)
    params.update(neck_radius=r_neck, cap_radius=r_cap, cap_frac=f_cap, waist=waist)
    return _assemble([(_revolve(np.array(prof)), 0)], "bottle", params, ("body",), rng)


def _can(rng: np.random.Generator) -> ShapeModel:
    sx, sy, sz = _draw_sizes("can", rng)
    R, H = (sx + sz) / 4, sy
    c_bot = R * rng.uniform(0.04, 0.12)
    c_top = R * rng.uniform(0.04, 0.15)  # neck-in of the lid
    rim = R * rng.uniform(0.03, 0.08)
    recess = H * rng.uniform(0.01, 0.04)
    ribs = int(rng.integers(3, 9)) if rng.random() < 0.35 else 0
    rib_depth = R * rng.uniform(0.01, 0.025) if ribs else 0.0
    yw = np.linspace(c_bot, H - c_top, 40 if ribs else 2)
    rw = R - rib_depth * 0.5 * (1 - np.cos(2 * np.pi * ribs * (yw - c_bot) / (H - c_top - c_bot)))
    prof = [[0, 0], [R - c_bot, 0], *zip(rw, yw, strict=True), [R - c_top, H]]
    prof += [[R - c_top - rim, H], [R - c_top - rim, H - recess], [0, H - recess]]
    params = dict(radius=R, height=H, bevel_bottom=c_bot, bevel_top=c_top, rim=rim, recess=recess)
    params.update(ribs=ribs, rib_depth=rib_depth)
    return _assemble([(_revolve(np.array(prof)), 0)], "can", params, ("body",), rng)


def _bowl(rng: np.random.Generator) -> ShapeModel:
    sx, sy, sz = _draw_sizes("bowl", rng)
    R, H = (sx + sz) / 4, sy
    t = rng.uniform(0.003, 0.007)  # wall thickness
    t_floor = t * rng.uniform(1.0, 1.8)
    r_foot = R * rng.uniform(0.30, 0.50)
    w_foot = min(r_foot * 0.3, rng.uniform(0.003, 0.008))
    h_foot = H * rng.uniform(0.04, 0.12)
    p = rng.uniform(1.3, 2.6)  # wall profile: 1 conical, larger = flatter bottom and steeper rim
    flare = R * (rng.uniform(0.02, 0.10) if rng.random() < 0.5 else 0.0)
    u = np.linspace(0, 1, 24)
    bump = flare * u**6  # the rim turns outwards near the top
    r_out = r_foot + (R - flare - r_foot) * u + bump
    y_out = h_foot + (H - h_foot) * u**p
    r_in = (r_foot - t) + (R - flare - t - (r_foot - t)) * u + bump
    y_in = h_foot + t_floor + (H - h_foot - t_floor) * u**p
    prof = [[0, h_foot], [r_foot - w_foot, h_foot], [r_foot - w_foot, 0], [r_foot, 0]]
    prof += [
        *zip(r_out, y_out, strict=True),
        *zip(r_in[::-1], y_in[::-1], strict=True),
        [0, h_foot + t_floor],
    ]
    params = dict(radius=R, height=H, thickness=t, floor_thickness=t_floor, foot_radius=r_foot)
    params.update(foot_height=h_foot, profile_power=p, flare=flare)
    return _assemble([(_revolve(np.array(prof)), 0)], "bowl", params, ("body",), rng)


def _mug(rng: np.random.Generator) -> ShapeModel:
    _sx, sy, sz = _draw_sizes("mug", rng)
    R, H = sz / 2, sy  # z side = body diameter (origin on the body axis)
    t = rng.uniform(0.003, 0.006)
    t_floor = t * rng.uniform(1.0, 2.0)
    taper = rng.uniform(-0.05, 0.15)  # top radius / bottom radius - 1
    bulge = rng.uniform(0.0, 0.05) if rng.random() < 0.3 else 0.0
    c = R * rng.uniform(0.02, 0.08)
    R_b = R / (1 + max(taper, 0.0) + bulge)  # keep max radius ~ R

    def r_outer(y: np.ndarray | float) -> np.ndarray:
        y = np.asarray(y, dtype=float)
        return R_b * (1 + taper * y / H + bulge * np.sin(np.pi * y / H))

    yw = np.linspace(c, H, 12)
    yi = np.linspace(H, t_floor, 12)
    prof = [[0, 0], [R_b - c, 0], *zip(r_outer(yw), yw, strict=True)]
    prof += [*zip(r_outer(yi) - t, yi, strict=True), [0, t_floor]]
    body = _revolve(np.array(prof))

    # Handle: D/C-shaped superellipse with horizontal stubs that end inside the wall.
    reach = R * rng.uniform(0.45, 0.75)  # body surface -> outer edge of the handle
    a = rng.uniform(0.0035, 0.007)  # tube half-thickness in the handle plane
    b = rng.uniform(0.005, 0.009)  # tube half-width along z
    h_frac = rng.uniform(0.50, 0.80)
    y_c = H * rng.uniform(0.45, 0.55)
    half_h = min(h_frac * H / 2, y_c - a - 0.1 * H, H - y_c - a - 0.08 * H)
    y_t, y_b = y_c + half_h, y_c - half_h
    stub = (reach - a) * rng.uniform(0.0, 0.35)
    w = reach - a - stub
    x1 = float(max(r_outer(y_t), r_outer(y_b))) + stub
    ex = rng.uniform(2.0, 4.0)  # 2 = elliptic (C), larger = squarer (D)
    al = np.linspace(0, np.pi, 25)
    arc = np.stack(
        [
            x1 + w * np.sin(al) ** (2 / ex),
            y_c + half_h * np.sign(np.cos(al)) * np.abs(np.cos(al)) ** (2 / ex),
        ],
        1,
    )
    x0t, x0b = float(r_outer(y_t)) - 0.7 * t, float(r_outer(y_b)) - 0.7 * t
    top = np.stack([np.linspace(x0t, x1, 5)[:-1], np.full(4, y_t)], 1)
    bot = np.stack([np.linspace(x1, x0b, 5)[1:], np.full(4, y_b)], 1)
    path2 = np.concatenate([top, arc, bot])
    keep = np.r_[True, np.linalg.norm(np.diff(path2, axis=0), axis=1) > 1e-7]
    path = np.c_[path2[keep], np.zeros(keep.sum())]
    handle = _tube(path, a, b)
    params = dict(radius=R, height=H, thickness=t, floor_thickness=t_floor, taper=taper, bulge=bulge)
    params.update(handle_reach=reach, handle_height=2 * half_h, handle_center=y_c, handle_stub=stub)
    params.update(handle_thickness=2 * a, handle_width=2 * b, handle_squareness=ex)
    return _assemble([(body, 0), (handle, 1)], "mug", params, ("body", "handle"), rng, center="axis")


def _camera(rng: np.random.Generator) -> ShapeModel:
    """A DSLR-like (body + long lens + grip + prism hump) or compact (thin body + short lens)."""
    parts: list[tuple[trimesh.Trimesh, int]] = []
    dslr = rng.random() < 0.65
    mean_z = REAL275_SIZE_STATS["camera"][0][2]
    if dslr:
        W = mean_z * 1.05 + 0.015 * np.clip(rng.standard_normal(), -2, 2)  # body width along z
        Hb = W * rng.uniform(0.62, 0.80)
        D = W * rng.uniform(0.45, 0.62)  # body depth along x
        r_lens = Hb * rng.uniform(0.30, 0.40)
        # 1 in 5 without a lens (body cap only), like REAL275's camera_dslr_wo_len
        L = D * (rng.uniform(0.3, 0.9) if rng.random() < 0.8 else rng.uniform(0.05, 0.12))
    else:
        W = 0.75 * mean_z + 0.01 * np.clip(rng.standard_normal(), -2, 2)
        Hb = W * rng.uniform(0.55, 0.72)
        D = W * rng.uniform(0.22, 0.38)
        r_lens = Hb * rng.uniform(0.22, 0.33)
        L = D * rng.uniform(0.1, 0.6)
    params: dict[str, Any] = dict(kind="dslr" if dslr else "compact", width=W, height=Hb, depth=D)
    parts.append((_box((D, Hb, W), (0.0, 0.0, 0.0)), 0))
    # lens slightly towards -z and down (as in camera_dslr_len), keep it inside the body outline
    lz = -W / 2 + r_lens + (W - 2 * r_lens) * rng.uniform(0.15, 0.5)
    ly = -Hb / 2 + r_lens + (Hb - 2 * r_lens) * rng.uniform(0.3, 0.55)
    mount = L * rng.uniform(0.1, 0.25)
    parts.append((_cylinder_x(r_lens * rng.uniform(1.02, 1.12), D / 2 - 0.002, D / 2 + mount, ly, lz), 1))
    parts.append((_cylinder_x(r_lens, D / 2 + mount - 0.001, D / 2 + L, ly, lz), 1))
    params.update(lens_radius=r_lens, lens_length=L, lens_y=ly, lens_z=lz)
    grip = dslr and rng.random() < 0.85
    if grip:  # hand grip on the side away from the lens (+z), protruding forwards
        gw, gd = W * rng.uniform(0.18, 0.28), D * rng.uniform(0.25, 0.5)
        parts.append(
            (_box((gd + 0.004, Hb * 0.9, gw), (D / 2 + gd / 2 - 0.002, -0.05 * Hb, W / 2 - gw / 2)), 2)
        )
        params.update(grip_width=gw, grip_depth=gd)
    top = rng.random() < (0.85 if dslr else 0.5)
    if top:  # prism hump (DSLR) or flash (compact) on top
        tw = W * (rng.uniform(0.28, 0.4) if dslr else rng.uniform(0.15, 0.25))
        th = Hb * (rng.uniform(0.12, 0.25) if dslr else rng.uniform(0.06, 0.12))
        td = D * rng.uniform(0.55, 0.85)
        tz = lz if dslr else rng.uniform(-W / 2 + tw / 2, W / 2 - tw / 2)
        parts.append((_box((td, th + 0.004, tw), (0.0, Hb / 2 + th / 2 - 0.002, tz)), 3))
        params.update(top_width=tw, top_height=th)
    params.update(grip=grip, top=top)
    return _assemble(parts, "camera", params, ("body", "lens", "grip", "top"), rng)


def _laptop(rng: np.random.Generator) -> ShapeModel:
    sx, _sy, sz = _draw_sizes("laptop", rng)
    W = sz  # width along the hinge
    D = W * rng.uniform(0.64, 0.76)  # base depth along x
    L = D * rng.uniform(0.92, 1.02)  # screen length
    tb = rng.uniform(0.010, 0.022)  # base thickness
    ts = rng.uniform(0.004, 0.009)  # screen thickness
    # opening angle between base and screen; the REAL275 laptops are open ~125-135°
    theta = np.deg2rad(np.clip(rng.normal(122.0, 10.0), 95.0, 145.0))
    base = _box((D, tb, W), (D / 2, tb / 2, 0.0))
    # screen: local x along its length (from the hinge), local -y towards the keyboard
    scr = _box((L, ts, W * rng.uniform(0.98, 1.0)), (L / 2, -ts / 2, 0.0))
    T = trimesh.transformations.rotation_matrix(theta, [0, 0, 1])
    T[:3, 3] = [ts * 0.5, tb, 0.0]
    scr.apply_transform(T)
    params = dict(
        width=W, depth=D, screen_length=L, base_thickness=tb, screen_thickness=ts, hinge_angle=theta
    )
    params["target_x"] = sx
    return _assemble([(base, 0), (scr, 1)], "laptop", params, ("base", "screen"), rng)


_MAKERS = {
    "bottle": _bottle,
    "bowl": _bowl,
    "camera": _camera,
    "can": _can,
    "laptop": _laptop,
    "mug": _mug,
}


def make_shape(category: str, rng: np.random.Generator) -> ShapeModel:
    """Draw a procedural model of ``category`` (see the module docstring for the frame).

    Args:
        category: one of :data:`catre.geometry.symmetry.CATEGORIES`.
        rng: the generator all parameters are drawn from (same state -> same model).

    Returns:
        A :class:`ShapeModel` whose ``size`` is the NOCS box of its mesh.
    """
    if category not in _MAKERS:
        raise ValueError(f"unknown category {category!r}; expected one of {CATEGORIES}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    return _MAKERS[category](rng)


# ----------------------------------------------------------------------------- user models


def load_user_model(
    path: str | os.PathLike[str], category: str, scale: float | None = None, center: bool = True
) -> ShapeModel:
    """Load an OBJ/PLY/... mesh as a :class:`ShapeModel` (``trimesh.load``).

    The mesh must already be in the NOCS object orientation (y up, see module docstring). It has
    no part information, so a user mug's handle visibility is reported as 1 (as SPD does for
    CAMERA25).

    Args:
        path: mesh file.
        category: its category.
        scale: multiply the vertices by this (e.g. 0.001 for millimetres). ``None``: take the
            vertices as metres, except that a model whose box diagonal is within [0.8, 1.25]
            is taken as NOCS-normalised and rescaled to the category's mean REAL275 diagonal
            (logged).
        center: move the tight-box centre to the origin (False keeps the file's origin, e.g. a
            mug whose origin already lies on its body axis).

    Returns:
        (3,) ``size`` is ``2 * max|v|`` after centring/scaling.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"model file not found: {p}")
    if category not in CATEGORIES:
        raise ValueError(f"category must be one of {CATEGORIES}, got {category!r}")
    try:
        mesh = trimesh.load(p, force="mesh")
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise ValueError(f"model file {p} cannot be read as a mesh: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"model file {p} holds no triangles")
    mesh = trimesh.Trimesh(mesh.vertices.copy(), mesh.faces.copy(), process=True)
    if center:
        mesh.apply_translation(-mesh.bounds.mean(axis=0))
    diag = float(np.linalg.norm(mesh.extents))
    if scale is None:
        if 0.8 <= diag <= 1.25:
            target = float(np.linalg.norm(REAL275_SIZE_STATS[category][0]))
            log.info("%s: diagonal %.3f looks NOCS-normalised; rescaled to %.3f m", p, diag, target)
            scale = target / diag
        else:
            scale = 1.0
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be positive and finite, got {scale}")
    mesh.apply_scale(scale)
    size = np.asarray(2 * np.abs(mesh.vertices).max(axis=0), dtype=np.float64)
    if np.linalg.norm(size) > 3.0:
        raise ValueError(
            f"model {p} is {np.linalg.norm(size):.1f} m across after scaling: pass scale= (units?)"
        )
    name = f"user_{p.stem}"
    n_faces = len(mesh.faces)
    return ShapeModel(
        mesh, category, size, {"source": str(p), "scale": scale}, name, np.zeros(n_faces, np.int8)
    )


def load_point_models(
    pkl_path: str | os.PathLike[str], abs_scale_path: str | os.PathLike[str] | None = None
) -> list[PointModel]:
    """Load NOCS-normalised point clouds (``name -> (N, 3)``, e.g. ``real_train_spd.pkl``).

    The category of each cloud is inferred from its name prefix. When ``abs_scale_path`` (a
    ``name -> (3,)`` metres pickle such as ``abs_scale_real_train.pkl``) is given, each model's
    absolute size is attached.
    """
    p = Path(pkl_path)
    if not p.is_file():
        raise FileNotFoundError(f"point-model file not found: {p}")
    data = load_pickle(p)
    if not isinstance(data, Mapping):
        raise ValueError(f"{p}: expected a dict name -> (N, 3) points, got {type(data).__name__}")
    sizes: Mapping[str, Any] = {}
    if abs_scale_path is not None:
        ap = Path(abs_scale_path)
        if not ap.is_file():
            raise FileNotFoundError(f"abs-scale file not found: {ap}")
        sizes = load_pickle(ap)
    models = []
    for name, pts in sorted(data.items()):
        arr = np.asarray(pts, dtype=np.float32)
        if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0:
            raise ValueError(f"{p}: model {name!r} has shape {arr.shape}, expected (N, 3)")
        s = sizes.get(name)
        models.append(
            PointModel(
                str(name), category_from_name(str(name)), arr, None if s is None else np.asarray(s, float)
            )
        )
    return models


def point_model_to_shape(model: PointModel, nocs_scale: float | None = None) -> ShapeModel:
    """Turn a point-cloud model into a renderable splat mesh.

    Approximation (documented, deliberately simple): every point becomes a small icosphere
    whose radius is the 95th percentile of the nearest-neighbour spacing, so the splats overlap
    into a closed-looking surface. Rendered surfaces are therefore biased towards the camera by
    up to one splat radius (3-10 mm for 1024-point clouds; the most for laptops) and silhouettes
    grow by as much and are bumpy; concavities are kept (a convex hull would fill a mug or a
    laptop's opening). ``size`` is the box of the points, not of the splats.

    Args:
        model: the point model (points normalised by the NOCS scale).
        nocs_scale: metres per normalised unit; default: from ``model.abs_size`` when known,
            else the category's mean REAL275 diagonal.
    """
    pts = np.asarray(model.points, dtype=float)
    norm_size = 2 * np.abs(pts).max(axis=0)
    if nocs_scale is None:
        if model.abs_size is not None:
            # median of the per-axis ratios: the abs sizes of mugs use the symmetric box too
            nocs_scale = float(np.median(model.abs_size / norm_size))
        else:
            nocs_scale = float(np.linalg.norm(REAL275_SIZE_STATS[model.category][0])) / float(
                np.linalg.norm(norm_size)
            )
    pts = pts * nocs_scale
    d, _ = cKDTree(pts).query(pts, k=2)
    radius = float(np.percentile(d[:, 1], 95))
    ico = trimesh.creation.icosphere(subdivisions=1, radius=radius)
    nv, nf = len(ico.vertices), len(ico.faces)
    verts = (pts[:, None, :] + ico.vertices[None]).reshape(-1, 3)
    faces = (ico.faces[None] + nv * np.arange(len(pts))[:, None, None]).reshape(-1, 3)
    mesh = trimesh.Trimesh(verts, faces, process=False)
    size = 2 * np.abs(pts).max(axis=0)  # the box of the points, not of the splats
    params = {"source": model.name, "nocs_scale": nocs_scale, "splat_radius": radius}
    point_part = np.zeros(len(pts), np.int8)
    part_names: tuple[str, ...] = ("body",)
    if model.category == "mug":
        # handle = points beyond the body radius along +x (the body radius is the z half-side)
        point_part = (pts[:, 0] > 1.02 * size[2] / 2).astype(np.int8)
        part_names = ("body", "handle")
    face_parts = np.repeat(point_part, nf)
    # the model keeps its own name: _meta.txt must name the real instance
    return ShapeModel(mesh, model.category, size, params, model.name, face_parts, part_names)


def real_instance_shapes(nocs_dir: str | os.PathLike[str], names: Sequence[str]) -> list[ShapeModel]:
    """The REAL275 training instances ``names`` (e.g. those a training config leaves out) as
    renderable shapes, from ``nocs_dir``'s ``real_train_spd.pkl`` and ``abs_scale_real_train.pkl``.

    Raises:
        ValueError: naming ``nocs_dir`` and the instances it does not hold.
    """
    root = Path(nocs_dir)
    models = load_point_models(root / "real_train_spd.pkl", root / "abs_scale_real_train.pkl")
    missing = sorted(set(names) - {m.name for m in models})
    if missing:
        raise ValueError(f"{root}: real_train_spd.pkl holds no instance {missing}")
    return [point_model_to_shape(m) for m in models if m.name in set(names)]
