"""Pose errors and the instance-level point metrics ADD, ADD-S and the AUC of ADD(-S).

Lengths are in whatever unit the inputs use (metres in catre; the BOP files use mm), except the
``*_cm`` helpers, which take metres. Rotation errors come from :mod:`catre.geometry`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.rotations import check_trailing_shape, geodesic_angle
from ..geometry.symmetry import symmetric_angle
from ..geometry.transforms import object_to_camera

__all__ = [
    "PoseErrors",
    "add",
    "add_accuracy",
    "add_summary",
    "adds",
    "auc_add",
    "pose_accuracy",
    "pose_errors",
    "rotation_error_deg",
    "translation_error_cm",
]


def rotation_error_deg(
    R_est: np.ndarray, R_gt: np.ndarray, symmetric: bool | np.ndarray = False
) -> np.ndarray:
    """Rotation error in degrees: ``R_est, R_gt: (..., 3, 3)``, ``symmetric: bool`` or ``(...)``
    -> ``(...)``. Symmetric entries (y-symmetric objects) use the angle between the y axes."""
    full = np.degrees(geodesic_angle(R_est, R_gt))
    sym = np.asarray(symmetric, dtype=bool)
    if not sym.any():
        return full
    return np.where(sym, np.degrees(symmetric_angle(R_est, R_gt)), full)


def translation_error_cm(t_est: np.ndarray, t_gt: np.ndarray) -> np.ndarray:
    """Euclidean translation error in cm of ``t_est, t_gt: (..., 3)`` metres -> ``(...)``."""
    t_est, t_gt = np.asarray(t_est, dtype=np.float64), np.asarray(t_gt, dtype=np.float64)
    check_trailing_shape(t_est, "t_est", (3,))
    check_trailing_shape(t_gt, "t_gt", (3,))
    return 100.0 * np.linalg.norm(t_est - t_gt, axis=-1)


def pose_accuracy(rot_err_deg: np.ndarray, trans_err_cm: np.ndarray, deg: float, cm: float) -> float:
    """Percentage of objects within ``deg`` degrees and ``cm`` cm (both inclusive), e.g. 5°2cm.

    ``rot_err_deg, trans_err_cm: (N,)`` (or any equal shapes) per-object errors; NaN counts as a
    failure. Empty input or negative thresholds raise ValueError.
    """
    r = np.asarray(rot_err_deg, dtype=np.float64)
    t = np.asarray(trans_err_cm, dtype=np.float64)
    if r.shape != t.shape:
        raise ValueError(f"rot_err_deg {r.shape} and trans_err_cm {t.shape} must have the same shape")
    if r.size == 0:
        raise ValueError("rot_err_deg must not be empty")
    if not deg >= 0:
        raise ValueError(f"deg must be >= 0, got {deg}")
    if not cm >= 0:
        raise ValueError(f"cm must be >= 0, got {cm}")
    return 100.0 * float(np.mean((r <= deg) & (t <= cm)))


@dataclass
class PoseErrors:
    """Errors of a batch of poses (all arrays share the leading shape ``(...)``).

    Attributes:
        rot_deg: (...) rotation error, degrees (y-axis angle for symmetric entries).
        trans_cm: (...) translation error, cm.
        trans_axis_cm: (..., 3) absolute translation error per camera axis, cm.
        axis_deg: (..., 3) angle between the estimated and true object x, y, z axes, degrees.
    """

    rot_deg: np.ndarray
    trans_cm: np.ndarray
    trans_axis_cm: np.ndarray
    axis_deg: np.ndarray


def pose_errors(
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    symmetric: bool | np.ndarray = False,
) -> PoseErrors:
    """All pose errors of ``R_*: (..., 3, 3)``, ``t_*: (..., 3)`` metres (see :class:`PoseErrors`)."""
    R_est, R_gt = np.asarray(R_est, dtype=np.float64), np.asarray(R_gt, dtype=np.float64)
    check_trailing_shape(R_est, "R_est", (3, 3))
    check_trailing_shape(R_gt, "R_gt", (3, 3))
    cos = np.clip(np.sum(R_est * R_gt, axis=-2), -1.0, 1.0)  # column-wise dot products
    return PoseErrors(
        rot_deg=rotation_error_deg(R_est, R_gt, symmetric),
        trans_cm=translation_error_cm(t_est, t_gt),
        trans_axis_cm=100.0 * np.abs(np.asarray(t_est, np.float64) - np.asarray(t_gt, np.float64)),
        axis_deg=np.degrees(np.arccos(cos)),
    )


def _model_points(pts: np.ndarray) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"pts must have shape (N, 3) with N >= 1, got {pts.shape}")
    return pts


def add(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, pts: np.ndarray) -> float:
    """ADD: mean distance between the model points ``pts: (N, 3)`` under both poses
    (``R: (3, 3)``, ``t: (3,)``), in the unit of ``pts`` and ``t``."""
    pts = _model_points(pts)
    e = object_to_camera(pts, R_est, t_est) - object_to_camera(pts, R_gt, t_gt)
    return float(np.linalg.norm(e, axis=1).mean())


def adds(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, pts: np.ndarray) -> float:
    """ADD-S: mean over the gt-posed points of the distance to the nearest estimate-posed point
    (BOP's ``adi``: the tree is built on the estimate). ``pts: (N, 3)``; shapes as :func:`add`."""
    pts = _model_points(pts)
    est = object_to_camera(pts, R_est, t_est)
    gt = object_to_camera(pts, R_gt, t_gt)
    dists, _ = cKDTree(est).query(gt, k=1)
    return float(np.mean(dists))


def add_accuracy(errors: np.ndarray, diameter: float | np.ndarray, frac: float = 0.1) -> float:
    """Fraction of ADD(-S) ``errors: (N,)`` below ``frac * diameter`` (scalar or ``(N,)``).

    NaN errors (missing estimates) count as failures. Empty input raises ValueError.
    """
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if e.size == 0:
        raise ValueError("errors must not be empty")
    d = np.asarray(diameter, dtype=np.float64)
    if np.any(d <= 0) or not np.all(np.isfinite(d)):
        raise ValueError(f"diameter must be positive and finite, got {diameter!r}")
    return float(np.mean(np.nan_to_num(e, nan=np.inf) < frac * d))


def add_summary(
    errors_mm: np.ndarray, diameters_mm: np.ndarray, auc_max_mm: float = 100.0
) -> dict[str, float]:
    """The instance-level figures of a set of gt instances, pooled over all of them.

    Args:
        errors_mm: (N,) ADD(-S) errors in mm; inf / NaN for a gt without an estimate.
        diameters_mm: (N,) each gt's model diameter in mm.
        auc_max_mm: the AUC curve's end (10 cm, as in YCB-V).

    Returns:
        ``add_01d`` (% below 0.1 x diameter), ``auc`` (% area, :func:`auc_add`), ``median_mm``
        (over the gts with an estimate; NaN if none), ``n_gt`` and ``n_missing``. Pooling the
        errors of several groups gives the same figures as weighting each group's by its ``n_gt``.
    """
    err = np.asarray(errors_mm, dtype=np.float64).reshape(-1)
    dia = np.asarray(diameters_mm, dtype=np.float64).reshape(-1)
    if err.shape != dia.shape:
        raise ValueError(f"errors_mm {err.shape} and diameters_mm {dia.shape} must have one entry per gt")
    found = np.isfinite(err)
    return {
        "add_01d": 100.0 * add_accuracy(err, dia, 0.1),
        "auc": 100.0 * auc_add(err, max_threshold=auc_max_mm),
        "median_mm": float(np.median(err[found])) if found.any() else math.nan,
        "n_gt": float(err.size),
        "n_missing": float(np.sum(~found)),
    }


def auc_add(errors: np.ndarray, max_threshold: float = 0.10, steps: int | None = None) -> float:
    """Area under the accuracy-vs-threshold curve of ADD(-S), thresholds 0..``max_threshold``
    (YCB-V / PoseCNN style), normalised to [0, 1].

    Args:
        errors: (N,) ADD(-S) errors (metres for the default 0.10 m); NaN/inf = failure.
        max_threshold: the curve's end.
        steps: None for the exact area (PoseCNN's ``VOCap``: the accuracy curve is a step
            function, its mean height is ``mean(max(0, 1 - e / max_threshold))``); an int for
            the mean accuracy ``mean(e <= t)`` over ``steps`` thresholds ``linspace(0, max, steps)``.
    """
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if e.size == 0:
        raise ValueError("errors must not be empty")
    if not max_threshold > 0:
        raise ValueError(f"max_threshold must be positive, got {max_threshold}")
    e = np.nan_to_num(e, nan=np.inf)
    if steps is None:
        return float(np.mean(np.clip(1.0 - e / max_threshold, 0.0, 1.0)))
    if steps < 2:
        raise ValueError(f"steps must be >= 2, got {steps}")
    th = np.linspace(0.0, max_threshold, int(steps))
    return float(np.mean(e[None, :] <= th[:, None]))
