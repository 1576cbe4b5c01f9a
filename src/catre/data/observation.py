"""Observed-point sampling (DESIGN.md §2): depth + instance mask -> a fixed-size object point cloud.

Steps per object: back-project the depth inside the mask, keep the points in a ball around the
initial translation (radius ``0.6 * ||s_init||``, grown x1.2 until something survives), then draw
exactly ``n_points`` points. The result is sampled once per object and reused by every
refinement iteration.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..checks import check_points, check_vec3
from .camera import Intrinsics
from .depth import as_mask, backproject_metres, depth_metres, intrinsics_params

__all__ = [
    "FailReason",
    "FrameObservation",
    "ObservationError",
    "ObservedPoints",
    "ball_filter",
    "ball_mask",
    "fit_support_plane",
    "observe_frame",
    "observe_object",
    "sample_points",
]

RngLike = np.random.Generator | int | None


def _as_rng(rng: RngLike) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


class FailReason(enum.StrEnum):
    """Why one object was not observed or not refined; the value is a stable snake_case key."""

    #: The object's mask has no pixels.
    EMPTY_MASK = "empty_mask"
    #: The depth is zero (no measurement) at every pixel of the mask.
    NO_DEPTH = "no_depth"
    #: No observed point lies in the ball around the initial translation, even grown.
    NO_POINT_NEAR_INIT = "no_point_near_init"
    #: Fewer observed points than the refiner needs.
    TOO_FEW_POINTS = "too_few_points"
    #: The object's initial translation or size is unusable (NaN/inf, zero size).
    BAD_INIT = "bad_init"
    #: The refined pose is no pose: a non-finite translation or a non-finite / non-positive size.
    DIVERGED = "diverged"
    #: No mask was found for the prediction (e.g. no detection or gt mask matches it).
    NO_MASK = "no_mask"


class ObservationError(ValueError):
    """An object's observation failed for ``reason`` (a :class:`FailReason`); the message says more."""

    def __init__(self, reason: FailReason, message: str) -> None:
        super().__init__(message)
        self.reason = reason

    def __reduce__(self) -> tuple[type[ObservationError], tuple[FailReason, str]]:
        # picklable (e.g. raised in a DataLoader worker) although __init__ takes two arguments
        return type(self), (self.reason, str(self))


def _check_ball(ratio: float, grow: float, max_tries: int) -> None:
    if not (np.isfinite(ratio) and ratio > 0):
        raise ValueError(f"ratio must be positive, got {ratio}")
    if not (np.isfinite(grow) and grow >= 1):
        raise ValueError(f"grow must be >= 1, got {grow}")
    if max_tries < 1:
        raise ValueError(f"max_tries must be >= 1, got {max_tries}")


def ball_mask(
    points: np.ndarray,
    center: np.ndarray,
    size: np.ndarray,
    ratio: float = 0.6,
    grow: float = 1.2,
    max_tries: int = 10,
) -> tuple[np.ndarray, float]:
    """Which points lie in the ball of radius ``ratio * ||size||`` around ``center``.

    When no point is inside, the ratio is multiplied by ``grow`` and the test repeated, at most
    ``max_tries`` tests in all (so the last radius is ``ratio * grow**(max_tries-1) * ||size||``).

    Args:
        points: (N, 3) camera-frame points (metres), N >= 1.
        center: (3,) ball centre, e.g. ``t_init``.
        size: (3,) box side lengths, e.g. ``s_init``; its norm is the box diagonal.

    Returns:
        keep: (N,) bool, points with distance <= radius.
        ratio_used: the ratio of the successful test.

    Raises:
        ObservationError: (a ValueError) with reason ``NO_POINT_NEAR_INIT`` when still no point
            is inside after ``max_tries`` tests.
        ValueError: bad arguments.
    """
    p = check_points(points)
    c = check_vec3(center, "center")
    s = check_vec3(size, "size")
    diag = float(np.linalg.norm(s))
    if not diag > 0:
        raise ValueError(f"size must have a positive norm, got {s.tolist()}")
    _check_ball(ratio, grow, max_tries)
    if len(p) == 0:
        raise ValueError("points is empty: nothing to keep in the ball")
    dist = np.linalg.norm(p - c, axis=1)
    r = float(ratio)
    for _ in range(max_tries):
        keep = dist <= r * diag
        if keep.any():
            return keep, r
        r *= grow
    r_last = r / grow
    raise ObservationError(
        FailReason.NO_POINT_NEAR_INIT,
        f"ball_filter: no point within {r_last:.4g} * ||size|| = {r_last * diag:.4g} m of center "
        f"after {max_tries} tries (nearest point at {dist.min():.4g} m); the initial translation is "
        "probably far from the observed object",
    )


