#!/usr/bin/env python
"""Category-level robustness to leaking masks (issue #28, item 2, and item 3's fixed-point probe).

    python scripts/leak_probe.py [--out /tmp/leak] [--scenes 40] [--leak-kind {band,disk}]
        [--ring-cm CM] [--leaks 0 0.05 0.15] [--starts gt spd] [--presets fast refine]
        [--candidates none foot3 ...] [--start K] [--source {pool,draw}]
    python scripts/leak_probe.py --check-views 20 --candidates foot3 ...  # clean prior views
    python scripts/leak_probe.py --time 12 --candidates none loop foot3 ...  # cost per object
    python scripts/leak_probe.py --render OUT/TAG.json                       # tables again

The real-shape set of scripts/real_shape_eval.py (the six held-out REAL275 instances on
generated tables, seed 4242, here 40 scenes) with exact masks plus table (background) pixels
that make a share ``f`` (``--leaks``) of each mask:

- ``--leak-kind band``: the mask profiles' leakage (``mask_profile("clean").with_leak(f)``):
  the background pixels next to the object, nearest first (a band a few pixels wide);
- ``--leak-kind disk``: pixels drawn at random among the table points that the observation's
  ball keeps (0.6 x the box diagonal around the gt centre), with ``--ring-cm`` only those
  within that distance of the object's own points (table points at the object's base).

Two starts: ``gt``, the ground truth itself (zero-noise inits, size = gt size: does the refiner
stay there?), and ``spd``, SPD-profile inits (seed 0), as in the real-shape test. Every
candidate runs through :func:`catre.pipeline.refine_dataset` on identical inputs (same masks,
same sampled points, same seeds) with the shipped weights and a preset (``fast``, ``refine``).

A candidate is a step before every network iteration (from iteration ``--start`` on) that works
on the point cloud alone (no depth frame, no plane): it weights the object's observed points
against the current estimate (:class:`Rule`), drops the points of weight 0 from each N_o-point
draw and refills their slots from the object's whole observed cloud (``--source pool``; or from
the draw's own kept points), so a draw that loses nothing stays bit for bit what it was. The loop
around the network (early exit, point draws, rotation hold, fit gate on the untouched draw) is
the shipped one re-run step by step; ``--candidates loop`` (no step) reproduces ``catre.Refiner``
bit for bit.

Reported per start, leak and preset: every iteration's 5°2cm / 2cm / IoU75 (NOCS protocol), mean
over classes and per class, and the share of input points replaced; OUT/TAG.md and OUT/TAG.json.
``--time N`` times each candidate's refinement per object on the same recorded batches of N
frames (rounds interleaved, median), with the step's own share. ``--check-views N`` counts the
points each rule drops from clean views of the posed prior itself (must be none). Needs
``../shared/data/nocs`` (or --nocs DIR).
"""

from __future__ import annotations

import argparse
import json
import pickle
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from catre.checks import check_pose
from catre.data.depth import backproject_pixels
from catre.data.formats.nocs import read_frame
from catre.data.formats.results import decode_rle, encode_rle, read_raw_results
from catre.data.inits.perturb import perturb_dataset
from catre.data.inits.sources import PRED_INST_IDS_KEY, PRED_MASKS_RLE_KEY, object_seed, read_inits
from catre.data.pickles import load_pickle
from catre.data.priors import bundled_prior
from catre.data.sim.masks import mask_profile
from catre.data.sim.shapes import real_instance_shapes
from catre.data.sim.synth import SynthConfig, generate_dataset
from catre.eval.plots import evaluate_iterations
from catre.geometry.fit import fit_score
from catre.geometry.rotations import mean_rotation_torch, random_rotation
from catre.geometry.symmetry import CATEGORIES
from catre.model.catre import Pose
from catre.model.pretrained import load_weights
from catre.pipeline import refine_dataset
from catre.pipeline.refine import refine_inits
from catre.refiner import Refiner, get_options
from catre.refiner.frame import ObservedBatch
from catre.refiner.inputs import named_priors, prepare_prior
from catre.refiner.loop import converged, draw_clouds, gate
from catre.refiner.results import RefineResult
from catre.train.config import load_config

