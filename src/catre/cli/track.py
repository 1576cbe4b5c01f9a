"""``catre track``: track every object through NOCS-layout sequences and report tracking metrics.

``--data`` is a NOCS-layout root (each ``scene_k`` one sequence, frames ``XXXX`` in order, as
``catre synth --sequence`` writes them) or one scene directory. Objects are keyed by their
instance id within a scene. Following CAPTRA / CATRE, a track starts from its ground truth
perturbed with CAPTRA's jitter (:data:`catre.track.CAPTRA_JITTER`; ``--jitter none`` for the
exact ground truth), and is re-initialised the same way when frames are not consecutive or the
object was lost (see :class:`catre.Tracker`); re-initialisations are counted.

``--init FILE`` replaces the ground truth by user-supplied initial poses, in either format
``catre refine --init`` reads (a ``results_*.pkl`` directory / pickle or the reference init
JSON; :mod:`catre.track.inits`), used as given (no jitter, so ``--jitter`` is refused with it).
Each entry is matched to a labelled object by the instance id it names (``pred_inst_ids`` /
``inst_id``), else by class and nearest translation. A track starts at the first frame where
its object has an entry; an object without any entry is not tracked (listed at the end). After a
loss (or a skipped frame) the object is re-initialised from the file's entry for that frame when
there is one; otherwise it stays lost (no prediction is written for it) until a frame that has
one. Frames of the file that are not in ``--data`` and entries that match no object are reported.

Output (``--out``): one ``results_*.pkl`` per frame in the NOCS/SPD format (gt from the labels,
predictions = the tracked poses of the labelled objects, ``pred_scores`` 1, ``pred_bboxes`` the
gt boxes, ``pred_RTs_iter`` / ``pred_scales_iter`` with index 0 = the frame's init), plus
``track_inst_ids``, ``track_status`` and ``track_reinit`` per prediction and ``gt_inst_ids``
(the labelled instance id of each gt entry); and ``tracking_metrics.json`` (mIoU, rotation /
translation errors, 5°5cm, per category and overall). The metrics pair predictions with gt
objects through :func:`catre.eval.tracking.pair_tracking_results` on exactly what is written, so
``catre eval tracking OUT`` reproduces them.
"""

from __future__ import annotations

import argparse
import json
import re
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from .common import add_model_args

