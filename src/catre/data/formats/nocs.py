"""REAL275 / CAMERA25 ("NOCS") frames as users have them on disk (DESIGN.md §8).

Layout: ``ROOT/<scene>/XXXX_{color.png, depth.png, mask.png, coord.png, meta.txt}`` plus SPD's
``XXXX_label.pkl`` (the poses). Only parsing lives here; depth decoding is
:func:`catre.data.depth.load_depth` and all pose maths stays in :mod:`catre.geometry`.

Problems with a whole file (missing, unreadable, all-zero depth, shapes or ids that do not agree)
raise ``FileNotFoundError`` / ``ValueError`` naming the file. Problems with one object (its mask
has no pixels, an unknown class id) skip that object and are counted in a
:class:`~catre.data.types.ReadReport` and logged, so no sample is ever silently wrong.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ...checks import as_finite_array, as_real_array, as_whole_array, check_id, check_rotations
from ...geometry.symmetry import CATEGORIES
from ..camera import CAMERA25, NAMED_INTRINSICS, REAL275, Intrinsics
from ..depth import load_depth, read_image
from ..io import load_json, natural_key
from ..pickles import load_pickle
from ..types import Frame, ObjectAnnotation, ReadReport

__all__ = [
    "MASK_BACKGROUND",
    "MetaLine",
    "default_intrinsics",
    "list_frames",
    "load_pickle",
    "read_annotations",
    "read_frame",
    "read_instance_models",
    "read_label",
    "read_mask",
    "read_meta",
]

#: NOCS mask value of background pixels.
MASK_BACKGROUND = 255

_FRAME_FILE = re.compile(r"^(\d+)_meta\.txt$")
_SUFFIXES = ("_color.png", "_depth.png", "_mask.png", "_coord.png", "_meta.txt", "_label.pkl")


# ----------------------------------------------------------------------------- generic files
def read_mask(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a NOCS instance mask PNG -> ``(H, W)`` uint8, instance id per pixel, 255 = background.

    Three-channel masks are reduced the way NOCS does it (``cv2.imread(...)[:, :, 2]``, the red
    channel of OpenCV's BGR order, i.e. channel 0 in Pillow's RGB order).
    """
    p = Path(path)
    mode, arr = read_image(p, "mask image")
    if mode == "P":
        raise ValueError(f"mask image {p} is a palette image; expected 8-bit grayscale or RGB ids")
    if arr.ndim == 3:
        arr = arr[..., 0]
    if arr.ndim != 2:
        raise ValueError(f"mask image {p} has shape {arr.shape}; expected (H, W) or (H, W, 3)")
    if arr.dtype != np.uint8:
        if arr.size and (arr.min() < 0 or arr.max() > 255):
            raise ValueError(f"mask image {p} has values outside 0..255 (mode {mode})")
        arr = arr.astype(np.uint8)
    return np.ascontiguousarray(arr)


class MetaLine(NamedTuple):
    """One ``meta.txt`` line."""

    inst_id: int
    class_id: int
    model_name: str


