"""Tracking metrics (CAPTRA / CATRE tracking table): per frame 3D IoU of the predicted box with
the gt box, rotation and translation errors, 5°5cm accuracy; per category and overall.

"Overall" is the mean over the categories present (the papers average the per-category rows);
``all_frames`` pools every frame. IoU is the corrected NOCS IoU of :mod:`catre.geometry.boxes`
(axis-aligned boxes of the transformed corners), best of 20 rotations about the object y axis
for symmetric objects; rotation errors use the y-axis angle for those.

:func:`pair_tracking_results` turns per-frame results dicts (``catre track``'s ``results_*.pkl``)
into the arrays :func:`evaluate_tracking` takes: each tracked prediction is paired with its gt
object by ``track_inst_ids`` -> ``gt_inst_ids`` (the labelled instance ids, which ``catre track``
writes) when the file has both, otherwise by class and nearest gt translation (greedy one-to-one,
closest pairs first). ``catre track`` and ``catre eval tracking`` both use it, so their numbers
agree exactly. :func:`tracking_table` prints the per-category / overall table.

:func:`check_track_run` checks a ``catre track`` output folder before it is scored: its frames
must be the ones its ``tracking_metrics.json`` says the run wrote.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..data.formats.results import ImageResult, result_from_dict
from ..data.inits.sources import match_nearest
from ..data.io import natural_key
from ..geometry.boxes import aabb_iou_3d, transform_box
from ..geometry.symmetry import CATEGORIES, category_name, is_symmetric, y_symmetry_rotations
from .pose import rotation_error_deg, translation_error_cm

__all__ = [
    "TRACK_METRICS",
    "TrackingPairs",
    "TrackingReport",
    "box_iou_frames",
    "check_track_run",
    "evaluate_tracking",
    "pair_tracking_results",
    "tracking_table",
]


def box_iou_frames(
    R_pred: np.ndarray,
    t_pred: np.ndarray,
    s_pred: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    s_gt: np.ndarray,
    symmetric: np.ndarray | bool = False,
) -> np.ndarray:
    """Per-frame 3D IoU: ``R: (N, 3, 3)``, ``t: (N, 3)``, ``s: (N, 3)`` absolute sizes (metres),
    ``symmetric: (N,)`` or bool -> ``(N,)`` in [0, 1]."""
    R_pred, R_gt = np.asarray(R_pred, np.float64), np.asarray(R_gt, np.float64)
    gt = transform_box(s_gt, R_gt, t_gt)  # (N, 8, 3)
    iou = aabb_iou_3d(transform_box(s_pred, R_pred, t_pred), gt)
    sym = np.broadcast_to(np.asarray(symmetric, dtype=bool), iou.shape)
    if sym.any():
        Ry = y_symmetry_rotations(20)  # (20, 3, 3), right-multiplied: about the object's own y
        idx = np.flatnonzero(sym)
        rot = R_pred[idx, None] @ Ry[None]  # (M, 20, 3, 3)
        sp = np.asarray(s_pred, np.float64)[idx, None]
        tp = np.asarray(t_pred, np.float64)[idx, None]
        best = aabb_iou_3d(transform_box(sp, rot, tp), gt[idx, None]).max(axis=1)
        iou = iou.copy()
        iou[idx] = best
    return iou


@dataclass
class TrackingReport:
    """Tracking metrics; ``per_class[category]`` and ``overall`` hold ``miou`` (percent),
    ``rot_err_deg`` and ``trans_err_cm`` (means), ``acc_5deg_5cm`` (percent) and ``n_frames``.

    Attributes:
        per_class: metrics per category present.
        overall: mean over the categories present.
        all_frames: the same metrics pooled over every frame.
        iou: (N,) per-frame IoU; rot_err_deg: (N,); trans_err_cm: (N,).
    """

    per_class: dict[str, dict[str, float]]
    overall: dict[str, float]
    all_frames: dict[str, float]
    iou: np.ndarray
    rot_err_deg: np.ndarray
    trans_err_cm: np.ndarray

    def summary(self) -> dict[str, object]:
        """JSON-ready: ``overall`` keys at top level, plus ``per_class`` and ``all_frames``."""
        return {**self.overall, "per_class": self.per_class, "all_frames": self.all_frames}


def _metrics(iou: np.ndarray, re: np.ndarray, te: np.ndarray) -> dict[str, float]:
    return {
        "miou": 100.0 * float(np.mean(iou)),
        "rot_err_deg": float(np.mean(re)),
        "trans_err_cm": float(np.mean(te)),
        "acc_5deg_5cm": 100.0 * float(np.mean((re <= 5.0) & (te <= 5.0))),
        "n_frames": float(len(iou)),
    }


def evaluate_tracking(
    R_pred: np.ndarray,
    t_pred: np.ndarray,
    s_pred: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    s_gt: np.ndarray,
    categories: Sequence[str | int] | np.ndarray,
    handle_visible: Sequence[bool] | np.ndarray | None = None,
) -> TrackingReport:
    """Tracking metrics over frames (of any number of sequences, concatenated).

    Args:
        R_pred, R_gt: (N, 3, 3); t_pred, t_gt: (N, 3) metres; s_pred, s_gt: (N, 3) absolute
            box sizes (metres).
        categories: (N,) category names or NOCS class ids.
        handle_visible: (N,) mug handle visibility (default visible: mugs not symmetric).
    """
    R_pred = np.asarray(R_pred, np.float64)
    n = len(R_pred)
    if n == 0:
        raise ValueError("no frames to evaluate")
    for name, a, tail in (
        ("R_pred", R_pred, (3, 3)),
        ("t_pred", t_pred, (3,)),
        ("s_pred", s_pred, (3,)),
        ("R_gt", R_gt, (3, 3)),
        ("t_gt", t_gt, (3,)),
        ("s_gt", s_gt, (3,)),
    ):
        if np.shape(a) != (n, *tail):
            raise ValueError(f"{name} must have shape {(n, *tail)}, got {np.shape(a)}")
    cats = [c if isinstance(c, str) else category_name(int(c)) for c in categories]
    if len(cats) != n:
        raise ValueError(f"categories must have {n} entries, got {len(cats)}")
    hv = np.ones(n, bool) if handle_visible is None else np.asarray(handle_visible, bool).reshape(-1)
    if len(hv) != n:
        raise ValueError(f"handle_visible must have {n} entries, got {len(hv)}")
    sym = np.array([is_symmetric(c, h) for c, h in zip(cats, hv, strict=True)])
    iou = box_iou_frames(R_pred, t_pred, s_pred, R_gt, t_gt, s_gt, sym)
    re = rotation_error_deg(R_pred, R_gt, sym)
    te = translation_error_cm(t_pred, t_gt)
    cat_arr = np.array(cats)
    per_class = {}
    for c in CATEGORIES:
        m = cat_arr == c
        if m.any():
            per_class[c] = _metrics(iou[m], re[m], te[m])
    keys = ("miou", "rot_err_deg", "trans_err_cm", "acc_5deg_5cm")
    overall = {k: float(np.mean([v[k] for v in per_class.values()])) for k in keys}
    overall["n_frames"] = float(n)
    return TrackingReport(per_class, overall, _metrics(iou, re, te), iou, re, te)


# ----------------------------------------------------------------------------- pairing
@dataclass
class TrackingPairs:
    """Tracked predictions paired with their gt objects: one row per (frame, tracked object).

    Attributes:
        R_pred, R_gt: (N, 3, 3); t_pred, t_gt: (N, 3) metres; s_pred, s_gt: (N, 3) absolute box
            sizes (metres).
        categories: (N,) category of each row (the gt object's).
        handle_visible: (N,) bool, the gt mug handle visibility.
        frame_ids: (N,) frame of each row.
        track_ids: (N,) int track id (``track_inst_ids``), -1 where the file has none.
        status: (N,) ``track_status`` of each row, "" where the file has none.
        paired_by: (N,) ``"track_inst_ids"`` or ``"nearest"``.
        n_frames: number of results (images) read.
        unpaired_pred: ``"frame: prediction i: why"`` for predictions left without a gt object.
        untracked_gt: number of gt objects without a paired prediction (not tracked there).
    """

    R_pred: np.ndarray
    t_pred: np.ndarray
    s_pred: np.ndarray
    R_gt: np.ndarray
    t_gt: np.ndarray
    s_gt: np.ndarray
    categories: list[str]
    handle_visible: np.ndarray
    frame_ids: list[str]
    track_ids: np.ndarray
    status: list[str]
    paired_by: list[str]
    n_frames: int = 0
    unpaired_pred: list[str] = field(default_factory=list)
    untracked_gt: int = 0

    def __len__(self) -> int:
        return len(self.R_pred)

    def evaluate(self) -> TrackingReport:
        """:func:`evaluate_tracking` of the paired rows (ValueError when there are none)."""
        return evaluate_tracking(
            self.R_pred, self.t_pred, self.s_pred, self.R_gt, self.t_gt, self.s_gt,
            self.categories, self.handle_visible,
        )  # fmt: skip

    def summary(self) -> dict[str, Any]:
        """JSON-ready counts of the pairing."""
        return {
            "images": self.n_frames,
            "pairs": len(self),
            "paired_by_track_inst_ids": sum(p == "track_inst_ids" for p in self.paired_by),
            "paired_by_nearest": sum(p == "nearest" for p in self.paired_by),
            "unpaired_predictions": len(self.unpaired_pred),
            "untracked_gt_objects": self.untracked_gt,
        }


def _ids(extra: Mapping[str, Any], key: str, n: int, where: str) -> np.ndarray | None:
    if key not in extra:
        return None
    a = np.asarray(extra[key]).reshape(-1)
    if len(a) != n:
        raise ValueError(f"{where}: {key} has {len(a)} entries for {n} objects")
    return a.astype(np.int64)


def pair_tracking_results(results: Iterable[Mapping[str, Any] | Any]) -> TrackingPairs:
    """Pair every prediction of per-frame results with its gt object (see the module doc).

    Args:
        results: results dicts (``results_*.pkl`` contents, e.g. from
            :func:`catre.data.formats.results.read_raw_results`) or
            :class:`~catre.data.formats.results.ImageResult` objects. Rows are ordered by frame id
            (natural order), then prediction index, whatever the input order, so the means are
            bit-identical however the files were listed.

    Returns:
        :class:`TrackingPairs` (N rows).

    Raises:
        ValueError: a file names one track twice in a frame, or a track id's gt object has
        another class than the prediction (the file contradicts itself).
    """
    parsed = [r if isinstance(r, ImageResult) else result_from_dict(r) for r in results]
    names = [
        r.frame_id or (str(r.source) if r.source is not None else f"image {i}") for i, r in enumerate(parsed)
    ]
    order = sorted(range(len(parsed)), key=lambda i: natural_key(names[i]))  # stable
    rows: dict[str, list[Any]] = {
        k: [] for k in ("R", "t", "s", "Rg", "tg", "sg", "cat", "hv", "f", "id", "st", "by")
    }
    unpaired: list[str] = []
    untracked = 0
    for k in order:
        r, name = parsed[k], names[k]
        where = str(r.source) if r.source is not None else name
        track_ids = _ids(r.extra, "track_inst_ids", len(r.pred), where)
        gt_ids = _ids(r.extra, "gt_inst_ids", len(r.gt), where)
        status = list(r.extra.get("track_status", [""] * len(r.pred)))
        if len(status) != len(r.pred):
            raise ValueError(f"{where}: track_status has {len(status)} entries for {len(r.pred)} predictions")
        match: dict[int, int] = {}  # pred index -> gt index
        by = "track_inst_ids"
        if track_ids is not None and gt_ids is not None:
            gt_of = {int(g): j for j, g in enumerate(gt_ids)}
            if len(gt_of) != len(gt_ids):
                raise ValueError(f"{where}: gt_inst_ids has duplicates: {gt_ids.tolist()}")
            if len(set(track_ids.tolist())) != len(track_ids):
                raise ValueError(f"{where}: track_inst_ids names a track twice: {track_ids.tolist()}")
            for i, tid in enumerate(track_ids.tolist()):
                j = gt_of.get(int(tid))
                if j is None:
                    unpaired.append(f"{name}: prediction {i}: track {tid} is not a gt instance of the frame")
                    continue
                if r.gt[j].category != r.pred[i].category:
                    raise ValueError(
                        f"{where}: prediction {i} ({r.pred[i].category}) and its gt instance {tid} "
                        f"({r.gt[j].category}) disagree on the class"
                    )
                match[i] = j
        else:
            # no instance ids to go by: the closest gt object of the same class
            by = "nearest"
            pairs = match_nearest(
                [o.category for o in r.pred], np.array([o.t for o in r.pred]).reshape(-1, 3),
                [o.category for o in r.gt], np.array([o.t for o in r.gt]).reshape(-1, 3),
            )  # fmt: skip
            match = dict(pairs)
            unpaired += [
                f"{name}: prediction {i}: no gt {o.category} left to pair with"
                for i, o in enumerate(r.pred)
                if i not in match
            ]
        untracked += len(r.gt) - len(match)
        for i, j in sorted(match.items()):
            p, g = r.pred[i], r.gt[j]
            for key, v in (("R", p.R), ("t", p.t), ("s", p.size), ("Rg", g.R), ("tg", g.t), ("sg", g.size)):
                rows[key].append(v)
            rows["cat"].append(g.category)
            rows["hv"].append(g.handle_visible)
            rows["f"].append(name)
            rows["id"].append(int(track_ids[i]) if track_ids is not None else -1)
            rows["st"].append(str(status[i]))
            rows["by"].append(by)

    def stack(key: str, tail: tuple[int, ...]) -> np.ndarray:
        return np.stack(rows[key]) if rows[key] else np.zeros((0, *tail))

    return TrackingPairs(
        R_pred=stack("R", (3, 3)), t_pred=stack("t", (3,)), s_pred=stack("s", (3,)),
        R_gt=stack("Rg", (3, 3)), t_gt=stack("tg", (3,)), s_gt=stack("sg", (3,)),
        categories=rows["cat"], handle_visible=np.array(rows["hv"], dtype=bool),
        frame_ids=rows["f"], track_ids=np.array(rows["id"], dtype=np.int64), status=rows["st"],
        paired_by=rows["by"], n_frames=len(parsed), unpaired_pred=unpaired, untracked_gt=untracked,
    )  # fmt: skip


# ----------------------------------------------------------------------------- run folders
#: What ``catre track`` writes last, once every frame's results file is written.
TRACK_METRICS = "tracking_metrics.json"
_SHOWN = 6  # frame ids a message lists


def _listed(ids: Sequence[str]) -> str:
    more = f", ... ({len(ids)} in all)" if len(ids) > _SHOWN else ""
    return ", ".join(ids[:_SHOWN]) + more


def _recorded_frames(path: Path) -> tuple[list[str] | None, int | None]:
    """``(frame_ids, frames)`` of a ``tracking_metrics.json`` (either None where it records none),
    validated: ValueError naming the file."""
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not a readable catre track metrics file ({exc})") from None
    if not isinstance(m, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(m).__name__}")
    ids, frames = m.get("frame_ids"), m.get("frames")
    if ids is not None and not (isinstance(ids, list) and all(isinstance(f, str) for f in ids)):
        raise ValueError(f"{path}: 'frame_ids' must be a list of frame ids, got {ids!r:.80}")
    if frames is not None and (isinstance(frames, bool) or not isinstance(frames, int) or frames < 0):
        raise ValueError(f"{path}: 'frames' must be a whole number >= 0, got {frames!r}")
    return ids, frames


def check_track_run(path: str | os.PathLike[str], results: Sequence[Mapping[str, Any]]) -> list[str]:
    """Check a ``catre track`` output folder against what its run recorded before it is scored.

    ``tracking_metrics.json`` (written last) lists the frames the run wrote (``frame_ids``; files
    of older versions only count them, ``frames``). A deleted results file, or a killed re-run
    over the folder, would otherwise be scored as if it were the run.

    Args:
        path: what ``catre eval tracking`` was given; only a directory of ``results_*.pkl``
            files is checked (one pickle: nothing to check).
        results: the per-frame dicts read from it (:func:`~catre.data.formats.results.read_raw_results`).

    Returns:
        Warnings: the folder has no :data:`TRACK_METRICS` (the run did not finish, or the folder
        is no ``catre track`` output), so the frames present are scored as they are.

    Raises:
        ValueError: the frames present are not the frames the run recorded (the missing or extra
            ones named), or the metrics file is unreadable.
    """
    p = Path(path)
    if not p.is_dir() or not any(p.glob("results_*.pkl")):
        return []
    metrics = p / TRACK_METRICS
    if not metrics.is_file():
        return [f"{p} has no {TRACK_METRICS}: the catre track run that wrote it did not finish "
                "(killed or failed?); the scores below cover the frames present"]  # fmt: skip
    ids, frames = _recorded_frames(metrics)
    advice = ("(files deleted or added after the run, or a killed re-run over its folder?); the scores "
              "would not be the run's: rerun catre track, or evaluate a complete copy")  # fmt: skip
    present = [str(d.get("image_path")) for d in results]
    if ids is not None:
        have, want = set(present), set(ids)
        missing = [f for f in ids if f not in have]
        extra = sorted((f for f in have if f not in want), key=natural_key)
        if missing or extra:
            why = "; ".join(
                [f"missing: {_listed(missing)}"] * bool(missing)
                + [f"not the run's: {_listed(extra)}"] * bool(extra)
            )
            raise ValueError(
                f"{p}: the folder's frames are not the {len(ids)} that {metrics} records ({why}) {advice}"
            )
    elif frames is not None and frames != len(present):
        raise ValueError(
            f"{p}: {metrics} records {frames} frames written by the catre track run, but the folder holds "
            f"the results of {len(present)} {advice}"
        )
    return []


# ----------------------------------------------------------------------------- table
_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("n_frames", "frames", "{:.0f}"),
    ("miou", "mIoU", "{:.1f}"),
    ("rot_err_deg", "R err (deg)", "{:.2f}"),
    ("trans_err_cm", "t err (cm)", "{:.2f}"),
    ("acc_5deg_5cm", "5°5cm", "{:.1f}"),
)


def tracking_table(
    report: TrackingReport, per_class: bool = True, fmt: Literal["text", "markdown"] = "text"
) -> str:
    """The tracking table: one row per category (``per_class``), then ``overall`` (the mean over
    the categories, as the papers report it) and ``all frames`` (pooled over every frame)."""
    if fmt not in ("text", "markdown"):
        raise ValueError(f"fmt must be 'text' or 'markdown', got {fmt!r}")
    rows = [*(report.per_class.items() if per_class else ()), ("overall", report.overall)]
    rows.append(("all frames", report.all_frames))
    header = ["category", *(c[1] for c in _COLUMNS)]
    body = [[name, *(f.format(m[k]) for k, _, f in _COLUMNS)] for name, m in rows]
    if fmt == "markdown":
        lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
        return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in body]) + "\n"
    widths = [max(len(r[i]) for r in [header, *body]) for i in range(len(header))]

    def line(r: list[str]) -> str:
        return "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True))
        )

    out = [line(header), "-" * len(line(header)), *(line(r) for r in body)]
    return "\n".join(out) + "\n"
