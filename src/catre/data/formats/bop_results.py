"""BOP results files (the BOP19 CSV) and BOP target lists: formats only, no maths.

CSV (one header line, then one estimate per line)::

    scene_id,im_id,obj_id,score,R,t,time
    48,1,5,0.93,r11 r12 r13 r21 r22 r23 r31 r32 r33,tx ty tz,0.412

``R`` (9 values, row-major, spaces) and ``t`` (3 values, mm) are the BOP pose of the *model
origin* (``cam_R_m2c`` / ``cam_t_m2c``: ``x_cam = R @ x_model + t``); ``time`` is the method's
seconds for the whole image, the same on every row of an image, ``-1`` when unknown. Converting
to this project's box-centre poses is :func:`catre.data.formats.bop.model_to_box_translation`.

A row whose pose is no pose (``R`` or ``t`` NaN/inf, ``R`` a reflection or not orthonormal)
refuses the whole file by default; ``read_bop_results(..., bad_poses="keep")`` (``catre refine
--format bop``) keeps it with its values as given and the reason, naming the file and line, in
:attr:`BopEstimate.error`: one bad row is reported, never refined, and refuses no other row. A
malformed row (wrong columns, non-numbers, bad ids or time) refuses the file in both modes.

Targets (``test_targets_bop19.json``): a list of ``{"scene_id", "im_id", "obj_id",
"inst_count"}``, the (image, object) pairs a BOP19 evaluation counts.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ...checks import check_rotations
from ..io import atomic_write_text, load_json

__all__ = [
    "BOP_CSV_HEADER",
    "BopEstimate",
    "BopTarget",
    "check_millimetres",
    "group_by_image",
    "read_bop_results",
    "read_bop_targets",
    "write_bop_results",
]

BOP_CSV_HEADER = "scene_id,im_id,obj_id,score,R,t,time"
_COLUMNS = BOP_CSV_HEADER.split(",")
#: ``time`` of an image whose running time is unknown.
UNKNOWN_TIME = -1.0


@dataclass(eq=False)  # numpy fields
class BopEstimate:
    """One row of a BOP results file.

    Attributes:
        scene_id, im_id, obj_id: the image and the BOP object id.
        score: confidence (higher first when matching).
        R: (3, 3) float64 rotation model -> camera.
        t: (3,) float64 translation of the model origin, mm.
        time: seconds for the image, ``-1`` when unknown.
        error: why ``R`` / ``t`` are no pose, naming the file and line ("" when they are one);
            only :func:`read_bop_results` with ``bad_poses="keep"`` hands over such a row, its
            values as given.
    """

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float = UNKNOWN_TIME
    error: str = ""

    def __post_init__(self) -> None:
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)

    @property
    def image(self) -> tuple[int, int]:
        """``(scene_id, im_id)``."""
        return self.scene_id, self.im_id


@dataclass(frozen=True)
class BopTarget:
    """One entry of a BOP targets file: evaluate ``inst_count`` instances of ``obj_id`` there."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


def _parse_int(text: str, name: str, where: str) -> int:
    s = text.strip()
    digits = s[1:] if s[:1] == "-" else s
    if not (digits.isascii() and digits.isdigit() and len(digits) <= 18):  # "1e3", "٣", 10**30: not ids
        raise ValueError(f"{where}: {name} must be an integer, got {s[:40]!r}")
    v = int(s)
    if v < 0:
        raise ValueError(f"{where}: {name} must be >= 0, got {v}")
    return v


def _parse_floats(text: str, n: int, name: str, where: str, finite: bool = True) -> np.ndarray:
    """``n`` numbers; ``finite=False`` lets NaN / inf through (a kept bad pose, as given)."""
    parts = text.split()
    if len(parts) != n:
        raise ValueError(f"{where}: {name} must have {n} space-separated numbers, got {len(parts)}")
    try:
        a = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{where}: {name} holds a non-number: {text.strip()!r}") from None
    if finite and not np.all(np.isfinite(a)):
        raise ValueError(f"{where}: {name} contains NaN or inf")
    return a


