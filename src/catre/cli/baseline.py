"""``catre baseline``: reference rows written as results files (``icp``, ``none``).

The same run as ``catre refine --method icp|none`` (:func:`catre.pipeline.refine_dataset`): the
baselines get CATRE's masks, sampled points (N_o of the chosen model, default the shipped one) and
per-object seeds.
"""

from __future__ import annotations

import argparse

from .common import add_model_args


def add_parser(sub: argparse._SubParsersAction) -> None:
    from catre.baselines.icp import ICP_DIRECTIONS, ICP_METHODS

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
        "Needs Open3D: pip install 'open3d>=0.18' (and apt-get install -y libusb-1.0-0).",
    )
    icp.add_argument("--data", required=True, help="NOCS-layout dataset (depth, masks)")
    icp.add_argument("--init", required=True, help="init poses: results_*.pkl directory or init JSON")
    icp.add_argument("--out", required=True, help="output directory of results_*.pkl")
    icp.add_argument(
        "--method",
        choices=ICP_METHODS,
        default="point",
        help="point-to-point (rigid, default), point-to-plane (rigid), or point-to-point with a "
        "uniform scale",
    )
    icp.add_argument("--max-iter", type=int, default=50, help="ICP iterations (default 50)")
    icp.add_argument(
        "--direction",
        choices=ICP_DIRECTIONS,
        default="scene-to-prior",
        help="ICP source -> target: observed points to the placed prior (default; right for partial "
        "views) or the prior to the observed points",
    )
    icp.add_argument(
        "--max-distance",
        type=float,
        default=0.25,
        help="correspondence cut-off as a fraction of the init box diagonal (default 0.25)",
    )
    icp.add_argument("--seed", type=int, default=0, help="observed-point sampling seed (default 0)")
    icp.add_argument(
        "--n-points", type=int, default=None, help="observed points per object (default: the model's N_o)"
    )
    icp.add_argument("--overwrite", action="store_true", help="replace the results already in --out")
    icp.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_model_args(icp)
    icp.set_defaults(func=run)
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
    none.set_defaults(
        func=run,
        method="none",
        seed=0,
        max_iter=50,
        direction="scene-to-prior",
        max_distance=0.25,
        n_points=None,
    )
    p.set_defaults(func=lambda args: _no_baseline(p))


def _no_baseline(p: argparse.ArgumentParser) -> int:
    p.print_help()
    return 2


def run(args: argparse.Namespace) -> int:
    from catre.pipeline import make_refiner, refine_dataset

    from .common import load_model, print_refine_report

    if args.max_iter < 1:
        raise ValueError(f"--max-iter must be >= 1, got {args.max_iter}")
    method = "none" if args.method == "none" else "icp"
    model = load_model(args) if args.n_points is None else None
    refiner = make_refiner(method, model, seed=args.seed, n_obs=args.n_points, icp_method=args.method,
                           icp_direction=args.direction, icp_max_distance=args.max_distance,
                           icp_max_iter=args.max_iter)  # fmt: skip
    rep = refine_dataset(
        args.data, args.init, args.out, refiner, progress=not args.no_progress, overwrite=args.overwrite
    )
    print_refine_report(rep)
    return 1 if rep.done == 0 else 0
