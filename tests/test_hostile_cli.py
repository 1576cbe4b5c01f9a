"""Hostile and careless use of the command line, round two: exports that would overwrite or lose
files, an interrupted run, a checkpoint whose config the weights cannot back."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
import torch

from catre import build_model
from catre.cli.main import main
from catre.model.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from catre.model.export import export_step


def _digest(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "net.pt"
    save_checkpoint(path, build_model("catre_256"))
    return path


# ----------------------------------------------------------------------------- catre export


def test_export_refuses_an_existing_file_without_overwrite(tmp_path: Path, ckpt: Path, capsys) -> None:
    out = tmp_path / "step.pt2"
    out.write_bytes(b"keep me")
    assert main(["export", "--ckpt", str(ckpt), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"out {out} already exists" in err and "--overwrite" in err and "Traceback" not in err
    assert out.read_bytes() == b"keep me"
    assert main(["export", "--ckpt", str(ckpt), "--out", str(out), "--overwrite"]) == 0
    assert out.stat().st_size > 1000
    assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]


def test_export_never_writes_over_its_own_checkpoint(tmp_path: Path, ckpt: Path, capsys) -> None:
    before = _digest(ckpt)
    assert main(["export", "--ckpt", str(ckpt), "--out", str(ckpt), "--overwrite"]) == 1
    assert "is the --ckpt input" in capsys.readouterr().err
    assert _digest(ckpt) == before


def test_export_onto_a_directory_is_refused(tmp_path: Path, ckpt: Path, capsys) -> None:
    assert main(["export", "--ckpt", str(ckpt), "--out", str(tmp_path), "--overwrite"]) == 1
    err = capsys.readouterr().err
    assert f"out {tmp_path} is a directory" in err and "Traceback" not in err


def test_export_under_a_file_is_refused_naming_it(tmp_path: Path, ckpt: Path, capsys) -> None:
    """A parent that is a file (or a folder that cannot be written) is named, not a traceback."""
    blocker = tmp_path / "afile"
    blocker.write_bytes(b"x")
    assert main(["export", "--ckpt", str(ckpt), "--out", str(blocker / "s.pt2")]) == 1
    err = capsys.readouterr().err
    assert f"cannot write out {blocker / 's.pt2'}" in err and "Traceback" not in err
    assert blocker.read_bytes() == b"x"


def test_a_failed_export_leaves_no_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The export is written under a temporary name: a failure mid-write leaves neither a partial
    target nor the temporary file, and an existing target untouched."""
    out = tmp_path / "step.pt2"
    out.write_bytes(b"old")

    def failing_save(program, f) -> None:
        Path(f).write_bytes(b"partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch.export, "save", failing_save)
    with pytest.raises(ValueError, match=r"cannot write out .*step\.pt2: No space left on device"):
        export_step(build_model("catre_256"), out, overwrite=True)
    assert out.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["step.pt2"]


def test_export_rejects_an_unknown_format_before_writing(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="fmt must be"):
        export_step(build_model("catre_256"), tmp_path / "x.bin", fmt="tflite")  # type: ignore[arg-type]
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- Ctrl-C


@pytest.mark.parametrize(
    ("argv", "hint"),
    [
        (["refine", "--data", "D", "--init", "I", "--out", "O"], "rerun with --resume"),
        (["refine", "--format", "bop", "--data", "D", "--init", "I", "--out", "O", "--models", "M"], None),
    ],
)
def test_ctrl_c_is_a_message_not_a_traceback(
    argv: list[str], hint: str | None, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    import catre.cli.refine as refine_cli

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(refine_cli, "load_model", interrupted)  # the run's first heavy step
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert err.startswith("catre refine: interrupted") and "Traceback" not in err
    assert (hint in err) if hint else ("--resume" not in err)


# ----------------------------------------------------------------------------- --ckpt config


@pytest.mark.parametrize(("field", "value"), [("n_obs", 10**12), ("feat_dim", 2**40), ("global_dim", 10**9)])
def test_a_config_larger_than_its_weights_is_refused_before_building(
    tmp_path: Path, ckpt: Path, field: str, value: int, capsys
) -> None:
    obj = torch.load(ckpt, weights_only=True)
    obj["config"][field] = value
    bad = tmp_path / "bad.pt"
    torch.save(obj, bad)
    before = _digest(bad)
    with pytest.raises(CheckpointError, match=rf"{bad}: its config asks for {field}"):
        load_checkpoint(bad)
    out = tmp_path / "o"
    assert main(["export", "--ckpt", str(bad), "--out", str(out / "s.pt2")]) == 1
    assert "config does not describe these weights" in capsys.readouterr().err
    assert _digest(bad) == before and not out.exists()


# ----------------------------------------------------------------------------- BOP CSV units


def test_a_bop_csv_in_metres_is_refused_naming_it(tmp_path: Path, capsys) -> None:
    import dataclasses

    from _bop_helpers import gt_estimates, make_bop_dataset
    from catre.data.formats.bop_results import write_bop_results

    split, models = make_bop_dataset(tmp_path / "bop")
    metres = tmp_path / "init_m.csv"
    write_bop_results(metres, [dataclasses.replace(e, t=e.t / 1000.0) for e in gt_estimates()])
    before = _digest(metres)
    out = tmp_path / "out"
    code = main(["refine", "--format", "bop", "--data", str(split), "--models", str(models), "--init",
                 str(metres), "--out", str(out), "--method", "none", "--no-progress"])  # fmt: skip
    assert code == 1
    err = capsys.readouterr().err
    assert f"{metres}: the translations look like metres, not millimetres" in err and "Traceback" not in err
    assert _digest(metres) == before and not (out / "results.csv").exists()
