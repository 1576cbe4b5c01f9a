"""Prediction files users already have (DESIGN.md §8): per-image ``results_*.pkl`` and the init JSON.

(a) ``results_*.pkl`` (NOCS / SPD / DualPoseNet / SGPA): one dict per image with ``gt_*`` and
``pred_*`` arrays; ``*_RTs`` are 4x4 with rotation block ``nocs_scale * R`` and ``*_scales`` are
normalised extents, so the absolute size is ``scales * cbrt(det(RT[:3, :3]))``. Reading gives
:class:`ImageResult`; writing produces the arrays SPD's ``compute_mAP`` reads (right dtypes, empty
arrays shaped ``(0, 4, 4)`` etc.). Unknown keys are kept; unchanged objects are written back
bit-for-bit from their source arrays.

(b) The reference CATRE init-pose JSON: ``{"scene_k/XXXX": [{"obj_id", "pose_est" (3x4),
"scale_est" (absolute size), "bbox_est" (x1, y1, x2, y2), "score", "mug_handle",
"segmentation" (COCO RLE)}, ...]}``.

A prediction whose pose is no pose (NaN/inf, a reflection, a block that is not a scaled rotation,
a non-positive size) is refused by default; ``bad_poses="keep"`` (the init readers of
``catre refine``) keeps it with its values as given and the reason in
``extra[POSE_ERROR_KEY]``, and ``bad_poses="flagged"`` (the evaluation) keeps only those the file
itself reports as unusable inits (:func:`bad_init_flags`): one bad object never refuses a run.

Only formats live here; pose conversions are :func:`catre.geometry.transforms.pose_from_srt` /
:func:`~catre.geometry.transforms.srt_from_pose`.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import re
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pycocotools import mask as mask_utils

from ...checks import ROTATION_ATOL, as_real_array, as_whole_array, check_id
from ...geometry.boxes import mask_box
from ...geometry.rotations import is_rotation
from ...geometry.symmetry import CATEGORIES
from ...geometry.transforms import pose_from_srt
from ..io import atomic_write_bytes, atomic_write_text, load_json, natural_key
from ..observation import FailReason
from ..pickles import load_pickle
from ..types import ObjectAnnotation, ReadReport

__all__ = [
    "MAX_RLE_PIXELS",
    "POSE_ERROR_KEY",
    "REFINE_REASONS_KEY",
    "BadPoses",
    "ImageResult",
    "bad_init_flags",
    "decode_rle",
    "encode_rle",
    "pose_problem",
    "read_init_json",
    "read_results_dir",
    "read_results_pkl",
    "result_from_dict",
    "result_to_dict",
    "write_init_json",
    "write_results_pkl",
]

_GT_KEYS = ("gt_class_ids", "gt_bboxes", "gt_RTs", "gt_scales", "gt_handle_visibility")
_PRED_KEYS = ("pred_class_ids", "pred_bboxes", "pred_scores", "pred_RTs", "pred_scales")
STANDARD_KEYS: tuple[str, ...] = ("image_path", *_GT_KEYS, *_PRED_KEYS)

# What SPD's evaluation writes (mrcnn ids/boxes int32, scores float32, poses float64).
_DEFAULT_DTYPES: dict[str, np.dtype] = {
    "gt_class_ids": np.dtype(np.int32),
    "gt_bboxes": np.dtype(np.int32),
    "gt_RTs": np.dtype(np.float64),
    "gt_scales": np.dtype(np.float64),
    "gt_handle_visibility": np.dtype(np.int32),
    "pred_class_ids": np.dtype(np.int32),
    "pred_bboxes": np.dtype(np.int32),
    "pred_scores": np.dtype(np.float32),
    "pred_RTs": np.dtype(np.float64),
    "pred_scales": np.dtype(np.float64),
}
#: Results-file key of the per-prediction failure codes ``catre refine`` writes ("" when refined).
REFINE_REASONS_KEY = "refine_reasons"
#: ``ObjectAnnotation.extra`` key of why a kept prediction's pose is no pose (``bad_poses="keep"``).
POSE_ERROR_KEY = "pose_error"
#: What a reader does with a prediction whose pose is no pose (module doc).
BadPoses = Literal["refuse", "keep", "flagged"]
#: Most pixels an RLE mask may have (4096 x 4096): a larger ``size`` is refused before decoding.
MAX_RLE_PIXELS = 1 << 24

_TAIL = {
    "class_ids": (),
    "bboxes": (4,),
    "RTs": (4, 4),
    "scales": (3,),
    "scores": (),
    "handle_visibility": (),
}


@dataclass
class ImageResult:
    """Ground truth and predictions of one image, as in one ``results_*.pkl``.

    Attributes:
        gt: ground-truth objects (``inst_id`` = index in the gt arrays).
        pred: predicted objects (``inst_id`` = index in the pred arrays; ``score`` set).
        image_path: the file's ``image_path`` (e.g. ``data/real/test/scene_1/0000``) or None.
        frame_id: ``"scene_1/0000"`` parsed from ``image_path`` or the file name, or None.
        extra: every other key of the source dict, kept verbatim (e.g. per-iteration poses).
        dtypes: dtype of each standard array in the source file (reused on write).
        key_order: key order of the source dict (reused on write).
        source: the file it was read from.
    """

    gt: list[ObjectAnnotation] = field(default_factory=list)
    pred: list[ObjectAnnotation] = field(default_factory=list)
    image_path: str | None = None
    frame_id: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    dtypes: dict[str, np.dtype] = field(default_factory=dict)
    key_order: list[str] = field(default_factory=list)
    source: Path | None = None


_FRAME_RE = re.compile(r"(scene_\d+)[/_\\](\d+)")


def _frame_id(image_path: str | None, source: Path | None) -> str | None:
    for s in (image_path, source.stem if source is not None else None):
        if s:
            m = list(_FRAME_RE.finditer(str(s)))
            if m:
                return f"{m[-1].group(1)}/{m[-1].group(2)}"
    if image_path:
        parts = str(image_path).replace("\\", "/").rstrip("/").split("/")
        if len(parts) >= 2:
            return "/".join(parts[-2:])
    return None


def _category(class_id: int, where: str) -> str:
    if not 1 <= class_id <= len(CATEGORIES):
        raise ValueError(f"{where}: class id {class_id} is not a NOCS class id (1..{len(CATEGORIES)})")
    return CATEGORIES[class_id - 1]


def _array(d: Mapping[str, Any], key: str, n: int | None, where: str) -> np.ndarray:
    """``d[key]`` as an array of real numbers (bools too for the handle flags) with the tail
    shape of its kind; ``n`` rows when given. Values are checked per entry by the caller."""
    kind = key.split("_", 1)[1]
    tail = _TAIL[kind]
    try:
        a = np.asarray(d[key])
    except (TypeError, ValueError) as exc:  # ragged
        raise ValueError(f"{where}: {key} is not an array: {exc}") from None
    if a.size == 0:
        a = a.reshape((0, *tail))
    if a.dtype.kind not in ("biuf" if kind == "handle_visibility" else "iuf"):
        raise ValueError(f"{where}: {key} must hold real numbers, got dtype {a.dtype}")
    if a.ndim != 1 + len(tail) or a.shape[1:] != tail or (n is not None and a.shape[0] != n):
        want = f"({n if n is not None else 'N'}{''.join(f', {x}' for x in tail)}{',' if not tail else ''})"
        raise ValueError(f"{where}: {key} has shape {a.shape}, expected {want}")
    return a


def _objects(
    d: Mapping[str, Any], prefix: str, where: str, report: ReadReport | None, bad_poses: BadPoses = "refuse"
) -> tuple[list[ObjectAnnotation], dict[str, np.dtype]]:
    """Objects of one side (``gt`` or ``pred``) of a results dict; ``bad_poses`` (module doc)
    applies to the predictions only: a gt that is no pose is always refused."""
    required = [f"{prefix}_class_ids", f"{prefix}_RTs", f"{prefix}_scales"]
    if prefix == "pred":
        required.append("pred_scores")
    missing = [k for k in required if k not in d]
    if missing:
        raise ValueError(f"{where}: missing keys {missing}")
    ids = _array(d, f"{prefix}_class_ids", None, where)
    n = len(ids)
    RTs = _array(d, f"{prefix}_RTs", n, where)
    scales = _array(d, f"{prefix}_scales", n, where)
    dtypes = {f"{prefix}_class_ids": ids.dtype, f"{prefix}_RTs": RTs.dtype, f"{prefix}_scales": scales.dtype}
    bboxes = scores = hv = None
    if f"{prefix}_bboxes" in d:
        bboxes = _array(d, f"{prefix}_bboxes", n, where)
        dtypes[f"{prefix}_bboxes"] = bboxes.dtype
    if prefix == "pred":
        scores = _array(d, "pred_scores", n, where)
        dtypes["pred_scores"] = scores.dtype
    elif "gt_handle_visibility" in d:
        hv = _array(d, "gt_handle_visibility", n, where)
        dtypes["gt_handle_visibility"] = hv.dtype
    flagged = bad_init_flags(d, n) if prefix == "pred" and bad_poses == "flagged" else np.zeros(n, bool)
    out: list[ObjectAnnotation] = []
    for i in range(n):
        w = f"{where}: {prefix} entry {i}"
        try:
            cls = check_id(ids[i], f"{w}: {prefix}_class_ids")
            RT = np.asarray(RTs[i], dtype=np.float64)
            sc = np.asarray(scales[i], dtype=np.float64)
            problem = pose_problem(RT, sc, prefix)
            if problem is not None and not (prefix == "pred" and (bad_poses == "keep" or flagged[i])):
                raise ValueError(f"{w}: {problem}")
            R, t, size, nocs_scale = _as_given(RT, sc)
            category = _category(cls, w)
            # a NaN score or box would be copied through refine and refused only by the evaluation
            if scores is not None and not np.isfinite(scores[i]):
                raise ValueError(f"{w}: pred_scores is {scores[i]}, not a finite number")
            if bboxes is not None and not np.all(np.isfinite(bboxes[i])):
                raise ValueError(f"{w}: {prefix}_bboxes {bboxes[i].tolist()} contain NaN or inf")
            if hv is not None and hv[i] not in (0, 1):  # 2 or -1 would read as True
                raise ValueError(f"{w}: gt_handle_visibility must be 0 / 1, got {hv[i]}")
        except ValueError as exc:
            if report is None:
                raise
            report.skip(f"invalid_{prefix}", str(exc))
            continue
        # The source arrays let an unchanged object be written back bit-for-bit.
        extra: dict[str, Any] = {"nocs_scale": nocs_scale, "RT": RT, "scales": sc}
        if problem is not None:  # kept as given, never refined: the reason travels with it
            extra[POSE_ERROR_KEY] = f"{w}: {problem}"
        out.append(
            ObjectAnnotation(
                inst_id=i,
                category=category,
                class_id=cls,
                R=R,
                t=t,
                size=size,
                handle_visible=bool(hv[i]) if hv is not None else True,
                bbox=tuple(bboxes[i].tolist()) if bboxes is not None else None,
                score=float(scores[i]) if scores is not None else None,
                extra=extra,
            )
        )
    return out, dtypes


def pose_problem(RT: np.ndarray, scales: np.ndarray, prefix: str = "pred") -> str | None:
    """Why ``RT (4, 4)`` / ``scales (3,)`` of a results file are no pose, or None when they are one:
    NaN / inf, a rotation block with ``det <= 0`` (a reflection), a block that is not a scaled
    rotation (tolerance :data:`catre.checks.ROTATION_ATOL`), a non-positive size. ``prefix``
    (``pred`` / ``gt``) names the keys in the message."""
    RT, sc = np.asarray(RT, dtype=np.float64), np.asarray(scales, dtype=np.float64)
    if not (np.all(np.isfinite(RT)) and np.all(np.isfinite(sc))):
        return f"{prefix}_RTs / {prefix}_scales contain NaN or inf"
    det = float(np.linalg.det(RT[:3, :3]))
    if not det > 0:
        return f"{prefix}_RTs rotation block has det {det:.4g} <= 0"
    R, _, size = pose_from_srt(RT, sc)
    if not bool(is_rotation(R, atol=ROTATION_ATOL)):
        return f"{prefix}_RTs rotation block is not a scaled rotation"
    if not np.all(size > 0):
        return f"size {size.tolist()} must be positive"
    return None


def _as_given(RT: np.ndarray, scales: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """``(R, t, size, nocs_scale)`` of a results-file pose (:func:`pose_from_srt`), for any values:
    where ``det <= 0`` or NaN the block is divided by ``|cbrt(det)|`` (1 when that is 0 or NaN), so a
    kept bad pose stays what it was (a reflection stays one) and never raises."""
    with np.errstate(invalid="ignore", over="ignore"):
        det = float(np.linalg.det(RT[:3, :3])) if np.all(np.isfinite(RT[:3, :3])) else math.nan
    if det > 0:
        R, t, size = pose_from_srt(RT, scales)
        return R, t, size, math.cbrt(det)
    scale = abs(math.cbrt(det)) if math.isfinite(det) and det != 0 else 1.0
    return RT[:3, :3] / scale, RT[:3, 3].copy(), scales * scale, scale


def bad_init_flags(d: Mapping[str, Any], n: int) -> np.ndarray:
    """``(n,)`` bool: the predictions of results dict ``d`` that the file reports as unusable inits
    kept as given (``d[REFINE_REASONS_KEY][i] == "bad_init"``, what ``catre refine`` writes). All
    False without that key, or when it does not hold ``n`` entries (nothing is then trusted)."""
    reasons = d.get(REFINE_REASONS_KEY)
    flags = np.zeros(n, dtype=bool)
    if isinstance(reasons, list | tuple | np.ndarray) and len(reasons) == n:
        flags[:] = [str(r) == FailReason.BAD_INIT.value for r in reasons]
    return flags


def _check_bad_poses(bad_poses: str) -> None:
    if bad_poses not in ("refuse", "keep", "flagged"):
        raise ValueError(f"bad_poses must be 'refuse', 'keep' or 'flagged', got {bad_poses!r}")


def result_from_dict(
    d: Mapping[str, Any],
    source: str | os.PathLike[str] | None = None,
    report: ReadReport | None = None,
    bad_poses: BadPoses = "refuse",
) -> ImageResult:
    """Parse one results dict (see module doc). ``report``: skip invalid objects into it instead
    of raising (skipped objects are then missing from a written-back file).

    Arrays must hold real numbers of the right shapes (a ``ValueError`` naming the key); per
    object, a class id that is not a whole NOCS id, a NaN/inf score or box, a handle flag other
    than 0 / 1, or a pose that is no pose (:func:`pose_problem`) is an invalid object, except a
    prediction's pose that ``bad_poses`` keeps: ``"keep"`` every such prediction, ``"flagged"``
    those :func:`bad_init_flags` marks; a kept one has its values as given (``extra["RT"]``,
    ``extra["scales"]`` written back bit for bit) and the reason in ``extra[POSE_ERROR_KEY]``."""
    _check_bad_poses(bad_poses)
    src = Path(source) if source is not None else None
    where = str(src) if src is not None else "results dict"
    if not isinstance(d, Mapping):
        raise ValueError(f"{where}: expected a dict, got {type(d).__name__}")
    gt, dt_gt = _objects(d, "gt", where, report)
    pred, dt_pred = _objects(d, "pred", where, report, bad_poses)
    image_path = d.get("image_path")
    image_path = str(image_path) if image_path is not None else None
    return ImageResult(
        gt=gt,
        pred=pred,
        image_path=image_path,
        frame_id=_frame_id(image_path, src),
        extra={k: v for k, v in d.items() if k not in STANDARD_KEYS},
        dtypes={**dt_gt, **dt_pred},
        key_order=list(d.keys()),
        source=src,
    )


def read_results_pkl(
    path: str | os.PathLike[str], report: ReadReport | None = None, bad_poses: BadPoses = "refuse"
) -> ImageResult:
    """Read one per-image ``results_*.pkl`` (use :func:`read_results_dir` for a list pickle);
    ``bad_poses``: :func:`result_from_dict`."""
    p = Path(path)
    d = load_pickle(p)
    if isinstance(d, list):
        raise ValueError(f"{p} holds a list of {len(d)} results; read it with read_results_dir()")
    return result_from_dict(d, p, report, bad_poses)


def read_results_dir(
    path: str | os.PathLike[str], report: ReadReport | None = None, bad_poses: BadPoses = "refuse"
) -> list[ImageResult]:
    """Read every ``results_*.pkl`` of a directory (natural order), or one pickle holding a dict
    or a list of dicts. Each file may itself hold a list (SPD's ``compute_mAP`` accepts both).
    ``bad_poses``: :func:`result_from_dict`."""
    _check_bad_poses(bad_poses)
    p = Path(path)
    if p.is_file():
        files = [p]
    elif p.is_dir():
        files = sorted(p.glob("results_*.pkl"), key=lambda f: natural_key(f.name))
        if not files:
            raise FileNotFoundError(f"no results_*.pkl files in {p}")
    else:
        raise FileNotFoundError(f"results path not found: {p}")
    out: list[ImageResult] = []
    for f in files:
        d = load_pickle(f)
        items = d if isinstance(d, list) else [d]
        out.extend(result_from_dict(item, f, report, bad_poses) for item in items)
    return out


def _nocs_form(obj: ObjectAnnotation) -> tuple[np.ndarray, np.ndarray]:
    """``(RT (4, 4), scales (3,))`` of an object, from its source arrays when it is unchanged."""
    RT0, sc0 = obj.extra.get("RT"), obj.extra.get("scales")
    if RT0 is not None and sc0 is not None and np.shape(RT0) == (4, 4) and np.shape(sc0) == (3,):
        R0, t0, s0, _ = _as_given(np.asarray(RT0, np.float64), np.asarray(sc0, np.float64))
        # equal_nan: a kept NaN init is unchanged too, and goes back as given
        if all(np.array_equal(a, b, equal_nan=True) for a, b in ((R0, obj.R), (t0, obj.t), (s0, obj.size))):
            return np.asarray(RT0), np.asarray(sc0)
    # Keep the source's split of size into nocs_scale * scales when known (SPD's scales are not
    # unit-diagonal); otherwise the NOCS convention nocs_scale = box diagonal.
    scale = float(obj.extra.get("nocs_scale") or np.linalg.norm(obj.size))
    if not (np.isfinite(scale) and scale > 0):
        if POSE_ERROR_KEY not in obj.extra:
            raise ValueError(f"object {obj.inst_id}: cannot write a non-positive size {obj.size.tolist()}")
        scale = 1.0  # a kept bad init (NaN size): its values as given, R and size unscaled
    RT = np.eye(4)
    RT[:3, :3] = scale * obj.R
    RT[:3, 3] = obj.t
    return RT, obj.size / scale


def result_to_dict(result: ImageResult, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The results dict of ``result`` (arrays as SPD's evaluation reads them) plus ``extra``."""
    extra = dict(extra or {})
    clash = sorted(set(extra) & set(STANDARD_KEYS))
    if clash:
        raise ValueError(f"extra must not override the standard keys {clash}")
    dt = {**_DEFAULT_DTYPES, **result.dtypes}
    arrays: dict[str, Any] = {}
    for prefix, objs in (("gt", result.gt), ("pred", result.pred)):
        forms = [_nocs_form(o) for o in objs]
        n = len(objs)
        arrays[f"{prefix}_class_ids"] = np.array([o.class_id for o in objs], dtype=dt[f"{prefix}_class_ids"])
        arrays[f"{prefix}_RTs"] = np.array([f[0] for f in forms], dtype=dt[f"{prefix}_RTs"]).reshape(n, 4, 4)
        arrays[f"{prefix}_scales"] = np.array([f[1] for f in forms], dtype=dt[f"{prefix}_scales"]).reshape(
            n, 3
        )
        no_box = [o.inst_id for o in objs if o.bbox is None]
        if prefix == "pred" and no_box:
            # SPD's compute_mAP reads pred_bboxes unconditionally: refuse rather than invent boxes.
            raise ValueError(f"pred objects {no_box} have no bbox; pred_bboxes is required")
        if not no_box:
            boxes = [list(o.bbox) for o in objs]  # type: ignore[arg-type]
            arrays[f"{prefix}_bboxes"] = np.array(boxes, dtype=dt[f"{prefix}_bboxes"]).reshape(n, 4)
        if prefix == "gt":
            hv = [int(o.handle_visible) for o in objs]
            arrays["gt_handle_visibility"] = np.array(hv, dtype=dt["gt_handle_visibility"]).reshape(n)
        else:
            no_score = [o.inst_id for o in objs if o.score is None]
            if no_score:
                raise ValueError(f"pred objects {no_score} have no score; pred_scores is required")
            arrays["pred_scores"] = np.array([o.score for o in objs], dtype=dt["pred_scores"]).reshape(n)
    if result.image_path is not None:
        arrays["image_path"] = result.image_path
    content = {**result.extra, **arrays, **extra}
    # Source key order first so that a read -> write round trip pickles to the same bytes.
    order = [k for k in result.key_order if k in content] + [k for k in content if k not in result.key_order]
    return {k: content[k] for k in order}


def write_results_pkl(
    path: str | os.PathLike[str], result: ImageResult, extra: Mapping[str, Any] | None = None
) -> Path:
    """Write ``result`` as one ``results_*.pkl`` readable by SPD/NOCS ``compute_mAP``.

    ``extra``: additional keys stored alongside (must not clash with the standard keys).
    Returns the path written.
    """
    d = result_to_dict(result, extra)
    # temp file + rename: a killed run never leaves a truncated results file behind
    return atomic_write_bytes(path, pickle.dumps(d, protocol=pickle.HIGHEST_PROTOCOL))


# ----------------------------------------------------------------------------- init JSON
def _compressed_counts(counts: bytes, where: str, total: int) -> list[int]:
    """The run lengths of a COCO compressed RLE string (pycocotools' format), checked: each run is
    written as 5-bit groups (low group first) in characters ``chr(48 + group)``, bit 5 meaning
    "more groups follow" and bit 4 of the last group the sign; from the third run on, a run is
    stored as its difference to the run two before."""
    runs: list[int] = []
    value = shift = 0
    for ch in counts:
        c = ch - 48
        if not 0 <= c < 64:
            raise ValueError(f"{where}: counts hold {chr(ch)!r}, not a compressed RLE character")
        value |= (c & 0x1F) << shift
        shift += 5
        if c & 0x20:
            if shift > 30:  # longer than any run of a mask within MAX_RLE_PIXELS
                raise ValueError(f"{where}: counts hold a run longer than the mask")
            continue
        if c & 0x10:
            value -= 1 << shift
        if len(runs) > 2:
            value += runs[-2]
        if not 0 <= value <= total:
            raise ValueError(f"{where}: counts hold a run of {value} pixels in a mask of {total}")
        runs.append(value)
        value = shift = 0
    if shift:
        raise ValueError(f"{where}: counts end inside a run (truncated)")
    return runs


def decode_rle(
    seg: Mapping[str, Any],
    where: str = "segmentation",
    shape: tuple[int, int] | None = None,
    max_pixels: int = MAX_RLE_PIXELS,
) -> np.ndarray:
    """COCO RLE ``{"size": [H, W], "counts": str | list[int]}`` -> ``(H, W)`` bool mask.

    Compressed (string) counts are decoded directly; uncompressed (list) counts go through
    ``pycocotools.mask.frPyObjects`` first. The size and the runs are checked before any pixel is
    decoded: ``H`` and ``W`` whole numbers >= 1, ``H * W <= max_pixels``, equal to ``shape`` when
    given (the image's ``(H, W)``), and the runs non-negative and summing to ``H * W``.

    Raises:
        ValueError: naming ``where``, for any of the above or a string that is not an RLE.
    """
    if not isinstance(seg, Mapping) or "size" not in seg or "counts" not in seg:
        raise ValueError(f"{where}: expected a COCO RLE dict with 'size' and 'counts'")
    size = seg["size"]
    if not isinstance(size, list | tuple) or len(size) != 2:
        raise ValueError(f"{where}: size must be [H, W], got {str(size)[:60]}")
    h, w = (check_id(v, f"{where}: size") for v in size)
    if h < 1 or w < 1:
        raise ValueError(f"{where}: size must be [H, W] with H, W >= 1, got {[h, w]}")
    if shape is not None and (h, w) != tuple(shape):
        raise ValueError(f"{where}: size is {[h, w]} but the image is {list(shape)} (H, W)")
    if h * w > max_pixels:
        raise ValueError(f"{where}: size {[h, w]} has {h * w} pixels, more than the {max_pixels} allowed")
    counts = seg["counts"]
    if isinstance(counts, list | tuple):
        try:
            runs = as_whole_array(counts, f"{where}: counts") if len(counts) else np.zeros(0, np.int64)
        except ValueError as exc:  # ragged: numpy's message names no argument
            if str(exc).startswith(where):
                raise
            raise ValueError(f"{where}: counts must be whole numbers: {str(exc)[:200]}") from None
        if runs.ndim != 1 or np.any(runs < 0) or np.any(runs > h * w):
            raise ValueError(f"{where}: counts must be run lengths between 0 and H*W = {h * w}")
        if int(runs.sum()) != h * w:
            raise ValueError(f"{where}: uncompressed counts sum to {int(runs.sum())}, not H*W = {h * w}")
        rle = mask_utils.frPyObjects({"size": [h, w], "counts": runs.tolist()}, h, w)
    elif isinstance(counts, str | bytes):
        try:
            raw = counts.encode("ascii") if isinstance(counts, str) else counts
        except UnicodeEncodeError:
            raise ValueError(f"{where}: compressed counts must be ASCII") from None
        total = sum(_compressed_counts(raw, where, h * w))
        if total != h * w:  # pycocotools would leave the rest of the mask uninitialised
            raise ValueError(f"{where}: compressed counts sum to {total}, not H*W = {h * w}")
        rle = {"size": [h, w], "counts": raw}
    else:
        raise ValueError(f"{where}: counts must be a string or a list, got {type(counts).__name__}")
    try:
        with warnings.catch_warnings():
            # pycocotools' numpy-2 copy-keyword DeprecationWarning is noise for users.
            warnings.simplefilter("ignore", DeprecationWarning)
            m = mask_utils.decode(rle)
    except Exception as exc:
        raise ValueError(f"{where}: cannot decode RLE: {exc}") from exc
    if m.shape != (h, w):
        raise ValueError(f"{where}: decoded mask has shape {m.shape}, expected {(h, w)}")
    return m.astype(bool)


def encode_rle(mask: np.ndarray, compressed: bool = True) -> dict[str, Any]:
    """``(H, W)`` bool mask -> COCO RLE dict (JSON-ready).

    ``compressed``: pycocotools string counts; else uncompressed column-major run lengths
    starting with the background run (the reference's ``binary_mask_to_rle``).
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must have shape (H, W), got {m.shape}")
    m = m.astype(bool)
    h, w = m.shape
    if compressed:
        rle = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
        return {"size": [h, w], "counts": rle["counts"].decode("ascii")}
    flat = m.flatten(order="F")
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(bounds).tolist()
    if flat.size and flat[0]:
        runs = [0, *runs]  # COCO counts always begin with a (possibly empty) background run
    return {"size": [h, w], "counts": [int(r) for r in runs]}


_INIT_KEYS = ("obj_id", "pose_est", "scale_est", "bbox_est", "score", "mug_handle", "segmentation")


def _is_finite_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _init_entry(
    e: Any, where: str, categories: Mapping[int, str], rot_atol: float, inst: int, keep_bad: bool = False
) -> ObjectAnnotation:
    if not isinstance(e, Mapping):
        raise ValueError(f"{where}: expected an object, got {type(e).__name__}")
    missing = [k for k in ("obj_id", "pose_est", "scale_est") if k not in e]
    if missing:
        raise ValueError(f"{where}: missing keys {missing}")
    cls = check_id(e["obj_id"], f"{where}: obj_id")
    pose = as_real_array(e["pose_est"], f"{where}: pose_est")
    size = as_real_array(e["scale_est"], f"{where}: scale_est")
    if cls not in categories:
        raise ValueError(f"{where}: obj_id {cls} is not a known class id ({sorted(categories)})")
    if pose.size == 12:
        pose = pose.reshape(3, 4)
    elif pose.shape == (4, 4):
        pose = pose[:3]
    else:
        raise ValueError(f"{where}: pose_est must be 3x4, got shape {pose.shape}")
    if size.shape != (3,):
        raise ValueError(f"{where}: scale_est must have 3 values, got shape {size.shape}")
    R, t = pose[:, :3], pose[:, 3]
    problem = _init_pose_problem(R, t, size, rot_atol)
    if problem is not None and not keep_bad:
        raise ValueError(f"{where}: {problem}")
    bbox = None
    if e.get("bbox_est") is not None:
        b = e["bbox_est"]
        if not isinstance(b, list) or len(b) != 4 or not all(_is_finite_number(v) for v in b):
            raise ValueError(
                f"{where}: bbox_est must be 4 finite numbers (x1, y1, x2, y2), got {str(b)[:80]}"
            )
        bbox = (b[1], b[0], b[3], b[2])
    score = e.get("score")
    if score is not None and not _is_finite_number(score):
        raise ValueError(f"{where}: score must be a finite number, got {str(score)[:40]}")
    handle = e.get("mug_handle", 1)
    if handle not in (0, 1):  # "no" would read as True; true / false are 1 / 0
        raise ValueError(f"{where}: mug_handle must be 0 / 1 (or true / false), got {str(handle)[:40]}")
    mask = (
        decode_rle(e["segmentation"], f"{where} segmentation") if e.get("segmentation") is not None else None
    )
    others = {k: v for k, v in e.items() if k not in _INIT_KEYS}
    extra: dict[str, Any] = {"init_json": others} if others else {}
    if problem is not None:  # kept as given, never refined: the reason travels with it
        extra[POSE_ERROR_KEY] = f"{where}: {problem}"
    return ObjectAnnotation(
        inst_id=inst,
        category=categories[cls],
        class_id=cls,
        R=R,
        t=t,
        size=size,
        handle_visible=bool(handle),
        bbox=bbox,  # type: ignore[arg-type]
        score=None if score is None else float(score),
        mask=mask,
        extra=extra,
    )


def _init_pose_problem(R: np.ndarray, t: np.ndarray, size: np.ndarray, rot_atol: float) -> str | None:
    """Why an init JSON entry's ``pose_est`` / ``scale_est`` are no pose, or None."""
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and np.all(np.isfinite(size))):
        return "pose_est / scale_est contain NaN or inf"
    if not bool(is_rotation(R, atol=rot_atol)):
        err = float(np.abs(R @ R.T - np.eye(3)).max())  # the metric of is_rotation
        return (
            f"pose_est rotation is not orthonormal with det +1 "
            f"(max |R R^T - I| = {err:.3g}, det = {np.linalg.det(R):.4g}, tolerance {rot_atol})"
        )
    if not np.all(size > 0):
        return f"scale_est must be positive, got {size.tolist()}"
    return None


