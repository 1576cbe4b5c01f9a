#!/usr/bin/env python
"""Inference runtimes for one network iteration on this CPU (issue #30): torch fp32 eager against
ONNX Runtime and OpenVINO, fp32 and post-training int8 (docs/experiments/runtimes.md).

    pip install openvino nncf        # not project dependencies; onnx / onnxruntime come with [export]
    python scripts/runtime_probe.py [--work /tmp/ovp] [--rounds 7] [--reps 5] [--batches 1 6 32]
        [--paths torch ort ort_int8 ov ov_tput ov_int8] [--e2e ov ort ort_int8 ov_int8]
        [--int8-scope {heavy,all}] [--threads 2] [--no-accuracy] [--scenes 16]
    OMP_WAIT_POLICY=PASSIVE python scripts/runtime_probe.py --no-accuracy --e2e   # torch's OpenMP
    python scripts/runtime_probe.py --omp-probe [--rounds 7]   # torch alone: 2 threads, PASSIVE, 1

Inputs are realistic: ``catre synth`` scenes (an evaluation set, seed 777, and a calibration set,
seed 31) with SPD-profile inits and detector-like masks (``catre perturb --profile spd --masks
maskrcnn``), refined by the shipped weights with their default preset (``refine``: 4 point draws,
4 iterations) in fp32; every network call's camera-frame inputs ``(obs, prior, R, t, s)`` are
recorded through :meth:`catre.Refiner.iterate` (the prior tiled per draw), one row per object and
draw. Nothing under ``src/catre`` changes: a runtime replaces ``Refiner.iterate`` in this script.

The network step is the project's export (:func:`catre.model.export.export_step`, ONNX, the graph
of ``catre export``: camera-frame inputs and pose in, next pose out), its weights inlined into
one file. Paths (``--threads`` threads each, default 2):

- ``torch``: ``Refiner.iterate`` (fp32, ``inference_mode``, the refiner's chunks of 8 objects);
- ``ort``: ONNX Runtime, CPU provider, intra-op threads; ``ort_int8``: the same after
  ``quantize_static`` (QDQ, per-channel int8 weights, uint8 activations, ``reduce_range``,
  ``--calib`` rows, MinMax);
- ``ov``: OpenVINO CPU plugin from the ONNX file (weight Gathers constant-folded), a static
  shape per batch, ``PERFORMANCE_HINT`` LATENCY, fp32 inference precision; ``ov_tput``:
  THROUGHPUT hint (2 streams of one thread), the batch split between two asynchronous requests;
  ``ov_int8``: NNCF ``quantize`` (``--calib`` rows) then as ``ov``.

``--int8-scope heavy`` (default) quantizes only the per-point MatMuls (:func:`heavy_matmuls`);
``all`` lets each tool choose (NNCF then quantizes the pose inputs and maths too).

Timing: per object, one iteration at each batch, on the first B recorded rows. Rounds are
interleaved (every path and batch once per round, order reversed every other round, one untimed
call before each segment) and the fp32 matrix-product peak (:func:`catre.bench.matmul_peak`) is
measured in every round; the tables give medians over all calls and the median of per-round
ratios to torch, so a loaded machine shifts the numbers but not the comparison. ``--omp-probe``
times torch alone in three persistent worker processes (2 threads; 2 threads with
``OMP_WAIT_POLICY=PASSIVE``; 1 thread), rounds interleaved, since OpenMP's spin-waiting decides
torch's speed on a shared 2-core machine.

Accuracy: every path against torch fp32 on all recorded evaluation rows (one iteration):
rotation (geodesic, degrees), translation and size (norm of the difference, mm), mean and max.
End to end (``--e2e``): :func:`catre.pipeline.refine_dataset` on the evaluation set with the
runtime in place of the network, presets ``refine`` (the shipped default) and ``paper`` (4 plain
iterations), final poses against torch fp32 and the NOCS 5°2cm / IoU75 of each.

Writes WORK/runtime_probe_{scope}_t{threads}[_{omp wait policy}].json and prints the markdown tables.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import openvino as ov
import torch
from openvino import passes as ov_passes

from catre.bench import matmul_peak, network_flops
from catre.data.formats.nocs import read_frame
from catre.data.formats.results import read_raw_results
from catre.data.inits.perturb import perturb_dataset
from catre.data.inits.sources import read_inits
from catre.data.sim.masks import mask_profile
from catre.data.sim.synth import generate_dataset
from catre.eval.nocs import evaluate_nocs
from catre.geometry.rotations import geodesic_angle
from catre.geometry.transforms import pose_from_srt
from catre.model.catre import CATRE, Pose
from catre.model.export import export_step
from catre.model.pretrained import load_weights
from catre.pipeline import make_refiner, refine_dataset
from catre.pipeline.refine import refine_inits
from catre.refiner import Refiner

THREADS = 2
INPUTS = ("obs", "prior", "R", "t", "s")
ALL_PATHS = ("torch", "ort", "ort_int8", "ov", "ov_tput", "ov_int8")
Feeds = list[np.ndarray]  # obs, prior, R, t, s of B rows, float32


# ----------------------------------------------------------------------------- realistic inputs
def dataset(work: Path, name: str, scenes: int, seed: int) -> tuple[Path, Path]:
    """A generated NOCS-layout set and its SPD-profile inits (detector-like masks), cached."""
    data, init = work / name, work / f"{name}_init"
    if not (data / "intrinsics.json").is_file():
        generate_dataset(data, scenes, seed=seed, workers=THREADS, progress=False)
    if not init.is_dir():
        perturb_dataset(data, "spd", init, seed=seed, mask_noise=mask_profile("maskrcnn"), progress=False)
    return data, init


def record_inputs(net: CATRE, entry: Any, data: Path, init: Path) -> Feeds:
    """Every network call's inputs while the shipped preset refines the set in fp32: one row per
    object and draw (``(n, N_o, 3)``, ``(n, N_p, 3)``, ``(n, 3, 3)``, ``(n, 3)``, ``(n, 3)``)."""
    ref = make_refiner("catre", net, entry=entry, precision="fp32")
    rows: list[list[np.ndarray]] = [[] for _ in INPUTS]
    inner = ref.iterate

    def recording(obs: torch.Tensor, prior: torch.Tensor, pose: Pose, iters: int | None = None):
        out = inner(obs, prior, pose, iters)
        draws = obs.shape[0] // prior.shape[0]
        pri = prior.repeat(draws, 1, 1)  # draw-major, as the pose is tiled
        for k, x in enumerate((obs, pri, *pose)):
            rows[k].append(x.numpy().copy())
        return out

    ref.iterate = recording  # type: ignore[method-assign]
    for f in read_inits(init, bad_poses="keep"):
        refine_inits(ref, f, read_frame(data, f.frame_id), 4)
    return [np.ascontiguousarray(np.concatenate(r), np.float32) for r in rows]


def take(feeds: Feeds, idx: np.ndarray | slice) -> Feeds:
    return [np.ascontiguousarray(x[idx]) for x in feeds]


# ----------------------------------------------------------------------------- the runtimes
def export_onnx(net: CATRE, work: Path) -> Path:
    """``catre export``'s ONNX graph with the weights inlined (the exporter writes them to a
    sidecar ``.data`` file named after its temporary file)."""
    import onnx

    raw, inline = work / "export" / "step.onnx", work / "step_inline.onnx"
    if not inline.is_file():
        export_step(net, raw, "onnx", overwrite=True)
        onnx.save(onnx.load(str(raw)), str(inline))
    return inline


class Runtime:
    """One path: ``run(feeds) -> (R, t, s)`` numpy for any number of rows."""

    name = ""

    def run(self, feeds: Feeds) -> tuple[np.ndarray, ...]:
        raise NotImplementedError

    def prepare(self, batch: int) -> None:
        """Build what ``run`` needs for ``batch`` rows (compilation stays out of the timing)."""


class TorchPath(Runtime):
    """The project's fp32 path: ``Refiner.iterate``, one iteration."""

    name = "torch fp32 (Refiner.iterate)"

    def __init__(self, net: CATRE) -> None:
        self.ref = Refiner(net, "paper", precision="fp32")

    def run(self, feeds: Feeds) -> tuple[np.ndarray, ...]:
        obs, pri, R, t, s = (torch.from_numpy(x) for x in feeds)
        new = self.ref.iterate(obs, pri, Pose(R, t, s), 1)[0]
        return tuple(x.numpy() for x in new)


