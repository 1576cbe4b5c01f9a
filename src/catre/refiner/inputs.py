"""The refiners' inputs checked and shaped: observed clouds and priors."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from ..checks import MAX_DISTANCE, as_finite_array
from ..data.observation import sample_points
from ..data.priors import bundled_prior, resolve_prior

__all__ = [
    "MIN_POINTS",
    "POOL_POINTS",
    "ArrayLike",
    "as_clouds",
    "named_priors",
    "prepare_points",
    "prepare_prior",
]

ArrayLike = np.ndarray | torch.Tensor | Sequence[Any]

#: Fewer observed points than this carry no usable shape evidence.
MIN_POINTS = 8

#: Observed points per object that :meth:`~catre.refiner.frame.FrameRefiner.refine_frame` keeps
#: for the extra point draws (the whole ball cloud of a typical object at 640x480).
POOL_POINTS = 2048


def prepare_points(points: Any, B: int, single: bool, n_obs: int, seed: int) -> np.ndarray:
    """Points as ``(B, n_obs, 3)``: used as given when N == n_obs, else resampled (each cloud
    with a fresh generator of ``seed``)."""
    clouds = as_clouds(points, B, single)
    out = np.empty((B, n_obs, 3), dtype=np.float32)
    for i, c in enumerate(clouds):
        # each cloud from its own generator: a pose must not depend on its batch-mates
        out[i] = c if len(c) == n_obs else sample_points(c, n_obs, np.random.default_rng(seed))
    return out


def as_clouds(points: Any, B: int, single: bool) -> list[np.ndarray]:
    """The given points as B checked ``(N_i, 3)`` clouds (finite, enough points, metres)."""
    if isinstance(points, (list, tuple)) and len(points) and not np.isscalar(points[0]):
        clouds = [as_finite_array(p, f"points[{i}]") for i, p in enumerate(points)]
        if single and len(clouds) != 1:  # a nested list that is one (N, 3) cloud
            if len({c.shape for c in clouds}) != 1:
                raise ValueError(
                    "points: a nested list must be one (N, 3) cloud or a list of (N_i, 3) clouds; its "
                    f"rows have shapes {sorted({c.shape for c in clouds})}"
                )
            clouds = [np.stack(clouds)]
    else:
        arr = as_finite_array(points, "points")
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3:
            raise ValueError(f"points must have shape (N, 3) or (B, N, 3), got {arr.shape}")
        clouds = list(arr)
    if len(clouds) != B:
        raise ValueError(f"points holds {len(clouds)} cloud(s) but R holds {B} pose(s)")
    for i, c in enumerate(clouds):
        if c.ndim != 2 or c.shape[-1] != 3:
            raise ValueError(f"points[{i}] must have shape (N, 3), got {c.shape}")
        if len(c) < MIN_POINTS:
            raise ValueError(f"points[{i}] has {len(c)} point(s); at least {MIN_POINTS} are needed")
        if np.abs(c).max() > MAX_DISTANCE:
            raise ValueError(
                f"points[{i}] reach {np.abs(c).max():.4g} m from the camera (more than {MAX_DISTANCE:g} m): "
                "give them in metres"
            )
        if np.ptp(c, axis=0).max() < 1e-4:
            raise ValueError(f"points[{i}] is degenerate: all its points lie within 0.1 mm of each other")
    return clouds


def named_priors(
    cats: list[str], priors: Mapping[str, np.ndarray] | None, n_prior: int | None, seed: int
) -> list[str] | np.ndarray:
    """The priors of category names: the names themselves (bundled priors), or with ``priors``
    (category -> points) given, ``(B, n, 3)`` from it (n = ``n_prior``, or 1024 as bundled)."""
    if priors is None:
        return cats
    missing = sorted({c for c in cats if c not in priors})
    if missing:
        raise ValueError(f"priors: no prior for {missing} (it has {sorted(priors)})")
    n = n_prior or 1024
    cache = {c: resolve_prior(np.asarray(priors[c]), n, seed=seed)[0] for c in dict.fromkeys(cats)}
    return np.stack([cache[c] for c in cats])


def prepare_prior(prior: Any, B: int, n_prior: int | None, seed: int) -> np.ndarray:
    """The priors of B objects as ``(B, M, 3)`` float32, checked (finite, normalised to a box of
    side 1, not degenerate): ``prior`` as ``(M, 3)`` / ``(B, M, 3)`` points, a category name or B
    names (bundled priors); resampled to ``n_prior`` points (seeded) unless None."""
    names = isinstance(prior, (list, tuple)) and len(prior) > 0 and all(isinstance(p, str) for p in prior)
    if names and len(prior) != B:
        raise ValueError(f"prior lists {len(prior)} categories but there are {B} objects")
    if not isinstance(prior, str) and not names:
        prior = as_finite_array(prior, "prior")  # real numbers only (any tensor dtype, no complex)
    if n_prior is None and isinstance(prior, np.ndarray):
        pri = as_finite_array(prior, "prior")
        pri = pri[None] if pri.ndim == 2 else pri
        if pri.ndim != 3 or pri.shape[-1] != 3:
            raise ValueError(f"prior must have shape (M, 3) or (B, M, 3), got {pri.shape}")
    elif n_prior is None:  # category names, at their full bundled resolution
        names = [prior] if isinstance(prior, str) else list(prior)
        pri = np.stack([bundled_prior(c) for c in names]) if names else np.zeros((0, 1, 3))
    else:
        pri = resolve_prior(prior, n_prior, seed=seed)
    extent = np.ptp(pri, axis=1).max(axis=1)  # (B,)
    if np.any(extent < 1e-3):
        raise ValueError(
            f"prior is degenerate (zero extent) for item(s) {np.flatnonzero(extent < 1e-3)[:10].tolist()}"
        )
    if np.abs(pri).max() > 2.0:
        raise ValueError(
            f"prior must be normalised to a box of side 1 (coordinates within +-0.5), "
            f"got coordinates up to {np.abs(pri).max():.4g}"
        )
    if len(pri) == 1 and B > 1:
        pri = np.broadcast_to(pri, (B, *pri.shape[1:]))
    if len(pri) != B:
        raise ValueError(f"prior holds {len(pri)} shape(s) but there are {B} objects")
    return np.ascontiguousarray(pri, dtype=np.float32)
