"""Exported single-iteration graphs give the eager network's outputs."""

from __future__ import annotations

import pytest
import torch

from catre.cli.main import main as cli_main
from catre.model import build_model, save_checkpoint
from catre.model.export import RefineStep, example_inputs, export_step, load_exported


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return build_model("catre", n_obs=64, n_prior=32).eval()


def test_pt2_export_matches_eager_for_other_batch_sizes(tmp_path, net):
    path = export_step(net, tmp_path / "step.pt2", batch=2)
    exported = load_exported(path)
    for B in (1, 5):
        x = example_inputs(net, B)
        with torch.no_grad():
            got, expected = exported(*x), RefineStep(net)(*x)
        for a, b in zip(got, expected, strict=True):
            torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)


def test_onnx_export_matches_eager(tmp_path, net):
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    path = export_step(net, tmp_path / "out" / "step.onnx", fmt="onnx")
    assert [p.name for p in path.parent.iterdir()] == ["step.onnx"]  # the weights inside, no sidecar
    moved = path.rename(tmp_path / "moved.onnx")  # a lone file keeps working
    sess = ort.InferenceSession(str(moved))
    x = example_inputs(net, 3)
    got = sess.run(None, {n: v.numpy() for n, v in zip(["obs", "prior", "R", "t", "s"], x, strict=True)})
    with torch.no_grad():
        expected = RefineStep(net)(*x)
    for a, b in zip(got, expected, strict=True):
        torch.testing.assert_close(torch.as_tensor(a), b, atol=1e-5, rtol=1e-5)


def test_export_cli(tmp_path, net, capsys):
    ck = save_checkpoint(tmp_path / "m.pt", net)
    out = tmp_path / "m.pt2"
    assert cli_main(["export", "--ckpt", str(ck), "--out", str(out)]) == 0
    assert out.is_file() and "inputs obs (B, 64, 3)" in capsys.readouterr().out


def test_load_missing_export(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing"):
        load_exported(tmp_path / "missing.pt2")
