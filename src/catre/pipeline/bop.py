"""BOP data sets: refine the estimates of a BOP19 results CSV, and score a CSV with BOP19.

:func:`refine_bop` (``catre refine --format bop``). Inputs: ``data`` a BOP split (``lmo/test``:
``{scene_id:06d}/scene_camera.json, scene_gt.json, depth/, mask_visib/``), ``models`` the models
directory (``models_info.json``, ``obj_{id:06d}.ply``), ``init`` a BOP19 CSV. Per image with init
rows, all objects are refined in one batch:

- each init row takes the visible gt mask (``mask_visib``) of an instance of its ``obj_id`` by the
  rule of :mod:`catre.data.inits.sources` (a row has no 2D box, so: the instance with the nearest box
  centre; several rows may pick the same instance). A row without such a mask is not refined
  and is reported;
- a row whose pose is no pose (``R`` or ``t`` NaN/inf, ``R`` a reflection or not orthonormal) is
  kept as given, never refined, and reported with its file, line and reason (``refine_info``:
  ``ok`` False, ``reason`` ``bad_init``); a BOP19 CSV has no form for it, so its row is left out
  of ``results.csv`` (BOP19 scores a missing estimate as a miss). Every other row is refined
  exactly as without it;
- the init moves from the model origin to the box centre with the model's box from
  ``models_info`` as its size (:func:`catre.data.inits.sources.read_bop_inits`), and the refined pose
  moves back (the refined size is not part of a BOP pose; it is kept in ``refine_info.json``);
- the prior is the object's own model (``prior="instance"``: points on its surface, normalised
  into the unit box by the model box) or a bundled category prior (``prior="category"``, naming
  every object's category with ``categories``, ``["1=mug", ...]``). With an instance-level
  refiner (``catre_instance``, ``catre_instance_box``; ``prior`` "instance" or "box") the points
  stay in metres and the network derives its FPS or box-corner prior from them;
- ``masks="mask_visib"`` (the gt visible masks, default) or another mask folder of the split
  with the same file names, e.g. ``mask_det`` (the detector-like masks of ``catre synth --format
  bop``).

Output (``out``): ``results.csv`` (BOP19: refined poses, the init's score, ``time`` = the image's
observation + refinement seconds; rows of objects that were not refined keep the init pose
exactly) and ``refine_info.json`` (settings, one entry per init row with ``ok`` / ``error``,
counts). Images whose files are broken are reported, skipped and left out of ``results.csv``.

:func:`evaluate_bop` (``catre eval bop``): the BOP19 protocol (AR of VSD, MSSD, MSPD) over every
image of the split with gt (or the images / objects of a targets file); an object without an
estimate is a miss. Broken inputs raise: an evaluation that silently drops ground truth would
report a wrong number.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from PIL import Image
from tqdm import tqdm

from ..data.depth import load_depth
from ..data.formats.bop import (
    bop_instance_prior,
    box_to_model_translation,
    list_bop_frames,
    load_bop_mesh,
    load_bop_model,
    load_bop_prior_source,
    load_models_info,
    read_bop_frame,
    read_bop_gt,
    read_bop_scene,
)
from ..data.formats.bop_results import (
    BopEstimate,
    check_millimetres,
    group_by_image,
    read_bop_results,
    read_bop_targets,
    write_bop_results,
)
from ..data.inits.sources import InitFrame, prepare_output_dir, read_bop_inits
from ..data.io import atomic_write_text, check_output_path, claim_output
from ..data.observation import FailReason
from ..data.types import ReadReport
from ..eval.bop import symmetry_transforms
from ..eval.bop_protocol import BOP_ERRORS, BopObjectModel, BopReport, evaluate_image
from ..eval.pose import add, add_summary, adds
from ..geometry.symmetry import CATEGORIES
from ..refiner import FrameRefiner, IcpFinish, Refiner
from ..viz.draw import save_annotated
from .loop import frames_without_init, run_frames, vis_path
from .refine import FrameOutcome, RefineReport, refine_inits

__all__ = ["AddReport", "BopEvalReport", "evaluate_add", "evaluate_bop", "parse_categories", "refine_bop"]


def parse_categories(items: Sequence[str] | None, known_ids: Sequence[int]) -> dict[int, str]:
    """``["1=mug", "5=can"]`` -> ``{1: "mug", 5: "can"}``.

    Raises:
        ValueError: a malformed item, an obj_id absent from ``known_ids`` (models_info), a name
            that is not a bundled category, or an obj_id given twice.
    """
    out: dict[int, str] = {}
    for item in items or []:
        oid_s, sep, name = item.partition("=")
        try:
            oid = int(oid_s)
        except ValueError:
            oid = -1
        if not sep or oid < 0 or not name:
            raise ValueError(f"--category {item!r}: expected OBJ_ID=NAME, e.g. 1=mug")
        if oid not in known_ids:
            raise ValueError(f"--category {item!r}: obj_id {oid} is not in models_info ({sorted(known_ids)})")
        if name not in CATEGORIES:
            raise ValueError(f"--category {item!r}: unknown category {name!r}; expected one of {CATEGORIES}")
        if oid in out and out[oid] != name:
            raise ValueError(f"--category: obj_id {oid} is given twice ({out[oid]!r}, {name!r})")
        out[oid] = name
    return out


def _instance_priors(
    models_dir: Path, infos: Mapping[int, Any], obj_ids: set[int], n: int, seed: int
) -> dict[int, np.ndarray]:
    """``{obj_id: (n, 3) prior}`` from each object's own model (a mesh, or a point-cloud PLY)."""
    return {
        oid: bop_instance_prior(
            load_bop_prior_source(models_dir / f"obj_{oid:06d}.ply"), infos[oid], n, seed=seed
        )
        for oid in sorted(obj_ids)
    }


