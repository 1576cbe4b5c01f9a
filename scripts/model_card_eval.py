#!/usr/bin/env python
"""Reproduce the held-out table of MODEL_CARD.md with one command.

    python scripts/model_card_eval.py [--out runs/model_card] [--ckpt PT | --official PTH] [--draws K]

Steps (the library calls behind ``catre synth``, ``catre perturb``, ``catre refine --method``):
a held-out synthetic test set (procedural instances never seen in training: seed 777, no
real-instance models), initial poses from the SPD error profile (poses, sizes and detection
masks), then "no refinement", Open3D ICP (point-to-point, and with a uniform scale) and CATRE with
the shipped (or given) weights, all through :func:`catre.pipeline.refine_dataset` on identical
inputs (the same masks, the same sampled points, the same seeds), then the NOCS protocol on every
result set and on every CATRE iteration (also with the fit gate, ``--fit-gate``), and CATRE once
more with the support plane removed
(``--remove-plane``), all with one point draw per iteration and every box turned at every
iteration, and the fit gate once more with ``--draws K`` point draws per iteration (default 8;
1 skips it), as ``catre refine`` runs it (the camera's rotation held after 2 iterations) and
with every rotation iteration (``--rot-iters none``). Writes OUT/model_card.md and
OUT/model_card.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from catre.data.formats.results import read_raw_results
from catre.data.inits.perturb import perturb_dataset
from catre.data.sim.synth import generate_dataset
from catre.eval.nocs import evaluate_nocs
from catre.eval.plots import evaluate_iterations
from catre.model.pretrained import load_weights
from catre.pipeline import make_refiner, refine_dataset

KEYS = ("iou_25", "iou_50", "iou_75", "5deg_2cm", "5deg_5cm", "10deg_2cm", "10deg_5cm", "5deg", "2cm")
HEAD = ("IoU25", "IoU50", "IoU75", "5°2cm", "5°5cm", "10°2cm", "10°5cm", "5°", "2cm")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/model_card")
    ap.add_argument("--scenes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=777)
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--ckpt")
    src.add_argument("--official")
    ap.add_argument("--no-icp", action="store_true", help="skip the ICP baselines (no Open3D)")
    ap.add_argument(
        "--refine-only", action="store_true", help="reuse OUT's data, init and baselines, run CATRE only"
    )
    ap.add_argument("--draws", type=int, default=8, help="the fit gate again with K point draws (default 8)")
    args = ap.parse_args()
    out = Path(args.out)
    model, entry = load_weights(ckpt=args.ckpt, official=args.official)
    data, init = out / "heldout", out / "init_spd"
    timings: dict[str, float] = {}
    tic = time.perf_counter()
    if not (data / "intrinsics.json").is_file():
        generate_dataset(data, args.scenes, seed=args.seed, workers=2)
        timings["synth_s"] = time.perf_counter() - tic
    rows = {"init (SPD profile)": ("none", {}, out / "none")}
    if not args.no_icp:
        rows["ICP point-to-point"] = ("icp", {"icp_method": "point"}, out / "icp")
        rows["ICP point-to-point + scale"] = ("icp", {"icp_method": "point-scale"}, out / "icp_scale")
    if args.refine_only:
        missing = [str(p) for p in (init, *(r[2] for r in rows.values())) if not p.is_dir()]
        if missing:
            raise SystemExit(f"--refine-only: run once without it first ({', '.join(missing)} missing)")
    else:
        perturb_dataset(data, "spd", init, seed=0, overwrite=True)
        for name, (method, opts, path) in rows.items():
            tic = time.perf_counter()
            policy = {"entry": entry} if method == "catre" else {}
            refiner = make_refiner(method, model, **policy, **opts)  # type: ignore[arg-type]
            refine_dataset(data, init, path, refiner, overwrite=True)
            timings[f"{name}_s"] = time.perf_counter() - tic
    tic = time.perf_counter()
    plain = make_refiner("catre", model, "paper", entry=entry)
    rep = refine_dataset(data, init, out / "catre", plain, overwrite=True)
    timings["catre_s"] = time.perf_counter() - tic
    timings["catre_objects_per_s"] = rep.objects_per_s
    # the support-plane ablation (catre refine --remove-plane)
    plane = make_refiner("catre", model, "paper", entry=entry, remove_plane=True)
    refine_dataset(data, init, out / "catre_plane", plane, overwrite=True)
    # the fit gate (catre refine --fit-gate)
    gate = make_refiner("catre", model, entry=entry, fit_gate=True, draws=1, rot_iters={})
    refine_dataset(data, init, out / "catre_gate", gate, overwrite=True)
    if args.draws > 1:  # point draws (catre refine --draws K)
        tic = time.perf_counter()
        drawn = make_refiner("catre", model, entry=entry, fit_gate=True, draws=args.draws)
        rep = refine_dataset(data, init, out / f"catre_gate_draws{args.draws}", drawn, overwrite=True)
        timings[f"catre_gate_draws{args.draws}_s"] = time.perf_counter() - tic
        timings[f"catre_gate_draws{args.draws}_objects_per_s"] = rep.objects_per_s
        # the same without catre refine's per-category rotation iterations (--rot-iters none)
        allrot = make_refiner("catre", model, entry=entry, fit_gate=True, draws=args.draws, rot_iters={})
        refine_dataset(data, init, out / f"catre_gate_draws{args.draws}_allrot", allrot, overwrite=True)

    table: dict[str, dict] = {}
    for name, (_, _, path) in rows.items():
        table[name] = evaluate_nocs(read_raw_results(path)).summary()
    for k, r in enumerate(evaluate_iterations(read_raw_results(out / "catre"))):
        if k:
            table[f"CATRE, no gate, iteration {k}"] = r.summary()
    for k, r in enumerate(evaluate_iterations(read_raw_results(out / "catre_gate"))):
        if k:
            table[f"CATRE + fit gate, iteration {k}"] = r.summary()
    if args.draws > 1:
        for k, r in enumerate(evaluate_iterations(read_raw_results(out / f"catre_gate_draws{args.draws}"))):
            if k:
                table[f"CATRE + fit gate, {args.draws} draws, iteration {k}"] = r.summary()
        last = evaluate_nocs(read_raw_results(out / f"catre_gate_draws{args.draws}_allrot")).summary()
        table[f"CATRE + fit gate, {args.draws} draws, every rotation iteration (4)"] = last
    plane_rep = evaluate_nocs(read_raw_results(out / "catre_plane"))
    table["CATRE, no gate, plane removed (4 iterations)"] = plane_rep.summary()
    lines = ["| | " + " | ".join(HEAD) + " |", "|---|" + "---|" * len(HEAD)]
    for name, summ in table.items():
        lines.append(f"| {name} | " + " | ".join(f"{summ[k]:.1f}" for k in KEYS) + " |")
    md = "\n".join(lines)
    print(md)
    (out / "model_card.md").write_text(md + "\n")
    summary = {"table": table, "timings": timings}
    (out / "model_card.json").write_text(json.dumps(summary, indent=1, default=float))


if __name__ == "__main__":
    main()
