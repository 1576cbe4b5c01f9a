"""Training configuration: YAML files with ``section.key=value`` command-line overrides."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import yaml


@dataclass
class ModelSection:
    name: str = "catre"  # a name from catre.MODEL_CONFIGS
    overrides: dict[str, Any] = field(default_factory=dict)  # CatreConfig fields
    init: str | None = None  # start from this catre checkpoint (weights only)
    # Training-time gain on the TS-Head's s_init input (TSHead.set_size_gain); the network's
    # function and every saved state dict are unchanged. 1 = the paper.
    ts_size_gain: float = 1.0


@dataclass
class SynthSection:
    """How to generate a synthetic split when its root does not exist yet (``catre synth``)."""

    scenes: int = 100
    seed: int = 0
    frames: int = 1
    min_objects: int = 2
    max_objects: int = 6
    models: list[str] = field(default_factory=list)  # extra models, e.g. real_train_spd.pkl
    exclude_models: list[str] = field(default_factory=list)  # model names left out (held-out test)
    abs_scale: str | None = None
    model_prob: float = 0.5
    camera: str = "real275"
    workers: int = 2


@dataclass
class SplitSection:
    root: str = ""
    split_file: str | None = None
    intrinsics: str | None = None  # real275 | camera25 | None (from the root)
    synth: SynthSection | None = None
    max_objects: int | None = None  # use at most this many objects (validation)


@dataclass
class DataSection:
    train: SplitSection = field(default_factory=SplitSection)
    val: SplitSection | None = None
    prior: str = "bundled"  # bundled | mean_shape | box | axes
    mean_shape_path: str | None = None
    workers: int = 1
    #: detector-like masks in training (catre.data.sim.masks): {profile: weight}, one drawn per sample
    mask_noise: dict[str, float] = field(default_factory=dict)
    #: train on the objects of these categories only (empty: all), e.g. the unseen-category study
    include_categories: list[str] = field(default_factory=list)


@dataclass
class NoiseSection:
    """Training init = ground truth + noise (DESIGN.md §5): one std drawn per sample from each table."""

    rot_std_deg: list[float] = field(default_factory=lambda: [10.0, 5.0, 2.5, 1.25])
    trans_std: list[float] = field(default_factory=lambda: [0.02, 0.01, 0.005])
    size_std: list[float] = field(default_factory=lambda: [0.01, 0.005, 0.002])
    max_rot_deg: float = 45.0
    min_z: float = 0.1
    min_size: float = 0.04
    size_rel_std: list[float] = field(default_factory=list)  # relative size noise (log-normal), off
    yaw_prob: float = 0.0  # share of rotation noise about the object's up axis (InitNoise.yaw_prob)


@dataclass
class AugmentSection:
    """Depth and pose augmentation (DESIGN.md §5)."""

    depth: bool = True
    zero_fill_std: float = 0.1
    drop_prob: float = 0.5
    drop_frac: float = 0.2
    noise_prob: float = 0.9
    noise_level: float = 0.01
    stretch_prob: float = 0.5
    stretch_range: list[float] = field(default_factory=lambda: [0.8, 1.2])
    rt_prob: float = 0.5
    rot_deg: float = 15.0
    shift_xy: float = 0.005
    shift_z: float = 0.025


@dataclass
class OptimSection:
    batch_size: int = 16
    epochs: float = 120
    max_steps: int | None = None  # overrides epochs when set
    iters: int = 4
    iters_warmup_epochs: float = 4  # iterations grow 1 -> iters over these epochs
    lr: float = 1e-4
    weight_decay: float = 0.0
    optimizer: str = "ranger"  # ranger | adam
    warmup_iters: int = 1000
    warmup_factor: float = 0.001
    anneal_point: float = 0.72
    precision: str = "bf16"  # bf16 | fp32 (autocast; master weights fp32)
    seed: int = 0
    loss_weights: dict[str, float] = field(
        default_factory=lambda: {"pm": 1.0, "rot": 1.0, "trans": 1.0, "size": 1.0}
    )
    #: False: every object is scored by the non-symmetric loss, so the rotation about a symmetry
    #: axis is asked for too; a network that cannot see it learns to leave it as it is (the
    #: unseen-category study, docs/experiments/instance_level.md)
    symmetric_loss: bool = True


@dataclass
class LogSection:
    out_dir: str = "runs/catre"
    checkpoint_every_steps: int = 500
    checkpoint_every_minutes: float = 10.0
    val_every_steps: int = 2000
    log_every_steps: int = 20
    tensorboard: bool = True


@dataclass
class TrainConfig:
    model: ModelSection = field(default_factory=ModelSection)
    data: DataSection = field(default_factory=DataSection)
    noise: NoiseSection = field(default_factory=NoiseSection)
    augment: AugmentSection = field(default_factory=AugmentSection)
    optim: OptimSection = field(default_factory=OptimSection)
    log: LogSection = field(default_factory=LogSection)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def dump(self, path: str | os.PathLike) -> None:
        Path(path).write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))


def _build(cls: type, data: Any, where: str) -> Any:
    if data is None:
        return None
    if not isinstance(data, dict):
        raise ValueError(f"config section '{where}' must be a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(
            f"unknown config key(s) in '{where}': {', '.join(unknown)} (known: {', '.join(fields)})"
        )
    kwargs = {}
    hints = {  # nested sections
        (TrainConfig, "model"): ModelSection, (TrainConfig, "data"): DataSection,
        (TrainConfig, "noise"): NoiseSection, (TrainConfig, "augment"): AugmentSection,
        (TrainConfig, "optim"): OptimSection, (TrainConfig, "log"): LogSection,
        (DataSection, "train"): SplitSection, (DataSection, "val"): SplitSection,
        (SplitSection, "synth"): SynthSection,
    }  # fmt: skip
    for k, v in data.items():
        sub = hints.get((cls, k))
        name = f"{where}.{k}" if where else k
        if sub:
            kwargs[k] = _build(sub, v, name)
            continue
        default = fields[k].default
        if isinstance(default, float) and isinstance(v, (int, str)) and not isinstance(v, bool):
            try:  # YAML 1.1 reads 1e-4 as a string
                v = float(v)
            except ValueError as exc:
                raise ValueError(f"config key '{name}' must be a number, got {v!r}") from exc
        kwargs[k] = v
    return cls(**kwargs)


def config_from_dict(d: dict[str, Any]) -> TrainConfig:
    """Build a :class:`TrainConfig`; unknown keys are errors that name them."""
    return _build(TrainConfig, d, "")


def apply_overrides(d: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``a.b.c=value`` overrides (values parsed as YAML) to a nested dict, in place."""
    for ov in overrides:
        if "=" not in ov:
            raise ValueError(f"override {ov!r} is not of the form section.key=value")
        key, raw = ov.split("=", 1)
        parts = key.strip().split(".")
        if any(not part.strip() for part in parts):
            raise ValueError(f"override {ov!r}: empty key (expected section.key=value, e.g. optim.lr=1e-3)")
        node = d
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"override {ov!r}: '{p}' is not a section")
        try:
            node[parts[-1]] = _parse_value(raw)
        except yaml.YAMLError as exc:
            detail = str(exc).splitlines()[0]
            raise ValueError(f"override {ov!r}: the value is not valid YAML ({detail})") from exc
    return d


def _parse_value(raw: str) -> Any:
    value = yaml.safe_load(raw)
    if isinstance(value, str):  # YAML 1.1 reads "3e-4" (no dot) as a string
        try:
            return float(value)
        except ValueError:
            pass
    return value


def resolve_config_path(name_or_path: str) -> Path:
    """A config file path, or the name of a config shipped with catre (``synth_cpu``, ``real275``...)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    shipped = resources.files("catre") / "configs" / f"{name_or_path.removesuffix('.yaml')}.yaml"
    if shipped.is_file():
        return Path(str(shipped))
    names = sorted(f.name.removesuffix(".yaml") for f in (resources.files("catre") / "configs").iterdir()
                   if f.name.endswith(".yaml"))  # fmt: skip
    raise FileNotFoundError(f"config not found: {name_or_path} (shipped configs: {', '.join(names)})")


def load_config(name_or_path: str, overrides: list[str] | None = None) -> TrainConfig:
    """Load a YAML training config and apply command-line overrides."""
    path = resolve_config_path(name_or_path)
    try:
        d = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(d, dict):
        raise ValueError(f"{path}: a training config must be a mapping")
    return config_from_dict(apply_overrides(d, overrides or []))