def _check_bop_args(prior: str, refiner: FrameRefiner, vis: int) -> None:
    """Refuse a prior the refiner cannot take, and a negative ``vis``."""
    if prior not in ("instance", "box", "category"):
        raise ValueError(f"prior must be 'instance', 'box' or 'category', got {prior!r}")
    if refiner.instance and prior == "category":
        raise ValueError(
            f"prior='category': {refiner.name} is an instance-level refiner; use 'instance' or 'box'"
        )
    if not refiner.instance and prior == "box":
        raise ValueError("prior='box' needs an instance-level box-prior model (catre_instance_box)")
    kind = refiner.config.instance_prior if isinstance(refiner, Refiner) else "fps"  # ICP: the model itself
    if refiner.instance and (prior == "box") != (kind == "box"):
        have = "the box-corner prior" if kind == "box" else "the FPS prior (--prior instance)"
        raise ValueError(f"prior={prior!r}: the model was trained with {have}")
    if vis < 0:
        raise ValueError(f"vis must be >= 0, got {vis}")


def _bop_priors(
    refiner: FrameRefiner,
    prior: str,
    models_dir: Path,
    infos: Mapping[int, Any],
    obj_ids: set[int],
    names: Mapping[int, str],
) -> dict[int, np.ndarray] | None:
    """``{obj_id: prior points}`` (None: the bundled category priors); raises when
    ``prior="category"`` lacks a category for some object."""
    if prior == "category":
        missing = sorted(obj_ids - set(names))
        if missing:
            raise ValueError(
                f"--prior category needs --category OBJ_ID=NAME for every object; missing obj_id(s) {missing}"
            )
    if refiner.instance:  # the model in metres; the refiner takes its FPS / box prior from it
        unit = _instance_priors(models_dir, infos, obj_ids, 1024, refiner.seed)
        return {oid: (p * infos[oid].size).astype(np.float32) for oid, p in unit.items()}
    if prior == "instance":
        return _instance_priors(models_dir, infos, obj_ids, refiner.n_prior or 1024, refiner.seed)
    return None


