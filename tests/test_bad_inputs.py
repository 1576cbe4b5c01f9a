"""Every bad input gets a clear error: the exact error class, and a message naming the argument
or the file. One table for the Python API, one for the command line.

The API cases run on a randomly initialised ``catre_256`` refiner (what is checked is the input
validation, not the network); the CLI cases run ``catre.cli.main.main`` in-process on a one-scene
synthetic set and check the exit code, the ``catre <command>: error:`` line and that no traceback
is printed.
"""

from __future__ import annotations

import os
import pickle
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pytest
import torch

from catre import Refiner, Tracker
from catre.checks import check_model_points
from catre.cli.main import main
from catre.data.camera import REAL275
from catre.data.depth import load_depth
from catre.data.formats.results import read_init_json
from catre.data.inits.sources import read_inits
from catre.data.priors import load_mean_shapes
from catre.data.sim.synth import SynthConfig, generate_dataset
from catre.geometry.symmetry import category_id
from catre.model.checkpoint import CheckpointError
from catre.refiner import get_options
from catre.train.config import apply_overrides

MARKER = "catre_bad_input_marker"


class _Payload:
    """A pickle that would create a marker file when unpickled."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self) -> tuple[Any, ...]:
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("bad_files")
    marker = d / MARKER
    out = {"dir": d, "marker": marker, "missing": d / "missing.pkl"}
    (d / "evil.pkl").write_bytes(pickle.dumps(_Payload(marker)))
    (d / "empty.pkl").write_bytes(b"")
    (d / "list.pkl").write_bytes(pickle.dumps([1, 2, 3]))
    (d / "bad.json").write_text("{not json")
    (d / "notimg.png").write_text("not an image")
    (d / "garbage.pt").write_bytes(b"\x00garbage" * 10)
    (d / "zero.pth").write_bytes(b"")
    torch.save({"model": _Payload(marker)}, d / "evil.pth")
    out.update(
        {
            k.split(".")[0] + "_" + k.split(".")[1]: d / k
            for k in (
                "evil.pkl",
                "empty.pkl",
                "list.pkl",
                "bad.json",
                "notimg.png",
                "garbage.pt",
                "zero.pth",
                "evil.pth",
            )
        }
    )
    return out


@pytest.fixture(scope="module")
def ref() -> Refiner:
    torch.manual_seed(0)
    return Refiner("catre_256")


# ----------------------------------------------------------------------------- inputs
RNG = np.random.default_rng(0)
P = RNG.normal(size=(300, 3)) * 0.04 + [0.0, 0.0, 0.6]
R0, T0, S0 = np.eye(3), np.array([0.0, 0.0, 0.6]), np.array([0.1, 0.1, 0.1])
H, W = 48, 64
K0 = np.array([[60.0, 0, 32], [0, 60, 24], [0, 0, 1]])
DEPTH = np.full((H, W), 600, np.uint16)
LABELS = np.zeros((H, W), np.int32)
LABELS[10:40, 10:50] = 1


def _with_bad(x: np.ndarray, value: float) -> np.ndarray:
    y = np.array(x, dtype=np.float64)
    y.flat[5] = value
    return y


def _refine(ref: Refiner, **kw: Any) -> Any:
    args: dict[str, Any] = dict(points=P, prior="mug", R=R0, t=T0, s=S0)
    args.update(kw)
    return ref.refine(**args)


def _frame(ref: Refiner, **kw: Any) -> Any:
    args: dict[str, Any] = dict(
        depth=DEPTH,
        K=K0,
        masks=LABELS,
        categories=["mug"],
        R=R0[None],
        t=T0[None],
        s=S0[None],
        instance_ids=[1],
    )
    args.update(kw)
    return ref.refine_frame(**args)


def _batch(n: int) -> dict[str, np.ndarray]:
    return dict(points=np.stack([P] * n), R=np.stack([R0] * n), t=np.stack([T0] * n), s=np.stack([S0] * n))


def _init_json(files: dict[str, Path], obj_id: str) -> Path:
    """An init JSON of one object whose ``obj_id`` is the JSON text ``obj_id``."""
    path = files["marker"].parent / f"init_{abs(hash(obj_id))}.json"
    pose = "[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.6]]"
    path.write_text(
        f'{{"scene_1/0000": [{{"obj_id": {obj_id}, "pose_est": {pose}, "scale_est": [0.1, 0.1, 0.1]}}]}}'
    )
    return path


class Case(NamedTuple):
    call: Callable[[Refiner, dict[str, Path]], Any]
    error: type[Exception]
    names: str  # a regex the message must match: the argument or the file


API_CASES: dict[str, Case] = {
    # Refiner.refine: observed points
    "points_nan": Case(lambda r, f: _refine(r, points=_with_bad(P, np.nan)), ValueError, r"^points"),
    "points_inf": Case(lambda r, f: _refine(r, points=_with_bad(P, np.inf)), ValueError, r"^points"),
    "points_wrong_shape": Case(lambda r, f: _refine(r, points=P[:, :2]), ValueError, r"^points.*\(N, 3\)"),
    "points_empty": Case(lambda r, f: _refine(r, points=np.zeros((0, 3))), ValueError, r"^points.*0 point"),
    "points_too_few": Case(lambda r, f: _refine(r, points=P[:2]), ValueError, r"^points.*2 point"),
    "points_kilometres_away": Case(lambda r, f: _refine(r, points=P + 1e6), ValueError, r"^points.*metres"),
    "points_all_identical": Case(
        lambda r, f: _refine(r, points=np.tile(T0, (300, 1))), ValueError, r"^points.*degenerate"
    ),
    "points_not_numeric": Case(lambda r, f: _refine(r, points="abc"), ValueError, r"^points"),
    # the initial pose
    "R_scaled": Case(lambda r, f: _refine(r, R=2 * R0), ValueError, r"^R is not a rotation"),
    "R_reflection": Case(
        lambda r, f: _refine(r, R=np.diag([1.0, 1, -1])), ValueError, r"^R is not a rotation"
    ),
    "R_wrong_shape": Case(lambda r, f: _refine(r, R=np.eye(3, 4)), ValueError, r"^R must have shape"),
    "R_nan": Case(lambda r, f: _refine(r, R=np.full((3, 3), np.nan)), ValueError, r"^R contains NaN"),
    "R_ragged": Case(lambda r, f: _refine(r, R=[[1, 0, 0], [0, 1], [0, 0, 1]]), ValueError, r"^R must be"),
    "t_nan": Case(lambda r, f: _refine(r, t=np.array([0, np.nan, 0.6])), ValueError, r"^t contains NaN"),
    "t_huge": Case(lambda r, f: _refine(r, t=np.array([0, 0, 1e39])), ValueError, r"^t must lie within 20 m"),
    "t_beyond_range": Case(
        lambda r, f: _refine(r, t=np.array([0, 0, 25.0]), points=P + np.array([0, 0, 24.4])),
        ValueError,
        r"^t must lie within 20 m",
    ),
    "t_wrong_shape": Case(lambda r, f: _refine(r, t=np.array([0, 0.6])), ValueError, r"^t must have shape"),
    "batch_mismatch": Case(
        lambda r, f: _refine(r, **{**_batch(2), "R": np.stack([R0] * 3)}),
        ValueError,
        r"^t must have shape \(B, 3\) = \(3, 3\)",
    ),
    "s_negative": Case(lambda r, f: _refine(r, s=-S0), ValueError, r"^s must be positive"),
    "s_zero": Case(lambda r, f: _refine(r, s=np.zeros(3)), ValueError, r"^s must be positive"),
    "s_nanometres": Case(lambda r, f: _refine(r, s=np.full(3, 1e-9)), ValueError, r"^s must be box sides"),
    "s_huge": Case(lambda r, f: _refine(r, s=np.full(3, 1e39)), ValueError, r"^s must be box sides"),
    "s_nan": Case(lambda r, f: _refine(r, s=np.array([0.1, np.nan, 0.1])), ValueError, r"^s contains NaN"),
    "s_wrong_shape": Case(lambda r, f: _refine(r, s=np.array([0.1, 0.1])), ValueError, r"^s must have shape"),
    "millimetres": Case(
        lambda r, f: _refine(r, points=P * 1000, t=T0 * 1000, s=S0 * 1000), ValueError, r"not millimetres"
    ),
    # the prior
    "prior_unknown_category": Case(lambda r, f: _refine(r, prior="chair"), ValueError, r"category 'chair'"),
    "prior_zero_extent": Case(
        lambda r, f: _refine(r, prior=np.zeros((256, 3))), ValueError, r"^prior is degenerate"
    ),
    "prior_nan": Case(
        lambda r, f: _refine(r, prior=np.full((256, 3), np.nan)), ValueError, r"^prior contains"
    ),
    "prior_wrong_shape": Case(
        lambda r, f: _refine(r, prior=np.zeros((256, 4))), ValueError, r"^prior must have shape"
    ),
    "prior_list_length": Case(
        lambda r, f: _refine(r, **_batch(2), prior=["mug"]),
        ValueError,
        r"^prior lists 1 categories but there are 2",
    ),
    # iterations
    "iters_zero": Case(lambda r, f: _refine(r, iters=0), ValueError, r"^iters must be >= 1"),
    "iters_fraction": Case(lambda r, f: _refine(r, iters=2.7), ValueError, r"^iters must be a whole number"),
    "iters_string": Case(lambda r, f: _refine(r, iters="4"), ValueError, r"^iters must be a whole number"),
    # building a refiner
    "precision_unknown": Case(lambda r, f: Refiner("catre_256", precision="fp16"), ValueError, r"^precision"),
    "chunk_size_zero": Case(lambda r, f: Refiner("catre_256", chunk_size=0), ValueError, r"^chunk_size"),
    "device_unknown": Case(lambda r, f: Refiner("catre_256", device="tpu9"), ValueError, r"^device .*'tpu9'"),
    "config_unknown": Case(lambda r, f: Refiner("catre_9000"), ValueError, r"model config 'catre_9000'"),
    "pretrained_unknown": Case(
        lambda r, f: Refiner.from_pretrained("catre_nope"), ValueError, r"pretrained model 'catre_nope'"
    ),
    "checkpoint_missing": Case(
        lambda r, f: Refiner.from_checkpoint(f["missing"]), FileNotFoundError, r"missing\.pkl"
    ),
    "checkpoint_garbage": Case(
        lambda r, f: Refiner.from_checkpoint(f["garbage_pt"]), CheckpointError, r"garbage\.pt"
    ),
    "checkpoint_empty": Case(
        lambda r, f: Refiner.from_official(f["zero_pth"]), CheckpointError, r"zero\.pth: the file is empty"
    ),
    "official_with_code": Case(
        lambda r, f: Refiner.from_official(f["evil_pth"]), CheckpointError, r"evil\.pth"
    ),
    # Refiner.refine_frame: frame-level problems
    "K_scaled_last_row": Case(
        lambda r, f: _frame(r, K=K0 * np.array([[1, 1, 1], [1, 1, 1], [1, 1, 2]])),
        ValueError,
        r"^K must have the last row \(0, 0, 1\)",
    ),
    "K_skew_row": Case(
        lambda r, f: _frame(r, K=K0 + np.array([[0, 0, 0], [0, 0, 0], [0.5, 0, 0]])),
        ValueError,
        r"^K must have the last row",
    ),
    "K_wrong_shape": Case(lambda r, f: _frame(r, K=K0[:2]), ValueError, r"^K must have shape"),
    "K_nan": Case(lambda r, f: _frame(r, K=K0 * np.nan), ValueError, r"^K contains NaN"),
    "depth_rgb": Case(
        lambda r, f: _frame(r, depth=np.stack([DEPTH] * 3, -1)),
        ValueError,
        r"^depth must have shape \(H, W\)",
    ),
    "depth_nan": Case(
        lambda r, f: _frame(r, depth=np.full((H, W), np.nan, np.float32), depth_scale=1.0),
        ValueError,
        r"^depth contains NaN",
    ),
    "depth_scale_zero": Case(lambda r, f: _frame(r, depth_scale=0.0), ValueError, r"^depth_scale"),
    "masks_wrong_shape": Case(lambda r, f: _frame(r, masks=LABELS[:20]), ValueError, r"^masks must have"),
    "masks_count": Case(
        lambda r, f: _frame(r, masks=np.stack([LABELS > 0] * 2), instance_ids=None),
        ValueError,
        r"^masks holds 2 masks for 1 objects",
    ),
    "instance_ids_count": Case(lambda r, f: _frame(r, instance_ids=[1, 2]), ValueError, r"^instance_ids"),
    "label_image_without_ids": Case(lambda r, f: _frame(r, instance_ids=None), ValueError, r"instance_ids"),
    "categories_count": Case(
        lambda r, f: _frame(r, categories=["mug", "can"]), ValueError, r"one pose per category \(2\)"
    ),
    "category_unknown": Case(lambda r, f: _frame(r, categories=["chair"]), ValueError, r"'chair'"),
    "min_points_zero": Case(lambda r, f: _frame(r, min_points=0), ValueError, r"^min_points"),
    "object_seeds_count": Case(lambda r, f: _frame(r, object_seeds=[1, 2]), ValueError, r"^object_seeds"),
    # data files
    "mean_shapes_missing": Case(
        lambda r, f: load_mean_shapes(f["missing"]), FileNotFoundError, r"missing\.pkl"
    ),
    "mean_shapes_with_code": Case(
        lambda r, f: load_mean_shapes(f["evil_pkl"]), ValueError, r"evil\.pkl.*forbidden global"
    ),
    "mean_shapes_not_a_dict": Case(lambda r, f: load_mean_shapes(f["list_pkl"]), ValueError, r"list\.pkl"),
    "mean_shapes_empty_file": Case(lambda r, f: load_mean_shapes(f["empty_pkl"]), ValueError, r"empty\.pkl"),
    "inits_bad_json": Case(
        lambda r, f: read_inits(f["bad_json"]), ValueError, r"bad\.json is not valid JSON"
    ),
    "inits_with_code": Case(
        lambda r, f: read_inits(f["evil_pkl"]), ValueError, r"evil\.pkl.*forbidden global"
    ),
    "inits_missing": Case(lambda r, f: read_inits(f["missing"]), FileNotFoundError, r"missing\.pkl"),
    "depth_file_missing": Case(lambda r, f: load_depth(f["missing"]), FileNotFoundError, r"missing\.pkl"),
    "depth_file_not_an_image": Case(lambda r, f: load_depth(f["notimg_png"]), ValueError, r"notimg\.png"),
    # categories and the tracker
    "category_id_unknown": Case(lambda r, f: category_id("chair"), ValueError, r"'chair'"),
    "tracker_max_step": Case(lambda r, f: Tracker(r, max_step=-1.0), ValueError, r"^max_step"),
    # round two: real numbers only (no silent cast of complex, bool, object or string arrays)
    "points_complex": Case(lambda r, f: _refine(r, points=P.astype(complex)), ValueError, r"^points.*real"),
    "points_bool": Case(lambda r, f: _refine(r, points=P > 0), ValueError, r"^points.*real"),
    "points_object_dtype": Case(
        lambda r, f: _refine(r, points=P.astype(object)), ValueError, r"^points.*object"
    ),
    "points_strings": Case(lambda r, f: _refine(r, points=P.astype(str)), ValueError, r"^points.*real"),
    "points_ragged_rows": Case(
        lambda r, f: _refine(r, points=[[0.0, 0.0, 0.6], [1.0, 2.0]]), ValueError, r"^points"
    ),
    "points_complex_tensor": Case(
        lambda r, f: _refine(r, points=torch.tensor(P).to(torch.complex64)), ValueError, r"^points.*real"
    ),
    "R_bool": Case(lambda r, f: _refine(r, R=np.eye(3, dtype=bool)), ValueError, r"^R.*real"),
    "t_complex": Case(lambda r, f: _refine(r, t=T0.astype(complex)), ValueError, r"^t.*real"),
    "s_bool_tensor": Case(
        lambda r, f: _refine(r, s=torch.ones(3, dtype=torch.bool)), ValueError, r"^s.*real"
    ),
    "prior_complex": Case(
        lambda r, f: _refine(r, prior=np.zeros((64, 3), complex)), ValueError, r"^prior.*real"
    ),
    "iters_nan": Case(lambda r, f: _refine(r, iters=float("nan")), ValueError, r"^iters"),
    "iters_inf": Case(lambda r, f: _refine(r, iters=float("inf")), ValueError, r"^iters"),
    "iters_list": Case(lambda r, f: _refine(r, iters=[4]), ValueError, r"^iters"),
    "tracker_frame_fraction": Case(
        lambda r, f: Tracker(r).step(1.7, DEPTH, K0, {1: LABELS == 1}, {1: "mug"}), ValueError, r"^frame"
    ),
    "tracker_frame_string": Case(
        lambda r, f: Tracker(r).step("3", DEPTH, K0, {1: LABELS == 1}, {1: "mug"}), ValueError, r"^frame"
    ),
    "frame_depth_uint8": Case(
        lambda r, f: _frame(r, depth=np.full((H, W), 200, np.uint8)), ValueError, r"^depth is uint8"
    ),
    "frame_depth_int8": Case(
        lambda r, f: _frame(r, depth=np.full((H, W), 60, np.int8)), ValueError, r"^depth"
    ),
    "frame_instance_ids_strings": Case(
        lambda r, f: _frame(r, instance_ids=["1"]), ValueError, r"^instance_ids"
    ),
    "frame_instance_ids_fraction": Case(
        lambda r, f: _frame(r, instance_ids=[1.5]), ValueError, r"^instance_ids"
    ),
    "frame_categories_a_string": Case(lambda r, f: _frame(r, categories="mug"), ValueError, r"^categories"),
    "init_json_obj_id_overflow": Case(
        lambda r, f: read_init_json(_init_json(f, "1e400")), ValueError, r"obj_id"
    ),
    "init_json_obj_id_fraction": Case(
        lambda r, f: read_init_json(_init_json(f, "1.5")), ValueError, r"obj_id"
    ),
    "init_json_obj_id_bool": Case(
        lambda r, f: read_init_json(_init_json(f, "true")), ValueError, r"obj_id must be a whole number"
    ),
    "tracker_min_points": Case(lambda r, f: Tracker(r, min_points=0), ValueError, r"^min_points"),
    # upper bounds, refused before anything is allocated (issue #29)
    "options_draws_too_many": Case(
        lambda r, f: get_options("paper", draws=10**9),
        ValueError,
        r"^draws must be at most 64, got 1000000000",
    ),
    "options_iters_too_many": Case(
        lambda r, f: get_options("paper", iters=101), ValueError, r"^iters must be at most 100, got 101"
    ),
    "refine_iters_too_many": Case(
        lambda r, f: _refine(r, iters=10**9), ValueError, r"^iters must be at most 100"
    ),
    # object_seeds: seed entropies, never None (fresh OS entropy) or a fraction
    "frame_object_seeds_negative": Case(
        lambda r, f: _frame(r, object_seeds=[-1]),
        ValueError,
        r"^object_seeds\[0\] must be a whole number >= 0",
    ),
    "frame_object_seeds_fraction": Case(
        lambda r, f: _frame(r, object_seeds=[2.5]), ValueError, r"^object_seeds\[0\] .*got 2\.5"
    ),
    "frame_object_seeds_none": Case(
        lambda r, f: _frame(r, object_seeds=[None]), ValueError, r"^object_seeds\[0\] .*got None"
    ),
    "frame_object_seeds_ragged": Case(
        lambda r, f: _frame(r, object_seeds=[[1, [2]]]), ValueError, r"^object_seeds\[0\]"
    ),
    "model_points_3_distinct": Case(
        lambda r, f: check_model_points(np.repeat(np.eye(3) * 0.05, 10, axis=0), 1),
        ValueError,
        r"^prior: model 0 has 3 distinct point\(s\) \(of 30\)",
    ),
    "frame_K_of_another_image": Case(
        lambda r, f: _frame(r, K=REAL275),
        ValueError,
        r"^K is the camera of a 640 x 480 image, the depth .* 64 x 48",
    ),
    "train_override_empty_key": Case(
        lambda r, f: apply_overrides({}, ["=3"]), ValueError, r"^override '=3': empty key"
    ),
    "train_override_empty_part": Case(
        lambda r, f: apply_overrides({}, ["optim..lr=3"]), ValueError, r"^override 'optim\.\.lr=3': empty key"
    ),
    "tracker_max_size_change": Case(
        lambda r, f: Tracker(r, max_size_change=0.5), ValueError, r"^max_size_change"
    ),
}


def test_the_api_table_is_large_enough():
    assert len(API_CASES) >= 40


@pytest.mark.parametrize("name", sorted(API_CASES))
def test_api_bad_input(name: str, ref: Refiner, files: dict[str, Path]) -> None:
    case = API_CASES[name]
    with pytest.raises(Exception) as info:
        case.call(ref, files)
    assert type(info.value) is case.error, f"{name}: {type(info.value).__name__}: {info.value}"
    assert re.search(case.names, str(info.value)), f"{name}: {info.value}"
    assert not files["marker"].exists(), "a data file ran code"


# ----------------------------------------------------------------------------- the command line
@pytest.fixture(scope="module")
def cli_files(tmp_path_factory: pytest.TempPathFactory, files: dict[str, Path]) -> dict[str, str]:
    root = tmp_path_factory.mktemp("bad_cli")
    data = root / "data"
    generate_dataset(
        data, 1, seed=5, config=SynthConfig(frames_per_scene=1, min_objects=2, max_objects=2), progress=False
    )
    inits = root / "inits"
    assert main(["perturb", "--data", str(data), "--profile", "spd", "--out", str(inits)]) == 0
    evil_dir = root / "evil"
    evil_dir.mkdir()
    (evil_dir / "results_scene_1_0000.pkl").write_bytes(pickle.dumps(_Payload(files["marker"])))
    truncated = root / "truncated"
    truncated.mkdir()
    (truncated / "results_scene_1_0000.pkl").write_bytes(b"")
    (root / "a_file").write_text("x")
    (root / "empty").mkdir()
    (root / "bad.yaml").write_text("model:\n  nmae: catre\n")
    out = {k: str(v) for k, v in files.items()}
    out.update(
        root=str(root),
        data=str(data),
        inits=str(inits),
        evil_dir=str(evil_dir),
        evil_results=str(evil_dir / "results_scene_1_0000.pkl"),
        truncated=str(truncated),
        a_file=str(root / "a_file"),
        empty=str(root / "empty"),
        bad_yaml=str(root / "bad.yaml"),
    )
    return out


SMALL = ["--random-weights", "--config", "catre_256"]


def _refine_cli(f: dict[str, str], out: str, *extra: str) -> list[str]:
    return ["refine", "--data", f["data"], "--init", f["inits"], "--out", out, *extra]


# (argv builder, exit code, regex that the error line must match)
CLI_CASES: dict[str, tuple[Callable[[dict[str, str]], list[str]], int, str]] = {
    "refine_data_missing": (
        lambda f: [
            "refine",
            "--data",
            f["root"] + "/nope",
            "--init",
            f["inits"],
            "--out",
            f["root"] + "/o1",
            *SMALL,
        ],
        1,
        r"data directory not found: .*nope",
    ),
    "refine_init_missing": (
        lambda f: [
            "refine",
            "--data",
            f["data"],
            "--init",
            f["root"] + "/nope.json",
            "--out",
            f["root"] + "/o2",
            *SMALL,
        ],
        1,
        r"init file not found: .*nope\.json",
    ),
    "refine_out_is_a_file": (lambda f: _refine_cli(f, f["a_file"], *SMALL), 1, r"--out .*a_file is a file"),
    "refine_iters_zero": (lambda f: _refine_cli(f, f["root"] + "/o3", "--iters", "0", *SMALL), 1, r"--iters"),
    "refine_method_unknown": (
        lambda f: _refine_cli(f, f["root"] + "/o4", "--method", "magic"),
        2,
        r"argument --method: invalid choice: 'magic'",
    ),
    "refine_init_with_code": (
        lambda f: [
            "refine",
            "--data",
            f["data"],
            "--init",
            f["evil_dir"],
            "--out",
            f["root"] + "/o5",
            *SMALL,
        ],
        1,
        r"results_scene_1_0000\.pkl.*forbidden",
    ),
    "refine_init_truncated": (
        lambda f: [
            "refine",
            "--data",
            f["data"],
            "--init",
            f["truncated"],
            "--out",
            f["root"] + "/o6",
            *SMALL,
        ],
        1,
        r"truncated/results_scene_1_0000\.pkl",
    ),
    "refine_checkpoint_missing": (
        lambda f: _refine_cli(f, f["root"] + "/o7", "--ckpt", f["root"] + "/no.pt"),
        1,
        r"checkpoint not found: .*no\.pt",
    ),
    "refine_device_unknown": (
        lambda f: _refine_cli(f, f["root"] + "/o8", "--device", "tpu9", *SMALL),
        1,
        r"device .*'tpu9'",
    ),
    "eval_missing": (lambda f: ["eval", "nocs", f["root"] + "/nope"], 1, r"results path not found: .*nope"),
    "eval_empty_dir": (lambda f: ["eval", "nocs", f["empty"]], 1, r"no results_\*\.pkl files in .*empty"),
    "eval_results_with_code": (
        lambda f: ["eval", "nocs", f["evil_dir"]],
        1,
        r"results_scene_1_0000\.pkl.*forbidden",
    ),
    "eval_json_is_a_dir": (
        lambda f: ["eval", "nocs", f["inits"], "--json", f["empty"]],
        1,
        r"empty is a directory",
    ),
    "eval_tracking_missing": (
        lambda f: ["eval", "tracking", f["root"] + "/nope"],
        1,
        r"results path not found",
    ),
    "synth_seed_negative": (
        lambda f: ["synth", "--out", f["root"] + "/s_neg", "--scenes", "1", "--seed", "-1"],
        1,
        r"seed must be a whole number >= 0, got -1",
    ),
    "synth_model_category_without_models": (
        lambda f: ["synth", "--out", f["root"] + "/s_mc", "--scenes", "1", "--model-category", "mug"],
        1,
        r"--model-category: .*no mesh was given with --models",
    ),
    "perturb_seed_negative": (
        lambda f: [
            "perturb",
            "--data",
            f["data"],
            "--profile",
            "spd",
            "--out",
            f["root"] + "/p_neg",
            "--seed",
            "-1",
        ],
        1,
        r"seed must be a whole number >= 0, got -1",
    ),
    "synth_scenes_zero": (lambda f: ["synth", "--out", f["root"] + "/s1", "--scenes", "0"], 1, r"--scenes"),
    "synth_out_is_a_file": (
        lambda f: ["synth", "--out", f["a_file"], "--scenes", "1"],
        1,
        r"a_file is a file",
    ),
    "synth_models_with_code": (
        lambda f: ["synth", "--out", f["root"] + "/s2", "--scenes", "1", "--models", f["evil_results"]],
        1,
        r"results_scene_1_0000\.pkl.*forbidden",
    ),
    "synth_objects_order": (
        lambda f: [
            "synth",
            "--out",
            f["root"] + "/s3",
            "--scenes",
            "1",
            "--min-objects",
            "5",
            "--max-objects",
            "2",
        ],
        1,
        r"min_objects <= max_objects, got 5, 2",
    ),
    "perturb_data_missing": (
        lambda f: ["perturb", "--data", f["root"] + "/nope", "--profile", "spd", "--out", f["root"] + "/p1"],
        1,
        r"dataset root not found: .*nope",
    ),
    "perturb_leak_out_of_range": (
        lambda f: [
            "perturb",
            "--data",
            f["data"],
            "--profile",
            "spd",
            "--out",
            f["root"] + "/p2",
            "--masks",
            "clean",
            "--leak",
            "2",
        ],
        1,
        r"--leak must be in \[0, 1\], got 2",
    ),
    "perturb_leak_without_masks": (
        lambda f: [
            "perturb",
            "--data",
            f["data"],
            "--profile",
            "spd",
            "--out",
            f["root"] + "/p3",
            "--leak",
            "0.1",
        ],
        1,
        r"--leak needs --masks",
    ),
    "perturb_multiplier_negative": (
        lambda f: [
            "perturb",
            "--data",
            f["data"],
            "--profile",
            "spd",
            "--out",
            f["root"] + "/p4",
            "--multiplier",
            "-1",
        ],
        1,
        r"multiplier",
    ),
    "perturb_profile_unknown": (
        lambda f: ["perturb", "--data", f["data"], "--profile", "posenet9", "--out", f["root"] + "/p5"],
        2,
        r"argument --profile: invalid choice",
    ),
    "perturb_bop_profile_on_nocs": (
        lambda f: ["perturb", "--data", f["data"], "--profile", "posecnn", "--out", f["root"] + "/p5b"],
        1,
        r"--profile posecnn needs --format bop",
    ),
    "track_init_missing": (
        lambda f: [
            "track",
            "--data",
            f["data"],
            "--out",
            f["root"] + "/t1",
            "--init",
            f["root"] + "/nope.json",
            *SMALL,
        ],
        1,
        r"init file not found: .*nope\.json",
    ),
    "track_max_step_negative": (
        lambda f: ["track", "--data", f["data"], "--out", f["root"] + "/t2", "--max-step", "-1", *SMALL],
        1,
        r"max_step must be positive",
    ),
    "convert_official_empty_file": (
        lambda f: ["convert-official", f["zero_pth"], f["root"] + "/c.pt"],
        1,
        r"zero\.pth: the file is empty",
    ),
    "convert_official_with_code": (
        lambda f: ["convert-official", f["evil_pth"], f["root"] + "/c.pt"],
        1,
        r"evil\.pth",
    ),
    "convert_official_missing": (
        lambda f: ["convert-official", f["root"] + "/nope.pth", f["root"] + "/c.pt"],
        1,
        r"checkpoint not found: .*nope\.pth",
    ),
    "export_checkpoint_missing": (
        lambda f: ["export", "--out", f["root"] + "/e.pt2", "--ckpt", f["root"] + "/nope.pt"],
        1,
        r"checkpoint not found: .*nope\.pt",
    ),
    "bench_batch_zero": (
        lambda f: ["bench", *SMALL, "--batches", "0"],
        1,
        r"batches must be a whole number >= 1",
    ),
    "bench_config_unknown": (
        lambda f: ["bench", "--random-weights", "--config", "catre_9000"],
        1,
        r"model config 'catre_9000'",
    ),
    "train_config_unknown": (
        lambda f: ["train", "no_such_config", "--out", f["root"] + "/tr1"],
        1,
        r"config not found: no_such_config",
    ),
    "train_config_key_unknown": (
        lambda f: ["train", f["bad_yaml"], "--out", f["root"] + "/tr2"],
        1,
        r"unknown config key\(s\) in 'model': nmae",
    ),
    "train_override_not_a_number": (
        lambda f: ["train", "synth_cpu", "optim.lr=abc", "--out", f["root"] + "/tr3"],
        1,
        r"'optim.lr' must be a number, got 'abc'",
    ),
    "train_override_bad_yaml": (
        lambda f: ["train", "synth_cpu", "optim.lr=[1, 2", "--out", f["root"] + "/tr4"],
        1,
        r"override 'optim.lr=\[1, 2': the value is not valid YAML",
    ),
    "train_override_yaml_tag": (
        lambda f: ["train", "synth_cpu", "optim.lr=!!python/object:os.system x", "--out", f["root"] + "/tr5"],
        1,
        r"override 'optim.lr=.*not valid YAML",
    ),
    "demo_category_unknown": (lambda f: ["demo", "--category", "chair", *SMALL], 1, r"'chair'"),
    "demo_iters_zero": (lambda f: ["demo", "--iters", "0", *SMALL], 1, r"iters must be >= 1"),
    "method_none_init_missing": (
        lambda f: [
            "refine",
            "--method",
            "none",
            "--init",
            f["root"] + "/nope.json",
            "--out",
            f["root"] + "/b1",
        ],
        1,
        r"init file not found: .*nope\.json",
    ),
}


def test_the_cli_table_is_large_enough():
    assert len(CLI_CASES) >= 20


@pytest.mark.parametrize("name", sorted(CLI_CASES))
def test_cli_bad_input(name: str, cli_files: dict[str, str], capsys: pytest.CaptureFixture[str]) -> None:
    build, code, pattern = CLI_CASES[name]
    argv = build(cli_files)
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse refuses unknown choices with exit 2
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == code, f"{name}: exit {rc}, stderr: {err[-500:]}"
    command = argv[0]
    lines = [ln for ln in err.splitlines() if f"catre {command}: error:" in ln]
    assert lines, f"{name}: no 'catre {command}: error:' line in {err[-500:]!r}"
    assert re.search(pattern, lines[-1]), f"{name}: {lines[-1]}"
    assert "Traceback" not in err
    assert not Path(cli_files["marker"]).exists(), "a data file ran code"


def test_cli_pretrained_name_unknown(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--pretrained", "catre_nope"]) == 1
    assert "unknown pretrained model 'catre_nope'" in capsys.readouterr().err
