"""Input checks shared by the whole package: numeric arrays, rotations, poses, point clouds.

Every check raises ``ValueError`` whose message starts with the name of the argument it checks
(``name``), so an error always says which input is wrong. What counts as a rotation is defined
once, by :func:`catre.geometry.rotations.is_rotation`; :func:`check_rotations` raises on it with
the package tolerance :data:`ROTATION_ATOL`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .geometry.rotations import as_float_array, check_trailing_shape, is_rotation

__all__ = [
    "MAX_DISTANCE",
    "MAX_SIZE",
    "MIN_SIZE",
    "ROTATION_ATOL",
    "as_finite_array",
    "as_real_array",
    "as_whole_array",
    "check_id",
    "check_model_points",
    "check_points",
    "check_pose",
    "check_rotations",
    "check_vec3",
]

#: Tolerance on ``max|R R^T - I|`` for rotations given to catre (stored ones are often float32).
ROTATION_ATOL = 1e-3
#: Plausible object sizes (box sides, metres) and distances from the camera (metres). Inputs
#: outside are refused: they are almost always millimetres given as metres, or garbage.
MIN_SIZE, MAX_SIZE = 1e-3, 5.0
MAX_DISTANCE = 20.0


def _as_float64(x: Any, name: str) -> np.ndarray:
    # Only real numbers: bools, complex numbers (whose imaginary part a cast would drop), strings,
    # objects and structured records are refused rather than converted.
    if isinstance(x, torch.Tensor):
        if x.is_complex() or x.dtype == torch.bool:
            raise ValueError(f"{name} must hold real numbers, got a {x.dtype} tensor")
        x = x.detach().cpu()
        x = (x.float() if x.is_floating_point() else x).numpy()  # numpy has no bf16
    try:
        a = np.asarray(x)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array, got {type(x).__name__}: {exc}") from exc
    if a.dtype.kind not in "iuf":
        raise ValueError(f"{name} must hold real numbers (int or float), got dtype {a.dtype}")
    return a.astype(np.float64, copy=False)


def as_real_array(x: Any, name: str) -> np.ndarray:
    """``x`` (numpy array, torch tensor or nested sequence, any shape ``(...)``) -> ``(...)`` float64,
    NaN / inf kept (for file readers that report them per object).

    Raises:
        ValueError: naming ``name``, when ``x`` holds bools, complex numbers, strings or objects,
            or is ragged.
    """
    return _as_float64(x, name)


def as_finite_array(x: Any, name: str) -> np.ndarray:
    """``x`` (numpy array, torch tensor or nested sequence, any shape ``(...)``) -> ``(...)`` float64.

    Raises:
        ValueError: naming ``name``, when ``x`` is not numeric (or ragged) or holds NaN / inf.
    """
    a = _as_float64(x, name)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf")
    return a


def check_rotations(R: Any, name: str = "R") -> None:
    """Raise unless every matrix of ``R: (3, 3)`` or ``(..., 3, 3)`` is a rotation.

    A rotation is orthonormal within :data:`ROTATION_ATOL` with a positive determinant
    (:func:`~catre.geometry.rotations.is_rotation`); NaN / inf entries fail.

    Raises:
        ValueError: naming ``name``, for a shape not ending in ``(3, 3)`` or any non-rotation;
            for a batch the message lists the bad batch items (the first 10).
    """
    Rf = as_float_array(R, name)
    check_trailing_shape(Rf, name, (3, 3))
    ok = is_rotation(Rf, atol=ROTATION_ATOL)
    if np.all(ok):
        return
    msg = f"{name} is not a rotation matrix (orthonormal within {ROTATION_ATOL:g}, det +1)"
    if Rf.ndim == 2:
        raise ValueError(msg)
    bad = np.argwhere(~ok)
    items = bad[:, 0].tolist() if Rf.ndim == 3 else [tuple(i) for i in bad.tolist()]
    more = f" and {len(bad) - 10} more" if len(bad) > 10 else ""
    raise ValueError(f"{msg} for batch item(s) {items[:10]}{more}")


def check_pose(R: Any, t: Any, s: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """Validate one pose or a batch of B poses (rotation, translation, box size).

    Args:
        R: ``(3, 3)`` or ``(B, 3, 3)`` rotations (:func:`check_rotations`), B >= 1.
        t: ``(3,)`` or ``(B, 3)`` translations.
        s: ``(3,)`` or ``(B, 3)`` box side lengths, all positive.

    Returns:
        ``(R (B, 3, 3), t (B, 3), s (B, 3), single)``, float64, with ``B = 1`` and
        ``single = True`` when ``R`` was one ``(3, 3)`` matrix.

    Raises:
        ValueError: naming ``R``, ``t`` or ``s``: non-numeric, NaN/inf, shapes that do not match,
            an empty batch, a non-rotation, a non-positive size, a size outside
            [:data:`MIN_SIZE`, :data:`MAX_SIZE`] or a translation farther than
            :data:`MAX_DISTANCE` (all in metres).
    """
    R, t, s = as_finite_array(R, "R"), as_finite_array(t, "t"), as_finite_array(s, "s")
    single = R.ndim == 2
    if single:
        R, t, s = R[None], t[None] if t.ndim == 1 else t, s[None] if s.ndim == 1 else s
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"R must have shape (3, 3) or (B, 3, 3), got {R.shape}")
    B = len(R)
    if B == 0:
        raise ValueError("R is an empty batch")
    if t.shape != (B, 3):
        want = "(3,)" if single else f"(B, 3) = ({B}, 3), one row per rotation in R"
        raise ValueError(f"t must have shape {want}, got {t.shape}")
    if s.shape != (B, 3):
        want = "(3,)" if single else f"(B, 3) = ({B}, 3), one row per rotation in R"
        raise ValueError(f"s must have shape {want}, got {s.shape}")
    check_rotations(R, "R")
    bad = np.flatnonzero((s <= 0).any(axis=1))
    if len(bad):
        raise ValueError(
            f"s must be positive box side lengths; non-positive for batch item(s) {bad[:10].tolist()}"
        )
    bad = np.flatnonzero(((s < MIN_SIZE) | (s > MAX_SIZE)).any(axis=1))
    if len(bad):
        raise ValueError(
            f"s must be box sides between {MIN_SIZE:g} and {MAX_SIZE:g} m (metres, not millimetres); "
            f"batch item(s) {bad[:10].tolist()} have {s[bad[0]].tolist()}"
        )
    bad = np.flatnonzero(np.linalg.norm(t, axis=1) > MAX_DISTANCE)
    if len(bad):
        raise ValueError(
            f"t must lie within {MAX_DISTANCE:g} m of the camera (metres, not millimetres); "
            f"batch item(s) {bad[:10].tolist()} are at {np.linalg.norm(t[bad[0]]):.4g} m"
        )
    return R, t, s, single


def check_points(points: Any, name: str = "points") -> np.ndarray:
    """``points: (N, 3)`` (N may be 0) -> the same points as a numpy array, dtype kept.

    Raises:
        ValueError: naming ``name``, for a non-numeric array, another shape, or NaN / inf.
    """
    p = np.asarray(points)
    if p.dtype.kind not in "biuf":
        raise ValueError(f"{name} must be a numeric array, got dtype {p.dtype}")
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} contains NaN or inf")
    return p


def check_vec3(x: Any, name: str) -> np.ndarray:
    """``x: (3,)`` (array, tensor or sequence) -> ``(3,)`` float64.

    Raises:
        ValueError: naming ``name``, for non-numeric input, another shape, or NaN / inf.
    """
    v = _as_float64(x, name)
    if v.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} contains NaN or inf")
    return v


def check_device(device: str | torch.device, name: str = "device") -> torch.device:
    """``torch.device(device)`` with a ``ValueError`` naming the argument for a bad string or for
    a CUDA device on a machine without CUDA."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"{name} must be 'cpu', 'cuda' or 'cuda:N', got {device!r} ({exc})") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{name}={str(device)!r} was requested but CUDA is not available (use 'cpu')")
    return dev


