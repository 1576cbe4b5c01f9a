"""Initial poses from every source, as one record per object, and the one rule that gives each
init its observation mask.

Sources (:func:`read_inits`, :func:`read_bop_inits`):

- a directory of ``results_*.pkl`` or one pickle (NOCS / SPD / DualPoseNet / ``catre perturb``):
  the predictions are the inits; ``pred_masks (H, W, n)`` or ``pred_masks_rle`` (n COCO RLEs,
  what ``catre perturb`` writes) give their masks, ``pred_inst_ids`` the gt instance each names;
- the reference CATRE init JSON (``segmentation`` = the mask; an ``inst_id`` field names the gt
  instance, as ``catre perturb --format json`` writes it);
- a BOP19 results CSV (model-origin poses in mm), moved to the model box centre with the box of
  ``models_info.json`` as the size.

``catre refine``, the baselines and ``catre track --init`` read their inits here, so they all see
the same objects with the same masks.

The mask rule (:func:`assign_gt`, :func:`init_masks`), first that applies:

1. the init's own mask (``"own"``);
2. the gt instance the init names (``"named"``);
3. when the init has a 2D box: the gt instance of its class whose mask box overlaps it best,
   2D IoU >= :data:`MIN_BOX_IOU` (``"box"``);
4. when it has no box (BOP rows, tracks): the gt instance of its class with the nearest
   translation (``"nearest"``).

Otherwise the init has no mask and is reported, not refined. With ``exclusive`` (tracking) a gt
instance is given to at most one init (named ones first, then nearest first).

An init whose pose is no pose (NaN, a reflection, a non-orthonormal rotation, a non-positive size)
refuses the whole file by default; ``read_inits(..., bad_poses="keep")`` (``catre refine``) keeps
it with its values as given and the reader's reason in :attr:`InitObject.error`: it is reported
and never refined, and the rest of its frame is.
"""

from __future__ import annotations

import os
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ...checks import check_id
from ...geometry.boxes import Box, box_iou_2d, mask_box  # the 2D boxes live in geometry; kept public here
from ..formats.bop import model_to_box_translation
from ..formats.bop_results import check_millimetres, group_by_image, read_bop_results
from ..formats.results import POSE_ERROR_KEY, decode_rle, read_init_json, read_results_dir
from ..pickles import load_pickle
from ..types import Frame, ObjectAnnotation

__all__ = [
    "MIN_BOX_IOU",
    "PRED_INST_IDS_KEY",
    "PRED_MASKS_RLE_KEY",
    "InitFrame",
    "InitObject",
    "MaskSource",
    "assign_gt",
    "box_iou_2d",
    "frame_key",
    "init_masks",
    "mask_box",
    "match_nearest",
    "missing_results",
    "object_seed",
    "output_name",
    "poses_of",
    "prepare_output_dir",
    "read_bop_inits",
    "read_inits",
    "results_name",
]

#: 2D IoU an init's box needs with a gt instance's mask box to borrow that instance's mask.
MIN_BOX_IOU = 0.5
#: Results-file key naming the gt instance id of each prediction (written by ``catre perturb``).
PRED_INST_IDS_KEY = "pred_inst_ids"
#: Results-file key of the predictions' masks as COCO RLEs (compact; ``pred_masks`` is the dense form).
PRED_MASKS_RLE_KEY = "pred_masks_rle"

MaskSource = Literal["own", "named", "box", "nearest"]


