"""The ``catre`` command line: one sub-command per module in :mod:`catre.cli`."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from catre import __version__

# Each entry names a module in catre.cli that defines ``add_parser(subparsers)``;
# ``add_parser`` must set ``func`` (a callable taking the parsed args) via set_defaults.
# Modules are imported lazily so ``catre --help`` stays fast.
SUBCOMMANDS: tuple[str, ...] = (
    "demo",
    "convert_official",
    "export",
    "bench",
    "synth",
    "eval",
    "train",
    "perturb",
    "baseline",
    "refine",
    "track",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="catre",
        description="Category-level 9-DoF object pose refinement and tracking (CATRE).",
    )
    parser.add_argument("--version", action="version", version=f"catre {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(f"catre.cli.{name}")
        except ModuleNotFoundError as exc:  # a sub-command whose module is not written yet
            if exc.name == f"catre.cli.{name}":
                continue
            raise
        module.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra and not getattr(args, "takes_any_args", False):  # what parse_args() would say
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    args.extra_args = extra  # the removed commands' stubs name their replacement from them
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        result = args.func(args)
    except (ValueError, OSError) as exc:  # OSError: missing, existing, read-only or wrong-kind paths
        print(f"catre {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"catre {args.command}: interrupted{_resume_hint(args)}", file=sys.stderr)
        return 130  # 128 + SIGINT, as a shell reports it
    return int(result or 0)


def _resume_hint(args: argparse.Namespace) -> str:
    """How to continue an interrupted run, for the commands that can."""
    if args.command == "refine" and getattr(args, "format", "nocs") == "nocs":
        return "; the frames refined so far are kept: rerun with --resume to refine the rest"
    if args.command == "train":
        return "; rerun with --resume to continue from the last checkpoint in --out"
    if args.command == "synth":
        return "; rerun the same command to finish: the frames written so far are kept"
    return ""


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
