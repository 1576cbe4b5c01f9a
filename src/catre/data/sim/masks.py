"""Detector-like instance masks and depth artefacts: what Mask R-CNN masks and a depth sensor
do to an object's observation, as a seeded corruption of the exact render mask.

A real detector's mask is never the object's exact silhouette. :func:`corrupt_mask` applies, in
this order (each part optional, all parameters in :class:`MaskNoise`):

1. dilation or erosion by a few pixels (the mask's border is off by ``morph_px``);
2. bleed at occlusion borders: pixels of a neighbouring instance within ``bleed_px`` of the mask
   join it, or the object's own pixels within ``bleed_px`` of a neighbour leave it;
3. background leakage: support-plane (background) pixels next to the object, nearest first and
   those below its centre first (where the table meets the object), up to ``leak`` times the
   object's pixel count;
4. truncation: a strip of the mask's box cut off at one side (an object leaving the image, a box
   that is too small), up to ``truncate`` of its width or height.

:func:`corrupt_depth` adds the sensor's part inside a mask: flying pixels (depths interpolated
between the object and what lies behind it, at depth discontinuities) and missing-depth holes.

Named profiles (:data:`MASK_PROFILES`): ``clean`` (the exact mask), ``maskrcnn`` (a good detector
on REAL275: borders +-2 px, leakage up to 10 %, some bleed and flying pixels) and ``harsh`` (up to
20 % leakage, +-4 px, truncation, more holes). Every draw comes from the generator it is given,
so a seed fixes the result.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage

__all__ = [
    "MASK_PROFILES",
    "MaskNoise",
    "corrupt_depth",
    "corrupt_mask",
    "mask_profile",
]


@dataclass(frozen=True)
class MaskNoise:
    """Parameters of the mask and depth corruption (module doc).

    Attributes:
        name: profile name.
        morph_px: ``(lo, hi)`` border shift in pixels, drawn uniformly from the integers in
            ``[lo, hi]`` (negative: erosion, positive: dilation).
        bleed_prob: probability that the mask bleeds at its occlusion borders (into a neighbour
            or from it, equally likely); bleed_px: its width in pixels.
        leak: ``(lo, hi)`` background leakage, drawn uniformly, as a fraction of the object's own
            mask pixels; leak_prob: probability that there is any.
        truncate_prob: probability of a truncation; truncate: ``(lo, hi)`` fraction of the box
            width or height cut off.
        flying_prob: probability that a pixel of the mask at a depth discontinuity (a 3x3
            neighbour more than ``flying_jump`` metres away) gets an interpolated depth.
        hole_frac: ``(lo, hi)`` fraction of the mask's pixels whose depth is lost, in round holes.
    """

    name: str = "custom"
    morph_px: tuple[int, int] = (0, 0)
    bleed_prob: float = 0.0
    bleed_px: int = 2
    leak: tuple[float, float] = (0.0, 0.0)
    leak_prob: float = 1.0
    truncate_prob: float = 0.0
    truncate: tuple[float, float] = (0.05, 0.3)
    flying_prob: float = 0.0
    flying_jump: float = 0.02
    hole_frac: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        lo, hi = self.morph_px
        if int(lo) != lo or int(hi) != hi or lo > hi:
            raise ValueError(f"morph_px must be whole numbers lo <= hi, got {self.morph_px}")
        for name in ("leak", "truncate", "hole_frac"):
            a, b = getattr(self, name)
            if not 0.0 <= a <= b <= 1.0:
                raise ValueError(f"{name} must satisfy 0 <= lo <= hi <= 1, got {(a, b)}")
        for name in ("bleed_prob", "leak_prob", "truncate_prob", "flying_prob"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {p}")
        if self.bleed_px < 0:
            raise ValueError(f"bleed_px must be >= 0, got {self.bleed_px}")
        if not self.flying_jump > 0:
            raise ValueError(f"flying_jump must be positive, got {self.flying_jump}")

    @property
    def touches_depth(self) -> bool:
        """Whether :func:`corrupt_depth` changes anything."""
        return self.flying_prob > 0 or self.hole_frac[1] > 0

    def with_leak(self, fraction: float) -> MaskNoise:
        """This profile with a fixed background leakage (the leakage sweep)."""
        return replace(self, name=f"{self.name}+leak{fraction:g}", leak=(fraction, fraction), leak_prob=1.0)


#: The named profiles (module doc).
MASK_PROFILES: Mapping[str, MaskNoise] = {
    "clean": MaskNoise("clean"),
    "maskrcnn": MaskNoise(
        "maskrcnn", morph_px=(-2, 2), bleed_prob=0.3, bleed_px=2, leak=(0.0, 0.1), leak_prob=0.8,
        truncate_prob=0.05, truncate=(0.05, 0.15), flying_prob=0.3, hole_frac=(0.0, 0.03),
    ),
    "harsh": MaskNoise(
        "harsh", morph_px=(-4, 4), bleed_prob=0.5, bleed_px=4, leak=(0.05, 0.2), leak_prob=1.0,
        truncate_prob=0.2, truncate=(0.05, 0.3), flying_prob=0.6, hole_frac=(0.0, 0.08),
    ),
}  # fmt: skip


def mask_profile(name: str | MaskNoise) -> MaskNoise:
    """The profile called ``name`` (or ``name`` itself when it is a :class:`MaskNoise`)."""
    if isinstance(name, MaskNoise):
        return name
    if name not in MASK_PROFILES:
        raise ValueError(f"unknown mask profile {name!r}; expected one of {tuple(MASK_PROFILES)}")
    return MASK_PROFILES[name]


def _disk(r: int) -> np.ndarray:
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    return x * x + y * y <= r * r


def _crop(mask: np.ndarray, pad: int) -> tuple[slice, slice]:
    ys, xs = np.nonzero(mask)
    H, W = mask.shape
    return (slice(max(ys.min() - pad, 0), min(ys.max() + pad + 1, H)),
            slice(max(xs.min() - pad, 0), min(xs.max() + pad + 1, W)))  # fmt: skip


def corrupt_mask(
    labels: np.ndarray,
    inst_id: int,
    noise: MaskNoise | str,
    rng: np.random.Generator,
    depth: np.ndarray | None = None,
    background_id: int = 255,
) -> np.ndarray:
    """A detector-like mask of instance ``inst_id`` (module doc, steps 1-4).

    Args:
        labels: (H, W) integer instance image (NOCS ``_mask.png``: ``background_id`` = background).
        inst_id: the object's value in ``labels``.
        noise: a :class:`MaskNoise` or a profile name.
        rng: the generator of every draw.
        depth: (H, W) depth (any unit, 0 = missing); background pixels without depth never leak
            in. None: every background pixel may.

    Returns:
        (H, W) bool mask; the exact mask when the object has no pixels.
    """
    prof = mask_profile(noise)
    lab = np.asarray(labels)
    if lab.ndim != 2:
        raise ValueError(f"labels must have shape (H, W), got {lab.shape}")
    if depth is not None and np.shape(depth) != lab.shape:
        raise ValueError(f"depth must have the labels' shape {lab.shape}, got {np.shape(depth)}")
    exact = lab == inst_id
    n_obj = int(exact.sum())
    # Every variate is drawn whatever the profile, so profiles change the mask smoothly.
    u = rng.random(8)
    if n_obj == 0:
        return exact
    lo, hi = prof.morph_px
    k = int(lo + min(int(u[0] * (hi - lo + 1)), hi - lo))
    pad = max(abs(k), prof.bleed_px) + 2 + int(np.sqrt(n_obj))  # room for the leakage band
    sl = _crop(exact, pad)
    m = exact[sl].copy()
    lab_c = lab[sl]
    # 1. border shift
    if k:
        # outside the crop is only the image's edge (the crop is padded): erosion keeps it
        op = ndimage.binary_dilation if k > 0 else ndimage.binary_erosion
        shifted = op(m, structure=_disk(1), iterations=abs(k), border_value=int(k < 0))
        if shifted.any():
            m = shifted
    # 2. bleed at occlusion borders
    others = (lab_c != inst_id) & (lab_c != background_id)
    if u[1] < prof.bleed_prob and prof.bleed_px > 0 and others.any():
        ring = ndimage.binary_dilation(m, structure=_disk(prof.bleed_px))
        if u[2] < 0.5:
            m = m | (ring & others)  # the mask takes the neighbour's border
        else:
            near = ndimage.binary_dilation(others, structure=_disk(prof.bleed_px)) & m
            if (m & ~near).any():
                m = m & ~near  # the neighbour takes the object's border
    # 3. background leakage, nearest first, below the object's centre first
    frac = prof.leak[0] + u[3] * (prof.leak[1] - prof.leak[0])
    n_leak = round(frac * n_obj) if u[4] < prof.leak_prob else 0
    if n_leak > 0:
        bg = (lab_c == background_id) & ~m
        if depth is not None:
            bg &= np.asarray(depth)[sl] > 0
        if bg.any():
            dist = ndimage.distance_transform_edt(~m)
            cy = float(np.nonzero(exact[sl])[0].mean())
            rows = np.arange(m.shape[0])[:, None]
            cost = np.where(rows > cy, dist, 2.0 * dist + 1.0)  # the support plane is below
            cand = np.flatnonzero(bg.ravel())
            take = cand[np.argsort(cost.ravel()[cand], kind="stable")[:n_leak]]
            m.ravel()[take] = True
    # 4. truncation: cut a strip off one side of the box
    if u[5] < prof.truncate_prob:
        ys, xs = np.nonzero(m)
        side = int(u[6] * 4) % 4
        f = prof.truncate[0] + u[7] * (prof.truncate[1] - prof.truncate[0])
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        cut = m.copy()
        if side == 0:
            cut[: y0 + int(f * (y1 - y0))] = False
        elif side == 1:
            cut[y1 - int(f * (y1 - y0)) :] = False
        elif side == 2:
            cut[:, : x0 + int(f * (x1 - x0))] = False
        else:
            cut[:, x1 - int(f * (x1 - x0)) :] = False
        if cut.any():
            m = cut
    out = np.zeros_like(exact)
    out[sl] = m
    return out


def corrupt_depth(
    depth: np.ndarray, mask: np.ndarray, noise: MaskNoise | str, rng: np.random.Generator
) -> np.ndarray:
    """Flying pixels and missing-depth holes inside ``mask`` (module doc); a new array.

    Args:
        depth: (H, W) float depth in metres, 0 = missing.
        mask: (H, W) bool, the (corrupted) mask the object is observed through.
        noise: a :class:`MaskNoise` or a profile name (``flying_prob``, ``flying_jump``,
            ``hole_frac``; holes have a radius of 1 px up to 3 % of the mask's size, at least 4).
        rng: the generator of every draw.
    """
    prof = mask_profile(noise)
    z = np.array(depth, dtype=np.float32, copy=True)
    m = np.asarray(mask, dtype=bool)
    if z.shape != m.shape or z.ndim != 2:
        raise ValueError(f"depth and mask must both be (H, W); got {z.shape} and {m.shape}")
    u = rng.random(2)
    if not m.any() or not prof.touches_depth:
        return z
    sl = _crop(m, 2)
    zc, mc = z[sl], m[sl]
    if prof.flying_prob > 0:
        valid = zc > 0
        big = np.where(valid, zc, -np.inf)
        small = np.where(valid, zc, np.inf)
        zmax = ndimage.maximum_filter(big, size=3)
        zmin = ndimage.minimum_filter(small, size=3)
        edge = mc & valid & np.isfinite(zmax) & np.isfinite(zmin) & (zmax - zmin > prof.flying_jump)
        pick = edge & (rng.random(zc.shape) < prof.flying_prob)
        w = rng.random(int(pick.sum())).astype(np.float32)
        zc[pick] = zmin[pick] + w * (zmax[pick] - zmin[pick])  # between the surfaces: flying
    frac = prof.hole_frac[0] + u[0] * (prof.hole_frac[1] - prof.hole_frac[0])
    valid = mc & (zc > 0)
    target = int(frac * valid.sum())  # a share of the pixels that have a depth to lose
    if target > 0:
        holes = np.zeros_like(mc)
        inside = np.flatnonzero(valid.ravel())
        r_max = max(4, int(0.03 * np.sqrt(len(inside))))  # holes grow with the object's image size
        lost = 0
        for _ in range(5000):  # round holes until the target is reached
            if lost >= target:
                break
            cy, cx = divmod(int(inside[rng.integers(len(inside))]), mc.shape[1])
            r = int(rng.integers(1, r_max + 1))
            ys = slice(max(cy - r, 0), min(cy + r + 1, mc.shape[0]))
            xs = slice(max(cx - r, 0), min(cx + r + 1, mc.shape[1]))
            d = _disk(r)[ys.start - (cy - r) : ys.stop - (cy - r), xs.start - (cx - r) : xs.stop - (cx - r)]
            new = d & ~holes[ys, xs] & valid[ys, xs]
            lost += int(new.sum())
            holes[ys, xs] |= d
        zc[holes & mc] = 0.0
    z[sl] = zc
    return z
