"""Projected 3D boxes and object axes drawn on images (Pillow), in the paper figures' colours.

Ground truth is white, the initial pose red and the refined pose green. Boxes are the 8 corners of
:func:`catre.geometry.boxes.box_corners` (NOCS ``get_3d_bbox`` order), posed with
``x = R @ c + t`` and projected with the pinhole model of :mod:`catre.data.camera`; the 12 edges
join corners that differ in one coordinate sign. Axes are :func:`catre.geometry.boxes.box_axes`
(origin to the +x, +y, +z face centres).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from itertools import combinations
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from ..data.camera import Intrinsics
from ..geometry.boxes import BOX_CORNER_SIGNS, box_axes, box_corners
from ..geometry.transforms import object_to_camera

__all__ = [
    "BOX_EDGES",
    "GT_COLOR",
    "INIT_COLOR",
    "REFINED_COLOR",
    "annotate",
    "draw_pose",
    "project",
    "save_annotated",
]

Color = tuple[int, int, int]
#: Colours of the paper's qualitative figures.
GT_COLOR: Color = (255, 255, 255)
INIT_COLOR: Color = (230, 30, 30)
REFINED_COLOR: Color = (30, 220, 60)

#: The 12 box edges as corner index pairs (corners whose signs differ in exactly one axis).
BOX_EDGES: tuple[tuple[int, int], ...] = tuple(
    (i, j)
    for i, j in combinations(range(8), 2)
    if int((BOX_CORNER_SIGNS[i] != BOX_CORNER_SIGNS[j]).sum()) == 1
)
#: Points closer to the camera plane than this (metres) are not drawn.
MIN_DEPTH = 1e-3


def _intrinsics(K: np.ndarray | Intrinsics) -> Intrinsics:
    return K if isinstance(K, Intrinsics) else Intrinsics.from_matrix(np.asarray(K, dtype=np.float64))


def project(x: np.ndarray, K: np.ndarray | Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of camera-frame points: ``x: (N, 3)`` -> ``uv: (N, 2)`` (u right, v down, the
    back-projection convention of :mod:`catre.data.depth`) and ``front: (N,)`` (z > 1 mm)."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"x must have shape (N, 3), got {x.shape}")
    front = x[:, 2] > MIN_DEPTH
    z = np.where(front, x[:, 2], 1.0)  # keep the division finite; those points are not drawn
    uv = _intrinsics(K).project(np.concatenate([x[:, :2], z[:, None]], axis=1))
    return uv, front


def _as_image(image: np.ndarray | Image.Image) -> Image.Image:
    if isinstance(image, Image.Image):
        return image.convert("RGB")
    a = np.asarray(image)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise ValueError(f"image must have shape (H, W), (H, W, 3) or (H, W, 4), got {a.shape}")
    if a.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {a.dtype}")
    return Image.fromarray(np.ascontiguousarray(a[..., :3]), "RGB")


def draw_pose(
    image: Image.Image,
    R: np.ndarray,
    t: np.ndarray,
    s: np.ndarray,
    K: np.ndarray | Intrinsics,
    color: Color,
    width: int = 2,
    axes: bool = True,
    label: str | None = None,
) -> Image.Image:
    """Draw one object's box (and axes) on ``image`` in place and return it.

    Args:
        image: a Pillow RGB image.
        R: (3, 3) rotation; t: (3,) translation (m); s: (3,) box size (m).
        K: (3, 3) camera matrix or :class:`~catre.data.camera.Intrinsics`.
        color: RGB colour of the box and axes.
        width: line width in pixels.
        axes: also draw the object axes (thicker, from the box centre to the face centres).
        label: optional text written next to the projected box centre.
    """
    R, t, s = (np.asarray(v, dtype=np.float64) for v in (R, t, s))
    corners = object_to_camera(box_corners(s), R, t)  # (8, 3)
    uv, front = project(corners, K)
    draw = ImageDraw.Draw(image)
    for i, j in BOX_EDGES:
        if front[i] and front[j]:  # an edge crossing the camera plane has no finite projection
            draw.line([tuple(uv[i]), tuple(uv[j])], fill=color, width=width)
    if axes:
        ax = object_to_camera(box_axes(s), R, t)  # (4, 3): origin, +x, +y, +z
        auv, afront = project(ax, K)
        for k in (1, 2, 3):
            if afront[0] and afront[k]:
                draw.line([tuple(auv[0]), tuple(auv[k])], fill=color, width=width + 1)
    if label:
        c, c_front = project(t[None], K)
        if c_front[0]:
            draw.text((float(c[0, 0]) + 4, float(c[0, 1]) + 4), label, fill=color)
    return image


def annotate(
    image: np.ndarray | Image.Image,
    K: np.ndarray | Intrinsics,
    gt: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]] = (),
    init: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]] = (),
    refined: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]] = (),
    labels: Sequence[str] | None = None,
    width: int = 2,
    legend: bool = True,
) -> Image.Image:
    """A copy of ``image`` with gt (white), initial (red) and refined (green) boxes and axes.

    Args:
        image: (H, W, 3) uint8 RGB array or a Pillow image.
        K: (3, 3) camera matrix or :class:`~catre.data.camera.Intrinsics`.
        gt, init, refined: ``(R (3, 3), t (3,), s (3,))`` per object (any list may be empty).
        labels: optional text per object, written at its gt box (else refined, else initial).
        width: line width in pixels.
        legend: write the colour legend in the top-left corner.
    """
    img = _as_image(image).copy()
    label_on = gt if len(gt) else refined if len(refined) else init  # gt boxes are always in view
    for poses, color in ((gt, GT_COLOR), (init, INIT_COLOR), (refined, REFINED_COLOR)):
        for i, (R, t, s) in enumerate(poses):
            text = labels[i] if labels is not None and poses is label_on and i < len(labels) else None
            draw_pose(img, R, t, s, K, color, width=width, label=text)
    if legend:
        d = ImageDraw.Draw(img)
        items = [
            (name, color)
            for name, color, poses in (
                ("ground truth", GT_COLOR, gt),
                ("initial", INIT_COLOR, init),
                ("refined", REFINED_COLOR, refined),
            )
            if len(poses)
        ]
        if items:
            d.rectangle([0, 0, 100, 6 + 14 * len(items)], fill=(0, 0, 0))  # keeps the text readable
        for k, (name, color) in enumerate(items):
            y = 4 + 14 * k
            d.rectangle([4, y + 2, 14, y + 10], fill=color)
            d.text((18, y), name, fill=color)
    return img


def save_annotated(
    path: str | os.PathLike[str],
    image: np.ndarray | Image.Image,
    K: np.ndarray | Intrinsics,
    gt: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]] = (),
    init: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]] = (),
    refined: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]] = (),
    labels: Sequence[str] | None = None,
) -> Path:
    """:func:`annotate` ``image`` and write it to ``path`` (PNG / JPEG by suffix, written to a
    temporary file and renamed, so a killed run leaves no half image). Returns the path."""
    p = Path(path)
    if p.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise ValueError(f"path must name a .png or .jpg image, got {str(p)!r}")
    img = annotate(image, K, gt, init, refined, labels=labels)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp")
    img.save(tmp, format="PNG" if p.suffix.lower() == ".png" else "JPEG")
    os.replace(tmp, p)
    return p
