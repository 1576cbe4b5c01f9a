"""``catre eval``: evaluate prediction files with a standard protocol.

``catre eval nocs RESULTS [--json OUT] [--per-class] [--markdown OUT] [--plot-dir DIR]
[--compare OTHER --labels A B]``: the NOCS protocol (:func:`catre.eval.nocs.evaluate_nocs`) on a
directory of ``results_*.pkl`` files or one pickle holding a dict or a list of dicts. Prints the
paper-style table; ``--json`` writes the summary in percent (with ``--compare``:
``{label: summary}``). A row that ``catre refine`` kept as an unusable init (``bad_init``, no pose)
counts as a detection that matches nothing, and a note says how many. ``--compare`` refuses two
sets that cover other frames, or that hold other ground truth for a frame id (another data set).

``catre eval bop RESULTS.csv --data SPLIT_DIR --models MODELS_DIR ...``: the BOP19 protocol
(AR of VSD, MSSD, MSPD) on a BOP results CSV; see :mod:`catre.cli.eval_bop`.

``catre eval tracking RESULTS [--json OUT] [--per-class] [--markdown OUT]``: tracking metrics
(mIoU, rotation / translation errors, 5°5cm; :mod:`catre.eval.tracking`) of a ``catre track``
output (or any per-frame results): each prediction is paired with its gt object by
``track_inst_ids`` -> ``gt_inst_ids`` when the files have them, else by class and nearest gt
translation (:func:`catre.eval.tracking.pair_tracking_results`). Prints ``overall`` (mean over
the categories) and ``all frames`` (pooled), ``--per-class`` one row per category; ``--json``
writes the same summary as ``catre track``'s ``tracking_metrics.json`` plus a ``pairing`` count.
A ``catre track`` folder whose ``tracking_metrics.json`` records frames that are gone now (a deleted
file, a killed re-run over it) is refused, naming them (:func:`catre.eval.tracking.check_track_run`);
one without it (an unfinished run) is scored with a warning that names the gaps in its numbering.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from .eval_bop import add_bop_parser

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval",
        help="evaluate predictions with a standard protocol",
        description="Evaluate predictions with a standard protocol: nocs (category-level mAP of "
        "results_*.pkl), tracking (catre track output) or bop (BOP19 AR of a results CSV).",
    )
    protocols = p.add_subparsers(dest="protocol", metavar="PROTOCOL")
    n = protocols.add_parser(
        "nocs",
        help="category-level NOCS protocol (REAL275 / CAMERA25 mAP)",
        description="The NOCS protocol on results_*.pkl files: average precision of 3D IoU and of rotation / "
        "translation thresholds (5°2cm, 10°5cm, ...) per class and their mean, with the corrected 3D IoU of "
        "CATRE's evaluator (--variant spd: SPD's).",
    )
    n.add_argument("results", help="directory of results_*.pkl files, or one pickle (dict or list)")
    n.add_argument("--json", metavar="OUT", help="write the summary (percent) as JSON")
    n.add_argument("--per-class", action="store_true", help="add one row per category to the table")
    n.add_argument("--markdown", metavar="OUT", help="write the table as markdown")
    n.add_argument("--plot-dir", metavar="DIR", help="write AP-curve PNGs (and the iteration table)")
    n.add_argument("--compare", metavar="OTHER", help="second results set (shown first, dashed)")
    n.add_argument("--labels", nargs=2, metavar=("A", "B"), help="labels of RESULTS and OTHER")
    n.add_argument(
        "--variant",
        choices=("catre", "spd"),
        default="catre",
        help="reference code to agree with (differs only in symmetric rotation-error edge cases)",
    )
    n.set_defaults(func=run)
    add_bop_parser(protocols)
    k = protocols.add_parser(
        "tracking",
        help="tracking mIoU / R / t errors / 5°5cm of catre track results",
        description="Tracking metrics of a catre track output (per-frame results_*.pkl): mIoU, rotation and "
        "translation errors and 5°5cm, per sequence and overall, each estimate paired with its gt instance.",
    )
    k.add_argument("results", help="catre track output directory (results_*.pkl), or one pickle")
    k.add_argument("--json", metavar="OUT", help="write the summary as JSON")
    k.add_argument("--per-class", action="store_true", help="add one row per category to the table")
    k.add_argument("--markdown", metavar="OUT", help="write the table as markdown")
    k.set_defaults(func=run_tracking)
    p.set_defaults(func=lambda args: _no_protocol(p))


def _no_protocol(p: argparse.ArgumentParser) -> int:
    p.print_help()
    return 2


def _json_ready(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _json_ready(v) for k, v in x.items()}
    if isinstance(x, float) and math.isnan(x):
        return None  # NaN is not JSON; the reference's NaN (a class without gt) becomes null
    return x


def _check_outputs(args: argparse.Namespace, inputs: dict[str, Any]) -> None:
    """Refuse a ``--json`` / ``--markdown`` / ``--plot-dir`` that is, lies in or holds an input."""
    from catre.data.io import check_output_path

    for flag in ("json", "markdown", "plot_dir"):
        value = getattr(args, flag, None)
        if value:
            check_output_path(value, inputs, what="--" + flag.replace("_", "-"))


def run(args: argparse.Namespace) -> int:
    from catre.data.formats.results import read_raw_results as load_raw_results
    from catre.data.inits.sources import missing_results
    from catre.data.io import atomic_write_text
    from catre.eval.nocs import check_comparable, evaluate_nocs
    from catre.eval.plots import ITER_RTS_KEY, evaluate_curves, iteration_table, plot_ap_curves
    from catre.eval.report import summaries_table

    if args.labels and not args.compare:
        raise ValueError("--labels needs --compare")
    _check_outputs(args, {"RESULTS": args.results, "--compare": args.compare})
    paths = [args.results] if not args.compare else [args.compare, args.results]
    if args.compare:
        labels = (
            list(reversed(args.labels)) if args.labels else [Path(args.compare).name, Path(args.results).name]
        )
    else:
        labels = [Path(args.results).name]
    sets = [load_raw_results(p) for p in paths]
    if args.compare:
        check_comparable(paths, sets)
    for p in paths:
        gap = missing_results(p)
        if gap is not None:
            init, n, missing = gap
            print(f"warning: {p} has no results for {len(missing)} of the {n} frames of {init} "
                  f"(e.g. {', '.join(missing[:3])}): an unfinished run? `catre refine --resume` "
                  "completes it; the scores below cover the frames present", file=sys.stderr)  # fmt: skip
    evaluate = evaluate_curves if args.plot_dir else evaluate_nocs
    reports = [evaluate(r, variant=args.variant) for r in sets]

    table = summaries_table(dict(zip(labels, reports, strict=True)), per_class=args.per_class, fmt="text")
    print(table, end="")
    print("(average precision, %; NOCS protocol with the corrected 3D IoU)")
    for lab, rep in zip(labels, reports, strict=True):
        if rep.n_unposed:
            print(f"note: {lab}: {rep.n_unposed} prediction(s) are inits that catre refine could not use "
                  "(refine_reasons bad_init: kept as given, no pose): each counts as a detection that "
                  "matches no gt")  # fmt: skip
    if args.markdown:
        md = summaries_table(dict(zip(labels, reports, strict=True)), per_class=args.per_class)
        print(f"wrote {atomic_write_text(args.markdown, md)}")
    if args.json:
        if args.compare:
            payload: Any = {lab: rep.summary() for lab, rep in zip(labels, reports, strict=True)}
        else:
            payload = reports[0].summary()
        text = json.dumps(_json_ready(payload), indent=2, allow_nan=False) + "\n"
        print(f"wrote {atomic_write_text(args.json, text)}")
    if args.plot_dir:
        out = Path(args.plot_dir)
        plot_ap_curves(reports, out / "ap_curves.png", labels=labels if args.compare else None)
        for lab, rep in zip(labels, reports, strict=True):
            if args.compare:
                plot_ap_curves(rep, out / f"ap_curves_{lab}.png", title=lab)
        for lab, res in zip(labels, sets, strict=True):
            if res and all(ITER_RTS_KEY in d for d in res):
                text = iteration_table(res, variant=args.variant)
                name = f"iterations_{lab}.md" if args.compare else "iterations.md"
                atomic_write_text(out / name, text)
                print(f"\naccuracy vs iteration ({lab}):\n{text}", end="")
        extra = " and iteration tables" if any(ITER_RTS_KEY in d for r in sets for d in r) else ""
        print(f"wrote the AP curves{extra} to {out}")
    return 0


def run_tracking(args: argparse.Namespace) -> int:
    """``catre eval tracking``: pair, evaluate, print the table, write JSON / markdown."""
    from catre.data.formats.results import read_raw_results as load_raw_results
    from catre.data.io import atomic_write_text
    from catre.eval.tracking import check_track_run, pair_tracking_results, tracking_table

    _check_outputs(args, {"RESULTS": args.results})
    raw = load_raw_results(args.results)
    # frames the run recorded but that are gone now refuse; an unfinished run is scored with a warning
    for msg in check_track_run(args.results, raw):
        print(f"warning: {msg}", file=sys.stderr)
    pairs = pair_tracking_results(raw)
    if not len(pairs):
        raise ValueError(f"{args.results}: no prediction could be paired with a gt object")
    rep = pairs.evaluate()
    print(tracking_table(rep, per_class=args.per_class), end="")
    if pairs.unpaired_pred:
        print(f"{len(pairs.unpaired_pred)} prediction(s) without a gt object (not evaluated), e.g.:")
        for msg in pairs.unpaired_pred[:10]:
            print(f"  {msg}")
    if args.markdown:
        md = tracking_table(rep, per_class=args.per_class, fmt="markdown")
        print(f"wrote {atomic_write_text(args.markdown, md)}")
    if args.json:
        payload = {**rep.summary(), "pairing": pairs.summary()}
        text = json.dumps(_json_ready(payload), indent=2, allow_nan=False) + "\n"
        print(f"wrote {atomic_write_text(args.json, text)}")
    return 0