KEYS = ("5deg_2cm", "2cm", "iou_75")
DENSE = 1024  # the bundled priors' full resolution


@dataclass(frozen=True)
class Rule:
    """One weighting of the observed points against the current estimate ``x = R (s * p) + t``.

    ``kind``:
      - ``dist``: keep a point within ``max(k * median, floor * spacing)`` of the posed prior
        (median of the whole cloud's distances; spacing: the posed prior's median neighbour
        distance), drop the rest;
      - ``far``: drop the farthest ``k`` share of the cloud, but never a point within
        ``floor * spacing``;
      - ``soft``: weight ``min(1, (tau / d)^2)`` with the ``dist`` threshold ``tau``;
      - ``below``: drop points lower than the base, object-frame height ``< -s_y / 2 - m``;
      - ``box``: drop points outside the box grown by ``m`` on every side;
      - ``band``: drop points outside the box's footprint grown by ``m`` (x or z) in the base band
        (height ``< -s_y / 2 + margin * s_y``): where table points sit;
      - ``foot``: in the base band, drop points farther than ``max(k * |s|, floor_m)``, along the
        table (x, z), from the posed prior's own points of that band (its footprint);
    with ``m = max(margin * side, floor_m)`` metres. ``dense``: judged against the prior at full
    resolution (the bundled 1024 points) instead of the network's N_p points.
    """

    kind: str
    k: float = 3.0
    floor: float = 2.0
    margin: float = 0.1
    floor_m: float = 0.005
    dense: bool = False

    def weights(
        self,
        pts: np.ndarray,
        n_stats: int,
        prior: np.ndarray,
        dense: np.ndarray,
        R: np.ndarray,
        t: np.ndarray,
        s: np.ndarray,
    ) -> np.ndarray:
        """``(N,)`` weights in [0, 1] of ``pts (N, 3)``; spread statistics from ``pts[n_stats:]``;
        ``prior`` the network's points, ``dense`` the full-resolution ones (box side 1)."""
        pri = dense if self.dense else prior
        if self.kind in ("dist", "far", "soft"):
            placed = (pri * s) @ R.T + t
            tree = cKDTree(placed)
            spacing = float(np.median(tree.query(placed, k=2)[0][:, 1]))
            d = tree.query(pts)[0]
            ref = d[n_stats:]
            floor = self.floor * spacing
            if self.kind == "far":
                return (d <= max(float(np.quantile(ref, 1.0 - self.k)), floor)).astype(np.float64)
            tau = max(self.k * float(np.median(ref)), floor)
            if self.kind == "dist":
                return (d <= tau).astype(np.float64)
            return np.minimum(1.0, (tau / np.maximum(d, 1e-9)) ** 2)
        local = (pts - t) @ R  # object frame, metres (R^T (x - t))
        m = np.maximum(self.margin * s, self.floor_m)
        base = -s[1] / 2 + self.margin * s[1]
        if self.kind == "below":
            return (local[:, 1] >= -s[1] / 2 - m[1]).astype(np.float64)
        if self.kind == "box":
            return np.all(np.abs(local) <= s / 2 + m, axis=1).astype(np.float64)
        if self.kind == "band":
            out = (np.abs(local[:, 0]) > s[0] / 2 + m[0]) | (np.abs(local[:, 2]) > s[2] / 2 + m[2])
            return (~((local[:, 1] < base) & out)).astype(np.float64)
        if self.kind == "foot":
            own = pri * s
            foot = own[own[:, 1] < base][:, [0, 2]]
            if len(foot) < 3:
                return np.ones(len(pts))
            low = np.flatnonzero(local[:, 1] < base)
            w = np.ones(len(pts))
            d = cKDTree(foot).query(local[low][:, [0, 2]])[0]
            w[low[d > max(self.k * float(np.linalg.norm(s)), self.floor_m)]] = 0.0
            return w
        raise ValueError(f"unknown rule kind {self.kind!r}")


