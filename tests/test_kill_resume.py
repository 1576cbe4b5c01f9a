"""``kill -9`` in the middle of ``catre refine``, then ``--resume``: the same files as one run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from catre.data.perturb import perturb_dataset
from catre.data.synth import SynthConfig, generate_dataset


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("kill")
    cfg = SynthConfig(frames_per_scene=2, min_objects=2, max_objects=3)
    generate_dataset(root / "data", 12, seed=21, config=cfg, workers=2, progress=False)
    perturb_dataset(root / "data", "spd", root / "init", seed=0, progress=False)
    return root / "data", root / "init"


def _refine(data: Path, init: Path, out: Path, *extra: str) -> list[str]:
    args = ["refine", "--data", str(data), "--init", str(init), "--out", str(out), "--no-progress"]
    return [sys.executable, "-m", "catre", *args, *extra]


@pytest.mark.slow
def test_killed_refine_resumes_to_identical_results(data: tuple[Path, Path], tmp_path: Path) -> None:
    d, init = data
    full, killed = tmp_path / "full", tmp_path / "killed"
    subprocess.run(_refine(d, init, full), check=True, capture_output=True)
    n = len(list(full.glob("results_*.pkl")))
    assert n == 24
    proc = subprocess.Popen(_refine(d, init, killed), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while len(list(killed.glob("results_*.pkl"))) < 3 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    written = sorted(killed.glob("results_*.pkl"))
    assert 3 <= len(written) < n, "the run was not interrupted mid-way"
    for f in written:  # atomic writes: every file there is complete
        assert f.read_bytes() == (full / f.name).read_bytes()
    # a plain rerun refuses to mix; --resume completes it
    again = subprocess.run(_refine(d, init, killed), capture_output=True, text=True)
    assert again.returncode == 1 and "--resume" in again.stderr
    out = subprocess.run(_refine(d, init, killed, "--resume"), capture_output=True, text=True, check=True)
    assert f"kept the results of {len(written)} frame(s)" in out.stdout
    assert sorted(p.name for p in killed.glob("results_*.pkl")) == sorted(
        p.name for p in full.glob("results_*.pkl")
    )
    for f in full.glob("results_*.pkl"):
        assert (killed / f.name).read_bytes() == f.read_bytes(), f.name
