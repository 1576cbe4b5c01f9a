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
        sha256="ac22a46e9205d99337bc114323078781790f64e7a85f437a741a1c88edb35093",
        description="catre_256 (N_o = N_p = 256) trained on catre's synthetic scenes on a 2-core "
        "CPU: stage 4 (catre_synth_256_stage4) fine-tuned 2000 steps with detector-like masks, "
        "5-20 % size errors and the TS-Head size gain (configs/synth_cpu_size.yaml); fp16 storage",
    ),
    "catre_synth_256_stage4": PretrainedEntry(
        name="catre_synth_256_stage4",
        filename="catre_synth_256_stage4.pt",
        sha256="baced7709f5b7adede0db0d32cf49f1b8c5cfd154e70f5fb020e25cc84ede48f",
        description="the previous release (catre_256): 5176 steps (configs/synth_cpu.yaml), 5000 "
        "(configs/synth_cpu_rot.yaml), then 658 and 2700 with 4 iterations per sample; exact masks "
        "only, sizes not refined, steadier rotation when tracking (MODEL_CARD.md); fp16 storage",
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
