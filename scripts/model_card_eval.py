#!/usr/bin/env python
"""Reproduce the held-out table of MODEL_CARD.md with one command.

    python scripts/model_card_eval.py [--out runs/model_card] [--ckpt PT | --official PTH]

Steps (all plain catre commands): a held-out synthetic test set (procedural instances never seen
in training: seed 777, no real-instance models), initial poses from the SPD error profile,
"no refinement" and Open3D ICP baselines, CATRE with the shipped (or given) weights, then the
NOCS protocol on every result set and on every CATRE iteration. Writes OUT/model_card.md and
OUT/model_card.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from catre.cli.main import main as catre
from catre.data.results import read_raw_results as load_raw_results
from catre.eval.nocs import evaluate_nocs
from catre.eval.plots import evaluate_iterations

KEYS = ("iou_25", "iou_50", "iou_75", "5deg_2cm", "5deg_5cm", "10deg_2cm", "10deg_5cm", "5deg", "2cm")
HEAD = ("IoU25", "IoU50", "IoU75", "5°2cm", "5°5cm", "10°2cm", "10°5cm", "5°", "2cm")


def _run(*args: str) -> float:
    tic = time.perf_counter()
    rc = catre(list(args))
    if rc:
        raise SystemExit(f"catre {' '.join(args)} failed with exit code {rc}")
    return time.perf_counter() - tic


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/model_card")
    ap.add_argument("--scenes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=777)
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--ckpt")
    src.add_argument("--official")
    ap.add_argument("--no-icp", action="store_true", help="skip the ICP baseline (no Open3D)")
    ap.add_argument(
        "--refine-only", action="store_true", help="reuse OUT's init and baselines, run CATRE only"
    )
    args = ap.parse_args()
    out = Path(args.out)
    model = ["--ckpt", args.ckpt] if args.ckpt else (["--official", args.official] if args.official else [])
    data, init = out / "heldout", out / "init_spd"
    timings = {}
    if not (data / "intrinsics.json").is_file():
        timings["synth_s"] = _run("synth", "--out", str(data), "--scenes", str(args.scenes), "--seed",
                                  str(args.seed), "--workers", "2")  # fmt: skip
    rows = {"init (SPD profile)": out / "none"}
    if not args.no_icp:
        rows["ICP (point-to-point)"] = out / "icp"
    if args.refine_only:
        missing = [str(p) for p in (init, *rows.values()) if not p.is_dir()]
        if missing:
            raise SystemExit(f"--refine-only: run once without it first ({', '.join(missing)} missing)")
    else:
        _run("perturb", "--data", str(data), "--profile", "spd", "--seed", "0", "--out", str(init),
             "--overwrite")  # fmt: skip
        _run("baseline", "none", "--init", str(init), "--out", str(out / "none"))
        if not args.no_icp:
            timings["icp_s"] = _run(
                "baseline", "icp", "--data", str(data), "--init", str(init), "--out", str(out / "icp")
            )
    timings["refine_s"] = _run(
        "refine", "--data", str(data), "--init", str(init), "--out", str(out / "catre"), *model
    )

    table: dict[str, dict] = {}
    for name, path in rows.items():
        table[name] = evaluate_nocs(load_raw_results(path)).summary()
    for k, rep in enumerate(evaluate_iterations(load_raw_results(out / "catre"))):
        if k:
            table[f"CATRE iteration {k}"] = rep.summary()
    lines = ["| | " + " | ".join(HEAD) + " |", "|---|" + "---|" * len(HEAD)]
    for name, summ in table.items():
        lines.append(f"| {name} | " + " | ".join(f"{summ[k]:.1f}" for k in KEYS) + " |")
    md = "\n".join(lines)
    print(md)
    (out / "model_card.md").write_text(md + "\n")
    (out / "model_card.json").write_text(
        json.dumps({"table": table, "timings": timings}, indent=1, default=float)
    )


if __name__ == "__main__":
    main()