class OrtPath(Runtime):
    def __init__(self, model: Path, name: str) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = THREADS
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.sess = ort.InferenceSession(str(model), opts, providers=["CPUExecutionProvider"])
        self.name = name

    def run(self, feeds: Feeds) -> tuple[np.ndarray, ...]:
        return tuple(self.sess.run(None, dict(zip(INPUTS, feeds, strict=True))))


def _collect(req: Any, into: tuple[list[Any], int]) -> None:
    """AsyncInferQueue callback: part ``j``'s outputs into ``outs[j]``."""
    outs, j = into
    outs[j] = [np.array(req.get_output_tensor(i).data) for i in range(3)]


class OvPath(Runtime):
    """OpenVINO on the CPU plugin, one compiled model per batch (static shapes: a dynamic batch
    compiles to a slower plan here). ``streams`` > 1 (THROUGHPUT): the batch is split between
    that many asynchronous requests, one per stream."""

    def __init__(self, model: Any, name: str, hint: str = "LATENCY") -> None:
        self.ov, self.core, self.model, self.name, self.hint = ov, ov.Core(), model, name, hint
        self.compiled: dict[int, Any] = {}
        self.streams = 1

    def _compiled(self, rows: int) -> Any:
        if rows not in self.compiled:
            m = self.model.clone()
            m.reshape(
                {
                    inp: [rows, *(d.get_length() for d in list(inp.get_partial_shape())[1:])]
                    for inp in m.inputs
                }
            )
            cfg = {
                "PERFORMANCE_HINT": self.hint,
                "INFERENCE_NUM_THREADS": THREADS,
                "INFERENCE_PRECISION_HINT": "f32",
            }
            c = self.core.compile_model(m, "CPU", cfg)
            self.streams = int(c.get_property("NUM_STREAMS"))
            queue = self.ov.AsyncInferQueue(c, self.streams)
            queue.set_callback(_collect)
            self.compiled[rows] = (c, c.create_infer_request(), queue)
        return self.compiled[rows]

    def _parts(self, n: int) -> list[slice]:
        k = min(self.streams, n) if self.hint == "THROUGHPUT" else 1
        edges = np.linspace(0, n, k + 1).round().astype(int)
        return [slice(int(a), int(b)) for a, b in itertools.pairwise(edges)]

    def prepare(self, batch: int) -> None:
        self._compiled(1)  # learns NUM_STREAMS
        for sl in self._parts(batch):
            self._compiled(sl.stop - sl.start)

    def run(self, feeds: Feeds) -> tuple[np.ndarray, ...]:
        parts = self._parts(len(feeds[0]))
        if len(parts) == 1:
            _, req, _ = self._compiled(len(feeds[0]))
            res = req.infer(feeds, share_inputs=True)
            return tuple(np.array(res[i]) for i in range(3))
        outs: list[Any] = [None] * len(parts)
        queues = {}
        for j, sl in enumerate(parts):
            queue = self._compiled(sl.stop - sl.start)[2]
            queue.start_async([x[sl] for x in feeds], (outs, j))
            queues[id(queue)] = queue
        for q in queues.values():
            q.wait_all()
        return tuple(np.concatenate([o[i] for o in outs]) for i in range(3))