@dataclass(eq=False)
class InitObject:
    """One initial estimate, whatever file it came from.

    Attributes:
        category: category name (``"mug"``; BOP: the ``--category`` name or ``"obj_000005"``).
        class_id: NOCS class id (1..6) or BOP ``obj_id``.
        R: (3, 3) rotation, object -> camera; t: (3,) box-centre translation (m); s: (3,) box
            side lengths (m).
        score: detection score, None when the source has none.
        mask: (H, W) bool mask carried by the source, or None.
        box: ``(y1, x1, y2, x2)`` 2D box in pixels (exclusive max), or None.
        gt_inst_id: the gt instance the source names (its mask value), or None.
        source: where it came from, for messages (``"init.json: 'scene_1/0000' entry 2"``).
        index: position in its source's list (results: the prediction index; BOP: the CSV row),
            so a result can be written back in place.
        handle_visible: the mug-handle flag of the estimate.
        error: why the init is no pose, naming its file and entry ("" when it is one); such an
            init is reported and kept as given, never refined.
    """

    category: str
    class_id: int
    R: np.ndarray
    t: np.ndarray
    s: np.ndarray
    score: float | None = None
    mask: np.ndarray | None = None
    box: Box | None = None
    gt_inst_id: int | None = None
    source: str = ""
    index: int = 0
    handle_visible: bool = True
    error: str = ""

    def __post_init__(self) -> None:
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)
        self.s = np.asarray(self.s, dtype=np.float64).reshape(3)


@dataclass(eq=False)
class InitFrame:
    """The inits of one frame.

    Attributes:
        frame_id: ``"scene_1/0000"`` (NOCS) or ``"000048/000001"`` (BOP scene/image).
        objects: the inits, in source order.
        result: the source :class:`~catre.data.formats.results.ImageResult` (results files: gt and every
            other key, for write-back), else None.
        source: the file the frame came from.
        single_file: the source file holds this frame only (its name can be kept).
    """

    frame_id: str
    objects: list[InitObject]
    result: Any = None
    source: Path | None = None
    single_file: bool = False
    notes: list[str] = field(default_factory=list)


# ----------------------------------------------------------------------------- names and seeds
def results_name(frame_id: str) -> str:
    """``results_<scene>_<frame>.pkl`` for ``"scene_1/0000"`` (the id is recoverable from it)."""
    return "results_" + frame_id.replace("\\", "/").strip("/").replace("/", "_") + ".pkl"


def output_name(frame: InitFrame) -> str:
    """The results file name of a frame: the source's own name when that file holds only this
    frame and is a ``results_*.pkl`` (what ``catre eval nocs`` reads), else :func:`results_name`."""
    src = frame.source
    if frame.single_file and src is not None and src.name.startswith("results_") and src.suffix == ".pkl":
        return src.name
    return results_name(frame.frame_id)


def frame_key(frame_id: str) -> tuple[str, int | str]:
    """``(scene, frame number)`` of a frame id or image path: ``"scene_1/0000"``,
    ``"data/real/test/scene_1/0000"`` and ``"scene_1/0"`` are the same frame."""
    parts = [p for p in str(frame_id).strip().replace("\\", "/").split("/") if p]
    if not parts:
        return ("", "")
    last = parts[-1]
    return (parts[-2] if len(parts) > 1 else "", int(last) if last.isdigit() else last)


def object_seed(seed: int, frame_id: str, index: int) -> list[int]:
    """Seed entropy of one object's random draws: ``(seed, crc32(frame id), index)``.

    Depends on the object's own identity only, never on which other objects share its batch.
    crc32, not ``hash()``: the same seed gives the same draws in every process.
    """
    return [int(seed) & 0xFFFFFFFF, zlib.crc32(str(frame_id).encode()), int(index)]


# ----------------------------------------------------------------------------- readers
def _from_annotation(o: ObjectAnnotation, source: str, index: int, gt_id: int | None) -> InitObject:
    return InitObject(
        category=o.category,
        class_id=o.class_id,
        R=o.R,
        t=o.t,
        s=o.size,
        score=o.score,
        mask=None if o.mask is None else np.asarray(o.mask, dtype=bool),
        box=None if o.bbox is None else tuple(round(float(v)) for v in o.bbox),  # type: ignore[arg-type]
        gt_inst_id=gt_id,
        source=source,
        index=index,
        handle_visible=o.handle_visible,
        error=str(o.extra.get(POSE_ERROR_KEY, "")),
    )


def _instance_id(v: object, where: str) -> int:
    # a whole number (JSON 3 or 3.0): "3", true, 1e400 and 2.5 are refused, never converted
    return check_id(v, where)