def read_meta(path: str | os.PathLike[str]) -> dict[int, MetaLine]:
    """Parse ``XXXX_meta.txt`` -> ``{inst_id: MetaLine}`` (class 0 = background lines included).

    REAL lines are ``inst_id class_id model_name``; CAMERA lines are
    ``inst_id class_id synset model_id`` (the model name is then the last field, as in SPD).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"meta file not found: {p}")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"meta file {p} cannot be read: {exc}") from exc
    out: dict[int, MetaLine] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) < 3:
            raise ValueError(f"{p}:{lineno}: expected 'inst_id class_id model_name', got {line!r}")
        try:
            inst_id, class_id = int(parts[0]), int(parts[1])
        except ValueError:
            raise ValueError(f"{p}:{lineno}: inst_id and class_id must be integers, got {line!r}") from None
        if inst_id in out:
            raise ValueError(f"{p}:{lineno}: instance id {inst_id} listed twice")
        out[inst_id] = MetaLine(inst_id, class_id, parts[-1])
    return out


_LABEL_REQUIRED = ("instance_ids", "class_ids", "rotations", "translations", "scales")


def read_label(path: str | os.PathLike[str]) -> dict[str, np.ndarray | list[Any]]:
    """Read and shape-check SPD's ``XXXX_label.pkl``.

    Returns a dict with ``instance_ids (N,) int64``, ``class_ids (N,) int64``,
    ``rotations (N, 3, 3)``, ``translations (N, 3)``, ``scales (N,)`` (float64), and when present
    ``size (N, 3)`` (normalised extents; ``sizes`` is accepted as an alias), ``bboxes (N, 4)``
    (y1, x1, y2, x2), ``handle_visibility (N,)`` and ``model_list`` (N names).
    """
    p = Path(path)
    raw = load_pickle(p)
    if not isinstance(raw, Mapping):
        raise ValueError(f"label file {p} holds a {type(raw).__name__}, expected a dict")
    missing = [k for k in _LABEL_REQUIRED if k not in raw]
    if missing:
        raise ValueError(f"label file {p} lacks the keys {missing} (has {sorted(map(str, raw))})")
    name = f"label file {p}: {{}}".format
    try:
        ids = as_whole_array(raw["instance_ids"], name("instance_ids")).reshape(-1)
        n = len(ids)
        # real numbers only (a complex or string array is refused, not cast); NaN is refused per object
        out: dict[str, Any] = {
            "instance_ids": ids,
            "class_ids": as_whole_array(raw["class_ids"], name("class_ids")).reshape(n),
            "rotations": as_real_array(raw["rotations"], name("rotations")).reshape(n, 3, 3),
            "translations": as_real_array(raw["translations"], name("translations")).reshape(n, 3),
            "scales": as_real_array(raw["scales"], name("scales")).reshape(n),
        }
        size_key = "size" if "size" in raw else "sizes" if "sizes" in raw else None
        if size_key is not None:
            out["size"] = as_real_array(raw[size_key], name(size_key)).reshape(n, 3)
        if "bboxes" in raw:  # pixel boxes: whole numbers (a NaN box has no pixels); int dtype kept
            boxes = np.asarray(raw["bboxes"])
            whole = as_whole_array(boxes, name("bboxes"))
            out["bboxes"] = (boxes if boxes.dtype.kind in "iu" else whole).reshape(n, 4)
        if "handle_visibility" in raw:
            hv = np.asarray(raw["handle_visibility"]).reshape(n)
            if hv.dtype.kind not in "biu" or not np.isin(hv, (0, 1)).all():  # "no" would read as True
                raise ValueError(
                    f"label file {p}: handle_visibility must hold 0 / 1 (or bools), got {hv.tolist()}"
                )
            out["handle_visibility"] = hv.astype(bool)
        if "model_list" in raw:
            ml = raw["model_list"]
            if not isinstance(ml, list | tuple | np.ndarray) or not all(isinstance(m, str) for m in ml):
                raise ValueError(f"label file {p}: model_list must be a list of model names")
            models = [str(m) for m in ml]
            if len(models) != n:
                raise ValueError(f"model_list has {len(models)} entries for {n} instances")
            out["model_list"] = models
    except (ValueError, TypeError) as exc:
        if str(exc).startswith(f"label file {p}"):  # already names the file and key
            raise
        raise ValueError(f"label file {p}: arrays do not agree in length/shape: {exc}") from exc
    if len(set(ids.tolist())) != n:
        raise ValueError(f"label file {p}: repeated instance_ids {ids.tolist()}")
    return out


# ----------------------------------------------------------------------------- intrinsics
def default_intrinsics(root: str | os.PathLike[str]) -> Intrinsics:
    """The camera of a NOCS-layout root.

    ``ROOT/intrinsics.json`` (written by ``catre synth``: fx, fy, cx, cy, width, height) wins;
    otherwise the nearest path component naming the dataset decides: ``real*`` -> REAL275,
    ``camera*`` -> CAMERA25; a bare ``val`` root is CAMERA25 (REAL275 has no val split).

    Raises:
        ValueError: the root gives no clue (pass ``intrinsics=`` explicitly), or a bad json.
    """
    r = Path(root)
    js = r / "intrinsics.json"
    if js.is_file():
        d = load_json(js, "intrinsics file")
        try:
            if not isinstance(d, Mapping):
                raise TypeError(f"got a {type(d).__name__}")
            return Intrinsics(
                float(d["fx"]),
                float(d["fy"]),
                float(d["cx"]),
                float(d["cy"]),
                check_id(d.get("width", 640), "width"),
                check_id(d.get("height", 480), "height"),
            )
        except (KeyError, TypeError, ValueError) as exc:
            msg = f"{js}: expected a json object with fx, fy, cx, cy[, width, height]: {exc}"
            raise ValueError(msg) from exc
    for part in reversed(r.resolve().parts):
        low = part.lower()
        if low.startswith("real"):
            return REAL275
        if low.startswith("camera"):
            return CAMERA25
    if r.resolve().name.lower() == "val":
        return CAMERA25
    raise ValueError(
        f"cannot tell the camera of {r}: no intrinsics.json and no 'real*'/'camera*' path component; "
        "pass intrinsics= (an Intrinsics, 'real275' or 'camera25')"
    )


def _resolve_intrinsics(root: Path, intrinsics: Intrinsics | str | None) -> Intrinsics:
    if intrinsics is None:
        return default_intrinsics(root)
    if isinstance(intrinsics, str):
        key = intrinsics.lower()
        if key not in NAMED_INTRINSICS:
            raise ValueError(f"intrinsics {intrinsics!r} is not one of {sorted(NAMED_INTRINSICS)}")
        return NAMED_INTRINSICS[key]
    if not isinstance(intrinsics, Intrinsics):
        raise ValueError(f"intrinsics must be an Intrinsics, a name or None, got {type(intrinsics).__name__}")
    return intrinsics


# ----------------------------------------------------------------------------- frames
def _normalise_frame_id(line: str) -> str:
    s = line.strip().replace("\\", "/")
    for suf in _SUFFIXES:
        if s.endswith(suf):
            return s[: -len(suf)]
    return s


def list_frames(root: str | os.PathLike[str], split_file: str | os.PathLike[str] | None = None) -> list[str]:
    """Frame ids (``"scene_1/0000"``, relative to ``root``) of a NOCS-layout directory.

    Without ``split_file`` every ``<scene>/XXXX_meta.txt`` under ``root`` is listed, in natural
    order. With it, one relative path per line (NOCS ``image_set`` style; suffixes such as
    ``_color.png`` and leading components naming ``root`` itself, e.g. ``real_test/scene_1/0000``,
    are dropped) and each listed frame must exist.
    """
    r = Path(root)
    if not r.is_dir():
        raise FileNotFoundError(f"dataset root not found: {r}")
    if split_file is None:
        ids = [
            f"{scene.name}/{m.group(1)}"
            for scene in r.iterdir()
            if scene.is_dir()
            for f in scene.iterdir()
            if (m := _FRAME_FILE.match(f.name))
        ]
        return sorted(ids, key=natural_key)
    sf = Path(split_file)
    if not sf.is_file():
        raise FileNotFoundError(f"split file not found: {sf}")
    out: list[str] = []
    for lineno, line in enumerate(sf.read_text().splitlines(), start=1):
        fid = _normalise_frame_id(line)
        if not fid or fid.startswith("#"):
            continue
        parts = fid.split("/")
        for k in range(len(parts)):
            cand = "/".join(parts[k:])
            if (r / f"{cand}_meta.txt").is_file():
                out.append(cand)
                break
        else:
            raise FileNotFoundError(f"{sf}:{lineno}: frame {fid!r} not found under {r} (no {fid}_meta.txt)")
    return out


def _label_objects(
    label: Mapping[str, Any],
    meta: Mapping[int, MetaLine],
    paths: Mapping[str, Path],
    present: set[int] | None,
    report: ReadReport,
    model_sizes: Mapping[str, np.ndarray] | None,
) -> list[ObjectAnnotation]:
    """Objects of a parsed label, checked against meta (and the mask ids ``present`` if given)."""
    label_file = paths["label.pkl"]
    objects: list[ObjectAnnotation] = []
    for i, inst in enumerate(label["instance_ids"].tolist()):
        where = f"{label_file} (instance {inst})"
        cls = int(label["class_ids"][i])
        if inst not in meta:
            msg = f"{where}: instance id is not listed in {paths['meta.txt']} (ids {sorted(meta)})"
            raise ValueError(msg)
        if meta[inst].class_id != cls:
            raise ValueError(f"{where}: class id {cls} but {paths['meta.txt']} says {meta[inst].class_id}")
        if not 1 <= cls <= len(CATEGORIES):
            report.skip("unknown_class", f"{where}: class id {cls} is not a NOCS class id (1..6)")
            continue
        if present is not None and inst not in present:
            report.skip("empty_mask", f"{where}: no pixel of {paths['mask.png']} has this instance id")
            continue
        R = label["rotations"][i]
        t = label["translations"][i]
        # float64 copies for the checks only: the annotation keeps the label's own arrays
        check_rotations(as_finite_array(R, f"{where}: rotation"), f"{where}: rotation")
        as_finite_array(t, f"{where}: translation")
        scale = float(label["scales"][i])
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"{where}: NOCS scale must be positive and finite, got {scale}")
        model = label["model_list"][i] if "model_list" in label else meta[inst].model_name
        if "size" in label:
            extents = label["size"][i]
        elif model_sizes is not None and model in model_sizes:
            extents = np.asarray(model_sizes[model], dtype=np.float64).reshape(3)
        else:
            raise ValueError(f"{where}: the label has no 'size' and model_sizes has no entry for {model!r}")
        if not (np.all(np.isfinite(extents)) and np.all(extents > 0)):
            raise ValueError(f"{where}: normalised size must be positive and finite, got {extents.tolist()}")
        hv = bool(label["handle_visibility"][i]) if "handle_visibility" in label else True
        bbox = tuple(int(v) for v in label["bboxes"][i]) if "bboxes" in label else None
        objects.append(
            ObjectAnnotation(
                inst_id=int(inst),
                category=CATEGORIES[cls - 1],
                class_id=cls,
                R=R,
                t=t,
                size=extents * scale,
                handle_visible=hv,
                bbox=bbox,  # type: ignore[arg-type]
                model_name=model,
                extra={"nocs_scale": scale, "size_normalised": np.array(extents, dtype=np.float64)},
            )
        )
    return objects


def read_annotations(
    root: str | os.PathLike[str],
    frame_id: str,
    report: ReadReport | None = None,
    model_sizes: Mapping[str, np.ndarray] | None = None,
) -> list[ObjectAnnotation]:
    """The objects of one frame from ``meta.txt`` + ``label.pkl`` only (no images are read).

    Cheap enough to index a whole dataset; unlike :func:`read_frame` it cannot notice instances
    whose mask is empty (those are caught when the frame itself is read).
    """
    base = Path(root) / _normalise_frame_id(frame_id)
    paths = {k: Path(f"{base}_{k}") for k in ("meta.txt", "label.pkl", "mask.png")}
    meta = read_meta(paths["meta.txt"])
    label = read_label(paths["label.pkl"])
    return _label_objects(
        label, meta, paths, None, report if report is not None else ReadReport(), model_sizes
    )


def read_frame(
    root: str | os.PathLike[str],
    frame_id: str,
    intrinsics: Intrinsics | str | None = None,
    load_color: bool = False,
    report: ReadReport | None = None,
    model_sizes: Mapping[str, np.ndarray] | None = None,
) -> Frame:
    """Read one NOCS frame with its SPD ``label.pkl`` poses.

    Args:
        root: dataset root (e.g. ``.../Real/test``).
        frame_id: ``"scene_1/0000"``.
        intrinsics: camera override (an :class:`Intrinsics` or ``"real275"``/``"camera25"``);
            default :func:`default_intrinsics` of ``root``.
        load_color: read the colour image now (otherwise lazily on ``frame.color``).
        report: collects skipped objects (a fresh one is used, and only logged, when None).
        model_sizes: normalised extents ``(3,)`` per model name, used when the label has no
            ``size`` (SPD's train labels).

    Returns:
        A :class:`Frame`: ``depth (H, W) uint16`` mm (``depth_scale`` 1000), ``mask (H, W) uint8``
        (255 background), objects with ``size = size_normalised * nocs_scale`` (metres), and
        ``extra = {"nocs_scale", "size_normalised"}`` for faithful write-back.
    """
    r = Path(root)
    fid = _normalise_frame_id(frame_id)
    base = r / fid
    report = report if report is not None else ReadReport()
    paths = {k: Path(f"{base}_{k}") for k in ("meta.txt", "label.pkl", "depth.png", "mask.png")}
    for p in paths.values():
        if not p.is_file():
            raise FileNotFoundError(f"frame {fid}: file not found: {p}")
    meta = read_meta(paths["meta.txt"])
    label = read_label(paths["label.pkl"])
    depth = load_depth(paths["depth.png"])
    if not np.any(depth):
        raise ValueError(f"depth image {paths['depth.png']} is zero everywhere (no measurement)")
    mask = read_mask(paths["mask.png"])
    if mask.shape != depth.shape:
        raise ValueError(
            f"mask image {paths['mask.png']} has shape {mask.shape} but the depth {paths['depth.png']} "
            f"has {depth.shape}"
        )
    K = _resolve_intrinsics(r, intrinsics)
    if (K.height, K.width) != depth.shape:
        raise ValueError(
            f"depth image {paths['depth.png']} is {depth.shape[1]}x{depth.shape[0]} but the "
            f"intrinsics are for {K.width}x{K.height}"
        )

    # Mask ids that meta.txt does not list cannot be attributed to any object: count them.
    present = {int(v) for v in np.unique(mask)} - {MASK_BACKGROUND}
    for v in sorted(present - set(meta)):
        msg = f"{paths['mask.png']}: instance id {v} is not in {paths['meta.txt']}"
        report.skip("mask_id_not_in_meta", msg)

    objects = _label_objects(label, meta, paths, present, report, model_sizes)
    frame = Frame(
        frame_id=fid,
        depth=depth,
        intrinsics=K,
        mask=mask,
        objects=objects,
        depth_scale=1000.0,
        background_id=MASK_BACKGROUND,
        color_path=Path(f"{base}_color.png"),
        coord_path=Path(f"{base}_coord.png") if Path(f"{base}_coord.png").is_file() else None,
    )
    if load_color:
        _ = frame.color
    return frame


def read_instance_models(root: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """The object models of a ``catre synth`` data set, in metres: ``{model_name: (M, 3)}``.

    ``root/obj_models.pkl`` holds NOCS-normalised surface points (box diagonal 1) and
    ``root/abs_scales.pkl`` the absolute box extents (metres); the model in the frame of the
    ground-truth pose (``x_cam = R x + t``) is the points times the box diagonal. These are the
    instance-level priors of training (:class:`catre.data.dataset.ObjectSampleDataset`).
    """
    r = Path(root)
    pts, scales = load_pickle(r / "obj_models.pkl"), load_pickle(r / "abs_scales.pkl")
    if not isinstance(pts, Mapping) or not isinstance(scales, Mapping):
        raise ValueError(f"{r}: obj_models.pkl and abs_scales.pkl must hold dicts keyed by model name")
    missing = sorted(map(str, set(pts) - set(scales)))
    if missing:
        raise ValueError(f"{r / 'abs_scales.pkl'}: no extents for model(s) {missing[:5]}")
    out = {}
    for name, p in pts.items():
        p = as_finite_array(p, f"{r / 'obj_models.pkl'} [{name}]")
        ext = as_finite_array(scales[name], f"{r / 'abs_scales.pkl'} [{name}]").reshape(-1)
        if p.ndim != 2 or p.shape[1] != 3 or ext.shape != (3,) or not np.all(ext > 0):
            raise ValueError(f"{r}: model {name!r} needs (M, 3) points and 3 positive extents")
        out[name] = (p * np.linalg.norm(ext)).astype(np.float32)
    return out
