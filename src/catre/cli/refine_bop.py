"""``catre refine --format bop``: refine the estimates of a BOP19 results CSV on a BOP split.

Inputs: ``--data`` a BOP split (``lmo/test``: ``{scene_id:06d}/scene_camera.json, scene_gt.json,
depth/, mask_visib/``), ``--models`` the models directory (``models_info.json``,
``obj_{id:06d}.ply``), ``--init`` a BOP19 CSV (:mod:`catre.data.bop_results`).

Per image with init rows, all objects are refined in one batch:

- each init row takes the visible gt mask (``mask_visib``) of an instance of its ``obj_id``; with
  several instances, the one whose box centre is nearest to the init's (several inits may pick
  the same instance). An init without such a mask is not refined and is reported;
- the init moves from the model origin to the box centre (``t = t_m2c + R @ center``,
  :func:`catre.data.bop.model_to_box_translation`) with the model's box from ``models_info`` as
  its size, and the refined pose moves back (the refined size is not part of a BOP pose; it is
  kept in ``refine_info.json``);
- the prior is the object's own model (``--prior instance``, the default: points on its surface,
  normalised into the unit box by the model box) or a bundled category prior (``--prior
  category``, naming every object's category with ``--category OBJ_ID=NAME``).

Output (``--out``): ``results.csv`` (BOP19: refined poses, the init's score, ``time`` = the
image's observation + refinement seconds; rows of objects that were not refined keep the init
pose exactly) and ``refine_info.json`` (settings, one entry per init row with ``ok`` / ``error``,
counts). Images whose files are broken are reported, skipped and left out of ``results.csv``.
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["match_to_gt", "parse_categories", "run_bop"]


def parse_categories(items: Sequence[str] | None, known_ids: Sequence[int]) -> dict[int, str]:
    """``["1=mug", "5=can"]`` -> ``{1: "mug", 5: "can"}``.

    Raises:
        ValueError: a malformed item, an obj_id absent from ``known_ids`` (models_info), a name
            that is not a bundled category, or an obj_id given twice.
    """
    from catre.geometry.symmetry import CATEGORIES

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


def match_to_gt(obj_ids: Sequence[int], t: np.ndarray, gt: Sequence[Any]) -> list[int | None]:
    """The gt instance each init uses for its mask.

    Args:
        obj_ids: (B,) init object ids.
        t: (B, 3) init box-centre translations (m).
        gt: the frame's objects with a visible mask (``ObjectAnnotation``: ``class_id`` = obj_id,
            ``inst_id`` = gt index, ``t`` = box centre).

    Returns:
        B gt indices (``inst_id``), None where the image has no visible instance of that obj_id;
        among several instances, the one with the nearest box centre.
    """
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    out: list[int | None] = []
    for oid, ti in zip(obj_ids, t, strict=True):
        cands = [o for o in gt if o.class_id == oid]
        if not cands:
            out.append(None)
            continue
        d = [float(np.linalg.norm(o.t - ti)) for o in cands]
        out.append(int(cands[int(np.argmin(d))].inst_id))
    return out


def _instance_priors(
    models_dir: Path, infos: Mapping[int, Any], obj_ids: set[int], n: int, seed: int
) -> dict[int, np.ndarray]:
    """``{obj_id: (n, 3) prior}`` from each object's own model."""
    from catre.data.bop import bop_instance_prior, load_bop_mesh, load_bop_model

    out = {}
    for oid in sorted(obj_ids):
        ply = models_dir / f"obj_{oid:06d}.ply"
        try:
            model: Any = load_bop_mesh(ply)
        except ValueError as exc:
            if "no triangles" not in str(exc):
                raise
            model = load_bop_model(ply)  # a point-cloud model: its vertices are the samples
        out[oid] = bop_instance_prior(model, infos[oid], n, seed=seed)
    return out


