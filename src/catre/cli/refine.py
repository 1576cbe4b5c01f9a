"""``catre refine``: refine the init poses of a whole data set (:mod:`catre.pipeline`).

``--format nocs`` (the default): :func:`catre.pipeline.refine_dataset` writes one
``results_*.pkl`` per frame; ``--format bop``: :func:`catre.pipeline.refine_bop` writes a BOP19
``results.csv``. ``--method icp|none`` runs a baseline on exactly CATRE's inputs (the same masks,
the same sampled points, the same seeds); it is the one way to run them (``catre baseline`` is
gone). The model options choose CATRE's network: ``icp`` takes only N_o from it (``--n-points``
instead) and, with ``--format bop``, the instance level; ``none`` uses no model and needs
``--data`` only for a JSON init's ground truth.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import (
    add_icp_args,
    add_model_args,
    add_observation_args,
    add_priors_arg,
    add_refine_args,
    catre_flags_given,
    icp_options,
    load_model,
    load_priors_arg,
    print_refine_report,
    refine_options,
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "refine",
        help="refine init poses of a data set, write results_*.pkl",
        description="Refine the init poses (results_*.pkl directory or the reference init JSON) "
        "of every frame of a NOCS-layout data set and write NOCS/SPD results files; with --format bop, "
        "the estimates of a BOP19 results CSV on a BOP split, written as a BOP19 CSV.",
        epilog="The model and refinement options apply to --method catre. --method icp takes only the "
        "model's N_o (the shipped model's, or --n-points) and, with --format bop, its instance level; "
        "--method none uses no model.",
    )
    p.add_argument(
        "--data",
        default=None,
        help="data set root (NOCS: scene_k/XXXX_*; BOP: e.g. lmo/test); not needed by --method none "
        "with a results_*.pkl init (a JSON init takes its ground truth from it)",
    )
    p.add_argument("--format", choices=("nocs", "bop"), default="nocs", help="data set layout")
    p.add_argument(
        "--init", required=True, help="results_*.pkl directory / pickle, or an init JSON (BOP: a BOP19 CSV)"
    )
    p.add_argument("--out", required=True, help="output directory (results_*.pkl; BOP: results.csv)")
    p.add_argument(
        "--method",
        choices=("catre", "icp", "none"),
        default="catre",
        help="catre (default), the ICP baseline, or none (the inits unchanged); all on the same inputs",
    )
    p.add_argument("--iters", type=int, default=None, help="iterations (default: the model's, 4)")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")
    p.add_argument("--vis", type=int, default=0, metavar="N", help="save N annotated frames in OUT/vis")
    p.add_argument("--seed", type=int, default=0, help="seed of the point sampling (default 0)")
    p.add_argument(
        "--n-points",
        type=int,
        default=None,
        metavar="N",
        help="--method icp: observed points per object (default: the model's N_o, 256 for the shipped "
        "one); CATRE observes its model's own",
    )
    p.add_argument("--overwrite", action="store_true", help="replace the results already in --out")
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the results already in --out, refine the frames without one",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    b = p.add_argument_group("BOP (--format bop)")
    b.add_argument("--models", metavar="DIR", help="models directory (models_info.json, obj_XXXXXX.ply)")
    b.add_argument(
        "--prior",
        choices=("instance", "box", "category"),
        default=None,
        help="instance: the object's own model (default; the shipped catre_instance unless a model is "
        "named); box: the corners of its box (catre_instance_box); category: a bundled category prior",
    )
    b.add_argument(
        "--masks",
        default=None,
        metavar="DIR",
        help="mask folder of each scene (default mask_visib; mask_det: catre synth's detector-like masks)",
    )
    b.add_argument(
        "--category",
        nargs="+",
        action="extend",
        metavar="OBJ_ID=NAME",
        help="category of an obj_id (bottle, bowl, camera, can, laptop, mug); needed by --prior category",
    )
    add_observation_args(p)
    add_refine_args(p, default="the weights' recommended one: refine for catre_synth_256, fast (instance)")
    add_priors_arg(p)
    add_icp_args(p)
    add_model_args(p)
    p.set_defaults(func=run)


_MODEL_FLAGS = {"ckpt": "--ckpt", "official": "--official", "random_weights": "--random-weights",
                "pretrained": "--pretrained"}  # fmt: skip


def _check_args(args: argparse.Namespace) -> None:
    """Refuse what cannot run before any model is loaded, naming the flags."""
    if args.iters is not None and args.iters < 1:
        raise ValueError(f"--iters must be >= 1, got {args.iters}")
    if args.vis < 0:
        raise ValueError(f"--vis must be >= 0, got {args.vis}")
    if args.format == "nocs":
        given = ("models", "prior", "category", "masks")
        bop_only = [f"--{k}" for k in given if getattr(args, k, None) is not None]
        if bop_only:
            raise ValueError(f"{', '.join(bop_only)}: only used with --format bop")
    if args.data is None and (args.format == "bop" or args.method != "none"):
        what = "--format bop" if args.format == "bop" else f"--method {args.method}"
        raise ValueError(f"--data is required with {what} (the frames' depth and masks)")
    if args.method != "catre":
        given = catre_flags_given(args)
        if given:
            raise ValueError(f"{', '.join(given)}: CATRE options; --method {args.method} does not take them")
    if args.n_points is not None:
        if args.method != "icp":  # CATRE observes its model's own N_o; none observes nothing
            raise ValueError(f"--n-points: only for --method icp, not --method {args.method}")
        if args.n_points < 1:
            raise ValueError(f"--n-points must be >= 1, got {args.n_points}")
    named = [flag for k, flag in _MODEL_FLAGS.items() if getattr(args, k, None)]
    if args.method == "none" and named:
        raise ValueError(f"{', '.join(named)}: a model option; --method none uses no model")
    if args.method == "icp" and args.icp_max_iter < 1:
        raise ValueError(f"--icp-max-iter must be >= 1, got {args.icp_max_iter}")


def run(args: argparse.Namespace) -> int:
    from catre.pipeline import make_refiner, refine_bop, refine_dataset

    _check_args(args)
    named = any(getattr(args, k, None) for k in _MODEL_FLAGS)
    if args.format == "bop" and not named and args.method != "none" and args.prior != "category":
        # the instance-level model (for ICP it only sets N_o and the instance level)
        if args.prior == "box" and args.method == "catre":
            raise ValueError(
                "--prior box: no box-prior model is shipped (the weights budget holds two); train "
                "one with `catre train synth_cpu_instance_box` and pass it with --ckpt"
            )
        args.pretrained = "catre_instance"
    # icp: the model fixes N_o (unless --n-points) and, for BOP, the level; none: no model at all
    needs_model = args.method == "catre" or (
        args.method == "icp" and (args.n_points is None or named or args.format == "bop")
    )
    model, entry = load_model(args) if needs_model else (None, None)
    if args.priors is not None and args.format == "bop" and args.prior != "category":
        raise ValueError("--priors: category priors; with --format bop only for --prior category")
    priors = load_priors_arg(args)
    if args.method == "catre":
        from catre.pipeline.refine import default_preset

        options = refine_options(args, default_preset(model, entry))
        refiner = make_refiner("catre", model, options, entry=entry, device=args.device, priors=priors)
    else:
        refiner = make_refiner(args.method, model, seed=args.seed, recrop=args.recrop,
                               remove_plane=args.remove_plane, priors=priors, n_obs=args.n_points,
                               **icp_options(args))  # fmt: skip
    common = {
        "iters": args.iters,
        "vis": args.vis,
        "progress": not args.no_progress,
        "overwrite": args.overwrite,
    }
    if args.resume:
        if args.format == "bop":
            raise ValueError("--resume: only for --format nocs (a BOP run writes one results.csv)")
        common["resume"] = True
    if args.format == "bop":
        if not args.models:
            raise ValueError("--format bop needs --models MODELS_DIR (models_info.json, obj_XXXXXX.ply)")
        rep = refine_bop(args.data, args.models, args.init, args.out, refiner, prior=args.prior or "instance",
                         categories=args.category, masks=args.masks or "mask_visib", **common)  # fmt: skip
    else:
        data = Path(args.data) if args.data is not None else None
        rep = refine_dataset(data, args.init, args.out, refiner, **common)
    print_refine_report(rep)
    return 1 if rep.done == 0 else 0