_META = re.compile(r"^(\d+)_meta\.txt$")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "track",
        help="track objects through sequences, write results and tracking metrics",
        description="Track every labelled object of NOCS-layout sequences with CATRE (previous "
        "estimate = next init; first frame and re-inits from the jittered ground truth, or from "
        "--init FILE).",
    )
    p.add_argument("--data", required=True, help="sequence root (scene_k/XXXX_*) or one scene directory")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--iters", type=int, default=None, help="iterations per frame (default: the model's)")
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--jitter",
        choices=("captra", "none"),
        default="captra",
        help="noise of the ground-truth inits (default captra); not with --init",
    )
    src.add_argument(
        "--init",
        metavar="FILE",
        help="initial poses instead of the ground truth: a results_*.pkl directory / pickle or an "
        "init JSON (as catre refine --init), used without jitter; objects without an entry are not "
        "tracked, a lost track restarts only at a frame the file has an entry for",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the init jitter")
    p.add_argument(
        "--max-step", type=float, default=0.1, help="per-frame motion (m) beyond which a pose diverged"
    )
    p.add_argument("--min-points", type=int, default=32, help="fewer observed points: the object is lost")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")
    p.add_argument("--vis", type=int, default=0, metavar="N", help="save the first N frames annotated")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_model_args(p)
    p.set_defaults(func=run)


def sequences(data: Path) -> tuple[Path, dict[str, list[str]]]:
    """``(root, {scene: [frame ids in order]})`` of a root or of a single scene directory."""
    from catre.data.nocs import list_frames

    if not data.is_dir():
        raise FileNotFoundError(f"--data directory not found: {data}")
    if any(_META.match(f.name) for f in data.iterdir()):  # one scene directory
        root = data.parent
        ids = sorted(f"{data.name}/{m.group(1)}" for f in data.iterdir() if (m := _META.match(f.name)))
    else:
        root, ids = data, list_frames(data)
    seqs: dict[str, list[str]] = {}
    for fid in ids:
        scene = fid.rpartition("/")[0]
        seqs.setdefault(scene, []).append(fid)
    for scene in seqs:
        seqs[scene].sort(key=lambda f: int(f.rpartition("/")[2]))
    if not seqs:
        raise FileNotFoundError(f"no frames (*_meta.txt) under {data}")
    return root, seqs


def _jitter_rng(seed: int, scene: str, inst: int, frame: int) -> np.random.Generator:
    # crc32, not hash(): the same seed must give the same jitter in every process
    return np.random.default_rng([seed, zlib.crc32(scene.encode()), inst, frame])


def _iter_arrays(ups: list[Any]) -> tuple[np.ndarray, np.ndarray]:
    from catre.geometry.transforms import srt_from_pose

    n = len(ups)
    k = max((len(u.history) for u in ups), default=0) + 1
    RTs, scales = np.zeros((k, n, 4, 4)), np.zeros((k, n, 3))
    for i, u in enumerate(ups):
        poses = [u.init, *u.history]
        poses += [poses[-1]] * (k - len(poses))  # lost objects: the init at every iteration
        for j, (R, t, s) in enumerate(poses):
            RTs[j, i], scales[j, i] = srt_from_pose(R, t, s)
    return RTs, scales


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    import catre
    from catre.data.nocs import read_frame
    from catre.data.results import ImageResult, result_to_dict, write_results_pkl
    from catre.data.types import ObjectAnnotation
    from catre.eval.perturb import results_name
    from catre.eval.tracking import pair_tracking_results, tracking_table
    from catre.track import CAPTRA_JITTER, Tracker, jitter_pose
    from catre.track.inits import frame_key, match_inits, read_track_inits
    from catre.viz.draw import annotate

    from .common import load_model

    if args.iters is not None and args.iters < 1:
        raise ValueError(f"--iters must be >= 1, got {args.iters}")
    root, seqs = sequences(Path(args.data))
    by_key = None
    init_not_in_data: list[str] = []
    if args.init:
        init_file = read_track_inits(args.init)
        by_key = {frame_key(fid): objs for fid, objs in init_file.items()}
        in_data = {frame_key(f) for fids in seqs.values() for f in fids}
        init_not_in_data = [fid for fid in init_file if frame_key(fid) not in in_data]
        if len(init_not_in_data) == len(init_file):
            raise ValueError(
                f"--init {args.init}: none of its {len(init_file)} frame(s) is in --data {args.data}"
            )
    ref = catre.Refiner(load_model(args), device=args.device, precision=args.precision, seed=args.seed)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)

    written: list[dict[str, Any]] = []  # what each results file holds, for the metrics
    broken: dict[str, str] = {}
    unmatched: list[str] = []  # init entries that matched no labelled object
    untracked: dict[str, list[int]] = {}  # per scene: objects never initialised (no init entry)
    n_frames = n_updates = n_reinit = n_lost = n_vis = n_waiting = 0
    t_track = 0.0
    bar = tqdm(total=sum(map(len, seqs.values())), desc="catre track", unit="frame", disable=args.no_progress)
    for scene, fids in seqs.items():
        tracker = Tracker(ref, args.iters, min_points=args.min_points, max_step=args.max_step)
        seen: set[int] = set()
        started: set[int] = set()
        for fid in fids:
            bar.update()
            frame_no = int(fid.rpartition("/")[2])
            try:
                frame = read_frame(root, fid)
            except (ValueError, FileNotFoundError) as exc:
                broken[fid] = str(exc)  # the next frame is then not consecutive: re-initialised
                tqdm.write(f"skipped frame {fid}: {exc}")
                continue
            masks = {o.inst_id: frame.mask == o.inst_id for o in frame.objects}
            cats = {o.inst_id: o.category for o in frame.objects}
            if by_key is not None:
                # the file's entries of this frame; the tracker uses them only for objects that
                # need an init, and reports the others of those as "no_init" (not tracked here)
                inits, notes = match_inits(frame.objects, by_key.get(frame_key(fid), []))
                unmatched += [f"{fid}: {n}" for n in notes]
            else:
                # new, lost or non-consecutive objects start again from their (jittered) ground truth
                inits = {
                    o.inst_id: (o.R, o.t, o.size)
                    if args.jitter == "none"
                    else jitter_pose(
                        o.R, o.t, o.size, CAPTRA_JITTER, _jitter_rng(args.seed, scene, o.inst_id, frame_no)
                    )
                    for o in frame.objects
                    if tracker.needs_init(o.inst_id, frame_no)
                }
            tic = time.perf_counter()
            ups = tracker.step(frame_no, frame.depth, frame.intrinsics, masks, cats, inits, frame.depth_scale)
            t_track += time.perf_counter() - tic
            n_frames += 1
            seen.update(masks)
            started.update(k for k, u in ups.items() if u.R is not None)
            n_waiting += sum(u.status == "no_init" for u in ups.values())
            have = [o for o in frame.objects if ups[o.inst_id].R is not None]
            u_have = [ups[o.inst_id] for o in have]
            n_updates += len(u_have)
            n_reinit += sum(u.reinit for u in u_have)
            n_lost += sum(u.status == "lost" for u in u_have)
            preds = [
                ObjectAnnotation(
                    inst_id=j, category=o.category, class_id=o.class_id, R=u.R, t=u.t, size=u.s,
                    handle_visible=o.handle_visible, bbox=o.bbox or (0, 0, 0, 0), score=1.0,
                )
                for j, (o, u) in enumerate(zip(have, u_have, strict=True))
            ]  # fmt: skip
            res = ImageResult(gt=list(frame.objects), pred=preds, image_path=fid, frame_id=fid)
            RTs, scales = _iter_arrays(u_have)
            ids = {
                "track_inst_ids": np.array([o.inst_id for o in have], dtype=np.int32),
                "gt_inst_ids": np.array([o.inst_id for o in frame.objects], dtype=np.int32),
                "track_status": [u.status for u in u_have],
            }
            extra = {
                "pred_RTs_iter": RTs,
                "pred_scales_iter": scales,
                **ids,
                "track_reinit": np.array([u.reinit for u in u_have], dtype=bool),
                "track_messages": [u.message or "" for u in u_have],
            }
            write_results_pkl(out_dir / results_name(fid), res, extra)
            written.append(result_to_dict(res, ids))  # the same arrays as the file, less the bulk
            if n_vis < args.vis:
                img = annotate(
                    frame.color, frame.intrinsics, gt=[(o.R, o.t, o.size) for o in have],
                    init=[u.init for u in u_have], refined=[(u.R, u.t, u.s) for u in u_have],
                )  # fmt: skip
                (out_dir / "vis").mkdir(exist_ok=True)
                img.save(out_dir / "vis" / (fid.replace("/", "_") + ".png"))
                n_vis += 1
        if seen - started:
            untracked[scene] = sorted(seen - started)
    bar.close()

    print(
        f"tracked {len(seqs)} sequence(s), {n_frames} frames, {n_updates} object updates "
        f"({n_reinit} (re-)initialisations, {n_lost} lost) -> {out_dir}"
    )
    if broken:
        print(f"skipped {len(broken)} broken frame(s):")
        for fid, msg in list(broken.items())[:20]:
            print(f"  {fid}: {msg}")
    if init_not_in_data:
        print(f"{len(init_not_in_data)} frame(s) of --init are not in --data (ignored):")
        for fid in init_not_in_data[:20]:
            print(f"  {fid}")
    if unmatched:
        print(f"init entries that matched no labelled object (ignored): {len(unmatched)}")
        for msg in unmatched[:20]:
            print(f"  {msg}")
    if untracked:
        n = sum(map(len, untracked.values()))
        print(f"{n} object(s) had no init entry in any frame and were not tracked:")
        for scene, keys in untracked.items():
            print(f"  {scene}: instance(s) {', '.join(map(str, keys))}")
    if n_waiting:
        print(f"{n_waiting} object-frame(s) needed an init the --init file does not give: not tracked there")
    if not n_updates:
        print("no object was tracked")
        return 1
    hz = n_frames / t_track if t_track > 0 else float("nan")
    ohz = n_updates / t_track if t_track > 0 else float("nan")
    print(f"speed: {hz:.1f} Hz ({ohz:.1f} object updates/s; {ref.device}, {args.precision})")
    # the same pairing as `catre eval tracking` on the written files: one implementation
    pairs = pair_tracking_results(written)
    rep = pairs.evaluate()
    print(tracking_table(rep), end="")
    summary = {
        **rep.summary(),
        "hz": hz,
        "object_updates_per_s": ohz,
        "frames": n_frames,
        "reinits": n_reinit,
        "lost": n_lost,
        "broken_frames": broken,
        "init": str(args.init) if args.init else f"ground truth, jitter {args.jitter}",
        "init_frames_not_in_data": init_not_in_data,
        "init_entries_unmatched": unmatched,
        "untracked_objects": untracked,
        "no_init_updates": n_waiting,
    }
    (out_dir / "tracking_metrics.json").write_text(json.dumps(summary, indent=2) + "\n")
    return 0
