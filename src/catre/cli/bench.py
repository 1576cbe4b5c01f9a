"""``catre bench``: refinement and training speed, against the plain reference network."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .common import add_model_args, load_model


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help="benchmark refinement and training speed",
        description="Time the network iterations of the plain reference layout and of catre's fp32 / bf16 "
        "paths per batch size, against the matrix-product peak measured in the same run, and one training "
        "step; writes bench.json. End-to-end figures (catre refine against ICP, catre track): "
        "scripts/bench_pipeline.py.",
    )
    add_model_args(p)
    p.add_argument("--batches", type=int, nargs="+", default=[1, 8, 32], help="batch sizes (default: 1 8 32)")
    p.add_argument("--paths", nargs="+", default=["reference", "fp32", "bf16"],
                   choices=["reference", "fp32", "bf16"], help="implementations to time")  # fmt: skip
    p.add_argument("--iters", type=int, default=4, help="refinement iterations per forward (default 4)")
    p.add_argument("--warmup", type=int, default=2, help="untimed runs before the timed ones (default 2)")
    p.add_argument("--repeats", type=int, default=5, help="timed runs per case (the median is reported)")
    p.add_argument("--no-train", action="store_true", help="skip the training-throughput measurement")
    p.add_argument(
        "--train-batch", type=int, default=16, help="batch of the training measurement (default 16)"
    )
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--compile", action="store_true", help="torch.compile catre paths (CUDA graphs on GPU)")
    p.add_argument("--json", metavar="OUT", default="bench.json", help="JSON report (default: bench.json)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from catre.bench import format_table, run_benchmark
    from catre.checks import check_device

    check_device(args.device, "--device")  # before any model is loaded

    try:
        net = load_model(args)[0]
        named = args.pretrained or "shipped"
        weights = args.ckpt or args.official or ("random" if args.random_weights else named)
    except ValueError as exc:  # no shipped weights in this version: time random weights instead
        if args.pretrained or args.ckpt or args.official:  # weights the user named: their error
            raise
        from catre.model import build_model

        print(f"note: {exc}; timing random weights", file=sys.stderr)
        net, weights = build_model(args.config).eval(), "random"
    config_name = args.config if weights == "random" else "checkpoint"
    res = run_benchmark(
        net, config_name, weights, batches=args.batches, paths=args.paths, iters=args.iters,
        warmup=args.warmup, repeats=args.repeats, train=not args.no_train, train_batch=args.train_batch,
        device=args.device, threads=args.threads, progress=lambda m: print(f"  ... {m}", file=sys.stderr),
        compile=args.compile,
    )  # fmt: skip
    print(format_table(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res.to_dict(), indent=2))
        print(f"\nwrote {args.json}")
    return 0
