"""Shape priors (DESIGN.md §1, §3 ablations, §8): category mean shapes, box corners, axis points, FPS.

A prior is a set of object-frame points normalised to a box of side 1 (it is scaled by the size
``s`` in ``x = R @ (s * p) + t``). Normalisation follows the reference's own file
``cr_normed_mean_model_points_spd.pkl``: per axis, the points are divided by twice their largest
absolute coordinate, so every axis reaches exactly ``-0.5`` or ``+0.5`` and the object-frame
origin stays where it is (checked on the shared file: ``max|p| == 0.5`` on every axis while the
box centre is off the origin, e.g. by 0.12 along x for the mug with its handle). Keeping the
origin matters because the pose translation ``t`` is the object-frame origin; ``center=True``
gives the box-centred variant instead.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Sequence
from importlib import resources
from pathlib import Path

import fpsample
import numpy as np

from catre.geometry.boxes import box_axes, box_corners, model_box
from catre.geometry.symmetry import CATEGORIES

from .observation import sample_points
from .pickles import load_pickle

__all__ = [
    "axes_prior",
    "box_prior",
    "bundled_prior",
    "fps_prior",
    "instance_prior",
    "load_mean_shapes",
    "normalize_prior",
    "resolve_prior",
]

#: Resource path (inside the ``catre`` package) of the bundled category priors.
BUNDLED_PRIORS = "assets/priors/priors.npz"


def _categories() -> tuple[str, ...]:
    return tuple(CATEGORIES)


def normalize_prior(points: np.ndarray, center: bool = False) -> np.ndarray:
    """Normalise prior points to a box of side 1 per axis.

    Args:
        points: (..., M, 3) object-frame points.
        center: False (default, the reference's convention): divide each axis by
            ``2 * max|p|``, keeping the origin, so the points lie in ``[-0.5, 0.5]^3`` touching
            one face per axis. True: first move the bounding-box centre to the origin, then scale
            each axis to extent exactly 1 (box ``[-0.5, 0.5]^3`` filled on every axis).

    Returns:
        (..., M, 3) float32.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim < 2 or p.shape[-1] != 3 or p.shape[-2] == 0:
        raise ValueError(f"points must have shape (..., M, 3) with M >= 1, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("points contains NaN or inf")
    if center:
        lo, hi = p.min(axis=-2, keepdims=True), p.max(axis=-2, keepdims=True)
        p = p - (lo + hi) / 2
        half = (hi - lo) / 2
    else:
        half = np.abs(p).max(axis=-2, keepdims=True)
    if np.any(half <= 0):
        raise ValueError("points are flat along an axis (zero extent): cannot normalise to side 1")
    return (p / (2 * half)).astype(np.float32)


def _check_shape_array(arr: object, where: str) -> np.ndarray:
    a = np.asarray(arr)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0:
        raise ValueError(f"{where}: expected an (M, 3) point array, got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
        raise ValueError(f"{where}: points must be finite numbers")
    return a


def _load_one(arr: object, where: str) -> np.ndarray:
    try:
        return normalize_prior(_check_shape_array(arr, where))
    except ValueError as exc:
        msg = str(exc)
        raise ValueError(msg if msg.startswith(where) else f"{where}: {msg}") from None


def load_mean_shapes(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Load category mean shapes, normalised with :func:`normalize_prior` (side 1).

    Three formats (chosen by suffix):
      * ``.npy``: SPD's ``mean_points_emb.npy``, ``(6, M, 3)`` in NOCS class-id order
        (bottle, bowl, camera, can, laptop, mug), not normalised.
      * ``.npz``: one ``(M, 3)`` array per category name, as catre's bundled
        ``assets/priors/priors.npz`` (``scripts/build_priors.py`` writes more); no pickles.
      * anything else: a pickle of a dict ``category -> (M, 3)`` such as the reference's
        ``cr_normed_mean_model_points_spd.pkl`` (already normalised; normalising it again is a
        no-op up to float precision). A subset of the categories is allowed. Read with
        :func:`catre.data.pickles.load_pickle` (a restricted unpickler: arrays and plain data only).

    Returns:
        dict category -> (M, 3) float32, in ``CATEGORIES`` order.

    Raises:
        FileNotFoundError, or ValueError naming the file for malformed content or unknown keys.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"mean-shape file not found: {p}")
    cats = _categories()
    if p.suffix == ".npy":
        try:
            arr = np.load(p, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise ValueError(f"{p}: not a readable .npy array: {exc}") from exc
        if arr.ndim != 3 or arr.shape[0] != len(cats) or arr.shape[2] != 3 or arr.shape[1] == 0:
            raise ValueError(f"{p}: expected SPD mean shapes of shape ({len(cats)}, M, 3), got {arr.shape}")
        return {c: _load_one(arr[i], f"{p} [{c}]") for i, c in enumerate(cats)}
    if p.suffix == ".npz":
        try:
            with np.load(p, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (ValueError, OSError) as exc:
            raise ValueError(f"{p}: not a readable .npz archive of arrays: {exc}") from exc
    else:
        data = load_pickle(p)  # Python-2 (SPD era) pickles are retried with latin1
    if not isinstance(data, dict):
        raise ValueError(f"{p}: expected a dict category -> (M, 3) array, got {type(data).__name__}")
    if not data:
        raise ValueError(f"{p}: the dict of mean shapes is empty")
    unknown = [k for k in data if k not in cats]
    if unknown:
        raise ValueError(f"{p}: unknown categories {unknown!r}; expected names from {cats}")
    return {c: _load_one(data[c], f"{p} [{c}]") for c in cats if c in data}


def box_prior() -> np.ndarray:
    """The 8 corners of the unit box ``[-0.5, 0.5]^3`` (box-corner ablation): ``(8, 3)`` float32.

    Corner order is that of :func:`catre.geometry.boxes.box_corners`.
    """
    return np.asarray(box_corners(np.ones(3)), dtype=np.float32)


def axes_prior(length: float = 0.5) -> np.ndarray:
    """The 4 axis points (axis ablation): origin, then ``length`` along x, y, z; ``(4, 3)`` float32.

    Via :func:`catre.geometry.boxes.box_axes` of the unit size. ``length`` defaults to 0.5 so
    that, like every other prior, the points lie in the side-1 box: scaled by the size ``s``
    they are the centres of the object box's +x, +y, +z faces. ``length=1`` is the literal
    "unit axes scaled by size" reading of the paper.
    """
    if not (np.isfinite(length) and length > 0):
        raise ValueError(f"length must be positive, got {length}")
    return np.asarray(box_axes(np.ones(3), length=length), dtype=np.float32)


def fps_prior(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """Farthest-point sample ``n`` of ``points: (M, 3)`` (e.g. 128 model points, instance priors).

    The start point is drawn from ``seed``; the rest is deterministic FPS (``fpsample``).

    Returns:
        (n, 3) float32, a subset (no repeats) of the input rows.
    """
    p = _check_shape_array(points, "points")
    if not 1 <= n <= len(p):
        raise ValueError(f"n must be in [1, {len(p)}] (the number of points), got {n}")
    start = int(np.random.default_rng(seed).integers(len(p)))
    idx = fpsample.fps_sampling(np.ascontiguousarray(p, dtype=np.float32), n, start_idx=start)
    return p[np.asarray(idx, dtype=np.int64)].astype(np.float32)


def instance_prior(points: np.ndarray, kind: str = "fps", n: int = 128, seed: int = 0) -> np.ndarray:
    """The instance-level prior of a model centred on its tight box (the paper's LM study).

    ``points: (M, 3)`` model points in metres, already centred on their box
    (:func:`catre.geometry.boxes.model_box`); ``kind="fps"``: ``n`` farthest points
    (:func:`fps_prior`), ``"box"``: the 8 corners of the tight box (``n`` must be 8).

    Returns:
        (n, 3) float32, metres, model frame.
    """
    p = _check_shape_array(points, "model points")
    if kind == "fps":
        return _resample(p, n, np.random.default_rng(seed)).astype(np.float32)
    if kind == "box":
        if n != 8:
            raise ValueError(f"the box prior has 8 points, got n={n}")
        _, size = model_box(p)
        return np.asarray(box_corners(size), dtype=np.float32)
    raise ValueError(f"kind must be 'fps' or 'box', got {kind!r}")


@functools.cache
def _bundled() -> dict[str, np.ndarray]:
    res = resources.files("catre").joinpath(BUNDLED_PRIORS)
    if not res.is_file():
        raise FileNotFoundError(
            f"bundled priors not found: catre/{BUNDLED_PRIORS} is absent from this installation "
            "(it is generated by the synthetic-shapes tooling); pass a prior array or use "
            "load_mean_shapes() on a mean-shape file instead"
        )
    with resources.as_file(res) as f, np.load(f, allow_pickle=False) as z:
        return {k: np.asarray(z[k], dtype=np.float32) for k in z.files}


def bundled_prior(category: str) -> np.ndarray:
    """The bundled prior of ``category``: ``(1024, 3)`` float32 (a fresh copy).

    Raises:
        ValueError: unknown category; FileNotFoundError: the bundled file is missing.
    """
    cats = _categories()
    if category not in cats:
        raise ValueError(f"unknown category {category!r}; expected one of {cats}")
    data = _bundled()
    if category not in data:
        raise ValueError(f"catre/{BUNDLED_PRIORS} has no prior for {category!r} (has {sorted(data)})")
    return data[category].copy()


def _resample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    M = len(points)
    if M == n:
        return points
    if M > n:
        # FPS keeps the shape's coverage when thinning, unlike random subsets.
        return fps_prior(points, n, seed=int(rng.integers(2**31)))
    return sample_points(points, n, rng)


_RESAMPLED: dict[tuple[str, int, int], tuple[dict[str, np.ndarray], np.ndarray]] = {}


def _bundled_resampled(category: str, n: int, seed: int) -> np.ndarray:
    """The bundled prior of ``category`` resampled to ``n`` points (read-only), computed once per
    bundle: the refiner asks for the same few shapes at every call."""
    data, key = _bundled(), (category, n, seed)
    hit = _RESAMPLED.get(key)
    if hit is not None and hit[0] is data:
        return hit[1]
    out = _resample(bundled_prior(category), n, np.random.default_rng(seed)).astype(np.float32)
    out.setflags(write=False)
    if len(_RESAMPLED) >= 256:
        _RESAMPLED.clear()
    _RESAMPLED[key] = (data, out)
    return out


def resolve_prior(prior: np.ndarray | str | Sequence[str], n_points: int, seed: int = 0) -> np.ndarray:
    """Turn a prior specification into a batch of exactly ``n_points`` points each.

    Args:
        prior: an array ``(M, 3)`` or ``(B, M, 3)`` (used as given, not renormalised), a category
            name (the bundled prior), or a sequence of names (one per batch item).
        n_points: points per prior. M > n_points: farthest-point sampling; M < n_points: every
            point once plus seeded draws with replacement.
        seed: seed of the resampling (FPS start points / draws); each item is resampled with
            its own generator of this seed, so the same shape always gives the same points.

    Returns:
        (B, n_points, 3) float32 (B = 1 for a single array or name).
    """
    if n_points < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    if isinstance(prior, str):
        if prior not in _categories():
            raise ValueError(f"unknown category {prior!r}; expected one of {_categories()}")
        prior = [prior]
    if (
        isinstance(prior, Sequence)
        and not isinstance(prior, np.ndarray)
        and all(isinstance(x, str) for x in prior)
    ):
        if len(prior) == 0:
            raise ValueError("prior is an empty list of category names")
        cats = _categories()
        unknown = sorted({x for x in prior if x not in cats})
        if unknown:
            raise ValueError(f"prior: unknown categories {unknown!r}; expected names from {cats}")
        # the same generator per item as below, so a name gives the points its array would
        return np.stack([_bundled_resampled(c, int(n_points), int(seed)) for c in prior])
    else:
        a = np.asarray(prior)
        if a.ndim == 2:
            a = a[None]
        if a.ndim != 3 or a.shape[2] != 3 or a.shape[1] == 0 or a.shape[0] == 0:
            raise ValueError(f"prior must have shape (M, 3) or (B, M, 3), got {np.shape(prior)}")
        if not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
            raise ValueError("prior contains NaN, inf or non-numbers")
        items = list(a.astype(np.float32))
    # a fresh generator per item: a prior must not depend on its position in the batch
    return np.stack([_resample(x, n_points, np.random.default_rng(seed)) for x in items]).astype(np.float32)
