"""Export one refinement iteration for deployment: ``torch.export`` (.pt2) or ONNX.

The exported graph takes camera-frame inputs and returns the next pose, so a deployment loop is
``for _ in range(4): R, t, s = step(obs, prior, R, t, s)``.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Literal

import torch
from torch import nn

from .catre import CATRE, Pose


class RefineStep(nn.Module):
    """``(obs (B, N_o, 3), prior (B, N_p, 3), R (B, 3, 3), t (B, 3), s (B, 3)) -> (R, t, s)``."""

    def __init__(self, net: CATRE) -> None:
        super().__init__()
        self.net = net

    def forward(
        self, obs: torch.Tensor, prior: torch.Tensor, R: torch.Tensor, t: torch.Tensor, s: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        new, _ = self.net.step(obs, prior, Pose(R, t, s))
        return new.R, new.t, new.s


def example_inputs(net: CATRE, batch: int = 2) -> tuple[torch.Tensor, ...]:
    """Plausible inputs of the right shapes (used to trace the graph)."""
    cfg = net.config
    g = torch.Generator().manual_seed(0)
    t = torch.tensor([0.0, 0.0, 0.7]).repeat(batch, 1)
    return (
        torch.randn(batch, cfg.n_obs, 3, generator=g) * 0.05 + t[:, None],
        torch.rand(batch, cfg.n_prior, 3, generator=g) - 0.5,
        torch.eye(3).repeat(batch, 1, 1),
        t,
        torch.full((batch, 3), 0.1),
    )


def export_step(
    net: CATRE,
    path: str | os.PathLike,
    fmt: Literal["pt2", "onnx"] = "pt2",
    batch: int = 2,
    overwrite: bool = False,
) -> Path:
    """Export one iteration of ``net`` (eval mode, fp32) with a dynamic batch dimension to ``path``.

    The file is written under a temporary name in the same folder and renamed when complete, so an
    interrupted or failed export leaves no partial file (and an existing one untouched).

    Raises:
        ValueError: ``path`` exists and ``overwrite`` is False, is a directory, or cannot be
            written (each naming it); ``fmt`` unknown; ONNX without its packages.
    """
    if fmt not in ("pt2", "onnx"):
        raise ValueError(f"fmt must be 'pt2' or 'onnx', got {fmt!r}")
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"out {path} is a directory; give a file path")
    if path.exists() and not overwrite:
        raise ValueError(
            f"out {path} already exists; pass overwrite=True (catre export --overwrite) to replace it"
        )
    if fmt == "onnx":
        try:
            import onnxscript  # noqa: F401  (the dynamo exporter needs it)
        except ImportError as exc:
            raise ValueError(
                "ONNX export needs the 'onnx' and 'onnxscript' packages: pip install catre[export]"
            ) from exc
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix}", dir=path.parent)
        os.close(fd)
    except OSError as exc:
        raise ValueError(f"cannot write out {path}: {exc.strerror or exc}") from exc
    tmp = Path(tmp_name)
    step = RefineStep(net).eval()
    inputs = example_inputs(net, batch)
    B = torch.export.Dim("batch", min=1, max=4096)
    dynamic = ({0: B}, {0: B}, {0: B}, {0: B}, {0: B})
    try:
        if fmt == "pt2":
            with torch.no_grad():
                program = torch.export.export(step, inputs, dynamic_shapes=dynamic)
            torch.export.save(program, tmp)
        else:
            # the weights inside the file (17 MB, far below protobuf's 2 GB): a sidecar would be
            # named after the temporary file and break once the file is renamed or copied alone
            torch.onnx.export(
                step, inputs, str(tmp), dynamo=True, dynamic_shapes=dynamic, external_data=False,
                input_names=["obs", "prior", "R", "t", "s"], output_names=["R_out", "t_out", "s_out"],
            )  # fmt: skip
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except OSError as exc:
        raise ValueError(f"cannot write out {path}: {exc.strerror or exc}") from exc
    finally:
        tmp.unlink(missing_ok=True)
    return path


def load_exported(path: str | os.PathLike) -> nn.Module:
    """Load a ``.pt2`` file written by :func:`export_step` as a callable module."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"exported model not found: {path}")
    return torch.export.load(path).module()
