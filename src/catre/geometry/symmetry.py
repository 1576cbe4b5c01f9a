"""NOCS categories and their symmetry about the object y axis.

bottle, bowl and can are symmetric about their object y axis; a mug is too when its
handle is not visible; camera and laptop are not (DESIGN.md §4, §7). Numpy functions have
``*_torch`` twins for the losses.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from .rotations import (
    as_float_array,
    as_float_tensor,
    axis_angle_to_matrix,
    check_trailing_shape,
    rotation_about_axis,
)
from .transforms import compose_rt

Array = np.ndarray | torch.Tensor

__all__ = [
    "CATEGORIES",
    "SYMMETRIC_CATEGORIES",
    "align_symmetric",
    "align_symmetric_torch",
    "category_id",
    "category_name",
    "is_symmetric",
    "symmetric_angle",
    "symmetric_angle_torch",
    "symmetry_transforms",
    "y_symmetry_rotations",
]

#: NOCS categories; NOCS class id = index + 1 (0 is background).
CATEGORIES: tuple[str, ...] = ("bottle", "bowl", "camera", "can", "laptop", "mug")
#: Categories that are always symmetric about the object y axis.
SYMMETRIC_CATEGORIES: frozenset[str] = frozenset({"bottle", "bowl", "can"})


def category_id(name: str) -> int:
    """NOCS class id (1..6) of a category name (exact, lowercase)."""
    if not isinstance(name, str) or name not in CATEGORIES:
        raise ValueError(f"category {name!r} is not one of {CATEGORIES}")
    return CATEGORIES.index(name) + 1


def category_name(class_id: int) -> str:
    """Category name of a NOCS class id (1..6)."""
    if isinstance(class_id, bool) or not isinstance(class_id, int | np.integer):
        raise ValueError(f"class_id must be an int in 1..{len(CATEGORIES)}, got {class_id!r}")
    if not 1 <= int(class_id) <= len(CATEGORIES):
        raise ValueError(f"class_id {int(class_id)} is not a NOCS class id (1..{len(CATEGORIES)})")
    return CATEGORIES[int(class_id) - 1]


def is_symmetric(category: str | int, handle_visible: bool | int = True) -> bool:
    """Whether ``category`` (name or NOCS class id) is treated as y-symmetric.

    ``handle_visible`` only matters for mugs (NOCS ``handle_visibility``, 0/1 or bool):
    a mug is symmetric only when its handle is NOT visible.
    """
    if isinstance(category, str):
        category_id(category)  # validates the name
        name = category
    else:
        name = category_name(category)
    if name in SYMMETRIC_CATEGORIES:
        return True
    return name == "mug" and not bool(handle_visible)


def y_symmetry_rotations(n: int = 20) -> np.ndarray:
    """The ``n`` rotations about the y axis by ``2*pi*i/n``, ``i = 0..n-1``: ``(n, 3, 3)``
    (the symmetric-IoU protocol of DESIGN.md §7 uses ``n = 20``)."""
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    return rotation_about_axis("y", 2.0 * np.pi * np.arange(int(n)) / int(n))


def _best_y_angle_terms(R_gt: Array, R_est: Array) -> tuple[Array, Array]:
    """``M = R_est^T R_gt``; ``trace(M Ry(θ)) = cos θ (M00 + M22) + sin θ (M20 - M02) + M11``."""
    M = R_est.swapaxes(-1, -2) @ R_gt
    return M[..., 0, 0] + M[..., 2, 2], M[..., 2, 0] - M[..., 0, 2]


def align_symmetric(R_gt: np.ndarray, R_est: np.ndarray) -> np.ndarray:
    """Rotate ``R_gt`` about its own y axis to the best match of ``R_est`` (numpy).

    ``R_gt, R_est: (..., 3, 3)`` (broadcast) -> ``R_gt @ Ry(θ*)`` ``(..., 3, 3)`` with
    ``θ* = atan2(M20 - M02, M00 + M22)``, ``M = R_est^T R_gt``, the closed-form maximiser
    of ``trace(R_est^T R_gt Ry(θ))`` (i.e. the minimiser of the geodesic angle). The
    remaining angle equals :func:`symmetric_angle` ``(R_gt, R_est)``.
    """
    R_gt = as_float_array(R_gt, "R_gt")
    R_est = as_float_array(R_est, "R_est")
    check_trailing_shape(R_gt, "R_gt", (3, 3))
    check_trailing_shape(R_est, "R_est", (3, 3))
    c, s = _best_y_angle_terms(R_gt, R_est)
    theta = np.arctan2(s, c)
    cos, sin = np.cos(theta), np.sin(theta)
    zero, one = np.zeros_like(cos), np.ones_like(cos)
    Ry = np.stack([cos, zero, sin, zero, one, zero, -sin, zero, cos], -1).reshape(*cos.shape, 3, 3)
    return R_gt @ Ry


def align_symmetric_torch(R_gt: torch.Tensor, R_est: torch.Tensor) -> torch.Tensor:
    """Torch variant of :func:`align_symmetric`: ``R_gt, R_est: (..., 3, 3)`` ->
    ``(..., 3, 3)``. Differentiable in ``R_gt``; callers usually detach ``θ*``'s inputs."""
    R_gt = as_float_tensor(R_gt, "R_gt")
    R_est = as_float_tensor(R_est, "R_est").to(R_gt)
    check_trailing_shape(R_gt, "R_gt", (3, 3))
    check_trailing_shape(R_est, "R_est", (3, 3))
    c, s = _best_y_angle_terms(R_gt, R_est)
    theta = torch.atan2(s, c)
    cos, sin = torch.cos(theta), torch.sin(theta)
    zero, one = torch.zeros_like(cos), torch.ones_like(cos)
    Ry = torch.stack([cos, zero, sin, zero, one, zero, -sin, zero, cos], -1).reshape(*cos.shape, 3, 3)
    return R_gt @ Ry


