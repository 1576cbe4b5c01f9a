"""Per-object training samples over any frame source (NOCS, BOP, in-memory frames).

Each item is one object of one frame: its observed points (back-projected depth inside its mask,
ball-filtered around the init pose, or around the ground truth when there is no init), its
category's shape prior, and the ground-truth pose. Only sampling lives here: the readers parse
the formats, :mod:`catre.data.observation` does the point maths.

Worker safety and determinism: the dataset holds paths and small arrays only (no open files) and
every random draw of item ``i`` comes from ``np.random.default_rng([seed, epoch, i])``, so the
samples do not depend on ``num_workers`` or on the order in which workers run.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch.utils.data import Dataset, default_collate

from ..checks import check_id
from ..geometry.boxes import model_box
from ..geometry.rotations import axis_angle_to_matrix, perturb_rotation
from ..geometry.symmetry import CATEGORIES, is_symmetric, y_symmetry_rotations
from .camera import Intrinsics
from .formats.bop import (
    BopModelInfo,
    BopScene,
    list_bop_frames,
    load_models_info,
    read_bop_frame,
    read_bop_scene,
)
from .formats.nocs import list_frames, read_annotations, read_frame
from .observation import observe_object
from .priors import axes_prior, box_prior, instance_prior, load_mean_shapes, resolve_prior
from .sim.masks import MaskNoise, corrupt_depth, corrupt_mask, mask_profile
from .types import Frame, ObjectAnnotation, ReadReport

__all__ = [
    "BopFrames",
    "FrameSource",
    "InitNoise",
    "MemoryFrames",
    "NocsFrames",
    "ObjectSampleDataset",
    "collate",
]

_log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- frame sources
@runtime_checkable
class FrameSource(Protocol):
    """Random access to frames: ``len``, cheap per-frame annotations, and the full frame."""

    def __len__(self) -> int: ...

    def annotations(self, index: int) -> list[ObjectAnnotation]:
        """Objects of frame ``index`` without reading images (used to index the dataset)."""
        ...

    def read(self, index: int) -> Frame:
        """Frame ``index`` with depth and masks."""
        ...


class MemoryFrames:
    """A :class:`FrameSource` over frames already in memory (e.g. synthetic scenes)."""

    def __init__(self, frames: Sequence[Frame]) -> None:
        self.frames = list(frames)

    def __len__(self) -> int:
        return len(self.frames)

    def annotations(self, index: int) -> list[ObjectAnnotation]:
        return list(self.frames[index].objects)

    def read(self, index: int) -> Frame:
        return self.frames[index]


class NocsFrames:
    """A :class:`FrameSource` over a REAL275 / CAMERA25 root (see :mod:`catre.data.formats.nocs`)."""

    def __init__(
        self,
        root: str | os.PathLike[str],
        split_file: str | os.PathLike[str] | None = None,
        intrinsics: Intrinsics | str | None = None,
        model_sizes: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        self.root = Path(root)
        self.frame_ids = list_frames(self.root, split_file)
        self.intrinsics = intrinsics
        self.model_sizes = model_sizes

    def __len__(self) -> int:
        return len(self.frame_ids)

    def annotations(self, index: int) -> list[ObjectAnnotation]:
        return read_annotations(self.root, self.frame_ids[index], model_sizes=self.model_sizes)

    def read(self, index: int) -> Frame:
        return read_frame(
            self.root, self.frame_ids[index], intrinsics=self.intrinsics, model_sizes=self.model_sizes
        )


class BopFrames:
    """A :class:`FrameSource` over the scenes of a BOP split directory (e.g. ``lm/test``)."""

    def __init__(
        self,
        split_dir: str | os.PathLike[str],
        models_info: str | os.PathLike[str] | Mapping[int, BopModelInfo],
        names: Mapping[int, str] | None = None,
    ) -> None:
        self.items = list_bop_frames(split_dir)
        # The json files are parsed here once (plain dicts, nothing left open).
        self.scenes: dict[Path, BopScene] = {
            sd: read_bop_scene(sd) for sd in dict.fromkeys(s for s, _ in self.items)
        }
        self.models_info = (
            dict(models_info) if isinstance(models_info, Mapping) else load_models_info(models_info)
        )
        self.names = names

    def __len__(self) -> int:
        return len(self.items)

    def annotations(self, index: int) -> list[ObjectAnnotation]:
        sd, im = self.items[index]
        return _bop_annotations(self.scenes[sd], im, self.models_info, self.names)

    def read(self, index: int) -> Frame:
        sd, im = self.items[index]
        return read_bop_frame(self.scenes[sd], im, self.models_info, self.names)


def _bop_annotations(
    scene: BopScene, im_id: int, models_info: Mapping[int, BopModelInfo], names: Mapping[int, str] | None
) -> list[ObjectAnnotation]:
    """Objects of one BOP image from ``scene_gt`` alone (no image read; same pose convention as
    :func:`read_bop_frame`, which validates them when the frame is read)."""
    out = []
    for g, e in enumerate(scene.gt.get(im_id, [])):
        where = f"{scene.scene_dir / 'scene_gt.json'}: image {im_id} entry {g} obj_id"
        oid = check_id(e.get("obj_id"), where)
        if oid not in models_info:
            continue
        info = models_info[oid]
        R = np.asarray(e["cam_R_m2c"], dtype=np.float64).reshape(3, 3)
        t = np.asarray(e["cam_t_m2c"], dtype=np.float64) * 1e-3 + R @ info.center
        name = names[oid] if names is not None and oid in names else f"obj_{oid:06d}"
        out.append(
            ObjectAnnotation(g, name, oid, R, t, info.size.copy(), extra={"symmetric": info.symmetric})
        )
    return out


# ----------------------------------------------------------------------------- init noise
@dataclass(frozen=True)
class InitNoise:
    """Training init = ground truth + Gaussian noise (DESIGN.md §5); one std drawn per sample.

    Attributes:
        rot_std_deg: rotation std choices (degrees; random axis, angle capped at ``max_rot_deg``).
        trans_std: translation std choices (metres, per axis).
        size_std: size std choices (metres, per axis).
        min_z: lower bound of the init depth (metres).
        min_size: lower bound of every init side length (metres).
        size_rel_std: relative size error std choices (log-normal per axis, 0.1 = about 10 %),
            applied after ``size_std`` when not empty. Real estimators are off by 8-25 % of the
            size, far more than the reference's centimetre noise; without it the TS-Head never
            sees a size error worth correcting.
        yaw_prob: share of samples whose rotation noise turns about the object's own y (up) axis
            instead of a random axis (same angle std). The reference's random axes leave the
            rotation about the up axis unlearned for camera, laptop and mug (docs/experiments/
            up_axis_rotation.md). It also draws symmetric objects, for which such a
            turn carries no loss.
    """

    rot_std_deg: tuple[float, ...] = (10.0, 5.0, 2.5, 1.25)
    trans_std: tuple[float, ...] = (0.02, 0.01, 0.005)
    size_std: tuple[float, ...] = (0.01, 0.005, 0.002)
    max_rot_deg: float = 45.0
    min_z: float = 0.1
    min_size: float = 0.04
    size_rel_std: tuple[float, ...] = ()
    yaw_prob: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.yaw_prob <= 1.0:
            raise ValueError(f"yaw_prob must be in [0, 1], got {self.yaw_prob}")

    def sample(
        self, R: np.ndarray, t: np.ndarray, size: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Noisy ``(R (3, 3), t (3,), size (3,))`` around the given pose."""
        rs = math.radians(float(rng.choice(self.rot_std_deg)))
        cap = math.radians(self.max_rot_deg)
        if self.yaw_prob and rng.random() < self.yaw_prob:  # drawn only when set (older streams)
            R_i = R @ axis_angle_to_matrix("y", float(np.clip(rng.normal() * rs, -cap, cap)))
        else:
            R_i = perturb_rotation(R, rs, rng, max_angle=cap, mode="axis")
        t_i = t + rng.normal(size=3) * float(rng.choice(self.trans_std))
        s_i = size + rng.normal(size=3) * float(rng.choice(self.size_std))
        if self.size_rel_std:  # drawn only when set: older configs keep their random stream
            s_i = s_i * np.exp(rng.normal(size=3) * float(rng.choice(self.size_rel_std)))
        t_i[2] = max(t_i[2], self.min_z)
        return R_i, t_i, np.maximum(s_i, self.min_size)


