"""Options shared by the sub-commands that need a model."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field

from catre.model.catre import CATRE


def add_model_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("model (default: the shipped pretrained weights)")
    src = g.add_mutually_exclusive_group()
    src.add_argument("--ckpt", metavar="PT", help="a catre checkpoint (catre train / convert-official)")
    src.add_argument("--official", metavar="PTH", help="the released CATRE checkpoint")
    src.add_argument("--random-weights", action="store_true", help="an untrained network (testing only)")
    g.add_argument("--config", default="catre", help="model config for --random-weights (default: catre)")


def load_model(args: argparse.Namespace) -> CATRE:
    """The network chosen by :func:`add_model_args`'s options."""
    from catre.model import build_model, load_checkpoint, load_official, load_pretrained

    if getattr(args, "ckpt", None):
        return load_checkpoint(args.ckpt)[0]
    if getattr(args, "official", None):
        return load_official(args.official)
    if getattr(args, "random_weights", False):
        return build_model(args.config).eval()
    return load_pretrained()


@dataclass(frozen=True)
class RunSummary:
    """What one ``catre refine`` run did, for its end-of-run lines.

    ``unit`` names what a row of the data is ("frame" for NOCS, "image" for BOP); ``broken``
    maps an input's id to why it was skipped; ``t_refine`` is the time spent building
    observations and refining (s), ``wall`` the whole run's (s).
    """

    unit: str
    source: object
    n_obj: int
    done: int
    t_refine: float
    wall: float
    broken: dict[str, str] = field(default_factory=dict)
    n_without_init: int = 0


def print_run_summary(run: RunSummary, *, iters: int, device: object, precision: str) -> None:
    """The end-of-run lines of ``catre refine``: broken inputs, uncovered inputs, speed."""
    unit = run.unit
    if run.broken:
        print(f"skipped {len(run.broken)} broken {unit}(s):")
        for fid, msg in list(run.broken.items())[:20]:
            print(f"  {fid}: {msg}")
        if len(run.broken) > 20:
            print(f"  ... and {len(run.broken) - 20} more")
    if run.n_without_init > 0:
        print(f"{run.n_without_init} {unit}(s) of {run.source} have no init and were not written")
    rate = run.n_obj / run.t_refine if run.t_refine > 0 else float("nan")
    print(
        f"speed: {rate:.1f} objects/s (observation + refinement, {iters} iterations, {device}, "
        f"{precision}); {run.done / run.wall:.2f} {unit}s/s including file I/O"
    )
