"""Fit the detector-like init profiles of ``catre.data.inits.perturb`` to published REAL275 rows.

Usage (the sets used for the shipped parameters)::

    for s in 100 101 102 103; do catre synth --out /tmp/calib$s --scenes 200 --seed $s; done
    python scripts/calibrate_profiles.py --data /tmp/calib10{0,1,2,3} --seeds 0 1

Each set is scored on its own and the scores are averaged: the VOC-style AP of the NOCS protocol
reads higher on small sets (about 2 points on 200 frames compared with 400, and a set-to-set std
of 1-2 points on 200 frames), so the fit targets the expected score on a test set of the size of
the calibration sets. Use several sets of the size of the test set you will report on (the
model card's is 200 scenes); REAL275's test set has 2,754 frames.

For each profile the free parameters (good/bad rotation, translation and size stds, the bad
fraction) are fitted so that ``evaluate_nocs`` of the perturbed ground truth, averaged over the
perturbation seeds, matches the targets below (weighted least squares in percent points): a
coarse random search around the current parameters, then Nelder-Mead. The detector effects that
the metrics barely see (miss rate, ray factor, score noise, masks, handle flips) stay fixed, and
``error_spread`` too unless ``--fit-spread`` (used for NOCS, whose 5°2cm needs rotation and
translation accuracy to go together more than a two-part mixture gives).
Only the labels are read (no images), and evaluation is cheap, so a fit takes a few minutes.
Paste the printed ``NoiseProfile(...)`` into ``PROFILES`` in ``src/catre/data/inits/perturb.py``.
"""

from __future__ import annotations

import argparse
import math
import time
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import replace

import numpy as np
from scipy.optimize import minimize

from catre.data.formats import nocs
from catre.data.formats.results import ImageResult, result_to_dict
from catre.data.inits.perturb import PROFILES, NoiseProfile, perturb_objects
from catre.eval.nocs import evaluate_nocs

# (value, weight): DESIGN.md §6 rows (weight 1 on the numbers the profile must hit within 3 points,
# 0.3 on the rest of the row). DualPoseNet's 5° and 2cm are not published in the paper: chosen
# plausible values (5° a little above its 5°5cm as for SPD; 2cm from its 2cm / 5cm ratio, which
# its 10°2cm 50.0 / 10°5cm 66.8 put near 0.75, Lin et al. ICCV 2021 Table 1; those two are soft
# targets too).
TARGETS: dict[str, dict[str, tuple[float, float]]] = {
    "spd": {
        "iou_75": (27.0, 1.0),
        "5deg_2cm": (19.1, 1.0),
        "5deg": (23.8, 1.0),
        "2cm": (68.6, 1.0),
        "5deg_5cm": (21.2, 0.3),
        "10deg_2cm": (43.5, 0.3),
        "10deg_5cm": (54.0, 0.3),
    },
    "nocs": {
        "iou_75": (9.0, 1.0),
        "5deg_2cm": (7.3, 1.0),
        "5deg": (10.8, 1.0),
        "2cm": (37.8, 1.0),
        "5deg_5cm": (9.9, 0.3),
    },
    "dualposenet": {
        "iou_75": (31.4, 1.0),
        "5deg_2cm": (29.3, 1.0),
        "5deg_5cm": (35.9, 1.0),
        "5deg": (38.5, 1.0),
        "2cm": (66.0, 1.0),
        "10deg_2cm": (50.0, 0.3),
        "10deg_5cm": (66.8, 0.3),
    },
}


def load_annotations(*roots: str) -> list[list[tuple[str, list]]]:
    """One ``[(frame_id, gt objects)]`` list per NOCS-layout set (labels only). The frame ids get
    the set's index as a prefix, so that equal frame ids of two sets do not share draws."""
    return [
        [(f"set{i}/{fid}", nocs.read_annotations(root, fid)) for fid in nocs.list_frames(root)]
        for i, root in enumerate(roots)
    ]


def _one_seed(sets: list[list[tuple[str, list]]], profile: NoiseProfile, seed: int) -> dict[str, float]:
    """Mean over the sets of the summary of each set scored on its own (the AP of a set depends
    on its size, so this is the expected score on a test set of that size)."""
    runs = []
    for frames in sets:
        raw = []
        for fid, gt in frames:
            pred = perturb_objects(gt, profile, seed, fid)
            raw.append(result_to_dict(ImageResult(gt=gt, pred=pred, image_path=fid)))
        s = evaluate_nocs(raw).summary()
        runs.append({k: v for k, v in s.items() if k != "per_class"})
    return {k: float(np.mean([r[k] for r in runs])) for k in runs[0]}


_SETS: list[list[tuple[str, list]]] = []


def _init(sets: list[list[tuple[str, list]]]) -> None:
    _SETS[:] = sets


def _worker(args: tuple[NoiseProfile, int]) -> dict[str, float]:
    return _one_seed(_SETS, *args)


def evaluate_profile(
    sets: list[list[tuple[str, list]]], profile: NoiseProfile, seeds: list[int], pool: Executor | None = None
) -> dict[str, float]:
    """Mean ``evaluate_nocs`` summary (percent) of ``profile`` over the sets and the perturbation
    ``seeds`` (one process per seed with ``pool``, whose workers hold ``sets``)."""
    if pool is None:
        runs = [_one_seed(sets, profile, s) for s in seeds]
    else:
        runs = list(pool.map(_worker, [(profile, s) for s in seeds]))
    return {k: float(np.mean([r[k] for r in runs])) for k in runs[0]}


