"""The category-level NOCS protocol (DESIGN.md §7) with the corrected 3D IoU.

Agrees with the public reference evaluation that CATRE reports with (THU-DA-6D-Pose-Group/CATRE
``core/catre/engine/test_utils.py:compute_independent_mAP``, itself SPD's ``compute_mAP`` /
NOCS' ``compute_degree_cm_mAP`` with the 3D IoU corrected): the numbers are the same to
floating-point rounding of the final sums, and every threshold decision is the same, because
the arithmetic that feeds a decision is done in the same order and in the same dtypes as there
(the IoU is rounded to float32 before it is compared, rotation error is ``arccos`` of the clipped
trace, ...). For that reason this module does not use :func:`catre.geometry.geodesic_angle`
(a different, more accurate formula) for decisions.

The protocol, per class (NOCS ids 1..6) and image, then pooled over images:

1. Predictions are ordered by descending score (``np.argsort(scores)[::-1]``, so ties follow
   numpy's sort); 3D IoU of each prediction with each gt of the class: the axis-aligned boxes of
   the 8 transformed corners ``RT @ [+-scales/2, 1]``; for bottle, bowl, can, and mugs whose gt
   handle is not visible, the best of 20 rotations of the *prediction* about its own y axis.
2. Greedy matching per IoU threshold: each prediction in score order takes the unmatched gt of
   highest IoU if ``IoU > threshold`` (strict); IoU exactly equal to the threshold does not match.
3. Pose: only the predictions and gts that were matched at IoU 0.1 take part (as in the
   reference's ``use_matches_for_pose=True``); all their pairs are re-matched: each prediction
   in score order takes the first unmatched gt, in order of increasing ``degrees + cm``, whose
   errors are both ``<=`` the thresholds. The pose recall's denominator is therefore the number of
   gts *detected* at IoU 0.1, not all gts.
4. AP per class (VOC: precision made monotone, summed over recall steps) over all images, mean
   over the six classes. Degree thresholds get 360 ("any rotation") appended and cm thresholds
   100 ("any translation"): ``5deg`` is (5 deg, 100 cm) and ``2cm`` is (360 deg, 2 cm).

Classes without ground truth (the reference's behaviour, kept): with no predictions either the
class's AP is 0; with predictions its IoU AP is NaN (the reference divides 0 by 0 for the recall),
so the mean is NaN too; its pose APs are 0 (no prediction survives the IoU-0.1 filter). Every
class counts in the mean, so a test set that lacks a class gets a lower mean. Class ids outside
1..6 are ignored, as there.

A prediction whose pose is no pose (NaN/inf, ``det <= 0``, not a scaled rotation, a non-positive
size, a last row other than ``[0, 0, 0, 1]``) is refused, unless its file reports it as an init
that ``catre refine`` could not use and kept as given (``refine_reasons`` ``"bad_init"``,
:func:`catre.data.formats.results.bad_init_flags`): such a row is an unrefined detection, so it
counts at its score as a detection that matches no gt (a false positive, as a NaN box is in SPD's
code), and :attr:`NocsReport.n_unposed` counts it.

Variant ``"catre"`` (default) is CATRE's code; ``"spd"`` is SPD's ``lib/utils.py`` with the IoU
corrected. They differ only in the symmetric rotation error: CATRE does not clip the y-axis
cosine, so a cosine that rounds past +-1 gives NaN, which passes every degree threshold and sorts
last among candidates; SPD clips it (and scales radians by ``* 180 / pi`` instead of
``* (180 / pi)``).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..data.formats.results import bad_init_flags, pose_problem
from ..data.inits.sources import results_name
from ..geometry.boxes import BOX_CORNER_SIGNS
from ..geometry.symmetry import CATEGORIES, is_symmetric

__all__ = [
    "ANY_DEGREE",
    "ANY_SHIFT",
    "CURVE_DEGREE_THRESHOLDS",
    "CURVE_IOU_THRESHOLDS",
    "CURVE_SHIFT_THRESHOLDS",
    "DEFAULT_DEGREE_THRESHOLDS",
    "DEFAULT_IOU_THRESHOLDS",
    "DEFAULT_SHIFT_THRESHOLDS",
    "SUMMARY_KEYS",
    "NocsReport",
    "check_comparable",
    "evaluate_nocs",
    "ground_truth_difference",
    "iou_3d_nocs",
    "iou_matrix",
    "match_iou",
    "match_pose",
    "rt_error_matrix",
    "rt_errors",
    "voc_ap",
]

Variant = Literal["catre", "spd"]

#: The reference's thresholds (CATRE's evaluator; SPD's plots use the ``CURVE_*`` grids).
DEFAULT_IOU_THRESHOLDS: tuple[float, ...] = (0.10, 0.25, 0.50, 0.75)
DEFAULT_DEGREE_THRESHOLDS: tuple[float, ...] = (5, 10)
DEFAULT_SHIFT_THRESHOLDS: tuple[float, ...] = (2, 5)
#: Appended to the degree / cm thresholds: "any rotation" / "any translation".
ANY_DEGREE = 360
ANY_SHIFT = 100
#: SPD's ``evaluate.py`` grids for the AP curves: IoU 0..1 step 0.01, 0..60 deg, 0..10 cm step 0.5.
CURVE_IOU_THRESHOLDS: tuple[float, ...] = tuple(i / 100 for i in range(101))
CURVE_DEGREE_THRESHOLDS: tuple[float, ...] = tuple(range(61))
CURVE_SHIFT_THRESHOLDS: tuple[float, ...] = tuple(i / 2 for i in range(21))

#: ``summary()`` keys -> ("iou", threshold) or ("pose", degrees, cm).
SUMMARY_KEYS: dict[str, tuple] = {
    "iou_25": ("iou", 0.25),
    "iou_50": ("iou", 0.50),
    "iou_75": ("iou", 0.75),
    "5deg_2cm": ("pose", 5, 2),
    "5deg_5cm": ("pose", 5, 5),
    "10deg_2cm": ("pose", 10, 2),
    "10deg_5cm": ("pose", 10, 5),
    "5deg": ("pose", 5, ANY_SHIFT),
    "2cm": ("pose", ANY_DEGREE, 2),
}

_N_SYM_ROT = 20  # rotations about y tried for symmetric classes
_Y = np.array([0, 1, 0])


# ----------------------------------------------------------------------------- 3D IoU
def _y_rotation_4x4(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1]])


# The 20 right-multiplied rotations about the object y axis, angle 2*pi*i/20 computed in Python
# floats as in the reference (so the rotated poses are bit-identical).
_SYM_ROTATIONS = [_y_rotation_4x4(2 * math.pi * i / float(_N_SYM_ROT)) for i in range(_N_SYM_ROT)]


def _unit_corners(scales: np.ndarray) -> np.ndarray:
    """Homogeneous box corners ``(4, 8)`` of ``scales: (3,)``, in the dtype the reference gets
    (``scales / 2`` stacked on float32 ones), so float32 inputs stay float32 like there."""
    half = np.asarray(scales) / 2
    corners = BOX_CORNER_SIGNS.astype(half.dtype) * half  # +-s/2: the sign flip is exact
    return np.vstack([corners.T, np.ones((1, 8), dtype=np.float32)])


def _transformed(RT: np.ndarray, corners_h: np.ndarray) -> np.ndarray:
    """Camera-frame corners ``(3, 8)``: homogeneous product then division by w, as there."""
    x = RT @ corners_h
    return x[:3, :] / x[3, :]


def _aabb_iou(c1: np.ndarray, c2: np.ndarray) -> Any:
    """IoU of the axis-aligned boxes of two ``(3, 8)`` corner sets.

    Not :func:`catre.geometry.aabb_iou_3d`: that one works in float64 and maps 0/0 to 0; here the
    dtype flow (float32 for float32 inputs) and the 0/0 -> NaN of the reference are kept.
    """
    hi1, lo1 = np.amax(c1, axis=1), np.amin(c1, axis=1)
    hi2, lo2 = np.amax(c2, axis=1), np.amin(c2, axis=1)
    extent = np.minimum(hi1, hi2) - np.maximum(lo1, lo2)
    inter = 0 if np.amin(extent) < 0 else np.prod(extent)
    union = np.prod(hi1 - lo1) + np.prod(hi2 - lo2) - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return inter / union


def iou_3d_nocs(
    RT1: np.ndarray, RT2: np.ndarray, scales1: np.ndarray, scales2: np.ndarray, symmetric: bool
) -> float:
    """Corrected NOCS 3D IoU of two boxes.

    Args:
        RT1: (4, 4) the prediction's ``[s R | t; 0 0 0 1]`` (rotated about its y axis when
            ``symmetric``).
        RT2: (4, 4) the ground truth's.
        scales1, scales2: (3,) box extents in the frame the ``RT`` scale, e.g. NOCS-normalised
            ``scales`` with ``nocs_scale * R`` or absolute sizes with a pure rotation.
        symmetric: take the best of the 20 rotations ``RT1 @ Ry(2 pi i / 20)`` (bottle, bowl,
            can, and mugs whose gt handle is not visible).

    Returns:
        The IoU in [0, 1] (float64; the matcher rounds it to float32 like the reference).
        NaN only for two zero-volume boxes.
    """
    RT1, RT2 = np.asarray(RT1), np.asarray(RT2)
    c2 = _transformed(RT2, _unit_corners(scales2))
    h1 = _unit_corners(scales1)
    if not symmetric:
        return float(_aabb_iou(_transformed(RT1, h1), c2))
    best: Any = 0
    for Ry in _SYM_ROTATIONS:
        # Python's max keeps the first of equals and skips NaN, as the reference's loop does
        best = max(best, _aabb_iou(_transformed(RT1 @ Ry, h1), c2))
    return float(best)


def iou_matrix(
    pred_RTs: np.ndarray,
    pred_scales: np.ndarray,
    gt_RTs: np.ndarray,
    gt_scales: np.ndarray,
    gt_symmetric: Sequence[bool] | np.ndarray,
) -> np.ndarray:
    """IoU of every prediction with every gt of one class: ``pred_RTs: (P, 4, 4)``,
    ``pred_scales: (P, 3)``, ``gt_RTs: (G, 4, 4)``, ``gt_scales: (G, 3)``, ``gt_symmetric: (G,)``
    -> ``(P, G)`` float32 (the reference stores the IoU as float32 before comparing it)."""
    P, G = len(pred_RTs), len(gt_RTs)
    out = np.zeros((P, G), dtype=np.float32)
    for i in range(P):
        for j in range(G):
            out[i, j] = iou_3d_nocs(
                pred_RTs[i], gt_RTs[j], pred_scales[i], gt_scales[j], bool(gt_symmetric[j])
            )
    return out


# ----------------------------------------------------------------------------- pose errors
def rt_errors(
    RT_pred: np.ndarray, RT_gt: np.ndarray, symmetric: bool, variant: Variant = "catre"
) -> tuple[float, float]:
    """Rotation error (degrees) and translation error (cm) of one prediction.

    ``RT_pred, RT_gt: (4, 4)`` with the rotation block ``s R`` (scale removed by dividing by
    ``cbrt(det)``), translation in metres. ``symmetric``: the angle between the object y axes
    only (bottle, bowl, can, handle-less mug). See the module doc for ``variant``.

    Returns:
        ``(degrees, cm)``. With ``variant="catre"`` a symmetric angle can be NaN when the cosine
        rounds past +-1 (identical or opposite y axes); the matcher lets NaN pass, as there.
    """
    A1, A2 = np.asarray(RT_pred)[:3, :3], np.asarray(RT_gt)[:3, :3]
    R1 = A1 / np.cbrt(np.linalg.det(A1))
    R2 = A2 / np.cbrt(np.linalg.det(A2))
    T1, T2 = np.asarray(RT_pred)[:3, 3], np.asarray(RT_gt)[:3, 3]
    if symmetric:
        y1, y2 = R1 @ _Y, R2 @ _Y
        cos = y1.dot(y2) / (np.linalg.norm(y1) * np.linalg.norm(y2))
        if variant == "spd":
            cos = np.clip(cos, -1.0, 1.0)
        with np.errstate(invalid="ignore"):
            theta = np.arccos(cos)
    else:
        theta = np.arccos(np.clip((np.trace(R1 @ R2.transpose()) - 1) / 2, -1.0, 1.0))
    if variant == "spd":
        deg = theta * 180 / np.pi
    elif variant == "catre":
        deg = theta * (180 / np.pi)
    else:
        raise ValueError(f"variant must be 'catre' or 'spd', got {variant!r}")
    return float(deg), float(np.linalg.norm(T1 - T2) * 100)


def rt_error_matrix(
    pred_RTs: np.ndarray,
    gt_RTs: np.ndarray,
    gt_symmetric: Sequence[bool] | np.ndarray,
    variant: Variant = "catre",
) -> np.ndarray:
    """``pred_RTs: (P, 4, 4)``, ``gt_RTs: (G, 4, 4)``, ``gt_symmetric: (G,)`` -> ``(P, G, 2)``
    float64 ``[degrees, cm]`` (symmetry follows the gt: its class and handle)."""
    P, G = len(pred_RTs), len(gt_RTs)
    out = np.zeros((P, G, 2))
    for i in range(P):
        for j in range(G):
            out[i, j] = rt_errors(pred_RTs[i], gt_RTs[j], bool(gt_symmetric[j]), variant)
    return out


# ----------------------------------------------------------------------------- matching
def _thresholds(values: Sequence[float], name: str) -> list[float]:
    # Python floats: the reference compares float32 IoUs with Python floats (numpy's weak scalars),
    # a numpy float64 threshold would compare in float64 and decide differently at the boundary.
    try:
        out = [float(v) for v in values]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a sequence of numbers, got {values!r}") from None
    if not out or not all(math.isfinite(v) for v in out):
        raise ValueError(f"{name} must be a non-empty sequence of finite numbers, got {values!r}")
    return out


def match_iou(overlaps: np.ndarray, iou_thresholds: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Greedy IoU matching of one class in one image.

    Args:
        overlaps: (P, G) IoUs (float32, as from :func:`iou_matrix`), rows ordered by descending
            prediction score (matching order).
        iou_thresholds: (T,) thresholds; a match needs ``IoU > threshold``.

    Returns:
        ``pred_match (T, P)``: matched gt index per prediction, -1 = false positive;
        ``gt_match (T, G)``: matched prediction (row) index per gt, -1 = missed. float64, as there.
    """
    overlaps = np.asarray(overlaps)
    if overlaps.ndim != 2:
        raise ValueError(f"overlaps must have shape (P, G), got {overlaps.shape}")
    thr = _thresholds(iou_thresholds, "iou_thresholds")
    T, (P, G) = len(thr), overlaps.shape
    pred_match, gt_match = -np.ones((T, P)), -np.ones((T, G))
    if P == 0 or G == 0:
        return pred_match, gt_match
    # below[t] / above[t]: IoU < / > threshold t, compared one Python float at a time (see above)
    below = np.stack([overlaps < t for t in thr])
    above = np.stack([overlaps > t for t in thr])
    for i in range(P):
        order = np.argsort(overlaps[i])[::-1]
        neg = np.where(overlaps[i, order] < 0)[0]  # the reference's score_threshold=0 cut
        if neg.size:
            order = order[: neg[0]]
        searching = np.ones(T, dtype=bool)
        for j in order:
            free = searching & (gt_match[:, j] == -1)  # taken gts are skipped, not a stop
            stop = free & below[:, i, j]  # sorted by IoU: nothing further can pass
            hit = free & ~below[:, i, j] & above[:, i, j]  # IoU == threshold: look further
            gt_match[hit, j] = i
            pred_match[hit, i] = j
            searching &= ~(stop | hit)
            if not searching.any():
                break
    return pred_match, gt_match


