"""``catre refine``: refine the init poses of a whole data set and write NOCS/SPD results files.

``--format nocs`` (the default) is described here; ``--format bop`` (a BOP split, a BOP19 results
CSV as init, ``--models``, ``results.csv`` out) is :mod:`catre.cli.refine_bop`.

Inputs: a NOCS-layout ``--data`` directory (``scene_k/XXXX_{depth,mask,meta,label}``) and init
poses, either a directory of ``results_*.pkl`` (NOCS / SPD / DualPoseNet / ``catre perturb``) or
the reference init JSON. Each init is matched to its frame by the results' ``image_path`` (or
file name) / the JSON key ``scene_k/XXXX``. All objects of a frame are refined in one batch.

Output (``--out``): one ``results_*.pkl`` per frame that ``catre eval nocs`` and SPD's
``compute_mAP`` read: ``pred_RTs`` / ``pred_scales`` hold the refined poses, every other key is
copied (gt_*, pred_scores, pred_bboxes, pred_class_ids, ...), plus

- ``pred_RTs_iter (K+1, n, 4, 4)`` / ``pred_scales_iter (K+1, n, 3)``: index 0 the initial pose,
  then one entry per iteration (the layout :mod:`catre.eval.plots` reads);
- ``refine_ok (n,)`` bool: False for objects that were *not* refined because their observation
  failed (no mask, empty mask, no depth, too few points) or the refinement diverged (a
  non-positive size): they keep their initial pose everywhere; ``refine_errors`` (n strings,
  "" when refined) says why; ``refine_mask_source`` (n strings) where each object's mask came
  from; ``refine_info`` a dict of settings.

Masks per prediction, first available: the init JSON's ``segmentation``; a results file's
``pred_masks (H, W, n)``; the gt instance named by ``pred_inst_ids`` (results) / ``inst_id``
(JSON), as ``catre perturb`` writes; else the gt instance of the same class whose mask box
overlaps the prediction's box best (2D IoU >= 0.5). A prediction with none is not refined.

Frames whose inputs are broken (missing or unreadable files, shapes that disagree) are reported
and skipped, and counted at the end; nothing is guessed.
"""

from __future__ import annotations

import argparse
import copy
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .common import RunSummary, add_model_args, print_run_summary

#: 2D IoU a prediction's box needs with a gt instance's mask box to borrow that mask.
MIN_BOX_IOU = 0.5


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "refine",
        help="refine init poses of a data set, write results_*.pkl",
        description="Refine the init poses (results_*.pkl directory or the reference init JSON) "
        "of every frame of a NOCS-layout data set and write NOCS/SPD results files; with --format bop, "
        "the estimates of a BOP19 results CSV on a BOP split, written as a BOP19 CSV.",
    )
    p.add_argument("--data", required=True, help="data set root (NOCS: scene_k/XXXX_*; BOP: e.g. lmo/test)")
    p.add_argument("--format", choices=("nocs", "bop"), default="nocs", help="data set layout")
    p.add_argument(
        "--init", required=True, help="results_*.pkl directory / pickle, or an init JSON (BOP: a BOP19 CSV)"
    )
    p.add_argument("--out", required=True, help="output directory (results_*.pkl; BOP: results.csv)")
    p.add_argument("--iters", type=int, default=None, help="iterations (default: the model's, 4)")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")
    p.add_argument("--vis", type=int, default=0, metavar="N", help="save N annotated frames in OUT/vis")
    p.add_argument("--seed", type=int, default=0, help="seed of the point sampling")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    b = p.add_argument_group("BOP (--format bop)")
    b.add_argument("--models", metavar="DIR", help="models directory (models_info.json, obj_XXXXXX.ply)")
    b.add_argument(
        "--prior",
        choices=("instance", "category"),
        default=None,
        help="instance: points of the object's own model (default); category: a bundled category prior",
    )
    b.add_argument(
        "--category",
        nargs="+",
        action="extend",
        metavar="OBJ_ID=NAME",
        help="category of an obj_id (bottle, bowl, camera, can, laptop, mug); needed by --prior category",
    )
    add_model_args(p)
    p.set_defaults(func=run)