#: name -> the rules whose weights multiply (None: the shipped refiner, untouched; (): the
#: re-run loop without a step, which must reproduce it).
CANDIDATES: dict[str, tuple[Rule, ...] | None] = {
    "none": None,
    "loop": (),
    "dist2": (Rule("dist", k=2.0),),
    "dist3": (Rule("dist", k=3.0),),
    "far10": (Rule("far", k=0.10),),
    "far15": (Rule("far", k=0.15),),
    "soft2": (Rule("soft", k=2.0),),
    "soft3": (Rule("soft", k=3.0),),
    "below": (Rule("below", margin=0.02),),
    "box10": (Rule("box", margin=0.1),),
    "box20": (Rule("box", margin=0.2),),
    "band": (Rule("band", margin=0.1),),
    "dist3+below": (Rule("dist", k=3.0), Rule("below", margin=0.02)),
    "dist2+box20": (Rule("dist", k=2.0), Rule("box", margin=0.2)),
    "dist2d": (Rule("dist", k=2.0, dense=True),),
    "dist15d": (Rule("dist", k=1.5, dense=True),),
    "box5": (Rule("box", margin=0.05),),
    "band5": (Rule("band", margin=0.05),),
    "foot2": (Rule("foot", k=0.02, margin=0.1, dense=True),),
    "foot3": (Rule("foot", k=0.03, margin=0.1, dense=True),),
    "foot3b5": (Rule("foot", k=0.03, margin=0.05, dense=True),),
    "foot5": (Rule("foot", k=0.05, margin=0.1, dense=True),),
    "foot5b20": (Rule("foot", k=0.05, margin=0.2, dense=True),),
    "foot5+dist2d": (Rule("foot", k=0.05, margin=0.1, dense=True), Rule("dist", k=2.0, dense=True)),
}

#: the library's own base trim (``RefineOptions.base_trim``, refilled from each draw's kept points)
#: at these tolerances, run through the shipped refiner
LIBRARY: dict[str, float] = {"trim2": 0.02, "trim3": 0.03, "trim5": 0.05}


def step_object(
    rules: Sequence[Rule],
    draws: np.ndarray,
    pool: np.ndarray,
    prior: np.ndarray,
    dense: np.ndarray,
    pose: tuple[np.ndarray, np.ndarray, np.ndarray],
    rngs: Sequence[np.random.Generator],
    min_keep: float,
) -> tuple[np.ndarray, int]:
    """One object's draws ``(D, N_o, 3)`` after the step: a point of weight w is kept with
    probability w, the dropped slots are refilled from ``pool (N, 3)`` (its whole cloud) in
    proportion to the weights, draw ``j`` with ``rngs[j]``. Unchanged when the pool keeps less
    than ``min_keep`` of its weight (a pose too far off to judge the points by). Returns the draws
    and how many of their points were replaced."""
    D, n = draws.shape[:2]
    both = np.concatenate([draws.reshape(-1, 3), pool]).astype(np.float64)
    w = np.ones(len(both))
    for r in rules:
        w *= r.weights(both, D * n, prior.astype(np.float64), dense.astype(np.float64), *pose)
    wd, wp = w[: D * n].reshape(D, n), w[D * n :]
    if wp.sum() < min_keep * len(wp):
        return draws, 0
    out, replaced = draws.copy(), 0
    for j in range(D):
        keep = (wd[j] >= 1.0) | (rngs[j].random(n) < wd[j])
        if not keep.all():
            out[j, ~keep] = pool[rngs[j].choice(len(pool), int((~keep).sum()), p=wp / wp.sum())]
            replaced += int((~keep).sum())
    return out, replaced


