"""Loading and saving weights: the public CATRE checkpoint and catre's own format.

Files are read with ``torch.load(weights_only=True)``: a checkpoint can hold tensors and plain
containers, never pickled code. Writes go to a temporary file that is renamed into place, so a
crash never leaves a truncated checkpoint behind.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from .catre import CATRE
from .config import CatreConfig, get_config
from .reference import UNUSED_REFERENCE_PREFIXES

#: Format tag of catre's own checkpoints.
FORMAT = "catre-checkpoint"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used (unreadable, wrong layout, missing keys...)."""


def read_torch_file(path: str | os.PathLike) -> Any:
    """``torch.load`` a file safely (``weights_only=True``, on the CPU) with errors naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if path.stat().st_size == 0:
        raise CheckpointError(f"cannot read checkpoint {path}: the file is empty (0 bytes)")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for corrupt or unsafe files
        first = (str(exc).strip().splitlines() or [""])[0]
        raise CheckpointError(f"cannot read checkpoint {path}: {exc.__class__.__name__}: {first}") from exc


def extract_state_dict(obj: Any, source: str = "checkpoint") -> dict[str, torch.Tensor]:
    """Find the state dict in a loaded checkpoint: under ``"model"`` / ``"state_dict"`` or bare."""
    if isinstance(obj, Mapping):
        for key in ("model", "state_dict"):
            if key in obj and isinstance(obj[key], Mapping):
                obj = obj[key]
                break
    if not isinstance(obj, Mapping) or not obj:
        raise CheckpointError(f"{source}: no state dict found (expected a dict of tensors or a 'model' key)")
    bad = [k for k, v in obj.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(
            f"{source}: non-tensor entries in the state dict: {', '.join(map(str, bad[:5]))}"
        )
    # DistributedDataParallel wraps every name in "module.".
    if all(k.startswith("module.") for k in obj):
        obj = {k[len("module.") :]: v for k, v in obj.items()}
    return dict(obj)


def check_state_dict(model: torch.nn.Module, state: Mapping[str, torch.Tensor], source: str) -> None:
    """Raise :class:`CheckpointError` naming every missing, unexpected or mis-shaped key."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    shapes = [
        f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and tuple(state[k].shape) != tuple(v.shape)
    ]
    problems = []
    if missing:
        problems.append("missing keys: " + ", ".join(missing))
    if unexpected:
        problems.append("unexpected keys: " + ", ".join(unexpected))
    if shapes:
        problems.append("shape mismatches: " + "; ".join(shapes))
    if problems:
        raise CheckpointError(
            f"{source} does not fit the {type(model).__name__} network: " + " | ".join(problems)
        )


def load_official_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """The public CATRE checkpoint's state dict, without its three unused GroupNorm modules."""
    state = extract_state_dict(read_torch_file(path), source=str(path))
    return {k: v for k, v in state.items() if not k.startswith(UNUSED_REFERENCE_PREFIXES)}


def load_official(path: str | os.PathLike, config: CatreConfig | str = "catre") -> CATRE:
    """Build the paper's network and load the released CATRE weights into it (strictly)."""
    model = CATRE(get_config(config))
    state = load_official_state_dict(path)
    check_state_dict(model, state, source=str(path))
    model.load_state_dict(state)
    return model.eval()


