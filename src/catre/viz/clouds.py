"""Point-cloud overlays: the focalized prior against the focalized observation, per iteration.

This is what the network sees (DESIGN.md §2): ``O_hat = O - t_k`` and ``P_hat = R_k (s_k * p)`` for the
estimate ``k`` (k = 0 is the initial pose). When the estimate is right the two clouds overlap.
The focalization is :func:`catre.model.catre.focalize` itself, so the picture cannot drift from
the model. matplotlib (the ``viz`` extra) is imported only here, with the Agg backend.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..model.catre import Pose, focalize

__all__ = ["focalized_clouds", "plot_alignment"]

PoseTuple = tuple[np.ndarray, np.ndarray, np.ndarray]


def focalized_clouds(
    points: np.ndarray, prior: np.ndarray, poses: Sequence[PoseTuple]
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(O_hat (N, 3), P_hat (M, 3))`` for each pose.

    Args:
        points: (N, 3) observed camera-frame points (metres).
        prior: (M, 3) normalised prior points (box side 1).
        poses: ``(R (3, 3), t (3,), s (3,))`` per estimate, e.g. ``[init, *history]``.
    """
    obs = torch.as_tensor(np.asarray(points, np.float32))[None]
    pri = torch.as_tensor(np.asarray(prior, np.float32))[None]
    out = []
    for R, t, s in poses:
        pose = Pose(*(torch.as_tensor(np.asarray(v, np.float32))[None] for v in (R, t, s)))
        o_hat, p_hat = focalize(obs, pri, pose)
        out.append((o_hat[0].numpy(), p_hat[0].numpy()))
    return out


def plot_alignment(
    points: np.ndarray,
    prior: np.ndarray,
    poses: Sequence[PoseTuple],
    path: str | os.PathLike[str],
    titles: Sequence[str] | None = None,
    max_points: int = 1024,
) -> Path:
    """Write a PNG with one column per estimate and two rows (x-y and x-z views, camera axes) of
    the focalized observation (blue) and prior (orange); returns the path.

    Args:
        points, prior, poses: as in :func:`focalized_clouds` (``poses`` non-empty).
        titles: one per pose (default ``init``, ``iter 1``, ...).
        max_points: points drawn per cloud (a seeded subset keeps the file small).
    """
    if not len(poses):
        raise ValueError("poses is empty: nothing to plot")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    clouds = focalized_clouds(points, prior, poses)
    titles = list(titles) if titles is not None else ["init", *(f"iter {k}" for k in range(1, len(poses)))]
    rng = np.random.default_rng(0)

    def sub(a: np.ndarray) -> np.ndarray:
        return a if len(a) <= max_points else a[rng.choice(len(a), max_points, replace=False)]

    n = len(clouds)
    fig, axes = plt.subplots(2, n, figsize=(2.6 * n, 5.2), squeeze=False)
    lim = max(float(np.abs(np.concatenate([c for pair in clouds for c in pair])).max()), 1e-3)
    for k, (o, p) in enumerate(clouds):
        o, p = sub(o), sub(p)
        for row, (a, b, name) in enumerate(((0, 1, "y"), (0, 2, "z"))):
            ax = axes[row, k]
            ax.scatter(o[:, a], o[:, b], s=1, c="tab:blue", label="observed")
            ax.scatter(p[:, a], p[:, b], s=1, c="tab:orange", label="prior")
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-lim, lim)
            ax.set_aspect("equal")
            ax.tick_params(labelsize=6)
            ax.set_xlabel("x (m)", fontsize=7)
            ax.set_ylabel(f"{name} (m)", fontsize=7)
        axes[0, k].set_title(titles[k] if k < len(titles) else "", fontsize=9)
    axes[0, 0].legend(loc="upper left", fontsize=6, markerscale=4)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
