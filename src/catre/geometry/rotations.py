"""Rotation representations and utilities.

Conventions: rotations are ``(..., 3, 3)`` matrices acting on column vectors
(``x_cam = R @ x_obj``); angles are radians. Functions without suffix work on numpy
arrays; ``*_torch`` variants work on ``torch.Tensor`` (differentiable, any device) and
``*_np`` variants are numpy twins of torch-first functions. The 6D representation is the
one of Zhou et al. (CVPR 2019) as used by CATRE: ``d6 = [a, b]`` with ``a`` the first and
``b`` the second column of the rotation (before Gram-Schmidt). Numpy functions also
accept tensors (converted with ``.detach().cpu()``) and always return numpy arrays.

scipy's :class:`~scipy.spatial.transform.Rotation` does the conversions; its batch is
one-dimensional, so inputs are flattened to ``(-1, 3, 3)`` and reshaped back.
"""

from __future__ import annotations

import warnings
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial.transform import Rotation

__all__ = [
    "as_float_array",
    "as_float_tensor",
    "axis_angle_to_matrix",
    "check_trailing_shape",
    "euler_to_matrix",
    "geodesic_angle",
    "geodesic_angle_torch",
    "is_rotation",
    "matrix_to_axis_angle",
    "matrix_to_euler",
    "matrix_to_rot6d",
    "matrix_to_rot6d_np",
    "mean_rotation",
    "mean_rotation_torch",
    "perturb_rotation",
    "project_to_so3",
    "random_rotation",
    "rot6d_to_matrix",
    "rot6d_to_matrix_np",
    "rotation_about_axis",
]

_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


# ----------------------------------------------------------------------------- checks
def _shape_str(tail: tuple[int, ...]) -> str:
    return "(..., " + ", ".join(str(d) for d in tail) + ")"


def check_trailing_shape(x: np.ndarray | torch.Tensor, name: str, tail: tuple[int, ...]) -> None:
    """Raise ValueError naming ``name`` unless ``x: (..., *tail)``, i.e. its shape ends with ``tail``.

    E.g. ``tail=(3, 3)`` accepts ``(3, 3)`` and ``(B, 3, 3)``; numpy arrays and tensors alike.
    """
    shape = tuple(x.shape)
    if len(shape) < len(tail) or shape[len(shape) - len(tail) :] != tail:
        raise ValueError(f"{name} must have shape {_shape_str(tail)}, got {shape}")


def as_float_array(x: object, name: str) -> np.ndarray:
    """``x`` (array, tensor or nested sequence, any shape ``(...)``) as a floating numpy array ``(...)``.

    Floating dtypes are kept, anything else becomes float64; tensors are detached and moved to
    the CPU. Values are not checked (NaN stays NaN). ValueError naming ``name`` for ragged or
    non-numeric input.
    """
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        arr = np.asarray(x)
    except Exception as exc:  # ragged lists etc.
        raise ValueError(f"{name} could not be converted to an array: {exc}") from exc
    if arr.dtype == object:
        raise ValueError(f"{name} could not be converted to a numeric array")
    if not np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float64)
    return arr


def as_float_tensor(x: object, name: str) -> torch.Tensor:
    """``x`` (tensor, array or nested sequence, any shape ``(...)``) as a floating tensor ``(...)``.

    Floating tensors are returned as they are (same device and dtype); others are cast to the
    default dtype. ValueError naming ``name`` when ``x`` cannot be converted.
    """
    if not isinstance(x, torch.Tensor):
        try:
            x = torch.as_tensor(np.asarray(x))
        except Exception as exc:
            raise ValueError(f"{name} could not be converted to a tensor: {exc}") from exc
    if not torch.is_floating_point(x):
        x = x.to(torch.get_default_dtype())
    return x


def _rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    """``rv: (M, 3)`` -> ``(M, 3, 3)``; also for ``M == 0`` (scipy rejects empty input)."""
    if rv.shape[0] == 0:
        return np.zeros((0, 3, 3), dtype=rv.dtype)
    return Rotation.from_rotvec(rv).as_matrix()


