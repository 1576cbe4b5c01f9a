"""Training augmentations (DESIGN.md §5): depth corruption before back-projection, and FS-Net style
pose augmentation (per-axis stretch, small rotation and shift) on batched samples."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class DepthAugment:
    """``(depth (H, W) float32 metres, mask (H, W) bool, rng) -> depth``.

    Zero pixels get N(0, ``zero_fill_std``) values (the reference centres them on the median of
    the zero pixels, i.e. 0; negative draws stay invalid); with ``drop_prob`` a ``drop_frac``
    share of the pixels is zeroed; with ``noise_prob`` Gaussian noise of ``noise_level`` metres is
    added to the valid pixels. Only the mask's bounding box is touched: nothing else is used.
    """

    zero_fill_std: float = 0.1
    drop_prob: float = 0.5
    drop_frac: float = 0.2
    noise_prob: float = 0.9
    noise_level: float = 0.01

    def __call__(self, depth: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        ys, xs = np.nonzero(mask)
        if len(ys) == 0:
            return depth
        out = np.array(depth, dtype=np.float32, copy=True)
        win = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
        d = out[win]
        zero = d <= 0
        if self.zero_fill_std > 0 and zero.any():
            d[zero] = np.maximum(rng.normal(0.0, self.zero_fill_std, int(zero.sum())), 0.0)
        if rng.random() < self.drop_prob:
            d[rng.random(d.shape) < self.drop_frac] = 0.0
        if rng.random() < self.noise_prob:
            valid = d > 0
            d[valid] = np.maximum(d[valid] + rng.normal(0.0, self.noise_level, int(valid.sum())), 0.0)
        return out


def _rotation_xyz(angles: torch.Tensor) -> torch.Tensor:
    """``angles: (B, 3)`` radians -> ``Rz @ Ry @ Rx`` ``(B, 3, 3)``."""
    cx, cy, cz = torch.cos(angles).unbind(1)
    sx, sy, sz = torch.sin(angles).unbind(1)
    one, zero = torch.ones_like(cx), torch.zeros_like(cx)
    Rx = torch.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx], 1).view(-1, 3, 3)
    Ry = torch.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], 1).view(-1, 3, 3)
    Rz = torch.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one], 1).view(-1, 3, 3)
    return Rz @ Ry @ Rx


def augment_batch(
    batch: dict[str, torch.Tensor],
    generator: torch.Generator,
    stretch_prob: float = 0.5,
    stretch_range: tuple[float, float] = (0.8, 1.2),
    rt_prob: float = 0.5,
    rot_deg: float = 15.0,
    shift_xy: float = 0.005,
    shift_z: float = 0.025,
) -> dict[str, torch.Tensor]:
    """Pose augmentation of a training batch (returns a new dict; inputs are not modified).

    Keys used: ``points (B, N, 3)``, ``R (B, 3, 3)``, ``t (B, 3)``, ``size (B, 3)``, ``R_init``,
    ``t_init``, ``size_init``, ``symmetric (B,)``; at the instance level also ``prior``,
    ``model_points`` and ``sym_t`` (the model is the object: it is stretched with it).

    - stretch (prob ``stretch_prob``): the object is scaled per object axis by factors in
      ``stretch_range`` -- points (in the gt object frame), gt size and init size together; x and z
      share their mean factor for y-symmetric objects so they stay symmetric.
    - rotate/shift (prob ``rt_prob``): everything is rotated about the object centre by up to
      ``rot_deg`` per axis and shifted by up to ``shift_xy`` (x, y) and ``shift_z`` (z) metres.
    """
    out = dict(batch)
    pts, R, t, s = batch["points"], batch["R"], batch["t"], batch["size"]
    B, dev, dt = pts.shape[0], pts.device, pts.dtype

    def rand(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=generator).to(dev, dt)

    lo, hi = stretch_range
    f = lo + (hi - lo) * rand(B, 3)
    sym = batch["symmetric"].to(dev, torch.bool)
    xz = 0.5 * (f[:, 0] + f[:, 2])
    f = torch.where(sym[:, None], torch.stack([xz, f[:, 1], xz], 1), f)
    f = torch.where((rand(B) < stretch_prob)[:, None], f, torch.ones_like(f))
    local = torch.einsum("bji,bnj->bni", R, pts - t[:, None])  # R^T (x - t)
    pts = torch.einsum("bij,bnj->bni", R, local * f[:, None]) + t[:, None]
    out["size"] = s * f
    if "size_init" in batch:
        out["size_init"] = batch["size_init"] * f
    if "model_points" in batch:  # instance level: the prior is the object's own model, stretched too
        for k in ("prior", "model_points", "sym_t"):  # sym_t: x and z share f on symmetric objects
            out[k] = batch[k] * f[:, None]

    apply_rt = rand(B) < rt_prob
    ang = (2 * rand(B, 3) - 1) * np.deg2rad(rot_deg)
    Ra = _rotation_xyz(ang * apply_rt[:, None])
    lim = torch.tensor([shift_xy, shift_xy, shift_z], device=dev, dtype=dt)
    dtr = (2 * rand(B, 3) - 1) * lim * apply_rt[:, None]
    pts = torch.einsum("bij,bnj->bni", Ra, pts - t[:, None]) + (t + dtr)[:, None]
    out["points"] = pts
    out["R"] = Ra @ R
    out["t"] = t + dtr
    if "R_init" in batch:
        out["R_init"] = Ra @ batch["R_init"]
        out["t_init"] = t + dtr + torch.einsum("bij,bj->bi", Ra, batch["t_init"] - t)
    return out
