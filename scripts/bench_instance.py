#!/usr/bin/env python
"""bf16 throughput of the instance-level network against the category-level one at the same point
counts (N_o = 256, N_p = 128), interleaved ``--rounds`` times, with the bf16 matrix-product peak
measured in the same run (the machines here swing by 2x between runs). Each round times the two
networks back to back; the ratio instance / category is taken within each round and its median
over the rounds reported per batch size.

    python scripts/bench_instance.py [--rounds 2] > runs/bench_instance.json
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from catre.bench import run_benchmark
from catre.model import build_model


def peak_tflops(n: int = 2048, reps: int = 20) -> float:
    a, b = torch.randn(n, n, dtype=torch.bfloat16), torch.randn(n, n, dtype=torch.bfloat16)
    for _ in range(3):
        a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - t) / 1e12


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds (each times both networks)")
    args = ap.parse_args()
    out: dict = {"peak_bf16_tflops_before": peak_tflops()}
    nets = [
        ("instance", build_model("catre_instance_256")),
        ("category", build_model("catre", n_obs=256, n_prior=128)),
    ]
    ratios: dict[int, list[float]] = {}
    for k in range(args.rounds):
        got = {}
        for name, net in nets if k % 2 == 0 else nets[::-1]:  # alternate which runs first
            r = run_benchmark(net.eval(), name, "random", batches=(1, 8, 32), paths=("bf16",), train=False)
            got[name] = {e["batch"]: e["objects_per_s"] for e in r.inference}
            out[f"{name}_round{k}"] = got[name]
        for b, v in got["instance"].items():
            ratios.setdefault(b, []).append(v / got["category"][b])
    out["peak_bf16_tflops_after"] = peak_tflops()
    out["ratio_instance_over_category"] = {
        b: {"median": float(np.median(v)), "min": min(v), "max": max(v)} for b, v in ratios.items()
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