def check_count(value: Any, name: str, minimum: int = 1) -> int:
    """A whole number ``>= minimum`` (bools refused), else a ``ValueError`` naming ``name``."""
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    if not ok or value < minimum:
        raise ValueError(f"{name} must be a whole number >= {minimum}, got {value!r}")
    return int(value)


def as_whole_array(x: Any, name: str) -> np.ndarray:
    """``x`` (ids: ``(...)`` integers, or floats that are whole numbers such as JSON's ``1.0``) as
    ``(...)`` int64; a ``ValueError`` naming ``name`` for fractions (never truncated), inf / NaN,
    bools, strings or values beyond int64."""
    a = np.asarray(x)
    whole = a.dtype.kind in "iu" or (
        a.dtype.kind == "f" and bool(np.all(np.isfinite(a))) and bool(np.all(a == np.round(a)))
    )
    if not whole or (a.size and np.abs(a.astype(np.float64)).max() > 2**62):
        if a.ndim == 0:
            raise ValueError(f"{name} must be a whole number, got {a.tolist()!r}")
        raise ValueError(f"{name} must hold whole numbers, got {a.tolist()[:10]} ({a.dtype})")
    return a.astype(np.int64)


def check_id(value: Any, name: str) -> int:
    """One integer id from a file (JSON ``1`` or ``1.0``): :func:`as_whole_array` of a scalar."""
    if not np.isscalar(value) and not isinstance(value, np.generic):
        raise ValueError(f"{name} must be a whole number, got {value!r}")
    return int(as_whole_array(value, name))


