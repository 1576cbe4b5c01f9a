#!/usr/bin/env python
"""bf16 throughput of the instance-level network against the category-level one at the same point
counts (N_o = 256, N_p = 128), interleaved twice, with the bf16 matrix-product peak measured in the
same run (the machines here swing by 2x between runs).

    python scripts/bench_instance.py > runs/bench_instance.json
"""

from __future__ import annotations

import json
import time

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
    out: dict = {"peak_bf16_tflops_before": peak_tflops()}
    nets = [
        ("instance", build_model("catre_instance_256")),
        ("category", build_model("catre", n_obs=256, n_prior=128)),
    ]
    for i, (name, net) in enumerate(nets + nets):
        r = run_benchmark(net.eval(), name, "random", batches=(1, 8, 32), paths=("bf16",), train=False)
        out[f"{name}_round{i // 2}"] = {e["batch"]: e["objects_per_s"] for e in r.inference}
    out["peak_bf16_tflops_after"] = peak_tflops()
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
