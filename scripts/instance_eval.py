#!/usr/bin/env python
"""Reproduce the instance-level tables of MODEL_CARD.md with one command.

    python scripts/instance_eval.py [--out runs/instance_eval] [--fps PT] [--box PT]
        [--unseen CYL_PT BOX_PT] [--no-ar] [--no-icp] [--fit-gate] [--draws K]

Steps (the library calls behind ``catre synth --format bop``, ``catre perturb --format bop``,
``catre refine --format bop`` and ``catre eval bop --add``): a BOP-layout synthetic test split of
objects never seen in training (procedural shapes drawn with seed 7001, 40 scenes x 2 views),
PoseCNN-like initial poses (``--profile posecnn``), then "no refinement", point-to-plane ICP
against each object's CAD model (Open3D) and CATRE with the FPS prior (the shipped
``catre_instance`` or ``--fps``) and with the box-corner prior (``--box``, when given), all on the
same inputs (the same detector-like ``mask_det`` masks, the same sampled points, the same seeds),
scored with ADD(-S) (recall at 0.1 x diameter, AUC for 0-10 cm) and the BOP19 AR (VSD, MSSD,
MSPD). ``--unseen`` adds the unseen-category table: two box-prior models trained on cylinders
(bottle, can) and on boxes (camera, laptop), each scored (AUC of ADD(-S)) on the other group.
Writes OUT/instance_eval.md and OUT/instance_eval.json (``--unseen-only``: OUT/instance_eval_unseen.*).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from catre.data.inits.perturb import perturb_bop
from catre.data.sim.synth import SynthConfig, generate_dataset
from catre.model import load_checkpoint
from catre.model.pretrained import load_weights
from catre.pipeline import evaluate_add, evaluate_bop, make_refiner, refine_bop

GROUPS = {"cylinders": ("bottle", "can"), "boxes": ("camera", "laptop")}


def _categories(models: Path) -> dict[int, str]:
    raw = json.loads((models / "models_info.json").read_text())
    return {int(k): v.get("category", "") for k, v in raw.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/instance_eval")
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--seed", type=int, default=7001)
    ap.add_argument("--fps", help="FPS-prior checkpoint (default: the shipped catre_instance)")
    ap.add_argument("--box", help="box-prior checkpoint (catre train synth_cpu_instance_box; not shipped)")
    ap.add_argument("--unseen", nargs=2, metavar=("CYL_PT", "BOX_PT"),
                    help="box-prior models trained on cylinders only and on boxes only")  # fmt: skip
    ap.add_argument("--masks", nargs="+", default=["mask_det", "mask_visib"],
                    help="mask folders (default: mask_det, detector-like; mask_visib, exact)")  # fmt: skip
    ap.add_argument("--no-ar", action="store_true", help="skip the BOP19 AR (no VSD rendering)")
    ap.add_argument("--no-icp", action="store_true", help="skip the ICP baseline (no Open3D)")
    ap.add_argument("--unseen-only", action="store_true", help="with --unseen: that table only")
    ap.add_argument(
        "--fit-gate",
        action="store_true",
        help="add rows with the fit gate (catre.Refiner.fit_gate): FPS, box and the unseen-category models",
    )
    ap.add_argument(
        "--draws", type=int, default=1, help="add FPS-prior rows with the fit gate and K point draws"
    )
    args = ap.parse_args()
    out = Path(args.out)
    root = out / "bop_synth"
    split, models = root / "test", root / "models"
    tic = time.perf_counter()
    if not (models / "models_info.json").is_file():
        cfg = SynthConfig(frames_per_scene=2, layout="bop")
        generate_dataset(root, args.scenes, seed=args.seed, config=cfg, workers=2)
    init = out / "init_posecnn.csv"
    perturb_bop(split, models, init, "posecnn", seed=0, progress=False, overwrite=True)
    fps = load_weights(ckpt=args.fps, pretrained=None if args.fps else "catre_instance")[0]
    box = load_checkpoint(args.box)[0] if args.box else None
    runs: list[tuple[str, str, object, str, str, dict]] = [
        ("init (PoseCNN-like)", "none", fps, "instance", "", {})
    ]
    for masks in args.masks:
        tag = {"mask_det": "detector-like masks", "mask_visib": "exact masks"}.get(masks, masks)
        if not args.no_icp:
            runs.append(
                (
                    f"ICP point-to-plane (CAD model), {tag}",
                    "icp",
                    fps,
                    "instance",
                    masks,
                    {"icp_method": "plane"},
                )
            )
        if box is not None:
            runs.append(
                (f"CATRE box prior (8 corners), {tag}", "catre", box, "box", masks, {"fit_gate": False})
            )
            if args.fit_gate:
                runs.append(
                    (
                        f"CATRE box prior (8 corners), fit gate, {tag}",
                        "catre",
                        box,
                        "box",
                        masks,
                        {"fit_gate": True},
                    )
                )
        runs.append(
            (f"CATRE FPS prior (128 points), {tag}", "catre", fps, "instance", masks, {"fit_gate": False})
        )
        if args.fit_gate:
            runs.append((f"CATRE FPS prior (128 points), fit gate, {tag}", "catre", fps, "instance", masks,
                         {"fit_gate": True}))  # fmt: skip
        if args.draws > 1:
            runs.append((f"CATRE FPS prior (128 points), fit gate, {args.draws} draws, {tag}", "catre", fps,
                         "instance", masks, {"fit_gate": True, "draws": args.draws}))  # fmt: skip
    if args.unseen_only:
        if not args.unseen:
            raise SystemExit("--unseen-only needs --unseen CYL_PT BOX_PT")
        runs = runs[:1]
    cats = _categories(models)
    by_category = {c: [k for k, v in cats.items() if v == c] for c in sorted(set(cats.values()))}
    results: dict[str, dict] = {}
    for name, method, model, prior, masks, kw in runs:
        res = out / "".join(c if c.isalnum() else "_" for c in name)
        csv = init
        if method != "none":
            ref = make_refiner(method, model, **kw)  # type: ignore[arg-type]
            t0 = time.perf_counter()
            rep = refine_bop(split, models, init, res, ref, prior=prior, masks=masks,  # type: ignore[arg-type]
                             progress=False, overwrite=True)  # fmt: skip
            csv = res / "results.csv"
            print(f"{name}: {rep.done} images in {time.perf_counter() - t0:.0f} s")
        add = evaluate_add(csv, split, models, progress=False)
        row = {"add": add.summary, "per_object_add": {str(k): v for k, v in add.per_object.items()},
               "per_category_add": {c: add.summary_of(i) for c, i in by_category.items()
                                    if np.isin(i, add.obj_ids).any()}}  # fmt: skip
        if not args.no_ar and not args.unseen_only:
            row["ar"] = evaluate_bop(csv, split, models, progress=False).summary
        results[name] = row
        print(name, json.dumps({k: round(v, 2) for k, v in add.summary.items()}))

    lines = [
        f"Held-out synthetic objects (BOP layout, seed {args.seed}, {args.scenes} scenes x 2 views, "
        f"{int(results[runs[0][0]]['add']['n_gt'])} objects; PoseCNN-like init):",
        "",
        "| method | ADD(-S) 0.1d | AUC ADD(-S) 0-10 cm | median ADD(-S) mm "
        "| AR | AR_VSD | AR_MSSD | AR_MSPD |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        a, ar = r["add"], r.get("ar", {})
        cells = [f"{100 * ar[k]:.1f}" if k in ar else "-" for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD")]
        nums = f"{a['add_01d']:.1f} | {a['auc']:.1f} | {a['median_mm']:.1f}"
        lines.append(f"| {name} | {nums} | {' | '.join(cells)} |")
    lines += ["", "ADD(-S) 0.1d per category of the held-out objects:", "",
              "| method | " + " | ".join(sorted(set(cats.values()))) + " |",
              "|---|" + "---|" * len(set(cats.values()))]  # fmt: skip
    for name, r in results.items():
        per_cat = r["per_category_add"]
        cells = [f"{per_cat[c]['add_01d']:.1f}" if c in per_cat else "-" for c in sorted(set(cats.values()))]
        lines.append(f"| {name} | {' | '.join(cells)} |")

    if args.unseen:
        gates = [False, True] if args.fit_gate else [False]
        cols = ["trained on", "tested on", "init"] + ["refined, fit gate" if g else "refined" for g in gates]
        lines += ["", "Unseen category (box-corner prior; AUC of ADD(-S) 0-10 cm on the test group):", "",
                  "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]  # fmt: skip
        unseen = {}
        pairs = (("cylinders", "boxes"), ("boxes", "cylinders"))
        for (train_group, test_group), ckpt in zip(pairs, args.unseen, strict=True):
            ids = sorted(k for k, c in cats.items() if c in GROUPS[test_group])
            model = load_checkpoint(ckpt)[0]

            def auc(rep, ids=ids) -> float:
                return rep.summary_of(ids)["auc"]

            entry = {"init": auc(evaluate_add(init, split, models, progress=False))}
            for gate in gates:
                res = out / f"unseen_{train_group}_to_{test_group}{'_gate' if gate else ''}"
                refine_bop(split, models, init, res, make_refiner("catre", model, fit_gate=gate), prior="box",
                           masks=args.masks[0], progress=False, overwrite=True)  # fmt: skip
                entry["refined_fit_gate" if gate else "refined"] = auc(
                    evaluate_add(res / "results.csv", split, models, progress=False)
                )
            unseen[f"{train_group}->{test_group}"] = entry
            cells = " | ".join(f"{v:.1f}" for v in entry.values())
            lines.append(f"| {train_group} ({', '.join(GROUPS[train_group])}) | {test_group} "
                         f"({', '.join(GROUPS[test_group])}) | {cells} |")  # fmt: skip
        results["unseen"] = unseen
    lines.append("")
    lines.append(f"({time.perf_counter() - tic:.0f} s; `python scripts/instance_eval.py`)")
    text = "\n".join(lines) + "\n"
    stem = "instance_eval_unseen" if args.unseen_only else "instance_eval"
    (out / f"{stem}.md").write_text(text)
    (out / f"{stem}.json").write_text(json.dumps(results, indent=2, default=float) + "\n")
    print(text)


if __name__ == "__main__":
    main()
