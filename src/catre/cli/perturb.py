"""``catre perturb``: initial poses from ground truth (training noise or an estimator profile)."""

from __future__ import annotations

import argparse

#: catre.data.inits.perturb's profile names, spelled out so that parsing arguments imports no torch
#: (tests/test_options.py checks that they agree)
PROFILE_NAMES: tuple[str, ...] = ("gt-noise", "nocs", "spd", "dualposenet")
BOP_PROFILES: tuple[str, ...] = ("posecnn",)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "perturb",
        help="turn ground truth into an init-pose file (gt + noise, or NOCS/SPD/DualPoseNet-like)",
        description="Perturb the ground truth of a NOCS-layout dataset into init poses: 'gt-noise' "
        "is the training noise (DESIGN.md §5) scaled by --multiplier; 'nocs', 'spd' and 'dualposenet' are "
        "error models calibrated to those estimators' published REAL275 numbers (missed objects, "
        "scores, eroded/dilated masks and mug-handle flag errors included). Deterministic per --seed.",
    )
    p.add_argument(
        "--data",
        required=True,
        help="NOCS-layout dataset (e.g. catre synth output), or a BOP split (--format bop)",
    )
    p.add_argument(
        "--profile",
        required=True,
        choices=(*PROFILE_NAMES, *BOP_PROFILES),
        help="error model (posecnn: instance-level, --format bop only)",
    )
    p.add_argument("--models", help="with --format bop: the models directory (models_info.json)")
    p.add_argument("--multiplier", type=float, default=1.0, help="scale every error std by this (default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument(
        "--out",
        required=True,
        help="output: a directory of results_*.pkl (--format results) or a .json file (--format json)",
    )
    p.add_argument(
        "--format",
        choices=("results", "json", "bop"),
        default="results",
        help="results_*.pkl per image (NOCS/SPD/DualPoseNet style, default), the reference init JSON, "
        "or a BOP19 results CSV of a BOP split (instance level: pose errors only)",
    )
    p.add_argument(
        "--masks",
        choices=("profile", "clean", "maskrcnn", "harsh"),
        default="profile",
        help="detection masks: the profile's dilation/erosion (default), or a detector-like mask model "
        "(catre.data.sim.masks: leakage onto the support plane, bleed, truncation)",
    )
    p.add_argument(
        "--leak", type=float, default=None, help="with --masks: fix the background leakage at this fraction"
    )
    p.add_argument("--split", metavar="FILE", help="list of frame ids to use (default: every frame)")
    p.add_argument("--overwrite", action="store_true", help="replace results_*.pkl files already in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from catre.data.inits.perturb import BOP_PROFILES, perturb_bop, perturb_dataset
    from catre.data.sim.masks import mask_profile

    if (args.format == "bop") != (args.profile in BOP_PROFILES):
        need = "bop" if args.profile in BOP_PROFILES else "results or json"
        raise ValueError(f"--profile {args.profile} needs --format {need}")
    if args.format == "bop":
        if not args.models:
            raise ValueError("--format bop needs --models MODELS_DIR (models_info.json)")
        if args.masks != "profile" or args.leak is not None or args.split:
            raise ValueError("--masks, --leak and --split are not used with --format bop")
        rep = perturb_bop(args.data, args.models, args.out, args.profile, seed=args.seed,
                          multiplier=args.multiplier, progress=not args.no_progress,
                          overwrite=args.overwrite)  # fmt: skip
        print(f"wrote {rep.detected} init poses of {rep.objects} objects in {rep.frames} images to {rep.out} "
              f"(profile {args.profile}, x{args.multiplier:g}, seed {args.seed})")  # fmt: skip
        return 0
    if args.models:
        raise ValueError("--models is only used with --format bop")

    noise = None
    if args.masks != "profile":
        noise = mask_profile(args.masks)
        if args.leak is not None:
            if not 0.0 <= args.leak <= 1.0:
                raise ValueError(f"--leak must be in [0, 1], got {args.leak}")
            noise = noise.with_leak(args.leak)
    elif args.leak is not None:
        raise ValueError("--leak needs --masks clean|maskrcnn|harsh")
    rep = perturb_dataset(
        args.data,
        args.profile,
        args.out,
        seed=args.seed,
        multiplier=args.multiplier,
        fmt=args.format,
        split_file=args.split,
        overwrite=args.overwrite,
        progress=not args.no_progress,
        mask_noise=noise,
    )
    print(
        f"wrote {rep.detected} init poses of {rep.objects} objects ({rep.objects - rep.detected} missed) "
        f"in {rep.frames} frames to {rep.out} (profile {args.profile}, x{args.multiplier:g}, "
        f"seed {args.seed}, masks {noise.name if noise else 'of the profile'})"
    )
    return 0