def _pose_problem(R: np.ndarray, t: np.ndarray, where: str) -> str:
    """Why ``R`` (3, 3) / ``t`` (3,) of a row are no pose ("" when they are one), naming ``where``:
    the strict reader's words, a reflection named as one."""
    for name, a in (("R", R), ("t", t)):
        if not np.all(np.isfinite(a)):
            return f"{where}: {name} contains NaN or inf"
    det = float(np.linalg.det(R))
    if det < 0:
        return f"{where}: R is a reflection (det {det:.4g}), not a rotation matrix"
    try:
        check_rotations(R, f"{where}: R")
    except ValueError as exc:
        return str(exc)
    return ""


def _check_time(time: float, where: str) -> None:
    if not math.isfinite(time) or (time < 0 and time != UNKNOWN_TIME):
        raise ValueError(f"{where}: time must be >= 0 seconds or -1 (unknown), got {time}")


def read_bop_results(
    path: str | os.PathLike[str], bad_poses: Literal["refuse", "keep"] = "refuse"
) -> list[BopEstimate]:
    """Read a BOP19 results CSV -> its estimates, in file order.

    Args:
        path: the CSV.
        bad_poses: ``"refuse"`` (default): a row whose ``R`` / ``t`` are no pose (NaN/inf, ``R``
            not a rotation: a reflection, not orthonormal) refuses the file; ``"keep"``: such a
            row is returned with its values as given and the reason in
            :attr:`BopEstimate.error` (module doc).

    Raises:
        FileNotFoundError: no such file.
        ValueError: naming the file and line: a missing/wrong header, a row without 7 columns,
            non-integer or negative ids, non-numbers, NaN/inf, an ``R`` that is not a rotation
            (tolerance :data:`catre.checks.ROTATION_ATOL`; these two only with ``"refuse"``), a
            negative time other than -1, or rows of one image with different times; a
            ``bad_poses`` other than ``"refuse"`` / ``"keep"``.
    """
    if bad_poses not in ("refuse", "keep"):
        raise ValueError(f"bad_poses must be 'refuse' or 'keep', got {bad_poses!r}")
    keep = bad_poses == "keep"
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"BOP results file not found: {p}")
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as exc:
        raise ValueError(f"{p} is not a text file: {exc}") from exc
    except OSError as exc:
        raise ValueError(f"BOP results file {p} cannot be read: {exc.strerror or exc}") from exc
    if not lines or [c.strip() for c in lines[0].split(",")] != _COLUMNS:
        got = lines[0][:80] if lines else "an empty file"
        raise ValueError(f"{p} line 1: expected the header {BOP_CSV_HEADER!r}, got {got!r}")
    out: list[BopEstimate] = []
    times: dict[tuple[int, int], tuple[float, int]] = {}
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue  # trailing blank lines are common and harmless
        where = f"{p} line {n}"
        cols = line.split(",")
        if len(cols) != len(_COLUMNS):
            raise ValueError(f"{where}: expected {len(_COLUMNS)} comma-separated columns, got {len(cols)}")
        scene_id, im_id, obj_id = (_parse_int(cols[i], _COLUMNS[i], where) for i in range(3))
        score = float(_parse_floats(cols[3], 1, "score", where)[0])
        R = _parse_floats(cols[4], 9, "R", where, finite=not keep).reshape(3, 3)
        t = _parse_floats(cols[5], 3, "t", where, finite=not keep)
        time = float(_parse_floats(cols[6], 1, "time", where)[0])
        _check_time(time, where)
        error = _pose_problem(R, t, where) if keep else ""
        if not keep:
            check_rotations(R, f"{where}: R")
        # BOP's running time is per image: one image with two times is a broken file
        first = times.setdefault((scene_id, im_id), (time, n))
        if first[0] != time:
            raise ValueError(
                f"{where}: time {time} differs from {first[0]} on line {first[1]} for the same image "
                f"(scene {scene_id}, image {im_id}); BOP times are per image"
            )
        out.append(BopEstimate(scene_id, im_id, obj_id, score, R, t, time, error))
    return out


