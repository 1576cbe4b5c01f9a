"""``catre train``: the paper's training protocol (DESIGN.md §4-§5), resumable and distributed.

- One model for all categories; init poses = ground truth + noise; iterations grow 1 -> 4 over the
  first epochs; each iteration starts from the previous (detached) prediction; the loss is summed
  over iterations.
- Resumable exactly: every random draw depends on (seed, epoch, index) for samples and on
  (seed, step, rank) for augmentations, so a checkpoint needs only model, optimizer, scheduler and
  step. Checkpoints are written atomically; a killed run loses at most the steps since the last.
- Distributed with ``torchrun`` (gloo on CPU, nccl on GPU): ranks see disjoint shards of each
  epoch and average gradients through DistributedDataParallel.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader
from tqdm.auto import tqdm

from ..checks import check_device
from ..data.camera import NAMED_INTRINSICS
from ..data.dataset import InitNoise, NocsFrames, ObjectSampleDataset, collate
from ..data.formats.nocs import read_instance_models
from ..data.io import claim_output
from ..data.sim.shapes import load_point_models, point_model_to_shape
from ..data.sim.synth import SynthConfig, generate_dataset
from ..eval.nocs import iou_3d_nocs
from ..eval.pose import pose_accuracy, rotation_error_deg, translation_error_cm
from ..model.catre import CATRE, Pose
from ..model.checkpoint import (
    TRAIN_STATE_FORMAT,
    atomic_save,
    load_checkpoint,
    read_torch_file,
    save_checkpoint,
    transfer_weights,
)
from ..model.config import get_config
from .augment import DepthAugment, augment_batch
from .config import SplitSection, TrainConfig
from .losses import LossWeights, catre_losses, instance_losses, total_loss
from .sampler import EpochBatchSampler
from .schedule import lr_factor, train_iterations

log = logging.getLogger("catre.train")
LAST = "last.pt"
FINAL = "model_final.pt"


# ----------------------------------------------------------------------------- distributed
@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> Dist:
    """Join the process group when launched by ``torchrun`` (``WORLD_SIZE`` > 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def _barrier(d: Dist) -> None:
    if d.world > 1:
        dist.barrier()


# ----------------------------------------------------------------------------- the step module
class TrainStep(nn.Module):
    """All iterations of one batch and their summed loss, in one ``forward`` (one DDP call)."""

    def __init__(self, net: CATRE, weights: LossWeights, symmetric_loss: bool = True) -> None:
        super().__init__()
        self.net = net
        self.weights = weights
        self.symmetric_loss = symmetric_loss

    def forward(self, batch: dict[str, torch.Tensor], iters: int) -> tuple[torch.Tensor, dict[str, Any]]:
        pose = Pose(batch["R_init"], batch["t_init"], batch["size_init"])
        poses = self.net.iterate(batch["points"], batch["prior"], pose, iters=iters, detach=True)
        terms: dict[str, torch.Tensor] = {}
        symmetric, sym_R, sym_t = batch["symmetric"], batch.get("sym_R"), batch.get("sym_t")
        if not self.symmetric_loss:  # every object non-symmetric: the identity is the only candidate
            symmetric = torch.zeros_like(symmetric)
            if sym_R is not None and sym_t is not None:
                sym_R, sym_t = (
                    torch.eye(3).to(sym_R).expand(len(sym_R), 1, 3, 3),
                    torch.zeros_like(sym_t[:, :1]),
                )
        for p in poses:
            if self.net.config.instance:
                it = instance_losses(p.R, p.t, batch["R"], batch["t"], batch["model_points"], sym_R, sym_t,
                                     self.weights)  # fmt: skip
            else:
                it = catre_losses(*p, batch["R"], batch["t"], batch["size"], batch["prior"], symmetric,
                                  self.weights)  # fmt: skip
            for k, v in it.items():
                terms[k] = terms.get(k, 0.0) + v
        return total_loss(terms), {"terms": terms, "poses": poses}


# ----------------------------------------------------------------------------- data
def prepare_split(split: SplitSection, name: str, d: Dist) -> Path:
    """The split's root; a missing or incomplete synthetic split is generated (or resumed) first,
    by rank 0. A split made by a recipe is complete once its ``synth_info.json`` exists (written
    last); a half-written one is resumed, never trained on."""
    root = Path(split.root)
    if not split.root:
        raise ValueError(f"data.{name}.root is not set")
    has_frames = root.is_dir() and any(root.glob("scene_*"))
    ready = has_frames and (split.synth is None or (root / "synth_info.json").is_file())
    if not ready:
        if split.synth is None:
            raise FileNotFoundError(f"data.{name}.root {root} does not exist and has no 'synth' recipe")
        if d.main:
            _generate(split, root)
        _barrier(d)
    return root


def _generate(split: SplitSection, root: Path) -> None:
    s = split.synth
    assert s is not None
    models: list = []
    for path in s.models:
        if not Path(path).is_file():
            log.warning("synth model file %s not found: generating procedural shapes only", path)
            continue
        models += [
            point_model_to_shape(m)
            for m in load_point_models(path, s.abs_scale)
            if m.name not in set(s.exclude_models)
        ]
    cfg = SynthConfig(
        intrinsics=NAMED_INTRINSICS[s.camera], frames_per_scene=s.frames, min_objects=s.min_objects,
        max_objects=s.max_objects, user_models=tuple(models), user_model_prob=s.model_prob,
    )  # fmt: skip
    log.info("generating %d synthetic scenes into %s", s.scenes, root)
    generate_dataset(root, s.scenes, seed=s.seed, config=cfg, workers=s.workers, progress=True)


def build_dataset(cfg: TrainConfig, split: SplitSection, root: Path, train: bool, seed: int,
                  n_obs: int, n_prior: int) -> ObjectSampleDataset:  # fmt: skip
    n = cfg.noise
    noise = InitNoise(
        rot_std_deg=tuple(n.rot_std_deg), trans_std=tuple(n.trans_std), size_std=tuple(n.size_std),
        max_rot_deg=n.max_rot_deg, min_z=n.min_z, min_size=n.min_size, size_rel_std=tuple(n.size_rel_std),
        yaw_prob=n.yaw_prob,
    )  # fmt: skip
    a = cfg.augment
    depth_aug = (
        DepthAugment(a.zero_fill_std, a.drop_prob, a.drop_frac, a.noise_prob, a.noise_level)
        if train and a.depth
        else None
    )
    source = NocsFrames(root, split.split_file, intrinsics=split.intrinsics)
    model_cfg = get_config(cfg.model.name, **cfg.model.overrides)
    instance = model_cfg.instance
    if instance != (cfg.data.prior == "instance"):
        raise ValueError(
            f"data.prior={cfg.data.prior!r} does not fit model {cfg.model.name!r}: instance-level "
            "networks train with data.prior=instance, category-level ones with a category prior"
        )  # fmt: skip
    return ObjectSampleDataset(
        source, n_obs=n_obs, n_prior=n_prior, prior=cfg.data.prior, seed=seed, init_noise=noise,
        mean_shape_path=cfg.data.mean_shape_path, depth_augment=depth_aug,
        mask_noise=cfg.data.mask_noise if train and cfg.data.mask_noise else None,
        instance_models=read_instance_models(root) if instance else None,
        instance_prior=model_cfg.instance_prior,
        include_categories=cfg.data.include_categories or None,
    )  # fmt: skip


def _to(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {
        k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()
    }


# ----------------------------------------------------------------------------- validation
@torch.no_grad()
def validate(net: CATRE, loader: DataLoader, iters: int, device: torch.device, bf16: bool,
             max_objects: int | None = None) -> dict[str, float]:  # fmt: skip
    """Per-object accuracy of the init and of every iteration on a validation split.

    Returns ``{f"{metric}/iter{k}": value}`` for k = 0 (init) .. iters, metrics ``R_err`` (deg,
    symmetry-aware), ``t_err`` (cm), ``s_err`` (cm), ``5deg2cm``, ``5deg5cm``, ``10deg5cm`` and
    ``iou75`` (percent, the corrected NOCS 3D IoU), and ``n_objects``.
    """
    # The metrics are catre.eval's, so validation and `catre eval` define them once.

    net.eval()
    rows: list[list[np.ndarray]] = [[] for _ in range(iters + 1)]
    seen = 0
    for batch in loader:
        batch = _to(batch, device)
        pose = Pose(batch["R_init"], batch["t_init"], batch["size_init"])
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            poses = [pose, *net.iterate(batch["points"], batch["prior"], pose, iters=iters)]
        R_gt, t_gt, s_gt = (batch[key].float().cpu().numpy() for key in ("R", "t", "size"))
        sym = batch["symmetric"].bool().cpu().numpy()
        for k, p in enumerate(poses):
            R, t, s = (x.float().cpu().numpy() for x in p)
            r_err = rotation_error_deg(R, R_gt, sym)
            t_err = translation_error_cm(t, t_gt)
            s_err = translation_error_cm(s, s_gt)  # the same Euclidean cm distance, of the box sides
            ious = []
            for i in range(len(R)):
                RT_p, RT_g = np.eye(4), np.eye(4)
                RT_p[:3, :3], RT_p[:3, 3] = R[i], t[i]
                RT_g[:3, :3], RT_g[:3, 3] = R_gt[i], t_gt[i]
                ious.append(iou_3d_nocs(RT_p, RT_g, s[i], s_gt[i], bool(sym[i])))
            rows[k].append(np.stack([r_err, t_err, s_err, np.asarray(ious)], 1))
        seen += len(batch["t"])
        if max_objects and seen >= max_objects:
            break
    out: dict[str, float] = {"n_objects": float(seen)}
    for k, chunks in enumerate(rows):
        a = np.concatenate(chunks)
        r, t, s, iou = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
        out.update({
            f"R_err/iter{k}": float(np.mean(r)), f"t_err/iter{k}": float(np.mean(t)),
            f"s_err/iter{k}": float(np.mean(s)),
            f"5deg2cm/iter{k}": pose_accuracy(r, t, 5, 2),
            f"5deg5cm/iter{k}": pose_accuracy(r, t, 5, 5),
            f"10deg5cm/iter{k}": pose_accuracy(r, t, 10, 5),
            f"iou75/iter{k}": 100 * float(np.mean(iou > 0.75)),
        })  # fmt: skip
    net.train()
    return out


# ----------------------------------------------------------------------------- the trainer
@dataclass
class TrainResult:
    steps: int
    total_steps: int
    seconds: float
    checkpoint: Path | None
    final: bool
    last_metrics: dict[str, float] = field(default_factory=dict)


def params_digest(model: nn.Module) -> str:
    """SHA-256 of all parameters' bytes (replica consistency checks)."""
    h = hashlib.sha256()
    for _, p in sorted(model.state_dict().items()):
        h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


class Trainer:
    """Runs :class:`TrainConfig` (see the module docstring)."""

    def __init__(
        self,
        cfg: TrainConfig,
        *,
        resume: bool = False,
        max_minutes: float | None = None,
        device: str = "cpu",
        on_step: Callable[[int, dict[str, float]], None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.device = check_device(device)
        self.dist = init_distributed(self.device)
        self.resume = resume
        self.max_minutes = max_minutes
        self.on_step = on_step
        self.out = Path(cfg.log.out_dir)
        if self.dist.main:
            self.out.mkdir(parents=True, exist_ok=True)

    def _build_optimizer(self, net: nn.Module) -> torch.optim.Optimizer:
        o = self.cfg.optim
        if o.optimizer == "ranger":
            try:
                from pytorch_ranger import Ranger
            except ImportError as exc:
                raise ValueError(
                    "optim.optimizer=ranger needs pytorch-ranger: pip install catre[train]"
                ) from exc
            return Ranger(net.parameters(), lr=o.lr, weight_decay=o.weight_decay)
        if o.optimizer == "adam":
            return torch.optim.Adam(net.parameters(), lr=o.lr, weight_decay=o.weight_decay)
        raise ValueError(f"optim.optimizer must be 'ranger' or 'adam', got {o.optimizer!r}")

    def run(self) -> TrainResult:
        """Train to ``optim.max_steps`` (or ``max_minutes``), writing checkpoints to ``log.out_dir``.

        The main process holds ``log.out_dir`` for the run (:func:`catre.data.io.claim_output`):
        a second training into it at the same time is refused instead of mixing checkpoints.
        """
        if not self.dist.main:
            return self._train()
        with claim_output(self.out, what="log.out_dir"):
            return self._train()

    def _train(self) -> TrainResult:
        cfg, d, dev = self.cfg, self.dist, self.device
        o = cfg.optim
        if o.precision not in ("bf16", "fp32"):
            raise ValueError(f"optim.precision must be 'bf16' or 'fp32', got {o.precision!r}")
        torch.manual_seed(o.seed)
        model_cfg = get_config(cfg.model.name, **cfg.model.overrides)
        net = CATRE(model_cfg).to(dev)
        net.ts_head.set_size_gain(cfg.model.ts_size_gain)
        if cfg.model.init:
            init_net, _ = load_checkpoint(cfg.model.init)
            if init_net.config.replace(meta={}) == model_cfg.replace(meta={}):
                net.load_state_dict(init_net.state_dict())
            else:  # another network (e.g. category -> instance level): what fits is transferred
                for note in transfer_weights(init_net, net):
                    log.info("model.init %s: %s", cfg.model.init, note)
        train_root = prepare_split(cfg.data.train, "train", d)
        ds = build_dataset(cfg, cfg.data.train, train_root, True, o.seed, model_cfg.n_obs, model_cfg.n_prior)
        per_epoch = EpochBatchSampler.batches_per_epoch(len(ds), o.batch_size, d.world)
        if per_epoch == 0:
            raise ValueError(
                f"{len(ds)} training objects are fewer than one batch ({o.batch_size} x {d.world})"
            )
        total = int(o.max_steps) if o.max_steps else max(1, math.ceil(o.epochs * per_epoch))
        val_loader = None
        if cfg.data.val is not None:
            val_root = prepare_split(cfg.data.val, "val", d)
            val_ds = build_dataset(cfg, cfg.data.val, val_root, False, o.seed + 7919, model_cfg.n_obs,
                                   model_cfg.n_prior)  # fmt: skip
            val_loader = DataLoader(val_ds, batch_size=32, shuffle=False, num_workers=cfg.data.workers,
                                    collate_fn=collate)  # fmt: skip

        step_module = TrainStep(net, LossWeights(**o.loss_weights), symmetric_loss=o.symmetric_loss)
        runner: nn.Module = step_module
        if d.world > 1:
            runner = nn.parallel.DistributedDataParallel(
                step_module, device_ids=[d.local_rank] if dev.type == "cuda" else None
            )
        opt = self._build_optimizer(net)
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda s: lr_factor(s, total, o.warmup_iters, o.warmup_factor, o.anneal_point)
        )
        step = 0
        ckpt_path = self.out / LAST
        if self.resume and ckpt_path.is_file():
            state = read_torch_file(ckpt_path)
            net.load_state_dict(state["model"])
            opt.load_state_dict(state["optimizer"])
            sched.load_state_dict(state["scheduler"])
            step = int(state["step"])
            if d.main:
                log.info("resumed from %s at step %d", ckpt_path, step)
        elif self.resume and d.main:
            log.info("no checkpoint at %s: starting from scratch", ckpt_path)
        if d.main:
            cfg.dump(self.out / "config.yaml")

        writer = self._writer() if d.main else None
        bar = None
        if d.main:
            bar = tqdm(total=total, initial=step, desc="catre train", unit="step", dynamic_ncols=True)
        t_start = time.monotonic()
        last_ckpt_time = t_start
        deadline = t_start + 60 * self.max_minutes if self.max_minutes else None
        metrics: dict[str, float] = {}
        bf16 = o.precision == "bf16"
        a = cfg.augment
        stopped_early = False
        net.train()
        while step < total:
            epoch, start = divmod(step, per_epoch)
            ds.set_epoch(epoch)
            sampler = EpochBatchSampler(len(ds), o.batch_size, o.seed, epoch, d.rank, d.world, start)
            loader = DataLoader(ds, batch_sampler=sampler, num_workers=cfg.data.workers, collate_fn=collate,
                                persistent_workers=False)  # fmt: skip
            for batch in loader:
                batch = _to(batch, dev)
                g = torch.Generator().manual_seed(
                    int(np.random.SeedSequence([o.seed, step, d.rank]).generate_state(1)[0])
                )
                batch = augment_batch(batch, g, a.stretch_prob, tuple(a.stretch_range), a.rt_prob, a.rot_deg,
                                      a.shift_xy, a.shift_z)  # fmt: skip
                iters = train_iterations(step / per_epoch, o.iters, o.iters_warmup_epochs)
                opt.zero_grad(set_to_none=True)
                with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
                    loss, aux = runner(batch, iters)
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"non-finite loss {loss.item()} at step {step}")
                loss.backward()
                opt.step()
                sched.step()
                step += 1
                metrics = {"loss": float(loss.detach()), "lr": sched.get_last_lr()[0], "iters": float(iters)}
                metrics.update({k: float(v.detach()) for k, v in aux["terms"].items()})
                if d.main:
                    self._log_step(writer, step, metrics, aux, batch, cfg.log.log_every_steps)
                    bar.update(1)
                    bar.set_postfix(loss=f"{metrics['loss']:.4f}", lr=f"{metrics['lr']:.2e}", it=iters)
                if self.on_step:
                    self.on_step(step, metrics)
                now = time.monotonic()
                out_of_time = deadline is not None and now >= deadline
                due = now - last_ckpt_time >= 60 * cfg.log.checkpoint_every_minutes
                if step % cfg.log.checkpoint_every_steps == 0 or due or out_of_time or step == total:
                    self._save(net, opt, sched, step, total, model_cfg)
                    last_ckpt_time = now
                if (
                    val_loader is not None
                    and d.main
                    and (step % cfg.log.val_every_steps == 0 or step == total)
                ):
                    vm = validate(net, val_loader, o.iters, dev, bf16, cfg.data.val.max_objects)
                    for k, v in vm.items():
                        writer and writer.add_scalar(f"val/{k}", v, step)
                    log.info(
                        "step %d validation: %s", step, json.dumps({k: round(v, 3) for k, v in vm.items()})
                    )
                    metrics.update({f"val/{k}": v for k, v in vm.items()})
                if out_of_time:
                    stopped_early = step < total
                    break
                if step >= total:
                    break
            if stopped_early:
                break
        if bar is not None:
            bar.close()
        final = step >= total
        ck = self.out / LAST if d.main else None
        if d.main and final:
            save_checkpoint(self.out / FINAL, net, extra={"step": step, "train_config": cfg.to_dict()})
            ck = self.out / FINAL
        self._check_replicas(net)
        if writer is not None:
            writer.close()
        return TrainResult(step, total, time.monotonic() - t_start, ck, final, metrics)

    # -- helpers
    def _writer(self) -> Any:
        if not self.cfg.log.tensorboard:
            return None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            log.warning("tensorboard is not installed: no TensorBoard scalars (pip install catre[train])")
            return None
        return SummaryWriter(str(self.out / "tb"))

    @torch.no_grad()
    def _log_step(self, writer: Any, step: int, metrics: dict[str, float], aux: dict[str, Any],
                  batch: dict[str, torch.Tensor], every: int) -> None:  # fmt: skip
        if writer is None or step % every:
            return
        for k, v in metrics.items():
            writer.add_scalar(f"train/{k}", v, step)

        sym = batch["symmetric"].bool().cpu().numpy()
        R_gt = batch["R"].float().cpu().numpy()
        for k, p in enumerate(aux["poses"]):
            R, t, s = (x.float() for x in p)
            r = rotation_error_deg(R.cpu().numpy(), R_gt, sym)
            writer.add_scalar(f"train_err/R_deg_iter{k + 1}", float(r.mean()), step)
            writer.add_scalar(
                f"train_err/t_cm_iter{k + 1}", float((t - batch["t"]).norm(dim=1).mean() * 100), step
            )
            writer.add_scalar(
                f"train_err/s_cm_iter{k + 1}", float((s - batch["size"]).norm(dim=1).mean() * 100), step
            )

    def _save(
        self, net: CATRE, opt: torch.optim.Optimizer, sched: Any, step: int, total: int, model_cfg: Any
    ) -> None:
        if not self.dist.main:
            return
        atomic_save(
            {
                "format": TRAIN_STATE_FORMAT, "version": 1, "step": step, "total_steps": total,
                "config": model_cfg.to_dict(), "model": net.state_dict(), "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(), "train_config": self.cfg.to_dict(),
            },
            self.out / LAST,
        )  # fmt: skip
        self.cfg.dump(self.out / "config.yaml")

    def _check_replicas(self, net: CATRE) -> None:
        """After distributed training every replica must hold identical weights: verify it."""
        d = self.dist
        if d.world <= 1:
            return
        digest = params_digest(net)
        digests: list[str | None] = [None] * d.world
        dist.all_gather_object(digests, digest)
        if d.main:
            (self.out / "replicas.json").write_text(json.dumps({"digests": digests}, indent=1))
            if len(set(digests)) != 1:
                raise RuntimeError(f"replicas diverged: parameter digests {digests}")
