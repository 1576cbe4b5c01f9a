"""Rot-Head and TS-Head (reference names ``rot_head.rot_head_{x,y}`` and ``ts_head``)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .layers import PointConv, PointGroupNorm


class RotBranch(nn.Module):
    """One Rot-Head branch: per-point MLP (GroupNorm + GELU) -> ``out_dim`` votes -> pooled.

    Input is the factored encoder output of the concatenated clouds: ``point: (B, N, 64)`` and,
    for each of the ``S`` cloud segments (observed, prior), its global feature
    ``glob: (B, S, 1024)`` with the segment lengths ``sizes``. The first layer's global part is
    computed once per segment instead of once per point, which removes most of the head's work.
    """

    def __init__(
        self,
        in_dim: int,
        global_dim: int,
        feat_dim: int,
        out_dim: int,
        n_points: int,
        gn_groups: int = 32,
        pool: str = "conv_p",
    ) -> None:
        super().__init__()
        self.global_dim = global_dim
        self.layers = nn.ModuleList(
            [
                PointConv(in_dim, feat_dim),
                PointGroupNorm(gn_groups, feat_dim),
                nn.GELU(),
                PointConv(feat_dim, feat_dim),
                PointGroupNorm(gn_groups, feat_dim),
                nn.GELU(),
            ]
        )
        self.neck = nn.ModuleList([PointConv(feat_dim, out_dim)])
        self.pool = pool
        # conv_p: Conv1d(N_o + N_p, 1, 1) over the point-index axis, as in the reference.
        self.conv_p = PointConv(n_points, 1) if pool == "conv_p" else None

    def forward(self, point: torch.Tensor, glob: torch.Tensor, sizes: tuple[int, ...]) -> torch.Tensor:
        conv0 = self.layers[0]
        w = conv0.matrix
        w_glob, w_point = w[:, : self.global_dim], w[:, self.global_dim :]
        seg_bias = F.linear(glob.to(w.dtype), w_glob, conv0.bias)  # (B, S, F): global part, once per segment
        h = F.linear(point.to(w.dtype), w_point)  # (B, N, F)
        start = 0
        for i, n in enumerate(sizes):  # in place: linear's backward does not need its output
            h[:, start : start + n] += seg_bias[:, i : i + 1]
            start += n
        for layer in self.layers[1:]:
            h = layer(h)
        votes = self.neck[0](h)  # (B, N, out)
        if self.pool == "conv_p":
            w_p = self.conv_p.matrix[0].to(votes.dtype)  # (N,)
            return torch.einsum("bnc,n->bc", votes, w_p) + self.conv_p.bias.to(votes.dtype)
        if self.pool == "max":
            return votes.amax(dim=1)
        return votes.mean(dim=1)


class RotHead(nn.Module):
    """Two branches (``rot_head_x``, ``rot_head_y``) give the 6D rotation's two columns.

    With ``single=True`` one branch (``rot_head_xy``) predicts all six numbers.
    """

    def __init__(
        self,
        in_dim: int,
        global_dim: int,
        feat_dim: int,
        n_points: int,
        gn_groups: int,
        pool: str,
        single: bool = False,
    ) -> None:
        super().__init__()
        args = dict(
            in_dim=in_dim,
            global_dim=global_dim,
            feat_dim=feat_dim,
            n_points=n_points,
            gn_groups=gn_groups,
            pool=pool,
        )
        self.single = single
        if single:
            self.rot_head_xy = RotBranch(out_dim=6, **args)
        else:
            self.rot_head_x = RotBranch(out_dim=3, **args)
            self.rot_head_y = RotBranch(out_dim=3, **args)

    def forward(self, point: torch.Tensor, glob: torch.Tensor, sizes: tuple[int, ...]) -> torch.Tensor:
        """Returns the 6D rotation ``(B, 6)``."""
        if self.single:
            return self.rot_head_xy(point, glob, sizes)
        return torch.cat([self.rot_head_x(point, glob, sizes), self.rot_head_y(point, glob, sizes)], dim=1)


class TSHead(nn.Module):
    """MLP on the pooled feature (+ s_init): ``x: (B, in_dim) -> (t_delta (B, 3), s_delta (B, 3))``.

    ``n_size``: how many of the last input columns are ``s_init`` (3, or 0 without it). See
    :meth:`set_size_gain` for the training-time gain on those columns. ``predict_size=False`` is
    the instance-level T-Head: no ``fc_s`` (state dict ``linears.*`` and ``fc_t.*`` only) and
    ``s_delta`` is None.
    """

    def __init__(
        self,
        in_dim: int,
        feat_dim: int = 256,
        gn_groups: int = 32,
        n_size: int = 3,
        predict_size: bool = True,
    ) -> None:
        super().__init__()
        self.n_size = n_size
        self.size_gain = 1.0
        self.register_state_dict_post_hook(_fold_size_gain)
        self.register_load_state_dict_pre_hook(_unfold_size_gain)
        self.linears = nn.ModuleList(
            [
                nn.Linear(in_dim, feat_dim),
                nn.GroupNorm(gn_groups, feat_dim),
                nn.GELU(),
                nn.Linear(feat_dim, feat_dim),
                nn.GroupNorm(gn_groups, feat_dim),
                nn.GELU(),
            ]
        )
        self.fc_t = nn.Linear(feat_dim, 3)
        self.fc_s = nn.Linear(feat_dim, 3) if predict_size else None

    def set_size_gain(self, gain: float) -> None:
        """Feed ``gain * s_init`` instead of ``s_init``, keeping the function unchanged.

        In metres ``s_init`` (~0.1) is about 100x smaller than the pooled features, so its
        first-layer weights must grow ~100x before the head can subtract it from the size it reads
        off the cloud; at lr 1e-4 that takes longer than any training here and the size deltas
        stay near zero (docs/experiments/size_gain.md). With a gain the in-memory
        weights of those columns are divided by it; :meth:`state_dict` multiplies them back, so
        every file holds the paper's parametrization and loading divides again.
        """
        gain = float(gain)
        if not (math.isfinite(gain) and gain > 0):
            raise ValueError(f"size gain must be a positive finite number, got {gain}")
        if self.n_size:
            with torch.no_grad():
                self.linears[0].weight[:, -self.n_size :] *= self.size_gain / gain
        self.size_gain = gain

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        if self.size_gain != 1.0 and self.n_size:
            x = torch.cat([x[:, : -self.n_size], x[:, -self.n_size :] * self.size_gain], dim=1)
        for layer in self.linears:
            x = layer(x)
        return self.fc_t(x), None if self.fc_s is None else self.fc_s(x)


def _scale_size_columns(module: TSHead, state: dict, prefix: str, factor: float) -> None:
    # A new tensor: the state dict's entries share storage with the parameters.
    key = prefix + "linears.0.weight"
    if factor != 1.0 and module.n_size and key in state:
        w = state[key].clone()
        w[:, -module.n_size :] *= factor
        state[key] = w


def _fold_size_gain(module: TSHead, state: dict, prefix: str, local_metadata: dict) -> None:
    # state_dict post-hook: the saved weight is the paper's (s_init in metres).
    _scale_size_columns(module, state, prefix, module.size_gain)


def _unfold_size_gain(module: TSHead, state: dict, prefix: str, *args) -> None:
    # load_state_dict pre-hook: the inverse of _fold_size_gain.
    _scale_size_columns(module, state, prefix, 1.0 / module.size_gain)


def init_head_weights(module: nn.Module, std: float = 0.001) -> None:
    """The reference initialisation of the heads: weights N(0, std), bias 0, GroupNorm (1, 0)."""
    for m in module.modules():
        if isinstance(m, (PointConv, nn.Linear)):
            nn.init.normal_(m.weight, std=std)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.GroupNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