def _result_masks(extra: Mapping[str, Any], n: int, where: str) -> list[np.ndarray | None]:
    """The masks a results dict carries for its n predictions (``pred_masks`` / ``pred_masks_rle``)."""
    if PRED_MASKS_RLE_KEY in extra:
        rles = extra[PRED_MASKS_RLE_KEY]
        if not isinstance(rles, Sequence) or len(rles) != n:
            raise ValueError(f"{where}: {PRED_MASKS_RLE_KEY} must hold {n} RLEs, one per prediction")
        return [None if r is None else decode_rle(r, f"{where} {PRED_MASKS_RLE_KEY}[{i}]") for i, r in
                enumerate(rles)]  # fmt: skip
    if "pred_masks" in extra:
        try:
            m = np.asarray(extra["pred_masks"])
        except (TypeError, ValueError) as exc:  # ragged
            raise ValueError(f"{where}: pred_masks is not an array: {exc}") from None
        if m.dtype.kind not in "biu":
            raise ValueError(f"{where}: pred_masks must hold 0 / 1 or bools, got dtype {m.dtype}")
        if m.ndim != 3 or m.shape[2] != n:
            raise ValueError(f"{where}: pred_masks has shape {m.shape}, expected (H, W, {n})")
        return [m[..., i].astype(bool) for i in range(n)]
    return [None] * n


def read_inits(
    path: str | os.PathLike[str], bad_poses: Literal["refuse", "keep"] = "refuse"
) -> list[InitFrame]:
    """Read a results directory / pickle or an init JSON into one :class:`InitFrame` per frame.

    ``bad_poses="keep"``: an init whose pose is no pose is kept as given, its reason in
    :attr:`InitObject.error` (module doc); ``"refuse"``: it refuses the file.

    Raises:
        FileNotFoundError: ``path`` does not exist (or a directory holds no ``results_*.pkl``).
        ValueError: a malformed file (the message names it), a result that names no frame, or
            two entries for the same frame.
    """
    if bad_poses not in ("refuse", "keep"):
        raise ValueError(f"bad_poses must be 'refuse' or 'keep', got {bad_poses!r}")
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"init file not found: {p}")
    frames: list[InitFrame] = []
    if p.is_file() and p.suffix.lower() == ".json":
        for fid, objs in read_init_json(p, bad_poses=bad_poses).items():
            inits = []
            for i, o in enumerate(objs):
                where = f"{p}: {fid!r} entry {i}"
                named = o.extra.get("init_json", {}).get("inst_id")
                gid = None if named is None else _instance_id(named, f"{where} inst_id")
                inits.append(_from_annotation(o, where, i, gid))
            frames.append(InitFrame(fid.strip("/"), inits, None, p, False))
    else:
        results = read_results_dir(p, bad_poses=bad_poses)
        per_file: dict[Path | None, int] = {}
        for r in results:
            per_file[r.source] = per_file.get(r.source, 0) + 1
        for i, r in enumerate(results):
            src = r.source or p
            if r.frame_id is None:
                raise ValueError(f"{src}: result {i} has no image_path naming its frame")
            n = len(r.pred)
            ids = r.extra.get(PRED_INST_IDS_KEY)
            if ids is not None:
                try:
                    ids = np.asarray(ids).reshape(-1)
                except (TypeError, ValueError) as exc:  # ragged
                    raise ValueError(f"{src}: {PRED_INST_IDS_KEY} is not an array: {exc}") from None
                if len(ids) != n:
                    raise ValueError(f"{src}: {PRED_INST_IDS_KEY} has {len(ids)} entries for {n} predictions")
            masks = _result_masks(r.extra, n, str(src))
            inits = []
            for j, o in enumerate(r.pred):
                gid = None if ids is None else _instance_id(ids[j], f"{src}: {PRED_INST_IDS_KEY}[{j}]")
                rec = _from_annotation(o, f"{src}: prediction {j}", j, gid)
                if masks[j] is not None:
                    rec.mask = masks[j]
                inits.append(rec)
            frames.append(InitFrame(r.frame_id, inits, r, r.source, per_file[r.source] == 1))
    seen: dict[tuple[str, int | str], str] = {}
    for f in frames:
        key = frame_key(f.frame_id)
        if key in seen:
            raise ValueError(f"{p}: frame {f.frame_id!r} is given twice (also as {seen[key]!r})")
        seen[key] = f.frame_id
    return frames


