#!/usr/bin/env python
"""How much accuracy a narrower network keeps without retraining (issue #30's "smaller network"
lever; docs/experiments/runtimes.md, "A narrower network").

    python scripts/prune_probe.py [--out runs/prune_probe] [--keep 1024 512 256] [--scenes 40]

The three 1024-wide per-point layers (``pcl_net.stn.conv3``, ``pcl_net.fstn.conv3``,
``pcl_net.conv4``) are followed by a max over points, and together they are most of an
iteration's time. Each keeps its ``k`` most important output channels; the others are replaced
by their mean pooled value, which is the best constant a dropped channel can be without
retraining. Importance of a channel is the variance of its pooled value times the squared norm
of the weights that read it (``fc1`` of the T-Net; both Rot-Head branches and the TS-Head for
``conv4``). Variances and means come from a calibration set (``catre synth --seed 31``, 16 scenes,
SPD-profile inits with detector-like masks): the network inputs of the shipped preset refining it.

The network keeps its shape, so the emulation times nothing: the speed of a sliced network is
timed apart (``--time``: one iteration at batch 6, fp32, ``global_dim`` 1024 against 512 in
``pcl_net.conv4`` only, random weights, 7 interleaved rounds).

Scored on the held-out synthetic set of ``scripts/preset_eval.py`` (``catre synth --seed 777``),
preset ``fast`` in fp32, 5°2cm / IoU75. Writes OUT/prune_probe.json and prints a table.
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import time
from pathlib import Path
from typing import Any

import torch

from catre.data.formats.results import read_raw_results
from catre.data.inits.perturb import perturb_dataset
from catre.data.sim.masks import mask_profile
from catre.data.sim.synth import generate_dataset
from catre.eval.nocs import evaluate_nocs
from catre.model import build_model
from catre.model.catre import CATRE, Pose, focalize
from catre.model.pretrained import load_weights
from catre.pipeline import make_refiner, refine_dataset

WIDE = ("stn", "fstn", "conv4")


def make_set(out: Path, name: str, scenes: int, seed: int) -> tuple[Path, Path]:
    """A generated NOCS-layout set and its SPD-profile inits (detector-like masks), cached."""
    data, init = out / name, out / f"{name}_init"
    if not (data / "intrinsics.json").is_file():
        generate_dataset(data, scenes, seed=seed, workers=2, progress=False)
    if not init.is_dir():
        perturb_dataset(data, "spd", init, seed=0, mask_noise=mask_profile("maskrcnn"), progress=False)
    return data, init


def record_clouds(net: CATRE, entry: Any, data: Path, init: Path, out: Path) -> torch.Tensor:
    """The focalized clouds (observed and prior, ``(n, N, 3)``) the network sees while the shipped
    preset refines ``data``."""
    ref = make_refiner("catre", net, entry=entry, precision="fp32")
    clouds: list[torch.Tensor] = []
    inner = ref.iterate

    def recording(obs: torch.Tensor, prior: torch.Tensor, pose: Pose, iters: int | None = None):
        draws = obs.shape[0] // prior.shape[0]
        o, p = focalize(obs, prior.repeat(draws, 1, 1), pose)
        clouds.extend([o.detach(), p.detach()])
        return inner(obs, prior, pose, iters)

    ref.iterate = recording  # type: ignore[method-assign]
    refine_dataset(data, init, out, ref, progress=False, overwrite=True)
    return torch.cat(clouds)


def pooled_stats(net: CATRE, clouds: torch.Tensor) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """``{layer: (mean, variance)}`` over the clouds of each wide layer's pooled output, as the
    next layer reads it (after the bias; after the ReLU in a T-Net)."""
    enc, pooled = net.pcl_net, {k: [] for k in WIDE}
    layers = {"stn": enc.stn.conv3, "fstn": enc.fstn.conv3, "conv4": enc.conv4}
    hooks = [
        layer.register_forward_hook(lambda m, i, o, k=k: pooled[k].append(o.amax(dim=1) + m.bias))
        for k, layer in layers.items()
    ]  # the wide layers run without their bias (the max-pool identity of catre.model.pointnet)
    with torch.inference_mode():
        for i in range(0, len(clouds), 64):
            enc(clouds[i : i + 64])
    for h in hooks:
        h.remove()
    out = {}
    for k, v in pooled.items():
        g = torch.cat(v)
        g = g if k == "conv4" else torch.relu(g)
        out[k] = (g.mean(0), g.var(0))
    return out


def narrowed(net: CATRE, stats: dict[str, tuple[torch.Tensor, torch.Tensor]], keep: int) -> CATRE:
    """A copy of ``net`` whose wide layers keep their ``keep`` most important channels, the others
    constant at their mean (zero weights, the mean as bias: ``max(0) + b = b``)."""
    out = copy.deepcopy(net)
    enc, rot = out.pcl_net, out.rot_head
    g = net.config.global_dim
    readers = {
        "stn": enc.stn.fc1.weight,
        "fstn": enc.fstn.fc1.weight,
        "conv4": torch.cat(
            [
                rot.rot_head_x.layers[0].matrix[:, :g],
                rot.rot_head_y.layers[0].matrix[:, :g],
                out.ts_head.linears[0].weight[:, :g],
            ]
        ),
    }
    layers = {"stn": enc.stn.conv3, "fstn": enc.fstn.conv3, "conv4": enc.conv4}
    with torch.no_grad():
        for k, layer in layers.items():
            mean, var = stats[k]
            drop = torch.argsort(var * (readers[k] ** 2).sum(0), descending=True)[keep:]
            layer.weight[drop] = 0
            layer.bias[drop] = mean[drop]
    return out


def time_widths(rounds: int = 7, batch: int = 6) -> dict[str, float]:
    """Median ms per object of one iteration, ``pcl_net.conv4`` 1024 vs 512 wide (random weights)."""
    nets = {w: build_model("catre_256", global_dim=w).eval() for w in (1024, 512)}
    obs, pri, s = (
        torch.randn(batch, 256, 3) * 0.05,
        torch.randn(batch, 256, 3) * 0.05,
        torch.full((batch, 3), 0.1),
    )
    times: dict[int, list[float]] = {w: [] for w in nets}
    with torch.inference_mode():
        for r in range(rounds):
            for w in nets if r % 2 == 0 else reversed(list(nets)):
                nets[w](obs, pri, s)
                tic = time.perf_counter()
                for _ in range(5):
                    nets[w](obs, pri, s)
                times[w].append((time.perf_counter() - tic) / 5 / batch * 1e3)
    return {f"global_dim {w}": statistics.median(v) for w, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/prune_probe")
    ap.add_argument("--keep", type=int, nargs="+", default=[1024, 512, 256])
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--time", action="store_true", help="also time a network sliced to 512 in conv4")
    args = ap.parse_args()
    torch.set_num_threads(2)
    out = Path(args.out)
    net, entry = load_weights()
    net.eval()
    calib = make_set(out, "calib", 16, 31)
    stats = pooled_stats(net, record_clouds(net, entry, *calib, out / "calib_refined"))
    data, init = make_set(out, "heldout", args.scenes, 777)
    report: dict[str, Any] = {"keep": {}}
    print("| channels kept (of 1024) | 5°2cm | IoU75 |\n|---|---|---|")
    for k in args.keep:
        model = net if k >= net.config.global_dim else narrowed(net, stats, k)
        ref = make_refiner("catre", model, "fast", entry=entry, precision="fp32")
        refine_dataset(data, init, out / f"keep_{k}", ref, progress=False, overwrite=True)
        summ = evaluate_nocs(read_raw_results(out / f"keep_{k}")).summary()
        report["keep"][k] = {"5deg_2cm": summ["5deg_2cm"], "iou_75": summ["iou_75"]}
        print(f"| {k} | {summ['5deg_2cm']:.1f} | {summ['iou_75']:.1f} |", flush=True)
    if args.time:
        report["ms_per_object"] = time_widths()
        print(json.dumps(report["ms_per_object"], indent=1))
    out.mkdir(parents=True, exist_ok=True)
    (out / "prune_probe.json").write_text(json.dumps(report, indent=1, default=float) + "\n")


if __name__ == "__main__":
    main()
