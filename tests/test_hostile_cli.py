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


# ----------------------------------------------------------------------------- outputs over inputs (#29)
RANDOM = ["--random-weights", "--config", "catre_256"]


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): _digest(p) for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def nocs_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``root/data`` (one synthetic frame), ``root/inits`` (its perturbed inits)."""
    from catre.data.sim.synth import SynthConfig, generate_dataset

    root = tmp_path_factory.mktemp("nocs_set")
    cfg = SynthConfig(frames_per_scene=1, min_objects=2, max_objects=2)
    generate_dataset(root / "data", 1, seed=3, config=cfg, progress=False)
    assert (
        main(["perturb", "--data", str(root / "data"), "--profile", "spd", "--out", str(root / "inits")]) == 0
    )
    return root


@pytest.fixture
def nocs_copy(nocs_set: Path, tmp_path: Path) -> Path:
    import shutil

    shutil.copytree(nocs_set, tmp_path / "set")
    return tmp_path / "set"


_RESULTS = "inits/results_scene_1_0000.pkl"
OUT_OVER_INPUT = {
    "refine_out_is_init_dir": (
        ["refine", "--data", "{r}/data", "--init", "{r}/inits", "--out", "{r}/inits", "--method", "none",
         "--overwrite", "--no-progress"],
        "--out {r}/inits is the input --init {r}/inits",
    ),
    "refine_out_is_data_dir": (
        ["refine", "--data", "{r}/data", "--init", "{r}/inits", "--out", "{r}/data", "--method", "none"],
        "--out {r}/data is the input --data {r}/data",
    ),
    "refine_out_inside_data_dir": (
        ["refine", "--data", "{r}/data", "--init", "{r}/inits", "--out", "{r}/data/scene_1",
         "--method", "none"],
        "--out {r}/data/scene_1 lies inside the input --data {r}/data",
    ),
    "refine_out_contains_init_file": (
        ["refine", "--data", "{r}/data", "--init", "{r}/" + _RESULTS, "--out", "{r}/inits",
         "--method", "none", "--overwrite"],
        "--out {r}/inits contains the input --init {r}/" + _RESULTS,
    ),
    "perturb_out_is_data_dir": (
        ["perturb", "--data", "{r}/data", "--profile", "spd", "--out", "{r}/data", "--overwrite"],
        "--out {r}/data is the input --data {r}/data",
    ),
    "track_out_is_data_dir": (
        ["track", "--data", "{r}/data", "--out", "{r}/data", "--overwrite", "--no-progress", *RANDOM],
        "--out {r}/data is the input --data {r}/data",
    ),
    "eval_json_over_results": (
        ["eval", "nocs", "{r}/inits", "--json", "{r}/" + _RESULTS],
        "--json {r}/" + _RESULTS + " lies inside the input RESULTS {r}/inits",
    ),
    "eval_markdown_over_results": (
        ["eval", "nocs", "{r}/" + _RESULTS, "--markdown", "{r}/" + _RESULTS],
        "--markdown {r}/" + _RESULTS + " is the input RESULTS",
    ),
    "eval_tracking_json_over_results": (
        ["eval", "tracking", "{r}/inits", "--json", "{r}/" + _RESULTS],
        "--json {r}/" + _RESULTS + " lies inside the input RESULTS {r}/inits",
    ),
}  # fmt: skip


@pytest.mark.parametrize("name", sorted(OUT_OVER_INPUT))
def test_no_command_writes_into_or_over_its_inputs(name: str, nocs_copy: Path, capsys) -> None:
    argv, message = OUT_OVER_INPUT[name]
    r = str(nocs_copy)
    before = _tree_digest(nocs_copy)
    assert main([a.format(r=r) for a in argv]) == 1
    err = capsys.readouterr().err
    assert message.format(r=r) in err and "Traceback" not in err, err[-400:]
    assert _tree_digest(nocs_copy) == before


def test_bop_commands_never_write_over_their_csv(tmp_path: Path, capsys) -> None:
    from _bop_helpers import gt_estimates, make_bop_dataset
    from catre.data.formats.bop_results import write_bop_results

    split, models = make_bop_dataset(tmp_path / "bop")
    x = tmp_path / "x"
    csv = write_bop_results(x / "results.csv", gt_estimates())
    before = _digest(csv)
    bop = ["--data", str(split), "--models", str(models)]
    code = main(["refine", "--format", "bop", *bop, "--init", str(csv), "--out", str(x), "--method", "none",
                 "--overwrite", "--no-progress"])  # fmt: skip
    assert code == 1
    err = capsys.readouterr().err
    assert f"--out {x} contains the input --init {csv}" in err and "Traceback" not in err
    assert main(["eval", "bop", str(csv), *bop, "--json", str(csv), "--no-progress"]) == 1
    assert f"--json {csv} is the input RESULTS {csv}" in capsys.readouterr().err
    assert _digest(csv) == before and sorted(p.name for p in x.iterdir()) == ["results.csv"]


def test_check_output_path_refuses_is_inside_and_contains(tmp_path: Path) -> None:
    from catre.data.io import check_output_path

    d = tmp_path / "d"
    assert check_output_path(tmp_path / "other", {"--data": d, "--init": None}) == tmp_path / "other"
    for out, how in ((d, "is"), (d / "a" / "b", "lies inside"), (tmp_path, "contains")):
        with pytest.raises(ValueError, match=rf"^--out .* {how} the input --data "):
            check_output_path(out, {"--data": d})


# ----------------------------------------------------------------------------- BOP runs that fail


def test_a_bop_run_whose_every_image_fails_writes_no_results(tmp_path: Path, capsys) -> None:
    import json

    from _bop_helpers import gt_estimates, make_bop_dataset
    from catre.data.formats.bop_results import write_bop_results

    split, models = make_bop_dataset(tmp_path / "bop")
    gt_file = split / "000001" / "scene_gt.json"
    gt = json.loads(gt_file.read_text())
    for entries in gt.values():
        for e in entries:
            e["cam_R_m2c"] = e["cam_R_m2c"][:8]
    gt_file.write_text(json.dumps(gt))
    csv = write_bop_results(tmp_path / "init.csv", gt_estimates())
    out = tmp_path / "o"
    code = main(["refine", "--format", "bop", "--data", str(split), "--models", str(models),
                 "--init", str(csv), "--out", str(out), "--method", "none", "--no-progress"])  # fmt: skip
    assert code == 1
    text = capsys.readouterr().out
    assert "cam_R_m2c: expected 9 n" in text and "nothing was refined" in text
    assert not (out / "results.csv").exists() and not (out / "refine_info.json").exists()


def test_eval_bop_refuses_a_csv_in_metres_naming_it(tmp_path: Path, capsys) -> None:
    import dataclasses

    from _bop_helpers import gt_estimates, make_bop_dataset
    from catre.data.formats.bop_results import write_bop_results

    split, models = make_bop_dataset(tmp_path / "bop")
    metres = write_bop_results(
        tmp_path / "m.csv", [dataclasses.replace(e, t=e.t / 1000.0) for e in gt_estimates()]
    )
    for extra in ([], ["--add", "--no-ar"]):
        argv = ["eval", "bop", str(metres), "--data", str(split), "--models", str(models), "--no-progress"]
        assert main([*argv, *extra]) == 1
        err = capsys.readouterr().err
        assert (
            f"{metres}: the translations look like metres, not millimetres" in err and "Traceback" not in err
        )


# ----------------------------------------------------------------------------- images, seeds, reports


def _png_declaring(path: Path, width: int, height: int) -> Path:
    """A tiny PNG whose header declares ``width x height`` (a decompression bomb's header)."""
    import struct
    import zlib

    from PIL import Image

    Image.new("L", (1, 1)).save(path)
    data = bytearray(path.read_bytes())
    ihdr = bytes(data[12:16]) + struct.pack(">II", width, height) + bytes(data[24:29])
    data[16:24] = struct.pack(">II", width, height)
    data[29:33] = struct.pack(">I", zlib.crc32(ihdr) & 0xFFFFFFFF)
    path.write_bytes(bytes(data))
    return path


def test_a_png_bomb_is_refused_from_its_header_naming_the_file(tmp_path: Path) -> None:
    from catre.data.depth import MAX_IMAGE_PIXELS, load_depth, read_image

    bomb = _png_declaring(tmp_path / "bomb.png", 16000, 16000)  # beyond Pillow's own bound too
    big = _png_declaring(tmp_path / "big.png", 9000, 9000)  # within Pillow's, beyond catre's
    before = _digest(bomb), _digest(big)
    with pytest.raises(
        ValueError, match=rf"^depth image {bomb} declares more pixels than the {MAX_IMAGE_PIXELS}"
    ):
        load_depth(bomb)
    with pytest.raises(ValueError, match=rf"^mask image {big} declares 9000 x 9000 = 81000000 pixels, more"):
        read_image(big, "mask image")
    assert (_digest(bomb), _digest(big)) == before


def test_a_png_bomb_in_a_data_set_is_a_skipped_frame(nocs_copy: Path, capsys) -> None:
    depth = nocs_copy / "data" / "scene_1" / "0000_depth.png"
    _png_declaring(depth, 16000, 16000)
    before = _tree_digest(nocs_copy)
    out = nocs_copy.parent / "o"
    argv = ["refine", "--data", str(nocs_copy / "data"), "--init", str(nocs_copy / "inits"),
            "--out", str(out), "--no-progress", *RANDOM]  # fmt: skip
    assert main(argv) == 1
    text = capsys.readouterr().out
    assert f"depth image {depth} declares more pixels than" in text
    assert "nothing was refined" in text and "nan" not in text
    assert _tree_digest(nocs_copy) == before


def test_a_negative_synth_seed_writes_nothing(tmp_path: Path, capsys) -> None:
    out = tmp_path / "s"
    assert main(["synth", "--out", str(out), "--scenes", "1", "--seed", "-1", "--no-progress"]) == 1
    assert "seed must be a whole number >= 0, got -1" in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())


