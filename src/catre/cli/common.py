"""Options shared by the sub-commands that need a model."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from catre.model.catre import CATRE
    from catre.model.pretrained import PretrainedEntry
    from catre.pipeline import RefineReport
    from catre.refiner import RefineOptions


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


def load_model(args: argparse.Namespace) -> tuple[CATRE, PretrainedEntry | None]:
    """The network chosen by :func:`add_model_args`'s options and its registry entry (None for a
    file of the user's or random weights: no weight-specific policy applies to them)."""
    from catre.model.pretrained import load_weights

    return load_weights(
        ckpt=getattr(args, "ckpt", None),
        official=getattr(args, "official", None),
        random_config=args.config if getattr(args, "random_weights", False) else None,
        pretrained=getattr(args, "pretrained", None),
    )


def add_icp_args(p: argparse.ArgumentParser, prefix: str = "icp-") -> None:
    """The ICP baseline's options (:class:`catre.baselines.IcpRefiner`), as ``--{prefix}method``
    etc. (``catre refine``: ``--icp-method``); the parsed values are ``args.icp_method``,
    ``icp_max_iter``, ``icp_direction``, ``icp_max_distance``."""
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


#: catre.baselines.icp's ICP_METHODS and ICP_DIRECTIONS, spelled out so that parsing arguments
#: imports no torch (tests/test_options.py checks that they agree)
ICP_METHODS: tuple[str, ...] = ("point", "plane", "point-scale")
ICP_DIRECTIONS: tuple[str, ...] = ("scene-to-prior", "prior-to-scene")

#: catre.refiner.PRESETS's names, spelled out so that parsing arguments imports no torch
#: (tests/test_options.py checks that they agree)
PRESET_NAMES: tuple[str, ...] = ("paper", "refine", "fast", "track")


def add_refine_args(p: argparse.ArgumentParser, default: str, gate_init: bool = False) -> None:
    """``--preset`` and the option flags that override single fields of it
    (:class:`catre.refiner.RefineOptions`); each flag's default is the preset's."""
    g = p.add_argument_group("refinement options (CATRE; default: the preset's)")
    g.add_argument(
        "--preset",
        choices=PRESET_NAMES,
        default=None,
        help=f"named options (catre.refiner.PRESETS; default {default}, paper with --official): paper = the "
        "reference (last iteration, one draw, every rotation, fp32); refine = fit gate, 4 point draws, the "
        "weights' rotation hold; fast = fit gate, one draw, early exit; track = one iteration, fit gate "
        "with the previous estimate (all but paper: bf16 where native)",
    )
    g.add_argument(
        "--fit-gate",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="keep an iteration's estimate only when its fit score beats the kept one's; --no-fit-gate: "
        "the last iteration, as the reference implementation (off by itself with --recrop)",
    )
    g.add_argument(
        "--draws",
        type=int,
        default=None,
        metavar="K",
        help="average the network's outputs over K independent point draws of each observed cloud at "
        "every iteration (1 is the paper's; K times the network's work)",
    )
    g.add_argument(
        "--rot-iters",
        nargs="+",
        metavar="CAT=K",
        help="the iterations whose rotation a category takes; later ones refine only its translation "
        "and size ('none': every iteration, the paper's; default: the weights' own, camera=2 for the "
        "shipped catre_synth_256)",
    )
    if gate_init:
        g.add_argument(
            "--gate-init",
            action=argparse.BooleanOptionalAction,
            default=None,
            help="with the fit gate, a tracked object's previous estimate competes too: it is kept until "
            "an iteration fits better",
        )
    ex = g.add_mutually_exclusive_group()
    ex.add_argument(
        "--early-exit",
        nargs=2,
        type=float,
        metavar=("DEG", "FRAC"),
        help="stop iterating an object once an iteration turned it by less than DEG degrees and moved "
        "its centre and size each by less than FRAC of its box diagonal",
    )
    ex.add_argument("--no-early-exit", action="store_true", help="every object runs every iteration")
    _fraction_or_off(
        g,
        "icp-finish",
        "instance level: finish with rigid ICP of each object's model (Open3D), correspondences within "
        "FRAC of its box diagonal; kept only where it fits at least as well (default: the preset's, 0.1; "
        "off in paper)",
        "instance level: no ICP finish",
    )
    _fraction_or_off(
        g,
        "base-trim",
        "category level: before every iteration, replace the observed points at the object's base that "
        "lie off its prior's footprint by more than FRAC of its box diagonal (table points of a leaking "
        "mask; default: the preset's)",
        "category level: no base trim",
    )
    g.add_argument(
        "--precision",
        choices=("fp32", "bf16", "auto"),
        default=None,
        help="fp32, bf16 (a bf16 network copy) or auto (bf16 where the CPU / GPU computes it natively)",
    )


def _fraction_or_off(g: argparse._ArgumentGroup, name: str, on: str, off: str) -> None:
    """``--NAME FRAC`` or ``--no-NAME`` (exclusive): a fraction option of RefineOptions, or off."""
    ex = g.add_mutually_exclusive_group()
    ex.add_argument(f"--{name}", type=float, metavar="FRAC", help=on)
    ex.add_argument(f"--no-{name}", action="store_true", help=off)


