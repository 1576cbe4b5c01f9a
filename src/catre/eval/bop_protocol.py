"""The BOP19 evaluation protocol: matching estimates to ground truth and averaging the recalls.

The pose-error functions are :mod:`catre.eval.bop`; this module decides *which* errors count:

- Per image and ``obj_id``, only the ``n`` best-scored estimates are considered, ``n`` the number
  of valid gt instances of that object there (BOP19: the target's ``inst_count``).
- Valid gt instances: with a targets list, the ``inst_count`` most visible ones; otherwise those
  with ``visib_fract >= visib_min`` (0.1, the BOP19 target rule). Invalid ones still take part in
  the matching (an estimate on a barely visible instance is neither a hit nor a miss) but are not
  counted.
- Matching is done separately for every error threshold (and VSD tolerance): estimates in
  decreasing score, each takes the still-free gt with the smallest error among those below the
  threshold, so each gt gets at most one estimate. A gt left without one is wrong.
- AR_e = correct (gt, threshold) pairs / (valid gts x thresholds), pooled over the data set (or one
  object with ``obj_id``); AR = mean of AR_VSD, AR_MSSD, AR_MSPD.

Everything here is plain arrays; :mod:`catre.cli.eval_bop` reads the files. Units: model units
(mm).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .bop import (
    MSPD_THRESHOLDS_PX,
    MSSD_THRESHOLDS,
    VSD_DELTA_MM,
    VSD_TAUS,
    VSD_THRESHOLDS,
    ar_bop,
    mspd,
    mssd,
    vsd,
)

__all__ = [
    "BOP_ERRORS",
    "VISIB_MIN",
    "BopObjectModel",
    "BopReport",
    "ImageObjectResult",
    "bop_thresholds",
    "error_matrix",
    "evaluate_image",
    "match_greedy",
    "score_order",
    "valid_gts",
]

#: The three BOP19 pose errors, in the order they are reported.
BOP_ERRORS: tuple[str, ...] = ("vsd", "mssd", "mspd")
#: Minimum visible fraction of a gt instance that counts (BOP19 targets).
VISIB_MIN = 0.1


@dataclass(eq=False)
class BopObjectModel:
    """What the errors need of one object, in model units (mm).

    Attributes:
        obj_id: BOP object id.
        points: (N, 3) model points (the model's vertices) for MSSD / MSPD.
        syms: (K, 4, 4) symmetry transforms (:func:`catre.eval.bop.symmetry_transformations`).
        diameter: model diameter.
        mesh: the mesh for VSD rendering (None when VSD is not computed).
    """

    obj_id: int
    points: np.ndarray
    syms: np.ndarray
    diameter: float
    mesh: Any = None


def bop_thresholds(diameter: float, image_width: int) -> dict[str, np.ndarray]:
    """Correctness thresholds per error: MSSD ``(10,)`` x diameter, MSPD ``(10,)`` px x width/640,
    VSD ``(10,)`` (applied to each of the tau columns)."""
    return {
        "mssd": MSSD_THRESHOLDS * float(diameter),
        "mspd": MSPD_THRESHOLDS_PX * (float(image_width) / 640.0),
        "vsd": VSD_THRESHOLDS.copy(),
    }


def score_order(scores: Sequence[float] | np.ndarray) -> np.ndarray:
    """Indices of ``scores: (E,)`` from the highest score down; ties keep their file order."""
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    return np.argsort(-s, kind="stable")


def valid_gts(
    visib_fract: Sequence[float | None], visib_min: float = VISIB_MIN, inst_count: int | None = None
) -> np.ndarray:
    """Which of G gt instances of one object in one image count -> ``(G,)`` bool.

    ``inst_count`` given (a targets list): the ``inst_count`` most visible (unknown visibility
    counts as fully visible; ties by gt order). Otherwise ``visib_fract >= visib_min``.
    """
    v = np.array([1.0 if f is None else float(f) for f in visib_fract], dtype=np.float64)
    if inst_count is None:
        return v >= visib_min
    keep = np.zeros(len(v), dtype=bool)
    keep[np.argsort(-v, kind="stable")[: max(int(inst_count), 0)]] = True
    return keep


def match_greedy(errors: np.ndarray, scores: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Match E estimates to G gt instances of one object, separately for every threshold.

    For each threshold, estimates are taken by decreasing score; each gets the free gt with the
    smallest error below the threshold (if any), which is then taken.

    Args:
        errors: (E, G) errors, or (E, G, K) for errors with K columns (VSD: one per tau).
        scores: (E,) estimate scores.
        thresholds: (T,) an error is correct when ``< threshold``.

    Returns:
        (G, K, T) bool: gt g is matched for column k and threshold t (K = 1 for (E, G) errors).
    """
    e = np.asarray(errors, dtype=np.float64)
    if e.ndim == 2:
        e = e[:, :, None]
    if e.ndim != 3:
        raise ValueError(f"errors must have shape (E, G) or (E, G, K), got {np.shape(errors)}")
    E, G, K = e.shape
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(s) != E:
        raise ValueError(f"scores has {len(s)} entries for {E} estimates")
    th = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    e = np.nan_to_num(e, nan=np.inf)  # an undefined error is never correct
    taken = np.zeros((G, K, len(th)), dtype=bool)
    if G == 0:
        return taken
    kk, tt = np.meshgrid(np.arange(K), np.arange(len(th)), indexing="ij")
    for i in score_order(s):
        # (G, K, T): candidates of this estimate, all thresholds at once
        err = np.broadcast_to(e[i][:, :, None], taken.shape)
        cand = (err < th) & ~taken
        best = np.argmin(np.where(cand, err, np.inf), axis=0)  # (K, T)
        hit = cand.any(axis=0)
        taken[best[hit], kk[hit], tt[hit]] = True
    return taken


def error_matrix(
    name: str,
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    model: BopObjectModel,
    K: np.ndarray,
    depth: np.ndarray | None = None,
    vsd_delta: float = VSD_DELTA_MM,
) -> np.ndarray:
    """Errors of every estimate against every gt of one object.

    Args:
        name: ``"mssd"``, ``"mspd"`` or ``"vsd"``.
        R_est: (E, 3, 3), t_est: (E, 3); R_gt: (G, 3, 3), t_gt: (G, 3) (mm).
        model: the object (VSD needs ``model.mesh``).
        K: (3, 3) intrinsics.
        depth: (H, W) test depth in mm (VSD only).

    Returns:
        (E, G) for MSSD / MSPD, (E, G, n_tau) for VSD.
    """
    E, G = len(R_est), len(R_gt)
    if name == "vsd":
        if depth is None or model.mesh is None:
            raise ValueError("VSD needs the test depth and the object's mesh")
        out = np.ones((E, G, len(VSD_TAUS)))
        for i in range(E):
            for j in range(G):
                out[i, j] = vsd(
                    R_est[i], t_est[i], R_gt[j], t_gt[j], depth, K, model.mesh, model.diameter, vsd_delta
                )
        return out
    if name not in ("mssd", "mspd"):
        raise ValueError(f"unknown BOP error {name!r}; expected one of {BOP_ERRORS}")
    out = np.zeros((E, G))
    for i in range(E):
        for j in range(G):
            if name == "mssd":
                out[i, j] = mssd(R_est[i], t_est[i], R_gt[j], t_gt[j], model.points, model.syms)
            else:
                out[i, j] = mspd(R_est[i], t_est[i], R_gt[j], t_gt[j], K, model.points, model.syms)
    return out


@dataclass
class ImageObjectResult:
    """The outcome for one object in one image.

    Attributes:
        scene_id, im_id, obj_id: where.
        n_gt: valid gt instances (the ones that count).
        n_est: estimates considered (the best-scored ``n_gt``); ``n_est_all`` before that cut.
        correct: ``{error: (n_gt, C) bool}``, C = thresholds (VSD: taus x thresholds).
    """

    scene_id: int
    im_id: int
    obj_id: int
    n_gt: int
    n_est: int
    n_est_all: int
    correct: dict[str, np.ndarray] = field(default_factory=dict)


def evaluate_image(
    scene_id: int,
    im_id: int,
    est_obj_ids: Sequence[int],
    est_scores: Sequence[float],
    R_est: np.ndarray,
    t_est: np.ndarray,
    gt_obj_ids: Sequence[int],
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    gt_visib: Sequence[float | None],
    models: Mapping[int, BopObjectModel],
    K: np.ndarray,
    image_width: int,
    errors: Sequence[str] = BOP_ERRORS,
    depth: np.ndarray | None = None,
    inst_counts: Mapping[int, int] | None = None,
    visib_min: float = VISIB_MIN,
    vsd_delta: float = VSD_DELTA_MM,
) -> list[ImageObjectResult]:
    """Evaluate the estimates of one image -> one result per evaluated ``obj_id``.

    Args:
        est_obj_ids, est_scores: (E,) of the image's estimates; R_est: (E, 3, 3), t_est: (E, 3) mm.
        gt_obj_ids: (G,) of the image's gt; R_gt: (G, 3, 3), t_gt: (G, 3) mm; gt_visib: (G,)
            visible fractions (None = unknown).
        models: per obj_id (every evaluated object must be there).
        K: (3, 3); image_width: pixels (scales the MSPD thresholds); depth: (H, W) mm for VSD.
        inst_counts: the targets of this image ``{obj_id: inst_count}``; only those objects are
            evaluated. None: every object with gt in the image, valid by ``visib_min``.

    Returns:
        One :class:`ImageObjectResult` per evaluated object (in obj_id order).
    """
    est_ids = np.asarray(est_obj_ids, dtype=np.int64).reshape(-1)
    gt_ids = np.asarray(gt_obj_ids, dtype=np.int64).reshape(-1)
    scores = np.asarray(est_scores, dtype=np.float64).reshape(-1)
    R_est, t_est = (
        np.asarray(R_est, np.float64).reshape(-1, 3, 3),
        np.asarray(t_est, np.float64).reshape(-1, 3),
    )
    R_gt, t_gt = np.asarray(R_gt, np.float64).reshape(-1, 3, 3), np.asarray(t_gt, np.float64).reshape(-1, 3)
    if not len(est_ids) == len(scores) == len(R_est) == len(t_est):
        raise ValueError("est_obj_ids, est_scores, R_est and t_est must have one entry per estimate")
    if not len(gt_ids) == len(R_gt) == len(t_gt) == len(gt_visib):
        raise ValueError("gt_obj_ids, R_gt, t_gt and gt_visib must have one entry per gt instance")
    unknown = [e for e in errors if e not in BOP_ERRORS]
    if unknown:
        raise ValueError(f"unknown BOP errors {unknown}; expected names from {BOP_ERRORS}")
    obj_ids = sorted(inst_counts) if inst_counts is not None else sorted(set(gt_ids.tolist()))
    out = []
    for oid in obj_ids:
        g_idx = np.flatnonzero(gt_ids == oid)
        visib = [gt_visib[g] for g in g_idx]
        valid = valid_gts(visib, visib_min, None if inst_counts is None else inst_counts[oid])
        n_gt = int(valid.sum())
        e_idx = np.flatnonzero(est_ids == oid)
        # BOP19: only as many estimates as there are instances to find
        e_top = e_idx[score_order(scores[e_idx])][:n_gt]
        res = ImageObjectResult(scene_id, im_id, int(oid), n_gt, len(e_top), len(e_idx))
        if n_gt == 0:
            res.correct = {name: np.zeros((0, _n_criteria(name)), bool) for name in errors}
            out.append(res)
            continue
        if oid not in models:
            raise ValueError(f"scene {scene_id} image {im_id}: no model for obj_id {oid}")
        model = models[int(oid)]
        th = bop_thresholds(model.diameter, image_width)
        for name in errors:
            if len(e_top) == 0:
                res.correct[name] = np.zeros((n_gt, _n_criteria(name)), bool)
                continue
            err = error_matrix(
                name, R_est[e_top], t_est[e_top], R_gt[g_idx], t_gt[g_idx], model, K, depth, vsd_delta
            )
            matched = match_greedy(err, scores[e_top], th[name])  # (G_obj, K, T)
            res.correct[name] = matched[valid].reshape(n_gt, -1)
        out.append(res)
    return out


def _n_criteria(name: str) -> int:
    if name == "vsd":
        return len(VSD_TAUS) * len(VSD_THRESHOLDS)
    return len(MSSD_THRESHOLDS) if name == "mssd" else len(MSPD_THRESHOLDS_PX)


@dataclass
class BopReport:
    """All per-(image, object) results of a data set, and their average recalls.

    Attributes:
        results: one :class:`ImageObjectResult` per evaluated (image, obj_id).
        errors: the errors computed (subset of :data:`BOP_ERRORS`).
    """

    results: list[ImageObjectResult]
    errors: tuple[str, ...] = BOP_ERRORS

    def n_gt(self, obj_id: int | None = None) -> int:
        """Valid gt instances (of one object, or all)."""
        return sum(r.n_gt for r in self.results if obj_id is None or r.obj_id == obj_id)

    def ar(self, name: str, obj_id: int | None = None) -> float:
        """AR of one error over the data set (or one object): NaN without valid gt or when
        ``name`` was not computed."""
        if name not in self.errors:
            return math.nan
        rows = [r.correct[name] for r in self.results if obj_id is None or r.obj_id == obj_id]
        rows = [c for c in rows if len(c)]
        if not rows:
            return math.nan
        return float(np.concatenate(rows).mean())

    def ar_all(self, obj_id: int | None = None) -> float:
        """AR = mean of AR_VSD, AR_MSSD, AR_MSPD; NaN unless all three were computed."""
        vals = [self.ar(e, obj_id) for e in BOP_ERRORS]
        if not all(math.isfinite(v) for v in vals):
            return math.nan
        return ar_bop(*vals)

    @property
    def obj_ids(self) -> list[int]:
        """Objects with at least one valid gt instance."""
        return sorted({r.obj_id for r in self.results if r.n_gt > 0})

    def summary(self, per_object: bool = False) -> dict[str, Any]:
        """``{"AR_MSSD", "AR_MSPD", "AR_VSD", "AR"}`` (NaN = not computed) plus counts, and
        ``"per_object": {obj_id: {...}}`` when asked."""

        def one(obj_id: int | None) -> dict[str, Any]:
            sel = [r for r in self.results if obj_id is None or r.obj_id == obj_id]
            return {
                "AR_MSSD": self.ar("mssd", obj_id),
                "AR_MSPD": self.ar("mspd", obj_id),
                "AR_VSD": self.ar("vsd", obj_id),
                "AR": self.ar_all(obj_id),
                "n_gt": sum(r.n_gt for r in sel),
                "n_estimates": sum(r.n_est for r in sel),
            }

        out = one(None)
        out["n_images"] = len({(r.scene_id, r.im_id) for r in self.results})
        out["errors"] = list(self.errors)
        if per_object:
            out["per_object"] = {str(o): one(o) for o in self.obj_ids}
        return out