@dataclass
class _BopRun:
    """One :func:`refine_bop` run's state: the frame loop's ``read`` / ``use`` and the rows."""

    refiner: FrameRefiner
    split: Path
    out_dir: Path
    infos: Mapping[int, Any]
    names: Mapping[int, str]
    priors: Mapping[int, np.ndarray] | None
    rows_in: Sequence[Any]
    masks: str
    iters: int
    rep: RefineReport
    vis: int
    scenes: dict[int, Any] = field(default_factory=dict)
    read_report: ReadReport = field(default_factory=ReadReport)
    rows: dict[int, BopEstimate] = field(default_factory=dict)  # init row -> output row
    objects: list[dict[str, Any]] = field(default_factory=list)

    def read(self, f: InitFrame) -> tuple[Any, FrameOutcome]:
        """Read and refine one image."""
        scene_id, im_id = (int(x) for x in f.frame_id.split("/"))
        if scene_id not in self.scenes:
            self.scenes[scene_id] = read_bop_scene(self.split / f"{scene_id:06d}")
        frame = read_bop_frame(self.scenes[scene_id], im_id, self.infos, names=self.names,
                               report=self.read_report, mask_dir=self.masks)  # fmt: skip
        pri = np.stack([self.priors[o.class_id] for o in f.objects]) if self.priors is not None else None
        return frame, refine_inits(self.refiner, f, frame, self.iters, prior=pri)

    def use(self, f: InitFrame, got: tuple[Any, FrameOutcome]) -> None:
        """One output row and one ``refine_info`` entry per init row of the image."""
        frame, res = got
        rep = self.rep
        rep.done += 1
        rep.t_refine += res.seconds
        rep.n_obj += len(f.objects)  # as the NOCS run counts: every init, a failed one too
        scene_id, im_id = (int(x) for x in f.frame_id.split("/"))
        for j, o in enumerate(f.objects):
            x = self.rows_in[o.index]
            ok = bool(res.ok[j])
            rep.n_failed += not ok
            if ok:
                R, t_box = res.final[0][j], res.final[1][j]
                t = box_to_model_translation(R, t_box, self.infos[x.obj_id].center) * 1e3  # m -> mm
                self.rows[o.index] = BopEstimate(scene_id, im_id, x.obj_id, x.score, R, t, res.seconds)
            else:  # not refined: the init, bit for bit
                rep.failed.append(f"{f.frame_id}, obj_id {x.obj_id} (init row {o.index}): {res.errors[j]}")
                if not o.error:  # a row that is no pose has no BOP19 form: reported, not written
                    est = BopEstimate(scene_id, im_id, x.obj_id, x.score, x.R, x.t, res.seconds)
                    self.rows[o.index] = est
            self.objects[o.index] = _object_entry(o.index, scene_id, im_id, x, res, j, ok)
        if len(rep.vis) < self.vis:
            try:
                rep.vis.append(save_annotated(
                    vis_path(self.out_dir, f.frame_id), frame.color, frame.intrinsics,
                    gt=[(g.R, g.t, g.size) for g in frame.objects],
                    init=[p for p, m, r in zip(zip(*res.init, strict=True), res.mask_source, res.reasons,
                                               strict=True) if m and r != FailReason.BAD_INIT.value],
                    refined=[p for p, k in zip(zip(*res.final, strict=True), res.ok, strict=True) if k],
                ))  # fmt: skip
            except (ValueError, FileNotFoundError) as exc:
                tqdm.write(f"no picture of image {f.frame_id}: {exc}")


def _object_entry(
    index: int, scene_id: int, im_id: int, x: Any, res: FrameOutcome, j: int, ok: bool
) -> dict[str, Any]:
    """The ``refine_info.json`` entry of init row ``index`` (object ``j`` of its image)."""
    return {
        "init_row": index,
        "scene_id": scene_id,
        "im_id": im_id,
        "obj_id": x.obj_id,
        "score": x.score,
        "gt_index": res.gt_ids[j],
        "ok": ok,
        "error": res.errors[j],
        "reason": res.reasons[j],
        "refined_size_m": [float(v) for v in res.final[2][j]] if ok else None,
        "n_points": int(res.n_valid[j]),
        "fit": float(res.fit[j]) if ok else None,
        "icp_finish": _icp_entry(res.icp, j) if ok and res.icp is not None else None,
    }


def _icp_entry(icp: IcpFinish, j: int) -> dict[str, Any]:
    """What the ICP finish did to object ``j``: kept or not, how far it turned (degrees) and moved
    (mm) the estimate, the fit scores before and after."""
    return {
        "kept": bool(icp.kept[j]),
        "rot_deg": float(icp.rot_deg[j]),
        "trans_mm": float(icp.trans_mm[j]),
        "fit_before": float(icp.fit_before[j]),
        "fit_icp": float(icp.fit_icp[j]),
    }


