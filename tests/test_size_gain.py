"""The TS-Head's training-time size gain: same function, same state dict, larger size steps."""

import pytest
import torch

from catre.model import build_model


def _inputs(seed: int = 0, B: int = 3, n: int = 64):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(B, n, 3, generator=g) * 0.05
    prior = torch.rand(B, n, 3, generator=g) - 0.5
    s = 0.1 + 0.1 * torch.rand(B, 3, generator=g)
    return obs, prior, s


def test_gain_keeps_function_and_state_dict():
    net = build_model("catre", n_obs=64, n_prior=64).eval()
    ref_state = {k: v.clone() for k, v in net.state_dict().items()}
    obs, prior, s = _inputs()
    before = net(obs, prior, s)
    net.ts_head.set_size_gain(30.0)
    after = net(obs, prior, s)
    torch.testing.assert_close(after.t, before.t, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(after.s, before.s, rtol=1e-5, atol=1e-7)
    # the in-memory weights changed, the saved ones did not
    w = net.ts_head.linears[0].weight
    assert not torch.allclose(w[:, -3:], ref_state["ts_head.linears.0.weight"][:, -3:])
    state = net.state_dict()
    for k, v in ref_state.items():
        torch.testing.assert_close(state[k], v, rtol=1e-6, atol=0)
    assert state["ts_head.linears.0.weight"].data_ptr() != w.data_ptr()  # a copy, not a view


def test_gain_round_trips_through_load():
    src = build_model("catre", n_obs=64, n_prior=64).eval()
    dst = build_model("catre", n_obs=64, n_prior=64).eval()
    dst.ts_head.set_size_gain(30.0)
    dst.load_state_dict(src.state_dict())
    obs, prior, s = _inputs(1)
    torch.testing.assert_close(dst(obs, prior, s).s, src(obs, prior, s).s, rtol=1e-5, atol=1e-7)
    plain = build_model("catre", n_obs=64, n_prior=64).eval()
    plain.load_state_dict(dst.state_dict())
    torch.testing.assert_close(plain(obs, prior, s).s, src(obs, prior, s).s, rtol=1e-5, atol=1e-7)
    dst.ts_head.set_size_gain(1.0)  # back to the paper's parametrization in memory too
    torch.testing.assert_close(dst.ts_head.linears[0].weight, src.ts_head.linears[0].weight)


def test_gain_scales_the_size_gradient_step():
    # One SGD step moves the s_init columns' effective weights gain^2 more.
    torch.manual_seed(0)
    steps = {}
    for gain in (1.0, 10.0):
        net = build_model("catre", n_obs=64, n_prior=64)
        torch.manual_seed(1)
        net.load_state_dict(build_model("catre", n_obs=64, n_prior=64).state_dict())
        net.ts_head.set_size_gain(gain)
        obs, prior, s = _inputs(2)
        before = net.state_dict()["ts_head.linears.0.weight"][:, -3:].clone()
        net(obs, prior, s).s.sum().backward()
        with torch.no_grad():
            for p in net.parameters():
                if p.grad is not None:
                    p -= 1e-3 * p.grad
        steps[gain] = (net.state_dict()["ts_head.linears.0.weight"][:, -3:] - before).abs().sum()
    assert steps[10.0] / steps[1.0] == pytest.approx(100.0, rel=1e-3)


@pytest.mark.parametrize("gain", [0.0, -1.0, float("nan"), float("inf")])
def test_gain_must_be_positive(gain):
    net = build_model("catre", n_obs=64, n_prior=64)
    with pytest.raises(ValueError, match="size gain"):
        net.ts_head.set_size_gain(gain)


def test_gain_without_init_size_input():
    net = build_model("catre", n_obs=64, n_prior=64, ts_init_size=False).eval()
    obs, prior, s = _inputs(3)
    before = net(obs, prior, s).s
    net.ts_head.set_size_gain(30.0)
    torch.testing.assert_close(net(obs, prior, s).s, before)