def _rot_iters(given: list[str] | None) -> dict[str, int] | None:
    if given is None:
        return None
    if [g.lower() for g in given] == ["none"]:
        return {}
    out: dict[str, int] = {}
    for item in given:
        cat, sep, k = item.partition("=")
        if not sep or not k.strip().isdigit():
            raise ValueError(f"--rot-iters: expected CATEGORY=K (K a whole number) or 'none', got {item!r}")
        out[cat.strip()] = int(k)
    return out


def refine_options(args: argparse.Namespace, default: str) -> RefineOptions:
    """The :class:`~catre.refiner.RefineOptions` of the command line, built once: ``--preset`` (else
    ``default``, or ``paper`` with ``--official``) with every given flag applied; ``--recrop``
    turns the fit gate off unless ``--fit-gate`` is given (each iteration sees another cloud)."""
    from catre.refiner.options import get_options

    preset = args.preset or ("paper" if getattr(args, "official", None) else default)
    flags = {
        "fit_gate": args.fit_gate,
        "draws": args.draws,
        "rot_iters": _rot_iters(args.rot_iters),
        "gate_init": getattr(args, "gate_init", None),
        "precision": args.precision,
        "early_exit": _early_exit(args),
        "icp_finish": getattr(args, "icp_finish", None),
        "base_trim": getattr(args, "base_trim", None),
        "seed": getattr(args, "seed", None),
        "recrop": True if getattr(args, "recrop", False) else None,
        "remove_plane": True if getattr(args, "remove_plane", False) else None,
    }
    if flags["recrop"] and flags["fit_gate"] is None:
        flags["fit_gate"] = False
    if flags["gate_init"] is None and flags["fit_gate"] is False:
        flags["gate_init"] = False
    overrides = {k: v for k, v in flags.items() if v is not None}
    if getattr(args, "no_early_exit", False) or (flags["recrop"] and flags["early_exit"] is None):
        overrides["early_exit"] = None
    if getattr(args, "no_icp_finish", False):
        overrides["icp_finish"] = None
    if getattr(args, "no_base_trim", False):
        overrides["base_trim"] = None
    return get_options(preset, **overrides)


def _early_exit(args: argparse.Namespace) -> tuple[float, float] | None:
    given = getattr(args, "early_exit", None)
    return None if given is None else (given[0], given[1])


def catre_flags_given(args: argparse.Namespace) -> list[str]:
    """The CATRE-only flags given on the command line (refused with a baseline method)."""
    names = {"preset": "--preset", "fit_gate": "--fit-gate", "draws": "--draws", "rot_iters": "--rot-iters",
             "gate_init": "--gate-init", "precision": "--precision", "early_exit": "--early-exit",
             "icp_finish": "--icp-finish", "base_trim": "--base-trim"}  # fmt: skip
    given = [flag for k, flag in names.items() if getattr(args, k, None) is not None]
    given += [f for k, f in (("no_early_exit", "--no-early-exit"), ("no_icp_finish", "--no-icp-finish"),
                             ("no_base_trim", "--no-base-trim")) if getattr(args, k, False)]  # fmt: skip
    return given


def icp_options(args: argparse.Namespace) -> dict[str, object]:
    """:func:`catre.pipeline.make_refiner`'s ICP keyword arguments from :func:`add_icp_args`."""
    return {
        "icp_method": args.icp_method,
        "icp_direction": args.icp_direction,
        "icp_max_distance": args.icp_max_distance,
        "icp_max_iter": args.icp_max_iter,
    }


def print_refine_report(rep: RefineReport) -> None:
    """The end-of-run lines of ``catre refine``: counts, broken inputs, uncovered inputs, speed."""
    unit = rep.unit
    where = rep.out
    if rep.done == 0:
        print(f"nothing was refined: no {unit} could be used, no results written to {where}")
    elif rep.method == "none":
        print(f"copied the inits of {rep.done} {unit}s -> {where} (method none)")
    else:
        print(f"refined {rep.n_obj - rep.n_failed} of {rep.n_obj} objects in {rep.done} {unit}s -> {where} "
              f"with {rep.method}")  # fmt: skip
    if rep.failed:
        print(f"{len(rep.failed)} object(s) not refined, kept at their init (refine_ok=False):")
        for line in rep.failed[:10]:
            print(f"  {line}")
        if len(rep.failed) > 10:
            print(f"  ... and {len(rep.failed) - 10} more (refine_errors in the results files)")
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
    if rep.method != "none" and (rep.n_obj == 0 or not rep.t_refine > 0):  # no rate to report
        print("speed: n/a (nothing was refined)")
    elif rep.method != "none":
        rate = rep.objects_per_s
        per_s = rep.done / rep.wall if rep.wall > 0 else float("nan")
        net = f"{rep.iters} iterations, {rep.device}, {rep.precision}"
        how = net if rep.method == "catre" else rep.method
        print(
            f"speed: {rate:.1f} objects/s (observation + refinement, {how}); {per_s:.2f} {unit}s/s "
            "including file I/O"
        )