def read_init_json(
    path: str | os.PathLike[str],
    categories: Mapping[int, str] | None = None,
    rot_atol: float = ROTATION_ATOL,
    bad_poses: Literal["refuse", "keep"] = "refuse",
) -> dict[str, list[ObjectAnnotation]]:
    """Read the reference init-pose JSON -> ``{frame_id: [ObjectAnnotation, ...]}``.

    ``obj_id`` is the NOCS class id (1..6) unless ``categories`` maps ids to names (e.g. BOP).
    Each object has ``inst_id`` = its index in the frame's list, ``bbox`` converted to
    ``(y1, x1, y2, x2)``, ``score``, ``handle_visible`` = ``mug_handle`` and ``mask`` the decoded
    segmentation ``(H, W)`` bool (None when absent). Unknown entry keys go to
    ``extra["init_json"]`` and are written back.

    ``bad_poses="keep"``: an entry whose pose is no pose (NaN/inf, a rotation that is not
    orthonormal with det +1 within ``rot_atol``, a non-positive size) is kept with its values as
    given and the reason (naming the file and the entry) in ``extra[POSE_ERROR_KEY]``.

    Raises:
        FileNotFoundError / ValueError naming the file and the entry (with ``"refuse"``: NaN/inf, a
        non-orthonormal rotation beyond ``rot_atol``, non-positive sizes; always: an obj_id that is
        not a known whole number, a ``mug_handle`` other than 0 / 1, strings or bools where
        numbers belong, a bad RLE or one larger than :data:`MAX_RLE_PIXELS`), or a file nested
        too deeply to parse.
    """
    if bad_poses not in ("refuse", "keep"):
        raise ValueError(f"bad_poses must be 'refuse' or 'keep', got {bad_poses!r}")
    p = Path(path)
    data = load_json(p, "init pose file")
    if not isinstance(data, Mapping):
        raise ValueError(f"{p}: expected a JSON object mapping frame ids to lists, got {type(data).__name__}")
    cats = dict(categories) if categories is not None else {i + 1: c for i, c in enumerate(CATEGORIES)}
    out: dict[str, list[ObjectAnnotation]] = {}
    for fid, entries in data.items():
        if not isinstance(entries, list):
            raise ValueError(f"{p}: {fid!r} must map to a list of objects, got {type(entries).__name__}")
        out[fid] = [
            _init_entry(e, f"{p}: {fid!r} entry {i}", cats, rot_atol, i, bad_poses == "keep")
            for i, e in enumerate(entries)
        ]
    return out


