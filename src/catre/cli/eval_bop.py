"""``catre eval bop``: the BOP19 protocol on a BOP results CSV (wired into ``catre eval``).

``catre eval bop RESULTS.csv --data SPLIT_DIR --models MODELS_DIR [--json OUT] [--errors mssd mspd
vsd] [--per-object] [--targets TARGETS.json]`` calls :func:`catre.pipeline.evaluate_bop` and prints
AR_MSSD, AR_MSPD, AR_VSD and AR (fractions in [0, 1]; AR needs all three errors); ``--json``
writes them with the counts, ``null`` for what was not computed.
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

__all__ = ["add_bop_parser", "run_bop"]


def add_bop_parser(protocols: argparse._SubParsersAction) -> None:
    """Add ``bop`` to ``catre eval``'s protocol sub-parsers."""
    b = protocols.add_parser(
        "bop",
        help="BOP19 protocol (AR of VSD, MSSD, MSPD) on a BOP results CSV",
        description="The BOP19 protocol on a BOP19 results CSV (poses in millimetres): average recall "
        "of VSD, MSSD and MSPD and their mean AR, against the gt of a BOP split; with --add, ADD(-S).",
    )
    b.add_argument("results", help="BOP19 results CSV (scene_id,im_id,obj_id,score,R,t,time)")
    b.add_argument("--data", required=True, help="BOP split directory with the gt (e.g. lmo/test)")
    b.add_argument("--models", required=True, help="models directory (models_info.json, obj_XXXXXX.ply)")
    b.add_argument("--json", metavar="OUT", help="write AR_MSSD, AR_MSPD, AR_VSD, AR and counts as JSON")
    b.add_argument(
        "--errors",
        nargs="+",
        choices=("mssd", "mspd", "vsd"),
        default=["mssd", "mspd", "vsd"],
        help="pose errors to compute (default: all three; AR needs all three)",
    )
    b.add_argument("--per-object", action="store_true", help="add one row per obj_id")
    b.add_argument(
        "--add",
        action="store_true",
        help="also report ADD(-S): recall at 0.1 x diameter and the AUC for 0-10 cm (LM / YCB-V)",
    )
    b.add_argument("--no-ar", action="store_true", help="with --add: skip the BOP19 AR (no rendering)")
    b.add_argument("--targets", metavar="JSON", help="BOP targets file (e.g. test_targets_bop19.json)")
    b.add_argument(
        "--visib-min", type=float, default=0.1, help="without --targets: minimum visible fraction of a gt"
    )
    b.add_argument("--vsd-delta", type=float, default=15.0, help="VSD visibility tolerance, mm (ITODD: 5)")
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    b.set_defaults(func=run_bop)


def _fmt(v: float) -> str:
    return "n/a" if math.isnan(v) else f"{v:.4f}"


def _json_ready(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _json_ready(v) for k, v in x.items()}
    if isinstance(x, float) and math.isnan(x):
        return None  # not computed
    return x


def run_bop(args: argparse.Namespace) -> int:
    from catre.data.io import atomic_write_text, check_output_path
    from catre.pipeline import evaluate_add, evaluate_bop

    if args.json:
        inputs = {
            "RESULTS": args.results,
            "--data": args.data,
            "--models": args.models,
            "--targets": args.targets,
        }
        check_output_path(args.json, inputs, what="--json")

    if args.no_ar and not args.add:
        raise ValueError("--no-ar needs --add (there would be nothing to report)")
    if args.add and args.targets:
        raise ValueError("--add scores every gt with visib_fract >= --visib-min; it does not read --targets")
    out: dict[str, Any] = {}
    if args.add:
        a = evaluate_add(args.results, args.data, args.models, visib_min=args.visib_min,
                         progress=not args.no_progress)  # fmt: skip
        print(f"{'':>10} {'ADD(-S)<0.1d':>12} {'AUC 0-10cm':>10} {'median mm':>9} {'n_gt':>6} {'missing':>7}")
        rows = [("all", a.summary)]
        if args.per_object:
            rows += [(f"obj {o}", v) for o, v in a.per_object.items()]
        for name, v in rows:
            print(f"{name:>10} {v['add_01d']:>12.1f} {v['auc']:>10.1f} {v['median_mm']:>9.2f} "
                  f"{int(v['n_gt']):>6} {int(v['n_missing']):>7}")  # fmt: skip
        print("(ADD for objects without symmetries, ADD-S otherwise; recall and AUC in %)")
        out["add"] = {**a.summary, "per_object": {str(k): v for k, v in a.per_object.items()}}
    if not args.no_ar:
        rep = evaluate_bop(
            args.results,
            args.data,
            args.models,
            errors=args.errors,
            per_object=args.per_object,
            targets=args.targets,
            visib_min=args.visib_min,
            vsd_delta=args.vsd_delta,
            progress=not args.no_progress,
        )
        print(f"{'':>10} {'AR_MSSD':>8} {'AR_MSPD':>8} {'AR_VSD':>8} {'AR':>8} {'n_gt':>6}")
        for name, s in rep.rows:
            cells = " ".join(f"{_fmt(s[k]):>8}" for k in ("AR_MSSD", "AR_MSPD", "AR_VSD", "AR"))
            print(f"{name:>10} {cells} {s['n_gt']:>6}")
        print("(AR: average recall, a fraction in [0, 1]; n_gt: gt instances evaluated)")
        if rep.n_unused:
            print(f"{rep.n_unused} estimate(s) are for images outside the evaluation and were not used")
        out = {**rep.summary, **out}
    if args.json:
        atomic_write_text(args.json, json.dumps(_json_ready(out), indent=2, allow_nan=False) + "\n")
        print(f"wrote {args.json}")
    return 0
