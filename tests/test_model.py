"""The CATRE network: layout, parameter count, equivalence with the reference layout, invariances."""

from __future__ import annotations

import pytest
import torch

from catre.geometry.rotations import rot6d_to_matrix
from catre.model import CATRE, MODEL_CONFIGS, Pose, ReferenceCATRE, build_model, focalize, get_config
from catre.model.reference import UNUSED_REFERENCE_PREFIXES


def _reference_keys() -> dict[str, tuple[int, ...]]:
    """The reference checkpoint's keys and shapes, written out from DESIGN.md §3."""
    keys: dict[str, tuple[int, ...]] = {}

    def conv(name: str, cin: int, cout: int) -> None:
        keys[f"{name}.weight"], keys[f"{name}.bias"] = (cout, cin, 1), (cout,)

    def lin(name: str, cin: int, cout: int) -> None:
        keys[f"{name}.weight"], keys[f"{name}.bias"] = (cout, cin), (cout,)

    def norm(name: str, c: int = 256) -> None:
        keys[f"{name}.weight"], keys[f"{name}.bias"] = (c,), (c,)

    for tnet, k in (("stn", 3), ("fstn", 64)):
        conv(f"pcl_net.{tnet}.conv1", k, 64)
        conv(f"pcl_net.{tnet}.conv2", 64, 128)
        conv(f"pcl_net.{tnet}.conv3", 128, 1024)
        lin(f"pcl_net.{tnet}.fc1", 1024, 512)
        lin(f"pcl_net.{tnet}.fc2", 512, 256)
        lin(f"pcl_net.{tnet}.fc3", 256, k * k)
    for i, (cin, cout) in enumerate([(3, 64), (64, 128), (128, 512), (512, 1024)], start=1):
        conv(f"pcl_net.conv{i}", cin, cout)
    for b in ("x", "y"):
        p = f"rot_head.rot_head_{b}"
        conv(f"{p}.layers.0", 1088, 256)
        norm(f"{p}.layers.1")
        conv(f"{p}.layers.3", 256, 256)
        norm(f"{p}.layers.4")
        conv(f"{p}.neck.0", 256, 3)
        conv(f"{p}.conv_p", 2048, 1)
    lin("ts_head.linears.0", 1091, 256)
    norm("ts_head.linears.1")
    lin("ts_head.linears.3", 256, 256)
    norm("ts_head.linears.4")
    lin("ts_head.fc_t", 256, 3)
    lin("ts_head.fc_s", 256, 3)
    return keys


def _randomize(model: torch.nn.Module, seed: int = 0, std: float = 0.05) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * std)