@dataclass
class FrameJob:
    """One frame to refine: its id, the init result (gt + preds) and where to write it.

    ``from_json``: the init came from the JSON, so the gt is read from the frame's label.
    """

    frame_id: str
    result: Any  # catre.data.results.ImageResult
    out_name: str
    from_json: bool = False
    notes: list[str] = field(default_factory=list)


def load_jobs(init: str | Path) -> list[FrameJob]:
    """The frames of an init source (results directory / pickle, or the init JSON)."""
    from catre.data.results import ImageResult, read_init_json, read_results_dir
    from catre.eval.perturb import results_name

    p = Path(init)
    if p.suffix.lower() == ".json":
        return [
            FrameJob(fid.strip("/"), ImageResult(pred=preds, image_path=fid), results_name(fid), True)
            for fid, preds in read_init_json(p).items()
        ]
    results = read_results_dir(p)
    per_file: dict[Path | None, int] = {}
    for r in results:
        per_file[r.source] = per_file.get(r.source, 0) + 1
    jobs = []
    for i, r in enumerate(results):
        if r.frame_id is None:
            raise ValueError(f"{r.source}: result {i} has no image_path naming its frame")
        # one image per file: keep the user's file name; several: one file per frame
        single = r.source is not None and per_file[r.source] == 1
        name = r.source.name if single else results_name(r.frame_id)  # type: ignore[union-attr]
        jobs.append(FrameJob(r.frame_id, r, name))
    names = [j.out_name for j in jobs]
    if len(set(names)) != len(names):
        raise ValueError(f"{p}: several results name the same frame; output names would clash")
    return jobs