def write_init_json(
    path: str | os.PathLike[str],
    inits: Mapping[str, Iterable[ObjectAnnotation]],
    rle: Literal["compressed", "uncompressed"] = "compressed",
) -> Path:
    """Write ``{frame_id: objects}`` in the reference init-pose JSON format.

    ``obj_id`` = ``class_id``; ``pose_est`` = ``[R | t]`` 3x4; ``scale_est`` = absolute size;
    ``bbox_est`` = ``(x1, y1, x2, y2)`` from ``bbox`` (or the mask's box); ``segmentation`` from
    ``mask`` (omitted when None) with string (``compressed``) or list counts.
    """
    if rle not in ("compressed", "uncompressed"):
        raise ValueError(f"rle must be 'compressed' or 'uncompressed', got {rle!r}")
    out: dict[str, list[dict[str, Any]]] = {}
    for fid, objs in inits.items():
        entries = []
        for obj in objs:
            if not (np.all(np.isfinite(obj.R)) and np.all(np.isfinite(obj.t)) and np.all(obj.size > 0)):
                raise ValueError(f"{fid!r} object {obj.inst_id}: pose must be finite and size positive")
            e: dict[str, Any] = {
                "obj_id": int(obj.class_id),
                "pose_est": np.concatenate([obj.R, obj.t[:, None]], axis=1).tolist(),
                "scale_est": obj.size.tolist(),
            }
            if obj.bbox is not None:
                y1, x1, y2, x2 = obj.bbox
                e["bbox_est"] = [x1, y1, x2, y2]
            elif obj.mask is not None:
                box = mask_box(obj.mask)
                e["bbox_est"] = None if box is None else [box[1], box[0], box[3], box[2]]
            if obj.score is not None:
                e["score"] = float(obj.score)
            e["mug_handle"] = int(obj.handle_visible)
            if obj.mask is not None:
                e["segmentation"] = encode_rle(obj.mask, compressed=rle == "compressed")
            e.update(obj.extra.get("init_json", {}))
            entries.append(e)
        out[str(fid)] = entries
    return atomic_write_text(path, json.dumps(out))