def run_bop(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    import catre
    from catre.data.bop import (
        box_to_model_translation,
        list_bop_frames,
        load_models_info,
        model_to_box_translation,
        read_bop_frame,
        read_bop_scene,
    )
    from catre.data.bop_results import BopEstimate, group_by_image, read_bop_results, write_bop_results
    from catre.data.types import ReadReport
    from catre.viz.draw import annotate

    from .common import RunSummary, load_model, print_run_summary

    prior = args.prior or "instance"
    if args.iters is not None and args.iters < 1:
        raise ValueError(f"--iters must be >= 1, got {args.iters}")
    if args.vis < 0:
        raise ValueError(f"--vis must be >= 0, got {args.vis}")
    split = Path(args.data)
    if not split.is_dir():
        raise FileNotFoundError(f"--data directory not found: {split}")
    if not args.models:
        raise ValueError("--format bop needs --models MODELS_DIR (models_info.json, obj_XXXXXX.ply)")
    models_dir = Path(args.models)
    if not (models_dir / "models_info.json").is_file():
        raise FileNotFoundError(f"--models {models_dir}: models_info.json not found there")
    infos = load_models_info(models_dir / "models_info.json")
    names = parse_categories(args.category, list(infos))
    ests = read_bop_results(args.init)
    if not ests:
        raise ValueError(f"--init {args.init} holds no estimates")
    obj_ids = {e.obj_id for e in ests}
    unknown = sorted(obj_ids - set(infos))
    if unknown:
        where = models_dir / "models_info.json"
        raise ValueError(f"--init {args.init}: obj_id(s) {unknown} are not in {where}")
    if prior == "category":
        missing = sorted(obj_ids - set(names))
        if missing:
            raise ValueError(
                f"--prior category needs --category OBJ_ID=NAME for every object; missing obj_id(s) {missing}"
            )

    ref = catre.Refiner(load_model(args), device=args.device, precision=args.precision, seed=args.seed)
    iters = args.iters or ref.config.iters
    priors = (
        _instance_priors(models_dir, infos, obj_ids, ref.config.n_prior, args.seed)
        if prior == "instance"
        else None
    )
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)

    images = group_by_image(ests)
    scenes: dict[int, Any] = {}
    report = ReadReport()
    rows: dict[int, BopEstimate] = {}  # init row -> output row
    objects: list[dict[str, Any]] = [{} for _ in ests]
    broken: dict[str, str] = {}
    n_obj = n_failed = n_vis = 0
    t_refine = 0.0
    tic_all = time.perf_counter()
    for (scene_id, im_id), idx in tqdm(
        images.items(), desc="catre refine", unit="image", disable=args.no_progress
    ):
        fid = f"{scene_id:06d}/{im_id:06d}"
        try:
            if scene_id not in scenes:
                scenes[scene_id] = read_bop_scene(split / f"{scene_id:06d}")
            frame = read_bop_frame(scenes[scene_id], im_id, infos, names=names, report=report)
            e = [ests[i] for i in idx]
            R0 = np.stack([x.R for x in e])
            center = np.stack([infos[x.obj_id].center for x in e])
            t0 = model_to_box_translation(R0, np.stack([x.t for x in e]) * 1e-3, center)
            s0 = np.stack([infos[x.obj_id].size for x in e])
            gid = match_to_gt([x.obj_id for x in e], t0, frame.objects)
            sel = [j for j, g in enumerate(gid) if g is not None]
            tic = time.perf_counter()
            out = ref.refine_frame(
                frame.depth,
                frame.intrinsics,
                frame.mask,  # the gt-index image composed from mask_visib
                [names.get(e[j].obj_id, f"obj_{e[j].obj_id:06d}") for j in sel],
                R0[sel],
                t0[sel],
                s0[sel],
                iters,
                depth_scale=frame.depth_scale,
                instance_ids=[gid[j] for j in sel],
                prior=np.stack([priors[e[j].obj_id] for j in sel]) if priors is not None and sel else None,
            )
            seconds = time.perf_counter() - tic
        except (ValueError, FileNotFoundError) as exc:
            broken[fid] = str(exc)
            tqdm.write(f"skipped image {fid}: {exc}")
            continue
        t_refine += seconds
        n_obj += len(sel)
        pos = {j: k for k, j in enumerate(sel)}
        for j, (i, x) in enumerate(zip(idx, e, strict=True)):
            k = pos.get(j)
            ok = k is not None and bool(out.ok[k])
            if k is None:
                err, reason = f"no visible gt mask of obj_id {x.obj_id} in this image", "no mask"
            else:
                err = "" if ok else str(out.errors[k])
                reason = "" if ok else "diverged" if err.startswith("refinement diverged") else "observation"
            n_failed += not ok
            if ok:
                R, t_box = np.asarray(out.R[k], np.float64), np.asarray(out.t[k], np.float64)
                t = box_to_model_translation(R, t_box, infos[x.obj_id].center) * 1e3  # m -> mm
                rows[i] = BopEstimate(scene_id, im_id, x.obj_id, x.score, R, t, seconds)
            else:  # not refined: the init, bit for bit
                rows[i] = BopEstimate(scene_id, im_id, x.obj_id, x.score, x.R, x.t, seconds)
            objects[i] = {
                "init_row": i,
                "scene_id": scene_id,
                "im_id": im_id,
                "obj_id": x.obj_id,
                "score": x.score,
                "gt_index": gid[j],
                "ok": ok,
                "error": err,
                "reason": reason,
                "refined_size_m": [float(v) for v in out.s[k]] if ok else None,
                "n_points": int(out.n_valid[k]) if k is not None else 0,
            }
        if n_vis < args.vis:
            try:
                img = annotate(
                    frame.color,
                    frame.intrinsics,
                    gt=[(o.R, o.t, o.size) for o in frame.objects],
                    init=[(R0[j], t0[j], s0[j]) for j in sel],
                    refined=[(out.R[k], out.t[k], out.s[k]) for k in range(len(sel)) if out.ok[k]],
                )
            except (ValueError, FileNotFoundError) as exc:
                tqdm.write(f"no picture of image {fid}: {exc}")
            else:
                vis = out_dir / "vis" / (fid.replace("/", "_") + ".png")
                vis.parent.mkdir(parents=True, exist_ok=True)
                img.save(vis)
                n_vis += 1
    wall = time.perf_counter() - tic_all

    write_bop_results(out_dir / "results.csv", [rows[i] for i in sorted(rows)])
    done = len(images) - len(broken)
    reasons = Counter(o["reason"] for o in objects if o and not o["ok"])
    info = {
        "format": "bop",
        "data": str(split),
        "models": str(models_dir),
        "init": str(args.init),
        "prior": prior,
        "categories": {str(k): v for k, v in sorted(names.items())},
        "iters": iters,
        "n_obs": ref.config.n_obs,
        "n_prior": ref.config.n_prior,
        "precision": args.precision,
        "device": str(ref.device),
        "seed": args.seed,
        "note": "results.csv holds the refined poses (model origin, mm); rows with ok False were not "
        "refined and keep the init pose; time = observation + refinement seconds of the image; rows "
        "of broken images are not written",
        "counts": {
            "images": len(images),
            "images_refined": done,
            "images_broken": len(broken),
            "init_rows": len(ests),
            "rows_written": len(rows),
            "objects_refined": len(rows) - n_failed,
            "objects_not_refined": n_failed,
            "not_refined_reasons": dict(reasons),
            "read_skips": dict(report.skipped),
        },
        "broken_images": broken,
        "objects": [o for o in objects if o],
    }
    (out_dir / "refine_info.json").write_text(json.dumps(info, indent=2) + "\n")

    print(
        f"refined {len(rows) - n_failed} objects in {done} images -> {out_dir / 'results.csv'} "
        f"({n_failed} objects not refined (no mask / observation failed / diverged): kept at init)"
    )
    try:
        n_data = len(list_bop_frames(split))
    except (ValueError, FileNotFoundError):
        n_data = 0
    run = RunSummary("image", split, n_obj, done, t_refine, wall, broken, n_data - len(images))
    print_run_summary(run, iters=iters, device=ref.device, precision=args.precision)
    return 1 if done == 0 else 0
