"""How well a posed prior explains an observed cloud: the per-object fit score.

The score is the share of observed points that lie within ``tol * ||s||`` (a fraction of the box
diagonal) of the prior placed at the pose, ``R (s * p) + t``, or within the prior's own point
spacing when that is coarser (a 256-point prior has points about a centimetre apart on a mug, so
a point on the surface can be that far from the nearest prior point). A refinement that converged on the
object scores high; one dragged off by background points, or a wrong pose, scores low, so users
and the tracker can tell a good refinement from a failed one without ground truth.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["FIT_TOL", "fit_score"]

#: Default tolerance, as a fraction of the box diagonal (about 5 mm on a mug): wide enough for the
#: sensor noise and the spacing of a 1024-point prior, narrow enough that a pose 5-10° off loses
#: a good part of its points.
FIT_TOL = 0.03


def fit_score(
    points: np.ndarray,
    prior: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    s: np.ndarray,
    tol: float = FIT_TOL,
) -> np.ndarray:
    """Share of observed points near the posed prior, per object.

    Args:
        points: (N, 3) or (B, N, 3) observed points, camera frame, metres.
        prior: (M, 3) or (B, M, 3) prior points, normalised box of side 1.
        R: (3, 3) / (B, 3, 3); t: (3,) / (B, 3); s: (3,) / (B, 3): the pose
            (``x = R (s * p) + t``).
        tol: distance threshold as a fraction of ``||s||`` (at least the median distance between
            neighbouring posed prior points).

    Returns:
        () or (B,) float in [0, 1]; NaN for an object with no points or a non-finite pose.
    """
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be positive, got {tol}")
    pts, pri = np.asarray(points, np.float64), np.asarray(prior, np.float64)
    single = pts.ndim == 2
    pts = pts[None] if single else pts
    pri = pri[None] if pri.ndim == 2 else pri
    R, t, s = (
        np.asarray(x, np.float64).reshape(-1, *shape) for x, shape in ((R, (3, 3)), (t, (3,)), (s, (3,)))
    )
    B = len(pts)
    if pts.ndim != 3 or pts.shape[-1] != 3 or pri.shape[-1] != 3 or not (len(R) == len(t) == len(s) == B):
        raise ValueError(f"points {pts.shape}, prior {pri.shape}, poses {len(R)}: shapes disagree")
    if len(pri) == 1 and B > 1:
        pri = np.broadcast_to(pri, (B, *pri.shape[1:]))
    out = np.full(B, np.nan)
    for b in range(B):
        if not (len(pts[b]) and np.all(np.isfinite(R[b])) and np.all(np.isfinite(t[b])) and np.all(s[b] > 0)):
            continue
        placed = (pri[b] * s[b]) @ R[b].T + t[b]
        tree = cKDTree(placed)
        spacing = float(np.median(tree.query(placed, k=2)[0][:, 1])) if len(placed) > 1 else 0.0
        d, _ = tree.query(pts[b], k=1)
        out[b] = float(np.mean(d <= max(tol * np.linalg.norm(s[b]), spacing)))
    return out[0] if single else out