def _check_finite_np(x: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} contains non-finite values")


def _check_rotation_np(R: np.ndarray, name: str, atol: float = 1e-4) -> None:
    """Raise ValueError unless every matrix in ``R: (..., 3, 3)`` is a rotation."""
    ok = is_rotation(R, atol=atol)
    if not np.all(ok):
        bad = int(np.size(ok) - np.count_nonzero(ok))
        raise ValueError(
            f"{name} is not a rotation matrix (det +1, orthonormal within {atol}) in {bad} case(s)"
        )


# ----------------------------------------------------------------------------- 6D
def rot6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """6D representation -> rotation matrix (torch, differentiable).

    ``d6: (..., 6) = [a (3), b (3)]`` -> ``R: (..., 3, 3)`` with columns ``x, y, z``:
    ``x = normalize(a)``, ``z = normalize(cross(x, b))``, ``y = cross(z, x)``.
    Degenerate inputs (``a = 0`` or ``b`` parallel to ``a``) give a non-rotation (zero
    columns) rather than an error because this runs inside the network forward pass.
    """
    d6 = as_float_tensor(d6, "d6")
    check_trailing_shape(d6, "d6", (6,))
    a, b = d6[..., :3], d6[..., 3:]
    x = F.normalize(a, dim=-1)
    z = F.normalize(torch.linalg.cross(x, b, dim=-1), dim=-1)
    y = torch.linalg.cross(z, x, dim=-1)
    return torch.stack([x, y, z], dim=-1)


