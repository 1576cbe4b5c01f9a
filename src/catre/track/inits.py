"""User-supplied initial poses of tracks (``catre track --init FILE``).

The file is in either format ``catre refine --init`` reads: a directory of ``results_*.pkl`` (or
one pickle holding a dict or a list of dicts; the predictions are the inits) or the reference
init JSON. :func:`read_track_inits` reads it into ``{frame_id: [ObjectAnnotation, ...]}``;
:func:`match_inits` assigns the entries of one frame to its labelled objects:

- by the labelled instance id the entry names (results: ``pred_inst_ids``; JSON: an ``inst_id``
  field, as ``catre perturb`` writes them) when present;
- otherwise by class and nearest translation (greedy one-to-one,
  :func:`catre.eval.tracking.match_nearest`) among the objects not yet named.

Frames are identified by their last two path components, the scene and the frame number
(``"scene_1/0000"``, ``"data/real/test/scene_1/0000"`` and ``"scene_1/0"`` are the same frame),
so the image paths of other tools' results files match the data's frame ids.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..data.types import ObjectAnnotation

__all__ = ["GT_INST_ID_KEY", "frame_key", "match_inits", "read_track_inits"]

#: ``ObjectAnnotation.extra`` key of the labelled instance id an init entry names.
GT_INST_ID_KEY = "gt_inst_id"

PoseTuple = tuple[np.ndarray, np.ndarray, np.ndarray]


def frame_key(frame_id: str) -> tuple[str, int | str]:
    """``(scene, frame number)`` of a frame id or image path (see the module doc)."""
    parts = [p for p in str(frame_id).strip().replace("\\", "/").split("/") if p]
    if not parts:
        return ("", "")
    last = parts[-1]
    return (parts[-2] if len(parts) > 1 else "", int(last) if last.isdigit() else last)


def read_track_inits(path: str | os.PathLike[str]) -> dict[str, list[ObjectAnnotation]]:
    """Read an init file (results directory / pickle, or init JSON) -> ``{frame_id: inits}``.

    Each init is an :class:`~catre.data.types.ObjectAnnotation` (``R (3, 3)``, ``t (3,)``,
    ``size (3,)`` absolute, ``category``); ``extra[GT_INST_ID_KEY]`` holds the labelled instance
    id it names when the file says (``pred_inst_ids`` / ``inst_id``).

    Raises:
        FileNotFoundError: ``path`` does not exist (or a directory holds no ``results_*.pkl``).
        ValueError: the file is malformed (the message names it), a result names no frame, or
        two results name the same frame.
    """
    from ..data.results import read_init_json, read_results_dir

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"init file not found: {p}")
    out: dict[str, list[ObjectAnnotation]] = {}
    seen: dict[tuple[str, int | str], str] = {}
    try:
        if p.is_file() and p.suffix.lower() == ".json":
            frames = read_init_json(p)
            for objs in frames.values():
                for o in objs:
                    named = o.extra.get("init_json", {}).get("inst_id")
                    if named is not None:
                        o.extra[GT_INST_ID_KEY] = _int(named, f"{p}: inst_id {named!r}")
            items = [(fid, objs, p) for fid, objs in frames.items()]
        else:
            items = []
            for i, r in enumerate(read_results_dir(p)):
                where = r.source or p
                if r.frame_id is None:
                    raise ValueError(f"{where}: result {i} has no image_path naming its frame")
                ids = r.extra.get("pred_inst_ids")
                if ids is not None:
                    ids = np.asarray(ids).reshape(-1)
                    if len(ids) != len(r.pred):
                        raise ValueError(
                            f"{where}: pred_inst_ids has {len(ids)} entries for {len(r.pred)} predictions"
                        )
                    for o, g in zip(r.pred, ids, strict=True):
                        o.extra[GT_INST_ID_KEY] = _int(g, f"{where}: pred_inst_ids entry {g!r}")
                items.append((r.frame_id, r.pred, where))
    except ValueError as exc:
        if str(p) not in str(exc):  # every message must name the file
            raise ValueError(f"{p}: {exc}") from exc
        raise
    for fid, objs, where in items:
        key = frame_key(fid)
        if key in seen:
            raise ValueError(f"{where}: frame {fid!r} is given twice (also as {seen[key]!r})")
        seen[key] = fid
        out[str(fid).strip("/")] = list(objs)
    return out


def _int(v: object, where: str) -> int:
    try:
        return int(v)  # type: ignore[call-overload]
    except (TypeError, ValueError):
        raise ValueError(f"{where} is not an instance id") from None


def match_inits(
    objects: Sequence[ObjectAnnotation], inits: Sequence[ObjectAnnotation]
) -> tuple[dict[int, PoseTuple], list[str]]:
    """Assign one frame's init entries to its labelled objects (see the module doc).

    Args:
        objects: the frame's labelled objects (``inst_id`` = mask value).
        inits: the frame's init entries (from :func:`read_track_inits`).

    Returns:
        ``({inst_id: (R (3, 3), t (3,), s (3,))}, notes)``: the init of each matched object, and
        one note per entry that matched none (unknown instance, other class, duplicate).
    """
    from ..eval.tracking import match_nearest  # lazy: `import catre` need not load catre.eval

    by_id = {o.inst_id: o for o in objects}
    out: dict[int, PoseTuple] = {}
    notes: list[str] = []
    free: list[int] = []  # indices of entries without an instance id
    for i, e in enumerate(inits):
        gid = e.extra.get(GT_INST_ID_KEY)
        if gid is None:
            free.append(i)
            continue
        o = by_id.get(gid)
        if o is None:
            notes.append(f"init entry {i} names instance {gid}, which is not labelled in this frame")
        elif o.category != e.category:
            notes.append(f"init entry {i} ({e.category}) names instance {gid}, a {o.category}")
        elif gid in out:
            notes.append(f"init entry {i} names instance {gid} again (the first entry is used)")
        else:
            out[gid] = (e.R, e.t, e.size)
    if free:
        rest = [o for o in objects if o.inst_id not in out]
        pairs = match_nearest(
            [inits[i].category for i in free], np.array([inits[i].t for i in free]).reshape(-1, 3),
            [o.category for o in rest], np.array([o.t for o in rest]).reshape(-1, 3),
        )  # fmt: skip
        matched = dict(pairs)
        for a, i in enumerate(free):
            if a in matched:
                e = inits[i]
                out[rest[matched[a]].inst_id] = (e.R, e.t, e.size)
            else:
                notes.append(f"init entry {i} ({inits[i].category}): no labelled {inits[i].category} left")
    return out, notes