def _bop_info(
    run: _BopRun, init: str | os.PathLike[str], models_dir: Path, prior: str, n_images: int
) -> dict[str, Any]:
    """What ``refine_info.json`` holds: the settings, the counts and one entry per init row."""
    refiner, rep, objects = run.refiner, run.rep, run.objects
    n_failed_rows = sum(1 for o in objects if o and not o["ok"])
    n_refined = sum(1 for o in objects if o and o["ok"])
    return {
        "format": "bop",
        "method": refiner.name,
        "data": str(run.split),
        "models": str(models_dir),
        "init": str(init),
        "prior": prior,
        "masks": run.masks,
        "categories": {str(k): v for k, v in sorted(run.names.items())},
        "iters": run.iters,
        "n_obs": refiner.n_obs,
        "n_prior": refiner.n_prior or 1024,
        "refiner": refiner.settings(),
        "precision": rep.precision,
        "device": rep.device,
        "seed": refiner.seed,
        "note": "results.csv holds the refined poses (model origin, mm); rows with ok False were not "
        "refined and keep the init pose; time = observation + refinement seconds of the image; rows "
        "of broken images are not written, nor rows whose init is no pose (reason bad_init: a NaN, a "
        "reflection, a rotation that is not orthonormal; its error names the file and line), which "
        "a BOP19 CSV cannot hold",
        "counts": {
            "images": n_images,
            "images_refined": rep.done,
            "images_broken": len(rep.broken),
            "init_rows": len(run.rows_in),
            "rows_written": len(run.rows),
            "objects_refined": n_refined,
            "objects_not_refined": n_failed_rows,
            "not_refined_reasons": dict(Counter(o["reason"] for o in objects if o and not o["ok"])),
            "read_skips": dict(run.read_report.skipped),
        },
        "broken_images": rep.broken,
        "objects": [o for o in objects if o],
    }


def refine_bop(
    data: str | os.PathLike[str],
    models: str | os.PathLike[str],
    init: str | os.PathLike[str],
    out: str | os.PathLike[str],
    refiner: FrameRefiner,
    *,
    prior: Literal["instance", "box", "category"] = "instance",
    categories: Sequence[str] | None = None,
    masks: str = "mask_visib",
    iters: int | None = None,
    vis: int = 0,
    progress: bool = True,
    overwrite: bool = False,
) -> RefineReport:
    """Refine the estimates of the BOP19 CSV ``init`` on the BOP split ``data`` (module doc);
    an ``out`` holding a ``results.csv`` is refused unless ``overwrite``.

    Returns:
        A :class:`~catre.pipeline.refine.RefineReport` (``unit="image"``, ``out`` the CSV).

    Raises:
        FileNotFoundError / ValueError: missing directories or files, a malformed CSV, obj_ids
        without a models_info entry, ``prior="category"`` without a category for every object.
    """
    _check_bop_args(prior, refiner, vis)
    iters = refiner.resolve_iters(iters)
    split, models_dir = Path(data), Path(models)
    if not split.is_dir():
        raise FileNotFoundError(f"--data directory not found: {split}")
    if not (models_dir / "models_info.json").is_file():
        raise FileNotFoundError(f"--models {models_dir}: models_info.json not found there")
    check_output_path(out, {"--init": init, "--data": data, "--models": models})
    infos = load_models_info(models_dir / "models_info.json")
    names = parse_categories(categories, list(infos))
    frames, rows_in = read_bop_inits(init, infos, names, bad_poses="keep")  # one bad row: reported
    priors = _bop_priors(refiner, prior, models_dir, infos, {e.obj_id for e in rows_in}, names)
    with claim_output(out):  # a second run into out at the same time is refused, not mixed in
        out_dir = prepare_output_dir(out, overwrite, "results.csv")
        rep = RefineReport(refiner.name, "image", out_dir / "results.csv", split, iters=iters,
                           device=refiner.settings()["device"],
                           precision=refiner.settings()["precision"])  # fmt: skip
        run = _BopRun(refiner, split, out_dir, infos, names, priors, rows_in, masks, iters, rep, vis,
                      objects=[{} for _ in rows_in])  # fmt: skip
        rep.wall = run_frames(frames, lambda f: f.frame_id, run.read, run.use, rep.broken,
                              desc=f"catre refine ({refiner.name})", unit="image",
                              progress=progress)  # fmt: skip
        rep.n_without_init = frames_without_init(lambda: len(list_bop_frames(split)), len(frames))
        if rep.done == 0:  # every image skipped (reported in rep.broken): no results.csv to mislead
            return rep
        write_bop_results(out_dir / "results.csv", [run.rows[i] for i in sorted(run.rows)])
        info = _bop_info(run, init, models_dir, prior, len(frames))
        atomic_write_text(out_dir / "refine_info.json", json.dumps(info, indent=2) + "\n")
        rep.n_failed = info["counts"]["objects_not_refined"]
        return rep