def read_raw_results(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The raw per-image dicts of ``path``: every ``results_*.pkl`` of a directory (sorted by
    name, as SPD's ``evaluate.py``; image order only matters for score ties across images) or
    one pickle holding a dict or a list of dicts.

    Each dict is validated with :func:`catre.data.formats.results.result_from_dict` (shapes, NaN,
    rotations, sizes; ``bad_poses="flagged"``) but returned unchanged, so no float round trip
    alters a threshold decision.
    """

    p = Path(path)
    if p.is_dir():
        files = sorted(p.glob("results_*.pkl"))
        if not files:
            raise FileNotFoundError(f"no results_*.pkl files in {p}")
    elif p.is_file():
        files = [p]
    else:
        raise FileNotFoundError(f"results path not found: {p}")
    out: list[dict[str, Any]] = []
    seen: dict[str, Path] = {}
    for f in files:
        d = load_pickle(f)
        items = d if isinstance(d, list) else [d]
        for item in items:
            # raises ValueError naming the file; a pose that is no pose passes only where the file
            # reports it as an unusable init kept as given (the evaluation counts it as unmatched)
            result_from_dict(item, f, bad_poses="flagged")
            frame = item.get("image_path")
            if isinstance(frame, str):  # one frame scored twice would count its objects twice
                if frame in seen:
                    raise ValueError(f"{f}: frame {frame!r} is already in {seen[frame]}; one entry per frame")
                seen[frame] = f
            out.append(item)
    return out
