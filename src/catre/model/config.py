"""Network configurations: the paper's model and its ablation variants, by name."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

RotHeadType = Literal["two_branch", "single"]
RotPool = Literal["conv_p", "max", "avg"]
Level = Literal["category", "instance"]
InstancePrior = Literal["fps", "box"]


@dataclass(frozen=True)
class CatreConfig:
    """Everything that fixes the network's shape and behaviour.

    The defaults are the paper's model (``catre``): N_o = N_p = 1024, shared PointNet encoder with
    both T-Nets, the two-branch Rot-Head aggregated by ``conv_p``, the TS-Head fed with the
    observed-cloud feature and the initial size, focalized inputs, 4 test-time iterations.
    """

    n_obs: int = 1024  # N_o, observed points per object
    n_prior: int = 1024  # N_p, prior points
    iters: int = 4  # test-time iterations
    input_transform: bool = True  # PointNet input T-Net (``stn``)
    feature_transform: bool = True  # PointNet feature T-Net (``fstn``)
    share_encoder: bool = True  # False: a second encoder ``prior_net`` for the prior
    rot_head: RotHeadType = "two_branch"  # "single": one branch predicts the whole 6D vector
    rot_pool: RotPool = "conv_p"  # how per-point rotation votes are aggregated
    ts_prior_feature: bool = False  # TS-Head also sees the max-pooled prior feature
    ts_init_size: bool = True  # TS-Head sees s_init
    focalize: bool = True  # False: camera-frame inputs (no centring on t_init)
    # "instance": the paper's instance-level network (supplementary): the prior is the object's
    # own model points in metres (P_hat = R p, no size), the TS-Head is a T-Head (no size input
    # or output); ``instance_prior`` says how the refiner derives the prior from the model:
    # ``n_prior`` farthest points ("fps") or the 8 corners of its tight box ("box").
    level: Level = "category"
    instance_prior: InstancePrior = "fps"
    global_dim: int = 1024
    point_dim: int = 64
    feat_dim: int = 256
    gn_groups: int = 32
    meta: dict[str, Any] = field(default_factory=dict, compare=False)  # free-form notes

    def __post_init__(self) -> None:
        for name in ("n_obs", "n_prior", "iters", "global_dim", "point_dim", "feat_dim", "gn_groups"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"CatreConfig.{name} must be a positive int, got {v!r}")
        if self.rot_head not in ("two_branch", "single"):
            raise ValueError(f"CatreConfig.rot_head must be 'two_branch' or 'single', got {self.rot_head!r}")
        if self.rot_pool not in ("conv_p", "max", "avg"):
            raise ValueError(f"CatreConfig.rot_pool must be 'conv_p', 'max' or 'avg', got {self.rot_pool!r}")
        if self.level not in ("category", "instance"):
            raise ValueError(f"CatreConfig.level must be 'category' or 'instance', got {self.level!r}")
        if self.instance_prior not in ("fps", "box"):
            raise ValueError(
                f"CatreConfig.instance_prior must be 'fps' or 'box', got {self.instance_prior!r}"
            )
        if self.level == "instance" and self.ts_init_size:
            raise ValueError("CatreConfig: an instance-level network has no size input (ts_init_size=False)")
        if self.level == "instance" and self.instance_prior == "box" and self.n_prior != 8:
            raise ValueError(f"CatreConfig: the box prior has 8 points, got n_prior={self.n_prior}")
        if self.feat_dim % self.gn_groups:
            raise ValueError(f"feat_dim {self.feat_dim} is not divisible by gn_groups {self.gn_groups}")

    @property
    def feature_dim(self) -> int:
        """Per-point encoder output: global + per-point feature (1088 in the paper)."""
        return self.global_dim + self.point_dim

    @property
    def n_points(self) -> int:
        """N_o + N_p: the point-index length that ``conv_p`` is tied to."""
        return self.n_obs + self.n_prior

    @property
    def instance(self) -> bool:
        """True for the instance-level network (no size; the prior is the object's own model)."""
        return self.level == "instance"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CatreConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown CatreConfig field(s): {', '.join(unknown)}")
        return cls(**d)

    def replace(self, **changes: Any) -> CatreConfig:
        return dataclasses.replace(self, **changes)


_PAPER = CatreConfig()
#: The paper's instance-level network (LM): 128 FPS model points as the prior, no size.
_INSTANCE = _PAPER.replace(n_prior=128, level="instance", ts_init_size=False)

#: Named configurations: the paper's model and the network ablations it reports (DESIGN.md §3).
#: Prior-type ablations (box corners, axis points) are data choices with a matching ``n_prior``.
MODEL_CONFIGS: dict[str, CatreConfig] = {
    "catre": _PAPER,
    "catre_box_prior": _PAPER.replace(n_prior=8),
    "catre_axes_prior": _PAPER.replace(n_prior=4),
    "catre_ts_prior_feature": _PAPER.replace(ts_prior_feature=True),
    "catre_no_focalization": _PAPER.replace(focalize=False),
    "catre_no_weight_sharing": _PAPER.replace(share_encoder=False),
    "catre_single_head": _PAPER.replace(rot_head="single"),
    "catre_rot_max_pool": _PAPER.replace(rot_pool="max"),
    "catre_rot_avg_pool": _PAPER.replace(rot_pool="avg"),
    "catre_no_feature_tnet": _PAPER.replace(feature_transform=False),
    "catre_no_tnet": _PAPER.replace(input_transform=False, feature_transform=False),
    "catre_512": _PAPER.replace(n_obs=512, n_prior=512),
    "catre_256": _PAPER.replace(n_obs=256, n_prior=256),
    "catre_instance": _INSTANCE,
    "catre_instance_box": _INSTANCE.replace(n_prior=8, instance_prior="box"),
    "catre_instance_256": _INSTANCE.replace(n_obs=256),
    "catre_instance_256_box": _INSTANCE.replace(n_obs=256, n_prior=8, instance_prior="box"),
}


def get_config(name_or_config: str | CatreConfig | dict[str, Any], **overrides: Any) -> CatreConfig:
    """Resolve a config name (see :data:`MODEL_CONFIGS`), a dict or a config, then apply overrides."""
    if isinstance(name_or_config, CatreConfig):
        cfg = name_or_config
    elif isinstance(name_or_config, dict):
        cfg = CatreConfig.from_dict(name_or_config)
    elif isinstance(name_or_config, str):
        if name_or_config not in MODEL_CONFIGS:
            raise ValueError(
                f"unknown model config {name_or_config!r}; known: {', '.join(sorted(MODEL_CONFIGS))}"
            )
        cfg = MODEL_CONFIGS[name_or_config]
    else:
        raise ValueError(f"config must be a name, dict or CatreConfig, got {type(name_or_config).__name__}")
    return cfg.replace(**overrides) if overrides else cfg
