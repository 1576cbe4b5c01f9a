"""``catre baseline``: reference rows written as results files (``icp``, ``none``).

The same run as ``catre refine --method icp|none`` (:func:`catre.pipeline.refine_dataset`): the
baselines get CATRE's masks, sampled points (N_o of the chosen model, default the shipped one) and
per-object seeds.
"""

from __future__ import annotations

import argparse

from .common import add_icp_args, add_model_args, icp_options, load_model, print_refine_report


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "baseline",
        help="baselines that write results_*.pkl like the refiner (ICP, no refinement)",
        description="Write the results of a baseline for every frame of an init-pose file (a "
        "directory of results_*.pkl or the reference init JSON), ready for 'catre eval nocs'.",
    )
    kinds = p.add_subparsers(dest="baseline", metavar="BASELINE")
    icp = kinds.add_parser(
        "icp",
        help="Open3D ICP of the category prior at the init to the observed points",
        description="Align the bundled category prior placed at each init pose to the object's "
        "observed points (mask + depth, ball-sampled around the init: CATRE's points) with Open3D ICP. "
        "Needs Open3D: pip install 'open3d-cpu>=0.18' (and apt-get install -y libusb-1.0-0).",
    )
    icp.add_argument("--data", required=True, help="NOCS-layout dataset (depth, masks)")
    icp.add_argument("--init", required=True, help="init poses: results_*.pkl directory or init JSON")
    icp.add_argument("--out", required=True, help="output directory of results_*.pkl")
    add_icp_args(icp, prefix="")
    icp.add_argument("--seed", type=int, default=0, help="observed-point sampling seed (default 0)")
    icp.add_argument(
        "--n-points", type=int, default=None, help="observed points per object (default: the model's N_o)"
    )
    icp.add_argument("--overwrite", action="store_true", help="replace the results already in --out")
    icp.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_model_args(icp)
    icp.set_defaults(func=run, baseline="icp")
    none = kinds.add_parser(
        "none",
        help="copy the init poses (the 'no refinement' row)",
        description="Write the init poses unchanged as results_*.pkl (a results-format init is "
        "written back array for array; a JSON init gets its ground truth from --data).",
    )
    none.add_argument("--init", required=True, help="init poses: results_*.pkl directory or init JSON")
    none.add_argument("--out", required=True, help="output directory of results_*.pkl")
    none.add_argument("--data", help="NOCS-layout dataset (needed for a JSON init: the ground truth)")
    none.add_argument("--overwrite", action="store_true", help="replace the results already in --out")
    none.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_model_args(none)
    none.set_defaults(func=run, baseline="none", seed=0, n_points=None)
    p.set_defaults(func=lambda args: _no_baseline(p))


def _no_baseline(p: argparse.ArgumentParser) -> int:
    p.print_help()
    return 2


def run(args: argparse.Namespace) -> int:
    from catre.pipeline import make_refiner, refine_dataset

    opts = icp_options(args) if args.baseline == "icp" else {}
    if opts and opts["icp_max_iter"] < 1:  # type: ignore[operator]
        raise ValueError(f"--max-iter must be >= 1, got {opts['icp_max_iter']}")
    model = load_model(args)[0] if args.baseline == "icp" and args.n_points is None else None
    refiner = make_refiner(args.baseline, model, seed=args.seed, n_obs=args.n_points, **opts)  # type: ignore[arg-type]
    rep = refine_dataset(
        args.data, args.init, args.out, refiner, progress=not args.no_progress, overwrite=args.overwrite
    )
    print_refine_report(rep)
    return 1 if rep.done == 0 else 0