def check_model_points(model_points: Any, B: int, min_points: int = 8, name: str = "prior") -> np.ndarray:
    """Instance-level model points ``(M, 3)`` / ``(B, M, 3)`` (metres, model frame) checked and
    returned as ``(B, M, 3)`` float64 (one model broadcast to the B objects).

    Raises:
        ValueError: naming ``name``: NaN/inf, a wrong shape, fewer than ``min_points`` (distinct) points,
            coordinates beyond :data:`MAX_DISTANCE` or a box side outside [:data:`MIN_SIZE`,
            :data:`MAX_SIZE`] (not metres, or a degenerate model).
    """
    m = as_finite_array(model_points, name)
    m = m[None] if m.ndim == 2 else m
    if m.ndim != 3 or m.shape[-1] != 3:
        raise ValueError(f"{name} (model points) must have shape (M, 3) or (B, M, 3), got {m.shape}")
    if m.shape[1] < min_points:
        n = m.shape[1]
        raise ValueError(f"{name} has {n} model point(s) per object; at least {min_points} are needed")
    distinct = [len(np.unique(mb, axis=0)) for mb in m]  # repeated points are no shape
    few = [b for b, n in enumerate(distinct) if n < min_points]
    if few:
        raise ValueError(
            f"{name}: model {few[0]} has {distinct[few[0]]} distinct point(s) (of {m.shape[1]}); at "
            f"least {min_points} distinct points are needed"
        )
    if np.abs(m).max() > MAX_DISTANCE:
        far = np.abs(m).max()
        raise ValueError(f"{name}: model points reach {far:.4g} m from the model origin: give them in metres")
    sides = np.ptp(m, axis=1)  # (B, 3): the model's box
    bad = np.flatnonzero(np.any((sides < MIN_SIZE) | (sides > MAX_SIZE), axis=1))
    if len(bad):
        side = [round(float(v), 6) for v in sides[bad[0]]]
        raise ValueError(
            f"{name}: the box of model {int(bad[0])} has sides {side} m; each must be between "
            f"{MIN_SIZE:g} and {MAX_SIZE:g} m (a degenerate model, or not metres)"
        )
    if len(m) == 1 and B > 1:
        m = np.broadcast_to(m, (B, *m.shape[1:]))
    return np.asarray(m, dtype=np.float64)
