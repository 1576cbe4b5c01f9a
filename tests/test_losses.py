"""The training losses of DESIGN.md §4."""

from __future__ import annotations

import math

import torch

from catre.geometry.rotations import rot6d_to_matrix
from catre.train.losses import LossWeights, catre_losses, point_matching_loss, rotation_loss, total_loss


def _ry(theta: float) -> torch.Tensor:
    c, s = math.cos(theta), math.sin(theta)
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _batch(B=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    R = rot6d_to_matrix(torch.randn(B, 6, generator=g))
    t = torch.randn(B, 3, generator=g)
    s = torch.rand(B, 3, generator=g) + 0.1
    prior = torch.rand(B, 32, 3, generator=g) - 0.5
    return R, t, s, prior


def test_zero_at_ground_truth():
    R, t, s, prior = _batch()
    terms = catre_losses(R, t, s, R, t, s, prior, torch.tensor([True, False, True, False]))
    assert set(terms) == {"loss_pm", "loss_rot", "loss_rot_sym", "loss_t_xy", "loss_t_z", "loss_s"}
    assert all(abs(v.item()) < 1e-6 for v in terms.values())


def test_rotation_loss_values():
    R = torch.eye(3)[None]
    R_est = _ry(math.pi / 2)[None]
    plain = rotation_loss(R_est, R, torch.tensor([False]))
    assert math.isclose(plain["loss_rot"].item(), (3 - 1) / 4, abs_tol=1e-6)  # trace of Ry(90°) = 1
    sym = rotation_loss(R_est, R, torch.tensor([True]))
    assert set(sym) == {"loss_rot_sym"} and sym["loss_rot_sym"].item() < 1e-6  # y axis unchanged


def test_symmetric_objects_ignore_rotation_about_y():
    R, t, s, prior = _batch(B=1)
    R_est = R @ _ry(1.1)
    sym = catre_losses(R_est, t, s, R, t, s, prior, torch.tensor([True]))
    assert sym["loss_pm"].item() < 1e-5 and sym["loss_rot_sym"].item() < 1e-6
    plain = catre_losses(R_est, t, s, R, t, s, prior, torch.tensor([False]))
    assert plain["loss_pm"].item() > 1e-2 and plain["loss_rot"].item() > 1e-2


def test_point_matching_is_mean_l1_distance_without_translation():
    R, _, s, prior = _batch(B=2)
    s2 = s + 0.1
    got = point_matching_loss(R, s2, R, s, prior)
    expected = (torch.einsum("bij,bnj->bni", R, prior * 0.1)).abs().sum(-1).mean()
    torch.testing.assert_close(got, expected)


def test_translation_and_size_terms_and_weights():
    R, t, s, prior = _batch(B=2)
    dt = torch.tensor([[0.01, -0.02, 0.03], [0.0, 0.0, -0.01]])
    terms = catre_losses(R, t + dt, s + 0.005, R, t, s, prior, torch.zeros(2, dtype=torch.bool))
    assert math.isclose(terms["loss_t_xy"].item(), dt[:, :2].abs().mean().item(), rel_tol=1e-5)
    assert math.isclose(terms["loss_t_z"].item(), dt[:, 2].abs().mean().item(), rel_tol=1e-5)
    assert math.isclose(terms["loss_s"].item(), 0.005, rel_tol=1e-4)
    off = catre_losses(
        R, t + dt, s, R, t, s, prior, torch.zeros(2, dtype=torch.bool), LossWeights(pm=0, rot=0)
    )
    assert set(off) == {"loss_t_xy", "loss_t_z", "loss_s"}
    torch.testing.assert_close(total_loss(off), sum(off.values()))


def test_gradients_flow_to_the_estimate_only():
    R, t, s, prior = _batch(B=3)
    d6 = torch.randn(3, 6, requires_grad=True)
    t_est = t.clone().requires_grad_(True)
    terms = catre_losses(
        rot6d_to_matrix(d6), t_est, s, R, t + 0.01, s, prior, torch.tensor([True, False, True])
    )
    total_loss(terms).backward()
    for g in (d6.grad, t_est.grad):
        assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0


def test_train_step_without_the_symmetric_loss_asks_for_the_rotation_about_the_axis():
    """optim.symmetric_loss=false: a symmetric object turned about its axis is scored as a plain
    one (category and instance level); with the default the turn costs nothing."""
    import numpy as np

    from _refine_helpers import identity_model
    from catre.geometry.symmetry import y_symmetry_rotations
    from catre.train.trainer import TrainStep

    R, t, s, _ = _batch(B=1)
    init = R @ _ry(math.radians(30))  # the identity network keeps the init, 30° about y off (a 5° step)
    for config in ("catre_256", "catre_instance_256"):
        net = identity_model(config)
        n = net.config.n_prior
        prior = (torch.rand(1, n, 3, generator=torch.Generator().manual_seed(1)) - 0.5) * (
            0.1 if net.config.instance else 1
        )
        batch = {
            "points": torch.randn(1, net.config.n_obs, 3) * 0.05 + t[:, None],
            "prior": prior, "R_init": init, "t_init": t, "size_init": s, "R": R, "t": t, "size": s,
            "symmetric": torch.tensor([True]), "model_points": prior,
            "sym_R": torch.from_numpy(y_symmetry_rotations(72)).float()[None], "sym_t": torch.zeros(1, 72, 3),
        }  # fmt: skip
        with torch.no_grad():
            _, sym = TrainStep(net, LossWeights())(batch, iters=1)
            _, plain = TrainStep(net, LossWeights(), symmetric_loss=False)(batch, iters=1)
        rot_sym = sum(float(v) for k, v in sym["terms"].items() if k.startswith(("loss_rot", "loss_pm")))
        rot_plain = sum(float(v) for k, v in plain["terms"].items() if k.startswith(("loss_rot", "loss_pm")))
        assert rot_sym < 1e-3, config
        assert rot_plain > 0.05, config
        assert np.isfinite(rot_plain)
