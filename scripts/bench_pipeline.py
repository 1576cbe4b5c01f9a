#!/usr/bin/env python
"""End-to-end speed of catre's commands, as a user times them, in one run (BENCHMARKS.md).

    python scripts/bench_pipeline.py [--out runs/bench_pipeline] [--scenes 40]
        [--refine-args "..."] [--track-args "..."] [--no-track]

On this machine, one after the other:

- the CPU's model and its measured matrix-product peak (fp32, bf16: :func:`catre.bench.matmul_peak`);
- start-up: ``catre --help``, ``catre refine --help``, ``import torch`` and ``import catre`` in fresh
  interpreters (median of 5 runs);
- refinement: ``catre refine`` with its defaults and ``catre refine --method icp`` on the same
  generated set (``catre synth --seed 777``, SPD-profile inits with detector-like masks), each as
  a fresh process, so start-up and I/O are included; 5°2cm / IoU75 of both (NOCS protocol);
- tracking: ``catre track`` with its defaults on generated sequences of 6 objects per frame
  (static objects, seed 5, and moving objects, seed 6; 2 scenes x 30 frames each): Hz and object
  updates per second timed inside the loop, and the accuracy.

``--refine-args`` / ``--track-args`` add flags to the catre runs (``--refine-args "--draws 8"``
to time another configuration on the same inputs). Writes OUT/bench_pipeline.md and .json.
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch

from catre.bench import cpu_name, matmul_peak
from catre.data.formats.results import read_raw_results
from catre.data.inits.perturb import perturb_dataset
from catre.data.sim.masks import mask_profile
from catre.data.sim.synth import SynthConfig, generate_dataset
from catre.eval.nocs import evaluate_nocs
from catre.refiner import native_bf16

CATRE = [sys.executable, "-m", "catre"]


def wall(cmd: list[str], repeats: int = 1) -> float:
    """Median wall seconds of ``cmd`` (which must succeed)."""
    times = []
    for _ in range(repeats):
        tic = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        times.append(time.perf_counter() - tic)
    return statistics.median(times)


def startup() -> dict[str, float]:
    py = sys.executable
    return {
        "catre --help": wall([*CATRE, "--help"], 5),
        "catre refine --help": wall([*CATRE, "refine", "--help"], 5),
        "import torch": wall([py, "-c", "import torch"], 5),
        "import catre": wall([py, "-c", "import catre; catre.Refiner"], 5),
    }


def refine_bench(out: Path, scenes: int, extra: list[str]) -> dict[str, Any]:
    data, init = out / "refine_data", out / "refine_init"
    if not (data / "intrinsics.json").is_file():
        generate_dataset(data, scenes, seed=777, workers=2, progress=False)
    if not init.is_dir():
        perturb_dataset(data, "spd", init, seed=0, mask_noise=mask_profile("maskrcnn"), progress=False)
    rows: dict[str, Any] = {}
    for name, flags in (("catre (defaults)", extra), ("icp", ["--method", "icp"])):
        res = out / ("refine_" + name.split()[0])
        cmd = [*CATRE, "refine", "--data", str(data), "--init", str(init), "--out", str(res)]
        seconds = wall([*cmd, "--overwrite", "--no-progress", *flags])
        raw = read_raw_results(res)
        summ = evaluate_nocs(raw).summary()
        n = sum(len(d["pred_class_ids"]) for d in raw)
        rows[name] = {"flags": flags, "wall_s": seconds, "objects": n, "5deg_2cm": summ["5deg_2cm"],
                      "iou_75": summ["iou_75"]}  # fmt: skip
    return rows


def track_bench(out: Path, extra: list[str]) -> dict[str, Any]:
    rows: dict[str, Any] = {}
    for name, seed, moving in (("static", 5, False), ("moving objects", 6, True)):
        data = out / f"seq_{'moving' if moving else 'static'}"
        if not (data / "intrinsics.json").is_file():
            cfg = SynthConfig(
                frames_per_scene=30, sequence=True, moving_objects=moving, min_objects=6, max_objects=6
            )
            generate_dataset(data, 2, seed=seed, config=cfg, workers=2, progress=False)
        res = out / f"track_{data.name}"
        subprocess.run(
            [*CATRE, "track", "--data", str(data), "--out", str(res), "--overwrite", "--no-progress", *extra],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        m = json.loads((res / "tracking_metrics.json").read_text())
        rows[name] = {k: m.get(k) for k in ("hz", "object_updates_per_s", "frames")}
        rows[name]["metrics"] = {
            k: v for k, v in m.items() if not isinstance(v, (dict, list)) and k not in rows[name]
        }
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/bench_pipeline")
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--refine-args", default="", help="extra flags of the catre refine run")
    ap.add_argument("--track-args", default="", help="extra flags of the catre track runs")
    ap.add_argument("--no-track", action="store_true")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rep: dict[str, Any] = {
        "cpu": cpu_name(),
        "threads": torch.get_num_threads(),
        "native_bf16": native_bf16("cpu"),
        "peak_tflops": {
            "fp32": matmul_peak(torch.device("cpu"), torch.float32) / 1e12,
            "bf16": matmul_peak(torch.device("cpu"), torch.bfloat16) / 1e12,
        },
    }
    rep["startup_s"] = startup()
    rep["refine"] = refine_bench(out, args.scenes, shlex.split(args.refine_args))
    if not args.no_track:
        rep["track"] = track_bench(out, shlex.split(args.track_args))
    (out / "bench_pipeline.json").write_text(json.dumps(rep, indent=1))
    peak = rep["peak_tflops"]
    md = [
        f"CPU: {rep['cpu']}, {rep['threads']} threads, native bf16: {rep['native_bf16']}; matrix-product "
        f"peak fp32 {peak['fp32']:.3f}, bf16 {peak['bf16']:.3f} TFLOP/s",
        "",
    ]
    md += ["| start-up | s |", "|---|---|"] + [f"| `{k}` | {v:.2f} |" for k, v in rep["startup_s"].items()]
    md += ["", "| refine | objects | wall s | objects/s | 5°2cm | IoU75 |", "|---|---|---|---|---|---|"]
    for k, r in rep["refine"].items():
        n = r["objects"] or 0
        md.append(f"| {k} {' '.join(r['flags'])} | {n} | {r['wall_s']:.1f} | {n / r['wall_s']:.1f} | "
                  f"{r['5deg_2cm']:.1f} | {r['iou_75']:.1f} |")  # fmt: skip
    if "track" in rep:
        md += ["", "| track (6 objects per frame) | Hz | object updates/s |", "|---|---|---|"]
        md += [f"| {k} | {r['hz']:.1f} | {r['object_updates_per_s']:.0f} |" for k, r in rep["track"].items()]
    (out / "bench_pipeline.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
