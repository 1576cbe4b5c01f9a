"""Options shared by the sub-commands that need a model."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from catre.model.catre import CATRE

if TYPE_CHECKING:
    from catre.pipeline import RefineReport


def add_model_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("model (default: the shipped pretrained weights)")
    src = g.add_mutually_exclusive_group()
    src.add_argument("--ckpt", metavar="PT", help="a catre checkpoint (catre train / convert-official)")
    src.add_argument("--official", metavar="PTH", help="the released CATRE checkpoint")
    src.add_argument("--random-weights", action="store_true", help="an untrained network (testing only)")
    src.add_argument(
        "--pretrained",
        metavar="NAME",
        help="shipped weights by name (default catre_synth_256; catre_instance: instance level, BOP data)",
    )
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
    return load_pretrained(getattr(args, "pretrained", None))


def add_icp_args(p: argparse.ArgumentParser, prefix: str = "icp-") -> None:
    """The ICP baseline's options (:class:`catre.baselines.IcpRefiner`), as ``--{prefix}method``
    etc. (``catre refine``: ``--icp-method``; ``catre baseline icp``: ``--method``); the parsed
    values are ``args.icp_method``, ``icp_max_iter``, ``icp_direction``, ``icp_max_distance``."""
    from catre.baselines.icp import ICP_DIRECTIONS, ICP_METHODS

    g = p.add_argument_group("ICP (needs Open3D)")
    g.add_argument(
        f"--{prefix}method",
        dest="icp_method",
        choices=ICP_METHODS,
        default="point",
        help="point-to-point (rigid, default), point-to-plane (rigid), or point-to-point with uniform scale",
    )
    g.add_argument(
        f"--{prefix}max-iter", dest="icp_max_iter", type=int, default=50, help="ICP iterations (default 50)"
    )
    g.add_argument(
        f"--{prefix}direction",
        dest="icp_direction",
        choices=ICP_DIRECTIONS,
        default="scene-to-prior",
        help="ICP source -> target: observed points to the placed prior (default; right for partial "
        "views) or the prior to the observed points",
    )
    g.add_argument(
        f"--{prefix}max-distance",
        dest="icp_max_distance",
        type=float,
        default=0.25,
        help="correspondence cut-off as a fraction of the init box diagonal (default 0.25)",
    )


def add_observation_args(p: argparse.ArgumentParser) -> None:
    """The observation switches shared by every method (the robustness ablations)."""
    g = p.add_argument_group("observation (every method alike)")
    g.add_argument(
        "--recrop", action="store_true", help="re-crop the observed cloud around each iteration's estimate"
    )
    g.add_argument(
        "--remove-plane", action="store_true", help="drop the points of the frame's support plane (RANSAC)"
    )


def add_priors_arg(p: argparse.ArgumentParser) -> None:
    """``--priors FILE``: category priors instead of the bundled ones (every method alike)."""
    p.add_argument(
        "--priors",
        metavar="FILE",
        help="category mean shapes instead of the bundled priors: SPD's mean_points_emb.npy, an .npz "
        "of one (M, 3) array per category (scripts/build_priors.py), or a pickled dict such as the "
        "reference's cr_normed_mean_model_points_spd.pkl (catre.data.priors.load_mean_shapes)",
    )


def load_priors_arg(args: argparse.Namespace) -> dict[str, object] | None:
    """The mapping of ``--priors`` (None when not given)."""
    if getattr(args, "priors", None) is None:
        return None
    from catre.data.priors import load_mean_shapes

    return load_mean_shapes(args.priors)


def add_fit_gate_arg(p: argparse.ArgumentParser) -> None:
    """``--fit-gate`` / ``--no-fit-gate``: :attr:`catre.Refiner.fit_gate` (CATRE only)."""
    p.add_argument(
        "--fit-gate",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="keep an iteration's estimate only when its fit score beats the kept one's "
        "(catre.Refiner.fit_gate; default on for CATRE, off with --official; --no-fit-gate: the last "
        "iteration, as the reference implementation)",
    )


def add_draws_arg(p: argparse.ArgumentParser, default: int | None = 1) -> None:
    """``--draws K``: :attr:`catre.Refiner.draws` (CATRE only); ``default`` None: the library's
    (:func:`catre.pipeline.make_refiner`)."""
    what = (
        "8 at the category level, 1 at the instance level and with --official"
        if default is None
        else f"{default}"
    )
    p.add_argument(
        "--draws",
        type=int,
        default=default,
        metavar="K",
        help="average the network's outputs over K independent point draws of each observed cloud "
        f"at every iteration (catre.Refiner.draws; default {what}; 1 is the paper's; K times the "
        "network's work)",
    )


def add_rot_iters_arg(p: argparse.ArgumentParser) -> None:
    """``--rot-iters CAT=K ... | none``: :attr:`catre.Refiner.rot_iters` (CATRE only; default the
    library's, :data:`catre.pipeline.refine.CATEGORY_ROT_ITERS`)."""
    p.add_argument(
        "--rot-iters",
        nargs="+",
        metavar="CAT=K",
        help="the iterations whose rotation a category takes; later ones refine only its translation "
        "and size (catre.Refiner.rot_iters; default camera=2 at the category level, none with "
        "--official; 'none': every iteration, the paper's)",
    )


def rot_iters_of(args: argparse.Namespace) -> dict[str, int] | None:
    """``--rot-iters`` parsed: ``{}`` for ``none`` or with ``--official`` (the reference's
    behaviour), None when not given (the library's default)."""
    given = getattr(args, "rot_iters", None)
    if given is None:
        return {} if getattr(args, "official", None) else None
    if [g.lower() for g in given] == ["none"]:
        return {}
    out: dict[str, int] = {}
    for item in given:
        cat, sep, k = item.partition("=")
        if not sep or not k.strip().isdigit():
            raise ValueError(f"--rot-iters: expected CATEGORY=K (K a whole number) or 'none', got {item!r}")
        out[cat.strip()] = int(k)
    return out


def add_gate_init_arg(p: argparse.ArgumentParser, default: bool) -> None:
    """``--gate-init`` / ``--no-gate-init``: :attr:`catre.Refiner.gate_init` (with the fit gate)."""
    p.add_argument(
        "--gate-init",
        action=argparse.BooleanOptionalAction,
        default=default,
        help="with the fit gate, the init competes too: it is kept until an iteration fits better "
        f"(catre.Refiner.gate_init; default {'on' if default else 'off'})",
    )


def fit_gate_of(args: argparse.Namespace) -> bool:
    """``--fit-gate`` resolved: on unless ``--no-fit-gate``, or ``--official`` without
    ``--fit-gate`` (the released weights run as the reference does, to reproduce its numbers)."""
    if args.fit_gate is not None:
        return bool(args.fit_gate)
    return not getattr(args, "official", None)


def draws_of(args: argparse.Namespace) -> int | None:
    """``--draws`` resolved: as given, else 1 with ``--official`` (the released weights run as the
    reference does), else None (the library's default, :func:`catre.pipeline.make_refiner`)."""
    if args.draws is not None:
        return int(args.draws)
    return 1 if getattr(args, "official", None) else None


def icp_options(args: argparse.Namespace) -> dict[str, object]:
    """:func:`catre.pipeline.make_refiner`'s ICP keyword arguments from :func:`add_icp_args`."""
    return {
        "icp_method": args.icp_method,
        "icp_direction": args.icp_direction,
        "icp_max_distance": args.icp_max_distance,
        "icp_max_iter": args.icp_max_iter,
    }


def print_refine_report(rep: RefineReport) -> None:
    """The end-of-run lines of ``catre refine`` / ``catre baseline``: counts, broken inputs,
    uncovered inputs, speed."""
    unit = rep.unit
    where = rep.out
    if rep.method == "none":
        print(f"copied the inits of {rep.done} {unit}s -> {where} (method none)")
    else:
        print(
            f"refined {rep.n_obj - rep.n_failed} objects in {rep.done} {unit}s -> {where} with {rep.method} "
            f"({rep.n_failed} objects not refined (no mask / observation failed / diverged): kept at init, "
            "refine_ok=False)"
        )
    if rep.resumed:
        print(f"kept the results of {rep.resumed} {unit}(s) written by an earlier run (--resume)")
    if rep.broken:
        print(f"skipped {len(rep.broken)} broken {unit}(s):")
        for fid, msg in list(rep.broken.items())[:20]:
            print(f"  {fid}: {msg}")
        if len(rep.broken) > 20:
            print(f"  ... and {len(rep.broken) - 20} more")
    if rep.n_without_init > 0:
        print(f"{rep.n_without_init} {unit}(s) of {rep.source} have no init and were not written")
    for note in rep.notes[:10]:
        print(f"note: {note}")
    if len(rep.notes) > 10:
        print(f"  ... and {len(rep.notes) - 10} more notes")
    if rep.vis:
        print(f"wrote {len(rep.vis)} annotated {unit}(s) to {rep.vis[0].parent}")
    if rep.method != "none":
        rate = rep.objects_per_s
        per_s = rep.done / rep.wall if rep.wall > 0 else float("nan")
        print(
            f"speed: {rate:.1f} objects/s (observation + refinement, {rep.iters} iterations, {rep.device}, "
            f"{rep.precision}); {per_s:.2f} {unit}s/s including file I/O"
        )
