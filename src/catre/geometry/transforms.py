"""Rigid / similarity transforms between the object and camera frames.

Every function here accepts numpy arrays *or* torch tensors: if any array argument is a
``torch.Tensor`` the computation runs in torch (differentiable, on that tensor's device
and dtype) and returns tensors; otherwise it runs in numpy and returns arrays.

Pose convention (docs/CONVENTIONS.md): ``x_cam = R @ (s * p) + t`` with ``s`` the 3 box
side lengths (metres) multiplying element-wise in the object frame.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .rotations import as_float_array, check_trailing_shape

__all__ = [
    "TorchTarget",
    "as_backend_array",
    "camera_to_object",
    "compose_rt",
    "decompose_rt",
    "object_to_camera",
    "pose_from_srt",
    "srt_from_pose",
    "torch_target",
]

Array = np.ndarray | torch.Tensor


class TorchTarget:
    """Where a mixed numpy/torch call computes: the tensors' promoted dtype and first device."""

    def __init__(self, dtype: torch.dtype, device: torch.device) -> None:
        self.dtype, self.device = dtype, device


def torch_target(*xs: Any) -> TorchTarget | None:
    """The backend of a call on the arguments ``xs`` (arrays, tensors or scalars, any shapes).

    A :class:`TorchTarget` (promoted floating dtype of the tensors, else the default dtype; the
    first tensor's device) when any argument is a ``torch.Tensor``, else None for numpy.
    """
    tensors = [x for x in xs if isinstance(x, torch.Tensor)]
    if not tensors:
        return None
    dtype = None
    for x in tensors:
        if torch.is_floating_point(x):
            dtype = x.dtype if dtype is None else torch.promote_types(dtype, x.dtype)
    return TorchTarget(dtype or torch.get_default_dtype(), tensors[0].device)


def as_backend_array(x: Any, name: str, ref: TorchTarget | None) -> Array:
    """``x: (...)`` as a float array of the backend ``ref`` from :func:`torch_target` -> ``(...)``.

    ``ref`` None: a numpy array (:func:`~catre.geometry.rotations.as_float_array`); else a tensor
    of ``ref``'s dtype and device. ValueError naming ``name`` when ``x`` cannot be converted.
    """
    if ref is None:
        return as_float_array(x, name)
    if isinstance(x, torch.Tensor):
        return x.to(dtype=ref.dtype, device=ref.device)
    try:
        return torch.as_tensor(np.asarray(x), dtype=ref.dtype, device=ref.device)
    except Exception as exc:
        raise ValueError(f"{name} could not be converted to a tensor: {exc}") from exc


def _scale_rows(s: Array, name: str) -> Array:
    """Scale ``s`` (scalar or ``(..., 3)``) shaped to broadcast against ``(..., N, 3)``."""
    if s.ndim == 0:
        return s
    check_trailing_shape(s, name, (3,))
    return s[..., None, :]


def _any(x: Array) -> bool:
    return bool(x.any()) if isinstance(x, torch.Tensor) else bool(np.any(x))


def object_to_camera(p: Array, R: Array, t: Array, s: Array | float = 1.0) -> Array:
    """Object-frame points to the camera frame: ``x = R @ (s * p) + t``.

    ``p: (..., N, 3)``, ``R: (..., 3, 3)``, ``t: (..., 3)``, ``s: (..., 3)`` or scalar
    (batch dimensions broadcast) -> ``x: (..., N, 3)``.
    """
    ref = torch_target(p, R, t, s)
    p, R, t, s = (as_backend_array(v, n, ref) for v, n in ((p, "p"), (R, "R"), (t, "t"), (s, "s")))
    check_trailing_shape(p, "p", (3,))
    if p.ndim < 2:
        raise ValueError(f"p must have shape (..., N, 3), got {tuple(p.shape)}")
    check_trailing_shape(R, "R", (3, 3))
    check_trailing_shape(t, "t", (3,))
    return (_scale_rows(s, "s") * p) @ R.swapaxes(-1, -2) + t[..., None, :]


def camera_to_object(x: Array, R: Array, t: Array, s: Array | float = 1.0) -> Array:
    """Inverse of :func:`object_to_camera`: ``p = (R^T @ (x - t)) / s``.

    ``x: (..., N, 3)``, ``R: (..., 3, 3)`` (a rotation), ``t: (..., 3)``,
    ``s: (..., 3)`` or scalar, non-zero -> ``p: (..., N, 3)``.
    """
    ref = torch_target(x, R, t, s)
    x, R, t, s = (as_backend_array(v, n, ref) for v, n in ((x, "x"), (R, "R"), (t, "t"), (s, "s")))
    check_trailing_shape(x, "x", (3,))
    if x.ndim < 2:
        raise ValueError(f"x must have shape (..., N, 3), got {tuple(x.shape)}")
    check_trailing_shape(R, "R", (3, 3))
    check_trailing_shape(t, "t", (3,))
    if _any(s == 0):
        raise ValueError("s must be non-zero (cannot undo a zero scale)")
    # row-vector form: (x - t) @ R == (R^T (x - t))^T
    return ((x - t[..., None, :]) @ R) / _scale_rows(s, "s")


