"""CATRE's iteration loop as steps around one network step: point draws, the rotation hold and the
fit gate (DESIGN.md §3; the draws, the hold, the base trim and the gate are catre's additions,
off in the ``paper`` preset).

One iteration runs the network on ``D`` point draws of every object (``D = 1``: the paper's),
takes the mean of their outputs (rotation: the chordal mean), keeps a held rotation, and moves
on from that pose; the base trim (:func:`trim_base`) may first replace the observed points that
lie on the support plane around the object's base. The fit gate then picks, per object, the
estimate that explains the observation best among the iterations (and optionally the init). At
the instance level, an ICP finish (:func:`icp_finish`) may then align the object's own model
with the observation.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..data.observation import sample_points
from ..geometry.fit import fit_score
from ..geometry.icp import icp_refine
from ..geometry.rotations import geodesic_angle, geodesic_angle_torch, mean_rotation_torch
from ..model.catre import Pose
from .results import IcpFinish

__all__ = ["converged", "draw_clouds", "gate", "icp_finish", "run_iterations", "trim_base"]

#: ``iterate(obs (D * B, N_o, 3), prior (B, N_p, 3), pose, iters) -> [Pose] * iters``, tensors on the
#: device (D point draws of each object, draw-major: :func:`catre.model.catre.focalize`)
Iterate = Callable[[torch.Tensor, torch.Tensor, Pose, int], list[Pose]]

#: ``trim(k, objects (m,) int, pose) -> (D, m, N_o, 3)``: the draws of these objects (indices into
#: the batch) to feed iteration ``k`` from their current ``pose`` (tensors of m objects)
Trim = Callable[[int, np.ndarray, Pose], np.ndarray]

#: The base trim's band: object-frame heights below ``-s_y / 2 + BASE_BAND * s_y`` (where table
#: points that a mask leaks sit), and its smallest footprint tolerance in metres.
BASE_BAND = 0.1
BASE_FLOOR = 0.005
#: A draw of which fewer than this share survives the trim is left as it is (its pose is too far
#: off to judge its points by).
BASE_MIN_KEEP = 0.5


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
    early_exit: tuple[float, float] | None = None,
    trim: Trim | None = None,
) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    """Every iteration's ``(R (iters, B, 3, 3), t (iters, B, 3), s (iters, B, 3))`` float32, and
    ``(B,)`` int the network iterations each object ran.

    ``obs (D, B, N_o, 3)``: D point draws of each object whose outputs are averaged; ``pri
    (B, N_p, 3)``; ``init``: ``(R (B, 3, 3), t (B, 3), s (B, 3))``; iteration ``k`` turns object
    ``b`` only while ``k < rot_until[b]`` (None: always); ``early_exit``: ``(degrees, fraction)``
    below which an update stops its object (:func:`converged`), whose later iterations then
    repeat its pose; ``trim``: the draws each iteration sees instead of ``obs`` (:data:`Trim`,
    the base trim). Objects go through in chunks of ``chunk // D`` (a chunk holds D draws of each
    of its objects); the means stay on the device.
    """
    D, B = obs.shape[:2]
    hist = tuple(np.empty((iters, B, *shape), np.float32) for shape in ((3, 3), (3,), (3,)))
    ran = np.full(B, iters, np.int64)

    def tensor(x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(x, dtype=torch.float32, device=device)

    step = max(1, chunk // D)
    with torch.inference_mode():
        for lo in range(0, B, step):
            sl = slice(lo, min(lo + step, B))
            if D == 1 and rot_until is None and early_exit is None and trim is None:  # one call
                poses = iterate(
                    tensor(obs[0, sl]), tensor(pri[sl]), Pose(*(tensor(x[sl]) for x in init)), iters
                )
            else:
                poses, ran_sl = _stepwise(
                    iterate,
                    tensor(obs[:, sl]),
                    tensor(pri[sl]),
                    Pose(*(tensor(np.asarray(x[sl], np.float32)) for x in init)),
                    iters,
                    None if rot_until is None else torch.as_tensor(rot_until[sl], device=device),
                    early_exit,
                    None if trim is None else _offset(trim, sl.start),
                )
                ran[sl] = ran_sl.cpu().numpy()
            for k, pose in enumerate(poses):
                for h, x in zip(hist, pose, strict=True):
                    h[k, sl] = x.float().cpu().numpy()
    return hist, ran


def _offset(trim: Trim, lo: int) -> Callable[[int, torch.Tensor, Pose], torch.Tensor]:
    """``trim`` for a chunk starting at object ``lo``: chunk indices in, draws as a tensor out."""

    def step(k: int, active: torch.Tensor, pose: Pose) -> torch.Tensor:
        draws = trim(k, lo + active.cpu().numpy(), pose)
        return torch.as_tensor(draws, dtype=torch.float32, device=active.device)

    return step


def converged(prev: Pose, new: Pose, early_exit: tuple[float, float]) -> torch.Tensor:
    """``(B,)`` bool: the update ``prev -> new`` is below ``early_exit = (degrees, fraction)``: a
    turn of less than ``degrees`` and a change of the centre and of the size each of less than
    ``fraction`` of the box diagonal ``|prev.s|``."""
    deg, frac = early_exit
    turn = torch.rad2deg(geodesic_angle_torch(new.R, prev.R))
    diag = torch.linalg.vector_norm(prev.s, dim=1)
    moved = torch.maximum(
        torch.linalg.vector_norm(new.t - prev.t, dim=1), torch.linalg.vector_norm(new.s - prev.s, dim=1)
    )
    return (turn < deg) & (moved < frac * diag)


def _stepwise(
    iterate: Iterate,
    obs: torch.Tensor,
    pri: torch.Tensor,
    cur: Pose,
    iters: int,
    held_at: torch.Tensor | None,
    early_exit: tuple[float, float] | None,
    trim: Callable[[int, torch.Tensor, Pose], torch.Tensor] | None = None,
) -> tuple[list[Pose], torch.Tensor]:
    """One chunk, one iteration at a time: ``obs (D, n, N_o, 3)``; the D draws' outputs averaged,
    held rotations kept, and only the objects still moving run the network."""
    D, n = obs.shape[:2]
    active = torch.arange(n, device=obs.device)
    ran = torch.zeros(n, dtype=torch.int64, device=obs.device)
    poses = []
    for k in range(iters):
        if len(active) == 0:
            poses.append(cur)
            continue
        m = len(active)
        now = Pose(*(x[active] for x in cur))
        o = obs[:, active] if trim is None else trim(k, active, now)
        o = o.reshape(D * m, *obs.shape[2:])  # draw-major: row j * m + i is draw j of object i
        tiled = Pose(*(x.repeat(D, *([1] * (x.ndim - 1))) for x in now))
        out = iterate(o, pri[active], tiled, 1)[0]  # the prior is encoded once for the D draws
        Rk, tk, sk = (x.float().reshape(D, m, *x.shape[1:]) for x in out)
        R_new = mean_rotation_torch(Rk) if D > 1 else Rk[0]
        if held_at is not None:  # a held rotation stays as it is
            R_new = torch.where((k >= held_at[active])[:, None, None], now.R, R_new)
        new = Pose(R_new, tk.mean(dim=0), sk.mean(dim=0))
        ran[active] += 1
        cur = Pose(*(x.index_put((active,), y) for x, y in zip(cur, new, strict=True)))
        poses.append(cur)
        if early_exit is not None:
            active = active[~converged(now, new, early_exit)]
    return poses, ran


def trim_base(
    draws: np.ndarray,
    dense: np.ndarray,
    pose: tuple[np.ndarray, np.ndarray, np.ndarray],
    tolerance: float,
    seed: tuple[int, ...],
) -> tuple[np.ndarray, np.ndarray]:
    """The base trim: replace the observed points that lie in the object's base band but off its
    footprint, the table points a leaking mask adds around the base.

    At the estimate ``x = R (s * p) + t`` the object-frame points are ``q = R^T (x - t)``; the base
    band is ``q_y < -s_y / 2 + BASE_BAND * s_y`` and, with ``tol = max(tolerance * |s|,
    BASE_FLOOR)``, the footprint is the ``(x, z)`` of the prior's own points (scaled by ``s``) up to
    ``tol`` above that band. A band point farther than ``tol`` along the table from the footprint
    is replaced by one of its draw's kept points
    (slots keep their index: the network weighs points by index). Distances to the posed prior do
    not separate table points from the object's (measured: docs/experiments/leak_robustness.md);
    the footprint does, and a clean view of the prior itself loses no point.

    Args:
        draws: (D, B, N_o, 3) observed points, camera frame, metres.
        dense: (B, M, 3) the priors at full resolution (box of side 1), y up.
        pose: the current ``R (B, 3, 3)``, ``t (B, 3)``, ``s (B, 3)``.
        tolerance: the footprint tolerance as a fraction of the box diagonal.
        seed: the generators' seed; draw ``j`` of each object refills from ``(*seed, j)``, so an
            object's points never depend on its batch-mates.

    Returns:
        ``(draws (D, B, N_o, 3) float32, replaced (B,) int)``: the trimmed draws (a draw is left
        as it is where its footprint has fewer than 3 points or less than ``BASE_MIN_KEEP`` of
        it would be kept) and how many points of each object were replaced.
    """
    R, t, s = (np.asarray(x, np.float64) for x in pose)
    D, B, n = draws.shape[:3]
    local = np.einsum("dbnj,bjk->dbnk", draws - t[None, :, None], R)  # R^T (x - t), row vectors
    top = -s[:, 1] / 2 + BASE_BAND * s[:, 1]
    low = local[..., 1] < top[None, :, None]  # (D, B, N)
    out = draws.astype(np.float32, copy=True)
    replaced = np.zeros(B, np.int64)
    for b in np.flatnonzero(low.any(axis=(0, 2))):
        tol = max(tolerance * float(np.linalg.norm(s[b])), BASE_FLOOR)
        own = dense[b] * s[b]
        foot = own[own[:, 1] < top[b] + tol][:, [0, 2]]  # up to tol above: noise crosses the band's top
        if len(foot) < 3:
            continue
        sel = low[:, b]
        far = cKDTree(foot).query(local[:, b][sel][:, [0, 2]])[0] > tol
        drop = np.zeros((D, n), bool)
        drop[sel] = far
        for j in np.flatnonzero(drop.any(axis=1)):
            kept = np.flatnonzero(~drop[j])
            if len(kept) < BASE_MIN_KEEP * n:
                continue
            slots = np.flatnonzero(drop[j])
            out[j, b, slots] = draws[j, b, np.random.default_rng((*seed, j)).choice(kept, len(slots))]
            replaced[b] += len(slots)
    return out, replaced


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


def icp_finish(
    obs: np.ndarray,
    model: np.ndarray,
    surf: np.ndarray,
    pose: tuple[np.ndarray, np.ndarray, np.ndarray],
    fit: np.ndarray,
    max_distance: float,
    clouds: Sequence[np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, IcpFinish]:
    """The instance-level ICP finish: rigid point-to-point ICP (:func:`catre.geometry.icp.icp_refine`,
    the observed points matched to the model) from the refined pose, kept per object only where its
    pose fits the observation at least as well (the fit gate's rule: a worse fit is never returned).

    Args:
        obs: (B, N_o, 3) observed points, camera frame, metres.
        model: (B, M, 3) each object's model points about its box centre, divided by its box size.
        surf: (B, K, 3) the model surface points the fit is scored on (same normalisation).
        pose: the refined ``R (B, 3, 3)``, box-centre ``t (B, 3)`` and box size ``s (B, 3)``.
        fit: (B,) the refined poses' fit scores (NaN: not refined, left alone).
        max_distance: the correspondence cut-off as a fraction of the box diagonal.
        clouds: B whole observed clouds ``(N_b, 3)`` that ICP aligns (more points than ``obs``);
            None: ``obs``. The fit is scored on ``obs`` either way, as the iterations' is.

    Returns:
        ``(R (B, 3, 3), t (B, 3), fit (B,), IcpFinish)`` float32 poses, ICP's where kept.
    """
    R, t, s = (np.asarray(x, np.float64) for x in pose)
    B = len(R)
    R_icp, t_icp = R.copy(), t.copy()
    tried = np.isfinite(fit)
    if clouds is not None:
        tried &= np.array([len(c) >= 3 for c in clouds])  # ICP needs three points
    for b in np.flatnonzero(tried):
        src = obs[b] if clouds is None else clouds[b]
        out = icp_refine(src, model[b], R[b], t[b], s[b], "point", "scene-to-prior", max_distance)
        R_icp[b], t_icp[b] = out.R, out.t
    fit_icp = np.full(B, np.nan)
    if tried.any():
        fit_icp[tried] = fit_score(obs[tried], surf[tried], R_icp[tried], t_icp[tried], s[tried])
    kept = tried & np.isfinite(fit_icp) & (fit_icp >= np.where(np.isfinite(fit), fit, np.inf))
    rot = np.where(tried, np.degrees(geodesic_angle(R_icp, R)), np.nan)
    trans = np.where(tried, 1000.0 * np.linalg.norm(t_icp - t, axis=1), np.nan)
    R_out = np.where(kept[:, None, None], R_icp, R).astype(np.float32)
    t_out = np.where(kept[:, None], t_icp, t).astype(np.float32)
    fit_out = np.where(kept, fit_icp, fit)
    return R_out, t_out, fit_out, IcpFinish(kept, rot, trans, np.asarray(fit, np.float64), fit_icp)
