"""The shared PointNet encoder (``pcl_net``) with its input and feature T-Nets, channels-last.

Two exact identities keep the layers that repeat across points cheap:
``max_n relu(h_n W + b) = relu(max_n(h_n W) + b)``, so the 1024-wide layers before a max-pool need
neither a bias nor a ReLU pass over all points; and ``(x T) W = x (T W)``, so each input
transform folds into the following layer's weight.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .layers import PointConv


class TNet(nn.Module):
    """A k x k transform regressor (``stn`` for k = 3, ``fstn`` for k = 64).

    ``x: (B, N, k) -> T: (B, k, k)``; the transform is applied as ``x @ T``.
    """

    def __init__(self, k: int) -> None:
        super().__init__()
        self.k = k
        self.conv1 = PointConv(k, 64)
        self.conv2 = PointConv(64, 128)
        self.conv3 = PointConv(128, 1024)
        self.fc1 = nn.Linear(1024, 512)
        self.fc2 = nn.Linear(512, 256)
        self.fc3 = nn.Linear(256, k * k)
        self.register_buffer("identity", torch.eye(k).reshape(k * k), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.conv1(x.to(self.conv1.weight.dtype))).to(self.conv2.weight.dtype)
        h = F.relu(self.conv2(h))
        g = F.relu(self.conv3(h, with_bias=False).amax(dim=1) + self.conv3.bias)  # (B, 1024)
        g = F.relu(self.fc1(g))
        g = F.relu(self.fc2(g))
        # fc3 and the identity stay fp32 in a bf16 network: bf16 rounds 1 + d to steps of 2^-8.
        dt = self.fc3.weight.dtype
        return (self.fc3(g.to(dt)) + self.identity.to(dt)).reshape(-1, self.k, self.k)


class PointNetEncoder(nn.Module):
    """PointNet without batch norm: ``x: (B, N, 3) -> (point (B, N, 64), global (B, 1024))``.

    The reference's per-point output is ``[global repeated N times ; point]`` (1088-d); it is
    returned factored so that the heads never materialise the repeated global part.
    """

    def __init__(
        self, input_transform: bool = True, feature_transform: bool = True, global_dim: int = 1024
    ) -> None:
        super().__init__()
        self.stn = TNet(3) if input_transform else None
        self.conv1 = PointConv(3, 64)
        self.fstn = TNet(64) if feature_transform else None
        self.conv2 = PointConv(64, 128)
        self.conv3 = PointConv(128, 512)
        self.conv4 = PointConv(512, global_dim)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.stn is not None:
            T = self.stn(x)  # (B, 3, 3)
            # (x T) W1^T = x (T W1^T): one small per-object weight instead of a transformed cloud.
            # The first layer runs in its weights' dtype (fp32 even in a bf16 network: see
            # catre.model.catre.bf16_copy) so that coordinates are not rounded to bf16.
            w1 = torch.matmul(T.to(self.conv1.weight.dtype), self.conv1.matrix.t())  # (B, 3, 64)
            h = F.relu(torch.baddbmm(self.conv1.bias, x.to(w1.dtype), w1))
        else:
            h = F.relu(self.conv1(x.to(self.conv1.weight.dtype)))
        if self.fstn is not None:
            T64 = self.fstn(h)  # fp32 even in a bf16 network (see TNet), and so is h @ T64
            h = torch.bmm(h.to(T64.dtype), T64)
        point = h  # (B, N, 64), in the first layer's dtype
        h = F.relu(self.conv2(h.to(self.conv2.weight.dtype)))
        h = F.relu(self.conv3(h))
        glob = self.conv4(h, with_bias=False).amax(dim=1) + self.conv4.bias  # (B, 1024)
        return point, glob