def check_millimetres(estimates: Sequence[BopEstimate], path: str | os.PathLike[str]) -> None:
    """Refuse a results CSV whose translations are metres: objects a median of under 10 mm in front
    of the camera are metres read as mm (no camera sees that close); refining or scoring them
    would report wrong poses. One check for every reader (refine, eval).

    Raises:
        ValueError: naming ``path``, when the median z of ``estimates`` is under 10 (mm); rows
            kept as no pose (:attr:`BopEstimate.error`) or with a NaN/inf z do not count.
    """
    zs = [e.t[2] for e in estimates if not e.error and math.isfinite(e.t[2])]
    if not zs:
        return
    z = float(np.median(zs))
    if z < 10.0:
        raise ValueError(
            f"{path}: the translations look like metres, not millimetres (median z {z:.4g}); BOP19 "
            "CSVs hold t in mm (multiply by 1000)"
        )


def _num(x: float) -> str:
    # repr is the shortest text that reads back to the same float: the round trip is exact
    return repr(float(x))


def write_bop_results(path: str | os.PathLike[str], estimates: Iterable[BopEstimate]) -> Path:
    """Write estimates as a BOP19 CSV (header + one line each, in the given order) -> the path.

    Raises:
        ValueError: an estimate with NaN/inf, a non-rotation ``R``, negative ids or a bad time
            (nothing is written then), or ``path`` cannot be written (naming it; the write is
            atomic, :func:`catre.data.io.atomic_write_text`).
    """
    rows = [BOP_CSV_HEADER]
    for i, e in enumerate(estimates):
        where = f"estimate {i} (scene {e.scene_id}, image {e.im_id}, obj {e.obj_id})"
        if min(e.scene_id, e.im_id, e.obj_id) < 0:
            raise ValueError(f"{where}: ids must be >= 0")
        vals = np.concatenate([[e.score], e.R.reshape(-1), e.t])
        if not np.all(np.isfinite(vals)):
            raise ValueError(f"{where}: score, R or t contains NaN or inf")
        _check_time(float(e.time), where)
        check_rotations(e.R, f"{where}: R")
        R = " ".join(_num(v) for v in e.R.reshape(-1))
        t = " ".join(_num(v) for v in e.t)
        rows.append(
            f"{int(e.scene_id)},{int(e.im_id)},{int(e.obj_id)},{_num(e.score)},{R},{t},{_num(e.time)}"
        )
    return atomic_write_text(path, "\n".join(rows) + "\n")  # never a half-written results file


def group_by_image(estimates: Iterable[BopEstimate]) -> dict[tuple[int, int], list[int]]:
    """``{(scene_id, im_id): [indices into estimates]}``, images in order of first appearance."""
    out: dict[tuple[int, int], list[int]] = {}
    for i, e in enumerate(estimates):
        out.setdefault(e.image, []).append(i)
    return out


def read_bop_targets(path: str | os.PathLike[str]) -> list[BopTarget]:
    """Read a BOP targets JSON (e.g. ``test_targets_bop19.json``) -> its entries.

    Raises:
        ValueError: not a list of objects with integer ``scene_id, im_id, obj_id, inst_count``
            (naming the file and the entry), or a repeated (image, obj_id).
    """
    p = Path(path)
    raw = load_json(p, "BOP targets file")
    if not isinstance(raw, list):
        raise ValueError(f"{p}: expected a JSON list of targets, got {type(raw).__name__}")
    out: list[BopTarget] = []
    seen: set[tuple[int, int, int]] = set()
    keys = ("scene_id", "im_id", "obj_id", "inst_count")
    for i, d in enumerate(raw):
        where = f"{p} entry {i}"
        if not isinstance(d, Mapping) or not set(keys) <= set(d):
            raise ValueError(f"{where}: expected an object with {list(keys)}")
        vals = []
        for k in keys:
            v = d[k]
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{where}: {k} must be a non-negative integer, got {v!r}")
            vals.append(v)
        key = (vals[0], vals[1], vals[2])
        if key in seen:
            raise ValueError(f"{where}: scene {key[0]} image {key[1]} obj_id {key[2]} is listed twice")
        seen.add(key)
        out.append(BopTarget(*vals))
    return out
