"""``catre track``: track every object through NOCS-layout sequences (:func:`catre.pipeline.track_sequences`)
and print the tracking metrics (mIoU, rotation / translation errors, 5°5cm)."""

from __future__ import annotations

import argparse

import catre

from .common import (
    add_model_args,
    add_observation_args,
    add_priors_arg,
    add_refine_args,
    load_model,
    load_priors_arg,
    refine_options,
)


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
    p.add_argument(
        "--iters", type=int, default=None, help="iterations per frame (default: the preset's; track: 1)"
    )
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
    p.add_argument(
        "--motion",
        choices=("camera", "none"),
        default="camera",
        help="camera (default): move each tracked pose by the camera's motion between frames (the "
        "depth images registered) before refining it, except objects whose depth did not follow it; "
        "none: refine the previous estimate as it is (the paper's protocol)",
    )
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")
    p.add_argument("--vis", type=int, default=0, metavar="N", help="save the first N frames annotated")
    p.add_argument("--overwrite", action="store_true", help="replace the results already in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_model_args(p)
    add_observation_args(p)
    add_refine_args(p, default="track", gate_init=True)
    add_priors_arg(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from catre.eval.tracking import tracking_table
    from catre.pipeline import track_sequences

    if args.iters is not None and args.iters < 1:
        raise ValueError(f"--iters must be >= 1, got {args.iters}")
    model, entry = load_model(args)
    options = refine_options(args, "track")
    ref = catre.Refiner(model, options, device=args.device, priors=load_priors_arg(args), entry=entry)
    rep = track_sequences(args.data, args.out, ref, init=args.init, jitter=args.jitter, iters=args.iters,
                          seed=args.seed, max_step=args.max_step, min_points=args.min_points, vis=args.vis,
                          progress=not args.no_progress, overwrite=args.overwrite,
                          motion=args.motion)  # fmt: skip
    print(
        f"tracked {rep.sequences} sequence(s), {rep.frames} frames, {rep.updates} object updates "
        f"({rep.reinits} (re-)initialisations, {rep.lost} lost) -> {rep.out}"
    )
    if args.motion == "camera":
        print(f"{rep.predicted} of the tracked updates started from the pose moved by the camera's motion")
    for title, items in (
        (f"skipped {len(rep.broken)} broken frame(s):", [f"{k}: {v}" for k, v in rep.broken.items()]),
        (
            f"{len(rep.init_not_in_data)} frame(s) of --init are not in --data (ignored):",
            rep.init_not_in_data,
        ),
        (f"init entries that matched no labelled object (ignored): {len(rep.unmatched)}", rep.unmatched),
        (f"init entries that are no pose (ignored, not tracked from): {len(rep.bad_inits)}", rep.bad_inits),
    ):
        if items:
            print(title)
            for msg in items[:20]:
                print(f"  {msg}")
    if rep.untracked:
        n = sum(map(len, rep.untracked.values()))
        print(f"{n} object(s) had no init entry in any frame and were not tracked:")
        for scene, keys in rep.untracked.items():
            print(f"  {scene}: instance(s) {', '.join(map(str, keys))}")
    if rep.no_init_updates:
        print(
            f"{rep.no_init_updates} object-frame(s) needed an init the --init file does not give: "
            "not tracked there"
        )
    if rep.vis:
        print(f"wrote {len(rep.vis)} annotated frame(s) to {rep.vis[0].parent}")
    if rep.metrics is None:
        print("no object was tracked")
        return 1
    print(
        f"speed: {rep.hz:.1f} Hz ({rep.updates_per_s:.1f} object updates/s; {ref.device}, "
        f"{ref.options.precision})"  # as resolved ("auto" -> fp32 or bf16)
    )
    print(tracking_table(rep.metrics), end="")
    print(f"wrote {rep.out / 'tracking_metrics.json'}")
    return 0
