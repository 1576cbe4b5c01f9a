#!/usr/bin/env python
"""Time and check the tracker's camera-motion step (``catre.track.motion``) on synthetic sequences.

    python scripts/bench_motion.py DATA [--baseline DIR] [--repeats N] [--frames N]

For every scene of ``DATA`` (a ``catre synth --sequence`` root, with or without
``--moving-objects``) the frames go through :class:`~catre.track.motion.CameraMotion` as
``catre.Tracker`` feeds them (depth in metres), and every object seen in two consecutive frames
through :func:`~catre.track.motion.object_follows` (its previous points voxel-down-sampled as the
tracker stores them). Printed per implementation: ms per frame of ``CameraMotion.update``, ms per
call of ``object_follows`` and of the tracker's per-object ``voxel_downsample`` (each the mean
over frames of the best of ``--repeats`` passes), the estimate's error against the true camera
motion (rebuilt from the data set's seed with :mod:`catre.data.sim.synth`'s own camera path), the
share of trusted estimates and of objects that follow.

``--baseline DIR``: a directory with another ``motion.py`` and ``registration.py`` (e.g. ``git
show HEAD:src/catre/track/motion.py > DIR/motion.py``, the same for registration.py), timed in the
same passes, interleaved with the installed code, and compared with it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import types
from pathlib import Path
from typing import Any

import numpy as np

from catre.data.camera import Intrinsics
from catre.data.depth import as_mask, backproject_metres, depth_metres, intrinsics_params
from catre.data.formats.nocs import read_frame
from catre.data.sim import synth
from catre.geometry.rotations import geodesic_angle
from catre.pipeline.track import sequences


def _load_baseline(d: Path) -> tuple[types.ModuleType, types.ModuleType]:
    """``(registration, motion)`` modules from ``d``, the motion module importing that registration."""
    mods = []
    for name, file, swap in [
        ("catre.geometry._bench_registration", "registration.py", None),
        ("catre.track._bench_motion", "motion.py", "catre.geometry._bench_registration"),
    ]:
        src = (d / file).read_text()
        if swap is not None:
            src = src.replace("from ..geometry.registration import", f"from {swap} import")
        m = types.ModuleType(name)
        m.__package__ = name.rpartition(".")[0]
        m.__file__ = str(d / file)
        sys.modules[name] = m  # dataclasses look their module up
        exec(compile(src, str(d / file), "exec"), m.__dict__)
        mods.append(m)
    return mods[0], mods[1]


def _true_motions(root: Path, scene: str, frames: list[int]) -> dict[int, np.ndarray]:
    """``{frame: (4, 4)}`` true camera motion from the frame before, from synth's camera path."""
    job = json.loads((root / "synth_job.json").read_text())
    cfg = synth.SynthConfig(
        intrinsics=Intrinsics(**job["intrinsics"]),
        frames_per_scene=job["frames_per_scene"],
        min_objects=job["min_objects"],
        max_objects=job["max_objects"],
        sequence=True,
        moving_objects=job["moving_objects"],
        fps=job["fps"],
    )
    k = int(scene.rpartition("_")[2])
    base = synth.make_scene(job["seed"], k, cfg)

    def T_cw(f: int) -> np.ndarray:
        sc = synth._moved_scene(base, f, job["seed"], cfg) if cfg.moving_objects else base
        R_wc, eye = synth._sequence_camera(sc, cfg, f, job["seed"])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R_wc.T, -R_wc.T @ eye
        return T

    return {f: T_cw(f) @ np.linalg.inv(T_cw(f - 1)) for f in frames}


_CORNERS = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])


def _regret(frames: list[dict[str, Any]], r: dict[str, Any]) -> tuple[float, float]:
    """Mean extra init error (mm, box corners) of object_follows' choices over the better of
    moving an object by the estimate and leaving it, and the share of clear cases (the two
    differ by more than 1 mm) it chose right."""
    extra, right = [], []
    for (j, k), f in r["decision"].items():
        a, b = frames[j - 1]["box"].get(k), frames[j]["box"].get(k)
        if a is None or b is None:
            continue
        T = r["est"][j].T
        e_moved = np.linalg.norm(a @ T[:3, :3].T + T[:3, 3] - b, axis=1).mean()
        e_still = np.linalg.norm(a - b, axis=1).mean()
        extra.append((e_moved if f else e_still) - min(e_moved, e_still))
        if abs(e_moved - e_still) > 1e-3:
            right.append(f == (e_moved < e_still))
    return 1e3 * float(np.mean(extra)), float(np.mean(right)) if right else np.nan


def _err(T: np.ndarray, G: np.ndarray) -> tuple[float, float]:
    return float(np.degrees(geodesic_angle(T[:3, :3], G[:3, :3]))), float(np.linalg.norm(T[:3, 3] - G[:3, 3]))


def _timed(out: dict[str, Any], key: Any, per: int, f: Any, *args: Any) -> Any:
    """``f(*args)``, keeping the best wall and process (CPU) seconds per ``per`` items under ``key``."""
    t, c = time.perf_counter(), time.process_time()
    res = f(*args)
    wall, cpu = (time.perf_counter() - t) / per, (time.process_time() - c) / per
    w0, c0 = out.get(key, (np.inf, np.inf))
    out[key] = (min(w0, wall), min(c0, cpu))
    return res


