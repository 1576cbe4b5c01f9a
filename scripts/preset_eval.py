#!/usr/bin/env python
"""Refine options side by side on identical inputs: accuracy, time and network iterations.

    python scripts/preset_eval.py [--out runs/preset_eval] [--scenes 40] [--sets TAG ...]
        [--variants NAME ...] [--nocs ../shared/data/nocs]

The sets (each built once under OUT, then reused):

Variants are ``catre``'s presets as they are (``refine``, ``fast``, ``paper``) or with overrides,
and ICP.

- ``heldout``: the held-out synthetic scenes of MODEL_CARD.md (``catre synth --seed 777``:
  procedural instances never seen in training), SPD-profile inits with detector-like masks
  (``catre perturb --profile spd --masks maskrcnn``);
- ``real_maskrcnn``, ``real_leak_0``, ``real_leak_5``, ``real_leak_10``, ``real_leak_20``: the
  real-shape test of ``scripts/real_shape_eval.py`` (the six held-out REAL275 training instances
  on generated tables, seed 4242), SPD-profile inits with the maskrcnn mask profile and with exact
  masks plus 0, 5, 10 and 20 % support-plane leakage. Needs ``../shared/data/nocs``.

Every variant (:data:`VARIANTS`: a method of :func:`catre.pipeline.make_refiner` with its preset
and overrides) refines every set through :func:`catre.pipeline.refine_dataset` with the same
masks, sampled points and seeds; the NOCS protocol scores it (5°2cm, IoU75). Time is the wall
time of ``refine_dataset`` (observation, network, fit gate, writing), and "iterations" the mean
network iterations per object (with ``early_exit`` fewer than 4). Writes OUT/preset_eval.md and
OUT/preset_eval.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from catre.bench import cpu_name
from catre.data.formats.results import read_raw_results
from catre.data.inits.perturb import perturb_dataset
from catre.data.sim.masks import mask_profile
from catre.data.sim.shapes import load_point_models, point_model_to_shape
from catre.data.sim.synth import SynthConfig, generate_dataset
from catre.eval.nocs import evaluate_nocs
from catre.model.pretrained import load_weights
from catre.pipeline import make_refiner, refine_dataset
from catre.train.config import load_config

#: name -> (method, preset, overrides)
VARIANTS: dict[str, tuple[str, str | None, dict[str, Any]]] = {
    "icp": ("icp", None, {"icp_method": "point"}),
    "paper": ("catre", "paper", {}),
    "refine_8draws": ("catre", "refine", {"draws": 8, "early_exit": None}),
    "refine_4draws": ("catre", "refine", {"draws": 4, "early_exit": None}),
    "refine_1draw": ("catre", "refine", {"draws": 1, "early_exit": None}),
    "refine_4draws_exit_3": ("catre", "refine", {"draws": 4, "early_exit": (3.0, 0.03)}),
    "refine_2draws_exit_3": ("catre", "refine", {"draws": 2, "early_exit": (3.0, 0.03)}),
    "refine_1draw_exit_1": ("catre", "refine", {"draws": 1, "early_exit": (1.0, 0.01)}),
    "refine_1draw_exit_2": ("catre", "refine", {"draws": 1, "early_exit": (2.0, 0.02)}),
    "refine_1draw_exit_3": ("catre", "refine", {"draws": 1, "early_exit": (3.0, 0.03)}),
    "refine_1draw_exit_5": ("catre", "refine", {"draws": 1, "early_exit": (5.0, 0.05)}),
    "refine": ("catre", "refine", {}),
    "fast": ("catre", "fast", {}),
    "refine_trim": ("catre", "refine", {"base_trim": 0.03}),
    "fast_trim": ("catre", "fast", {"base_trim": 0.03}),
    "refine_no_trim": ("catre", "refine", {"base_trim": None}),
    "fast_no_trim": ("catre", "fast", {"base_trim": None}),
    "fast_trim5": ("catre", "fast", {"base_trim": 0.05}),
}
for _k in (1, 2, 3):  # point-sampling seeds: how much of a difference the sampling alone makes
    VARIANTS[f"fast_seed{_k}"] = ("catre", "fast", {"seed": _k})
    VARIANTS[f"fast_trim_seed{_k}"] = ("catre", "fast", {"base_trim": 0.03, "seed": _k})
    VARIANTS[f"fast_trim5_seed{_k}"] = ("catre", "fast", {"base_trim": 0.05, "seed": _k})
SETS = ("heldout", "real_maskrcnn", "real_leak_0", "real_leak_5", "real_leak_10", "real_leak_20")


def build_set(out: Path, tag: str, scenes: int, nocs: Path) -> tuple[Path, Path]:
    """``(data, init)`` of one set, generated on first use."""
    if tag == "heldout":
        data = out / "heldout"
        if not (data / "intrinsics.json").is_file():
            generate_dataset(data, scenes, seed=777, workers=2)
        noise = mask_profile("maskrcnn")
    else:
        data = out / "real"
        if not (data / "intrinsics.json").is_file():
            held_out = set(load_config("synth_cpu_masks").data.train.synth.exclude_models)
            models = load_point_models(nocs / "real_train_spd.pkl", nocs / "abs_scale_real_train.pkl")
            shapes = tuple(point_model_to_shape(m) for m in models if m.name in held_out)
            cfg = SynthConfig(user_models=shapes, user_model_prob=1.0)
            generate_dataset(data, scenes, seed=4242, config=cfg, workers=2)
        kind = tag.removeprefix("real_")
        noise = (
            mask_profile("maskrcnn")
            if kind == "maskrcnn"
            else mask_profile("clean").with_leak(int(kind.removeprefix("leak_")) / 100)
        )
    init = out / f"init_{tag}"
    if not init.is_dir():
        perturb_dataset(data, "spd", init, seed=0, overwrite=True, mask_noise=noise, progress=False)
    return data, init


def counted(refiner: Any) -> dict[str, int]:
    """Counts the object-iterations the network runs (draws counted once)."""
    count = {"object_iters": 0}
    if not hasattr(refiner, "iterate"):
        return count
    inner, draws = refiner.iterate, refiner.options.draws

    def iterate(obs, prior, pose, iters=None):
        count["object_iters"] += obs.shape[0] * (iters or refiner.iters) // draws
        return inner(obs, prior, pose, iters)

    refiner.iterate = iterate
    return count


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/preset_eval")
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--sets", nargs="+", choices=SETS, default=list(SETS))
    ap.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    ap.add_argument("--nocs", default="../shared/data/nocs", help="folder with real_train_spd.pkl")
    args = ap.parse_args()
    out = Path(args.out)
    model, entry = load_weights()
    report: dict[str, Any] = {"cpu": cpu_name(), "scenes": args.scenes, "sets": {}}
    head = "| set | variant | objects | 5°2cm | IoU75 | time s | objects/s | iterations |"
    lines = [head, "|---" * 8 + "|"]
    for tag in args.sets:
        data, init = build_set(out, tag, args.scenes, Path(args.nocs))
        report["sets"][tag] = {}
        for name in args.variants:
            method, preset, overrides = VARIANTS[name]
            policy = {"entry": entry} if method == "catre" else {}
            refiner = make_refiner(method, model, preset, **policy, **overrides)  # type: ignore[arg-type]
            count = counted(refiner)
            tic = time.perf_counter()
            rep = refine_dataset(data, init, out / f"{tag}_{name}", refiner, progress=False, overwrite=True)
            wall = time.perf_counter() - tic
            summ = evaluate_nocs(read_raw_results(out / f"{tag}_{name}")).summary()
            n = rep.n_obj
            its = count["object_iters"] / max(n, 1) if method == "catre" else float("nan")
            row = {"objects": n, "5deg_2cm": summ["5deg_2cm"], "iou_75": summ["iou_75"], "time_s": wall,
                   "objects_per_s": n / wall, "iterations": its}  # fmt: skip
            report["sets"][tag][name] = row
            line = (f"| {tag} | {name} | {n} | {row['5deg_2cm']:.1f} | {row['iou_75']:.1f} | {wall:.1f} | "
                    f"{n / wall:.1f} | {its:.2f} |")  # fmt: skip
            print(line, flush=True)
            lines.append(line)
    out.mkdir(parents=True, exist_ok=True)
    (out / "preset_eval.md").write_text(f"CPU: {report['cpu']}\n\n" + "\n".join(lines) + "\n")
    (out / "preset_eval.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {out / 'preset_eval.md'}")


if __name__ == "__main__":
    main()
