"""``catre demo``: the main job of the README, end to end on a generated scene.

It renders one synthetic table-top scene in memory (:mod:`catre.data.synth`), perturbs the
ground truth like a first-stage estimator would (the SPD error profile of
:mod:`catre.eval.perturb`: poses, sizes and detection masks), refines every detected object of
the frame in one batch with the shipped model, prints a before/after table and writes
``demo.png``: the colour image with the ground truth (white), initial (red) and refined (green)
boxes and axes.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from .common import add_model_args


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
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    p.add_argument("--clouds", metavar="PNG", help="also plot the focalized clouds of the first object")
    add_model_args(p)
    p.set_defaults(func=run)


def demo_model(args: argparse.Namespace) -> tuple[Any, str]:
    """The network chosen by the model options and a one-word description of its weights.

    Without an option it is the shipped model; while no weights are shipped, that is said in one
    line and the demo falls back to random weights so that the command still runs end to end.
    """
    from catre.model import build_model, load_pretrained

    from .common import load_model

    if args.ckpt or args.official or args.random_weights:
        kind = "checkpoint" if args.ckpt else "official" if args.official else "random"
        return load_model(args), kind
    try:
        return load_pretrained(), "shipped"
    except ValueError as exc:
        print(f"note: {exc}; using random weights (--random-weights) for this demo")
        return build_model(args.config).eval(), "random"


def run(args: argparse.Namespace) -> int:
    import torch

    import catre
    from catre.data.synth import SynthConfig, make_scene, render_frame
    from catre.data.types import ObjectAnnotation
    from catre.eval.nocs import iou_3d_nocs
    from catre.eval.perturb import perturb_objects
    from catre.eval.pose import rotation_error_deg, translation_error_cm
    from catre.geometry.symmetry import CATEGORIES, category_name, is_symmetric
    from catre.geometry.transforms import compose_rt
    from catre.viz.draw import annotate

    cats = tuple(args.category) if args.category else CATEGORIES
    bad = [c for c in cats if c not in CATEGORIES]
    if bad:
        raise ValueError(f"--category {bad[0]!r} is not one of {CATEGORIES}")
    if args.scene < 1:
        raise ValueError(f"--scene must be >= 1, got {args.scene}")
    if Path(args.out).suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise ValueError(f"--out must name a .png or .jpg image, got {args.out!r}")
    tic = time.perf_counter()
    # A view of the whole table, as in REAL275's test scenes: from 0.7-1.1 m the objects stay in
    # the picture (the training scenes also come as close as 0.4 m, cutting objects at the border).
    cfg = SynthConfig(categories=cats, min_objects=3, max_objects=5, distance_range=(0.7, 1.1))
    scene = make_scene(args.seed, args.scene, cfg)
    frame = render_frame(scene, 0, args.seed, cfg)
    lab = frame.label
    if not len(lab["instance_ids"]):
        raise ValueError(f"scene {args.scene} (seed {args.seed}) has no visible object; try another --scene")
    gt = [
        ObjectAnnotation(
            inst_id=int(i),
            category=category_name(int(c)),
            class_id=int(c),
            R=R,
            t=t,
            size=np.asarray(sz, np.float64) * float(sc),
            handle_visible=bool(hv),
        )
        for i, c, R, t, sz, sc, hv in zip(
            lab["instance_ids"],
            lab["class_ids"],
            lab["rotations"],
            lab["translations"],
            lab["size"],
            lab["scales"],
            lab["handle_visibility"],
            strict=True,
        )
    ]
    # The detector-like SPD error profile: perturbed poses, sizes and masks; it may miss objects.
    masks = {o.inst_id: frame.mask == o.inst_id for o in gt}
    preds = perturb_objects(gt, "spd", args.seed, f"scene_{args.scene}/0000", masks=masks)
    if not preds:
        raise ValueError(f"the SPD profile missed every object of scene {args.scene}; try another --seed")
    by_id = {o.inst_id: o for o in gt}
    gts = [by_id[p.extra["gt_inst_id"]] for p in preds]
    names = [o.category for o in gts]
    R, t, s = (np.stack([getattr(o, k) for o in gts]) for k in ("R", "t", "size"))
    R0, t0, s0 = (np.stack([getattr(p, k) for p in preds]) for k in ("R", "t", "size"))
    det_masks = np.stack([p.mask for p in preds])
    hv = np.array([o.handle_visible for o in gts])
    t_scene = time.perf_counter() - tic

    model, kind = demo_model(args)
    ref = catre.Refiner(model, precision=args.precision, seed=args.seed)
    K = cfg.intrinsics
    refine = ref.refine_frame
    # warm-up on one object, one iteration: the first forward pass pays one-off set-up costs
    refine(frame.depth_mm, K, det_masks[:1], names[:1], R0[:1], t0[:1], s0[:1], 1)
    tic = time.perf_counter()
    out = refine(frame.depth_mm, K, det_masks, names, R0, t0, s0, args.iters)
    dt = time.perf_counter() - tic

    print(
        f"catre {catre.__version__} demo: scene {args.scene} (seed {args.seed}), "
        f"{len(preds)} of {len(gt)} objects detected, "
        f"weights: {kind}, N_o={ref.config.n_obs}, "
        f"{ref.model.num_parameters():,} parameters, {len(out.history)} iterations, {args.precision}, "
        f"{torch.get_num_threads()} threads"
    )
    print("initial poses: ground truth perturbed with the SPD error profile (catre.eval.perturb)")
    sym = np.array([is_symmetric(c, h) for c, h in zip(names, hv, strict=True)])

    def errors(Rp: np.ndarray, tp: np.ndarray, sp: np.ndarray) -> tuple[np.ndarray, ...]:
        rot = rotation_error_deg(Rp, R, sym)
        tra = translation_error_cm(tp, t)
        iou = np.array(
            [
                iou_3d_nocs(compose_rt(Rp[i], tp[i]), compose_rt(R[i], t[i]), sp[i], s[i], bool(sym[i]))
                for i in range(len(preds))
            ]
        )
        return rot, tra, 100.0 * iou

    e0 = errors(R0, t0, s0)
    e1 = errors(out.R.astype(np.float64), out.t.astype(np.float64), out.s.astype(np.float64))
    per_obj = 1e3 * dt / len(preds)
    cols = ("rot err (deg)", "trans err (cm)", "3D IoU (%)")
    head = f"{'#':>2} {'category':<8} " + " ".join(f"{c:>16}" for c in cols) + f" {'ms/obj':>7}"
    print(head)
    print("-" * len(head))
    for i in range(len(preds)):
        cells = [f"{e0[k][i]:6.1f} -> {e1[k][i]:6.1f}" for k in range(3)]
        flag = "" if out.ok[i] else f"  not refined: {out.errors[i]}"
        print(f"{i:>2} {names[i]:<8} {cells[0]:>16} {cells[1]:>16} {cells[2]:>16} {per_obj:7.1f}{flag}")
    means = [f"{np.mean(e0[k]):6.1f} -> {np.mean(e1[k]):6.1f}" for k in range(3)]
    print("-" * len(head))
    print(f"{'':>2} {'mean':<8} {means[0]:>16} {means[1]:>16} {means[2]:>16} {per_obj:7.1f}")
    if kind == "random":
        print("(random weights: the 'refined' poses are not meaningful; pass --official PTH or --ckpt PT)")

    gt_poses = list(zip(R, t, s, strict=True))
    init_poses = list(zip(R0, t0, s0, strict=True))
    ref_poses = list(zip(out.R, out.t, out.s, strict=True))
    img = annotate(frame.color, K, gt_poses, init_poses, ref_poses, labels=names)
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)
    print(f"wrote {path} (scene rendered in {t_scene:.1f} s, refined in {1e3 * dt:.0f} ms)")
    if args.clouds:
        from catre.data.priors import resolve_prior
        from catre.viz.clouds import plot_alignment

        i = int(np.flatnonzero(out.ok)[0]) if out.ok.any() else None
        if i is None:
            print("no refined object to plot")
        else:
            prior = resolve_prior(names[i], ref.config.n_prior, seed=args.seed)[0]
            poses = [(R0[i], t0[i], s0[i]), *((h[0][i], h[1][i], h[2][i]) for h in out.history)]
            print(f"wrote {plot_alignment(out.points[i], prior, poses, args.clouds)}")
    return 0