class StepRefiner(Refiner):
    """``catre.Refiner`` with ``rules`` applied before every network iteration from iteration
    ``start`` (0: the first) on (None: the shipped path); times its refinements (``seconds``,
    ``objects``) and counts the replaced points."""

    def __init__(
        self,
        *args,
        rules: tuple[Rule, ...] | None = None,
        source: str = "pool",
        min_keep: float = 0.5,
        start: int = 0,
        **kwargs,
    ) -> None:
        super().__init__(*args, **kwargs)
        self.rules, self.source, self.min_keep, self.start = rules, source, min_keep, start
        self.seconds, self.objects, self.replaced, self.slots = 0.0, 0, 0, 0
        self.step_seconds = self.pool_seconds = 0.0  # the step itself; fetching the whole clouds

    def refine_observed(self, batch: ObservedBatch, iters: int) -> RefineResult:
        tic = time.perf_counter()
        out = super().refine_observed(batch, iters) if self.rules is None else self._stepped(batch, iters)
        self.seconds += time.perf_counter() - tic
        self.objects += len(batch.R)
        return out

    def _stepped(self, batch: ObservedBatch, iters: int) -> RefineResult:
        """The shipped loop (:func:`catre.refiner.loop.run_iterations`' step-wise path and the
        gate), one iteration at a time, with the step before each."""
        opts, dev = self.options, self.device
        R0, t0, s0, _ = check_pose(batch.R, batch.t, batch.s)
        B, D = len(R0), opts.draws
        obs = np.asarray(batch.points, np.float32)
        pri = self.prepare_prior(batch.prior, B)
        tic = time.perf_counter()
        names = named_priors(batch.categories, self.priors, None, self.seed)
        dense = prepare_prior(names, B, DENSE, self.seed) if self.rules else pri
        self.step_seconds += time.perf_counter() - tic
        tic = time.perf_counter()
        whole = D > 1 or self.source == "pool"
        pool = [np.asarray(c, np.float32) for c in batch.pool()] if whole and batch.pool else list(obs)
        self.pool_seconds += time.perf_counter() - tic
        draws = draw_clouds(obs, pool if D > 1 else [], D, self.seed)
        held_at = self._rot_until(batch.categories, iters, batch.first_iter)

        def tensor(x: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.asarray(x, np.float32), device=dev)

        cur = Pose(tensor(R0), tensor(t0), tensor(s0))
        pri_t = tensor(pri)
        hist = tuple(np.empty((iters, B, *shape), np.float32) for shape in ((3, 3), (3,), (3,)))
        ran = np.zeros(B, np.int64)
        active = np.arange(B)
        with torch.inference_mode():
            for k in range(iters):
                if len(active):
                    m = len(active)
                    R_np, t_np, s_np = (x.cpu().numpy().astype(np.float64) for x in cur)
                    o = np.empty((D, m, *obs.shape[1:]), np.float32)
                    tic = time.perf_counter()
                    for i, b in enumerate(active):
                        pose = (R_np[b], t_np[b], s_np[b])
                        rngs = [np.random.default_rng((self.seed, j, k)) for j in range(D)]  # per object
                        if k < self.start:
                            o[:, i] = draws[:, b]
                            continue
                        o[:, i], n_rep = step_object(
                            self.rules, draws[:, b], pool[b], pri[b], dense[b], pose, rngs, self.min_keep
                        )
                        self.replaced += n_rep
                        self.slots += D * obs.shape[1]
                    self.step_seconds += time.perf_counter() - tic
                    now = Pose(*(x[active] for x in cur))
                    tiled = Pose(*(x.repeat(D, *([1] * (x.ndim - 1))) for x in now))
                    out = self.iterate(tensor(o.reshape(D * m, *obs.shape[1:])), pri_t[active], tiled, 1)[0]
                    Rk, tk, sk = (x.float().reshape(D, m, *x.shape[1:]) for x in out)
                    R_new = mean_rotation_torch(Rk) if D > 1 else Rk[0]
                    if held_at is not None:
                        hold = torch.as_tensor(k >= held_at[active], device=dev)
                        R_new = torch.where(hold[:, None, None], now.R, R_new)
                    new = Pose(R_new, tk.mean(dim=0), sk.mean(dim=0))
                    ran[active] += 1
                    idx = torch.as_tensor(active, device=dev)
                    cur = Pose(*(x.index_put((idx,), y) for x, y in zip(cur, new, strict=True)))
                    if opts.early_exit is not None:
                        active = active[~converged(now, new, opts.early_exit).cpu().numpy()]
                for h, x in zip(hist, cur, strict=True):
                    h[k] = x.cpu().numpy()
        ks = range(iters) if opts.fit_gate else [iters - 1]
        fits = np.stack([fit_score(obs, pri, hist[0][k], hist[1][k], hist[2][k]) for k in ks])
        gated = np.asarray(batch.gate_init, bool) & opts.fit_gate & opts.gate_init
        *hist_out, fit = gate(
            fits, hist, (R0, t0, s0), lambda b: fit_score(obs[b], pri[b], R0[b], t0[b], s0[b]), gated
        )
        history = [tuple(h[k] for h in hist_out) for k in range(iters)]
        return RefineResult(*history[-1], history, fit, opts, ran)