# Free parameters in an unconstrained space: logs of the good stds, log(bad / good - 1) for the
# bad ones (so the bad component is always the worse one) and the logit of the bad fraction.
def to_vector(p: NoiseProfile) -> np.ndarray:
    q = min(max(p.p_bad, 1e-3), 1 - 1e-3)
    x = []
    for good, bad in (p.rot_deg, p.trans_cm, p.size_rel):
        x += [math.log(good), math.log(max(bad / good - 1.0, 1e-3))]
    return np.array([*x, math.log(q / (1 - q)), p.error_spread])


def from_vector(base: NoiseProfile, x: np.ndarray) -> NoiseProfile:
    pairs = []
    for i in range(3):
        good = math.exp(float(np.clip(x[2 * i], -8, 6)))
        pairs.append((good, good * (1.0 + math.exp(float(np.clip(x[2 * i + 1], -8, 4))))))
    return replace(
        base,
        rot_deg=(pairs[0][0], min(pairs[0][1], 180.0)),
        trans_cm=pairs[1],
        size_rel=pairs[2],
        p_bad=float(1 / (1 + math.exp(-x[6]))),
        error_spread=abs(float(x[7])) if len(x) > 7 else base.error_spread,
    )


def loss(summary: dict, targets: dict[str, tuple[float, float]]) -> float:
    return sum(w * (summary[k] - v) ** 2 for k, (v, w) in targets.items())


def fit(
    name: str,
    frames: list,
    seeds: list[int],
    n_random: int,
    maxiter: int,
    rng: np.random.Generator,
    pool: Executor | None = None,
    fit_spread: bool = False,
) -> tuple[NoiseProfile, dict]:
    base = PROFILES[name]
    targets = TARGETS[name]
    cache: dict[bytes, float] = {}

    def f(x: np.ndarray) -> float:
        key = np.round(x, 6).tobytes()
        if key not in cache:
            cache[key] = loss(evaluate_profile(frames, from_vector(base, x), seeds, pool), targets)
        return cache[key]

    best_x = to_vector(base) if fit_spread else to_vector(base)[:7]
    best = f(best_x)
    for _ in range(n_random):  # coarse search: +-50 % (in log) around the current best
        x = best_x + rng.normal(scale=0.4, size=best_x.shape)
        v = f(x)
        if v < best:
            best, best_x = v, x
    res = minimize(
        f, best_x, method="Nelder-Mead", options={"maxiter": maxiter, "xatol": 1e-3, "fatol": 0.05}
    )
    prof = from_vector(base, res.x)
    return prof, evaluate_profile(frames, prof, seeds, pool)


def report(
    name: str, frames: list, args: argparse.Namespace, rng: np.random.Generator, pool: Executor
) -> None:
    """Fit (or with ``--check`` only evaluate) one profile and print the numbers and parameters."""
    t0 = time.perf_counter()
    if args.check:
        prof, got = PROFILES[name], evaluate_profile(frames, PROFILES[name], args.seeds, pool)
    else:
        prof, got = fit(name, frames, args.seeds, args.random, args.maxiter, rng, pool, args.fit_spread)
    print(f"\n{name} ({time.perf_counter() - t0:.0f} s):")
    for k, (v, w) in TARGETS[name].items():
        print(f"  {k:10s} target {v:5.1f}  got {got[k]:5.1f}  (weight {w})")
    print(f"  iou_25 {got['iou_25']:.1f}  iou_50 {got['iou_50']:.1f}")
    print(
        f"  NoiseProfile(name={prof.name!r}, miss_rate={prof.miss_rate}, p_bad={prof.p_bad:.3f}, "
        f"rot_deg=({prof.rot_deg[0]:.2f}, {prof.rot_deg[1]:.2f}), "
        f"trans_cm=({prof.trans_cm[0]:.3f}, {prof.trans_cm[1]:.3f}), ray_factor={prof.ray_factor}, "
        f"size_rel=({prof.size_rel[0]:.4f}, {prof.size_rel[1]:.4f}), error_spread={prof.error_spread:.3f})"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", nargs="+", required=True, help="calibration set(s) (catre synth output)")
    ap.add_argument("--profiles", nargs="+", default=list(TARGETS), choices=list(TARGETS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="perturbation seeds")
    ap.add_argument("--random", type=int, default=30, help="coarse random-search steps")
    ap.add_argument("--maxiter", type=int, default=250, help="Nelder-Mead iterations")
    ap.add_argument("--check", action="store_true", help="only evaluate the shipped parameters")
    ap.add_argument("--fit-spread", action="store_true", help="also fit error_spread (else kept)")
    args = ap.parse_args()
    frames = load_annotations(*args.data)
    n_img = [len(f) for f in frames]
    n_obj = sum(len(g) for f in frames for _, g in f)
    print(f"calibration sets {args.data}: {n_img} frames, {n_obj} objects; seeds {args.seeds}")
    rng = np.random.default_rng(0)
    with ProcessPoolExecutor(len(args.seeds), initializer=_init, initargs=(frames,)) as pool:
        for name in args.profiles:
            report(name, frames, args, rng, pool)


if __name__ == "__main__":
    main()