# ----------------------------------------------------------------------------- evaluation
@dataclass
class BopEvalReport:
    """What :func:`evaluate_bop` measured.

    Attributes:
        summary: AR_MSSD, AR_MSPD, AR_VSD, AR (fractions in [0, 1], NaN where not computed),
            counts, and ``per_object`` rows when asked for.
        n_unused: estimates for images outside the evaluation (not used).
    """

    summary: dict[str, Any]
    n_unused: int = 0
    rows: list[tuple[str, dict[str, Any]]] = field(default_factory=list)


def _bop_models(models_dir: Path, obj_ids: set[int], with_mesh: bool) -> dict[int, Any]:
    """The evaluation's view of each needed object, in mm."""
    info_p = models_dir / "models_info.json"
    infos = load_models_info(info_p)
    missing = sorted(obj_ids - set(infos))
    if missing:
        raise ValueError(f"{info_p}: no entry for obj_id(s) {missing}, which have ground truth")
    out = {}
    for oid in sorted(obj_ids):
        ply = models_dir / f"obj_{oid:06d}.ply"
        mesh = load_bop_mesh(ply, unit_scale=1.0) if with_mesh else None  # the file is read once
        info = infos[oid]
        syms = symmetry_transforms(info.symmetries_discrete, info.symmetries_continuous, unit_scale=1000.0)
        out[oid] = BopObjectModel(
            oid,
            np.asarray(mesh.vertices) if mesh is not None else load_bop_model(ply, unit_scale=1.0),
            syms,
            infos[oid].diameter * 1000.0,
            mesh,
        )
    return out


def _image_width(scene_dir: Path, im_id: int) -> int:
    for sub in ("depth", "rgb", "gray"):
        for ext in (".png", ".jpg", ".tif"):
            p = scene_dir / sub / f"{im_id:06d}{ext}"
            if p.is_file():
                with Image.open(p) as im:  # reads the header only
                    return int(im.size[0])
    raise FileNotFoundError(f"{scene_dir}: no depth/rgb image for image {im_id} (its width scales MSPD)")


def _images_to_evaluate(
    split: Path, targets: str | os.PathLike[str] | None, scene: Callable[[int], Any]
) -> dict[tuple[int, int], dict[int, int] | None]:
    """The images to evaluate; with a targets file, which objects and how many instances."""
    todo: dict[tuple[int, int], dict[int, int] | None] = {}
    if targets:
        listed: dict[tuple[int, int], dict[int, int]] = {}
        for tg in read_bop_targets(targets):
            listed.setdefault((tg.scene_id, tg.im_id), {})[tg.obj_id] = tg.inst_count
        todo.update(listed)
    else:
        for sd, im in list_bop_frames(split):
            if scene(int(sd.name)).gt.get(im):
                todo[(int(sd.name), im)] = None
    if not todo:
        raise ValueError(f"{split}: no image with ground truth to evaluate")
    return todo