def missing_results(path: str | os.PathLike[str]) -> tuple[Path, int, list[str]] | None:
    """Frames that a ``catre refine`` output folder lacks, relative to the init file it names.

    Every results file that ``catre refine`` writes records its init file
    (``refine_info["init"]``); a run killed or stopped midway leaves fewer files than that init
    has frames. Returns ``(init path, frames in the init, missing results file names)``, or None
    when nothing is missing, ``path`` is not such a folder or the init file is not found.
    """
    p = Path(path)
    files = sorted(p.glob("results_*.pkl")) if p.is_dir() else []
    if not files:
        return None
    first = load_pickle(files[0])
    info = first.get("refine_info") if isinstance(first, Mapping) else None
    init = Path(str(info["init"])) if isinstance(info, Mapping) and "init" in info else None
    if init is None or not init.exists():
        return None
    expected = {output_name(f) for f in read_inits(init, bad_poses="keep")}  # as catre refine read it
    missing = sorted(expected - {f.name for f in files})
    return (init, len(expected), missing) if missing else None


def read_bop_inits(
    path: str | os.PathLike[str],
    infos: Mapping[int, Any],
    names: Mapping[int, str] | None = None,
    *,
    bad_poses: Literal["refuse", "keep"] = "refuse",
) -> tuple[list[InitFrame], list[Any]]:
    """Read a BOP19 results CSV: ``(one InitFrame per image, the CSV rows)``.

    Each row becomes an :class:`InitObject` at the model box centre (``t = t_m2c + R @ center``,
    metres) with the box of ``infos`` (``models_info.json``, :func:`catre.data.formats.bop.load_models_info`)
    as its size; ``index`` is the row number, ``frame_id`` ``"{scene_id:06d}/{im_id:06d}"``.
    ``names`` maps an obj_id to a category name (default ``"obj_{obj_id:06d}"``).
    ``bad_poses="keep"``: a row whose pose is no pose (NaN/inf, a reflection, not orthonormal) is
    kept as given, its reason (file and line) in :attr:`InitObject.error`, as :func:`read_inits`
    does for NOCS inits; ``"refuse"`` refuses the file.

    Raises:
        ValueError: the CSV is malformed or empty, names an obj_id ``infos`` lacks, holds
            translations in metres, or (``"refuse"``) a row that is no pose.
    """
    rows = read_bop_results(path, bad_poses=bad_poses)
    if not rows:
        raise ValueError(f"{path}: holds no estimates")
    unknown = sorted({e.obj_id for e in rows} - set(infos))
    if unknown:
        raise ValueError(f"{path}: obj_id(s) {unknown} are not in models_info.json")
    check_millimetres(rows, path)
    names = dict(names or {})
    frames = []
    for (scene_id, im_id), idx in group_by_image(rows).items():
        objs = []
        for i in idx:
            e, info = rows[i], infos[rows[i].obj_id]
            t = model_to_box_translation(e.R, np.asarray(e.t, np.float64) * 1e-3, info.center)
            objs.append(
                InitObject(
                    category=names.get(e.obj_id, f"obj_{e.obj_id:06d}"),
                    class_id=e.obj_id,
                    R=e.R,
                    t=t,
                    s=info.size,
                    score=e.score,
                    source=f"{path}: row {i + 1}",
                    index=i,
                    error=e.error,
                )
            )
        frames.append(InitFrame(f"{scene_id:06d}/{im_id:06d}", objs, None, Path(path), False))
    return frames, rows