def match_pose(
    errors: np.ndarray, degree_thresholds: Sequence[float], shift_thresholds: Sequence[float]
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy pose matching of one class in one image.

    Args:
        errors: (P, G, 2) ``[degrees, cm]`` (from :func:`rt_error_matrix`), rows in matching
            order (descending score).
        degree_thresholds: (D,), shift_thresholds: (S,); a pair matches when neither error
            exceeds its threshold (NaN exceeds nothing).

    Returns:
        ``pred_match (D, S, P)`` and ``gt_match (D, S, G)``, -1 = unmatched (float64).
    """
    errors = np.asarray(errors, dtype=np.float64)
    if errors.ndim != 3 or errors.shape[2] != 2:
        raise ValueError(f"errors must have shape (P, G, 2), got {errors.shape}")
    deg = np.asarray(_thresholds(degree_thresholds, "degree_thresholds"))
    cm = np.asarray(_thresholds(shift_thresholds, "shift_thresholds"))
    P, G = errors.shape[:2]
    pred_match = -np.ones((len(deg), len(cm), P))
    gt_match = -np.ones((len(deg), len(cm), G))
    if P == 0 or G == 0:
        return pred_match, gt_match
    for i in range(P):
        order = np.argsort(np.sum(errors[i], axis=-1))  # candidates by degrees + cm
        searching = np.ones((len(deg), len(cm)), dtype=bool)
        for j in order:
            passes = ~(errors[i, j, 0] > deg)[:, None] & ~(errors[i, j, 1] > cm)[None, :]
            hit = searching & (gt_match[:, :, j] == -1) & passes
            gt_match[:, :, j][hit] = i
            pred_match[:, :, i][hit] = j
            searching &= ~hit
            if not searching.any():
                break
    return pred_match, gt_match


def voc_ap(pred_matches: np.ndarray, pred_scores: np.ndarray, n_gt: int) -> float:
    """VOC average precision of one class pooled over images.

    Args:
        pred_matches: (N,) matched gt index per prediction, -1 = false positive.
        pred_scores: (N,) scores; predictions are ranked by ``np.argsort(scores)[::-1]``.
        n_gt: number of ground-truth objects (the recall denominator).

    Returns:
        AP in [0, 1]: precision padded with 0 at both ends and made non-increasing from the
        right, recall padded with 0 and 1, summed ``(r_k - r_{k-1}) p_k`` over the recall steps
        (the padding step to recall 1 counts with precision 0). No predictions and no gt: 0;
        predictions but no gt: NaN (the reference's 0/0).
    """
    m, s = np.asarray(pred_matches), np.asarray(pred_scores)
    if m.ndim != 1 or s.shape != m.shape:
        raise ValueError(f"pred_matches and pred_scores must both have shape (N,), got {m.shape}, {s.shape}")
    n_gt = int(n_gt)  # a Python int keeps the recall in float32, as there
    if n_gt < 0:
        raise ValueError(f"n_gt must be >= 0, got {n_gt}")
    tp = np.cumsum(m[np.argsort(s)[::-1]] > -1)
    precisions = tp / (np.arange(len(tp)) + 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        recalls = tp.astype(np.float32) / n_gt
    precisions = np.concatenate([[0], precisions, [0]])
    recalls = np.concatenate([[0], recalls, [1]])
    precisions = np.maximum.accumulate(precisions[::-1])[::-1]
    steps = np.where(recalls[:-1] != recalls[1:])[0] + 1
    return float(np.sum((recalls[steps] - recalls[steps - 1]) * precisions[steps]))


# ----------------------------------------------------------------------------- the protocol
_TAILS = {
    "gt_class_ids": (),
    "gt_RTs": (4, 4),
    "gt_scales": (3,),
    "gt_handle_visibility": (),
    "pred_class_ids": (),
    "pred_RTs": (4, 4),
    "pred_scales": (3,),
    "pred_scores": (),
}
_LAST_ROW = np.array([0, 0, 0, 1])


def _image_arrays(d: Mapping[str, Any], k: int) -> dict[str, np.ndarray]:
    """Validated arrays of image ``k`` (dtypes untouched; empty arrays reshaped), and
    ``pred_unposed (P,)`` bool: the flagged predictions that are no pose (module doc)."""
    if not isinstance(d, Mapping):
        raise ValueError(f"results[{k}]: expected a dict, got {type(d).__name__}")
    out: dict[str, np.ndarray] = {}
    for side in ("gt", "pred"):
        ids_key = f"{side}_class_ids"
        if ids_key not in d:
            raise ValueError(f"results[{k}]: missing key {ids_key!r}")
        n = len(np.asarray(d[ids_key]).reshape(-1))
        for key, tail in _TAILS.items():
            if not key.startswith(side):
                continue
            if key not in d:
                if key == "gt_handle_visibility":  # absent in some files; SPD's loader fills ones
                    out[key] = np.ones(n, dtype=np.int32)
                    continue
                raise ValueError(f"results[{k}]: missing key {key!r}")
            a = np.asarray(d[key])
            if a.size == 0:
                a = a.reshape((0, *tail))
            if a.shape != (n, *tail):
                raise ValueError(f"results[{k}]: {key} has shape {a.shape}, expected {(n, *tail)}")
            out[key] = a
        RTs, scales = out[f"{side}_RTs"], out[f"{side}_scales"]
        unposed = _unposed(d, RTs, scales) if side == "pred" else np.zeros(n, dtype=bool)
        for key in (x for x in _TAILS if x.startswith(side)):
            a = out[key][~unposed] if key in (f"{side}_RTs", f"{side}_scales") else out[key]
            if not np.all(np.isfinite(a)):
                raise ValueError(f"results[{k}]: {key} contains NaN or inf")
        RTs, scales = RTs[~unposed], scales[~unposed]
        if len(RTs):
            if not np.all(RTs[:, 3, :] == _LAST_ROW):
                raise ValueError(f"results[{k}]: {side}_RTs must end with the row [0, 0, 0, 1]")
            if not np.all(np.linalg.det(RTs[:, :3, :3].astype(np.float64)) > 0):
                raise ValueError(f"results[{k}]: {side}_RTs rotation blocks must have det > 0")
            if not np.all(scales > 0):
                raise ValueError(f"results[{k}]: {side}_scales must be positive")
        if side == "pred":
            out["pred_unposed"] = unposed
    out["gt_class_ids"] = out["gt_class_ids"].astype(np.int32)
    return out


def _unposed(d: Mapping[str, Any], RTs: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """``(P,)`` bool: the predictions ``d`` reports as unusable inits kept as given whose pose is
    no pose; any other pose is checked (and refused) as always."""
    flagged = bad_init_flags(d, len(RTs))
    out = np.zeros(len(RTs), dtype=bool)
    for i in np.flatnonzero(flagged):
        with np.errstate(invalid="ignore"):
            last_row_ok = bool(np.all(RTs[i, 3, :] == _LAST_ROW))
        out[i] = not last_row_ok or pose_problem(RTs[i], scales[i]) is not None
    return out


def _with(values: list[float], extra: float) -> list[float]:
    return values if extra in values else [*values, extra]


@dataclass
class NocsReport:
    """APs of the NOCS protocol (fractions in [0, 1]; :meth:`summary` gives percent).

    Attributes:
        iou_thresholds: (T,) IoU thresholds.
        degree_thresholds: (D,) degrees, ending with 360 ("any").
        shift_thresholds: (S,) cm, ending with 100 ("any").
        iou_aps: (7, T) rows = :data:`~catre.geometry.symmetry.CATEGORIES` order, then the mean.
        pose_aps: (7, D, S) likewise.
        n_gt: (6,) gt objects per class; n_pred: (6,) predictions per class.
        n_images: images evaluated.
        variant: the reference variant (see the module doc).
        n_unposed: predictions that are unusable inits kept as given (``refine_reasons``
            ``bad_init``) with no pose: counted in ``n_pred``, each a detection matching nothing.
    """

    iou_thresholds: list[float]
    degree_thresholds: list[float]
    shift_thresholds: list[float]
    iou_aps: np.ndarray
    pose_aps: np.ndarray
    n_gt: np.ndarray
    n_pred: np.ndarray
    n_images: int
    variant: str = "catre"
    classes: tuple[str, ...] = field(default=CATEGORIES)
    n_unposed: int = 0

    def _row(self, category: str | None) -> int:
        if category is None or category == "mean":
            return len(self.classes)
        if category not in self.classes:
            raise ValueError(f"category must be one of {self.classes} or 'mean', got {category!r}")
        return self.classes.index(category)

    def iou_ap(self, threshold: float, category: str | None = None) -> float:
        """AP at one IoU threshold (must be in :attr:`iou_thresholds`); ``category`` None = mean."""
        if threshold not in self.iou_thresholds:
            raise ValueError(f"IoU threshold {threshold} was not evaluated ({self.iou_thresholds})")
        return float(self.iou_aps[self._row(category), self.iou_thresholds.index(threshold)])

    def pose_ap(self, degrees: float, cm: float, category: str | None = None) -> float:
        """AP at (degrees, cm) (both must have been evaluated); ``category`` None = mean."""
        if degrees not in self.degree_thresholds:
            raise ValueError(f"degree threshold {degrees} was not evaluated ({self.degree_thresholds})")
        if cm not in self.shift_thresholds:
            raise ValueError(f"cm threshold {cm} was not evaluated ({self.shift_thresholds})")
        d, s = self.degree_thresholds.index(degrees), self.shift_thresholds.index(cm)
        return float(self.pose_aps[self._row(category), d, s])

    def _metrics(self, category: str | None) -> dict[str, float]:
        out = {}
        for key, spec in SUMMARY_KEYS.items():
            v = (
                self.iou_ap(spec[1], category)
                if spec[0] == "iou"
                else self.pose_ap(spec[1], spec[2], category)
            )
            out[key] = 100.0 * v
        return out

    def summary(self) -> dict[str, Any]:
        """Percent values: the :data:`SUMMARY_KEYS` (mean over classes) and ``per_class``
        ``{category: {same keys}}``. NaN where the reference gives NaN (see the module doc)."""
        out: dict[str, Any] = self._metrics(None)
        out["per_class"] = {c: self._metrics(c) for c in self.classes}
        return out


def evaluate_nocs(
    results: Sequence[Mapping[str, Any]],
    iou_thresholds: Sequence[float] = DEFAULT_IOU_THRESHOLDS,
    degree_thresholds: Sequence[float] = DEFAULT_DEGREE_THRESHOLDS,
    shift_thresholds: Sequence[float] = DEFAULT_SHIFT_THRESHOLDS,
    iou_pose_threshold: float = 0.1,
    variant: Variant = "catre",
) -> NocsReport:
    """Evaluate per-image results with the NOCS protocol (module doc).

    Args:
        results: one dict per image with the raw ``results_*.pkl`` arrays: ``gt_class_ids (G,)``,
            ``gt_RTs (G, 4, 4)``, ``gt_scales (G, 3)``, ``gt_handle_visibility (G,)`` (optional,
            default all visible), ``pred_class_ids (P,)``, ``pred_RTs (P, 4, 4)``,
            ``pred_scales (P, 3)``, ``pred_scores (P,)``. Other keys are ignored. Image order
            matters only for ties in score across images (as in the reference).
        iou_thresholds: (T,) IoU thresholds to report.
        degree_thresholds, shift_thresholds: degrees / cm; 360 / 100 are appended.
        iou_pose_threshold: the IoU at which pairs are admitted to the pose matching.
        variant: ``"catre"`` or ``"spd"`` (symmetric rotation-error details, module doc).

    Returns:
        A :class:`NocsReport`.

    Raises:
        ValueError: a missing key, a wrong shape, NaN/inf, an ``RT`` whose last row is not
            ``[0, 0, 0, 1]`` or whose rotation block has ``det <= 0``, non-positive scales; not
            for a prediction the file reports as an unusable init (module doc), which counts as
            a detection that matches nothing.
    """
    if variant not in ("catre", "spd"):
        raise ValueError(f"variant must be 'catre' or 'spd', got {variant!r}")
    if isinstance(results, Mapping):
        raise ValueError("results must be a sequence of per-image dicts, got one dict")
    iou_thr = _thresholds(iou_thresholds, "iou_thresholds")
    deg_thr = _with(_thresholds(degree_thresholds, "degree_thresholds"), ANY_DEGREE)
    cm_thr = _with(_thresholds(shift_thresholds, "shift_thresholds"), ANY_SHIFT)
    pose_iou = float(iou_pose_threshold)
    match_thr = _with(iou_thr, pose_iou)
    pose_row = match_thr.index(pose_iou)
    T, D, S, C = len(iou_thr), len(deg_thr), len(cm_thr), len(CATEGORIES)

    # Per class, pooled over images in order: match flags and scores (float64 like the reference's
    # buffers, so the final ranking sees the same array) and the gt counts.
    iou_m: list[list[np.ndarray]] = [[] for _ in range(C)]
    iou_s: list[list[np.ndarray]] = [[] for _ in range(C)]
    pose_m: list[list[np.ndarray]] = [[] for _ in range(C)]
    pose_s: list[list[np.ndarray]] = [[] for _ in range(C)]
    n_gt, n_gt_pose, n_pred = np.zeros(C, int), np.zeros(C, int), np.zeros(C, int)
    n_unposed = 0

    for k, d in enumerate(results):
        a = _image_arrays(d, k)
        gt_ids, pred_ids = a["gt_class_ids"], a["pred_class_ids"]
        for c in range(C):
            cls_id = c + 1
            g = gt_ids == cls_id
            p = pred_ids == cls_id
            gt_RTs, gt_scales = a["gt_RTs"][g], a["gt_scales"][g]
            hv = a["gt_handle_visibility"][g] if CATEGORIES[c] == "mug" else np.ones(int(g.sum()))
            gt_sym = np.array([is_symmetric(cls_id, h) for h in hv], dtype=bool)
            scores = a["pred_scores"][p]
            order = np.argsort(scores)[::-1]
            pred_RTs, pred_scales, scores = a["pred_RTs"][p][order], a["pred_scales"][p][order], scores[order]
            unposed = a["pred_unposed"][p][order]
            if unposed.any():  # a unit box stands in for the arithmetic; the row then matches nothing
                pred_RTs, pred_scales = pred_RTs.copy(), pred_scales.copy()
                pred_RTs[unposed], pred_scales[unposed] = np.eye(4), 1.0
                n_unposed += int(unposed.sum())

            overlaps = iou_matrix(pred_RTs, pred_scales, gt_RTs, gt_scales, gt_sym)
            overlaps[unposed] = -1.0  # below the reference's score_threshold cut: never matched
            pm, gm = match_iou(overlaps, match_thr)
            iou_m[c].append(pm[[match_thr.index(t) for t in iou_thr]])
            iou_s[c].append(scores)
            n_gt[c] += len(gt_RTs)
            n_pred[c] += len(scores)

            keep_p, keep_g = pm[pose_row] > -1, gm[pose_row] > -1
            errors = rt_error_matrix(pred_RTs[keep_p], gt_RTs[keep_g], gt_sym[keep_g], variant)
            ppm, _ = match_pose(errors, deg_thr, cm_thr)
            pose_m[c].append(ppm)
            pose_s[c].append(scores[keep_p])
            n_gt_pose[c] += int(keep_g.sum())

    iou_aps = np.zeros((C + 1, T))
    pose_aps = np.zeros((C + 1, D, S))
    for c in range(C):
        m = np.concatenate([np.zeros((T, 0)), *iou_m[c]], axis=-1)
        s = np.concatenate([np.zeros(0), *iou_s[c]])
        for t in range(T):
            iou_aps[c, t] = voc_ap(m[t], s, int(n_gt[c]))
        m = np.concatenate([np.zeros((D, S, 0)), *pose_m[c]], axis=-1)
        s = np.concatenate([np.zeros(0), *pose_s[c]])
        for i in range(D):
            for j in range(S):
                pose_aps[c, i, j] = voc_ap(m[i, j], s, int(n_gt_pose[c]))
    iou_aps[C] = np.mean(iou_aps[:C], axis=0)
    pose_aps[C] = np.mean(pose_aps[:C], axis=0)
    return NocsReport(
        iou_thresholds=iou_thr,
        degree_thresholds=deg_thr,
        shift_thresholds=cm_thr,
        iou_aps=iou_aps,
        pose_aps=pose_aps,
        n_gt=n_gt,
        n_pred=n_pred,
        n_images=len(results),
        variant=variant,
        n_unposed=n_unposed,
    )


# ----------------------------------------------------------------------------- two results sets
_EVAL_GT_KEYS = tuple(k for k in _TAILS if k.startswith("gt_"))


def _gt_values(d: Mapping[str, Any], key: str) -> np.ndarray:
    if key == "gt_handle_visibility" and key not in d:  # absent: all visible, as evaluate_nocs reads it
        return np.ones(len(np.asarray(d.get("gt_class_ids", ())).reshape(-1)), dtype=np.int32)
    return np.asarray(d[key])


def ground_truth_difference(
    a: Mapping[str, Any], b: Mapping[str, Any], atol: float = 1e-6, rtol: float = 1e-6
) -> str | None:
    """Why two results dicts of one frame do not hold the same ground truth, or None when they do.

    Compared: the ``gt_*`` keys the protocol scores (``gt_class_ids (G,)``, ``gt_RTs (G, 4, 4)``,
    ``gt_scales (G, 3)``, ``gt_handle_visibility (G,)``; an absent one counts as all visible, as
    :func:`evaluate_nocs` reads it), in the dicts' own gt order; keys the score does not read
    (``gt_bboxes``, ...) may differ between writers of one data set. Numbers must agree within
    ``atol + rtol * |b|`` (so the same values stored as float32 and float64 agree).

    Returns:
        ``"key[index]: a's value vs b's value ..."`` for the first key that differs, or None.
    """
    for key in _EVAL_GT_KEYS:
        if key != "gt_handle_visibility" and (key not in a or key not in b):
            continue  # a missing protocol key is _image_arrays' error, not a difference
        va, vb = _gt_values(a, key), _gt_values(b, key)
        if va.size == 0 and vb.size == 0:
            continue  # no gt object on either side, whatever the empty array's shape
        if va.shape != vb.shape:
            return f"{key}: shape {va.shape} vs {vb.shape}"
        if va.dtype.kind in "biuf" and vb.dtype.kind in "biuf":
            da, db = va.astype(np.float64), vb.astype(np.float64)
            close = np.isclose(da, db, rtol=rtol, atol=atol)
            if not np.all(close):
                i = np.unravel_index(int(np.argmin(close)), close.shape)
                at = f"[{', '.join(str(int(j)) for j in i)}]" if i else ""
                n_bad = f"{int(np.sum(~close))} of {close.size} values differ"
                return f"{key}{at}: {va[i].item()!r} vs {vb[i].item()!r} ({n_bad})"
        elif va.tolist() != vb.tolist():
            return f"{key}: {va.tolist()!r:.80} vs {vb.tolist()!r:.80}"
    return None


def _frame_file(path: str | os.PathLike[str], frame: str) -> str:
    """The file of ``path`` that holds ``frame`` where its name says so, else ``path`` itself."""
    p = Path(path)
    if p.is_dir():
        parts = frame.replace("\\", "/").strip("/").split("/")
        for name in (results_name(frame), results_name("/".join(parts[-2:]))):  # "scene_1/0000"
            if (p / name).is_file():
                return str(p / name)
    return str(p)


def check_comparable(
    paths: Sequence[str | os.PathLike[str]], sets: Sequence[Sequence[Mapping[str, Any]]]
) -> None:
    """Two results sets (``catre eval nocs --compare``) compare only on the same frames (their
    ``image_path`` entries) with the same ground truth in each (:func:`ground_truth_difference`).

    Args:
        paths: the two sets' paths (for the messages).
        sets: their per-frame results dicts. Sets without image paths are not checked.

    Raises:
        ValueError: naming both sets: they cover other frames, or a frame id holds other ground
            truth in each (naming the files, the frame and the key).
    """
    keys = [{str(d.get("image_path")) for d in s} for s in sets]
    if any("None" in k for k in keys):
        return  # a file without image paths: nothing to match on
    a_only, b_only = sorted(keys[0] - keys[1]), sorted(keys[1] - keys[0])
    if a_only or b_only:
        raise ValueError(
            f"--compare: {paths[0]} and {paths[1]} cover different frames ({len(a_only)} only in the first, "
            f"e.g. {a_only[:2]}; {len(b_only)} only in the second, e.g. {b_only[:2]}): their scores would "
            "not compare"
        )
    # the same frame ids are not the same frames when the gt differs (e.g. another data set)
    by_frame = {str(d.get("image_path")): d for d in sets[1]}
    differ = []
    for d in sets[0]:
        frame = str(d.get("image_path"))
        why = ground_truth_difference(d, by_frame[frame])
        if why is not None:
            differ.append((frame, why))
    if differ:
        frame, why = differ[0]
        raise ValueError(
            f"--compare: {_frame_file(paths[0], frame)} and {_frame_file(paths[1], frame)} hold different "
            f"ground truth for frame {frame!r} ({why}; {len(differ)} of the {len(sets[0])} shared frames "
            "differ): results of another data set? their scores would not compare"
        )