def ball_filter(
    points: np.ndarray,
    center: np.ndarray,
    size: np.ndarray,
    ratio: float = 0.6,
    grow: float = 1.2,
    max_tries: int = 10,
) -> np.ndarray:
    """The points inside the (grown if needed) ball, ``(K, 3)`` with K >= 1; see :func:`ball_mask`."""
    keep, _ = ball_mask(points, center, size, ratio, grow, max_tries)
    return np.asarray(points)[keep]


def sample_points(points: np.ndarray, n: int, rng: RngLike = None) -> np.ndarray:
    """Draw exactly ``n`` of the ``points: (N, 3)``, returned as ``(n, 3)`` in random order.

    N >= n: without replacement. N < n: every point once plus ``n - N`` drawn with replacement
    (uses all the evidence, unlike pure drawing with replacement). ``rng`` is a numpy Generator or
    a seed; the same seed gives the same draw.
    """
    p = check_points(points)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if len(p) == 0:
        raise ValueError("points is empty: cannot sample from no points")
    g = _as_rng(rng)
    N = len(p)
    if N >= n:
        idx = g.choice(N, size=n, replace=False)
    else:
        idx = g.permutation(np.concatenate([np.arange(N), g.choice(N, size=n - N, replace=True)]))
    return p[idx]


@dataclass(frozen=True)
class ObservedPoints:
    """One object's observed cloud.

    Attributes:
        points: (n, 3) float32 camera-frame points (metres).
        n_valid: points available before resampling (after the ball filter when it is used).
        n_backprojected: valid-depth pixels in the mask (before the ball filter).
        ball_ratio: the ball ratio that succeeded (``nan`` when the ball filter is off).
    """

    points: np.ndarray
    n_valid: int
    n_backprojected: int
    ball_ratio: float


def _observe(
    z: np.ndarray,
    intr: tuple[float, float, float, float],
    mask: np.ndarray,
    t_init: np.ndarray,
    s_init: np.ndarray,
    n_points: int,
    rng: np.random.Generator,
    ball: bool,
    ball_ratio: float,
    ball_grow: float,
    ball_max_tries: int,
    plane: np.ndarray | None = None,
    plane_tol: float = 0.008,
) -> ObservedPoints:
    """Core of :func:`observe_object` on already validated frame inputs."""
    n_pix = int(mask.sum())
    if n_pix == 0:
        raise ObservationError(FailReason.EMPTY_MASK, "mask has no pixels")
    pts, _ = backproject_metres(z, intr, mask)
    if len(pts) == 0:
        raise ObservationError(
            FailReason.NO_DEPTH, f"depth is zero (no measurement) at all {n_pix} mask pixels"
        )
    if plane is not None:
        above = pts @ plane[:3] + plane[3] > plane_tol  # the camera's side of the support plane
        if not above.any():
            raise ObservationError(
                FailReason.NO_POINT_NEAR_INIT, f"all {len(pts)} mask points lie on the support plane"
            )
        pts = pts[above]
    ratio = float("nan")
    kept = pts
    if ball:
        keep, ratio = ball_mask(pts, t_init, s_init, ball_ratio, ball_grow, ball_max_tries)
        kept = pts[keep]
    return ObservedPoints(sample_points(kept, n_points, rng), len(kept), len(pts), ratio)


def _check_n(n_points: int) -> None:
    if n_points < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")


def observe_object(
    depth: np.ndarray,
    K: np.ndarray | Intrinsics,
    mask: np.ndarray,
    t_init: np.ndarray,
    s_init: np.ndarray,
    n_points: int = 1024,
    rng: RngLike = None,
    ball: bool = True,
    depth_scale: float = 1000.0,
    ball_ratio: float = 0.6,
    ball_grow: float = 1.2,
    ball_max_tries: int = 10,
) -> ObservedPoints:
    """Observed cloud of one object (DESIGN.md §2, observed-point sampling).

    Args:
        depth: (H, W) uint16 depth (``depth_scale`` units per metre) or float metres.
        K: (3, 3) camera matrix or :class:`~catre.data.camera.Intrinsics`.
        mask: (H, W) bool / integer instance mask (nonzero = object).
        t_init: (3,) initial translation (metres), the ball centre.
        s_init: (3,) initial box size (metres); ball radius ``ball_ratio * ||s_init||``.
        n_points: points to return.
        rng: numpy Generator or seed for the resampling.
        ball: apply the ball filter (the "no ball sampling" ablation turns it off).

    Raises:
        ObservationError: (a ValueError) "mask has no pixels", zero depth everywhere in the mask,
            or no point near ``t_init`` (see :func:`ball_mask`); ``.reason`` says which.
        ValueError: bad inputs.
    """
    _check_n(n_points)
    z = depth_metres(depth, depth_scale)
    m = as_mask(mask, z.shape)
    assert m is not None
    t = check_vec3(t_init, "t_init")
    s = check_vec3(s_init, "s_init")
    intr = intrinsics_params(K, z.shape)
    return _observe(z, intr, m, t, s, n_points, _as_rng(rng), ball, ball_ratio, ball_grow, ball_max_tries)


