"""``catre baseline``: removed; ``catre refine --method icp|none`` runs the baselines.

The command stays as a stub so that old scripts get one line naming the replacement (exit 2, no
traceback) instead of argparse's "invalid choice": ``catre refine --method icp`` (the ICP options
are ``--icp-method``, ``--icp-max-iter``, ``--icp-direction``, ``--icp-max-distance``; N_o is
``--n-points``) and ``catre refine --method none`` (``--data`` only for a JSON init's ground truth).
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["REPLACEMENT", "add_parser", "run"]

#: The command that replaces each former ``catre baseline`` kind, and what to know about it.
REPLACEMENT: dict[str, tuple[str, str]] = {
    "icp": (
        "catre refine --method icp --data DATA --init INIT --out OUT",
        "ICP options --icp-method, --icp-max-iter, --icp-direction, --icp-max-distance; --n-points, --seed",
    ),
    "none": ("catre refine --method none --init INIT --out OUT", "--data DATA for a JSON init's gt"),
}


def add_parser(sub: argparse._SubParsersAction) -> None:
    # no options and no -h: whatever follows reaches run() (main() lets this command take any)
    p = sub.add_parser("baseline", add_help=False, help="removed: use catre refine --method icp|none")
    p.set_defaults(func=run, takes_any_args=True)


def run(args: argparse.Namespace) -> int:
    """One line naming the replacement on stderr; exit status 2 (a usage error)."""
    rest = list(getattr(args, "extra_args", []))
    kinds = [rest[0]] if rest and rest[0] in REPLACEMENT else list(REPLACEMENT)
    use = " or ".join(f"`{REPLACEMENT[k][0]}` ({REPLACEMENT[k][1]})" for k in kinds)
    name = f"catre baseline {rest[0]}" if len(kinds) == 1 else "catre baseline"
    print(f"{name}: error: removed; use {use}", file=sys.stderr)
    return 2
