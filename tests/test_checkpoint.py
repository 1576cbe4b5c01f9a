"""Importing the public CATRE checkpoint layout and catre's own checkpoints."""

from __future__ import annotations

import collections

import numpy as np
import pytest
import torch

import catre
from catre.cli.main import main as cli_main
from catre.model import CheckpointError, ReferenceCATRE, load_checkpoint, save_checkpoint
from catre.model.checkpoint import load_official
from catre.model.reference import UNUSED_REFERENCE_PREFIXES


@pytest.fixture(scope="module")
def reference() -> ReferenceCATRE:
    """A reference-layout network with random (non-trivial) weights, as a stand-in release."""
    ref = ReferenceCATRE().eval()
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for p in ref.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.03)
    return ref


def _official_file(tmp_path, ref, wrap="model", prefix=""):
    state = {prefix + k: v for k, v in ref.state_dict().items()}
    obj = {wrap: state, "iteration": 123} if wrap else state
    path = tmp_path / "model_final_wo_optim.pth"
    torch.save(obj, path)
    return path


def _scene(B=2, seed=0):
    rng = np.random.default_rng(seed)
    t = np.array([[0.05, -0.02, 0.8]] * B) + rng.normal(0, 0.01, (B, 3))
    pts = rng.normal(0, 0.04, (B, 1024, 3)) + t[:, None]
    prior = rng.random((B, 1024, 3)) - 0.5
    R = np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(B)])
    R *= np.sign(np.linalg.det(R))[:, None, None]
    s = rng.uniform(0.05, 0.2, (B, 3))
    return pts, prior, R, t, s


@pytest.mark.parametrize("wrap,prefix", [("model", ""), (None, ""), ("state_dict", "module.")])
def test_official_checkpoint_reproduces_reference_outputs(tmp_path, reference, wrap, prefix):
    path = _official_file(tmp_path, reference, wrap, prefix)
    ref = catre.Refiner.from_official(path)
    pts, prior, R, t, s = _scene()
    out = ref.refine(pts, prior, R, t, s, iters=4)
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    expected = reference.refine(f(pts), f(prior), f(R), f(t), f(s), iters=4)
    assert len(out.history) == 4
    for (Rh, th, sh), (Re, te, se) in zip(out.history, expected, strict=True):
        np.testing.assert_allclose(Rh, Re.numpy(), atol=2e-5)
        np.testing.assert_allclose(th, te.numpy(), atol=2e-6)
        np.testing.assert_allclose(sh, se.numpy(), atol=2e-6)


def test_missing_and_unexpected_keys_are_named(tmp_path, reference):
    state = dict(reference.state_dict())
    del state["rot_head.rot_head_x.conv_p.weight"]
    state["ts_head.extra.weight"] = torch.zeros(3)
    path = tmp_path / "bad.pth"
    torch.save({"model": state}, path)
    with pytest.raises(CheckpointError) as err:
        load_official(path)
    assert "rot_head.rot_head_x.conv_p.weight" in str(err.value)
    assert "ts_head.extra.weight" in str(err.value)


def test_shape_mismatch_is_named(tmp_path, reference):
    state = dict(reference.state_dict())
    state["ts_head.fc_t.weight"] = torch.zeros(3, 128)
    path = tmp_path / "bad.pth"
    torch.save(state, path)
    with pytest.raises(CheckpointError, match=r"ts_head\.fc_t\.weight"):
        load_official(path)


def test_unused_norms_are_ignored_but_nothing_else(tmp_path, reference):
    state = {k: v for k, v in reference.state_dict().items() if not k.startswith(UNUSED_REFERENCE_PREFIXES)}
    path = tmp_path / "no_norms.pth"
    torch.save({"model": state}, path)
    assert load_official(path).num_parameters() == 4_297_175


class _Payload:  # a class a malicious checkpoint could smuggle in
    def __reduce__(self):
        return (print, ("pickled code ran",))


def test_pickled_code_is_refused(tmp_path, capsys):
    path = tmp_path / "evil.pth"
    torch.save({"model": collections.OrderedDict(), "evil": _Payload()}, path)
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        load_official(path)
    assert "pickled code ran" not in capsys.readouterr().out


def test_missing_and_corrupt_files(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nope\.pth"):
        load_official(tmp_path / "nope.pth")
    bad = tmp_path / "corrupt.pth"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=r"corrupt\.pth"):
        load_official(bad)