def compose_rt(R: Array, t: Array) -> Array:
    """``R: (..., 3, 3)`` (any 3x3 block, e.g. scaled) and ``t: (..., 3)`` -> ``T: (..., 4, 4)``
    with last row ``[0, 0, 0, 1]`` (batch dimensions broadcast)."""
    ref = torch_target(R, t)
    R, t = as_backend_array(R, "R", ref), as_backend_array(t, "t", ref)
    check_trailing_shape(R, "R", (3, 3))
    check_trailing_shape(t, "t", (3,))
    if ref is None:
        batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
        top = np.concatenate(
            [np.broadcast_to(R, (*batch, 3, 3)), np.broadcast_to(t, (*batch, 3))[..., None]], -1
        )
        bottom = np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0], dtype=top.dtype), (*batch, 1, 4))
        return np.concatenate([top, bottom], axis=-2)
    batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    top = torch.cat([R.expand(*batch, 3, 3), t.expand(*batch, 3)[..., None]], dim=-1)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=top.dtype, device=top.device).expand(*batch, 1, 4)
    return torch.cat([top, bottom], dim=-2)


def decompose_rt(T: Array) -> tuple[Array, Array]:
    """``T: (..., 4, 4)`` or ``(..., 3, 4)`` -> ``(R: (..., 3, 3), t: (..., 3))`` (copies of the
    blocks; any scale in the 3x3 block is kept, see :func:`pose_from_srt` to remove it)."""
    ref = torch_target(T)
    T = as_backend_array(T, "T", ref)
    if T.ndim < 2 or tuple(T.shape[-2:]) not in ((4, 4), (3, 4)):
        raise ValueError(f"T must have shape (..., 4, 4) or (..., 3, 4), got {tuple(T.shape)}")
    R, t = T[..., :3, :3], T[..., :3, 3]
    if ref is None:
        return R.copy(), t.copy()
    return R.clone(), t.clone()


def srt_from_pose(R: Array, t: Array, s: Array) -> tuple[Array, Array]:
    """Pose -> NOCS result-file form (``gt_RTs`` / ``pred_RTs`` and ``*_scales``).

    ``R: (..., 3, 3)``, ``t: (..., 3)``, ``s: (..., 3)`` absolute box size (metres) ->
    ``(RT: (..., 4, 4), scales: (..., 3))`` where the rotation block of ``RT`` is
    ``nocs_scale * R``, ``nocs_scale = ||s||`` (box diagonal) and ``scales = s / nocs_scale``.
    """
    ref = torch_target(R, t, s)
    R, t, s = as_backend_array(R, "R", ref), as_backend_array(t, "t", ref), as_backend_array(s, "s", ref)
    check_trailing_shape(R, "R", (3, 3))
    check_trailing_shape(t, "t", (3,))
    check_trailing_shape(s, "s", (3,))
    if ref is None:
        diag = np.linalg.norm(s, axis=-1)
    else:
        diag = torch.linalg.vector_norm(s, dim=-1)
    if _any(diag <= 0):
        raise ValueError("s must have a non-zero box diagonal ||s||")
    return compose_rt(diag[..., None, None] * R, t), s / diag[..., None]


def pose_from_srt(RT: Array, scales: Array) -> tuple[Array, Array, Array]:
    """NOCS result-file form -> pose (inverse of :func:`srt_from_pose`).

    ``RT: (..., 4, 4)`` or ``(..., 3, 4)`` with rotation block ``scale * R``;
    ``scales: (..., 3)`` normalised extents -> ``(R: (..., 3, 3), t: (..., 3),
    size: (..., 3))`` with ``scale = cbrt(det(RT[:3, :3]))``, ``R = RT[:3, :3] / scale``,
    ``size = scales * scale`` (DESIGN.md §8). Raises ValueError if ``det <= 0``.
    """
    ref = torch_target(RT, scales)
    RT, scales = as_backend_array(RT, "RT", ref), as_backend_array(scales, "scales", ref)
    if RT.ndim < 2 or tuple(RT.shape[-2:]) not in ((4, 4), (3, 4)):
        raise ValueError(f"RT must have shape (..., 4, 4) or (..., 3, 4), got {tuple(RT.shape)}")
    check_trailing_shape(scales, "scales", (3,))
    M, t = RT[..., :3, :3], RT[..., :3, 3]
    if ref is None:
        det = np.linalg.det(M)
        if np.any(~(det > 0)):
            raise ValueError("RT must have a rotation block with positive determinant")
        scale = np.cbrt(det)
        return M / scale[..., None, None], t.copy(), scales * scale[..., None]
    det = torch.linalg.det(M)
    if bool((~(det > 0)).any()):
        raise ValueError("RT must have a rotation block with positive determinant")
    scale = det.pow(1.0 / 3.0)
    return M / scale[..., None, None], t.clone(), scales * scale[..., None]
