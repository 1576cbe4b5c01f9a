#!/usr/bin/env python
"""Do the iterations converge, or is a dip the luck of the sampled points? (docs/experiments/
rotation_hold.md.) Refines one set with several point-sampling seeds and reports every iteration's figures
as a mean and spread over the seeds.

    python scripts/iteration_seeds.py --data runs/real_shapes/test --init runs/real_shapes/init_leak_10
        [--seeds 0 1 2 3 4] [--draws K] [--rot-iters CAT=K ... | none] [--no-fit-gate] [--priors FILE]
        [--ckpt PT] [--out DIR]

The seed (``catre refine --seed``) picks every object's sampled points and nothing else: inputs,
masks and inits stay the same. A curve that is non-decreasing in expectation but dips with some
seeds is at its noise floor; a class whose figure falls in every seed is a bias of the network.
Prints, per iteration (0 = the init), 5°2cm / 2cm / IoU75 as mean ± standard deviation over the
seeds, how many seeds give a curve non-decreasing from iteration 1 on, and per class the mean
5° / 10°5cm / 2cm. ``--draws`` and ``--rot-iters`` default to ``catre refine``'s. Writes
OUT/iteration_seeds.json. ``--init`` is a ``catre perturb`` folder of the set
(``real_shape_eval.py`` writes one per mask set).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from catre.data.formats.results import read_raw_results
from catre.data.priors import load_mean_shapes
from catre.eval.plots import evaluate_iterations
from catre.geometry.symmetry import CATEGORIES
from catre.model.pretrained import load_weights
from catre.pipeline import make_refiner, refine_dataset
from catre.refiner import get_options

KEYS = {"5deg_2cm": "5°2cm", "2cm": "2cm", "iou_75": "IoU75"}
CLASS_KEYS = {"5deg": "5°", "10deg_5cm": "10°5cm", "2cm": "2cm"}


def _non_decreasing(curve: np.ndarray) -> bool:
    """From iteration 1 on (index 0 is the init), to the 0.1 point the reports round to."""
    return bool(np.all(np.diff(np.round(curve[1:], 1)) >= 0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="a NOCS-layout set with labels")
    ap.add_argument("--init", required=True, help="its inits (a catre perturb folder)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--draws", type=int, help="point draws per iteration (default: catre refine's)")
    ap.add_argument("--rot-iters", nargs="+", metavar="CAT=K", help="the hold (default: the weights')")
    ap.add_argument("--no-fit-gate", action="store_true")
    ap.add_argument("--priors", help="category priors instead of the bundled ones")
    ap.add_argument("--ckpt", help="a catre checkpoint (default: the shipped weights)")
    ap.add_argument("--out", default="runs/iteration_seeds")
    args = ap.parse_args()
    model, entry = load_weights(ckpt=args.ckpt)
    priors = load_mean_shapes(args.priors) if args.priors else None
    out = Path(args.out)
    overall: dict[str, list[list[float]]] = {k: [] for k in KEYS}
    per_class: dict[str, dict[str, list[list[float]]]] = {c: {k: [] for k in CLASS_KEYS} for c in CATEGORIES}
    draws, rot_iters = None, None
    hold = None
    if args.rot_iters:  # CAT=K ... or none
        pairs = (x.partition("=") for x in args.rot_iters)
        hold = {} if args.rot_iters == ["none"] else {c: int(k) for c, _, k in pairs}
    for seed in args.seeds:
        given = {"draws": args.draws, "rot_iters": hold}
        opts = get_options("refine", seed=seed, fit_gate=not args.no_fit_gate,
                           **{k: v for k, v in given.items() if v is not None})  # fmt: skip
        ref = make_refiner("catre", model, opts, entry=entry, priors=priors)
        draws, rot_iters = ref.options.draws, dict(ref.options.rot_iters or {})
        path = out / f"seed_{seed}"
        refine_dataset(Path(args.data), Path(args.init), path, ref, progress=False, overwrite=True)
        reps = [r.summary() for r in evaluate_iterations(read_raw_results(path))]
        for k in KEYS:
            overall[k].append([r[k] for r in reps])
        for c in CATEGORIES:
            for k in CLASS_KEYS:
                if c in reps[0].get("per_class", {}):
                    per_class[c][k].append([r["per_class"][c][k] for r in reps])
        print(f"seed {seed}: " + "; ".join(f"{KEYS[k]} " + " ".join(f"{v:.1f}" for v in overall[k][-1])
                                           for k in KEYS))  # fmt: skip
    n = len(args.seeds)
    report: dict = {"data": args.data, "init": args.init, "seeds": args.seeds, "draws": draws,
                    "rot_iters": rot_iters, "fit_gate": not args.no_fit_gate,
                    "priors": args.priors or "bundled", "ckpt": args.ckpt or "shipped",
                    "overall": {}, "per_class": {}}  # fmt: skip
    gate = "off" if args.no_fit_gate else "on"
    last = len(overall["2cm"][0]) - 1
    lines = [f"{n} point seeds, {draws} draw(s), rotation iterations {rot_iters or 'all'}, fit gate "
             f"{gate}; iterations 0 (init) .. {last}, mean ± SD over the seeds:", ""]  # fmt: skip
    for k, name in KEYS.items():
        a = np.asarray(overall[k])
        mono = sum(_non_decreasing(row) for row in a)
        report["overall"][k] = {
            "mean": a.mean(0).tolist(),
            "std": a.std(0).tolist(),
            "per_seed": a.tolist(),
            "non_decreasing_seeds": mono,
            "mean_non_decreasing": _non_decreasing(a.mean(0)),
        }
        cells = ", ".join(f"{m:.1f} ± {s:.1f}" for m, s in zip(a.mean(0), a.std(0), strict=True))
        lines.append(f"{name:6s} {cells}  (non-decreasing from iteration 1: {mono} of {n} seeds, "
                     f"mean curve {'yes' if _non_decreasing(a.mean(0)) else 'no'})")  # fmt: skip
    lines += ["", f"Per class, mean over the seeds, iterations 0 .. {last}:"]
    for c, rows in per_class.items():
        if not rows["5deg"]:
            continue
        report["per_class"][c] = {k: np.asarray(v).mean(0).tolist() for k, v in rows.items()}
        cells = "; ".join(f"{CLASS_KEYS[k]} " + " ".join(f"{v:.1f}" for v in np.asarray(rows[k]).mean(0))
                          for k in CLASS_KEYS)  # fmt: skip
        lines.append(f"  {c:7s} {cells}")
    print("\n".join(lines))
    (out / "iteration_seeds.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {out / 'iteration_seeds.json'}")


if __name__ == "__main__":
    main()