def _box_iou(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    """2D IoU of two ``(y1, x1, y2, x2)`` boxes."""
    h = min(a[2], b[2]) - max(a[0], b[0])
    w = min(a[3], b[3]) - max(a[1], b[1])
    inter = max(h, 0) * max(w, 0)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _mask_box(m: np.ndarray) -> tuple[int, int, int, int] | None:
    ys, xs = np.nonzero(m)
    if not len(ys):
        return None
    return int(ys.min()), int(xs.min()), int(ys.max()) + 1, int(xs.max()) + 1


def resolve_masks(job: FrameJob, frame: Any) -> tuple[np.ndarray, list[str]]:
    """``(B, H, W)`` bool mask per prediction and where it came from ("" = none found)."""
    preds = job.result.pred
    H, W = frame.depth.shape
    masks = np.zeros((len(preds), H, W), dtype=bool)
    source = [""] * len(preds)
    extra = job.result.extra
    pred_masks = np.asarray(extra["pred_masks"]) if "pred_masks" in extra else None
    if pred_masks is not None and pred_masks.shape != (H, W, len(preds)):
        raise ValueError(f"pred_masks has shape {pred_masks.shape}, expected ({H}, {W}, {len(preds)})")
    inst_ids = np.asarray(extra["pred_inst_ids"]).reshape(-1) if "pred_inst_ids" in extra else None
    if inst_ids is not None and len(inst_ids) != len(preds):
        raise ValueError(f"pred_inst_ids has {len(inst_ids)} entries for {len(preds)} predictions")
    gt_boxes = {o.inst_id: _mask_box(frame.mask == o.inst_id) for o in frame.objects}
    for i, p in enumerate(preds):
        gid = None
        if p.mask is not None:
            if p.mask.shape != (H, W):
                raise ValueError(f"prediction {i}: segmentation is {p.mask.shape}, the depth {(H, W)}")
            masks[i], source[i] = p.mask, "segmentation"
            continue
        if pred_masks is not None:
            masks[i], source[i] = pred_masks[..., i].astype(bool), "pred_masks"
            continue
        if inst_ids is not None:
            gid, source[i] = int(inst_ids[i]), "pred_inst_ids"
        elif "inst_id" in p.extra.get("init_json", {}):
            gid, source[i] = int(p.extra["init_json"]["inst_id"]), "inst_id"
        elif p.bbox is not None:
            cands = [
                (_box_iou(p.bbox, gt_boxes[o.inst_id]), o.inst_id)  # type: ignore[arg-type]
                for o in frame.objects
                if o.class_id == p.class_id and gt_boxes[o.inst_id] is not None
            ]
            best = max(cands, default=(0.0, None))
            if best[0] >= MIN_BOX_IOU:
                gid, source[i] = best[1], "gt mask by box"
        if gid is not None:
            masks[i] = frame.mask == gid
    return masks, source


def _iteration_arrays(result: Any, history: list[tuple[np.ndarray, ...]]) -> tuple[np.ndarray, np.ndarray]:
    """``pred_RTs_iter (K, n, 4, 4)``, ``pred_scales_iter (K, n, 3)`` for poses ``history`` (K of
    them, each ``(R (n,3,3), t (n,3), s (n,3))``), written exactly as ``pred_RTs`` would be."""
    from catre.data.results import result_to_dict

    n = len(result.pred)
    RTs, scales = np.zeros((len(history), n, 4, 4)), np.zeros((len(history), n, 3))
    for k, (R, t, s) in enumerate(history):
        r = copy.copy(result)
        r.pred = [_with_pose(o, R[i], t[i], s[i]) for i, o in enumerate(result.pred)]
        d = result_to_dict(r)
        RTs[k], scales[k] = d["pred_RTs"], d["pred_scales"]
    return RTs, scales


def _with_pose(obj: Any, R: np.ndarray, t: np.ndarray, s: np.ndarray) -> Any:
    """A copy of ``obj`` with a new pose; the unchanged init (same values) stays bit-exact."""
    o = copy.copy(obj)
    if not (np.array_equal(R, obj.R) and np.array_equal(t, obj.t) and np.array_equal(s, obj.size)):
        o.R, o.t, o.size = (np.asarray(v, np.float64) for v in (R, t, s))
    return o


def refine_job(ref: Any, job: FrameJob, frame: Any, iters: int | None) -> tuple[Any, dict[str, Any], Any]:
    """Refine one frame: ``(output ImageResult, extra keys, FrameRefineResult)``."""
    result = copy.copy(job.result)
    if job.from_json:
        result.gt = list(frame.objects)
        result.image_path = frame.frame_id
    preds = [copy.copy(o) for o in result.pred]
    for o in preds:
        if o.score is None:  # the JSON's score is optional, SPD's results need one
            o.score = 1.0
            job.notes.append("score absent from the init: set to 1.0")
    masks, source = resolve_masks(job, frame)
    for i, o in enumerate(preds):
        if o.bbox is None:
            o.bbox = _mask_box(masks[i]) or (0, 0, 0, 0)
        o.mask = None  # results files carry no masks
    result.pred = preds
    R = np.stack([o.R for o in preds]) if preds else np.zeros((0, 3, 3))
    t = np.stack([o.t for o in preds]) if preds else np.zeros((0, 3))
    s = np.stack([o.size for o in preds]) if preds else np.zeros((0, 3))
    out = ref.refine_frame(
        frame.depth,
        frame.intrinsics,
        masks,
        [o.category for o in preds],
        R,
        t,
        s,
        iters,
        depth_scale=frame.depth_scale,
    )
    errors = [
        ("no mask for this prediction" if not source[i] else out.errors[i]) if not out.ok[i] else ""
        for i in range(len(preds))
    ]
    # Failed objects keep the init *exactly* (not its float32 round trip).
    init64 = (R, t, s)
    hist = [
        tuple(
            np.where(out.ok.reshape(-1, *([1] * (a.ndim - 1))), a, b) for a, b in zip(h, init64, strict=True)
        )
        for h in out.history
    ]
    RTs, scales = _iteration_arrays(result, [init64, *hist])
    final = hist[-1] if hist else init64
    result.pred = [_with_pose(o, final[0][i], final[1][i], final[2][i]) for i, o in enumerate(preds)]
    extra = {
        "pred_RTs_iter": RTs,
        "pred_scales_iter": scales,
        "refine_ok": out.ok.copy(),
        "refine_errors": errors,
        "refine_mask_source": source,
    }
    return result, extra, out


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    import catre
    from catre.data.nocs import list_frames, read_frame
    from catre.data.results import write_results_pkl
    from catre.viz.draw import annotate

    from .common import load_model

    if args.format == "bop":
        from .refine_bop import run_bop

        return run_bop(args)
    bop_only = [f"--{k}" for k in ("models", "prior", "category") if getattr(args, k, None) is not None]
    if bop_only:
        raise ValueError(f"{', '.join(bop_only)}: only used with --format bop")
    if args.iters is not None and args.iters < 1:
        raise ValueError(f"--iters must be >= 1, got {args.iters}")
    if args.vis < 0:
        raise ValueError(f"--vis must be >= 0, got {args.vis}")
    data = Path(args.data)
    if not data.is_dir():
        raise FileNotFoundError(f"--data directory not found: {data}")
    jobs = load_jobs(args.init)
    if not jobs:
        raise ValueError(f"--init {args.init} holds no frames")
    ref = catre.Refiner(load_model(args), device=args.device, precision=args.precision, seed=args.seed)
    iters = args.iters or ref.config.iters
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    info = {
        "iters": iters,
        "n_obs": ref.config.n_obs,
        "precision": args.precision,
        "init": str(args.init),
        "note": "pred_RTs/pred_scales are the refined poses; objects with refine_ok False were not "
        "refined (their observation failed, see refine_errors) and keep the initial pose; "
        "pred_RTs_iter[0] is the initial pose, [k] the pose after iteration k",
    }

    broken: dict[str, str] = {}
    n_obj = n_failed = n_vis = 0
    t_refine = 0.0
    tic_all = time.perf_counter()
    for job in tqdm(jobs, desc="catre refine", unit="frame", disable=args.no_progress):
        try:
            frame = read_frame(data, job.frame_id)
            tic = time.perf_counter()
            result, extra, out = refine_job(ref, job, frame, iters)
            t_refine += time.perf_counter() - tic
            notes = sorted(set(job.notes))
            write_results_pkl(
                out_dir / job.out_name, result, {**extra, "refine_info": {**info, "notes": notes}}
            )
        except (ValueError, FileNotFoundError) as exc:
            broken[job.frame_id] = str(exc)
            tqdm.write(f"skipped frame {job.frame_id}: {exc}")
            continue
        n_obj += len(out)
        n_failed += out.n_failed
        if n_vis < args.vis:
            img = annotate(
                frame.color,
                frame.intrinsics,
                gt=[(o.R, o.t, o.size) for o in frame.objects],
                init=[(o.R, o.t, o.size) for o in job.result.pred],
                refined=[(o.R, o.t, o.size) for o in result.pred],
            )
            vis = out_dir / "vis" / (job.frame_id.replace("/", "_") + ".png")
            vis.parent.mkdir(parents=True, exist_ok=True)
            img.save(vis)
            n_vis += 1
    wall = time.perf_counter() - tic_all

    done = len(jobs) - len(broken)
    try:
        n_data = len(list_frames(data))
    except (ValueError, FileNotFoundError):
        n_data = 0
    print(
        f"refined {n_obj - n_failed} objects in {done} frames -> {out_dir} "
        f"({n_failed} objects not refined (observation failed / diverged): kept at init, refine_ok=False)"
    )
    run = RunSummary("frame", data, n_obj, done, t_refine, wall, broken, n_data - done - len(broken))
    print_run_summary(run, iters=iters, device=ref.device, precision=args.precision)
    return 1 if done == 0 else 0