@dataclass(frozen=True)
class FrameObservation:
    """Observed clouds of all objects of one frame.

    Attributes:
        points: (B, n, 3) float32; all zeros for objects whose observation failed.
        ok: (B,) bool, False where the observation failed.
        n_valid: (B,) int64 points available before resampling (0 when failed).
        errors: B entries, None for success, else the failure message.
        reasons: B entries, None for success, else the :class:`FailReason` of ``errors``.
    """

    points: np.ndarray
    ok: np.ndarray
    n_valid: np.ndarray
    errors: list[str | None]
    reasons: list[FailReason | None]

    def raise_if_failed(self) -> None:
        """Raise ``ValueError`` listing every failed object, if any."""
        bad = [f"object {i}: {e}" for i, e in enumerate(self.errors) if e is not None]
        if bad:
            raise ValueError("observation failed for " + "; ".join(bad))


def observe_frame(
    depth: np.ndarray,
    K: np.ndarray | Intrinsics,
    masks: np.ndarray,
    t_inits: np.ndarray,
    s_inits: np.ndarray,
    n_points: int = 1024,
    rng: RngLike | Sequence[np.random.Generator] = None,
    ball: bool = True,
    depth_scale: float = 1000.0,
    instance_ids: Sequence[int] | np.ndarray | None = None,
    ball_ratio: float = 0.6,
    ball_grow: float = 1.2,
    ball_max_tries: int = 10,
    plane: np.ndarray | None = None,
) -> FrameObservation:
    """Observed clouds of the B objects of one frame.

    Args:
        depth: (H, W) uint16 depth or float metres, as in :func:`observe_object`.
        K: (3, 3) camera matrix or :class:`~catre.data.camera.Intrinsics`.
        masks: either (B, H, W) bool/integer masks, or an (H, W) integer label image (NOCS
            ``_mask.png``: instance id per pixel, 255 = background) together with ``instance_ids``.
        t_inits: (B, 3) initial translations (metres).
        s_inits: (B, 3) initial sizes (metres).
        instance_ids: (B,) label of each object in the label image; required with an (H, W) label
            image, not allowed with (B, H, W) masks.
        plane: optional ``(4,)`` support plane ``(n, d)`` (:func:`fit_support_plane`): mask
            points within 8 mm of it, or beyond it, are dropped before the ball filter.

    Returns:
        A :class:`FrameObservation`. Frame-level problems (bad depth, K, shapes) raise
        ``ValueError``; a failing object does not: it is reported in ``ok``/``errors`` and its
        points are zeros. ``rng`` is one generator / seed for all objects (sampled in order), or
        a list of B generators, one per object (then an object's points do not depend on the
        others).
    """
    _check_n(n_points)
    if ball:
        _check_ball(ball_ratio, ball_grow, ball_max_tries)
    z = depth_metres(depth, depth_scale)
    intr = intrinsics_params(K, z.shape)
    m = np.asarray(masks)
    if m.ndim == 2:
        if instance_ids is None:
            raise ValueError("masks is an (H, W) label image: instance_ids must be given")
        if not np.issubdtype(m.dtype, np.integer):
            raise ValueError(f"masks as a label image must be an integer array, got {m.dtype}")
        if m.shape != z.shape:
            raise ValueError(f"masks must have the depth's shape {z.shape}, got {m.shape}")
        ids = np.asarray(instance_ids)
        if ids.ndim != 1:
            raise ValueError(f"instance_ids must have shape (B,), got {ids.shape}")
        mask_list = [m == i for i in ids]
    elif m.ndim == 3:
        if instance_ids is not None:
            raise ValueError("instance_ids is only used with an (H, W) label image, masks is (B, H, W)")
        if m.shape[1:] != z.shape:
            raise ValueError(f"masks must have shape (B, {z.shape[0]}, {z.shape[1]}), got {m.shape}")
        mask_list = [as_mask(mi, z.shape) for mi in m]
    else:
        raise ValueError(f"masks must have shape (B, H, W) or (H, W), got {m.shape}")
    B = len(mask_list)
    t = np.asarray(t_inits, dtype=np.float64)
    s = np.asarray(s_inits, dtype=np.float64)
    if t.shape != (B, 3):
        raise ValueError(f"t_inits must have shape ({B}, 3), got {t.shape}")
    if s.shape != (B, 3):
        raise ValueError(f"s_inits must have shape ({B}, 3), got {s.shape}")

    if isinstance(rng, (list, tuple)) and rng and all(isinstance(r, np.random.Generator) for r in rng):
        if len(rng) != B:
            raise ValueError(f"rng holds {len(rng)} generators for {B} objects")
        gens = [_as_rng(r) for r in rng]
    else:
        gens = [_as_rng(rng)] * B  # type: ignore[arg-type]
    points = np.zeros((B, n_points, 3), dtype=np.float32)
    ok = np.zeros(B, dtype=bool)
    n_valid = np.zeros(B, dtype=np.int64)
    errors: list[str | None] = [None] * B
    reasons: list[FailReason | None] = [None] * B
    for b, mb in enumerate(mask_list):
        try:
            tb = check_vec3(t[b], "t_init")
            sb = check_vec3(s[b], "s_init")
            ball_args = (ball, ball_ratio, ball_grow, ball_max_tries)
            obs = _observe(z, intr, mb, tb, sb, n_points, gens[b], *ball_args, plane)
        except ObservationError as exc:
            errors[b], reasons[b] = str(exc), exc.reason
            continue
        except ValueError as exc:
            # frame inputs are checked above: what is left is this object's init (NaN, zero size)
            errors[b], reasons[b] = str(exc), FailReason.BAD_INIT
            continue
        points[b], ok[b], n_valid[b] = obs.points, True, obs.n_valid
    return FrameObservation(points, ok, n_valid, errors, reasons)


