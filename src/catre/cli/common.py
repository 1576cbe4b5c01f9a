"""Options shared by the sub-commands that need a model."""

from __future__ import annotations

import argparse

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


def print_run_summary(
    unit: str,
    broken: dict[str, str],
    n_without_init: int,
    source: object,
    n_obj: int,
    t_refine: float,
    done: int,
    wall: float,
    iters: int,
    device: object,
    precision: str,
) -> None:
    """The end-of-run lines of ``catre refine``: broken inputs, uncovered inputs, speed.

    ``unit`` names what a row of the data is ("frame" for NOCS, "image" for BOP).
    """
    if broken:
        print(f"skipped {len(broken)} broken {unit}(s):")
        for fid, msg in list(broken.items())[:20]:
            print(f"  {fid}: {msg}")
        if len(broken) > 20:
            print(f"  ... and {len(broken) - 20} more")
    if n_without_init > 0:
        print(f"{n_without_init} {unit}(s) of {source} have no init and were not written")
    rate = n_obj / t_refine if t_refine > 0 else float("nan")
    print(
        f"speed: {rate:.1f} objects/s (observation + refinement, {iters} iterations, {device}, "
        f"{precision}); {done / wall:.2f} {unit}s/s including file I/O"
    )