# ----------------------------------------------------------------------------- the mask rule
def match_nearest(
    classes_a: Sequence[str | int] | np.ndarray,
    t_a: np.ndarray,
    classes_b: Sequence[str | int] | np.ndarray,
    t_b: np.ndarray,
) -> list[tuple[int, int]]:
    """One-to-one matching of ``a`` to ``b`` within a class, closest translations first (greedy).

    Args:
        classes_a: (A,) class names or ids; t_a: (A, 3) translations (metres).
        classes_b: (B,) class names or ids; t_b: (B, 3).

    Returns:
        ``[(i, j), ...]`` sorted by ``i``; an entry of either side left without a partner of its
        class is absent. Ties go to the lower indices (deterministic).
    """
    ca, cb = np.asarray(classes_a).reshape(-1), np.asarray(classes_b).reshape(-1)
    ta = np.asarray(t_a, dtype=np.float64).reshape(-1, 3)
    tb = np.asarray(t_b, dtype=np.float64).reshape(-1, 3)
    if len(ca) != len(ta) or len(cb) != len(tb):
        raise ValueError(f"classes and translations disagree: {len(ca)}/{len(ta)}, {len(cb)}/{len(tb)}")
    if not len(ta) or not len(tb):
        return []
    d = np.linalg.norm(ta[:, None] - tb[None], axis=-1)  # (A, B)
    d = np.where(ca[:, None] == cb[None], d, np.inf)
    used_a: set[int] = set()
    used_b: set[int] = set()
    out: list[tuple[int, int]] = []
    for flat in np.argsort(d, axis=None, kind="stable"):
        i, j = divmod(int(flat), len(tb))
        if not np.isfinite(d[i, j]):
            break  # the rest are other-class pairs
        if i in used_a or j in used_b:
            continue
        used_a.add(i)
        used_b.add(j)
        out.append((i, j))
    return sorted(out)


def assign_gt(
    inits: Sequence[InitObject],
    gt: Sequence[ObjectAnnotation],
    gt_boxes: Mapping[int, Box | None] | None = None,
    exclusive: bool = False,
    skip_own_masks: bool = True,
) -> tuple[list[int | None], list[MaskSource | None], list[str]]:
    """Which gt instance lends each init its mask (rules 2-4 of the module doc; rule 1, the
    init's own mask, is :func:`init_masks`'s and skips these).

    Args:
        inits: the frame's inits.
        gt: the frame's gt objects (``inst_id`` = mask value, ``class_id``, ``t``).
        gt_boxes: ``{inst_id: (y1, x1, y2, x2) | None}`` the gt mask boxes (rule 3; default:
            each object's ``bbox``).
        exclusive: a gt instance goes to at most one init.
        skip_own_masks: inits with their own mask get no gt instance (rule 1 wins); False to
            assign every init (tracking keys objects by their gt instance).

    Returns:
        ``(gt ids, sources, notes)``: per init the gt ``inst_id`` or None and the rule that gave
        it; one note per init that names an instance the frame does not have (or a taken one).
    """
    by_id = {o.inst_id: o for o in gt}
    boxes = dict(gt_boxes) if gt_boxes is not None else {o.inst_id: o.bbox for o in gt}
    ids: list[int | None] = [None] * len(inits)
    how: list[MaskSource | None] = [None] * len(inits)
    notes: list[str] = []
    taken: set[int] = set()
    own = [skip_own_masks and p.mask is not None for p in inits]
    for i, p in enumerate(inits):
        if own[i] or p.gt_inst_id is None:
            continue
        g = by_id.get(p.gt_inst_id)
        if g is None:
            notes.append(f"{p.source} names instance {p.gt_inst_id}, which this frame does not have")
        elif g.class_id != p.class_id:
            notes.append(f"{p.source} ({p.category}) names instance {p.gt_inst_id}, a {g.category}")
        elif exclusive and g.inst_id in taken:
            notes.append(f"{p.source} names instance {p.gt_inst_id} again (the first entry has it)")
        else:
            ids[i], how[i] = g.inst_id, "named"
            taken.add(g.inst_id)
    free = [i for i, p in enumerate(inits) if not own[i] and p.gt_inst_id is None]
    for i in (i for i in free if inits[i].box is not None):
        p = inits[i]
        cands = [
            (box_iou_2d(p.box, boxes[o.inst_id]), o.inst_id)  # type: ignore[arg-type]
            for o in gt
            if o.class_id == p.class_id and boxes.get(o.inst_id) is not None
            and not (exclusive and o.inst_id in taken)
        ]  # fmt: skip
        best = max(cands, default=(0.0, None), key=lambda c: c[0])
        if best[1] is not None and best[0] >= MIN_BOX_IOU:
            ids[i], how[i] = best[1], "box"
            taken.add(best[1])
    near = [i for i in free if inits[i].box is None]
    if near:
        rest = [o for o in gt if not (exclusive and o.inst_id in taken)]
        if exclusive:
            pairs = match_nearest(
                [inits[i].class_id for i in near], np.array([inits[i].t for i in near]),
                [o.class_id for o in rest], np.array([o.t for o in rest]).reshape(-1, 3),
            )  # fmt: skip
        else:
            pairs = []
            for a, i in enumerate(near):
                d = [(float(np.linalg.norm(o.t - inits[i].t)), j) for j, o in enumerate(rest)
                     if o.class_id == inits[i].class_id]  # fmt: skip
                if d:
                    pairs.append((a, min(d)[1]))
        for a, j in pairs:
            ids[near[a]], how[near[a]] = rest[j].inst_id, "nearest"
    return ids, how, notes


