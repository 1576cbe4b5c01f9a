"""Data pickles from other people's archives never run code: every reader refuses a payload."""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import pytest

from catre.cli.main import main
from catre.data.inits.perturb import perturb_dataset
from catre.data.pickles import load_pickle
from catre.data.priors import load_mean_shapes
from catre.data.sim.synth import SynthConfig, generate_dataset


class _Payload:
    """Unpickling this calls ``open(marker, "w")``: the marker file appears if the code runs."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def _write_payload(path: Path, marker: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps({"gt_class_ids": _Payload(marker)}))
    return path


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("untrusted")
    generate_dataset(
        root / "data", 1, seed=2, config=SynthConfig(min_objects=2, max_objects=2), progress=False
    )
    perturb_dataset(root / "data", "gt-noise", root / "init", seed=0, progress=False)
    return root


def test_load_pickle_refuses_and_names_the_global(tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    bad = _write_payload(tmp_path / "results_x.pkl", marker)
    with pytest.raises(ValueError, match=r"results_x\.pkl.*forbidden global io\.open"):
        load_pickle(bad)
    assert not marker.exists()
    with pytest.raises(ValueError, match="forbidden global"):
        load_mean_shapes(bad)
    assert not marker.exists()


def _case(tree: Path, tmp: Path, name: str) -> tuple[list[str], Path]:
    """The command of one entry point, with its input pickle replaced by a payload."""
    marker = tmp / "ran"
    data, init = tmp / "data", tmp / "init"
    shutil.copytree(tree / "data", data)
    shutil.copytree(tree / "init", init)
    first = sorted(init.glob("results_*.pkl"))[0]
    if name in ("refine --data", "perturb --data"):
        _write_payload(sorted(data.glob("scene_1/*_label.pkl"))[0], marker)
    elif name == "synth --models":
        _write_payload(tmp / "models.pkl", marker)
    else:
        _write_payload(first, marker)
    out = str(tmp / "out")
    cmds = {
        "eval nocs": ["eval", "nocs", str(init)],
        "eval nocs --compare": ["eval", "nocs", str(tree / "init"), "--compare", str(init)],
        "eval tracking": ["eval", "tracking", str(init)],
        "refine --init": ["refine", "--data", str(data), "--init", str(init), "--out", out,
                          "--random-weights"],
        "refine --data": ["refine", "--data", str(data), "--init", str(tree / "init"), "--out", out,
                          "--random-weights"],
        "track --init": ["track", "--data", str(data), "--init", str(init), "--out", out, "--random-weights"],
        "refine --method none": ["refine", "--method", "none", "--init", str(init), "--out", out],
        "perturb --data": ["perturb", "--data", str(data), "--profile", "spd", "--out", out],
        "synth --models": ["synth", "--out", out, "--scenes", "1", "--models", str(tmp / "models.pkl")],
    }  # fmt: skip
    return [*cmds[name], "--no-progress"] if name.split()[0] not in ("eval",) else cmds[name], marker


@pytest.mark.parametrize(
    "name",
    ["eval nocs", "eval nocs --compare", "eval tracking", "refine --init", "refine --data", "track --init",
     "refine --method none", "perturb --data", "synth --models"],
)  # fmt: skip
def test_every_entry_point_refuses_a_payload(tree: Path, tmp_path: Path, name: str, capsys) -> None:
    args, marker = _case(tree, tmp_path, name)
    rc = main(args)
    text = capsys.readouterr()
    assert not marker.exists(), f"{name}: the payload ran"
    assert "forbidden global io.open" in text.err + text.out
    # a refused frame is reported, never silently used: the run fails or names the file
    assert rc != 0 or ".pkl" in text.out
