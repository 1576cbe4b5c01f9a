"""Speed benchmark of refinement and training (``catre bench``).

catre's fp32 and bf16 paths are timed through :class:`catre.Refiner` itself
(:meth:`~catre.Refiner.iterate`, the network iterations behind :meth:`~catre.Refiner.refine`), so
its precision, chunking and ``compile`` choices are the ones measured (not the fit gate's scoring,
which runs after the iterations, in numpy). Every configuration is
timed in a fresh ``spawn`` subprocess, so its peak resident memory is its own; timings are the
median of repeated runs after warm-up. The plain reference network (fp32, Conv1d k=1, same
weights) is measured in the same run so ratios compare like with like.
"""

from __future__ import annotations

import copy
import multiprocessing as mp
import os
import platform
import resource
import statistics
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .checks import check_count, check_device
from .geometry.rotations import geodesic_angle
from .model.catre import CATRE, Pose
from .model.config import CatreConfig
from .model.reference import ReferenceCATRE
from .refiner import Precision, Refiner
from .train.losses import catre_losses, total_loss

PATHS = ("reference", "fp32", "bf16")


# ----------------------------------------------------------------------------- FLOP model
def network_flops(cfg: CatreConfig, layout: str = "reference") -> float:
    """FLOPs (2 per multiply-add) of one iteration for one object.

    ``layout="reference"``: the network as written in the reference (the Rot-Head's 1x1 convs
    over the full 1088-d per-point feature). ``"fast"``: what catre executes, with the global
    part of the Rot-Head's first layer computed once per cloud.
    """
    g, p, f = cfg.global_dim, cfg.point_dim, cfg.feat_dim

    def tnet(n: int, k: int) -> int:
        return n * (k * 64 + 64 * 128 + 128 * 1024) + 1024 * 512 + 512 * 256 + 256 * k * k

    def encoder(n: int) -> int:
        macs = n * (3 * 64 + 64 * 128 + 128 * 512 + 512 * g)
        if cfg.input_transform:
            macs += tnet(n, 3) + n * 3 * 3
        if cfg.feature_transform:
            macs += tnet(n, 64) + n * 64 * 64
        return macs

    enc = encoder(cfg.n_obs) + encoder(cfg.n_prior)
    N = cfg.n_points
    branches = [6] if cfg.rot_head == "single" else [3, 3]
    rot = 0
    for out in branches:
        first = N * (g + p) * f if layout == "reference" else N * p * f + 2 * g * f
        rot += first + N * f * f + N * f * out + N * out
    ts_in = (g + p) * (2 if cfg.ts_prior_feature else 1) + (3 if cfg.ts_init_size else 0)
    ts = ts_in * f + f * f + (1 if cfg.instance else 2) * f * 3  # the instance T-Head has no fc_s
    return 2.0 * (enc + rot + ts)


# ----------------------------------------------------------------------------- inputs
def synthetic_inputs(cfg: CatreConfig, batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, Pose]:
    """Observed points in a box, a box prior and a perturbed pose of ``batch`` (B) objects.

    Returns ``obs: (B, N_o, 3)``, ``prior: (B, N_p, 3)`` and ``Pose(R (B, 3, 3), t (B, 3), s (B, 3))``
    (float32, CPU, seeded).
    """
    g = torch.Generator().manual_seed(seed)
    t = torch.tensor([0.0, 0.0, 0.7]) + torch.randn(batch, 3, generator=g) * 0.05
    s = torch.rand(batch, 3, generator=g) * 0.15 + 0.05
    prior = torch.rand(batch, cfg.n_prior, 3, generator=g) - 0.5
    obs = (torch.rand(batch, cfg.n_obs, 3, generator=g) - 0.5) * s[:, None] + t[:, None]
    q = torch.randn(batch, 4, generator=g)
    q = q / q.norm(dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    R = torch.stack(
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
         2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
         2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], dim=1,
    ).reshape(batch, 3, 3)  # fmt: skip
    return obs, prior, Pose(R, t + 0.01, s * 1.05)


def _median_time(fn: Callable[[], Any], warmup: int, repeats: int, sync: Callable[[], None]) -> float:
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(repeats):
        tic = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - tic)
    return statistics.median(times)


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _sync_for(device: torch.device) -> Callable[[], None]:
    return torch.cuda.synchronize if device.type == "cuda" else (lambda: None)


# ----------------------------------------------------------------------------- workers
def _reference(cfg: CatreConfig, state_file: str, device: torch.device) -> torch.nn.Module:
    net = ReferenceCATRE(cfg.n_obs, cfg.n_prior)
    state = torch.load(state_file, map_location="cpu", weights_only=True)
    net.load_state_dict(state, strict=False)  # it also holds the unused norms
    return net.to(device).eval()