def test_catre_checkpoint_round_trip_is_atomic(tmp_path):
    model = catre.build_model("catre", n_obs=64, n_prior=32)
    path = save_checkpoint(tmp_path / "ck" / "model.pt", model, extra={"step": 5})
    assert [p.name for p in path.parent.iterdir()] == ["model.pt"]  # no temporary left behind
    loaded, payload = load_checkpoint(path)
    assert payload["step"] == 5 and loaded.config == model.config
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert torch.equal(a, b), k


def test_training_state_loads_as_a_model(tmp_path):
    """``--ckpt RUN/last.pt`` works: a training state (optimizer and all) gives its model."""
    from catre.train.config import TrainConfig
    from catre.train.trainer import Trainer

    cfg = TrainConfig()
    model = catre.build_model("catre", n_obs=32, n_prior=32)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda _: 1.0)
    trainer = Trainer.__new__(Trainer)  # only _save is exercised: no data set needed
    trainer.cfg, trainer.out = cfg, tmp_path / "run"
    trainer.out.mkdir()
    trainer.dist = type("D", (), {"main": True})()
    trainer._save(model, opt, sched, 7, 10, model.config)
    loaded, payload = load_checkpoint(trainer.out / "last.pt")
    assert payload["step"] == 7 and loaded.config == model.config
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert torch.equal(a, b), k


def test_half_precision_storage_loads_as_fp32(tmp_path):
    model = catre.build_model("catre", n_obs=32, n_prior=32)
    path = save_checkpoint(tmp_path / "m16.pt", model, half=True)
    loaded, _ = load_checkpoint(path)
    w = loaded.ts_head.fc_t.weight
    assert w.dtype == torch.float32
    torch.testing.assert_close(w, model.ts_head.fc_t.weight.half().float())


def test_official_file_is_not_a_catre_checkpoint(tmp_path, reference):
    path = _official_file(tmp_path, reference)
    with pytest.raises(CheckpointError, match="from_official"):
        load_checkpoint(path)


def test_convert_official_cli(tmp_path, reference, capsys):
    src = _official_file(tmp_path, reference)
    dst = tmp_path / "converted.pt"
    assert cli_main(["convert-official", str(src), str(dst)]) == 0
    assert "4,297,175 parameters" in capsys.readouterr().out
    pts, prior, R, t, s = _scene(B=1)
    a = catre.Refiner.from_official(src).refine(pts, prior, R, t, s)  # as the reference: no gate
    b = catre.Refiner.from_checkpoint(dst, fit_gate=False).refine(pts, prior, R, t, s)
    np.testing.assert_array_equal(a.R, b.R)
    np.testing.assert_array_equal(a.t, b.t)


def test_convert_official_cli_reports_bad_file(tmp_path, capsys):
    bad = tmp_path / "bad.pth"
    torch.save({"model": {"foo": torch.zeros(1)}}, bad)
    assert cli_main(["convert-official", str(bad), str(tmp_path / "out.pt")]) == 1
    assert "missing keys" in capsys.readouterr().err


def test_shipped_weights_load_and_are_checksum_verified(monkeypatch):
    from dataclasses import replace

    from catre.model import pretrained

    ref = catre.Refiner.from_pretrained(options="fast", precision="bf16")
    assert ref.config.n_obs == 256 and ref.model.ts_head.fc_t.weight.dtype == torch.float32
    name = pretrained.DEFAULT
    bad = replace(pretrained.REGISTRY[name], sha256="0" * 64)
    monkeypatch.setitem(pretrained.REGISTRY, name, bad)
    with pytest.raises(CheckpointError, match="does not match the registry"):
        catre.Refiner.from_pretrained()
    with pytest.raises(ValueError, match="unknown pretrained model"):
        catre.Refiner.from_pretrained("nope")


def test_every_registry_entry_loads_with_its_checksum():
    from catre.model import pretrained

    digests = set()
    for name in pretrained.list_pretrained():
        entry = pretrained.REGISTRY[name]
        net = pretrained.load_pretrained(name)  # verifies the SHA-256
        assert net.config.n_obs == 256, name
        digests.add(entry.sha256)
    assert len(digests) == len(pretrained.list_pretrained())  # no two names for one file