def symmetric_angle(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Angle (radians, ``[0, pi]``) between the y axes (second columns) of ``R1`` and ``R2``.

    ``R1, R2: (..., 3, 3)`` (broadcast) -> ``(...)``. The rotation error of y-symmetric
    objects (DESIGN.md §7). Uses ``atan2(|y1 x y2|, y1 . y2)`` (accurate near 0 and pi, no
    normalisation needed).
    """
    R1 = as_float_array(R1, "R1")
    R2 = as_float_array(R2, "R2")
    check_trailing_shape(R1, "R1", (3, 3))
    check_trailing_shape(R2, "R2", (3, 3))
    y1, y2 = np.broadcast_arrays(R1[..., :, 1], R2[..., :, 1])
    return np.arctan2(np.linalg.norm(np.cross(y1, y2), axis=-1), (y1 * y2).sum(-1))


def symmetric_angle_torch(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Torch variant of :func:`symmetric_angle`: ``R1, R2: (..., 3, 3)`` -> ``(...)``."""
    R1 = as_float_tensor(R1, "R1")
    R2 = as_float_tensor(R2, "R2").to(R1)
    check_trailing_shape(R1, "R1", (3, 3))
    check_trailing_shape(R2, "R2", (3, 3))
    y1, y2 = torch.broadcast_tensors(R1[..., :, 1], R2[..., :, 1])
    cross = torch.linalg.cross(y1, y2, dim=-1)
    return torch.atan2(torch.linalg.vector_norm(cross, dim=-1), (y1 * y2).sum(-1))


def symmetry_transforms(
    discrete: np.ndarray,
    continuous: Sequence[tuple[np.ndarray, np.ndarray]],
    max_sym_disc_step: float = 0.01,
    unit_scale: float = 1.0,
) -> np.ndarray:
    """Symmetry transformations from parsed symmetries -> ``(K, 4, 4)``, identity first.

    ``discrete: (D, 4, 4)``; ``continuous``: ``(axis (3,), offset (3,))`` pairs, the offset in the
    unit of the discrete translations. Each discrete symmetry (and the identity) is composed with
    each continuous one, discretised in steps of at most ``max_sym_disc_step`` rad. The
    translations of the result are multiplied by ``unit_scale`` (e.g. 1000: metres -> BOP's mm;
    ``offset - R @ offset`` is linear in the offset, so scaling the result equals scaling the input).
    """
    disc = [np.eye(4), *np.asarray(discrete, dtype=np.float64).reshape(-1, 4, 4)]
    cont = []
    if len(continuous):
        if not max_sym_disc_step > 0:
            raise ValueError(f"max_sym_disc_step must be positive, got {max_sym_disc_step}")
        n = int(np.ceil(np.pi / max_sym_disc_step))
        for axis, offset in continuous:
            R = axis_angle_to_matrix(axis, 2.0 * np.pi * np.arange(n) / n)  # (n, 3, 3)
            t = offset - R @ offset  # rotation about the axis through ``offset``
            cont.extend(compose_rt(R[i], t[i]) for i in range(n))
    out = np.stack(disc) if not cont else np.stack([c @ d for d in disc for c in cont])
    out[:, :3, 3] *= float(unit_scale)
    return out