def heavy_matmuls(model: Any) -> list[str]:
    """The per-point matrix products with constant weights and at least 64 input channels (the
    T-Nets' and encoder's 64/128 -> 128/512/1024 layers, the Rot-Head's): where the FLOPs are.
    Left out: the 3-channel first layers (raw coordinates), the per-object FCs, the TS-Head and
    all pose maths (inputs, focalization, 6D -> matrix, the pose update)."""
    names = []
    for op in model.get_ordered_ops():
        if op.get_type_name() != "MatMul":
            continue
        w = op.input_value(1).get_node()
        while w.get_type_name() in ("Convert", "Transpose", "Reshape"):
            w = w.input_value(0).get_node()
        out, inp = op.get_output_partial_shape(0), op.get_input_partial_shape(0)
        if (
            w.get_type_name() == "Constant"
            and out.rank.get_length() == 3
            and out[1].is_static
            and out[1].get_length() >= 256
            and inp[2].get_length() >= 64
        ):
            names.append(op.get_friendly_name())
    return names


def ort_int8(model: Path, calib: Feeds, work: Path, heavy: list[str] | None) -> Path:
    """ONNX Runtime static int8: QDQ, per-channel int8 weights, uint8 activations, MinMax over
    ``calib`` rows, ``reduce_range`` (7-bit weights: AVX2 without VNNI saturates u8 x s8 pairs);
    only the ``heavy`` MatMuls (None: every op type ORT quantizes)."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    out = work / f"step_ort_int8_{'all' if heavy is None else 'heavy'}.onnx"
    if out.is_file():
        return out
    pre = work / "step_pre.onnx"
    if not pre.is_file():
        quant_pre_process(str(model), str(pre), skip_symbolic_shape=True)  # its symbolic pass fails here

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.i = 0

        def get_next(self) -> dict[str, np.ndarray] | None:
            if self.i >= len(calib[0]):
                return None
            self.i += 1
            return dict(zip(INPUTS, take(calib, slice(self.i - 1, self.i)), strict=True))

    quantize_static(
        str(pre),
        str(out),
        Reader(),
        quant_format=QuantFormat.QDQ,
        per_channel=True,
        reduce_range=True,
        activation_type=QuantType.QUInt8,
        weight_type=QuantType.QInt8,
        nodes_to_quantize=heavy,
    )
    return out


def ov_int8(model: Any, calib: Feeds, work: Path, heavy: list[str] | None) -> Any:
    """NNCF post-training quantization, cached. ``heavy``: only those MatMuls (every other op in
    the ignored scope), MIXED preset (asymmetric activations), no bias correction (its subgraph
    extraction fails on this graph with an ignored scope); None: NNCF's defaults on the whole
    graph (it then quantizes the pose inputs and maths too)."""
    import nncf
    from nncf.quantization.advanced_parameters import AdvancedQuantizationParameters

    out = work / f"step_ov_int8_{'all' if heavy is None else 'heavy'}.xml"
    if not out.is_file():
        items = [take(calib, slice(i, i + 1)) for i in range(len(calib[0]))]
        kw: dict[str, Any] = {}
        if heavy is not None:
            skip = [
                op.get_friendly_name()
                for op in model.get_ordered_ops()
                if op.get_friendly_name() not in heavy
                and op.get_type_name() not in ("Constant", "Parameter", "Result")
            ]
            kw = dict(
                preset=nncf.QuantizationPreset.MIXED,
                ignored_scope=nncf.IgnoredScope(names=skip, validate=False),
                advanced_parameters=AdvancedQuantizationParameters(disable_bias_correction=True),
            )
        q = nncf.quantize(model, nncf.Dataset(items), subset_size=len(items), **kw)
        ov.save_model(q, out, compress_to_fp16=False)
    return ov.Core().read_model(out)


def build_paths(
    names: list[str], net: CATRE, onnx_file: Path, calib: Feeds, work: Path, scope: str
) -> dict[str, Runtime]:
    paths: dict[str, Runtime] = {}
    ov_model = ov.Core().read_model(str(onnx_file))
    # fold the exporter's Gathers of weights (``weight[..., 0]``), which NNCF cannot place
    fold = ov_passes.Manager()
    fold.register_pass(ov_passes.ConstantFolding())
    fold.run_passes(ov_model)
    heavy = heavy_matmuls(ov_model) if scope == "heavy" else None
    tag = f"int8, {scope} scope"
    for n in names:
        if n == "torch":
            paths[n] = TorchPath(net)
        elif n == "ort":
            paths[n] = OrtPath(onnx_file, "ONNX Runtime fp32")
        elif n == "ort_int8":
            paths[n] = OrtPath(ort_int8(onnx_file, calib, work, heavy), f"ONNX Runtime static {tag}")
        elif n == "ov":
            paths[n] = OvPath(ov_model, "OpenVINO fp32 LATENCY")
        elif n == "ov_tput":
            paths[n] = OvPath(ov_model, "OpenVINO fp32 THROUGHPUT", "THROUGHPUT")
        elif n == "ov_int8":
            paths[n] = OvPath(ov_int8(ov_model, calib, work, heavy), f"OpenVINO NNCF {tag}, LATENCY")
        else:
            raise ValueError(f"unknown path {n!r}; known: {ALL_PATHS}")
    return paths


# ----------------------------------------------------------------------------- measurements
def timing(
    paths: dict[str, Runtime], feeds: Feeds, batches: list[int], rounds: int, reps: int
) -> dict[str, Any]:
    """ms per object per path and batch (median of all calls), the median per-round ratio to
    torch, and the fp32 peak (median of rounds)."""
    for b in batches:
        for p in paths.values():
            p.prepare(b)
    times: dict[tuple[str, int], list[float]] = {(n, b): [] for n in paths for b in batches}
    per_round: dict[tuple[str, int], list[float]] = {(n, b): [] for n in paths for b in batches}
    peaks = []
    for r in range(rounds):
        peaks.append(matmul_peak(torch.device("cpu"), torch.float32, repeats=3))
        order = list(paths) if r % 2 == 0 else list(reversed(paths))  # no path always goes first
        for b in batches:
            x = take(feeds, slice(0, b))
            for n in order:
                paths[n].run(x)  # untimed: the previous segment's threads settle
                ts = []
                for _ in range(reps):
                    tic = time.perf_counter()
                    paths[n].run(x)
                    ts.append((time.perf_counter() - tic) * 1000 / b)
                times[n, b] += ts
                per_round[n, b].append(statistics.median(ts))
        print(f"round {r + 1}/{rounds}: peak {peaks[-1] / 1e9:.0f} GFLOP/s", flush=True)
    out: dict[str, Any] = {"peak_gflops": statistics.median(peaks) / 1e9, "rows": []}
    for b in batches:
        for n in paths:
            ratio = [t / p for t, p in zip(per_round["torch", b], per_round[n, b], strict=True)]
            out["rows"].append(
                {
                    "path": n,
                    "batch": b,
                    "ms_per_object": statistics.median(times[n, b]),
                    "x_torch": statistics.median(ratio),
                }
            )
    return out


def pose_dev(a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...]) -> dict[str, float]:
    rot = np.degrees(geodesic_angle(np.asarray(a[0], np.float64), np.asarray(b[0], np.float64)))
    tra = 1000 * np.linalg.norm(np.asarray(a[1], np.float64) - b[1], axis=-1)
    size = 1000 * np.linalg.norm(np.asarray(a[2], np.float64) - b[2], axis=-1) if len(a) > 2 else tra * 0
    return {
        "rot_deg_mean": float(rot.mean()),
        "rot_deg_max": float(rot.max()),
        "t_mm_mean": float(tra.mean()),
        "t_mm_max": float(tra.max()),
        "s_mm_mean": float(size.mean()),
        "s_mm_max": float(size.max()),
        "n": len(rot),
    }


def accuracy(paths: dict[str, Runtime], feeds: Feeds, batch: int = 32) -> dict[str, Any]:
    """One iteration of every path against torch fp32 on all rows (chunks of ``batch``)."""
    n = len(feeds[0])

    def run_all(p: Runtime) -> tuple[np.ndarray, ...]:
        outs = [p.run(take(feeds, slice(i, min(i + batch, n)))) for i in range(0, n, batch)]
        return tuple(np.concatenate([o[k] for o in outs]) for k in range(3))

    ref = run_all(paths["torch"])
    return {k: pose_dev(run_all(p), ref) for k, p in paths.items() if k != "torch"}


def backend_iterate(path: Runtime) -> Callable[..., list[Pose]]:
    """``Refiner.iterate`` with ``path`` as the network (the prior tiled over the draws)."""

    def iterate(obs: torch.Tensor, prior: torch.Tensor, pose: Pose, iters: int | None = None) -> list[Pose]:
        pri = prior.repeat(obs.shape[0] // prior.shape[0], 1, 1).numpy()
        poses = []
        for _ in range(iters or 4):
            R, t, s = path.run([obs.numpy(), pri, *(x.numpy() for x in pose)])
            pose = Pose(*(torch.from_numpy(np.ascontiguousarray(x, np.float32)) for x in (R, t, s)))
            poses.append(pose)
        return poses

    return iterate


def end_to_end(
    names: list[str], paths: dict[str, Runtime], net: CATRE, entry: Any, data: Path, init: Path, work: Path
) -> dict[str, Any]:
    """``refine_dataset`` with each runtime as the network; final poses vs torch fp32, NOCS scores."""
    out: dict[str, Any] = {}
    for preset in ("refine", "paper"):
        final: dict[str, Any] = {}
        for n in ["torch", *names]:
            ref = make_refiner("catre", net, preset, entry=entry, precision="fp32")
            if n != "torch":
                ref.iterate = backend_iterate(paths[n])  # type: ignore[method-assign]
            res = work / f"e2e_{preset}_{n}"
            tic = time.perf_counter()
            refine_dataset(data, init, res, ref, iters=4, progress=False, overwrite=True)
            raw = read_raw_results(res)
            RT = np.concatenate([d["pred_RTs"] for d in raw])
            sc = np.concatenate([d["pred_scales"] for d in raw])
            summ = evaluate_nocs(raw).summary()
            final[n] = pose_from_srt(RT, sc)  # (R, t, size): the rotation block holds the scale
            row = {
                "5deg_2cm": summ["5deg_2cm"],
                "iou_75": summ["iou_75"],
                "objects": len(RT),
                "seconds": time.perf_counter() - tic,
            }
            if n != "torch":
                row.update(pose_dev(final[n], final["torch"]))
            out[f"{preset}/{n}"] = row
            print(f"e2e {preset} {n}: {row}", flush=True)
    return out


# ----------------------------------------------------------------------------- report
def tables(res: dict[str, Any], names: dict[str, str]) -> str:
    t = res["timing"]
    flop = res["gflop_per_object"]
    lines = [
        f"fp32 matmul peak (median of rounds): {t['peak_gflops']:.0f} GFLOP/s; "
        f"{flop:.2f} GFLOP per object-iteration",
        "",
        "| path | batch | ms / object | x torch fp32 | % fp32 peak |",
        "|---|---|---|---|---|",
    ]
    for r in t["rows"]:
        pct = 100 * flop / (r["ms_per_object"] / 1000) / t["peak_gflops"]
        lines.append(
            f"| {names[r['path']]} | {r['batch']} | {r['ms_per_object']:.1f} | "
            f"{r['x_torch']:.2f} | {pct:.0f} % |"
        )
    lines += [
        "",
        "| path vs torch fp32, one iteration | rot mean / max (deg) | t mean / max (mm) | "
        "s mean / max (mm) | rows |",
        "|---|---|---|---|---|",
    ]
    for k, d in res["accuracy"].items():
        lines.append(
            f"| {names[k]} | {d['rot_deg_mean']:.3g} / {d['rot_deg_max']:.3g} | "
            f"{d['t_mm_mean']:.3g} / {d['t_mm_max']:.3g} | {d['s_mm_mean']:.3g} / "
            f"{d['s_mm_max']:.3g} | {d['n']} |"
        )
    if res.get("e2e"):
        lines += [
            "",
            "| preset / path, 4 iterations | 5°2cm | IoU75 | vs torch: rot mean / max (deg) | "
            "t mean / max (mm) | s mean / max (mm) | wall s |",
            "|---|---|---|---|---|---|---|",
        ]
        for k, d in res["e2e"].items():
            dev = "- | - | -"
            if "rot_deg_mean" in d:
                dev = " | ".join(
                    f"{d[q + '_mean']:.3g} / {d[q + '_max']:.3g}" for q in ("rot_deg", "t_mm", "s_mm")
                )
            lines.append(f"| {k} | {d['5deg_2cm']:.1f} | {d['iou_75']:.1f} | {dev} | {d['seconds']:.0f} |")
    return "\n".join(lines)


def torch_worker(threads: int, inputs: Path, batches: list[int], reps: int) -> None:
    """``--torch-worker``: time torch fp32 for each line on stdin, one JSON line of ms per object."""
    torch.set_num_threads(threads)
    z = np.load(inputs)
    feeds = [torch.from_numpy(z[f"e_{k}"]) for k in INPUTS]
    ref = Refiner(load_weights()[0], "paper", precision="fp32")
    print("ready", flush=True)
    for _ in sys.stdin:
        out = {}
        for b in batches:
            obs, pri, R, t, s = (x[:b] for x in feeds)
            ref.iterate(obs, pri, Pose(R, t, s), 1)
            ts = []
            for _ in range(reps):
                tic = time.perf_counter()
                ref.iterate(obs, pri, Pose(R, t, s), 1)
                ts.append((time.perf_counter() - tic) * 1000 / b)
            out[b] = statistics.median(ts)
        print(json.dumps(out), flush=True)


def omp_probe(inputs: Path, batches: list[int], rounds: int, reps: int) -> str:
    """Torch fp32 under three thread settings, persistent workers, rounds interleaved."""
    configs = {
        "2 threads": (2, {}),
        "2 threads, OMP_WAIT_POLICY=PASSIVE": (2, {"OMP_WAIT_POLICY": "PASSIVE"}),
        "1 thread": (1, {}),
    }
    procs = {}
    for k, (n, env) in configs.items():
        cmd = [
            sys.executable,
            __file__,
            "--torch-worker",
            str(n),
            "--inputs",
            str(inputs),
            "--reps",
            str(reps),
            "--batches",
            *map(str, batches),
        ]
        procs[k] = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env={**os.environ, **env}
        )
        assert procs[k].stdout.readline().strip() == "ready"
    res: dict[str, list[dict[str, float]]] = {k: [] for k in configs}
    for r in range(rounds):
        for k in list(configs) if r % 2 == 0 else list(reversed(configs)):
            procs[k].stdin.write("go\n")
            procs[k].stdin.flush()
            res[k].append(json.loads(procs[k].stdout.readline()))
    for p in procs.values():
        p.stdin.close()
        p.wait()
    lines = [
        "| torch fp32 | " + " | ".join(f"batch {b}" for b in batches) + " |",
        "|---|" + "---|" * len(batches),
    ]
    for k in configs:
        med = [statistics.median(x[str(b)] for x in res[k]) for b in batches]
        base = [statistics.median(x[str(b)] for x in res["2 threads"]) for b in batches]
        lines.append(
            f"| {k} | "
            + " | ".join(f"{m:.1f} ms ({b0 / m:.2f}x)" for m, b0 in zip(med, base, strict=True))
            + " |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", default="/tmp/ovp", help="data, exported models and results (cached)")
    ap.add_argument("--scenes", type=int, default=16, help="evaluation scenes")
    ap.add_argument("--calib-scenes", type=int, default=12)
    ap.add_argument("--calib", type=int, default=300, help="calibration rows for int8")
    ap.add_argument("--paths", nargs="+", default=list(ALL_PATHS))
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 6, 32])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument(
        "--e2e",
        nargs="*",
        default=["ov", "ort", "ort_int8", "ov_int8"],
        help="paths run end to end (none: skip)",
    )
    ap.add_argument(
        "--int8-scope",
        choices=("heavy", "all"),
        default="heavy",
        help="quantize the heavy MatMuls only (default) or let the tools choose",
    )
    ap.add_argument("--threads", type=int, default=2, help="threads of every path")
    ap.add_argument("--no-accuracy", action="store_true")
    ap.add_argument("--omp-probe", action="store_true", help="torch alone under three thread settings")
    ap.add_argument("--torch-worker", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--inputs", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.torch_worker:
        torch_worker(args.torch_worker, Path(args.inputs), args.batches, args.reps)
        return
    global THREADS
    THREADS = args.threads
    torch.set_num_threads(THREADS)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    net, entry = load_weights()
    net.eval()
    data, init = dataset(work, f"eval_{args.scenes}", args.scenes, 777)
    cdata, cinit = dataset(work, f"calib_{args.calib_scenes}", args.calib_scenes, 31)
    cache = work / f"inputs_{args.scenes}_{args.calib_scenes}.npz"
    if cache.is_file():
        z = np.load(cache)
        feeds, calib = [z[f"e_{k}"] for k in INPUTS], [z[f"c_{k}"] for k in INPUTS]
    else:
        feeds, calib = record_inputs(net, entry, data, init), record_inputs(net, entry, cdata, cinit)
        np.savez(
            cache,
            **{f"e_{k}": x for k, x in zip(INPUTS, feeds, strict=True)},
            **{f"c_{k}": x for k, x in zip(INPUTS, calib, strict=True)},
        )
    if args.omp_probe:
        print(omp_probe(cache, args.batches, args.rounds, args.reps))
        return
    rng = np.random.default_rng(0)
    calib = take(calib, np.sort(rng.choice(len(calib[0]), min(args.calib, len(calib[0])), replace=False)))
    feeds = take(feeds, rng.permutation(len(feeds[0])))  # timing batches mix objects and iterations
    print(f"{len(feeds[0])} evaluation rows, {len(calib[0])} calibration rows", flush=True)
    onnx_file = export_onnx(net, work)
    names = ["torch", *(p for p in args.paths if p != "torch")]
    paths = build_paths(names, net, onnx_file, calib, work, args.int8_scope)
    res: dict[str, Any] = {
        "gflop_per_object": network_flops(net.config, "fast") / 1e9,
        "eval_rows": len(feeds[0]),
        "calib_rows": len(calib[0]),
    }
    res["threads"] = THREADS
    res["accuracy"] = {} if args.no_accuracy else accuracy(paths, feeds)
    res["timing"] = timing(paths, feeds, args.batches, args.rounds, args.reps)
    res["e2e"] = end_to_end(args.e2e, paths, net, entry, data, init, work) if args.e2e else {}
    omp = os.environ.get("OMP_WAIT_POLICY")  # torch's OpenMP threads: see runtimes.md
    res["omp_wait_policy"] = omp
    tag = f"{args.int8_scope}_t{THREADS}" + (f"_{omp.lower()}" if omp else "")
    (work / f"runtime_probe_{tag}.json").write_text(json.dumps(res, indent=1))
    print(tables(res, {k: p.name for k, p in paths.items()}))


if __name__ == "__main__":
    main()