def _refiner(job: dict[str, Any], cfg: CatreConfig, device: torch.device) -> Refiner:
    net = CATRE(cfg)
    net.load_state_dict(torch.load(job["state_file"], map_location="cpu", weights_only=True))
    # The refiner makes the bf16 copy, picks the chunk size and compiles, as for any user. The
    # network iterations are timed; the fit gate's scoring (numpy, after them) is not.
    return Refiner(net, device=device, precision=job["path"], chunk_size=job.get("chunk"),
                   compile=bool(job.get("compile")), fit_gate=False)  # fmt: skip


def _inference_worker(job: dict[str, Any]) -> dict[str, Any]:
    torch.set_num_threads(job["threads"])
    device = torch.device(job["device"])
    cfg = CatreConfig.from_dict(job["config"])
    obs, prior, pose = synthetic_inputs(cfg, job["batch"])
    obs, prior = obs.to(device), prior.to(device)
    pose = Pose(*(x.to(device) for x in pose))
    iters = job["iters"]

    if job["path"] == "reference":
        net = _reference(cfg, job["state_file"], device)

        def run() -> Any:
            return net.refine(obs, prior, *pose, iters=iters)
    else:
        # Tensors already sampled and on the device: the timing is the network's, not numpy's.
        refiner = _refiner(job, cfg, device)

        def run() -> Any:
            return refiner.iterate(obs, prior, pose, iters=iters)

    with torch.inference_mode():
        dt = _median_time(run, job["warmup"], job["repeats"], _sync_for(device))
    out = {"seconds": dt, "peak_rss_mb": _peak_rss_mb()}
    if device.type == "cuda":
        out["peak_gpu_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return out


def _train_worker(job: dict[str, Any]) -> dict[str, Any]:
    torch.set_num_threads(job["threads"])
    device = torch.device(job["device"])
    cfg = CatreConfig.from_dict(job["config"])
    net = CATRE(cfg).to(device).train()
    try:
        from pytorch_ranger import Ranger

        opt: torch.optim.Optimizer = Ranger(net.parameters(), lr=1e-4)
        opt_name = "Ranger"
    except ImportError:  # the optimizer's cost is small next to the network's
        opt = torch.optim.Adam(net.parameters(), lr=1e-4)
        opt_name = "Adam"
    B, iters = job["batch"], job["iters"]
    obs, prior, pose = synthetic_inputs(cfg, B, seed=1)
    gt = synthetic_inputs(cfg, B, seed=2)[2]
    obs, prior = obs.to(device), prior.to(device)
    pose, gt = Pose(*(x.to(device) for x in pose)), Pose(*(x.to(device) for x in gt))
    sym = torch.zeros(B, dtype=torch.bool, device=device)
    sym[: B // 2] = True
    bf16 = job["path"] == "bf16"

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            poses = net.iterate(obs, prior, pose, iters=iters)
            loss = sum(total_loss(catre_losses(*p, *gt, prior, sym)) for p in poses)
        loss.backward()
        opt.step()

    dt = _median_time(step, job["warmup"], job["repeats"], _sync_for(device))
    return {"seconds": dt, "peak_rss_mb": _peak_rss_mb(), "optimizer": opt_name}


def _run_isolated(fn: Callable[[dict[str, Any]], dict[str, Any]], job: dict[str, Any]) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        return pool.apply(fn, (job,))


# ----------------------------------------------------------------------------- peak
def matmul_peak(
    device: torch.device,
    dtype: torch.dtype,
    size: tuple[int, int, int] = (16384, 1024, 1024),
    repeats: int = 5,
) -> float:
    """Measured FLOP/s of one large matrix product ``(M, K) @ (K, N)``, ``size = (M, K, N)``
    (the roofline the network is judged by).

    It is timed as every layer of the network runs, ``x @ W^T`` with ``W: (N, K)`` (``F.linear``):
    the same kernels. Where bf16 is emulated, PyTorch's ``(M, K) @ (K, N)`` bf16 kernel is ~10x
    slower than its ``x @ W^T`` one, which put the network "above the peak"; in fp32, and with
    native bf16, the two layouts run at the same speed. The product writes one preallocated
    output: a fresh 64 MB result is page-faulted in on every call on a CPU (glibc hands blocks
    that large back to the OS), a cost of the allocator, not of the product (~10 % on AVX2).
    """
    M, K, N = size
    a = torch.randn(M, K, device=device, dtype=dtype)
    w = torch.randn(N, K, device=device, dtype=dtype)
    out = torch.empty(M, N, device=device, dtype=dtype)
    dt = _median_time(lambda: torch.mm(a, w.t(), out=out), 2, repeats, _sync_for(device))
    return 2.0 * M * K * N / dt


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what :mod:`platform` reports."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


# ----------------------------------------------------------------------------- report
@dataclass
class BenchResult:
    """Everything ``catre bench`` reports (:meth:`to_dict` is the JSON report)."""

    config: str
    n_obs: int
    n_prior: int
    iters: int
    weights: str
    device: str
    device_name: str
    threads: int
    torch_version: str
    gflop_per_object_reference: float
    gflop_per_object_executed: float
    peak_tflops: dict[str, float] = field(default_factory=dict)
    inference: list[dict[str, Any]] = field(default_factory=list)
    training: list[dict[str, Any]] = field(default_factory=list)
    bf16_vs_fp32: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The report as plain JSON-ready types."""
        return asdict(self)


def pose_difference(a: Sequence[np.ndarray], b: Sequence[np.ndarray]) -> dict[str, float]:
    """Median/max rotation (deg) and translation (mm) differences of two ``(R, t, s)`` batches,
    ``R: (B, 3, 3)``, ``t: (B, 3)`` metres (``s`` is not compared)."""
    rot = np.degrees(geodesic_angle(np.asarray(a[0], np.float64), np.asarray(b[0], np.float64)))
    tra = np.linalg.norm(np.asarray(a[1], np.float64) - np.asarray(b[1], np.float64), axis=-1) * 1000
    return {
        "rot_deg_median": float(np.median(rot)), "rot_deg_max": float(np.max(rot)),
        "trans_mm_median": float(np.median(tra)), "trans_mm_max": float(np.max(tra)),
        "n_objects": len(rot),
    }  # fmt: skip


def run_benchmark(
    net: CATRE,
    config_name: str,
    weights: str,
    batches: Sequence[int] = (1, 8, 32),
    paths: Sequence[str] = PATHS,
    iters: int = 4,
    warmup: int = 2,
    repeats: int = 5,
    train: bool = True,
    train_batch: int = 16,
    device: str = "cpu",
    threads: int | None = None,
    accuracy_objects: int = 64,
    progress: Callable[[str], None] | None = None,
    compile: bool = False,
) -> BenchResult:
    """Measure everything ``catre bench`` reports (see the module docstring).

    ``batches``: batch sizes B, each timed on ``(B, N_o, 3)`` observed and ``(B, N_p, 3)`` prior
    points. ``compile``: time catre's fp32 / bf16 paths as ``Refiner(compile=True)``
    (``reduce-overhead``, i.e. CUDA graphs, on a GPU); warm-up runs absorb the compilation. The
    reference stays eager.
    """
    say = progress or (lambda _msg: None)
    dev = check_device(device)
    for name, v in (("iters", iters), ("repeats", repeats)):
        check_count(v, name)
    check_count(warmup, "warmup", 0)
    for b in batches:
        check_count(b, "batches")
    threads = threads or torch.get_num_threads()
    cfg = net.config
    res = BenchResult(
        config=config_name, n_obs=cfg.n_obs, n_prior=cfg.n_prior, iters=iters, weights=weights,
        device=device, device_name=torch.cuda.get_device_name(dev) if dev.type == "cuda" else cpu_name(),
        threads=threads, torch_version=torch.__version__,
        gflop_per_object_reference=network_flops(cfg, "reference") * iters / 1e9,
        gflop_per_object_executed=network_flops(cfg, "fast") * iters / 1e9,
    )  # fmt: skip
    torch.set_num_threads(threads)
    say("matrix-product peak")
    res.peak_tflops = {
        "fp32": matmul_peak(dev, torch.float32) / 1e12,
        "bf16": matmul_peak(dev, torch.bfloat16) / 1e12,
    }
    with tempfile.TemporaryDirectory() as tmp:
        state_file = os.path.join(tmp, "state.pt")
        torch.save(net.state_dict(), state_file)
        base = {"config": cfg.to_dict(), "state_file": state_file, "threads": threads, "device": device,
                "iters": iters, "warmup": warmup, "repeats": repeats, "compile": compile}  # fmt: skip
        if "reference" in paths and not _reference_compatible(cfg):
            say("the reference twin supports the paper's architecture only: skipping it")
            paths = [p for p in paths if p != "reference"]
        for path in paths:
            for B in batches:
                say(f"inference {path} batch {B}")
                r = _run_isolated(_inference_worker, {**base, "path": path, "batch": B})
                ops = B / r["seconds"]
                flops = (
                    res.gflop_per_object_reference * 1e9
                    if path == "reference"
                    else res.gflop_per_object_executed * 1e9
                )
                peak = res.peak_tflops["bf16" if path == "bf16" else "fp32"] * 1e12
                res.inference.append({
                    "path": path, "batch": B, "seconds": r["seconds"],
                    "compiled": bool(compile and path != "reference"),
                    "ms_per_object": 1e3 * r["seconds"] / B, "objects_per_s": ops,
                    "gflops_executed": flops * ops / 1e9, "fraction_of_peak": flops * ops / peak,
                    "gflops_nominal": res.gflop_per_object_reference * ops,
                    "peak_rss_mb": r["peak_rss_mb"],
                    **({"peak_gpu_mb": r["peak_gpu_mb"]} if "peak_gpu_mb" in r else {}),
                })  # fmt: skip
        ref_rate = {e["batch"]: e["objects_per_s"] for e in res.inference if e["path"] == "reference"}
        for e in res.inference:
            if e["batch"] in ref_rate:
                e["x_reference"] = e["objects_per_s"] / ref_rate[e["batch"]]
        if train:
            for path in ("fp32", "bf16"):
                say(f"training {path} batch {train_batch}")
                r = _run_isolated(_train_worker, {**base, "path": path, "batch": train_batch,
                                                  "warmup": 1, "repeats": max(2, repeats // 2)})  # fmt: skip
                res.training.append({
                    "path": path, "batch": train_batch, "seconds_per_step": r["seconds"],
                    "samples_per_s": train_batch / r["seconds"], "optimizer": r["optimizer"],
                    "peak_rss_mb": r["peak_rss_mb"],
                })  # fmt: skip
    say("bf16 vs fp32 poses")
    res.bf16_vs_fp32 = _precision_difference(net, accuracy_objects, iters, dev)
    return res


def _reference_compatible(cfg: CatreConfig) -> bool:
    paper = CatreConfig(n_obs=cfg.n_obs, n_prior=cfg.n_prior, iters=cfg.iters)
    return cfg == paper


def _precision_difference(net: CATRE, n: int, iters: int, device: torch.device) -> dict[str, float]:
    obs, prior, pose = synthetic_inputs(net.config, n, seed=3)
    obs, prior = obs.to(device), prior.to(device)
    pose = Pose(*(x.to(device) for x in pose))
    model = copy.deepcopy(net).float()  # Refiner moves and switches its model; the caller's stays

    def final(precision: Precision) -> list[np.ndarray]:
        # All n objects in one chunk, as this difference has always been measured: the chunk
        # size changes bf16's rounding (not its size), so reported numbers stay comparable.
        refiner = Refiner(model, device=device, precision=precision, chunk_size=n)
        return [x.float().cpu().numpy() for x in refiner.iterate(obs, prior, pose, iters=iters)[-1]]

    return pose_difference(final("fp32"), final("bf16"))


def format_table(res: BenchResult) -> str:
    """The human-readable report of ``res`` (a few header lines, then one row per measurement)."""
    lines = [
        f"catre bench: config '{res.config}' (N_o={res.n_obs}, N_p={res.n_prior}, {res.iters} iterations), "
        f"weights: {res.weights}",
        f"device: {res.device_name} ({res.device}), {res.threads} threads, torch {res.torch_version}",
        f"work per object: {res.gflop_per_object_reference:.1f} GFLOP as written in the reference, "
        f"{res.gflop_per_object_executed:.1f} GFLOP executed by catre",
        f"matrix-product peak (measured): fp32 {res.peak_tflops['fp32']:.2f} TFLOP/s, "
        f"bf16 {res.peak_tflops['bf16']:.2f} TFLOP/s",
        "",
        f"{'path':<10} {'batch':>5} {'ms/object':>10} {'objects/s':>10} {'x ref':>7} {'GFLOP/s':>8} "
        f"{'% peak':>7} {'RSS MB':>7}",
    ]
    for e in res.inference:
        xr = f"{e['x_reference']:.1f}" if "x_reference" in e else "-"
        name = e["path"] + ("+c" if e.get("compiled") else "")  # +c: under torch.compile
        lines.append(
            f"{name:<10} {e['batch']:>5} {e['ms_per_object']:>10.1f} {e['objects_per_s']:>10.1f} "
            f"{xr:>7} {e['gflops_executed']:>8.0f} {100 * e['fraction_of_peak']:>6.1f}% "
            f"{e['peak_rss_mb']:>7.0f}"
        )
    if res.training:
        lines += [
            "",
            f"{'training':<10} {'batch':>5} {'s/step':>10} {'samples/s':>10} {'RSS MB':>7}  optimizer",
        ]
        for e in res.training:
            lines.append(
                f"{e['path']:<10} {e['batch']:>5} {e['seconds_per_step']:>10.2f} {e['samples_per_s']:>10.1f} "
                f"{e['peak_rss_mb']:>7.0f}  {e['optimizer']}"
            )
    d = res.bf16_vs_fp32
    if d:
        lines += [
            "",
            f"bf16 vs fp32 after {res.iters} iterations ({d['n_objects']} objects): rotation median "
            f"{d['rot_deg_median']:.3f} deg (max {d['rot_deg_max']:.3f}), translation median "
            f"{d['trans_mm_median']:.3f} mm (max {d['trans_mm_max']:.3f})",
        ]
    return "\n".join(lines)