def _pass(reg: Any, mot: Any, frames: list[dict[str, Any]], out: dict[str, Any]) -> None:
    cm = mot.CameraMotion()
    prev = None

    def stored(seen: dict[int, np.ndarray]) -> dict[int, np.ndarray]:  # as the tracker keeps them
        return {k: reg.voxel_downsample(p, mot.OBJECT_VOXEL) for k, p in seen.items()}

    for j, fr in enumerate(frames):
        est = _timed(out["update"], j, 1, cm.update, fr["no"], fr["z"], fr["K"])
        pts = _timed(out["voxel"], j, max(len(fr["seen"]), 1), stored, fr["seen"])
        if est is not None:
            out["est"][j] = est
            if est.ok and prev is not None:
                for k, p in prev.items():
                    if k in fr["seen"]:
                        f = _timed(out["follows"], (j, k), 1, mot.object_follows, p, fr["seen"][k], est.T)
                        out["decision"][(j, k)] = f
        prev = pts


def _ms(d: dict[Any, tuple[float, float]], skip: Any = None) -> tuple[float, float]:
    """Mean best wall and CPU ms over the keys (``skip``: a key left out)."""
    v = np.array([x for k, x in d.items() if k != skip])
    return (1e3 * float(v[:, 0].mean()), 1e3 * float(v[:, 1].mean())) if len(v) else (np.nan, np.nan)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data")
    ap.add_argument("--baseline", type=Path, help="directory with motion.py and registration.py")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--frames", type=int, default=0, help="frames per scene (0: all)")
    args = ap.parse_args()
    from catre.geometry import registration
    from catre.track import motion

    impls = {"new": (registration, motion)}
    if args.baseline is not None:
        impls = {"old": _load_baseline(args.baseline), **impls}
    root, seqs = sequences(args.data)
    stats: dict[str, dict[str, list[float]]] = {n: {} for n in impls}
    for scene, fids in seqs.items():
        fids = fids[: args.frames] if args.frames else fids
        frames = []
        for fid in fids:
            fr = read_frame(root, fid)
            z = depth_metres(fr.depth, fr.depth_scale)
            intr = intrinsics_params(fr.intrinsics)
            seen = {o.inst_id: backproject_metres(z, intr, as_mask(fr.mask == o.inst_id, z.shape))[0]
                    for o in fr.objects}  # fmt: skip
            box = {o.inst_id: o.t + (_CORNERS * o.size) @ o.R.T for o in fr.objects}  # true corners
            no = int(fid.rpartition("/")[2])
            frames.append({"no": no, "z": z, "K": fr.intrinsics, "seen": seen, "box": box})
        truth = _true_motions(root, scene, [f["no"] for f in frames[1:]])
        res = {
            n: {"update": {}, "voxel": {}, "est": {}, "follows": {}, "decision": {}}
            for n in impls
        }  # fmt: skip
        for _ in range(args.repeats):
            for n, (reg, mot) in impls.items():  # interleaved: both see the same load
                _pass(reg, mot, frames, res[n])
        for n, r in res.items():
            s = stats[n]
            errs = [_err(e.T, truth[frames[j]["no"]]) for j, e in r["est"].items()]
            turn = [np.degrees(geodesic_angle(truth[frames[j]["no"]][:3, :3], np.eye(3))) for j in r["est"]]
            ok = [e.ok for e in r["est"].values()]
            (uw, uc), (fw, fc), (vw, _) = _ms(r["update"], 0), _ms(r["follows"]), _ms(r["voxel"])
            line = {
                "update_ms": uw,
                "update_cpu_ms": uc,
                "follows_ms": fw,
                "follows_cpu_ms": fc,
                "voxel_ms": vw,
                "rot_err_deg": float(np.mean([e[0] for e in errs])),
                "trans_err_mm": 1e3 * float(np.mean([e[1] for e in errs])),
                "true_turn_deg": float(np.mean(turn)),
                "trusted": float(np.mean(ok)),
                "follow_share": float(np.mean(list(r["decision"].values()))) if r["decision"] else np.nan,
            }
            line["follow_regret_mm"], line["follow_right"] = _regret(frames, r)
            for key, v in line.items():
                s.setdefault(key, []).append(v)
            print(f"{scene} {n}: " + ", ".join(f"{k} {v:.3f}" for k, v in line.items()))
        if "old" in res:
            common = res["old"]["decision"].keys() & res["new"]["decision"].keys()
            same = np.mean([res["old"]["decision"][c] == res["new"]["decision"][c] for c in common])
            print(f"{scene}: object_follows decisions equal in {100 * same:.1f} % of {len(common)}")
    for n, s in stats.items():
        print(f"ALL {n}: " + ", ".join(f"{k} {np.mean(v):.3f}" for k, v in s.items()))
    if "old" in stats:
        for k in ("update_ms", "update_cpu_ms", "follows_ms", "follows_cpu_ms", "voxel_ms"):
            print(f"ratio old/new {k}: {np.mean(stats['old'][k]) / np.mean(stats['new'][k]):.1f}x")


if __name__ == "__main__":
    main()
