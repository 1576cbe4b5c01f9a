"""Registry of shipped weights: each entry is a package file with its SHA-256 (timm style)."""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources

from .catre import CATRE
from .checkpoint import CheckpointError, load_checkpoint, sha256_file


@dataclass(frozen=True)
class PretrainedEntry:
    """One set of shipped weights: a file under ``catre/assets/weights`` and its checksum."""

    name: str
    filename: str
    sha256: str
    description: str


#: Shipped weights by name (see MODEL_CARD.md for how each was trained and evaluated).
REGISTRY: dict[str, PretrainedEntry] = {
    "catre_synth_256": PretrainedEntry(
        name="catre_synth_256",
        filename="catre_synth_256.pt",
        sha256="480b3d203d5a632d1591b6ed306a60cec648aea33905b6fe83e0b4410f90b0d9",
        description="catre_256 (N_o = N_p = 256) trained on catre's synthetic scenes on a 2-core "
        "CPU: stage 4 fine-tuned 2000 steps with detector-like masks, 5-20 % size errors and the "
        "TS-Head size gain (configs/synth_cpu_size.yaml), then 1443 steps with some inits at the "
        "truth and L_pm x 3 (stage 8, MODEL_CARD.md); fp16 storage",
    ),
    "catre_instance": PretrainedEntry(
        name="catre_instance",
        filename="catre_instance_256.pt",
        sha256="da59fb132be687546c1aa8670ed9e05da4508230393130f109435bca06075315",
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


def load_pretrained(name: str | None = None) -> CATRE:
    """Load shipped weights by registry name (default: :data:`DEFAULT`), verifying the checksum."""
    name = name or DEFAULT
    if name is None:
        raise ValueError(
            "this version of catre ships no pretrained weights yet; load the released CATRE "
            "checkpoint with Refiner.from_official(path) or train one with `catre train`"
        )
    if name not in REGISTRY:
        raise ValueError(
            f"unknown pretrained model {name!r}; available: {', '.join(list_pretrained()) or 'none'}"
        )
    entry = REGISTRY[name]
    ref = resources.files("catre") / "assets" / "weights" / entry.filename
    with resources.as_file(ref) as path:
        if not path.is_file():
            raise CheckpointError(f"shipped weights {entry.filename} are missing from the installed package")
        digest = sha256_file(path)
        if digest != entry.sha256:
            raise CheckpointError(f"{path}: SHA-256 {digest} does not match the registry ({entry.sha256})")
        model, _ = load_checkpoint(path)
    return model