def check_views(
    rules: dict[str, tuple[Rule, ...]], n_poses: int, seed: int, n_obs: int, n_prior: int
) -> dict[str, int]:
    """Points each candidate drops from clean views of the posed prior: the camera-facing half of
    the bundled 1024-point prior (its surface), ``n_obs`` of them as the draw, judged against the
    ``n_prior``-point prior the refiner uses, at random poses and sizes."""
    from catre.data.priors import resolve_prior

    rng = np.random.default_rng(seed)
    dropped = {name: 0 for name in rules}
    for c in CATEGORIES:
        dense = bundled_prior(c).astype(np.float64)
        pri = resolve_prior(c, n_prior)[0]
        for R in random_rotation(n_poses, rng=rng):
            s = rng.uniform(0.05, 0.3, 3)
            t = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.4, 1.2)])
            surf = (dense * s) @ R.T + t
            view = surf[(surf - t) @ (t / np.linalg.norm(t)) <= 0]  # the half facing the camera
            draw = view[rng.choice(len(view), n_obs, replace=len(view) < n_obs)]
            for name, rs in rules.items():
                rng0 = [np.random.default_rng(0)]
                _, n = step_object(rs, draw[None], view, pri, dense, (R, t, s), rng0, 0.0)
                dropped[name] += n
    return dropped


def time_candidates(
    model, entry, data: Path, init: Path, preset: str, names: Sequence[str], frames: int, rounds: int
) -> dict[str, float]:
    """Milliseconds per object in ``refine_observed`` (the observation's whole-cloud pool included)
    of each candidate on the same recorded batches of the first ``frames`` frames: the median over
    ``rounds`` rounds, the candidates interleaved in every round (a shared machine's load then
    weighs on all alike)."""
    batches: list[tuple[ObservedBatch, int]] = []

    class Recorder(Refiner):
        def refine_observed(self, batch: ObservedBatch, iters: int) -> RefineResult:
            batches.append((batch, iters))
            return super().refine_observed(batch, iters)

    rec = Recorder(model, get_options(preset), entry=entry)
    for f in read_inits(init)[:frames]:
        refine_inits(rec, f, read_frame(data, f.frame_id))
    refs = {
        n: StepRefiner(
            model, get_options(preset, base_trim=LIBRARY.get(n)), entry=entry, rules=CANDIDATES.get(n)
        )
        for n in names
    }
    n_obj = sum(len(b.R) for b, _ in batches)
    runs: dict[str, list[float]] = {n: [] for n in names}
    for r in range(rounds):
        for n in names[r % len(names) :] + names[: r % len(names)]:
            tic = time.perf_counter()
            for b, iters in batches:
                refs[n].refine_observed(b, iters)
            runs[n].append(1e3 * (time.perf_counter() - tic) / n_obj)
    out = {n: float(np.median(v)) for n, v in runs.items()}
    for n, ref in refs.items():  # the step's and the pool's own share, summed over the rounds
        out[f"{n} step"] = 1e3 * ref.step_seconds / (rounds * n_obj)
        out[f"{n} pool"] = 1e3 * ref.pool_seconds / (rounds * n_obj)
    return out


