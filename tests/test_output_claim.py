"""Two runs into one output at the same time: the lock of :func:`catre.data.io.claim_output`, taken by
every command that writes a folder or a file (perturb, synth, refine, refine --format bop, track, train)."""

from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from catre.cli.main import main
from catre.data.formats import nocs
from catre.data.formats.bop_results import write_bop_results
from catre.data.inits.perturb import perturb_dataset
from catre.data.io import LOCK_NAME, claim_output
from catre.data.sim.synth import SynthConfig, generate_dataset


# ----------------------------------------------------------------------------- perturb: the lock
@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    generate_dataset(
        out, 1, seed=5, config=SynthConfig(min_objects=2, max_objects=2), workers=1, progress=False
    )
    return out


def _tree(root: Path) -> dict[Path, bytes]:
    return {p: p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _lock_of(pid: int) -> str:
    return json.dumps({"pid": pid, "host": socket.gethostname(), "token": "other"}) + "\n"


def _dead_pid() -> int:
    """The PID of a process that has exited (and been reaped)."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _perturb(data: Path, out: Path, *extra: str) -> list[str]:
    return ["perturb", "--data", str(data), "--profile", "spd", "--out", str(out), "--no-progress", *extra]


def test_a_held_lock_refuses_a_second_perturb_and_it_writes_nothing(
    data: Path, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "shared"
    out.mkdir()
    lock = out / LOCK_NAME
    lock.write_text(_lock_of(os.getpid()))  # a run that is alive (this process) holds the folder
    before = _tree(data)
    assert main(_perturb(data, out)) == 1
    err = capsys.readouterr().err
    assert f"--out {out} is in use by another catre run (PID {os.getpid()} on " in err
    assert f"lock file {lock} exists" in err and "Traceback" not in err
    assert sorted(out.iterdir()) == [lock] and lock.read_text() == _lock_of(os.getpid())  # theirs, kept
    assert _tree(data) == before
    # the JSON format holds the file's folder by a lock next to it
    js = tmp_path / "init.json"
    (tmp_path / ".init.json.catre.lock").write_text(_lock_of(os.getpid()))
    assert main(_perturb(data, js, "--format", "json")) == 1
    assert f"--out {js} is in use by another catre run" in capsys.readouterr().err
    assert not js.exists()


def test_claim_output_is_exclusive_and_a_refused_claim_creates_nothing(tmp_path: Path) -> None:
    out = tmp_path / "a" / "b"
    with claim_output(out) as got:
        assert got == out and (out / LOCK_NAME).is_file()
        with pytest.raises(
            ValueError, match=rf"^--out {out} is in use by another catre run \(PID {os.getpid()}"
        ):
            with claim_output(out):
                pass
        assert (out / LOCK_NAME).is_file()  # the refused claim left the holder's lock alone
        with pytest.raises(ValueError, match=rf"^--out {out} is in use"):
            perturb_dataset(tmp_path / "no_data", "spd", out, progress=False)
    assert not (tmp_path / "a").exists()  # made by the claim, left empty: removed
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(ValueError, match=rf"^--out {f} is a file; a directory is needed"):
        with claim_output(f):
            pass
    assert f.read_text() == "x"


def test_a_stale_lock_is_taken_over_with_a_note(data: Path, tmp_path: Path, caplog) -> None:
    out = tmp_path / "p"
    out.mkdir()
    pid = _dead_pid()
    (out / LOCK_NAME).write_text(_lock_of(pid))
    with caplog.at_level(logging.WARNING, logger="catre.data.io"):
        rep = perturb_dataset(data, "spd", out, progress=False)
    assert f"took over the lock {out / LOCK_NAME} of PID {pid}, which is no longer running" in caplog.text
    assert rep.files and sorted(p.name for p in out.iterdir()) == sorted(f.name for f in rep.files)
    # a lock of another machine: its PID says nothing here, so it is never taken over
    (out / LOCK_NAME).write_text(json.dumps({"pid": pid, "host": "elsewhere.invalid"}))
    with pytest.raises(
        ValueError, match=rf"PID {pid} on elsewhere.invalid\).*if no such run is still writing, delete"
    ):
        perturb_dataset(data, "spd", out, overwrite=True, progress=False)


def test_the_lock_is_removed_after_success_an_error_and_an_interrupt(
    data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "ok"
    assert main(_perturb(data, out)) == 0
    assert not (out / LOCK_NAME).exists() and list(out.glob("results_*.pkl"))
    assert main(_perturb(data, out)) == 1  # earlier files: refused as before, the lock released
    assert not (out / LOCK_NAME).exists()
    empty = tmp_path / "empty_data"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="no frames"):
        perturb_dataset(empty, "spd", tmp_path / "err", progress=False)
    assert not (tmp_path / "err").exists()  # made for the lock only, and left empty

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(nocs, "read_frame", interrupted)
    for out, fmt in ((tmp_path / "ki", "results"), (tmp_path / "ki.json", "json")):
        with pytest.raises(KeyboardInterrupt):
            perturb_dataset(data, "spd", out, fmt=fmt, progress=False)  # type: ignore[arg-type]
        assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty_data", "ok"]  # no lock left anywhere


# ----------------------------------------------------------------------------- every writer
def _writers(data: Path, init: Path, bop: tuple[Path, Path, Path], out: Path) -> dict[str, list[str]]:
    split, models, csv = bop
    return {
        "synth": ["synth", "--out", str(out), "--scenes", "1", "--no-progress"],
        "refine": ["refine", "--data", str(data), "--init", str(init), "--out", str(out), "--method", "none",
                   "--no-progress"],
        "refine --format bop": ["refine", "--format", "bop", "--data", str(split), "--models", str(models),
                                "--init", str(csv), "--out", str(out), "--method", "none", "--no-progress"],
        "track": ["track", "--data", str(data), "--out", str(out), "--no-progress"],
        "train": ["train", "synth_cpu", f"log.out_dir={out}", "optim.max_steps=1"],
    }  # fmt: skip


def test_every_writer_refuses_an_output_another_run_holds(data: Path, tmp_path: Path, capsys) -> None:
    from _bop_helpers import gt_estimates, make_bop_dataset

    init = tmp_path / "init"
    assert main(_perturb(data, init)) == 0
    split, models = make_bop_dataset(tmp_path / "bop")
    csv = write_bop_results(tmp_path / "bop" / "init.csv", gt_estimates())
    capsys.readouterr()
    inputs = {**_tree(data), **_tree(init), **_tree(tmp_path / "bop")}
    for name, argv in _writers(data, init, (split, models, csv), tmp_path / "out").items():
        out = tmp_path / "out"
        out.mkdir()
        (out / LOCK_NAME).write_text(_lock_of(os.getpid()))
        assert main(argv) == 1, name
        err = capsys.readouterr().err
        assert f"{out} is in use by another catre run (PID {os.getpid()} on " in err, (name, err)
        assert "Traceback" not in err, name
        assert sorted(out.iterdir()) == [out / LOCK_NAME], name  # nothing written, their lock kept
        (out / LOCK_NAME).unlink()
        out.rmdir()
    assert {**_tree(data), **_tree(init), **_tree(tmp_path / "bop")} == inputs
