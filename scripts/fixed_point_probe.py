#!/usr/bin/env python
"""Does the refiner stop at the truth? Start every object AT its ground-truth pose and measure how
far each iteration walks away (docs/experiments/fit_gate.md).

    python scripts/fixed_point_probe.py [--data data/synth/val] [--frames 40] [--ckpt PT]
        [--iters 4] [--fit-gate] [--turn-deg D --axis {x,y,z} [--turn-obs]]

A refiner that has converged should leave a correct pose where it is (up to its noise floor); one
that keeps moving accumulates the walk in tracking, where each estimate is the next init, and
loses accuracy with more iterations. Exact masks, the model's own N_o points, the dataset's
ground-truth sizes. ``--turn-deg D`` starts each object D degrees off about one axis of its own
frame instead (docs/experiments/up_axis_rotation.md); with ``--turn-obs`` the init stays at
the truth and the observed cloud is turned (rigidly, about the same axis through the object's
centre), the truth with it. Prints, per category, the mean
rotation error (degrees; symmetric classes about their axis) and translation error (cm) after each
iteration.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from catre.data.formats.nocs import list_frames, read_frame
from catre.eval.pose import rotation_error_deg, translation_error_cm
from catre.geometry.rotations import axis_angle_to_matrix
from catre.geometry.symmetry import is_symmetric
from catre.model.pretrained import load_weights
from catre.refiner import Refiner


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="data/synth/val", help="a NOCS-layout set with labels")
    ap.add_argument("--frames", type=int, default=40, help="first N frames of the set")
    ap.add_argument("--ckpt", help="a catre checkpoint (default: the shipped weights)")
    ap.add_argument("--iters", type=int, default=4)
    ap.add_argument("--fit-gate", action="store_true", help="with the fit gate (catre.Refiner.fit_gate)")
    ap.add_argument(
        "--turn-deg",
        type=float,
        default=0.0,
        help="start this far from the truth, turned about one axis of the object's own frame "
        "(sign alternating per object): how much of a small error is corrected",
    )
    ap.add_argument(
        "--axis", choices=("x", "y", "z"), default="y", help="the axis of --turn-deg (y: up, the yaw)"
    )
    ap.add_argument(
        "--turn-obs",
        action="store_true",
        help="turn the observed cloud (and the truth with it) instead of the init",
    )
    ap.add_argument("--json", help="also write the table here")
    args = ap.parse_args()
    model = load_weights(ckpt=args.ckpt)[0]
    ref = Refiner(model, fit_gate=args.fit_gate)
    rot: dict[str, list[list[float]]] = defaultdict(lambda: [[] for _ in range(args.iters)])
    trans: dict[str, list[list[float]]] = defaultdict(lambda: [[] for _ in range(args.iters)])
    frames = list_frames(args.data)[: args.frames]
    if not frames:
        raise SystemExit(f"{args.data}: no frames")
    for fid in frames:
        f = read_frame(args.data, fid)
        if not f.objects or f.mask is None:
            continue
        masks = np.stack([f.mask == o.inst_id for o in f.objects])
        signs = (-1.0) ** np.arange(len(f.objects))  # alternating per object
        turns = axis_angle_to_matrix(args.axis, np.radians(args.turn_deg) * signs)
        R_gt = np.stack([o.R for o in f.objects])
        t = np.stack([o.t for o in f.objects])
        s = np.stack([o.size for o in f.objects])
        cats = [o.category for o in f.objects]
        if args.turn_obs:  # the clouds refine_frame samples at the truth, turned; the init stays
            res = ref.refine_frame(f.depth, f.intrinsics, masks, cats, R_gt, t, s, iters=1)
            R_cam = R_gt @ turns @ R_gt.transpose(0, 2, 1)  # about the object's axis, camera frame
            pts = np.einsum("bij,bnj->bni", R_cam, res.points - t[:, None]) + t[:, None]
            ok = res.ok
            out = ref.refine(pts[ok], [c for c, g in zip(cats, ok, strict=True) if g], R_gt[ok], t[ok], s[ok],
                             iters=args.iters)  # fmt: skip
            history, row = out.history, np.cumsum(ok) - 1  # object i is row[i] of the refined batch
            truth = R_cam @ R_gt
        else:
            res = ref.refine_frame(f.depth, f.intrinsics, masks, cats, R_gt @ turns, t, s, iters=args.iters)
            ok, history, truth, row = res.ok, res.history, R_gt, np.arange(len(cats))
        for i, o in enumerate(f.objects):
            if not ok[i]:
                continue
            sym = is_symmetric(o.category, o.handle_visible)
            for k, (Rk, tk, _) in enumerate(history):
                rot[o.category][k].append(rotation_error_deg(Rk[row[i]], truth[i], sym))
                trans[o.category][k].append(translation_error_cm(tk[row[i]], o.t))
    table = {
        c: {
            "n": len(rot[c][0]),
            "rot_deg": [float(np.mean(x)) for x in rot[c]],
            "trans_cm": [float(np.mean(x)) for x in trans[c]],
        }
        for c in sorted(rot)
    }
    its = " ".join(f"it{k + 1}" for k in range(args.iters))
    what = "observed cloud" if args.turn_obs else "init"
    start = f"{args.turn_deg:g} deg ({what}) about its {args.axis} axis from" if args.turn_deg else "at"
    print(f"started {start} the ground truth ({len(frames)} frames of {args.data}); mean error after {its}")
    print("| category | n | rotation (deg) | translation (cm) |\n|---|---|---|---|")
    for c, row in table.items():
        r = ", ".join(f"{v:.2f}" for v in row["rot_deg"])
        t_ = ", ".join(f"{v:.2f}" for v in row["trans_cm"])
        print(f"| {c} | {row['n']} | {r} | {t_} |")
    if args.json:
        start = {
            "turn_deg": args.turn_deg,
            "axis": args.axis,
            "turn_obs": args.turn_obs,
            "ckpt": args.ckpt or "shipped",
        }
        Path(args.json).write_text(json.dumps({**start, "categories": table}, indent=1))


if __name__ == "__main__":
    main()
