"""Registry of shipped weights: each entry is a package file with its SHA-256 (timm style)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from types import MappingProxyType

from .catre import CATRE
from .checkpoint import CheckpointError, load_checkpoint, load_official, sha256_file
from .config import get_config


@dataclass(frozen=True)
class PretrainedEntry:
    """One set of shipped weights and the policy that belongs to this file alone (timm keeps a
    pretrained config per weight tag the same way).

    Attributes:
        name: the registry name; ``filename``: the file under ``catre/assets/weights``;
            ``sha256``: its checksum; ``config``: the architecture (a ``MODEL_CONFIGS`` name) the
            file must hold; ``description``: how it was trained.
        preset: the refinement preset recommended with these weights
            (:data:`catre.refiner.options.PRESETS`), what ``Refiner.from_pretrained`` uses.
        rot_iters: the rotation hold these weights need (category -> iterations whose rotation
            it takes; ``RefineOptions.rot_iters=None`` resolves to it), measured on these weights
            only: other files get none unless asked.
        priors: the category priors the weights were trained with (``"bundled"``: catre's).
    """

    name: str
    filename: str
    sha256: str
    config: str
    description: str
    preset: str = "fast"
    rot_iters: Mapping[str, int] = field(default_factory=lambda: MappingProxyType({}))
    priors: str = "bundled"


#: Shipped weights by name (see MODEL_CARD.md for how each was trained and evaluated).
REGISTRY: dict[str, PretrainedEntry] = {
    "catre_synth_256": PretrainedEntry(
        name="catre_synth_256",
        filename="catre_synth_256.pt",
        sha256="480b3d203d5a632d1591b6ed306a60cec648aea33905b6fe83e0b4410f90b0d9",
        config="catre_256",
        description="catre_256 (N_o = N_p = 256) trained on catre's synthetic scenes on a 2-core "
        "CPU: stage 4 fine-tuned 2000 steps with detector-like masks, 5-20 % size errors and the "
        "TS-Head size gain (configs/synth_cpu_size.yaml), then 1443 steps with some inits at the "
        "truth and L_pm x 3 (MODEL_CARD.md); fp16 storage",
        preset="refine",
        # its rotation corrections below a few degrees are a bias for the camera: the camera's
        # 5 degree accuracy falls after iteration 2 (docs/experiments/rotation_hold.md)
        rot_iters=MappingProxyType({"camera": 2}),
    ),
    "catre_instance": PretrainedEntry(
        name="catre_instance",
        filename="catre_instance_256.pt",
        sha256="da59fb132be687546c1aa8670ed9e05da4508230393130f109435bca06075315",
        config="catre_instance_256",
        description="catre_instance_256 (instance level: N_o = 256, 128 FPS model points as the prior, "
        "no size): the category-level release's encoder and Rot-Head fine-tuned 1800 + 1600 steps on "
        "the training objects' own models with detector-like masks and PoseCNN-like init errors "
        "(configs/synth_cpu_instance.yaml), then 800 steps with optim.symmetric_loss=false "
        "(MODEL_CARD.md); fp16 storage",
    ),
}
DEFAULT: str | None = "catre_synth_256"


def list_pretrained() -> list[str]:
    return sorted(REGISTRY)


def get_entry(name: str | None = None) -> PretrainedEntry:
    """The registry entry of ``name`` (None: :data:`DEFAULT`)."""
    if name is not None and (not isinstance(name, str) or not name):
        raise ValueError(f"pretrained model name must be a non-empty string, got {name!r}")
    name = DEFAULT if name is None else name
    if name is None:
        raise ValueError(
            "this version of catre ships no pretrained weights yet; load the released CATRE "
            "checkpoint with Refiner.from_official(path) or train one with `catre train`"
        )
    if name not in REGISTRY:
        raise ValueError(
            f"unknown pretrained model {name!r}; available: {', '.join(list_pretrained()) or 'none'}"
        )
    return REGISTRY[name]


def load_pretrained(name: str | None = None) -> CATRE:
    """Load shipped weights by registry name (default: :data:`DEFAULT`), verifying the checksum
    and that the file holds the entry's architecture."""
    entry = get_entry(name)
    ref = resources.files("catre") / "assets" / "weights" / entry.filename
    with resources.as_file(ref) as path:
        if not path.is_file():
            raise CheckpointError(f"shipped weights {entry.filename} are missing from the installed package")
        digest = sha256_file(path)
        if digest != entry.sha256:
            raise CheckpointError(f"{path}: SHA-256 {digest} does not match the registry ({entry.sha256})")
        model, _ = load_checkpoint(path)
    if model.config != get_config(entry.config):
        raise CheckpointError(f"{path}: holds another architecture than the registry's {entry.config!r}")
    return model


def load_weights(
    ckpt: str | os.PathLike | None = None,
    official: str | os.PathLike | None = None,
    random_config: str | None = None,
    pretrained: str | None = None,
) -> tuple[CATRE, PretrainedEntry | None]:
    """The network from one source and its registry entry: a catre checkpoint, the released CATRE
    checkpoint, random weights of a config, or shipped weights by name (default: :data:`DEFAULT`).
    Only shipped weights have an entry; the policy of one weight file never reaches another."""
    given = [k for k, v in (("ckpt", ckpt), ("official", official), ("random_config", random_config)) if v]
    if len(given) > 1 or (given and pretrained):
        names = ", ".join(given + (["pretrained"] if pretrained else []))
        raise ValueError(f"give one weight source, got {names}")
    if ckpt:
        return load_checkpoint(ckpt)[0], None
    if official:
        return load_official(official), None
    if random_config:
        return CATRE(get_config(random_config)).eval(), None
    entry = get_entry(pretrained)
    return load_pretrained(entry.name), entry
