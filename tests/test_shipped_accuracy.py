"""Accuracy of the shipped weights on a small fixed synthetic set: a real drop fails CI.

The sets (every input seeded, every step a library call, so every number is exact and the same
on every run):

- category level (``catre_synth_256``, the configurations of :data:`PRESETS`): the first 9 scenes
  of the README's quick-start set (``catre synth --seed 777``: the same frames), 32 objects
  (bottle 6, bowl 7, camera 6, can 7, laptop 4, mug 2), SPD-like inits with detector-like masks
  (``catre perturb --profile spd --masks maskrcnn``), refined by
  :func:`catre.pipeline.refine_dataset` and scored with :func:`catre.eval.nocs.evaluate_nocs`
  (the NOCS protocol's mAP over the six classes): 5°2cm and IoU75;
- instance level (``catre_instance``, :data:`INSTANCE_OPTIONS`: its preset with and without the
  ICP finish): the first 4 scenes x 2 views of
  the README's BOP set (``catre synth --format bop --frames 2 --seed 7001``, 40 scenes there and
  in ``scripts/instance_eval.py``), 26 estimates of 13 objects, PoseCNN-like inits
  (``catre perturb --format bop --profile posecnn``), :func:`catre.pipeline.refine_bop` on the
  detector-like ``mask_det`` masks, scored with :func:`catre.pipeline.evaluate_add`: ADD(-S) 0.1d
  and the AUC of ADD(-S) over 0-10 cm.

The inits themselves (``make_refiner("none")`` / the init CSV) are scored too: they pin the set
(a changed generator or profile fails ``test_*_set_is_the_measured_one``: re-measure), and every
configuration has to beat them by :data:`MIN_GAIN` points.

Thresholds: each configuration must reach its value measured on this set (:data:`MEASURED`)
minus :data:`MARGIN`: 2 points for the APs and the ADD(-S) recall, so any drop of more than 2
points fails (a 3-point drop always). One object of this set is worth 3.8 points of ADD(-S) and
about 1.5-8 points of a class-averaged AP (1/6 of its class's AP step: at most 1/7 for a bowl or
can, 1/2 for a mug, less for a low-scored detection), so almost every single lost object fails
too. The AUC, which moves continuously, gets 1 point (1 mm more mean ADD(-S) error, or one
object 26 mm worse). A margin below one object is safe because the outputs are reproducible to
the last decision: the numbers are identical with 1 and 2 torch threads, on the library before
and after the refiner became a package, and with every weight scaled by 1 + 1e-6 noise (a proxy
for float differences between CPUs and libraries). Changes of the network's arithmetic well
beyond that (noise of 1e-4 to 3e-3, the order of bf16's rounding) move single borderline
objects, either way (the fast preset's 5°2cm - 1.7, still passing; the paper's IoU75 + 2.5),
and then call for a re-measure; noise of 1e-2 fails the paper's 5°2cm (- 4.2) and the gated
presets' IoU75 (- 6.4).

What ~30 objects cannot resolve is a *small average* drop: a change that costs 3 points on a
large test set moves about one object in thirty, which may or may not fall on this set. The test
reliably catches broken or swapped weights, a broken refiner path or preset and large
regressions; the held-out numbers of MODEL_CARD.md remain the measure of small ones.

Cost: ``catre refine``'s default, the ``"refine"`` preset, averages 4 point draws per iteration
(the prior encoded once for the 4), about 3x the network's work of one draw; it is guarded as it
runs (on this set it measures what 1 draw measures). ``tests/test_draws.py`` covers the draws.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from catre import CATRE
from catre.data.formats.results import read_raw_results
from catre.data.inits.perturb import perturb_bop, perturb_dataset
from catre.data.sim.synth import SynthConfig, generate_dataset
from catre.eval.nocs import evaluate_nocs
from catre.model.pretrained import get_entry, load_pretrained
from catre.pipeline import evaluate_add, make_refiner, refine_bop, refine_dataset

pytestmark = pytest.mark.slow  # still part of the README's (and CI's) `python -m pytest -q`

CATEGORY_WEIGHTS = "catre_synth_256"
INSTANCE_WEIGHTS = "catre_instance"

#: The category-level presets guarded (:data:`catre.refiner.PRESETS`) with the shipped weights'
#: registry entry (its camera hold) and the overrides given here.
#: Every preset runs in fp32 here: ``precision="auto"`` (the gated presets') picks bf16 on CPUs
#: with native bf16, whose rounding moves borderline objects (module doc); bf16's agreement with
#: fp32 is tests/test_refiner.py's.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},  # the reference's refinement (fp32 itself)
    "refine": {"precision": "fp32"},  # catre refine's preset: fit gate, 4 draws, the camera hold
    "fast": {"precision": "fp32"},  # catre.Refiner's and catre demo's: fit gate, early exit
}
#: The instance-level configurations guarded (:func:`_instance_refiner`): the entry's preset
#: (fast, with the ICP finish) and the same without the finish.
INSTANCE_OPTIONS: dict[str, dict[str, Any]] = {
    "instance": {"precision": "fp32"},
    "instance_no_finish": {"precision": "fp32", "icp_finish": None},
}

#: The sets: ``generate_dataset(out, n_scenes, seed, SynthConfig(**config))``, then the inits
#: ``perturb_dataset(data, **CATEGORY_INITS)`` / ``perturb_bop(split, models, **INSTANCE_INITS)``.
CATEGORY_SET: dict[str, Any] = {"n_scenes": 9, "seed": 777, "config": {}}
INSTANCE_SET: dict[str, Any] = {
    "n_scenes": 4,
    "seed": 7001,
    "config": {"frames_per_scene": 2, "layout": "bop"},
}
CATEGORY_INITS: dict[str, Any] = {"profile": "spd", "seed": 0, "mask_noise": "maskrcnn"}
INSTANCE_INITS: dict[str, Any] = {"profile": "posecnn", "seed": 0}
CATEGORY_METRICS = ("5deg_2cm", "iou_75")
INSTANCE_METRICS = ("add_01d", "auc")

#: Points (percent) below the measured value that still pass, per metric (module doc): a drop of
#: more than 2 points of an AP or the recall fails (nearly every lost object: 1.5-8 AP points, 3.8
#: ADD points), of more than 1 point of the AUC (1 mm of mean ADD(-S) error) too.
MARGIN: dict[str, float] = {"5deg_2cm": 2.0, "iou_75": 2.0, "add_01d": 2.0, "auc": 1.0}

#: Measured on the sets above (catre 3bc01aa and the working tree after it, torch 2.13.0 CPU, AMD
#: EPYC; the same with 1 and 2 threads and with the weights scaled by 1 + 1e-6 noise), percent;
#: threshold = measured - MARGIN. ``"none"`` and ``"instance_none"`` are the inits and ``n_gt`` the
#: objects scored: they pin the set.
MEASURED: dict[str, dict[str, float]] = {
    "none": {"5deg_2cm": 27.62, "iou_75": 56.62, "n_gt": 32},
    "paper": {"5deg_2cm": 58.90, "iou_75": 63.51},  # thresholds 56.90, 61.51
    "refine": {"5deg_2cm": 65.56, "iou_75": 82.25},  # 4 draws; thresholds 63.56, 80.25
    "fast": {"5deg_2cm": 65.56, "iou_75": 82.25},  # early exit (3 deg, 3 %); thresholds 63.56, 80.25
    "instance_none": {"add_01d": 73.08, "auc": 79.06, "n_gt": 26},
    "instance": {"add_01d": 92.31, "auc": 92.34},  # ICP finish; thresholds 90.31, 91.34
    "instance_no_finish": {"add_01d": 88.46, "auc": 86.28},  # thresholds 86.46, 85.28
}

#: Points every configuration gains over its inits at least, on every metric: a floor that holds
#: on any set of this kind (the smallest gain measured here: the paper's IoU75, + 6.9).
MIN_GAIN = 5.0


def _category_refiner(model: CATRE, name: str) -> Any:
    return make_refiner("catre", model, name, entry=get_entry(CATEGORY_WEIGHTS), **PRESETS[name])


def _instance_refiner(model: CATRE, name: str) -> Any:
    return make_refiner("catre", model, entry=get_entry(INSTANCE_WEIGHTS), **INSTANCE_OPTIONS[name])


def _nocs_scores(results: Path) -> dict[str, float]:
    raw = read_raw_results(results)
    s = evaluate_nocs(raw).summary()
    return {**{k: s[k] for k in CATEGORY_METRICS}, "n_gt": sum(len(d["gt_class_ids"]) for d in raw)}


def category_scores(root: Path, names: tuple[str, ...] = tuple(PRESETS)) -> dict[str, dict[str, float]]:
    """``{"none" | preset name: {metric: percent, "n_gt": objects}}`` of the category-level set,
    whose files go under ``root``."""
    data, init = root / "data", root / "init"
    cfg = SynthConfig(**CATEGORY_SET["config"])
    generate_dataset(data, CATEGORY_SET["n_scenes"], seed=CATEGORY_SET["seed"], config=cfg, workers=2,
                     progress=False)  # fmt: skip
    perturb_dataset(data, out=init, progress=False, **CATEGORY_INITS)
    model = load_pretrained(CATEGORY_WEIGHTS)
    out = {}
    for name in ("none", *names):
        ref = make_refiner("none") if name == "none" else _category_refiner(model, name)
        refine_dataset(data, init, root / name, ref, progress=False)
        out[name] = _nocs_scores(root / name)
    return out


def instance_scores(root: Path) -> dict[str, dict[str, float]]:
    """``{"instance_none" | "instance": {metric: percent, "n_gt": objects}}`` of the BOP set,
    whose files go under ``root``."""
    cfg = SynthConfig(**INSTANCE_SET["config"])
    generate_dataset(root, INSTANCE_SET["n_scenes"], seed=INSTANCE_SET["seed"], config=cfg, workers=2,
                     progress=False)  # fmt: skip
    split, models, init = root / "test", root / "models", root / "init.csv"
    perturb_bop(split, models, init, progress=False, **INSTANCE_INITS)
    model = load_pretrained(INSTANCE_WEIGHTS)
    csvs = {"instance_none": init}
    for name in INSTANCE_OPTIONS:
        refine_bop(split, models, init, root / name, _instance_refiner(model, name), masks="mask_det",
                   progress=False)  # fmt: skip
        csvs[name] = root / name / "results.csv"
    out = {}
    for name, csv in csvs.items():
        s = evaluate_add(csv, split, models, progress=False).summary
        out[name] = {k: s[k] for k in (*INSTANCE_METRICS, "n_gt")}
    return out


@pytest.fixture(scope="module")
def category(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, float]]:
    return category_scores(tmp_path_factory.mktemp("shipped_category"))


@pytest.fixture(scope="module")
def instance(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, float]]:
    return instance_scores(tmp_path_factory.mktemp("shipped_instance"))


def _check_set(got: dict[str, float], want: dict[str, float]) -> None:
    msg = f"the fixed set or its inits changed ({got}, measured {want}): re-measure MEASURED"
    assert got["n_gt"] == want["n_gt"], msg
    for k, v in want.items():
        assert got[k] == pytest.approx(v, abs=0.01), msg


def _check_accuracy(name: str, got: dict[str, float], init: dict[str, float], keys: tuple[str, ...]) -> None:
    for k in keys:
        want = MEASURED[name][k]
        floor = want - MARGIN[k]
        assert got[k] >= floor, f"{name} {k}: {got[k]:.2f} < {floor:.2f} (measured {want:.2f})"
        assert got[k] >= init[k] + MIN_GAIN, f"{name} {k}: {got[k]:.2f}, not {MIN_GAIN} over {init[k]:.2f}"


def test_category_set_is_the_measured_one(category: dict[str, dict[str, float]]) -> None:
    _check_set(category["none"], MEASURED["none"])


@pytest.mark.parametrize("name", list(PRESETS))
def test_category_accuracy(category: dict[str, dict[str, float]], name: str) -> None:
    _check_accuracy(name, category[name], category["none"], CATEGORY_METRICS)


def test_instance_set_is_the_measured_one(instance: dict[str, dict[str, float]]) -> None:
    _check_set(instance["instance_none"], MEASURED["instance_none"])


@pytest.mark.parametrize("name", list(INSTANCE_OPTIONS))
def test_instance_accuracy(instance: dict[str, dict[str, float]], name: str) -> None:
    _check_accuracy(name, instance[name], instance["instance_none"], INSTANCE_METRICS)
