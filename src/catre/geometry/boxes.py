"""Object boxes: corners, axis points and the axis-aligned 3D IoU of the NOCS protocol, and the
2D pixel boxes of masks (:func:`mask_box`, :func:`box_iou_2d`).

Like :mod:`catre.geometry.transforms`, every 3D function accepts numpy arrays or torch
tensors (torch if any argument is a tensor); the 2D ones take numpy arrays and sequences.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from .rotations import check_trailing_shape
from .transforms import Array, as_backend_array, object_to_camera, torch_target

__all__ = [
    "BOX_CORNER_SIGNS",
    "Box",
    "aabb_iou_3d",
    "box_axes",
    "box_corners",
    "box_iou_2d",
    "mask_box",
    "model_box",
    "transform_box",
]

#: A 2D box ``(y1, x1, y2, x2)`` in pixels, exclusive max (the NOCS / SPD order).
Box = tuple[int, int, int, int]

#: Corner sign pattern of NOCS ``get_3d_bbox`` (hughw19/NOCS_CVPR2019 utils.py), row i =
#: signs of corner i; corners are ``BOX_CORNER_SIGNS * size / 2``.
BOX_CORNER_SIGNS = np.array(
    [
        [+1, +1, +1],
        [+1, +1, -1],
        [-1, +1, +1],
        [-1, +1, -1],
        [+1, -1, +1],
        [+1, -1, -1],
        [-1, -1, +1],
        [-1, -1, -1],
    ],
    dtype=np.float64,
)
BOX_CORNER_SIGNS.setflags(write=False)


def _const(a: np.ndarray, like: Array) -> Array:
    if isinstance(like, torch.Tensor):
        return torch.tensor(np.array(a), dtype=like.dtype, device=like.device)
    return a.astype(like.dtype, copy=False)


def box_corners(size: Array) -> Array:
    """The 8 corners ``+-size/2`` of boxes centred at the origin, in NOCS ``get_3d_bbox``
    order (see :data:`BOX_CORNER_SIGNS`): ``size: (..., 3)`` -> ``(..., 8, 3)``.

    (NOCS returns them transposed, ``(3, 8)``; here points are rows.)
    """
    size = as_backend_array(size, "size", torch_target(size))
    check_trailing_shape(size, "size", (3,))
    return _const(BOX_CORNER_SIGNS, size) * (size[..., None, :] / 2)


def box_axes(size: Array, length: float = 0.5) -> Array:
    """4 axis points ``[origin, length*s_x*e_x, length*s_y*e_y, length*s_z*e_z]``.

    ``size: (..., 3)`` -> ``(..., 4, 3)``. With the default ``length=0.5`` the axis end
    points are the centres of the box's +x, +y, +z faces (same ``size / 2`` convention as
    :func:`box_corners`), i.e. on the side-1 box of the other shape priors when
    ``size = 1``; ``length=1`` gives "unit axes scaled by size" (DESIGN.md §3) literally.
    """
    size = as_backend_array(size, "size", torch_target(size))
    check_trailing_shape(size, "size", (3,))
    pts = np.concatenate([np.zeros((1, 3)), np.eye(3)], axis=0)
    return _const(pts, size) * (size[..., None, :] * length)


def model_box(points: Array) -> tuple[Array, Array]:
    """The tight axis-aligned box of model points: ``points: (..., M, 3)`` ->
    ``(centre (..., 3), size (..., 3))`` with ``centre = (min + max) / 2`` and ``size = max - min``.

    Instance-level refinement poses this box's centre (any model origin works); the size is the
    one a 9-DoF result reports.
    """
    p = as_backend_array(points, "points", torch_target(points))
    check_trailing_shape(p, "points", (3,))
    if p.ndim < 2 or p.shape[-2] == 0:
        raise ValueError(f"points must have shape (..., M, 3) with M >= 1, got {tuple(p.shape)}")
    if isinstance(p, torch.Tensor):
        lo, hi = p.amin(-2), p.amax(-2)
    else:
        lo, hi = p.min(-2), p.max(-2)
    return (lo + hi) / 2, hi - lo


def transform_box(size: Array, R: Array, t: Array) -> Array:
    """Camera-frame corners ``R @ c + t`` of the box of ``size``: ``size: (..., 3)``,
    ``R: (..., 3, 3)``, ``t: (..., 3)`` (broadcast) -> ``(..., 8, 3)``."""
    ref = torch_target(size, R, t)
    size = as_backend_array(size, "size", ref)
    return object_to_camera(box_corners(size), R, t)


def aabb_iou_3d(corners1: Array, corners2: Array) -> Array:
    """IoU of the axis-aligned boxes enclosing two point sets (corrected NOCS 3D IoU).

    ``corners1: (..., K1, 3)``, ``corners2: (..., K2, 3)`` (usually the 8 camera-frame
    corners of :func:`transform_box`; batch dimensions broadcast) -> ``(...)`` in
    ``[0, 1]``. Two empty (zero-volume) boxes have IoU 0.
    """
    ref = torch_target(corners1, corners2)
    c1, c2 = as_backend_array(corners1, "corners1", ref), as_backend_array(corners2, "corners2", ref)
    for c, name in ((c1, "corners1"), (c2, "corners2")):
        check_trailing_shape(c, name, (3,))
        if c.ndim < 2 or c.shape[-2] == 0:
            raise ValueError(f"{name} must have shape (..., K, 3) with K >= 1, got {tuple(c.shape)}")
    if ref is None:
        lo1, hi1, lo2, hi2 = c1.min(-2), c1.max(-2), c2.min(-2), c2.max(-2)
        inter = np.clip(np.minimum(hi1, hi2) - np.maximum(lo1, lo2), 0, None).prod(-1)
        union = (hi1 - lo1).prod(-1) + (hi2 - lo2).prod(-1) - inter
        return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    lo1, hi1 = c1.amin(-2), c1.amax(-2)
    lo2, hi2 = c2.amin(-2), c2.amax(-2)
    inter = (torch.minimum(hi1, hi2) - torch.maximum(lo1, lo2)).clamp(min=0).prod(-1)
    union = (hi1 - lo1).prod(-1) + (hi2 - lo2).prod(-1) - inter
    safe = torch.where(union > 0, union, torch.ones_like(union))
    return torch.where(union > 0, inter / safe, torch.zeros_like(union))


# ----------------------------------------------------------------------------- 2D pixel boxes
def mask_box(mask: np.ndarray) -> Box | None:
    """``(y1, x1, y2, x2)`` of an ``(H, W)`` mask's pixels (exclusive max, as the NOCS boxes);
    None when the mask is empty."""
    ys, xs = np.nonzero(np.asarray(mask))
    if not len(ys):
        return None
    return int(ys.min()), int(xs.min()), int(ys.max()) + 1, int(xs.max()) + 1


def box_iou_2d(a: Sequence[float], b: Sequence[float]) -> float:
    """IoU of two ``(y1, x1, y2, x2)`` boxes (0 when they do not overlap or are empty)."""
    h = min(a[2], b[2]) - max(a[0], b[0])
    w = min(a[3], b[3]) - max(a[1], b[1])
    if h <= 0 or w <= 0:
        return 0.0
    inter = h * w
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0
