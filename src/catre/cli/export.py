"""``catre export``: one refinement iteration as a deployable graph (.pt2 or ONNX)."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import add_model_args, load_model


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="export one refinement iteration (torch.export .pt2 or ONNX)",
        description="Export one refinement iteration of a model (focalized clouds and the current pose "
        "in, the next pose out) with a dynamic batch dimension, as a torch.export program (.pt2) or ONNX.",
    )
    p.add_argument("--out", required=True, help="output file (.pt2 or .onnx)")
    p.add_argument("--format", choices=("pt2", "onnx"), default=None, help="default: from the suffix")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    add_model_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from catre.model.export import export_step

    fmt = args.format or ("onnx" if args.out.endswith(".onnx") else "pt2")
    for name in ("ckpt", "official"):
        given = getattr(args, name, None)
        if given and Path(given).resolve() == Path(args.out).resolve():
            raise ValueError(f"--out {args.out} is the --{name} input; write the export to another file")
    net = load_model(args)[0]
    path = export_step(net, args.out, fmt=fmt, overwrite=args.overwrite)
    print(
        f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB): inputs obs (B, {net.config.n_obs}, 3), "
        f"prior (B, {net.config.n_prior}, 3), R (B, 3, 3), t (B, 3), s (B, 3) -> R, t, s"
    )
    return 0