def init_masks(
    frame: InitFrame, gt_frame: Frame, exclusive: bool = False
) -> tuple[np.ndarray, list[MaskSource | None], list[int | None], list[str]]:
    """The observation mask of every init of ``frame`` in the image of ``gt_frame``.

    Returns:
        ``(masks (B, H, W) bool, sources, gt ids, notes)``; an init without a mask (source None)
        has an all-false mask and must be reported, not refined.

    Raises:
        ValueError: an init's own mask does not have the depth's shape (naming the init).
    """
    H, W = gt_frame.depth.shape
    objs = frame.objects
    for p in objs:
        if p.mask is not None and p.mask.shape != (H, W):
            raise ValueError(f"{p.source}: mask is {p.mask.shape}, the depth {(H, W)}")
    gt_boxes = (
        {o.inst_id: mask_box(gt_frame.mask == o.inst_id) for o in gt_frame.objects}
        if gt_frame.mask is not None
        else None
    )
    ids, how, notes = assign_gt(objs, gt_frame.objects, gt_boxes, exclusive)
    masks = np.zeros((len(objs), H, W), dtype=bool)
    for i, p in enumerate(objs):
        if p.mask is not None:
            masks[i], how[i] = p.mask, "own"
        elif ids[i] is not None:
            masks[i] = gt_frame.instance_mask(int(ids[i]))  # type: ignore[arg-type]
    return masks, how, ids, notes


def poses_of(objs: Iterable[InitObject]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(R (B, 3, 3), t (B, 3), s (B, 3))`` float64 of a list of inits (B may be 0)."""
    objs = list(objs)
    if not objs:
        return np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3))
    return np.stack([o.R for o in objs]), np.stack([o.t for o in objs]), np.stack([o.s for o in objs])


def prepare_output_dir(
    out: str | os.PathLike[str], overwrite: bool, pattern: str = "results_*.pkl", resume: bool = False
) -> Path:
    """Create the output directory ``out``; one rule for every command that writes results.

    A directory that already holds files matching ``pattern`` is refused (a later evaluation
    would count them with the new ones) unless ``overwrite``, which deletes them first, or
    ``resume``, which keeps them (every file is written atomically, so each one is complete).

    Raises:
        ValueError: ``out`` is a file, holds earlier results and neither flag is set, or both are.
    """
    p = Path(out)
    if overwrite and resume:
        raise ValueError("--overwrite and --resume exclude each other")
    if p.exists() and not p.is_dir():
        raise ValueError(f"--out {p} is a file; a directory is needed")
    if resume:
        p.mkdir(parents=True, exist_ok=True)
        return p
    stale = sorted(p.glob(pattern)) if p.is_dir() else []
    if stale and not overwrite:
        raise ValueError(
            f"--out {p} already holds {len(stale)} {pattern} file(s); pass --overwrite to replace "
            "them (or --resume to keep them and write the rest)"
        )
    for f in stale:
        f.unlink()
    p.mkdir(parents=True, exist_ok=True)
    return p