def _evaluate_one(
    key: tuple[int, int],
    counts: dict[int, int] | None,
    sc: Any,
    gt: Sequence[Any],
    e: Sequence[BopEstimate],
    objs: Mapping[int, Any],
    errs: tuple[str, ...],
    targets: str | os.PathLike[str] | None,
    *,
    visib_min: float,
    vsd_delta: float,
) -> list[Any]:
    """The per-gt errors of one image (:func:`catre.eval.bop_protocol.evaluate_image`)."""
    im = key[1]
    if counts is not None:
        absent = sorted(set(counts) - {g.obj_id for g in gt})
        if absent:
            raise ValueError(f"{targets}: scene {key[0]} image {im} has no gt of obj_id {absent}")
    if im not in sc.camera or "cam_K" not in sc.camera[im]:
        raise ValueError(f"{sc.scene_dir / 'scene_camera.json'}: no cam_K for image {im}")
    cam = sc.camera[im]
    K = np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3)
    depth = None
    if "vsd" in errs:
        depth = load_depth(sc.scene_dir / "depth" / f"{im:06d}.png").astype(np.float64)
        depth *= float(cam.get("depth_scale", 1.0))  # raw * depth_scale = mm
    width = depth.shape[1] if depth is not None else _image_width(sc.scene_dir, im)
    return evaluate_image(
        key[0], im, [x.obj_id for x in e], [x.score for x in e],
        np.array([x.R for x in e]).reshape(-1, 3, 3), np.array([x.t for x in e]).reshape(-1, 3),
        [g.obj_id for g in gt], np.array([g.R for g in gt]).reshape(-1, 3, 3),
        np.array([g.t for g in gt]).reshape(-1, 3), [g.visib_fract for g in gt], objs, K, width,
        errors=errs, depth=depth, inst_counts=counts, visib_min=visib_min, vsd_delta=vsd_delta,
    )  # fmt: skip


def evaluate_bop(
    results: str | os.PathLike[str],
    data: str | os.PathLike[str],
    models: str | os.PathLike[str],
    *,
    errors: Sequence[str] = ("mssd", "mspd", "vsd"),
    per_object: bool = False,
    targets: str | os.PathLike[str] | None = None,
    visib_min: float = 0.1,
    vsd_delta: float = 15.0,
    progress: bool = True,
) -> BopEvalReport:
    """Score the BOP19 CSV ``results`` on the split ``data`` with the models of ``models`` (mm).

    Args:
        errors: pose errors to compute (AR needs all three).
        per_object: add one summary row per obj_id.
        targets: a BOP targets JSON: evaluate only its image / object pairs, with their
            ``inst_count``; without it every image with gt, gt instances with ``visib_fract >=
            visib_min``.
        vsd_delta: VSD visibility tolerance, mm (ITODD: 5).

    Raises:
        FileNotFoundError / ValueError: missing or malformed inputs, no gt to evaluate.
    """
    split, models_dir = Path(data), Path(models)
    if not split.is_dir():
        raise FileNotFoundError(f"--data directory not found: {split}")
    if not models_dir.is_dir():
        raise FileNotFoundError(f"--models directory not found: {models_dir}")
    errs = tuple(e for e in BOP_ERRORS if e in errors)
    ests = read_bop_results(results)
    check_millimetres(ests, results)
    by_image = group_by_image(ests)
    scenes: dict[int, Any] = {}

    def scene(scene_id: int) -> Any:
        if scene_id not in scenes:
            scenes[scene_id] = read_bop_scene(split / f"{scene_id:06d}")
        return scenes[scene_id]

    todo = _images_to_evaluate(split, targets, scene)
    gts = {key: read_bop_gt(scene(key[0]), key[1]) for key in todo}
    obj_ids = {g.obj_id for lst in gts.values() for g in lst}
    objs = _bop_models(models_dir, obj_ids, "vsd" in errs)

    per_image = []
    for key, counts in tqdm(todo.items(), desc="catre eval bop", unit="image", disable=not progress):
        e = [ests[i] for i in by_image.get(key, [])]
        per_image += _evaluate_one(key, counts, scene(key[0]), gts[key], e, objs, errs, targets,
                                   visib_min=visib_min, vsd_delta=vsd_delta)  # fmt: skip
    report = BopReport(per_image, errs)
    if report.n_gt() == 0:
        raise ValueError(f"{split}: no valid gt instance (visib_fract >= {visib_min}) to evaluate")
    summary = report.summary(per_object=per_object)
    unused = sum(len(v) for k, v in by_image.items() if k not in todo)
    summary["n_estimates_outside_evaluated_images"] = unused
    rows = [("all", summary)]
    if per_object:
        rows += [(f"obj {o}", s) for o, s in summary["per_object"].items()]
    return BopEvalReport(summary, unused, rows)


