"""The CATRE training losses (DESIGN.md §4): ``L = L_pm + L_R + L_t + L_s``, symmetry-aware.

Reductions follow the reference: every term is a mean; the rotation terms are means over the
non-symmetric and the symmetric objects of the batch respectively.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch

from ..geometry.symmetry import align_symmetric_torch


@dataclass(frozen=True)
class LossWeights:
    """Weights of the loss terms (all 1 in the paper); 0 switches a term off (an ablation)."""

    pm: float = 1.0
    rot: float = 1.0
    trans: float = 1.0
    size: float = 1.0


def point_matching_loss(
    R_est: torch.Tensor,
    s_est: torch.Tensor,
    R_gt: torch.Tensor,
    s_gt: torch.Tensor,
    prior: torch.Tensor,
) -> torch.Tensor:
    """Mean over points of the L1 distance between ``R_gt (s_gt p)`` and ``R_est (s_est p)``.

    ``R_*: (B, 3, 3)``, ``s_*: (B, 3)``, ``prior: (B, N, 3)``. Rotation and size only, no
    translation; ``R_gt`` is expected already aligned for symmetric objects.
    """
    est = torch.matmul(prior * s_est[:, None], R_est.transpose(1, 2))
    tgt = torch.matmul(prior * s_gt[:, None], R_gt.transpose(1, 2))
    return (est - tgt).abs().sum(-1).mean()


def rotation_loss(
    R_est: torch.Tensor, R_gt: torch.Tensor, symmetric: torch.Tensor
) -> dict[str, torch.Tensor]:
    """``(3 - tr(R_gt R_est^T)) / 4`` for non-symmetric objects; L1 between the y axes otherwise.

    ``R_*: (B, 3, 3)``, ``symmetric: (B,)`` bool. Terms are absent when their subset is empty.
    """
    out: dict[str, torch.Tensor] = {}
    plain = ~symmetric
    if plain.any():
        tr = torch.einsum("bij,bij->b", R_est[plain], R_gt[plain])  # tr(R_est R_gt^T)
        out["loss_rot"] = ((3.0 - tr) / 4.0).mean()
    if symmetric.any():
        out["loss_rot_sym"] = (R_est[symmetric][..., 1] - R_gt[symmetric][..., 1]).abs().mean()
    return out


def catre_losses(
    R_est: torch.Tensor,
    t_est: torch.Tensor,
    s_est: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    s_gt: torch.Tensor,
    prior: torch.Tensor,
    symmetric: torch.Tensor,
    weights: LossWeights | None = None,
) -> dict[str, torch.Tensor]:
    """All loss terms of one iteration, weighted; ``sum(d.values())`` is the total.

    ``R_*: (B, 3, 3)``, ``t_*: (B, 3)``, ``s_*: (B, 3)`` (metres), ``prior: (B, N, 3)``,
    ``symmetric: (B,)`` bool (y-axis symmetric: bottle, bowl, can, handle-less mug).
    """
    w = weights or LossWeights()
    symmetric = symmetric.to(torch.bool)
    out: dict[str, torch.Tensor] = {}
    if w.pm:
        # Symmetric objects: the gt rotation about its y axis that best matches the estimate.
        R_match = torch.where(symmetric[:, None, None], align_symmetric_torch(R_gt, R_est.detach()), R_gt)
        out["loss_pm"] = w.pm * point_matching_loss(R_est, s_est, R_match, s_gt, prior)
    if w.rot:
        out.update({k: w.rot * v for k, v in rotation_loss(R_est, R_gt, symmetric).items()})
    if w.trans:
        out["loss_t_xy"] = w.trans * (t_est[:, :2] - t_gt[:, :2]).abs().mean()
        out["loss_t_z"] = w.trans * (t_est[:, 2] - t_gt[:, 2]).abs().mean()
    if w.size:
        out["loss_s"] = w.size * (s_est - s_gt).abs().mean()
    return out


def instance_losses(
    R_est: torch.Tensor,
    t_est: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    points: torch.Tensor,
    sym_R: torch.Tensor,
    sym_t: torch.Tensor,
    weights: LossWeights | None = None,
) -> dict[str, torch.Tensor]:
    """The instance-level loss of the paper's supplementary: ``L = L_pm + L_R + L_t``.

    ``L_pm = mean_x |(R_gt x + t_gt) - (R_est x + t_est)|_1`` over the model points
    ``points: (B, N, 3)`` (metres, model frame), ``L_R = (3 - tr(R_gt R_est^T)) / 4``,
    ``L_t = |t_gt - t_est|_1``. Symmetric objects as in BOP: the ground truth is first replaced by
    the symmetric pose ``[R_gt | t_gt] @ S_k`` closest to the estimate in ``L_pm`` (chosen without
    gradient), with ``sym_R: (B, K, 3, 3)``, ``sym_t: (B, K, 3)`` the model's symmetries (identity
    first; pad with identities). ``R_*: (B, 3, 3)``, ``t_*: (B, 3)``.
    """
    w = weights or LossWeights()
    R_cand = torch.matmul(R_gt[:, None], sym_R)  # (B, K, 3, 3)
    t_cand = t_gt[:, None] + torch.einsum("bij,bkj->bki", R_gt, sym_t)  # (B, K, 3)
    est = torch.matmul(points, R_est.transpose(1, 2)) + t_est[:, None]  # (B, N, 3)
    with torch.no_grad():
        tgt = torch.matmul(points[:, None], R_cand.transpose(2, 3)) + t_cand[:, :, None]  # (B, K, N, 3)
        k = (tgt - est.detach()[:, None]).abs().sum(-1).mean(-1).argmin(dim=1)  # (B,)
    b = torch.arange(len(k), device=k.device)
    R_match, t_match = R_cand[b, k], t_cand[b, k]
    out: dict[str, torch.Tensor] = {}
    if w.pm:
        tgt = torch.matmul(points, R_match.transpose(1, 2)) + t_match[:, None]
        out["loss_pm"] = w.pm * (est - tgt).abs().sum(-1).mean()
    if w.rot:
        tr = torch.einsum("bij,bij->b", R_est, R_match)
        out["loss_rot"] = w.rot * ((3.0 - tr) / 4.0).mean()
    if w.trans:
        out["loss_t"] = w.trans * (t_est - t_match).abs().sum(-1).mean()
    return out


def total_loss(terms: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """The sum of the loss terms."""
    return torch.stack(list(terms.values())).sum()
