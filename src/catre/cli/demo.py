"""``catre demo``: the main job of the README, end to end on a generated scene.

:func:`catre.pipeline.run_demo` renders a scene, perturbs it like SPD and refines it with the
shipped model; this prints the before/after table and writes ``demo.png``: the colour image with
the ground truth (white), initial (red) and refined (green) boxes and axes.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

import catre

from .common import add_model_args, add_observation_args, add_refine_args, load_model, refine_options


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="refine a generated scene and write demo.png (no arguments needed)",
        description="Render a synthetic scene, perturb its ground truth with the SPD error profile, "
        "refine every object with the shipped model and show the result.",
    )
    p.add_argument("--scene", type=int, default=1, help="scene index of the generated data set (default 1)")
    p.add_argument("--category", action="append", help="restrict the scene to this category (repeatable)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scene and of the perturbation")
    p.add_argument("--out", default="demo.png", help="output image (default demo.png)")
    p.add_argument("--iters", type=int, default=None, help="refinement iterations (default: the model's)")
    p.add_argument("--clouds", metavar="PNG", help="also plot the focalized clouds of the first object")
    add_model_args(p)
    add_observation_args(p)
    add_refine_args(p, default="fast")
    p.set_defaults(func=run)


def demo_model(args: argparse.Namespace) -> tuple[Any, Any, str]:
    """The network chosen by the model options, its registry entry and a one-word description of
    its weights.

    Without an option it is the shipped model; while no weights are shipped, that is said in one
    line and the demo falls back to random weights so that the command still runs end to end.
    """
    from catre.model import build_model, load_pretrained
    from catre.model.pretrained import get_entry

    if args.ckpt or args.official or args.random_weights or args.pretrained:
        kinds = (("checkpoint", args.ckpt), ("official", args.official), ("random", args.random_weights))
        kind = next((k for k, v in kinds if v), args.pretrained)
        return (*load_model(args), kind)
    try:
        entry = get_entry()
        return load_pretrained(entry.name), entry, "shipped"
    except ValueError as exc:
        print(f"note: {exc}; using random weights (--random-weights) for this demo")
        return build_model(args.config).eval(), None, "random"


def run(args: argparse.Namespace) -> int:
    import torch

    from catre.pipeline import run_demo
    from catre.viz.draw import save_annotated

    if Path(args.out).suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise ValueError(f"--out must name a .png or .jpg image, got {args.out!r}")
    model, entry, kind = demo_model(args)
    ref = catre.Refiner(model, refine_options(args, "fast"), entry=entry)
    rep = run_demo(ref, scene=args.scene, seed=args.seed, categories=args.category, iters=args.iters)
    out = rep.result
    names = rep.names
    print(
        f"catre {catre.__version__} demo: scene {args.scene} (seed {args.seed}), "
        f"{len(names)} of {rep.n_gt} objects detected, "
        f"weights: {kind}, N_o={ref.config.n_obs}, "
        f"{ref.model.num_parameters():,} parameters, {len(out.history)} iterations, {ref.precision}, "
        f"{torch.get_num_threads()} threads"
    )
    print("initial poses: ground truth perturbed with the SPD error profile (catre.data.inits.perturb)")
    errs = (rep.rot_err, rep.trans_err, rep.iou)
    cols = ("rot err (deg)", "trans err (cm)", "3D IoU (%)")
    head = f"{'#':>2} {'category':<8} " + " ".join(f"{c:>16}" for c in cols) + f" {'fit (%)':>7}"
    print(head)
    print("-" * len(head))
    fit = 100.0 * np.nan_to_num(out.fit, nan=0.0)
    for i in range(len(names)):
        cells = [f"{e[0, i]:6.1f} -> {e[1, i]:6.1f}" for e in errs]
        flag = "" if out.ok[i] else f"  not refined: {out.errors[i]}"
        print(f"{i:>2} {names[i]:<8} {cells[0]:>16} {cells[1]:>16} {cells[2]:>16} {fit[i]:7.1f}{flag}")
    means = [f"{np.mean(e[0]):6.1f} -> {np.mean(e[1]):6.1f}" for e in errs]
    print("-" * len(head))
    print(f"{'':>2} {'mean':<8} {means[0]:>16} {means[1]:>16} {means[2]:>16} {np.mean(fit):7.1f}")
    print("fit: share of the observed points near the refined, posed prior (0 where not refined)")
    if kind == "random":
        print("(random weights: the 'refined' poses are not meaningful; pass --official PTH or --ckpt PT)")
    gt_poses = list(zip(*rep.gt, strict=True))
    init_poses = list(zip(*rep.init, strict=True))
    ref_poses = list(zip(out.R, out.t, out.s, strict=True))
    path = save_annotated(args.out, rep.color, rep.K, gt_poses, init_poses, ref_poses, labels=names)
    print(
        f"wrote {path} (scene rendered in {rep.scene_seconds:.1f} s, refined in {1e3 * rep.seconds:.0f} ms: "
        f"{rep.ms_per_object:.1f} ms per object, one batch)"
    )
    if args.clouds:
        from catre.data.priors import resolve_prior
        from catre.viz.clouds import plot_alignment

        i = int(np.flatnonzero(out.ok)[0]) if out.ok.any() else None
        if i is None:
            print("no refined object to plot")
        else:
            prior = resolve_prior(names[i], ref.config.n_prior, seed=args.seed)[0]
            I0 = rep.init
            poses = [(I0[0][i], I0[1][i], I0[2][i]), *((h[0][i], h[1][i], h[2][i]) for h in out.history)]
            print(f"wrote {plot_alignment(out.points[i], prior, poses, args.clouds)}")
    return 0