def atomic_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` to ``path`` atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def save_checkpoint(
    path: str | os.PathLike, model: CATRE, extra: Mapping[str, Any] | None = None, half: bool = False
) -> Path:
    """Write ``model`` in catre's format: ``{"format", "version", "config", "model", ...extra}``.

    ``half=True`` stores floating-point tensors as fp16 (for shipping; loading restores fp32).
    """
    state = {k: (v.half() if half and v.is_floating_point() else v).detach().cpu().contiguous()
             for k, v in model.state_dict().items()}  # fmt: skip
    payload: dict[str, Any] = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "config": model.config.to_dict(),
        "model": state,
    }
    if extra:
        clash = set(extra) & set(payload)
        if clash:
            raise ValueError(f"extra keys clash with the checkpoint layout: {sorted(clash)}")
        payload.update(extra)
    return atomic_save(payload, path)


#: Format tag of the training states written by :class:`catre.train.trainer.Trainer`.
TRAIN_STATE_FORMAT = "catre-train-state"


def _check_config_sizes(config: CatreConfig, state: Mapping[str, torch.Tensor], source: str) -> None:
    """Refuse a config whose sizes no tensor of the weights has, before the network is built: a
    config asking for 10^12 points would otherwise allocate its weights first. Each size the
    network's weights are made of (the point count that ``conv_p`` pools, the feature widths)
    appears as a dimension of some tensor of a matching state dict."""
    largest = max((max(v.shape, default=1) for v in state.values()), default=0)
    sizes = {
        "n_obs + n_prior": config.n_points if config.rot_pool == "conv_p" else 0,
        "global_dim": config.global_dim,
        "point_dim": config.point_dim,
        "feat_dim": config.feat_dim,
    }
    too_big = [f"{k} = {v}" for k, v in sizes.items() if v > largest]
    if too_big:
        raise CheckpointError(
            f"{source}: its config asks for {', '.join(too_big)}, larger than any tensor of its weights "
            f"(largest dimension {largest}): the config does not describe these weights"
        )


def load_checkpoint(path: str | os.PathLike) -> tuple[CATRE, dict[str, Any]]:
    """Load a catre checkpoint; returns ``(model in eval mode, the whole payload)``.

    Accepts model checkpoints (:func:`save_checkpoint`, ``catre convert-official``) and the
    training states ``catre train`` writes (``RUN/last.pt``; the optimizer state is ignored).
    """
    obj = read_torch_file(path)
    if not isinstance(obj, Mapping) or obj.get("format") not in (FORMAT, TRAIN_STATE_FORMAT):
        raise CheckpointError(
            f"{path} is not a catre checkpoint (no format tag {FORMAT!r}); for the released CATRE "
            "weights use Refiner.from_official or `catre convert-official`"
        )
    if int(obj.get("version", 0)) > FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint version {obj.get('version')} is newer than this catre")
    try:
        config = CatreConfig.from_dict(dict(obj["config"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: bad or missing 'config': {exc}") from exc
    state = extract_state_dict(obj["model"], source=str(path))
    _check_config_sizes(config, state, str(path))
    model = CATRE(config)
    check_state_dict(model, state, source=str(path))
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    return model.eval(), dict(obj)


def convert_official(src: str | os.PathLike, dst: str | os.PathLike) -> Path:
    """Convert the released CATRE checkpoint into a catre checkpoint (config included)."""
    model = load_official(src)
    return save_checkpoint(dst, model, extra={"source": f"official CATRE checkpoint {Path(src).name}"})


def transfer_weights(src: CATRE, dst: CATRE) -> list[str]:
    """Start ``dst`` from the weights of a network of another config (fine-tuning a category-level
    network into an instance-level one, or to other point counts); returns what was adapted.

    Tensors of equal shape are copied. ``rot_head.*.conv_p`` (one weight per point index) keeps
    the first weights of the observed and of the prior part (as many as both networks have),
    rescaled so that each part's total weight stays the same (the rest are zero); the TS-Head's
    first layer keeps its feature columns and drops (or zero-fills) the ``s_init`` columns.
    ``dst`` parameters without a counterpart keep their initialisation.
    """
    cs, cd = src.config, dst.config
    have = src.state_dict()
    out = dst.state_dict()
    notes = []
    for k, v in out.items():
        w = have.get(k)
        if w is None:
            notes.append(f"{k}: not in the source, initialised")
        elif w.shape == v.shape:
            out[k] = w.clone()
        elif k.endswith("conv_p.weight"):
            n_o = min(cs.n_obs, cd.n_obs)
            new = torch.zeros_like(v)
            new[:, :n_o] = w[:, :n_o] * (cs.n_obs / n_o)  # the copied weights carry the whole total
            n_p = min(cs.n_prior, cd.n_prior)
            new[:, cd.n_obs : cd.n_obs + n_p] = w[:, cs.n_obs : cs.n_obs + n_p] * (cs.n_prior / n_p)
            out[k] = new
            notes.append(f"{k}: {tuple(w.shape)} -> {tuple(v.shape)} (per-point weights rescaled)")
        elif k == "ts_head.linears.0.weight" and w.shape[0] == v.shape[0]:
            n = min(w.shape[1], v.shape[1])
            new = torch.zeros_like(v)
            new[:, :n] = w[:, :n]
            out[k] = new
            notes.append(f"{k}: {tuple(w.shape)} -> {tuple(v.shape)} (s_init columns)")
        else:
            notes.append(f"{k}: shape {tuple(w.shape)} in the source, {tuple(v.shape)} here: initialised")
    dst.load_state_dict(out)
    notes += [f"{k}: not used here" for k in have if k not in out]
    return notes


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()