def test_the_speed_line_of_a_run_that_refined_nothing(capsys) -> None:
    from catre.cli.common import print_refine_report
    from catre.pipeline import RefineReport

    rep = RefineReport("catre", "frame", Path("o"), Path("d"), broken={"scene_1/0000": "bad label"})
    print_refine_report(rep)
    text = capsys.readouterr().out
    assert "speed: n/a (nothing was refined)" in text and "nan" not in text
    assert "nothing was refined: no frame could be used" in text


@pytest.mark.parametrize(
    ("argv", "words"), [(["eval"], "Evaluate predictions"), (["eval", "bop"], "BOP19 protocol on")]
)
def test_eval_commands_have_a_description(argv: list[str], words: str, capsys) -> None:
    with pytest.raises(SystemExit):
        main([*argv, "--help"])
    assert words in capsys.readouterr().out


# ----------------------------------------------------------------------------- catre bench


def test_bench_reports_a_bad_checkpoint_instead_of_timing_random_weights(tmp_path: Path, ckpt: Path, capsys):
    obj = torch.load(ckpt, weights_only=True)
    obj["config"]["n_obs"] = 10**12
    bad = tmp_path / "bad.pt"
    torch.save(obj, bad)
    before = _digest(bad)
    out = tmp_path / "bench.json"
    argv = ["bench", "--ckpt", str(bad), "--batches", "1", "--no-train", "--json", str(out)]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert f"{bad}: its config asks for n_obs" in err and "random weights" not in err
    assert _digest(bad) == before and not out.exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_bench_on_cuda_without_cuda_is_a_clear_error(tmp_path: Path, capsys) -> None:
    from catre.checks import check_device

    with pytest.raises(ValueError, match=r"^device='cuda' was requested but CUDA is not available"):
        check_device("cuda")
    out = tmp_path / "bench.json"
    assert main(["bench", "--device", "cuda", "--random-weights", "--no-train", "--json", str(out)]) == 1
    err = capsys.readouterr().err
    assert "--device='cuda' was requested but CUDA is not available" in err and "Traceback" not in err
    assert not out.exists()
