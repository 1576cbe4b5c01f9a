"""The CATRE network: one refinement iteration and the iterative loop (DESIGN.md §1-§3)."""

from __future__ import annotations

import copy
from collections.abc import Iterable
from typing import NamedTuple

import torch
from torch import nn

from ..geometry.rotations import rot6d_to_matrix
from .config import CatreConfig, get_config
from .heads import RotHead, TSHead, init_head_weights
from .pointnet import PointNetEncoder


class Pose(NamedTuple):
    """A batch of 9-DoF poses: ``R: (B, 3, 3)``, ``t: (B, 3)`` metres, ``s: (B, 3)`` box sides, metres."""

    R: torch.Tensor
    t: torch.Tensor
    s: torch.Tensor


class Deltas(NamedTuple):
    """One iteration's prediction: ``rot6d: (B, 6)``, ``R: (B, 3, 3)``, ``t: (B, 3)``, ``s: (B, 3)``."""

    rot6d: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    s: torch.Tensor


def focalize(
    obs: torch.Tensor, prior: torch.Tensor, pose: Pose, centre: bool = True, scale: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """Put both clouds in the frame of the current estimate (DESIGN.md §2).

    ``obs: (B, N_o, 3)`` camera-frame points, ``prior: (B, N_p, 3)`` normalised prior.
    Returns ``O_hat = O - t`` and ``P_hat = R (s * p)``; with ``centre=False`` (the
    no-focalization ablation) ``O`` and ``R (s * p) + t``. ``scale=False`` (instance level: the
    prior is the model's points in metres) gives ``P_hat = R p``.

    Point draws: ``obs`` may hold ``D`` draws of each of the ``B`` objects, draw-major (row
    ``j * B + i`` is draw ``j`` of object ``i``), with ``pose`` tiled the same way (every draw of
    an object at the same pose); the prior, which does not depend on the draw, is then focalized
    once per object with the first ``B`` poses.
    """
    B = prior.shape[0]
    prior_pose = pose if pose.R.shape[0] == B else Pose(*(x[:B] for x in pose))
    prior = prior * prior_pose.s[:, None, :] if scale else prior
    prior_hat = torch.matmul(prior, prior_pose.R.transpose(1, 2))
    if centre:
        return obs - pose.t[:, None, :], prior_hat
    return obs, prior_hat + prior_pose.t[:, None, :]


def apply_deltas(pose: Pose, deltas: Deltas) -> Pose:
    """``R = R_delta @ R_init``, ``t = t_init + t_delta``, ``s = s_init + s_delta``."""
    return Pose(torch.matmul(deltas.R, pose.R), pose.t + deltas.t, pose.s + deltas.s)


class CATRE(nn.Module):
    """The CATRE refiner network (parameter names follow the reference implementation).

    ``pcl_net`` (shared PointNet), ``rot_head.rot_head_{x,y}`` and ``ts_head``; with
    ``share_encoder=False`` a second encoder ``prior_net`` encodes the prior. The instance-level
    network (``config.level == "instance"``) has the same names without ``ts_head.fc_s``: its
    T-Head predicts the translation only, and ``pose.s`` (the model's box) passes unchanged.
    """

    def __init__(self, config: CatreConfig | str = "catre") -> None:
        super().__init__()
        cfg = get_config(config)
        self.config = cfg
        enc = dict(
            input_transform=cfg.input_transform,
            feature_transform=cfg.feature_transform,
            global_dim=cfg.global_dim,
        )
        self.pcl_net = PointNetEncoder(**enc)
        self.prior_net = None if cfg.share_encoder else PointNetEncoder(**enc)
        self.rot_head = RotHead(
            in_dim=cfg.feature_dim,
            global_dim=cfg.global_dim,
            feat_dim=cfg.feat_dim,
            n_points=cfg.n_points,
            gn_groups=cfg.gn_groups,
            pool=cfg.rot_pool,
            single=cfg.rot_head == "single",
        )
        ts_in = cfg.feature_dim * (2 if cfg.ts_prior_feature else 1) + (3 if cfg.ts_init_size else 0)
        self.ts_head = TSHead(
            ts_in, cfg.feat_dim, cfg.gn_groups, n_size=3 if cfg.ts_init_size else 0,
            predict_size=not cfg.instance,
        )  # fmt: skip
        init_head_weights(self.rot_head)
        init_head_weights(self.ts_head)
        nn.init.normal_(self.ts_head.fc_t.weight, std=0.01)
        if self.ts_head.fc_s is not None:
            nn.init.normal_(self.ts_head.fc_s.weight, std=0.01)

    def encode(self, obs_hat: torch.Tensor, prior_hat: torch.Tensor):
        """Encode both clouds: returns ``(point_o, glob_o), (point_p, glob_p)``, each with the
        batch of its input (``obs_hat`` may hold several draws per prior: :func:`focalize`)."""
        if self.prior_net is None and obs_hat.shape[1] == prior_hat.shape[1]:
            # One encoder pass over all clouds: larger matrix products, half the kernel launches.
            point, glob = self.pcl_net(torch.cat([obs_hat, prior_hat], dim=0))
            B = obs_hat.shape[0]
            return (point[:B], glob[:B]), (point[B:], glob[B:])
        prior_net = self.pcl_net if self.prior_net is None else self.prior_net
        return self.pcl_net(obs_hat), prior_net(prior_hat)

    def forward(self, obs_hat: torch.Tensor, prior_hat: torch.Tensor, s_init: torch.Tensor) -> Deltas:
        """One iteration on focalized inputs.

        ``obs_hat: (B, N_o, 3)``, ``prior_hat: (B, N_p, 3)``, ``s_init: (B, 3)`` -> :class:`Deltas`.
        Point draws: ``obs_hat`` and ``s_init`` may hold ``D * B`` rows, ``D`` draws of each object
        draw-major (:func:`focalize`); the prior is then encoded once per object, not once per
        draw, and its features are shared by the draws (a draw's output is the same as with the
        prior repeated).
        """
        cfg = self.config
        if obs_hat.shape[1] != cfg.n_obs or prior_hat.shape[1] != cfg.n_prior:
            raise ValueError(
                f"the network expects {cfg.n_obs} observed and {cfg.n_prior} prior points, got "
                f"{obs_hat.shape[1]} and {prior_hat.shape[1]}"
            )
        n_obs, n_prior = obs_hat.shape[0], prior_hat.shape[0]
        draws = 1
        if n_obs != n_prior:  # (a static check under torch.export, whose batches share one symbol)
            draws = n_obs // n_prior if n_prior > 0 else 0
            if draws < 1 or draws * n_prior != n_obs:
                raise ValueError(
                    f"obs_hat holds {n_obs} clouds for {n_prior} priors: a whole number of draws per "
                    "prior is needed"
                )
        # Every layer casts its input to its own weights' dtype, so a bf16 copy of the network
        # (bf16_copy) runs without per-call weight casts; poses stay fp32 outside.
        (point_o, glob_o), (point_p, glob_p) = self.encode(obs_hat, prior_hat)
        if draws > 1:  # every draw of an object sees its one prior encoding
            point_p, glob_p = point_p.repeat(draws, 1, 1), glob_p.repeat(draws, 1)
        # Max over points of [global ; point] is [global ; max of point].
        pooled = [glob_o, point_o.amax(dim=1)]
        if cfg.ts_prior_feature:
            pooled += [glob_p, point_p.amax(dim=1)]
        if cfg.ts_init_size:
            pooled.append(s_init)
        ts_dtype = self.ts_head.fc_t.weight.dtype
        t_delta, s_delta = self.ts_head(torch.cat([x.to(ts_dtype) for x in pooled], dim=1))
        if s_delta is None:  # the instance-level T-Head: the size is the model's, fixed
            s_delta = torch.zeros_like(t_delta)
        rot6d = self.rot_head(
            torch.cat([point_o, point_p], dim=1),
            torch.stack([glob_o, glob_p], dim=1),
            (cfg.n_obs, cfg.n_prior),
        )
        # The rotation is built in fp32 whatever the autocast precision of the network.
        rot6d = rot6d.float()
        return Deltas(rot6d, rot6d_to_matrix(rot6d), t_delta.float(), s_delta.float())

    def step(self, obs: torch.Tensor, prior: torch.Tensor, pose: Pose) -> tuple[Pose, Deltas]:
        """One refinement iteration from camera-frame ``obs: (B, N_o, 3)`` and ``prior: (B, N_p, 3)``."""
        cfg = self.config
        obs_hat, prior_hat = focalize(obs, prior, pose, centre=cfg.focalize, scale=not cfg.instance)
        deltas = self(obs_hat, prior_hat, pose.s)
        return apply_deltas(pose, deltas), deltas

    def iterate(
        self,
        obs: torch.Tensor,
        prior: torch.Tensor,
        pose: Pose,
        iters: int | None = None,
        detach: bool = True,
        chunk: int | None = None,
    ) -> list[Pose]:
        """Run ``iters`` iterations (default ``config.iters``); returns every iteration's pose.

        The observed cloud is sampled once by the caller and reused; each iteration re-focalizes
        with the previous estimate. ``detach=True`` stops gradients between iterations, as in
        the reference's training. ``chunk``: run at most this many objects through all the
        iterations at a time (objects are independent, so results do not change); chunks of a
        few thousand points keep every activation in cache, which on a CPU is worth ~2x.

        Point draws (``obs`` with ``D * B`` rows for ``B`` priors, draw-major, ``pose`` tiled:
        :func:`focalize`): one iteration only, since the next pose is the caller's mean of the
        draws; a chunk then holds every draw of ``chunk // D`` objects.
        """
        iters = self.config.iters if iters is None else iters
        if iters < 1:
            raise ValueError(f"iters must be >= 1, got {iters}")
        B = prior.shape[0]
        D = obs.shape[0] // max(B, 1)
        if D > 1 and iters != 1:
            raise ValueError(f"iters: point draws ({D} per prior) run one iteration per call, got {iters}")
        per = max(1, chunk // D) if chunk is not None and chunk > 0 else B
        if per < B:  # draw-major rows: object i's draws are rows i, B + i, 2B + i, ...

            def rows(x: torch.Tensor, i: int) -> torch.Tensor:  # every draw of objects i .. i + per
                return x.unflatten(0, (D, B))[:, i : i + per].flatten(0, 1)

            def join(xs: list[torch.Tensor]) -> torch.Tensor:
                return torch.cat([x.unflatten(0, (D, -1)) for x in xs], dim=1).flatten(0, 1)

            parts = [
                self.iterate(
                    rows(obs, i), prior[i : i + per], Pose(*(rows(x, i) for x in pose)), iters, detach
                )
                for i in range(0, B, per)
            ]
            return [Pose(*(join([p[k][j] for p in parts]) for j in range(3))) for k in range(iters)]
        poses = []
        for _ in range(iters):
            if detach:
                pose = Pose(*(x.detach() for x in pose))
            pose, _ = self.step(obs, prior, pose)
            poses.append(pose)
        return poses

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


def bf16_copy(net: CATRE, keep_fp32: Iterable[str] = ()) -> CATRE:
    """A copy of ``net`` for bf16 inference: bf16 weights except the first layer of each
    encoder and of the input T-Net (they see raw coordinates, which bf16 would round to ~0.4 mm),
    the last layer of each T-Net (its output is added to the identity) and the tiny TS-Head (its
    deltas and the initial size keep fp32 resolution).

    ``keep_fp32``: names of further submodules (``"pcl_net.conv2"``) to keep in fp32. Kept
    weights are copied from ``net`` unrounded; only the other parameters are cast.
    """
    out = copy.deepcopy(net)
    keep = ["ts_head", *keep_fp32]
    for prefix, enc in (("pcl_net", out.pcl_net), ("prior_net", out.prior_net)):
        if enc is None:
            continue
        keep.append(f"{prefix}.conv1")
        for tnet in ("stn", "fstn"):
            if getattr(enc, tnet) is not None:
                keep.append(f"{prefix}.{tnet}.fc3")  # the transform is I + fc3: see TNet
        if enc.stn is not None:
            keep.append(f"{prefix}.stn.conv1")
    modules = dict(out.named_modules())
    unknown = [k for k in keep if k not in modules]
    if unknown:
        raise ValueError(f"keep_fp32: no submodule named {unknown[0]!r}")
    kept = {id(m) for k in keep for m in modules[k].modules()}
    for m in out.modules():
        if id(m) in kept:
            continue
        for param in m.parameters(recurse=False):
            param.data = param.data.to(torch.bfloat16)
    return out


def auto_chunk(config: CatreConfig, points_per_chunk: int = 4096) -> int:
    """Objects per chunk so that a chunk holds about ``points_per_chunk`` points (both clouds)."""
    return max(1, points_per_chunk // config.n_points)


def build_model(config: CatreConfig | str = "catre", **overrides) -> CATRE:
    """Build a randomly initialised CATRE network from a named config (see ``MODEL_CONFIGS``)."""
    return CATRE(get_config(config, **overrides))