def fit_support_plane(
    depth: np.ndarray,
    K: np.ndarray | Intrinsics,
    depth_scale: float = 1000.0,
    rng: RngLike = 0,
    tol: float = 0.005,
    n_trials: int = 200,
    n_sample: int = 20000,
    exclude: np.ndarray | None = None,
) -> np.ndarray | None:
    """The dominant plane of a depth frame (the table under the objects), by RANSAC.

    Args:
        depth: (H, W) uint16 depth (``depth_scale`` units per metre) or float metres.
        K: (3, 3) camera matrix or :class:`~catre.data.camera.Intrinsics`.
        rng: generator or seed of the random draws (a seed fixes the result).
        tol: inlier distance (metres); n_trials: RANSAC hypotheses; n_sample: pixels used.
        exclude: (H, W) bool pixels not to fit on (the objects' masks), so that a large flat
            face of an object is never taken for the table.

    Returns:
        ``(4,)`` float64 ``(n, d)`` with ``|n| = 1`` and the camera on the positive side
        (``n . x + d > 0`` between the plane and the camera), refined by least squares on the
        inliers; None when fewer than 1 % of the valid pixels lie on any plane.
    """
    z = depth_metres(depth, depth_scale)
    use = z > 0
    if exclude is not None:
        ex = np.asarray(exclude, dtype=bool)
        if ex.shape != z.shape:
            raise ValueError(f"exclude must have the depth's shape {z.shape}, got {ex.shape}")
        use &= ~ex
    pts, _ = backproject_metres(z, intrinsics_params(K, z.shape), use)
    if len(pts) < 100:
        return None
    g = _as_rng(rng)
    if len(pts) > n_sample:
        pts = pts[g.choice(len(pts), n_sample, replace=False)]
    best, best_n = None, 0
    for _ in range(n_trials):
        a, b, c = pts[g.choice(len(pts), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        inl = np.abs((pts - a) @ n) < tol
        if inl.sum() > best_n:
            best, best_n = inl, int(inl.sum())
    if best is None or best_n < 0.01 * len(pts):
        return None
    q = pts[best].astype(np.float64)
    centre = q.mean(axis=0)
    n = np.linalg.svd(q - centre, full_matrices=False)[2][-1]  # least-squares normal
    d = -float(n @ centre)
    if d < 0:  # the camera (origin) on the positive side
        n, d = -n, -d
    return np.array([*n, d])
