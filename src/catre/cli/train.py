"""``catre train CONFIG [section.key=value ...]``: train a refiner (distributed with torchrun)."""

from __future__ import annotations

import argparse
import logging
import os
from importlib import resources


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train a CATRE refiner from a YAML config",
        description="Train with the paper's protocol. CONFIG is a YAML file or a shipped config name "
        f"({', '.join(_shipped_configs())}). Overrides: section.key=value, e.g. optim.lr=2e-4. "
        "Multi-GPU / multi-node: torchrun --nproc_per_node N -m catre train CONFIG. "
        "Needs the train extra: pip install 'catre[train]'.",
    )
    p.add_argument("config", help="YAML file or shipped config name")
    p.add_argument("overrides", nargs="*", help="section.key=value overrides")
    p.add_argument("--out", help="output directory (overrides log.out_dir)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt when it exists")
    p.add_argument("--max-minutes", type=float, default=None, help="stop (with a checkpoint) after this long")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default: cpu)")
    p.set_defaults(func=run)


def _shipped_configs() -> list[str]:
    """The config names shipped in ``catre/configs``."""
    return sorted(
        f.name[:-5]
        for f in resources.files("catre").joinpath("configs").iterdir()
        if f.name.endswith(".yaml")
    )


def run(args: argparse.Namespace) -> int:
    from catre.train.config import load_config
    from catre.train.trainer import Trainer

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    overrides = list(args.overrides)
    if args.out:
        overrides.append(f"log.out_dir={args.out}")
    cfg = load_config(args.config, overrides)
    device = args.device
    if device.startswith("cuda") and ":" not in device:
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
    res = Trainer(cfg, resume=args.resume, max_minutes=args.max_minutes, device=device).run()
    state = "finished" if res.final else "stopped (resume with --resume)"
    print(
        f"{state} at step {res.steps}/{res.total_steps} after {res.seconds / 60:.1f} min; "
        f"checkpoint {res.checkpoint}"
    )
    return 0
