"""``catre synth --out DIR``: synthetic table-top scenes in the NOCS / REAL275 layout."""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synth",
        help="generate synthetic NOCS-format scenes (depth, masks, NOCS maps, labels)",
        description="Render table-top scenes of procedural (or user) models of the six NOCS "
        "categories with a depth-sensor noise model, written as REAL275-style frames with SPD "
        "label pickles. The same --seed gives identical files for any --workers.",
    )
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument(
        "--format",
        choices=("nocs", "bop"),
        default="nocs",
        help="nocs: REAL275 layout (default); bop: BOP layout (test/ split, models/ with "
        "models_info.json, exact mask_visib and detector-like mask_det) for instance-level work",
    )
    p.add_argument(
        "--mask-profile",
        default="maskrcnn",
        help="with --format bop: the mask profile of mask_det (clean, maskrcnn, harsh; default maskrcnn)",
    )
    p.add_argument("--scenes", type=int, default=4, help="number of scenes (default 4)")
    p.add_argument("--frames", type=int, default=1, help="camera views per scene (default 1)")
    p.add_argument("--seed", type=int, default=0, help="data-set seed (default 0)")
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument(
        "--camera", choices=("real275", "camera25"), default="real275", help="intrinsics (640x480)"
    )
    p.add_argument("--min-objects", type=int, default=2, help="objects per scene, at least (default 2)")
    p.add_argument("--max-objects", type=int, default=6, help="objects per scene, at most (default 6)")
    p.add_argument(
        "--models",
        nargs="+",
        default=[],
        metavar="PATH",
        help="extra models: meshes (OBJ/PLY/..., need --model-category) or NOCS point-cloud "
        "pickles such as real_train_spd.pkl (category from each name)",
    )
    p.add_argument("--model-category", help="category of the --models meshes")
    p.add_argument("--abs-scale", help="name -> absolute size (m) pickle for point-cloud --models")
    p.add_argument(
        "--model-prob",
        type=float,
        default=0.5,
        help="probability that an object of a category with --models uses one of them (default 0.5)",
    )
    p.add_argument(
        "--sequence",
        action="store_true",
        help="the --frames of a scene form a sequence (smoothly orbiting camera) for tracking",
    )
    p.add_argument(
        "--moving-objects", action="store_true", help="with --sequence: objects also move on the table"
    )
    p.add_argument("--fps", type=float, default=30.0, help="frame rate of a --sequence (default 30)")
    p.add_argument("--no-noise", action="store_true", help="write noiseless depth")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _user_models(args: argparse.Namespace) -> tuple:
    from catre.data.sim.shapes import load_point_models, load_user_model, point_model_to_shape

    meshes = [p for p in args.models if Path(p).suffix.lower() not in (".pkl", ".pickle")]
    if args.model_category and not meshes:
        raise ValueError("--model-category: the category of --models meshes; no mesh was given with --models")
    models = []
    for path in args.models:
        if Path(path).suffix.lower() in (".pkl", ".pickle"):
            models += [point_model_to_shape(m) for m in load_point_models(path, args.abs_scale)]
        else:
            if not args.model_category:
                raise ValueError(f"--models {path}: a mesh needs --model-category")
            models.append(load_user_model(path, args.model_category))
    return tuple(models)


def run(args: argparse.Namespace) -> int:
    from catre.data.camera import NAMED_INTRINSICS
    from catre.data.sim.synth import SynthConfig, generate_dataset

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.frames < 1 or args.scenes < 1 or args.workers < 1:
        raise ValueError("--scenes, --frames and --workers must be >= 1")
    if args.moving_objects and not args.sequence:
        raise ValueError("--moving-objects needs --sequence")
    if args.format == "bop":
        from catre.data.sim.masks import mask_profile

        mask_profile(args.mask_profile)  # an unknown profile fails before any rendering
    workers = min(args.workers, os.cpu_count() or 1, args.scenes * args.frames)
    config = SynthConfig(
        intrinsics=NAMED_INTRINSICS[args.camera],
        frames_per_scene=args.frames,
        min_objects=args.min_objects,
        max_objects=args.max_objects,
        noise=not args.no_noise,
        user_models=_user_models(args),
        user_model_prob=args.model_prob,
        sequence=args.sequence,
        moving_objects=args.moving_objects,
        fps=args.fps,
        layout=args.format,
        mask_profile=args.mask_profile,
    )
    rep = generate_dataset(args.out, args.scenes, args.seed, config, workers, progress=not args.no_progress)
    print(
        f"wrote {rep.frames} frames ({rep.scenes} scenes, {rep.objects_labelled} labelled objects, "
        f"{rep.objects_skipped_small} left out as too small) to {rep.out_dir} in {rep.seconds:.1f} s "
        f"with {workers} worker(s): {rep.frames_per_minute:.1f} frames/minute"
    )
    return 0
