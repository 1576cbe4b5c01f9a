#!/usr/bin/env python
"""The real-shape test of MODEL_CARD.md: held-out REAL275 instances, detector-like masks.

    python scripts/real_shape_eval.py [--out runs/real_shapes] [--scenes 100] [--ckpt PT]
        [--priors FILE] [--sets TAG ...] [--methods SHORT ...]

The six REAL275 training instances that ``configs/synth_cpu_masks.yaml`` leaves out of training
(one per category, read from that config) are placed on tables by the scene generator (every
object one of them), rendered with the depth-sensor model, and given SPD-profile initial poses
(seed 0) whose detection masks come from a mask profile of :mod:`catre.data.sim.masks`:

- ``maskrcnn``: a good detector (borders +-2 px, leakage onto the table up to 10 %, bleed, flying
  pixels, holes, some truncation);
- the leakage sweep: exact masks plus 0, 5, 10 and 20 % background (support-plane) pixels.

On each mask set, "no refinement", ICP (point-to-point, and with a uniform scale) and CATRE (one
point draw per iteration: plain, with the fit gate, the fit gate with the init competing, the
re-crop and the plane removal; the fit gate with 8 point draws as ``catre refine`` runs it, the
camera's rotation held after 2 iterations, and with every rotation iteration) run
through :func:`catre.pipeline.refine_dataset` on identical inputs (same masks, same sampled
points, same seeds). Reported: the NOCS protocol for every method and every CATRE iteration,
5°2cm / IoU75 / 2cm per class, and the relative size error per class before and after. Writes
OUT/real_shapes.md and OUT/real_shapes.json. Needs ``../shared/data/nocs`` (or --nocs DIR).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from catre.data.formats.nocs import read_frame
from catre.data.formats.results import read_raw_results
from catre.data.inits.perturb import perturb_dataset
from catre.data.inits.sources import read_inits
from catre.data.pickles import load_pickle
from catre.data.priors import load_mean_shapes
from catre.data.sim.masks import mask_profile
from catre.data.sim.shapes import real_instance_shapes
from catre.data.sim.synth import SynthConfig, generate_dataset
from catre.eval.nocs import evaluate_nocs
from catre.eval.plots import evaluate_iterations
from catre.eval.pose import rotation_error_deg, translation_error_cm
from catre.geometry.symmetry import CATEGORIES, is_symmetric
from catre.model.pretrained import load_weights
from catre.pipeline import make_refiner, refine_dataset
from catre.train.config import load_config

KEYS = ("iou_25", "iou_50", "iou_75", "5deg_2cm", "5deg_5cm", "10deg_2cm", "10deg_5cm", "5deg", "2cm")
HEAD = ("IoU25", "IoU50", "IoU75", "5°2cm", "5°5cm", "10°2cm", "10°5cm", "5°", "2cm")
CLASS_KEYS = ("5deg_2cm", "iou_75", "2cm")


def size_errors(data: Path, results: Path) -> dict[str, list[float]]:
    """Per category, the relative size error ``mean_axis |s - s_gt| / s_gt`` of every prediction."""
    out: dict[str, list[float]] = {c: [] for c in CATEGORIES}
    for f in read_inits(results):
        gt = {o.inst_id: o for o in read_frame(data, f.frame_id).objects}
        for o in f.objects:
            g = gt.get(o.gt_inst_id) if o.gt_inst_id is not None else None
            if g is not None:
                out[g.category].append(float(np.mean(np.abs(o.s - g.size) / g.size)))
    return out


def fit_separation(data: Path, results: Path) -> dict[str, float]:
    """How well the fit score (``refine_fit``) tells good refinements (within 10° and 2 cm of the
    gt) from bad ones: the mean score of each group and the AUC (chance 0.5)."""
    good, bad = [], []
    for path in sorted(results.glob("results_*.pkl")):
        fit = np.asarray(load_pickle(path)["refine_fit"], np.float64)
        f = read_inits(path)[0]
        gt = {o.inst_id: o for o in read_frame(data, f.frame_id).objects}
        for o, score in zip(f.objects, fit, strict=True):
            g = gt.get(o.gt_inst_id) if o.gt_inst_id is not None else None
            if g is None or not np.isfinite(score):
                continue
            sym = is_symmetric(g.category, g.handle_visible)
            ok = rotation_error_deg(o.R, g.R, sym) <= 10 and translation_error_cm(o.t, g.t) <= 2
            (good if ok else bad).append(score)
    if not good or not bad:
        return {"n_good": len(good), "n_bad": len(bad)}
    g, b = np.asarray(good), np.asarray(bad)
    auc = float(np.mean(g[:, None] > b[None]) + 0.5 * np.mean(g[:, None] == b[None]))
    return {
        "n_good": len(g),
        "n_bad": len(b),
        "fit_good": float(g.mean()),
        "fit_bad": float(b.mean()),
        "auc": auc,
    }


def _row(name: str, summ: dict) -> str:
    return f"| {name} | " + " | ".join(f"{summ[k]:.1f}" for k in KEYS) + " |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/real_shapes")
    ap.add_argument("--scenes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=4242)
    ap.add_argument("--nocs", default="../shared/data/nocs", help="folder with real_train_spd.pkl")
    ap.add_argument("--ckpt", help="a catre checkpoint (default: the shipped weights)")
    ap.add_argument("--no-icp", action="store_true")
    ap.add_argument(
        "--priors",
        help="category priors instead of the bundled ones (catre refine --priors), e.g. "
        "scripts/build_priors.py --exclude <the held-out instances>",
    )
    ap.add_argument("--sets", nargs="+", metavar="TAG", help="only these mask sets (maskrcnn, leak_0, ...)")
    ap.add_argument(
        "--methods",
        nargs="+",
        metavar="SHORT",
        help="only these methods (none, icp, icp_scale, icp_plane, catre, catre_gate, catre_draws8, "
        "catre_draws8_allrot, catre_gate_init, ...)",
    )
    args = ap.parse_args()
    priors = load_mean_shapes(args.priors) if args.priors else None
    out = Path(args.out)
    model, entry = load_weights(ckpt=args.ckpt)
    nocs = Path(args.nocs)
    held_out = load_config("synth_cpu_masks").data.train.synth.exclude_models
    shapes = real_instance_shapes(nocs, held_out)
    data = out / "test"
    timings: dict[str, float] = {}
    if not (data / "intrinsics.json").is_file():
        tic = time.perf_counter()
        cfg = SynthConfig(user_models=tuple(shapes), user_model_prob=1.0)
        generate_dataset(data, args.scenes, seed=args.seed, config=cfg, workers=2)
        timings["synth_s"] = time.perf_counter() - tic

    clean = mask_profile("clean")
    mask_sets = {"maskrcnn": mask_profile("maskrcnn")}
    mask_sets.update({f"leak {int(100 * f)}%": clean.with_leak(f) for f in (0.0, 0.05, 0.1, 0.2)})
    methods: dict[str, tuple[str, dict, str]] = {"init (SPD profile)": ("none", {}, "none")}
    if not args.no_icp:
        methods["ICP point-to-point"] = ("icp", {"icp_method": "point"}, "icp")
        methods["ICP point-to-point + scale"] = ("icp", {"icp_method": "point-scale"}, "icp_scale")
        methods["ICP point-to-point, plane removed"] = (
            "icp", {"icp_method": "point", "remove_plane": True}, "icp_plane"
        )  # fmt: skip
    methods["CATRE"] = ("catre", {"fit_gate": False, "draws": 1, "rot_iters": {}}, "catre")
    methods["CATRE, fit gate"] = ("catre", {"fit_gate": True, "draws": 1, "rot_iters": {}}, "catre_gate")
    methods["CATRE, fit gate, 8 draws (catre refine's default)"] = (
        "catre", {"fit_gate": True, "draws": 8}, "catre_draws8"
    )  # fmt: skip
    methods["CATRE, fit gate, 8 draws, every rotation iteration"] = (
        "catre", {"fit_gate": True, "draws": 8, "rot_iters": {}}, "catre_draws8_allrot"
    )  # fmt: skip
    methods["CATRE, fit gate with the init"] = (
        "catre", {"fit_gate": True, "gate_init": True, "draws": 1, "rot_iters": {}}, "catre_gate_init"
    )  # fmt: skip
    methods["CATRE, re-crop each iteration"] = (
        "catre", {"recrop": True, "fit_gate": False, "draws": 1, "rot_iters": {}}, "catre_recrop"
    )  # fmt: skip
    methods["CATRE, plane removed"] = (
        "catre", {"remove_plane": True, "fit_gate": False, "draws": 1, "rot_iters": {}}, "catre_plane"
    )  # fmt: skip
    methods["CATRE, plane removed + re-crop"] = (
        "catre",
        {"remove_plane": True, "recrop": True, "fit_gate": False, "draws": 1, "rot_iters": {}},
        "catre_both",
    )

    if args.methods:
        methods = {k: v for k, v in methods.items() if v[2] in args.methods}
    if args.sets:
        mask_sets = {k: v for k, v in mask_sets.items() if k.replace(" ", "_").replace("%", "") in args.sets}
    report: dict = {"held_out": sorted(held_out), "scenes": args.scenes, "sets": {},
                    "priors": args.priors or "bundled"}  # fmt: skip
    md: list[str] = []
    for set_name, noise in mask_sets.items():
        tag = set_name.replace(" ", "_").replace("%", "")
        init = out / f"init_{tag}"
        perturb_dataset(data, "spd", init, seed=0, overwrite=True, mask_noise=noise, progress=False)
        table: dict[str, dict] = {}
        per_class: dict[str, dict] = {}
        sizes: dict[str, dict[str, list[float]]] = {"init": size_errors(data, init)}
        fit_sep: dict[str, float] = {}
        for name, (method, opts, short) in methods.items():
            path = out / f"{tag}_{short}"
            tic = time.perf_counter()
            policy = {"entry": entry} if method == "catre" else {}
            refiner = make_refiner(method, model, priors=priors, **policy, **opts)  # type: ignore[arg-type]
            refine_dataset(data, init, path, refiner, progress=False, overwrite=True)
            timings[f"{set_name} {name}_s"] = time.perf_counter() - tic
            raw = read_raw_results(path)
            if name.startswith("CATRE") and opts.get("recrop") is not True and not opts.get("remove_plane"):
                for k, rep in enumerate(evaluate_iterations(raw)):
                    if k:
                        table[f"{name} iteration {k}"] = rep.summary()  # "CATRE": no gate
                final = evaluate_nocs(raw)
                sizes[name] = size_errors(data, path)
                if name == "CATRE":
                    fit_sep = fit_separation(data, path)
            else:
                final = evaluate_nocs(raw)
                table[name] = final.summary()
            per_class[name] = {c: {k: final.summary()["per_class"][c][k] for k in CLASS_KEYS}
                               for c in CATEGORIES if c in final.summary().get("per_class", {})}  # fmt: skip
        report["sets"][set_name] = {
            "table": table,
            "per_class": per_class,
            "size_rel_err": sizes,
            "fit": fit_sep,
        }
        md += [f"### {set_name}", "", "| | " + " | ".join(HEAD) + " |", "|---|" + "---|" * len(HEAD)]
        md += [_row(n, s) for n, s in table.items()]
        md += ["", "Per class, 5°2cm / IoU75 / 2cm:", "", "| | " + " | ".join(CATEGORIES) + " |",
               "|---|" + "---|" * len(CATEGORIES)]  # fmt: skip
        for name, rows in per_class.items():
            cells = [
                "/".join(f"{rows[c][k]:.0f}" for k in CLASS_KEYS) if c in rows else "-" for c in CATEGORIES
            ]
            md.append(f"| {name} | " + " | ".join(cells) + " |")
        md += ["", "Relative size error, mean (median), %:", "", "| | " + " | ".join(CATEGORIES) + " |",
               "|---|" + "---|" * len(CATEGORIES)]  # fmt: skip
        for name, errs in sizes.items():
            cells = [
                f"{100 * np.mean(errs[c]):.1f} ({100 * np.median(errs[c]):.1f})" if errs[c] else "-"
                for c in CATEGORIES
            ]
            md.append(f"| {name} | " + " | ".join(cells) + " |")
        if "auc" in fit_sep:
            fs = fit_sep
            md += [
                "",
                f"Fit score of CATRE's poses: {100 * fs['fit_good']:.1f} % for the {fs['n_good']} within 10° "
                f"and 2 cm, {100 * fs['fit_bad']:.1f} % for the {fs['n_bad']} others (AUC {fs['auc']:.2f}).",
            ]
        md.append("")
        print("\n".join(md[-(len(table) + len(per_class) + len(sizes) + 14) :]))
    report["timings"] = timings
    text = "\n".join(md)
    (out / "real_shapes.md").write_text(text + "\n")
    (out / "real_shapes.json").write_text(json.dumps(report, indent=1, default=float))
    print(f"wrote {out / 'real_shapes.md'} and {out / 'real_shapes.json'}")


if __name__ == "__main__":
    main()
