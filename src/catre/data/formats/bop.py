"""BOP scenes (LM, YCB-V, ...) read as users have them, converted to metres (DESIGN.md §8).

Files per scene: ``scene_camera.json`` (``cam_K``, ``depth_scale``: raw depth * depth_scale =
mm), ``scene_gt.json`` (``cam_R_m2c``, ``cam_t_m2c`` in mm, ``obj_id``), ``scene_gt_info.json``
(boxes, visible fractions), ``depth/{im:06d}.png``, ``rgb/{im:06d}.{png,jpg}``,
``mask_visib/{im:06d}_{gt:06d}.png``; per dataset ``models/models_info.json`` (mm) and
``models/obj_{id:06d}.ply``.

Object-frame convention: BOP poses place the *model origin*; this project's poses place the
*box centre* (``x_cam = R @ (size * p) + t``, ``p`` in the unit box centred at 0). So
``t = t_m2c + R @ center`` with ``center = min + size / 2`` from ``models_info``; the BOP
translation is kept in ``extra["t_m2c"]`` and the offset in ``extra["model_center"]`` (metres).
:func:`model_to_box_translation` / :func:`box_to_model_translation` convert between the two.

Results files (the BOP19 CSV) and target lists are read and written by :mod:`catre.data.formats.bop_results`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ...checks import check_id, check_rotations
from ..camera import Intrinsics
from ..depth import load_depth, read_image
from ..io import load_json
from ..priors import fps_prior, resolve_prior
from ..types import Frame, ObjectAnnotation, ReadReport

if TYPE_CHECKING:
    import trimesh

__all__ = [
    "BOP_BACKGROUND",
    "BopGtPose",
    "BopModelInfo",
    "BopScene",
    "bop_instance_prior",
    "box_to_model_translation",
    "list_bop_frames",
    "load_bop_mesh",
    "load_bop_model",
    "load_bop_prior_source",
    "load_models_info",
    "model_to_box_translation",
    "read_bop_frame",
    "read_bop_gt",
    "read_bop_scene",
]

#: Background value of the instance-id image composed from ``mask_visib`` (ids are gt indices).
BOP_BACKGROUND = -1
_MM = 1e-3
_INFO_KEYS = ("diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z")


def _load_id_json(path: Path) -> dict[int, Any]:
    """A BOP JSON file keyed by integer ids (scene_camera, scene_gt, models_info, ...)."""
    d = load_json(path, "BOP file")
    if not isinstance(d, Mapping):
        raise ValueError(f"{path}: expected a JSON object keyed by ids, got {type(d).__name__}")
    bad = [k for k in d if not (k.isascii() and k.isdigit() and len(k) <= 18)]  # int() takes "1_0", "٣"
    if bad:
        raise ValueError(f"{path}: keys must be integer ids, got {sorted(bad)[:5]}")
    return {int(k): v for k, v in d.items()}


def _lists_by_image(d: dict[int, Any], path: Path) -> dict[int, list[Any]]:
    """``{im_id: [entry, ...]}`` of scene_gt / scene_gt_info, each entry an object."""
    for im, lst in d.items():
        if not isinstance(lst, list) or not all(isinstance(e, Mapping) for e in lst):
            raise ValueError(f"{path}: image {im} must map to a list of objects, got {str(lst)[:60]}")
    return d


def _whole_numbers(v: Any, n: int, where: str) -> list[int]:
    a = _floats(v, n, where)
    if not np.all(a == np.round(a)) or np.abs(a).max() > 2**31:
        raise ValueError(f"{where}: expected {n} whole numbers, got {a.tolist()}")
    return [int(x) for x in a]


def _floats(v: Any, n: int, where: str) -> np.ndarray:
    try:
        a = np.asarray(v)
        if a.dtype.kind not in "iuf":  # "1" or true would be cast to a number
            raise TypeError(f"got {str(v)[:60]}")
        a = a.astype(np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: expected {n} numbers: {exc}") from exc
    if a.size != n:
        raise ValueError(f"{where}: expected {n} numbers, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{where}: contains NaN or inf")
    return a


# ----------------------------------------------------------------------------- models
@dataclass(frozen=True)
class BopModelInfo:
    """One entry of ``models_info.json``, in metres.

    Attributes:
        obj_id: BOP object id.
        diameter: model diameter (m).
        min: (3,) box minimum corner in the model frame (m).
        size: (3,) box side lengths (m).
        symmetries_discrete: (K, 4, 4) model-frame symmetry transforms (translation in m).
        symmetries_continuous: list of ``(axis (3,), offset (3,) m)``.
    """

    obj_id: int
    diameter: float
    min: np.ndarray
    size: np.ndarray
    symmetries_discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    symmetries_continuous: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)

    @property
    def center(self) -> np.ndarray:
        """(3,) box centre in the model frame (m)."""
        return self.min + self.size / 2

    @property
    def symmetric(self) -> bool:
        """Whether the model has any annotated symmetry."""
        return len(self.symmetries_discrete) > 0 or len(self.symmetries_continuous) > 0


def load_models_info(path: str | os.PathLike[str]) -> dict[int, BopModelInfo]:
    """Read ``models_info.json`` -> ``{obj_id: BopModelInfo}`` with all lengths in metres."""
    p = Path(path)
    raw = _load_id_json(p)
    out: dict[int, BopModelInfo] = {}
    for oid, d in raw.items():
        where = f"{p}: object {oid}"
        if not isinstance(d, Mapping):
            raise ValueError(f"{where}: expected an object")
        missing = [k for k in _INFO_KEYS if k not in d]
        if missing:
            raise ValueError(f"{where}: missing keys {missing}")
        mn = _floats([d["min_x"], d["min_y"], d["min_z"]], 3, f"{where} min") * _MM
        size = _floats([d["size_x"], d["size_y"], d["size_z"]], 3, f"{where} size") * _MM
        diameter = float(_floats([d["diameter"]], 1, f"{where} diameter")[0]) * _MM
        if not np.all(size > 0) or not diameter > 0:
            raise ValueError(f"{where}: size and diameter must be positive")
        for key in ("symmetries_discrete", "symmetries_continuous"):
            if not isinstance(d.get(key, []), list):
                raise ValueError(f"{where}: {key} must be a list")
        disc = [
            _floats(s, 16, f"{where} symmetries_discrete[{i}]").reshape(4, 4)
            for i, s in enumerate(d.get("symmetries_discrete", []))
        ]
        disc_arr = np.array(disc).reshape(-1, 4, 4)
        disc_arr[:, :3, 3] *= _MM
        cont = []
        for i, s in enumerate(d.get("symmetries_continuous", [])):
            w = f"{where} symmetries_continuous[{i}]"
            if not isinstance(s, Mapping) or "axis" not in s:
                raise ValueError(f"{w}: expected an object with 'axis' (and 'offset')")
            axis = _floats(s["axis"], 3, f"{w} axis")
            if not np.linalg.norm(axis) > 0:
                raise ValueError(f"{w}: axis must be non-zero")
            offset = _floats(s.get("offset", [0, 0, 0]), 3, f"{w} offset") * _MM
            cont.append((axis / np.linalg.norm(axis), offset))
        out[oid] = BopModelInfo(oid, diameter, mn, size, disc_arr, cont)
    return out


def _read_ply(p: Path) -> Any:
    """The trimesh object of a model file (mesh or point cloud), errors naming the file."""
    import trimesh  # heavy import, only needed here

    if not p.is_file():
        raise FileNotFoundError(f"model file not found: {p}")
    try:
        # force="mesh" would turn a faceless PLY into an empty mesh, dropping its vertices
        model = trimesh.load(p, process=False)
        if isinstance(model, trimesh.Scene):  # several geometries: one mesh of them all
            model = trimesh.load(p, process=False, force="mesh")
        return model
    except Exception as exc:
        raise ValueError(f"model file {p} cannot be read: {exc}") from exc


def _has_faces(model: Any) -> bool:
    return len(getattr(model, "vertices", [])) > 0 and len(getattr(model, "faces", [])) > 0


def _scaled_vertices(model: Any, p: Path, unit_scale: float) -> np.ndarray:
    v = np.asarray(getattr(model, "vertices", []), dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"model file {p} has no vertices")
    return v * unit_scale


def _scaled_mesh(model: Any, unit_scale: float) -> trimesh.Trimesh:
    import trimesh  # heavy import, only needed here

    return trimesh.Trimesh(np.asarray(model.vertices, np.float64) * unit_scale, model.faces, process=False)


def load_bop_model(path: str | os.PathLike[str], unit_scale: float = _MM) -> np.ndarray:
    """Vertices of a BOP model PLY -> ``(V, 3)`` float64 in metres (mm * ``unit_scale``)."""
    p = Path(path)
    return _scaled_vertices(_read_ply(p), p, unit_scale)


def load_bop_mesh(path: str | os.PathLike[str], unit_scale: float = _MM) -> trimesh.Trimesh:
    """A BOP model PLY as a mesh, vertices scaled by ``unit_scale`` (default mm -> m; 1.0 keeps mm).

    Raises:
        FileNotFoundError / ValueError: missing file, unreadable file, no vertices or no faces.
    """
    p = Path(path)
    mesh = _read_ply(p)
    if not _has_faces(mesh):
        raise ValueError(f"model file {p} has no triangles (a mesh is needed)")
    return _scaled_mesh(mesh, unit_scale)


def load_bop_prior_source(
    path: str | os.PathLike[str], unit_scale: float = _MM
) -> trimesh.Trimesh | np.ndarray:
    """What :func:`bop_instance_prior` samples for a BOP model PLY, the file read once.

    Returns:
        The mesh (vertices scaled by ``unit_scale``, default mm -> m) when the PLY has faces, else
        its ``(V, 3)`` float64 vertices (a point-cloud model: its vertices are the samples).

    Raises:
        FileNotFoundError / ValueError: missing file, unreadable file or no vertices.
    """
    p = Path(path)
    model = _read_ply(p)
    return _scaled_mesh(model, unit_scale) if _has_faces(model) else _scaled_vertices(model, p, unit_scale)


def model_to_box_translation(R: np.ndarray, t_m2c: np.ndarray, center: np.ndarray) -> np.ndarray:
    """BOP model-origin translation -> this project's box-centre translation.

    ``t = t_m2c + R @ center``: the box centre sits at ``center`` in the model frame.

    Args:
        R: (B, 3, 3) or (3, 3) rotations model -> camera.
        t_m2c: (B, 3) or (3,) translations of the model origin.
        center: (B, 3) or (3,) box centres in the model frame, same unit as ``t_m2c``.

    Returns:
        (B, 3) or (3,) float64 box-centre translations.
    """
    R, t_m2c, c = (np.asarray(x, dtype=np.float64) for x in (R, t_m2c, center))
    return t_m2c + np.einsum("...ij,...j->...i", R, c)


def box_to_model_translation(R: np.ndarray, t: np.ndarray, center: np.ndarray) -> np.ndarray:
    """Inverse of :func:`model_to_box_translation`: ``t_m2c = t - R @ center``; shapes as there.

    A refined *size* plays no part: BOP poses place the unscaled model, whose box centre is
    put at the refined box centre ``t``.
    """
    R, t, c = (np.asarray(x, dtype=np.float64) for x in (R, t, center))
    return t - np.einsum("...ij,...j->...i", R, c)


def _sample_surface(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, 3)`` points uniform on the surface (faces drawn by area, uniform barycentrics)."""
    tri = np.asarray(mesh.triangles, dtype=np.float64)  # (F, 3, 3)
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not area.sum() > 0:
        raise ValueError("the model has no surface area")
    f = rng.choice(len(tri), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1  # fold the square onto the triangle
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    a, b, c = tri[f, 0], tri[f, 1], tri[f, 2]
    return a + u[:, None] * (b - a) + v[:, None] * (c - a)


def bop_instance_prior(
    model: trimesh.Trimesh | np.ndarray, info: BopModelInfo, n: int, seed: int = 0, oversample: int = 8
) -> np.ndarray:
    """The object's own shape as a prior: ``(n, 3)`` float32 points in the unit box.

    Points are drawn uniformly on the mesh surface (``oversample * n`` of them; for an
    ``(V, 3)`` vertex array, the vertices) and thinned to ``n`` by farthest-point sampling, then
    normalised with the model box of ``models_info`` (``p = (x - center) / size``), the box the
    BOP poses are converted to, so the prior lies in ``[-0.5, 0.5]^3``.

    Args:
        model: the mesh in metres (:func:`load_bop_mesh`) or its ``(V, 3)`` vertices (m).
        info: the object's ``models_info`` entry.
        n: points (the network's N_p).
    """
    rng = np.random.default_rng(seed)
    if isinstance(model, np.ndarray):
        pts = np.asarray(model, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            raise ValueError(f"model points must have shape (V, 3), got {pts.shape}")
    else:
        pts = _sample_surface(model, max(oversample, 1) * n, rng)
    p = (pts - info.center) / info.size
    if len(p) >= n:
        return fps_prior(p, n, seed=int(rng.integers(2**31)))
    return resolve_prior(p.astype(np.float32), n, seed=seed)[0]  # too few vertices: repeat some


# ----------------------------------------------------------------------------- scenes
@dataclass
class BopScene:
    """The json files of one BOP scene (loaded once; images are read per frame).

    Attributes:
        scene_dir: the scene directory (e.g. ``lm/test/000002``).
        camera: ``{im_id: scene_camera entry}``.
        gt: ``{im_id: [scene_gt entries]}`` (empty when the scene has no ``scene_gt.json``).
        gt_info: ``{im_id: [scene_gt_info entries]}`` or None.
    """

    scene_dir: Path
    camera: dict[int, dict[str, Any]]
    gt: dict[int, list[dict[str, Any]]]
    gt_info: dict[int, list[dict[str, Any]]] | None = None

    @property
    def im_ids(self) -> list[int]:
        """Sorted image ids of the scene."""
        return sorted(self.camera)


def read_bop_scene(scene_dir: str | os.PathLike[str]) -> BopScene:
    """Load ``scene_camera.json`` (required), ``scene_gt.json`` and ``scene_gt_info.json``."""
    d = Path(scene_dir)
    if not d.is_dir():
        raise FileNotFoundError(f"BOP scene directory not found: {d}")
    cam_p = d / "scene_camera.json"
    camera = _load_id_json(cam_p)
    for im, cam in camera.items():
        if not isinstance(cam, Mapping):
            raise ValueError(f"{cam_p}: image {im} must map to an object, got {str(cam)[:60]}")
    gt: dict[int, list[dict[str, Any]]] = {}
    gt_p = d / "scene_gt.json"
    if gt_p.is_file():
        gt = _lists_by_image(_load_id_json(gt_p), gt_p)
        extra_ids = sorted(set(gt) - set(camera))
        if extra_ids:
            raise ValueError(f"{gt_p}: images {extra_ids[:5]} have no entry in {cam_p}")
    info_p = d / "scene_gt_info.json"
    gt_info = _lists_by_image(_load_id_json(info_p), info_p) if info_p.is_file() else None
    if gt_info is not None:
        for im, lst in gt.items():
            n_info = len(gt_info.get(im, []))
            if n_info != len(lst):
                raise ValueError(f"{info_p}: image {im} has {n_info} entries, {gt_p} has {len(lst)}")
    return BopScene(d, camera, gt, gt_info)


def list_bop_frames(split_dir: str | os.PathLike[str]) -> list[tuple[Path, int]]:
    """``(scene_dir, im_id)`` of every image of every scene under a split dir (e.g. ``lm/test``)."""
    root = Path(split_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"BOP split directory not found: {root}")
    out: list[tuple[Path, int]] = []
    for sd in sorted(p for p in root.iterdir() if (p / "scene_camera.json").is_file()):
        cam_p = sd / "scene_camera.json"
        out.extend((sd, im) for im in sorted(_load_id_json(cam_p)))
    return out


@dataclass(eq=False)
class BopGtPose:
    """One ``scene_gt.json`` entry in BOP units (the evaluation works in mm).

    Attributes:
        gt_index: position in the image's gt list (the ``mask_visib`` file index).
        obj_id: BOP object id.
        R: (3, 3) rotation model -> camera; t: (3,) model-origin translation, mm.
        visib_fract: visible fraction from ``scene_gt_info.json`` (None without that file).
    """

    gt_index: int
    obj_id: int
    R: np.ndarray
    t: np.ndarray
    visib_fract: float | None = None


def read_bop_gt(scene: BopScene, im_id: int) -> list[BopGtPose]:
    """The ground-truth poses of one image, validated, in mm (no images are read).

    Raises:
        ValueError: an entry without ``cam_R_m2c``/``cam_t_m2c``/``obj_id``, non-numbers, NaN or a
            non-rotation (naming the file, image and gt index).
    """
    d = scene.scene_dir
    infos = scene.gt_info.get(im_id) if scene.gt_info is not None else None
    out = []
    for g, e in enumerate(scene.gt.get(im_id, [])):
        where = f"{d / 'scene_gt.json'} image {im_id} gt {g}"
        if not isinstance(e, Mapping) or not {"cam_R_m2c", "cam_t_m2c", "obj_id"} <= set(e):
            raise ValueError(f"{where}: expected cam_R_m2c, cam_t_m2c and obj_id")
        R = _floats(e["cam_R_m2c"], 9, f"{where} cam_R_m2c").reshape(3, 3)
        check_rotations(R, f"{where}: cam_R_m2c")
        t = _floats(e["cam_t_m2c"], 3, f"{where} cam_t_m2c")
        vf = None
        if infos is not None and "visib_fract" in infos[g]:
            where_info = f"{d / 'scene_gt_info.json'} image {im_id} gt {g}"
            vf = float(_floats([infos[g]["visib_fract"]], 1, f"{where_info} visib_fract")[0])
        out.append(BopGtPose(g, check_id(e["obj_id"], f"{where} obj_id"), R, t, vf))
    return out


def _image_path(d: Path, sub: str, im_id: int) -> Path | None:
    for ext in (".png", ".jpg", ".tif"):
        p = d / sub / f"{im_id:06d}{ext}"
        if p.is_file():
            return p
    return None


def read_bop_frame(
    scene: BopScene | str | os.PathLike[str],
    im_id: int,
    models_info: Mapping[int, BopModelInfo],
    names: Mapping[int, str] | None = None,
    load_color: bool = False,
    masks: bool = True,
    report: ReadReport | None = None,
    mask_dir: str = "mask_visib",
) -> Frame:
    """Read one BOP image with its objects, everything in metres.

    Args:
        scene: a :class:`BopScene` or a scene directory.
        im_id: image id.
        models_info: from :func:`load_models_info` (gives each object's box size and centre).
        names: optional ``obj_id -> category`` map; default ``f"obj_{obj_id:06d}"``.
        masks: compose the instance-id image from ``mask_visib``; objects whose visible mask is
            empty are skipped and counted in ``report``.
        mask_dir: the folder of those masks (``mask_visib``; ``mask_det`` holds the detector-like
            masks of ``catre synth --format bop``). Masks of another folder may overlap, as a
            detector's do: each object then keeps its own (``ObjectAnnotation.mask``) and the
            instance image gives overlapping pixels to the first.

    Returns:
        A :class:`Frame` with ``depth (H, W) uint16`` raw (``depth_scale`` = units per metre =
        ``1000 / scene depth_scale``), ``mask (H, W) int32`` with the gt index per pixel
        (``BOP_BACKGROUND`` = -1 elsewhere; None when ``masks`` is False), objects with ``inst_id`` =
        gt index, ``class_id`` = obj_id, ``size`` = the model box, ``t`` = box centre (see module
        doc) and ``extra`` = ``t_m2c``, ``model_center``, ``diameter``, ``symmetric``, ``visib_fract``.
    """
    sc = scene if isinstance(scene, BopScene) else read_bop_scene(scene)
    d = sc.scene_dir
    report = report if report is not None else ReadReport()
    if im_id not in sc.camera:
        raise ValueError(f"{d / 'scene_camera.json'}: no image {im_id}")
    cam = sc.camera[im_id]
    where_cam = f"{d / 'scene_camera.json'} image {im_id}"
    if "cam_K" not in cam:
        raise ValueError(f"{where_cam}: missing cam_K")
    K = _floats(cam["cam_K"], 9, f"{where_cam} cam_K").reshape(3, 3)
    ds = float(_floats([cam.get("depth_scale", 1.0)], 1, f"{where_cam} depth_scale")[0])
    if not ds > 0:
        raise ValueError(f"{where_cam}: depth_scale must be positive, got {ds}")
    depth_p = d / "depth" / f"{im_id:06d}.png"
    depth = load_depth(depth_p)
    if not np.any(depth):
        raise ValueError(f"depth image {depth_p} is zero everywhere (no measurement)")
    H, W = depth.shape
    try:
        intr = Intrinsics.from_matrix(K, width=W, height=H)
    except ValueError as exc:  # a zero focal length, a skew, ...
        raise ValueError(f"{where_cam} cam_K: {exc}") from None

    gt_list = sc.gt.get(im_id, [])
    infos = sc.gt_info.get(im_id) if sc.gt_info is not None else None
    inst_mask = np.full((H, W), BOP_BACKGROUND, dtype=np.int32) if masks else None
    own_masks: dict[int, np.ndarray] = {}
    if masks and gt_list and not (d / mask_dir).is_dir():
        raise FileNotFoundError(f"{d / mask_dir}: no such mask folder")
    objects: list[ObjectAnnotation] = []
    for g, e in enumerate(gt_list):
        where = f"{d / 'scene_gt.json'} image {im_id} gt {g}"
        if not isinstance(e, Mapping) or not {"cam_R_m2c", "cam_t_m2c", "obj_id"} <= set(e):
            raise ValueError(f"{where}: expected cam_R_m2c, cam_t_m2c and obj_id")
        oid = check_id(e["obj_id"], f"{where} obj_id")
        if oid not in models_info:
            report.skip("unknown_object", f"{where}: obj_id {oid} is not in models_info")
            continue
        info = models_info[oid]
        R = _floats(e["cam_R_m2c"], 9, f"{where} cam_R_m2c").reshape(3, 3)
        t_m2c = _floats(e["cam_t_m2c"], 3, f"{where} cam_t_m2c") * _MM
        check_rotations(R, f"{where}: cam_R_m2c")
        if inst_mask is not None:
            mp = d / mask_dir / f"{im_id:06d}_{g:06d}.png"
            m = _read_binary_mask(mp, (H, W))
            if not m.any():
                report.skip("empty_mask", f"{mp}: visible mask of obj_id {oid} has no pixels")
                continue
            if mask_dir != "mask_visib":  # detector masks overlap: each object keeps its own
                own_masks[g] = m
                inst_mask[m & (inst_mask == BOP_BACKGROUND)] = g
            else:
                if np.any(inst_mask[m] != BOP_BACKGROUND):
                    report.skip("mask_overlap", f"{mp}: overlaps an earlier visible mask; overlap reassigned")
                inst_mask[m] = g
        bbox = None
        extra: dict[str, Any] = {
            "t_m2c": t_m2c,
            "model_center": info.center.copy(),
            "diameter": info.diameter,
            "symmetric": info.symmetric,
        }
        if infos is not None:
            gi = infos[g]
            where_info = f"{d / 'scene_gt_info.json'} image {im_id} gt {g}"
            if "bbox_visib" in gi:
                x, y, w, h = _whole_numbers(gi["bbox_visib"], 4, f"{where_info} bbox_visib")
                bbox = (y, x, y + h, x + w)
            if "visib_fract" in gi:
                extra["visib_fract"] = float(_floats([gi["visib_fract"]], 1, f"{where_info} visib_fract")[0])
        objects.append(
            ObjectAnnotation(
                inst_id=g,
                category=names[oid] if names is not None and oid in names else f"obj_{oid:06d}",
                class_id=oid,
                R=R,
                t=t_m2c + R @ info.center,
                size=info.size.copy(),
                bbox=bbox,  # type: ignore[arg-type]
                mask=own_masks.get(g),
                extra=extra,
            )
        )
    frame = Frame(
        frame_id=f"{d.name}/{im_id:06d}",
        depth=depth,
        intrinsics=intr,
        mask=inst_mask,
        objects=objects,
        depth_scale=1000.0 / ds,
        background_id=BOP_BACKGROUND,
        color_path=_image_path(d, "rgb", im_id) or _image_path(d, "gray", im_id),
    )
    if load_color:
        _ = frame.color
    return frame


def _read_binary_mask(path: Path, shape: tuple[int, int]) -> np.ndarray:
    _, arr = read_image(path, "mask image")
    if arr.ndim == 3:
        arr = arr[..., 0]
    if arr.shape != shape:
        raise ValueError(f"mask image {path} has shape {arr.shape}, the depth has {shape}")
    return arr > 0
