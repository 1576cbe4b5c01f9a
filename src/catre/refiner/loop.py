"""CATRE's iteration loop as steps around one network step: point draws, the rotation hold and the
fit gate (DESIGN.md §3; the draws, the hold and the gate are catre's additions, off in the
``paper`` preset).

One iteration runs the network on ``D`` point draws of every object (``D = 1``: the paper's),
takes the mean of their outputs (rotation: the chordal mean), keeps a held rotation, and moves
on from that pose. The fit gate then picks, per object, the estimate that explains the observation
best among the iterations (and optionally the init).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from ..data.observation import sample_points
from ..geometry.rotations import mean_rotation_torch
from ..model.catre import Pose

__all__ = ["draw_clouds", "gate", "run_iterations"]

#: ``iterate(obs (B, N_o, 3), prior (B, N_p, 3), pose, iters) -> [Pose] * iters``, tensors on the device
Iterate = Callable[[torch.Tensor, torch.Tensor, Pose, int], list[Pose]]


def draw_clouds(obs: np.ndarray, clouds: Sequence[np.ndarray], draws: int, seed: int) -> np.ndarray:
    """``(draws, B, N_o, 3)``: the sampled ``obs (B, N_o, 3)`` as draw 0, then ``draws - 1`` more
    samples of N_o points of each object's whole cloud ``clouds[b] (N_b, 3)``, each object with
    its own generators (a pose never depends on its batch-mates)."""
    if draws == 1:
        return obs[None]
    if len(clouds) != len(obs):
        raise ValueError(f"pool holds {len(clouds)} cloud(s) for {len(obs)} objects")
    out = np.empty((draws, *obs.shape), np.float32)
    out[0] = obs
    for j in range(1, draws):
        for b, c in enumerate(clouds):
            out[j, b] = sample_points(c, obs.shape[1], np.random.default_rng((seed, j)))
    return out


def run_iterations(
    iterate: Iterate,
    obs: np.ndarray,
    pri: np.ndarray,
    init: tuple[np.ndarray, np.ndarray, np.ndarray],
    iters: int,
    chunk: int,
    device: torch.device,
    rot_until: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every iteration's ``(R (iters, B, 3, 3), t (iters, B, 3), s (iters, B, 3))`` float32.

    ``obs (D, B, N_o, 3)``: D point draws of each object whose outputs are averaged; ``pri
    (B, N_p, 3)``; ``init``: ``(R (B, 3, 3), t (B, 3), s (B, 3))``; iteration ``k`` turns object
    ``b`` only while ``k < rot_until[b]`` (None: always). Objects go through in chunks of
    ``chunk // D`` (a chunk holds D draws of each of its objects); the means stay on the device.
    """
    D, B = obs.shape[:2]
    hist = tuple(np.empty((iters, B, *shape), np.float32) for shape in ((3, 3), (3,), (3,)))

    def tensor(x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(x, dtype=torch.float32, device=device)

    step = max(1, chunk // D)
    with torch.inference_mode():
        for lo in range(0, B, step):
            sl = slice(lo, min(lo + step, B))
            if D == 1 and rot_until is None:  # every iteration in one call
                poses = iterate(
                    tensor(obs[0, sl]), tensor(pri[sl]), Pose(*(tensor(x[sl]) for x in init)), iters
                )
            else:
                poses = _averaged(
                    iterate,
                    tensor,
                    obs[:, sl],
                    pri[sl],
                    [x[sl] for x in init],
                    iters,
                    None if rot_until is None else rot_until[sl],
                )
            for k, pose in enumerate(poses):
                for h, x in zip(hist, pose, strict=True):
                    h[k, sl] = x.float().cpu().numpy()
    return hist


def _averaged(
    iterate: Iterate,
    tensor: Callable[[np.ndarray], torch.Tensor],
    obs: np.ndarray,
    pri: np.ndarray,
    init: list[np.ndarray],
    iters: int,
    rot_until: np.ndarray | None,
) -> list[Pose]:
    """One chunk, one iteration at a time: the D draws' outputs averaged, held rotations kept."""
    D, n = obs.shape[:2]
    o = tensor(obs.reshape(D * n, *obs.shape[2:]))  # draw-major: row j * n + i is draw j of object i
    p = tensor(pri).repeat(D, 1, 1)
    cur = Pose(*(tensor(np.asarray(x, np.float32)) for x in init))
    held_at = None if rot_until is None else torch.as_tensor(rot_until, device=o.device)
    poses = []
    for k in range(iters):
        out = iterate(o, p, Pose(*(x.repeat(D, *([1] * (x.ndim - 1))) for x in cur)), 1)[0]
        Rk, tk, sk = (x.float().reshape(D, n, *x.shape[1:]) for x in out)
        R_new = mean_rotation_torch(Rk) if D > 1 else Rk[0]
        if held_at is not None:  # a held rotation stays as it is
            R_new = torch.where((k >= held_at)[:, None, None], cur.R, R_new)
        cur = Pose(R_new, tk.mean(dim=0), sk.mean(dim=0))
        poses.append(cur)
    return poses


def gate(
    fits: np.ndarray,
    hist: tuple[np.ndarray, ...],
    init: tuple[np.ndarray, ...],
    init_fit: Callable[[np.ndarray], Any],
    gate_init: np.ndarray,
) -> tuple[np.ndarray, ...]:
    """The per-iteration estimates kept by the fit gate, then the kept estimates' fit ``(B,)``.

    ``fits (K, B)``: every iteration's fit score (K = 1: the last one only, nothing to gate);
    ``hist`` arrays ``(iters, B, ...)``; ``init`` their ``(B, ...)`` starting values;
    ``init_fit(sel)`` the fit of the inits ``sel`` (integer indices), called for the objects whose
    init competes (``gate_init (B,)`` bool). Iteration 1's estimate is always taken; a later one
    replaces the kept one only when it fits better (ties keep the earlier, a NaN fit never
    replaces), so ``hist[k]`` becomes the pose kept after iteration ``k + 1``. An object none of
    whose iterations has a finite fit (diverged) is not rescued by its init.
    """
    B = fits.shape[1]
    gated = np.asarray(gate_init, bool) & np.isfinite(fits).any(axis=0)
    if len(fits) == 1 and not gated.any():
        return (*hist, fits[0])
    with_init = bool(gated.any())
    if with_init:  # the init as iteration 0, dropped again below
        sel = np.flatnonzero(gated)
        first = np.full((1, B), np.nan)  # objects without the init in the gate take iteration 1
        first[0, sel] = np.asarray(init_fit(sel), np.float64).reshape(-1)
        fits = np.concatenate([first, fits])
        hist = tuple(
            np.concatenate([np.asarray(x, h.dtype)[None], h]) for h, x in zip(hist, init, strict=True)
        )
    cols = np.arange(B)
    score = np.where(np.isfinite(fits), fits, -np.inf)
    keep = np.zeros(fits.shape, dtype=np.int64)
    for k in range(1, len(fits)):
        keep[k] = np.where(score[k] > score[keep[k - 1], cols], k, keep[k - 1])
        if with_init and k == 1:  # an object without the init in the gate takes iteration 1
            keep[1] = np.where(gated, keep[1], 1)
    if with_init:
        keep = keep[1:]
    return (*(h[keep, cols] for h in hist), fits[keep[-1], cols])