def build_data(out: Path, scenes: int, seed: int, nocs: Path) -> Path:
    """The real-shape scenes of scripts/real_shape_eval.py (generated once)."""
    data = out / "test"
    if (data / "intrinsics.json").is_file():
        return data
    shapes = real_instance_shapes(nocs, load_config("synth_cpu_masks").data.train.synth.exclude_models)
    cfg = SynthConfig(user_models=tuple(shapes), user_model_prob=1.0)
    generate_dataset(data, scenes, seed=seed, config=cfg, workers=2)
    return data


def leak_disk(data: Path, init: Path, frac: float, seed: int, ring: float = 0.0) -> None:
    """Give every init's (exact) mask table pixels so that they make ``frac`` of its pixels:
    drawn at random among the background pixels whose points lie in the ball that the
    observation keeps (radius 0.6 x the box diagonal around the gt centre), i.e. the table around
    the object's base, and with ``ring`` > 0 within ``ring`` metres of the object's own points;
    rewrites the ``results_*.pkl`` of ``init`` in place."""
    for path in sorted(init.glob("results_*.pkl")):
        res = load_pickle(path)
        frame = read_frame(data, res["image_path"])
        bg = frame.mask == 255
        bg_pts, bg_px = backproject_pixels(frame.depth, frame.intrinsics, bg, frame.depth_scale)
        gt = {o.inst_id: o for o in frame.objects}
        rles = list(res[PRED_MASKS_RLE_KEY])
        for i, gid in enumerate(res[PRED_INST_IDS_KEY]):
            if rles[i] is None or frac <= 0:
                continue
            o, m = gt[int(gid)], decode_rle(rles[i])
            near = np.flatnonzero(np.linalg.norm(bg_pts - o.t, axis=1) <= 0.6 * np.linalg.norm(o.size))
            own = backproject_pixels(frame.depth, frame.intrinsics, m, frame.depth_scale)[0]
            if ring > 0 and len(own):
                near = near[cKDTree(own).query(bg_pts[near])[0] <= ring]
            n_obj = len(own)
            n = min(round(frac / (1 - frac) * n_obj), len(near))
            rng = np.random.default_rng([*object_seed(seed, frame.frame_id, int(gid)), 2])
            v, u = bg_px[rng.choice(near, n, replace=False)].T
            m = m.copy()
            m[v, u] = True
            rles[i] = encode_rle(m)
        res[PRED_MASKS_RLE_KEY] = rles
        with open(path, "wb") as f:
            pickle.dump(res, f)