# ----------------------------------------------------------------------------- the dataset
PriorSpec = str | Mapping[str, np.ndarray]
DepthAugmentFn = Callable[[np.ndarray, np.ndarray, np.random.Generator], np.ndarray]


class ObjectSampleDataset(Dataset):
    """Per-object samples: ``dataset[i]`` is a dict of tensors for one object of one frame.

    Args:
        frames_source: a :class:`FrameSource` (:class:`NocsFrames`, :class:`BopFrames`,
            :class:`MemoryFrames`) or a sequence of :class:`Frame`.
        n_obs: observed points per sample (DESIGN.md §2: 1024).
        n_prior: prior points per sample (resampled to this count).
        prior: ``"mean_shape"`` (needs ``mean_shape_path``), ``"bundled"``, ``"box"`` (8 corners),
            ``"axes"`` (4 axis points), a dict ``category -> (M, 3)`` points (box side 1), or
            ``"instance"``: each object's own model (``instance_models``), the instance level.
        instance_models: for ``prior="instance"``, ``{model_name: (M, 3)}`` model points in metres
            in the frame of the annotations' poses (:func:`catre.data.formats.nocs.read_instance_models`).
        instance_prior: ``"fps"`` (``n_prior`` farthest model points) or ``"box"`` (the 8 corners
            of the model's tight box).
        include_categories: keep only the objects of these categories (None: all).
        seed: base seed; item ``i`` of epoch ``e`` uses ``default_rng([seed, e, i])``.
        init_noise: None (no init: ball around gt), True (DESIGN.md §5 :class:`InitNoise`) or an
            :class:`InitNoise`.
        ball: apply the ball filter around the init (or gt) pose.
        mean_shape_path: mean-shape file for ``prior="mean_shape"``.
        categories: names indexed by the ``category`` output; default the NOCS categories, or the
            sorted names found when some are not NOCS categories (BOP).
        max_fallback: when an object's observation fails, the next index is tried, at most this
            many times (every failure is counted in :attr:`report` and logged; with
            ``num_workers > 0`` each worker process counts its own failures).
        depth_augment: training-time depth augmentation ``(depth (H, W) float32 metres,
            mask (H, W) bool, rng) -> depth`` applied before back-projection (DESIGN.md §5).
        mask_noise: detector-like masks (:mod:`catre.data.sim.masks`): a profile (name or
            :class:`~catre.data.sim.masks.MaskNoise`) or ``{profile: weight}``, one drawn per sample;
            the sample is then observed through the corrupted mask and depth. None: exact masks.

    Item keys: ``points (n_obs, 3) float32`` camera frame, ``prior (n_prior, 3) float32`` object
    frame, ``R (3, 3)``, ``t (3,)``, ``size (3,)`` float32 ground truth, ``R_init``/``t_init``/
    ``size_init`` when ``init_noise`` is set, ``category`` int64 (index into :attr:`categories`),
    ``class_id`` int64, ``symmetric``/``handle_visible`` bool, ``inst_id`` int64, ``index`` int64
    (the item actually returned), ``frame_id`` str.

    Instance level (``prior="instance"``): the object frame is the model's tight box centred at
    0 (``t`` is the box centre, ``size`` the box, exact in ``size_init`` too), ``prior`` is in
    metres, and the items add ``model_points (128, 3)`` (the loss points, farthest-point
    sampled) and the model's symmetries ``sym_R (72, 3, 3)``, ``sym_t (72, 3)`` (rotations about
    the y axis in 5° steps for symmetric objects, identities otherwise).
    """

    #: symmetry candidates of the instance loss: y rotations in 5 degree steps
    N_SYMMETRIES = 72
    N_LOSS_POINTS = 128

    def __init__(
        self,
        frames_source: FrameSource | Sequence[Frame],
        n_obs: int = 1024,
        n_prior: int = 1024,
        prior: PriorSpec = "mean_shape",
        seed: int = 0,
        init_noise: InitNoise | bool | None = None,
        ball: bool = True,
        mean_shape_path: str | os.PathLike[str] | None = None,
        categories: Sequence[str] | None = None,
        max_fallback: int = 10,
        depth_augment: DepthAugmentFn | None = None,
        mask_noise: MaskNoise | str | Mapping[str, float] | None = None,
        instance_models: Mapping[str, np.ndarray] | None = None,
        instance_prior: str = "fps",
        include_categories: Sequence[str] | None = None,
    ) -> None:
        if n_obs < 1 or n_prior < 1:
            raise ValueError(f"n_obs and n_prior must be >= 1, got {n_obs}, {n_prior}")
        if isinstance(frames_source, FrameSource):
            self.source: FrameSource = frames_source
        elif isinstance(frames_source, Sequence) and all(isinstance(f, Frame) for f in frames_source):
            self.source = MemoryFrames(frames_source)
        else:
            raise ValueError("frames_source must be a FrameSource or a sequence of Frame")
        self.n_obs, self.n_prior, self.seed, self.ball = n_obs, n_prior, int(seed), ball
        self.init_noise = InitNoise() if init_noise is True else (init_noise or None)
        self.max_fallback = max_fallback
        self.depth_augment = depth_augment
        self.mask_mix = _mask_mix(mask_noise)
        self.epoch = 0
        self.report = ReadReport()

        # (frame index, inst_id) per object, from annotations only (no images are read here).
        self.index: list[tuple[int, int]] = []
        cats_found: list[str] = []
        keep = None if include_categories is None else set(include_categories)
        for fi in range(len(self.source)):
            for obj in self.source.annotations(fi):
                if keep is not None and obj.category not in keep:
                    continue
                self.index.append((fi, obj.inst_id))
                cats_found.append(obj.category)
        if keep is not None and not self.index:
            raise ValueError(f"include_categories={sorted(keep)}: no object of these categories in the data")
        if categories is None:
            found = set(cats_found)
            categories = CATEGORIES if found <= set(CATEGORIES) else sorted(found)
        self.categories: tuple[str, ...] = tuple(categories)
        missing = sorted(set(cats_found) - set(self.categories))
        if missing:
            raise ValueError(f"categories {missing} of the data are not in categories={self.categories}")
        self.instance = isinstance(prior, str) and prior == "instance"
        self.instance_prior = instance_prior
        self._models: dict[str, tuple[np.ndarray, ...]] = {}
        if self.instance:
            if instance_models is None:
                raise ValueError("prior='instance' needs instance_models ({model_name: (M, 3) points})")
            if instance_prior not in ("fps", "box"):
                raise ValueError(f"instance_prior must be 'fps' or 'box', got {instance_prior!r}")
            self.instance_models = instance_models
            self.priors = {}
        else:
            self.priors = self._resolve_priors(prior, sorted(set(cats_found)), mean_shape_path)

    def _instance_model(self, name: str) -> tuple[np.ndarray, ...]:
        """``(centre, size, prior, loss points)`` of one model, cached (deterministic per seed)."""
        if name not in self._models:
            if name not in self.instance_models:
                raise ValueError(f"instance_models has no model named {name!r}")
            pts = np.asarray(self.instance_models[name], np.float64)
            c, size = model_box(pts)
            p = (pts - c).astype(np.float32)
            prior = instance_prior(p, self.instance_prior, self.n_prior, seed=self.seed)
            loss_pts = instance_prior(p, "fps", self.N_LOSS_POINTS, seed=self.seed)
            self._models[name] = (c, size, prior, loss_pts)
        return self._models[name]

    # -- priors
    def _resolve_priors(
        self, prior: PriorSpec, cats: list[str], mean_shape_path: str | os.PathLike[str] | None
    ) -> dict[str, np.ndarray]:
        table: Mapping[str, np.ndarray] | None = None
        if isinstance(prior, Mapping):
            table = prior
        elif prior == "mean_shape":
            if mean_shape_path is None:
                raise ValueError("prior='mean_shape' needs mean_shape_path (the mean-shape pickle)")
            table = load_mean_shapes(mean_shape_path)
        elif prior in ("box", "axes"):
            pts = box_prior() if prior == "box" else axes_prior()
            table = dict.fromkeys(cats, pts)
        elif prior != "bundled":
            raise ValueError(f"prior must be 'mean_shape', 'bundled', 'box', 'axes' or a dict, got {prior!r}")
        out = {}
        for c in cats:
            if table is None:
                out[c] = resolve_prior(c, self.n_prior, seed=self.seed)[0]
            elif c not in table:
                raise ValueError(f"prior has no entry for category {c!r} (has {sorted(table)})")
            else:
                out[c] = resolve_prior(np.asarray(table[c]), self.n_prior, seed=self.seed)[0]
        return out

    # -- torch Dataset API
    def __len__(self) -> int:
        return len(self.index)

    def set_epoch(self, epoch: int) -> None:
        """Change the random stream (call before creating the epoch's DataLoader iterator)."""
        self.epoch = int(epoch)

    def __getitem__(self, i: int) -> dict[str, Any]:
        if not 0 <= i < len(self.index):
            raise IndexError(f"index {i} out of range for {len(self.index)} samples")
        last: Exception | None = None
        for k in range(self.max_fallback + 1):
            j = (i + k) % len(self.index)
            try:
                return self._sample(j)
            except ValueError as exc:
                fi, inst = self.index[j]
                last = exc
                self.report.skip("observation_failed", f"sample {j} (frame {fi}, instance {inst}): {exc}")
        raise ValueError(f"no valid sample found from index {i} after {self.max_fallback + 1} tries: {last}")

    def _sample(self, j: int) -> dict[str, Any]:
        fi, inst = self.index[j]
        rng = np.random.default_rng([self.seed, self.epoch, j])
        frame = self.source.read(fi)
        obj = next((o for o in frame.objects if o.inst_id == inst), None)
        if obj is None:
            raise ValueError(f"frame {frame.frame_id}: instance {inst} was dropped by the reader")
        out: dict[str, Any] = {}
        R_gt, t_gt, s_gt = obj.R, obj.t, obj.size
        if self.instance:  # the pose of the model's box centre, the size of its box
            centre, s_gt, prior, loss_pts = self._instance_model(obj.model_name)
            t_gt = obj.t + obj.R @ centre
        else:
            prior = self.priors[obj.category]
        R_c, t_c, s_c = R_gt, t_gt, s_gt
        if self.init_noise is not None:
            R_c, t_c, s_c = self.init_noise.sample(R_gt, t_gt, s_gt, rng)
            if self.instance:
                s_c = s_gt
            out.update(R_init=_f32(R_c), t_init=_f32(t_c), size_init=_f32(s_c))
        depth, depth_scale = frame.depth, frame.depth_scale
        mask = frame.instance_mask(inst)
        if self.mask_mix:
            profs, weights = self.mask_mix
            prof = profs[int(rng.choice(len(profs), p=weights))]
            if frame.mask is not None:
                bg = frame.background_id
                mask = corrupt_mask(frame.mask, inst, prof, rng, depth=depth, background_id=bg)
            if prof.touches_depth:
                metres = np.asarray(depth, np.float32) / np.float32(depth_scale)
                depth, depth_scale = corrupt_depth(metres, mask, prof, rng), 1.0
        if self.depth_augment is not None:
            depth = self.depth_augment(np.asarray(depth, np.float32) / np.float32(depth_scale), mask, rng)
            depth_scale = 1.0
        obs = observe_object(
            depth,
            frame.intrinsics,
            mask,
            t_c,
            s_c,
            n_points=self.n_obs,
            rng=rng,
            ball=self.ball,
            depth_scale=depth_scale,
        )
        if obj.category in CATEGORIES:
            sym = is_symmetric(obj.category, obj.handle_visible)
        else:
            sym = bool(obj.extra.get("symmetric", False))
        out.update(
            points=torch.from_numpy(np.ascontiguousarray(obs.points, dtype=np.float32)),
            prior=torch.from_numpy(prior.copy()),
            R=_f32(R_gt),
            t=_f32(t_gt),
            size=_f32(s_gt),
            category=torch.tensor(self.categories.index(obj.category), dtype=torch.int64),
            class_id=torch.tensor(obj.class_id, dtype=torch.int64),
            symmetric=torch.tensor(sym),
            handle_visible=torch.tensor(bool(obj.handle_visible)),
            inst_id=torch.tensor(inst, dtype=torch.int64),
            index=torch.tensor(j, dtype=torch.int64),
            frame_id=frame.frame_id,
        )
        if self.instance:
            K = self.N_SYMMETRIES
            if sym:  # about the y axis through the model origin, in the box-centred frame
                sym_R = y_symmetry_rotations(K)
                sym_t = sym_R @ centre - centre
            else:
                sym_R, sym_t = np.broadcast_to(np.eye(3), (K, 3, 3)), np.zeros((K, 3))
            out.update(model_points=torch.from_numpy(loss_pts.copy()), sym_R=_f32(sym_R), sym_t=_f32(sym_t))
        return out


def _mask_mix(
    spec: MaskNoise | str | Mapping[str, float] | None,
) -> tuple[list[MaskNoise], np.ndarray] | None:
    """``(profiles, probabilities)`` of a ``mask_noise`` argument, None for exact masks."""
    if spec is None:
        return None
    if isinstance(spec, (str, MaskNoise)):
        return [mask_profile(spec)], np.ones(1)
    if not spec:
        return None
    w = np.array([float(v) for v in spec.values()])
    if not (np.all(np.isfinite(w)) and np.all(w >= 0) and w.sum() > 0):
        raise ValueError(f"mask_noise weights must be non-negative with a positive sum, got {dict(spec)}")
    return [mask_profile(k) for k in spec], w / w.sum()


def _f32(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.asarray(a, dtype=np.float32).copy())


def collate(items: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Stack a list of items into a batch: tensors ``(B, ...)``, ``frame_id`` a list of str.

    All items must have the same keys (a dataset either has init poses or not)."""
    keys = set(items[0])
    if any(set(it) != keys for it in items):
        raise ValueError("collate: items have different keys")
    return default_collate(list(items))
