#!/usr/bin/env python
"""The instance-level ICP finish (``RefineOptions.icp_finish``): its threshold chosen on a
validation split, then CATRE with and without it against ICP alone on held-out test sets
(docs/experiments/instance_level.md, "ICP finish").

    python scripts/icp_finish_eval.py [--out runs/icp_finish] [--val-scenes 40] [--scenes 30]
        [--thresholds 0.05 0.1 0.15 0.2 0.3] [--ar] [--nocs ../shared/data/nocs]

Sets (BOP layout, two views per scene, ``mask_det`` detector-like masks, PoseCNN-like inits,
every method on the same observed points):

- ``val``: procedural objects, seed 7102; the finish's cut-off and ICP alone's are each chosen
  here (best ADD(-S) 0.1d, ties to the smaller cut-off);
- ``heldout``: procedural objects never seen in training, seed 7001 (scripts/instance_eval.py's);
- ``real``: the six REAL275 instances that training leaves out (configs/synth_cpu_instance.yaml),
  seed 7201.

Rows: the init; rigid point-to-point ICP alone (each object's model points, the cut-off chosen on
``val``); CATRE (the shipped catre_instance, preset ``fast``) without the finish; CATRE with it.
Reported: ADD(-S) 0.1d, AUC of ADD(-S) 0-10 cm, (with ``--ar``) the BOP19 AR, objects/s of the
refinement, and how many objects the finish moved. Writes OUT/icp_finish.md and .json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from catre.data.inits.perturb import perturb_bop
from catre.data.sim.shapes import real_instance_shapes
from catre.data.sim.synth import SynthConfig, generate_dataset
from catre.model import load_pretrained
from catre.pipeline import evaluate_add, evaluate_bop, make_refiner, refine_bop
from catre.train.config import load_config

SEEDS = {"val": 7102, "heldout": 7001, "real": 7201}


def _make_set(root: Path, name: str, scenes: int, nocs: Path) -> tuple[Path, Path, Path]:
    """``(split, models, init CSV)`` of one set, generated once."""
    split, models = root / name / "test", root / name / "models"
    if not (models / "models_info.json").is_file():
        cfg = SynthConfig(frames_per_scene=2, layout="bop")
        if name == "real":
            held_out = load_config("synth_cpu_instance").data.train.synth.exclude_models
            shapes = real_instance_shapes(nocs, held_out)
            cfg = SynthConfig(
                frames_per_scene=2, layout="bop", user_models=tuple(shapes), user_model_prob=1.0
            )
        generate_dataset(root / name, scenes, seed=SEEDS[name], config=cfg, workers=2, progress=False)
    init = root / name / "init_posecnn.csv"
    if not init.is_file():
        perturb_bop(split, models, init, "posecnn", seed=0, progress=False)
    return split, models, init


def _run(
    split: Path, models: Path, init: Path, out: Path, method: str, ar: bool, **kw: object
) -> dict[str, object]:
    """Refine (unless ``method == "none"``) and score one row."""
    csv, row = init, {}
    if method != "none":
        ref = make_refiner(method, load_pretrained("catre_instance"), **kw)  # type: ignore[arg-type]
        tic = time.perf_counter()
        refine_bop(split, models, init, out, ref, masks="mask_det", progress=False, overwrite=True)
        sec = time.perf_counter() - tic
        info = json.loads((out / "refine_info.json").read_text())
        n = info["counts"]["objects_refined"]
        row["objects_per_s"] = n / sec
        finish = [o.get("icp_finish") for o in info["objects"] if o and o.get("icp_finish")]
        if finish:
            row["finish_kept"] = sum(bool(f["kept"]) for f in finish)
            row["finish_tried"] = len(finish)
        csv = out / "results.csv"
    row["add"] = evaluate_add(csv, split, models, progress=False).summary
    if ar:
        row["ar"] = evaluate_bop(csv, split, models, progress=False).summary
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/icp_finish")
    ap.add_argument("--val-scenes", type=int, default=40)
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--thresholds", type=float, nargs="+", default=[0.05, 0.1, 0.15, 0.2, 0.3])
    ap.add_argument("--ar", action="store_true", help="also the BOP19 AR (renders VSD; slower)")
    ap.add_argument("--nocs", default="../shared/data/nocs", help="the REAL275 instance point clouds")
    args = ap.parse_args()
    out, nocs = Path(args.out), Path(args.nocs)
    results: dict[str, dict] = {"val": {}}

    split, models, init = _make_set(out, "val", args.val_scenes, nocs)
    for th in args.thresholds:
        results["val"][f"finish {th}"] = _run(split, models, init, out / "val_finish", "catre",
                                              False, options="fast", icp_finish=th)  # fmt: skip
        results["val"][f"icp {th}"] = _run(split, models, init, out / "val_icp", "icp", False,
                                           icp_max_distance=th)  # fmt: skip

    def best(prefix: str) -> float:
        rows = {th: results["val"][f"{prefix} {th}"]["add"]["add_01d"] for th in args.thresholds}
        return max(sorted(rows), key=lambda th: rows[th])

    th_finish, th_icp = best("finish"), best("icp")
    results["chosen"] = {"icp_finish": th_finish, "icp_max_distance": th_icp}
    for name in ("heldout", "real"):
        split, models, init = _make_set(out, name, args.scenes, nocs)
        rows = {
            "init (PoseCNN-like)": ("none", {}),
            f"ICP point-to-point alone (cut-off {th_icp})": ("icp", {"icp_max_distance": th_icp}),
            "CATRE, fast, no finish": ("catre", {"options": "fast", "icp_finish": None}),
            f"CATRE, fast, ICP finish {th_finish}": ("catre", {"options": "fast", "icp_finish": th_finish}),
        }
        results[name] = {
            label: _run(split, models, init, out / f"{name}_{i}", method, args.ar, **kw)
            for i, (label, (method, kw)) in enumerate(rows.items())
        }

    lines = [f"ICP finish: cut-off {th_finish} of the box diagonal, ICP alone {th_icp} (chosen on val)", ""]
    lines += [
        "Validation (ADD(-S) 0.1d by cut-off):",
        "",
        "| cut-off | CATRE + finish | ICP alone |",
        "|---|---|---|",
    ]
    for th in args.thresholds:
        v = results["val"]
        lines.append(
            f"| {th} | {v[f'finish {th}']['add']['add_01d']:.1f} | {v[f'icp {th}']['add']['add_01d']:.1f} |"
        )
    for name in ("heldout", "real"):
        lines += [
            "",
            f"{name} ({int(next(iter(results[name].values()))['add']['n_gt'])} objects):",
            "",
            "| method | ADD(-S) 0.1d | AUC 0-10 cm | AR | objects/s | finish kept |",
            "|---|---|---|---|---|---|",
        ]
        for label, r in results[name].items():
            a, ar = r["add"], r.get("ar", {})
            kept = f"{r['finish_kept']}/{r['finish_tried']}" if "finish_kept" in r else "-"
            ops = f"{r['objects_per_s']:.1f}" if "objects_per_s" in r else "-"
            arv = f"{100 * ar['AR']:.1f}" if "AR" in ar else "-"
            lines.append(f"| {label} | {a['add_01d']:.1f} | {a['auc']:.1f} | {arv} | {ops} | {kept} |")
    text = "\n".join(lines) + "\n"
    (out / "icp_finish.md").write_text(text)
    (out / "icp_finish.json").write_text(json.dumps(results, indent=2, default=float) + "\n")
    print(text)


if __name__ == "__main__":
    main()