@dataclass
class AddReport:
    """What :func:`evaluate_add` measured (the instance-level metrics of LM / YCB-V).

    Attributes:
        summary: ``add_01d`` (recall of ADD(-S) < 0.1 x diameter, %), ``auc`` (AUC of ADD(-S) for
            thresholds 0-10 cm, %), ``median_mm`` (over the gts with an estimate), ``n_gt``,
            ``n_missing`` (gts without an estimate: failures in the recall and the AUC).
        per_object: the same per obj_id.
        errors: ``(n_gt,)`` ADD(-S) error of every gt in mm (inf where no estimate).
        obj_ids: ``(n_gt,)`` each gt's obj_id.
        diameters: ``(n_gt,)`` each gt's model diameter in mm.
    """

    summary: dict[str, float]
    per_object: dict[int, dict[str, float]]
    errors: np.ndarray
    obj_ids: np.ndarray
    diameters: np.ndarray

    def summary_of(self, obj_ids: Iterable[int]) -> dict[str, float]:
        """The summary pooled over the gts of ``obj_ids`` (a category, an unseen group).

        Raises:
            ValueError: no gt of ``obj_ids`` was evaluated.
        """
        sel = np.isin(self.obj_ids, np.fromiter((int(i) for i in obj_ids), dtype=np.int64))
        if not sel.any():
            raise ValueError(f"obj_ids: no evaluated gt of {sorted(set(obj_ids))}")
        return add_summary(self.errors[sel], self.diameters[sel])


def evaluate_add(
    results: str | os.PathLike[str],
    data: str | os.PathLike[str],
    models: str | os.PathLike[str],
    *,
    visib_min: float = 0.1,
    progress: bool = True,
) -> AddReport:
    """ADD (ADD-S for objects with symmetries in ``models_info``) of the BOP19 CSV ``results``.

    Every gt instance with ``visib_fract >= visib_min`` takes the highest-scored estimate of its
    obj_id in its image (one estimate per gt, as in the LM protocol); a gt without one is a
    failure. Errors in mm on the model's vertices; recall at 0.1 x the model diameter and the AUC
    of the accuracy curve for thresholds 0-100 mm (:func:`catre.eval.pose.auc_add`).
    """
    split, models_dir = Path(data), Path(models)
    if not split.is_dir():
        raise FileNotFoundError(f"--data directory not found: {split}")
    ests = read_bop_results(results)
    check_millimetres(ests, results)
    by_image = group_by_image(ests)
    rows: list[tuple[int, float, float]] = []  # obj_id, error mm, diameter mm
    gts: dict[tuple[int, int], list[Any]] = {}
    scenes: dict[Path, Any] = {}
    for sd, im in list_bop_frames(split):
        if sd not in scenes:
            scenes[sd] = read_bop_scene(sd)
        sc = scenes[sd]
        gts[(int(sd.name), im)] = [g for g in read_bop_gt(sc, im)
                                   if g.visib_fract is None or g.visib_fract >= visib_min]  # fmt: skip
    obj_ids = {g.obj_id for lst in gts.values() for g in lst}
    if not obj_ids:
        raise ValueError(f"{split}: no gt instance (visib_fract >= {visib_min}) to evaluate")
    objs = _bop_models(models_dir, obj_ids, with_mesh=False)
    for key, gt in tqdm(gts.items(), desc="catre eval add", unit="image", disable=not progress):
        cand = [ests[i] for i in by_image.get(key, [])]
        for g in gt:
            mine = [e for e in cand if e.obj_id == g.obj_id]
            o = objs[g.obj_id]
            if not mine:
                rows.append((g.obj_id, math.inf, o.diameter))
                continue
            e = max(mine, key=lambda x: x.score)
            fn = adds if len(o.syms) > 1 else add
            rows.append((g.obj_id, fn(e.R, e.t, g.R, g.t, o.points), o.diameter))

    ids = np.array([r[0] for r in rows], dtype=np.int64)
    err = np.array([r[1] for r in rows], dtype=np.float64)
    dia = np.array([r[2] for r in rows], dtype=np.float64)
    per_obj = {oid: add_summary(err[ids == oid], dia[ids == oid]) for oid in sorted(obj_ids)}
    return AddReport(add_summary(err, dia), per_obj, err, ids, dia)