def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix -> 6D representation (torch): ``R: (..., 3, 3)`` -> ``(..., 6)``.

    Returns ``[R[..., :, 0], R[..., :, 1]]`` (first two columns), so that
    ``rot6d_to_matrix(matrix_to_rot6d(R)) == R`` for rotations.
    """
    R = as_float_tensor(R, "R")
    check_trailing_shape(R, "R", (3, 3))
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def rot6d_to_matrix_np(d6: np.ndarray) -> np.ndarray:
    """Numpy twin of :func:`rot6d_to_matrix`: ``d6: (..., 6)`` -> ``R: (..., 3, 3)``.

    Raises ValueError for degenerate inputs (``|a| = 0`` or ``b`` parallel to ``a``).
    """
    d6 = as_float_array(d6, "d6")
    check_trailing_shape(d6, "d6", (6,))
    a, b = d6[..., :3], d6[..., 3:]
    na = np.linalg.norm(a, axis=-1, keepdims=True)
    if np.any(na <= 1e-12):
        raise ValueError("d6 has a zero first column a = d6[..., :3]")
    x = a / na
    c = np.cross(x, b)
    nc = np.linalg.norm(c, axis=-1, keepdims=True)
    if np.any(nc <= 1e-12):
        raise ValueError("d6 has its second column b = d6[..., 3:] parallel to (or zero like) the first")
    z = c / nc
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)


def matrix_to_rot6d_np(R: np.ndarray) -> np.ndarray:
    """Numpy twin of :func:`matrix_to_rot6d`: ``R: (..., 3, 3)`` -> ``(..., 6)``."""
    R = as_float_array(R, "R")
    check_trailing_shape(R, "R", (3, 3))
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


# ----------------------------------------------------------------------------- angles
def geodesic_angle(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Angle of ``R1 @ R2^T`` in radians, in ``[0, pi]`` (numpy).

    ``R1, R2: (..., 3, 3)`` (broadcast) -> ``(...)``. Computed as
    ``atan2(|vee(M - M^T)| / 2, (trace(M) - 1) / 2)`` with both parts clamped to
    ``[-1, 1]``; equal to ``arccos(clip((trace - 1) / 2))`` for rotations but accurate
    near 0 and pi.
    """
    R1 = as_float_array(R1, "R1")
    R2 = as_float_array(R2, "R2")
    check_trailing_shape(R1, "R1", (3, 3))
    check_trailing_shape(R2, "R2", (3, 3))
    M = R1 @ np.swapaxes(R2, -1, -2)
    cos = np.clip((np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    v = np.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1)
    sin = np.clip(np.linalg.norm(v, axis=-1) / 2.0, 0.0, 1.0)
    return np.arctan2(sin, cos)


def geodesic_angle_torch(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Torch variant of :func:`geodesic_angle`: ``R1, R2: (..., 3, 3)`` -> ``(...)`` radians.

    Uses the clamped ``atan2`` form, so the value is accurate near 0 and pi and the
    gradient stays finite even at ``R1 == R2`` (where ``arccos`` has an infinite slope).
    """
    R1 = as_float_tensor(R1, "R1")
    R2 = as_float_tensor(R2, "R2").to(R1)
    check_trailing_shape(R1, "R1", (3, 3))
    check_trailing_shape(R2, "R2", (3, 3))
    M = R1 @ R2.transpose(-1, -2)
    cos = ((M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    v = torch.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1
    )
    sin = (torch.linalg.vector_norm(v, dim=-1) / 2.0).clamp(0.0, 1.0)
    return torch.atan2(sin, cos)


# ----------------------------------------------------------------------------- sampling
def random_rotation(n: int | None = None, rng: np.random.Generator | int | None = None) -> np.ndarray:
    """Rotations uniform on SO(3): ``(3, 3)`` if ``n is None`` else ``(n, 3, 3)``.

    ``rng``: a numpy Generator, a seed, or None (fresh entropy).
    """
    if n is not None and (not isinstance(n, int | np.integer) or isinstance(n, bool) or n < 0):
        raise ValueError(f"n must be None or a non-negative int, got {n!r}")
    rng = np.random.default_rng(rng)
    if n == 0:
        return np.zeros((0, 3, 3))
    return Rotation.random(None if n is None else int(n), random_state=rng).as_matrix()


def _unit_axis(axis: np.ndarray | str, name: str = "axis") -> np.ndarray:
    if isinstance(axis, str):
        if axis.lower() not in _AXES:
            raise ValueError(f"{name} must be 'x', 'y', 'z' or a 3-vector, got {axis!r}")
        return np.asarray(_AXES[axis.lower()])
    a = as_float_array(axis, name)
    check_trailing_shape(a, name, (3,))
    _check_finite_np(a, name)
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    if np.any(n <= 1e-12):
        raise ValueError(f"{name} contains a zero vector")
    return a / n


def axis_angle_to_matrix(axis: np.ndarray | str, angle: np.ndarray | float) -> np.ndarray:
    """Rotation by ``angle`` (radians) about ``axis`` (right-hand rule).

    ``axis: (..., 3)`` (any non-zero length, normalised here) or ``'x'|'y'|'z'``;
    ``angle: (...)`` or scalar; both broadcast -> ``(..., 3, 3)``.
    """
    u = _unit_axis(axis, "axis")
    ang = as_float_array(angle, "angle")
    _check_finite_np(ang, "angle")
    try:
        rotvec = u * ang[..., None]
    except ValueError as exc:
        raise ValueError(f"axis {u.shape} and angle {ang.shape} do not broadcast") from exc
    batch = rotvec.shape[:-1]
    R = _rotvec_to_matrix(rotvec.reshape(-1, 3))
    return R.reshape(*batch, 3, 3)


def rotation_about_axis(axis: np.ndarray | str, angle: np.ndarray | float) -> np.ndarray:
    """Alias of :func:`axis_angle_to_matrix`: ``axis`` ``'x'|'y'|'z'`` or ``(..., 3)``,
    ``angle: (...)`` radians -> ``(..., 3, 3)``."""
    return axis_angle_to_matrix(axis, angle)


def matrix_to_axis_angle(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation -> (unit axis ``(..., 3)``, angle ``(...)`` in ``[0, pi]``).

    ``R: (..., 3, 3)`` must be a rotation (ValueError otherwise). For the identity the
    axis is arbitrary and returned as ``[1, 0, 0]``.
    """
    R = as_float_array(R, "R")
    check_trailing_shape(R, "R", (3, 3))
    _check_rotation_np(R, "R")
    batch = R.shape[:-2]
    rv = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec()
    ang = np.linalg.norm(rv, axis=-1)
    axis = np.tile(np.array([1.0, 0.0, 0.0]), (rv.shape[0], 1))
    nz = ang > 1e-12
    axis[nz] = rv[nz] / ang[nz, None]
    return axis.reshape(*batch, 3), ang.reshape(batch)


def euler_to_matrix(angles: np.ndarray, seq: str = "xyz", degrees: bool = False) -> np.ndarray:
    """Euler angles -> rotation: ``angles: (..., 3)`` -> ``(..., 3, 3)``.

    ``seq`` follows scipy: lowercase = extrinsic (fixed axes, e.g. ``"xyz"`` means
    ``Rz @ Ry @ Rx``), uppercase = intrinsic. Radians unless ``degrees=True``.
    """
    a = as_float_array(angles, "angles")
    check_trailing_shape(a, "angles", (3,))
    _check_finite_np(a, "angles")
    batch = a.shape[:-1]
    try:
        R = Rotation.from_euler(seq, a.reshape(-1, 3), degrees=degrees).as_matrix()
    except ValueError as exc:
        raise ValueError(f"seq {seq!r} is not a valid Euler sequence: {exc}") from exc
    return R.reshape(*batch, 3, 3)


def matrix_to_euler(R: np.ndarray, seq: str = "xyz", degrees: bool = False) -> np.ndarray:
    """Rotation -> Euler angles (scipy conventions, see :func:`euler_to_matrix`).

    ``R: (..., 3, 3)`` (must be a rotation) -> ``(..., 3)``.
    """
    R = as_float_array(R, "R")
    check_trailing_shape(R, "R", (3, 3))
    _check_rotation_np(R, "R")
    batch = R.shape[:-2]
    try:
        with warnings.catch_warnings():
            # gimbal lock: scipy warns and sets the third angle to 0; still a valid answer
            warnings.simplefilter("ignore", UserWarning)
            e = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_euler(seq, degrees=degrees)
    except ValueError as exc:
        raise ValueError(f"seq {seq!r} is not a valid Euler sequence: {exc}") from exc
    return e.reshape(*batch, 3)


# ----------------------------------------------------------------------------- SO(3) checks
def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius norm) to each ``M: (..., 3, 3)`` -> ``(..., 3, 3)``.

    SVD ``M = U S V^T``, ``R = U diag(1, 1, det(U V^T)) V^T`` so that ``det R = +1``.
    """
    M = as_float_array(M, "M")
    check_trailing_shape(M, "M", (3, 3))
    _check_finite_np(M, "M")
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def mean_rotation(R: np.ndarray) -> np.ndarray:
    """Chordal mean of ``R: (D, ..., 3, 3)`` over its first axis -> ``(..., 3, 3)``: the rotation
    nearest (Frobenius norm) to the mean matrix (Hartley et al., IJCV 2013). A mean over rotations
    that contain a non-finite entry is all NaN, so a diverged estimate stays visible.
    """
    R = as_float_array(R, "R")
    check_trailing_shape(R, "R", (3, 3))
    if R.ndim < 3 or len(R) == 0:
        raise ValueError(f"R must have shape (D, ..., 3, 3) with D >= 1, got {R.shape}")
    M = R.mean(axis=0)
    out = np.full(M.shape, np.nan)
    ok = np.all(np.isfinite(M), axis=(-2, -1))
    if ok.any():
        out[ok] = project_to_so3(M[ok])
    return out


def mean_rotation_torch(R: torch.Tensor) -> torch.Tensor:
    """Torch twin of :func:`mean_rotation` on ``R``'s device: ``R: (D, ..., 3, 3)`` -> ``(..., 3, 3)``
    in ``R``'s dtype (mean and SVD in float64). Means with a non-finite entry are all NaN."""
    if R.ndim < 3 or R.shape[0] == 0 or R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (D, ..., 3, 3) with D >= 1, got {tuple(R.shape)}")
    M = R.double().mean(dim=0)
    ok = torch.isfinite(M).all(dim=-1).all(dim=-1)
    out = torch.full_like(M, float("nan"))
    if bool(ok.any()):
        U, _, Vt = torch.linalg.svd(M[ok])
        d = torch.sign(torch.linalg.det(U @ Vt))
        d = torch.where(d == 0, torch.ones_like(d), d)
        U = U.clone()
        U[..., :, 2] *= d[..., None]
        out[ok] = U @ Vt
    return out.to(R.dtype)


def is_rotation(R: np.ndarray, atol: float = 1e-6) -> np.ndarray:
    """Whether each ``R: (..., 3, 3)`` is a rotation -> bool array ``(...)``.

    The package's one definition (:func:`catre.checks.check_rotations` raises on it): True when
    ``max|R R^T - I| <= atol`` and ``det R > 0`` (orthonormality within ``atol`` already keeps
    ``|det R|`` within a few ``atol`` of 1, so only the sign is left to test). NaN or inf entries
    give False.
    """
    R = as_float_array(R, "R")
    check_trailing_shape(R, "R", (3, 3))
    if atol < 0:
        raise ValueError(f"atol must be >= 0, got {atol}")
    with np.errstate(invalid="ignore"):  # NaN/inf input: the comparisons below say False
        err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max(axis=(-2, -1))
        det = np.linalg.det(R)
    return np.asarray((err <= atol) & (det > 0))


def perturb_rotation(
    R: np.ndarray,
    angle_std: float | np.ndarray,
    rng: np.random.Generator | int | None = None,
    max_angle: float | None = None,
    mode: Literal["axis", "euler"] = "axis",
) -> np.ndarray:
    """Random rotation noise applied in the camera frame: ``R_noise @ R``.

    ``R: (..., 3, 3)``; ``angle_std`` (radians) scalar or ``(...)`` broadcastable to the
    batch. ``mode="axis"``: axis uniform on the sphere, angle ~ N(0, angle_std) clipped
    to ``[-max_angle, max_angle]`` (DESIGN.md §5 training init noise). ``mode="euler"``: three
    extrinsic xyz Euler angles, each ~ N(0, angle_std) and clipped to ``max_angle``
    (the gdrnpp/CATRE ``aug_poses_normal`` style). Returns ``(..., 3, 3)``.
    """
    R = as_float_array(R, "R")
    check_trailing_shape(R, "R", (3, 3))
    std = as_float_array(angle_std, "angle_std")
    if np.any(std < 0) or not np.all(np.isfinite(std)):
        raise ValueError(f"angle_std must be finite and >= 0, got {angle_std!r}")
    if max_angle is not None and not max_angle >= 0:
        raise ValueError(f"max_angle must be None or >= 0, got {max_angle!r}")
    if mode not in ("axis", "euler"):
        raise ValueError(f"mode must be 'axis' or 'euler', got {mode!r}")
    batch = R.shape[:-2]
    try:
        std = np.broadcast_to(std, batch)
    except ValueError as exc:
        raise ValueError(f"angle_std {std.shape} does not broadcast to the batch {batch} of R") from exc
    rng = np.random.default_rng(rng)
    cap = np.inf if max_angle is None else float(max_angle)
    if mode == "axis":
        axis = rng.normal(size=(*batch, 3))
        axis /= np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-12)
        ang = np.clip(rng.normal(size=batch) * std, -cap, cap)
        rotvec = (axis * ang[..., None]).reshape(-1, 3)
        noise = _rotvec_to_matrix(rotvec)
    else:
        eul = np.clip(rng.normal(size=(*batch, 3)) * std[..., None], -cap, cap).reshape(-1, 3)
        noise = Rotation.from_euler("xyz", eul).as_matrix() if eul.shape[0] else np.zeros((0, 3, 3))
    return noise.reshape(*batch, 3, 3).astype(R.dtype, copy=False) @ R