def _inputs(B: int, n_obs: int, n_prior: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    t = torch.tensor([0.02, -0.03, 0.7]).repeat(B, 1)
    obs = torch.randn(B, n_obs, 3, generator=g) * 0.05 + t[:, None]
    prior = torch.rand(B, n_prior, 3, generator=g) - 0.5
    R = rot6d_to_matrix(torch.randn(B, 6, generator=g))
    s = torch.rand(B, 3, generator=g) * 0.1 + 0.05
    return obs, prior, Pose(R, t, s)


def test_parameter_count_is_the_papers():
    assert build_model("catre").num_parameters() == 4_297_175


def test_state_dict_maps_one_to_one_onto_reference_names():
    got = {k: tuple(v.shape) for k, v in CATRE().state_dict().items()}
    assert got == _reference_keys()


def test_reference_layout_holds_the_three_unused_norms():
    ref_keys = set(ReferenceCATRE().state_dict())
    unused = {k for k in ref_keys if k.startswith(UNUSED_REFERENCE_PREFIXES)}
    assert len(unused) == 6
    assert ref_keys - unused == set(_reference_keys())
    assert sum(v.numel() for k, v in ReferenceCATRE().state_dict().items() if k in unused) == 1536


@pytest.mark.parametrize("B", [1, 3])
def test_fast_path_equals_reference_over_four_iterations(B):
    ref = ReferenceCATRE(n_obs=128, n_prior=96).eval()
    _randomize(ref)
    model = CATRE(get_config("catre", n_obs=128, n_prior=96)).eval()
    model.load_state_dict(
        {k: v for k, v in ref.state_dict().items() if not k.startswith(UNUSED_REFERENCE_PREFIXES)}
    )
    obs, prior, pose = _inputs(B, 128, 96)
    with torch.no_grad():
        expected = ref.refine(obs, prior, *pose, iters=4)
        got = model.iterate(obs, prior, pose, iters=4)
    assert len(got) == 4
    for (R, t, s), p in zip(expected, got, strict=True):
        assert p.R.shape == (B, 3, 3) and p.t.shape == (B, 3) and p.s.shape == (B, 3)
        torch.testing.assert_close(p.R, R, atol=2e-5, rtol=0)
        torch.testing.assert_close(p.t, t, atol=2e-6, rtol=0)
        torch.testing.assert_close(p.s, s, atol=2e-6, rtol=0)


def test_focalization_invariance():
    """Shifting the observed cloud and t_init by the same vector changes no delta."""
    model = CATRE(get_config("catre", n_obs=64, n_prior=64)).eval()
    _randomize(model, seed=1)
    obs, prior, pose = _inputs(2, 64, 64, seed=1)
    shift = torch.tensor([0.3, -0.2, 0.5])
    with torch.no_grad():
        _, d1 = model.step(obs, prior, pose)
        _, d2 = model.step(obs + shift, prior, Pose(pose.R, pose.t + shift, pose.s))
    for a, b in zip(d1, d2, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_pose_update_rule():
    """R_est = R_delta @ R_init, t_est = t_init + t_delta, s_est = s_init + s_delta."""
    model = CATRE(get_config("catre", n_obs=64, n_prior=64)).eval()
    _randomize(model, seed=2)
    obs, prior, pose = _inputs(2, 64, 64, seed=2)
    with torch.no_grad():
        new, d = model.step(obs, prior, pose)
    torch.testing.assert_close(new.R, d.R @ pose.R)
    torch.testing.assert_close(new.t, pose.t + d.t)
    torch.testing.assert_close(new.s, pose.s + d.s)
    eye = torch.eye(3).expand(2, 3, 3)
    torch.testing.assert_close(d.R @ d.R.transpose(1, 2), eye, atol=1e-5, rtol=0)


def test_focalize_matches_spec():
    obs, prior, pose = _inputs(2, 16, 8)
    o_hat, p_hat = focalize(obs, prior, pose)
    torch.testing.assert_close(o_hat, obs - pose.t[:, None])
    expected = torch.einsum("bij,bnj->bni", pose.R, prior * pose.s[:, None])
    torch.testing.assert_close(p_hat, expected)


def test_iterations_chain_and_detach():
    model = CATRE(get_config("catre", n_obs=32, n_prior=32))
    obs, prior, pose = _inputs(2, 32, 32)
    poses = model.iterate(obs, prior, pose, iters=3)
    # iteration k+1 starts from iteration k's prediction, detached: no gradient flows back into it
    (g,) = torch.autograd.grad(poses[2].t.sum(), poses[1].t, allow_unused=True, retain_graph=True)
    assert g is None
    sum(p.t.sum() + p.s.sum() + p.R.sum() for p in poses).backward()
    assert all(p.grad is not None for p in model.parameters())
    with torch.no_grad():
        again, _ = model.step(obs, prior, Pose(*(x.detach() for x in poses[1])))
    torch.testing.assert_close(again.t, poses[2].t.detach())
    # without detaching, gradients do flow through the chain
    chained = model.iterate(obs, prior, pose, iters=2, detach=False)
    (g,) = torch.autograd.grad(chained[1].t.sum(), chained[0].t)
    assert torch.isfinite(g).all() and g.abs().sum() > 0  # (autograd.grad raises if unconnected)


@pytest.mark.parametrize("name", sorted(MODEL_CONFIGS))
def test_every_named_variant_builds_runs_and_trains(name):
    cfg = get_config(name)
    small = {"n_obs": min(cfg.n_obs, 48), "n_prior": min(cfg.n_prior, 48)}
    model = CATRE(cfg.replace(**small))
    obs, prior, pose = _inputs(2, small["n_obs"], small["n_prior"])
    new, deltas = model.step(obs, prior, pose)
    assert new.R.shape == (2, 3, 3) and deltas.rot6d.shape == (2, 6)
    assert torch.isfinite(new.t).all()
    (new.t.sum() + new.s.sum() + deltas.rot6d.sum()).backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None for g in grads), f"{name}: parameters without gradient"


def test_variants_change_the_network():
    base = set(CATRE(get_config("catre", n_obs=32, n_prior=32)).state_dict())
    no_f = set(CATRE(get_config("catre_no_feature_tnet", n_obs=32, n_prior=32)).state_dict())
    assert not any(k.startswith("pcl_net.fstn.") for k in no_f) and any(
        k.startswith("pcl_net.fstn.") for k in base
    )
    unshared = set(CATRE(get_config("catre_no_weight_sharing", n_obs=32, n_prior=32)).state_dict())
    assert any(k.startswith("prior_net.") for k in unshared)
    pooled = set(CATRE(get_config("catre_rot_max_pool", n_obs=32, n_prior=32)).state_dict())
    assert not any("conv_p" in k for k in pooled)
    ts = CATRE(get_config("catre_ts_prior_feature", n_obs=32, n_prior=32)).ts_head.linears[0]
    assert ts.in_features == 1088 * 2 + 3


def test_wrong_point_count_is_rejected():
    model = CATRE(get_config("catre", n_obs=32, n_prior=32))
    obs, prior, pose = _inputs(1, 16, 32)
    with pytest.raises(ValueError, match="expects 32 observed"):
        model.step(obs, prior, pose)


def test_bad_config_values():
    with pytest.raises(ValueError, match="rot_pool"):
        get_config("catre", rot_pool="median")
    with pytest.raises(ValueError, match="unknown model config"):
        get_config("catre_xl")
    with pytest.raises(ValueError, match="n_obs"):
        get_config("catre", n_obs=0)


def test_chunked_iterations_equal_whole_batch():
    model = CATRE(get_config("catre", n_obs=32, n_prior=32)).eval()
    _randomize(model, seed=3)
    obs, prior, pose = _inputs(5, 32, 32, seed=3)
    with torch.no_grad():
        whole = model.iterate(obs, prior, pose)
        chunked = model.iterate(obs, prior, pose, chunk=2)
    for a, b in zip(whole, chunked, strict=True):
        for x, y in zip(a, b, strict=True):
            torch.testing.assert_close(x, y, atol=1e-5, rtol=1e-5)  # GEMM blocking differs


def test_bf16_copy_keeps_fp32_weights_unrounded() -> None:
    """Kept layers hold the original fp32 weights bit for bit, not bf16-rounded copies."""
    from catre.model.catre import bf16_copy

    torch.manual_seed(0)
    net = build_model("catre", n_obs=64, n_prior=64).eval()
    fast = bf16_copy(net, keep_fp32=("pcl_net.conv2",))
    ref = dict(net.named_parameters())
    kept = ("ts_head.", "pcl_net.conv1.", "pcl_net.conv2.", "pcl_net.stn.conv1.",
            "pcl_net.stn.fc3.", "pcl_net.fstn.fc3.")  # fmt: skip
    n_kept = 0
    for name, p in fast.named_parameters():
        if name.startswith(kept):
            n_kept += 1
            assert p.dtype == torch.float32, name
            assert torch.equal(p, ref[name]), name  # would fail for a bf16 round trip
        else:
            assert p.dtype == torch.bfloat16, name
    assert n_kept == 22  # 20 kept by default + conv2
    assert net.ts_head.fc_t.weight.dtype == torch.float32  # the source is untouched
    with pytest.raises(ValueError, match=r"no submodule named 'pcl_net\.conv9'"):
        bf16_copy(net, keep_fp32=("pcl_net.conv9",))


def test_bf16_copy_keeps_transforms_in_fp32() -> None:
    """The T-Nets return I + fc3(g): in bf16 that sum is rounded to steps of 2^-8 near 1."""
    from catre.model.catre import bf16_copy

    torch.manual_seed(0)
    net = build_model("catre", n_obs=64, n_prior=64).eval()
    fast = bf16_copy(net)
    x = torch.randn(2, 64, 3) * 0.05
    for name in ("stn", "fstn"):
        assert getattr(fast.pcl_net, name).fc3.weight.dtype == torch.float32
    with torch.no_grad():
        T = fast.pcl_net.stn(x)
        T_ref = net.pcl_net.stn(x)
    assert T.dtype == torch.float32
    off = (T - torch.eye(3)).abs()
    steps = off[off > 0] / 2**-8  # bf16 near 1 can only represent whole steps of 2^-8
    assert not torch.allclose(steps, steps.round())
    torch.testing.assert_close(T, T_ref, atol=5e-3, rtol=0)