def curves(raw: list) -> dict:
    """Every iteration's KEYS, mean over classes and per class (index 0: the init)."""
    reps = [r.summary() for r in evaluate_iterations(raw)]
    out = {k: [float(r[k]) for r in reps] for k in KEYS}
    out["per_class"] = {
        c: {k: [float(r["per_class"][c][k]) for r in reps] for k in KEYS}
        for c in CATEGORIES
        if c in reps[0].get("per_class", {})
    }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="/tmp/leak", help="data, inits and results go here")
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--seed", type=int, default=4242, help="scene seed (real_shape_eval.py's)")
    ap.add_argument("--nocs", default="../shared/data/nocs", help="folder with real_train_spd.pkl")
    ap.add_argument("--leaks", type=float, nargs="+", default=[0.0, 0.05, 0.15])
    ap.add_argument(
        "--leak-kind",
        choices=("band", "disk"),
        default="band",
        help="band: the mask profile's (table pixels next to the object, nearest first); disk: table "
        "pixels at random in the observation's ball around the object's base",
    )
    ap.add_argument(
        "--ring-cm", type=float, default=0.0, help="disk: only table points this close to the object's own"
    )
    ap.add_argument("--starts", nargs="+", choices=("gt", "spd"), default=["gt", "spd"])
    ap.add_argument("--presets", nargs="+", default=["fast", "refine"])
    ap.add_argument("--candidates", nargs="+", default=["none", "foot3"], help=f"of {list(CANDIDATES)}")
    ap.add_argument(
        "--source",
        choices=("pool", "draw"),
        default="pool",
        help="refill from the whole observed cloud, or from the draw's own kept points",
    )
    ap.add_argument("--min-keep", type=float, default=0.5)
    ap.add_argument(
        "--start", type=int, default=0, help="first iteration (0-based) that the step runs before"
    )
    ap.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    ap.add_argument(
        "--check-views",
        type=int,
        default=0,
        metavar="N",
        help="only count the points each candidate drops on N clean prior views per class",
    )
    ap.add_argument("--tag", default="leak_probe", help="name of the report files")
    ap.add_argument(
        "--time",
        type=int,
        default=0,
        metavar="N",
        help="only time the candidates on the first N frames (SPD inits, the largest leak)",
    )
    ap.add_argument("--rounds", type=int, default=5, help="--time: rounds (median)")
    ap.add_argument("--render", metavar="JSON", help="only print the markdown tables of a written report")
    args = ap.parse_args()
    if args.render:
        print("\n".join(render(Path(args.render))))
        return
    if args.threads:
        torch.set_num_threads(args.threads)
    unknown = sorted(set(args.candidates) - set(CANDIDATES) - set(LIBRARY))
    if unknown:
        raise SystemExit(f"unknown candidates {unknown}; known: {list(CANDIDATES) + list(LIBRARY)}")
    model, entry = load_weights()
    if args.check_views:
        rules = {c: CANDIDATES[c] for c in args.candidates if CANDIDATES[c]}
        cfg = model.config
        print(json.dumps(check_views(rules, args.check_views, 0, cfg.n_obs, cfg.n_prior), indent=1))  # type: ignore[arg-type]
        return
    warm = np.random.default_rng(0).normal(0, 0.05, (64, 3)) + np.array([0, 0, 0.8])  # first calls are slow
    Refiner(model).refine(warm, "mug", np.eye(3), [0, 0, 0.8], [0.1, 0.1, 0.1])
    out = Path(args.out)
    data = build_data(out, args.scenes, args.seed, Path(args.nocs))
    if args.time:
        init = out / "init_time"
        perturb_dataset(
            data, "spd", init, seed=0, overwrite=True, mask_noise=mask_profile("clean"), progress=False
        )
        if args.leak_kind == "disk":
            leak_disk(data, init, max(args.leaks), seed=0, ring=args.ring_cm / 100)
        for preset in args.presets:
            ms = time_candidates(model, entry, data, init, preset, args.candidates, args.time, args.rounds)
            base = ms.get("none", float("nan"))
            for n in args.candidates:
                print(
                    f"{preset} {n}: {ms[n]:.1f} ms per object (x{ms[n] / base:.2f} of none), of which the "
                    f"step {ms[n + ' step']:.2f} and fetching the whole clouds {ms[n + ' pool']:.2f}"
                )
        return
    clean = mask_profile("clean")
    report: dict = {"scenes": args.scenes, "source": args.source, "runs": {}, "titles": {}}
    md: list[str] = []
    for start in args.starts:
        for leak in args.leaks:
            ring = args.leak_kind == "disk" and args.ring_cm > 0
            kind = args.leak_kind + (f"{args.ring_cm:g}cm" if ring else "")
            tag = f"{start}_{kind}{round(100 * leak)}"
            init = out / f"init_{tag}"
            profile, mult = ("gt-noise", 0.0) if start == "gt" else ("spd", 1.0)
            band = clean.with_leak(leak if args.leak_kind == "band" else 0.0)
            perturb_dataset(
                data, profile, init, seed=0, multiplier=mult, overwrite=True, mask_noise=band, progress=False
            )
            if args.leak_kind == "disk":
                leak_disk(data, init, leak, seed=0, ring=args.ring_cm / 100)
            for preset in args.presets:
                base_s = None
                rows = {}
                for name in args.candidates:
                    opts = get_options(preset, base_trim=LIBRARY.get(name))
                    ref = StepRefiner(
                        model,
                        opts,
                        entry=entry,
                        rules=CANDIDATES.get(name),
                        source=args.source,
                        min_keep=args.min_keep,
                        start=args.start,
                    )
                    path = out / f"{tag}_{preset}_{name}"
                    refine_dataset(data, init, path, ref, progress=False, overwrite=True)
                    per_obj = ref.seconds / max(ref.objects, 1)
                    base_s = per_obj if name == "none" else base_s
                    row = curves(read_raw_results(path))
                    row["ms_per_object"] = 1e3 * per_obj
                    row["time_ratio"] = per_obj / base_s if base_s else float("nan")
                    row["replaced_pct"] = 100 * ref.replaced / max(ref.slots, 1)
                    row["objects"] = ref.objects
                    rows[name] = row
                    print(
                        f"{tag} {preset} {name}: 5°2cm {row['5deg_2cm'][1:]} 2cm {row['2cm'][1:]} "
                        f"IoU75 {row['iou_75'][1:]} x{row['time_ratio']:.2f}",
                        flush=True,
                    )
                report["runs"][f"{tag}_{preset}"] = rows
                title = f"{start} start, {round(100 * leak)} % {kind} leak, preset {preset}"
                report["titles"][f"{tag}_{preset}"] = title
                md += table_md(title, rows)
                (out / f"{args.tag}.json").write_text(json.dumps(report, indent=1))
                (out / f"{args.tag}.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    print(f"wrote {out / (args.tag + '.md')} and {out / (args.tag + '.json')}")


def table_md(title: str, rows: dict) -> list[str]:
    """Mean over classes per iteration (the init first), then every iteration per class."""
    n = len(next(iter(rows.values()))["5deg_2cm"]) - 1
    head = " | ".join(["init"] + [f"it{k}" for k in range(1, n + 1)])
    md = [
        f"### {title}",
        "",
        "5°2cm / 2cm / IoU75, mean over classes; replaced: share of the network's input points the step",
        "replaced (all iterations):",
        "",
        f"| | {head} | replaced % |",
        "|---|" + "---|" * (n + 2),
    ]
    for name, r in rows.items():
        cells = " | ".join(
            f"{r['5deg_2cm'][k]:.1f} / {r['2cm'][k]:.1f} / {r['iou_75'][k]:.1f}" for k in range(n + 1)
        )
        md.append(f"| {name} | {cells} | {r['replaced_pct']:.1f} |")
    cats = [c for c in CATEGORIES if c in next(iter(rows.values()))["per_class"]]
    md += ["", "Per class, 5°2cm / 2cm / IoU75:", "", f"| | | {head} |", "|---|---|" + "---|" * (n + 1)]
    for name, r in rows.items():
        for c in cats:
            pc = r["per_class"][c]
            cells = " | ".join("/".join(f"{pc[key][k]:.0f}" for key in KEYS) for k in range(n + 1))
            md.append(f"| {name} | {c} | {cells} |")
    md.append("")
    return md


def render(path: Path) -> list[str]:
    """The markdown of a written JSON report."""
    report = json.loads(path.read_text())
    titles = report.get("titles", {})
    md: list[str] = []
    for key, rows in report["runs"].items():
        md += table_md(titles.get(key, key), rows)
    return md


if __name__ == "__main__":
    main()
