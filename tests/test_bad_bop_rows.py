"""One BOP19 CSV row that is no pose (a NaN, a reflection, not orthonormal): kept as given, reported
with its file and line, the other rows refined exactly as without it; strict reads still refuse."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from _bop_helpers import SCENE_ID, make_bop_dataset, perturbed_estimates
from catre.cli.main import main
from catre.data.formats.bop import load_models_info
from catre.data.formats.bop_results import check_millimetres, read_bop_results, write_bop_results
from catre.data.inits.sources import read_bop_inits
from catre.pipeline import evaluate_bop


# ----------------------------------------------------------------------------- BOP: one row no pose
@pytest.fixture(scope="module")
def bop(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path, Path]:
    """(split, models, init CSV, the same CSV plus a last row whose R is a reflection)."""
    root = tmp_path_factory.mktemp("bop")
    split, models = make_bop_dataset(root)
    ests = perturbed_estimates()
    good = write_bop_results(root / "init.csv", ests)
    lines = good.read_text().splitlines()
    f = lines[1].split(",")  # image 0's first row, mirrored: the same image, the file's last row
    R = np.array([float(v) for v in f[4].split()]).reshape(3, 3)
    R[:, 0] *= -1
    f[4] = " ".join(repr(float(v)) for v in R.ravel())
    bad = root / "reflect.csv"
    bad.write_text("\n".join([*lines, ",".join(f)]) + "\n")
    return split, models, good, bad


def _refine(bop: tuple[Path, Path, Path, Path], init: Path, out: Path) -> list[str]:
    return ["refine", "--format", "bop", "--data", str(bop[0]), "--models", str(bop[1]), "--init", str(init),
            "--out", str(out), "--method", "icp", "--no-progress"]  # fmt: skip


def test_one_reflection_row_is_reported_and_the_others_refined_as_without_it(
    bop: tuple[Path, Path, Path, Path], tmp_path: Path, capsys
) -> None:
    _, _, good, bad = bop
    n = len(read_bop_results(good))
    before = bad.read_bytes()
    assert main(_refine(bop, good, tmp_path / "good")) == 0
    capsys.readouterr()
    assert main(_refine(bop, bad, tmp_path / "bad")) == 0
    text = capsys.readouterr().out
    where = f"{bad} line {n + 2}: R is a reflection (det -1), not a rotation matrix"
    assert f"000001/000000, obj_id 1 (init row {n}): unusable init: {where}" in text
    assert bad.read_bytes() == before
    a, b = (
        read_bop_results(tmp_path / "good" / "results.csv"),
        read_bop_results(tmp_path / "bad" / "results.csv"),
    )
    assert len(a) == len(b) == n  # the bad row has no BOP19 form: left out (a miss to BOP19)
    for x, y in zip(a, b, strict=True):  # every other row refined exactly as without it
        assert (x.scene_id, x.im_id, x.obj_id, x.score) == (y.scene_id, y.im_id, y.obj_id, y.score)
        np.testing.assert_array_equal(x.R, y.R)
        np.testing.assert_array_equal(x.t, y.t)
    info = json.loads((tmp_path / "bad" / "refine_info.json").read_text())
    entry = info["objects"][n]
    assert entry["init_row"] == n and not entry["ok"] and entry["reason"] == "bad_init"
    assert entry["error"] == f"unusable init: {where}" and entry["refined_size_m"] is None
    assert info["counts"]["init_rows"] == n + 1 and info["counts"]["rows_written"] == n
    assert (
        info["counts"]["not_refined_reasons"] == {"bad_init": 1} and "a BOP19 CSV cannot hold" in info["note"]
    )
    good_info = json.loads((tmp_path / "good" / "refine_info.json").read_text())
    assert [o["ok"] for o in good_info["objects"]] == [o["ok"] for o in info["objects"][:n]]


def test_keep_mode_keeps_each_bad_pose_as_given_and_the_strict_read_still_refuses(
    bop: tuple[Path, Path, Path, Path], tmp_path: Path
) -> None:
    split, models, good, bad = bop
    n = len(read_bop_results(good))
    with pytest.raises(ValueError, match=rf"^{bad} line {n + 2}: R is not a rotation matrix"):
        read_bop_results(bad)  # the default: catre eval bop and every other reader
    with pytest.raises(ValueError, match=rf"{bad} line {n + 2}: R is not a rotation matrix"):
        evaluate_bop(bad, split, models, errors=("mssd",), progress=False)
    kept = read_bop_results(bad, bad_poses="keep")
    assert [e.error for e in kept[:n]] == [""] * n and "reflection" in kept[n].error
    raw = bad.read_text().splitlines()[-1].split(",")[4].split()
    np.testing.assert_array_equal(kept[n].R.ravel(), [float(v) for v in raw])  # as given
    frames, rows = read_bop_inits(bad, load_models_info(models / "models_info.json"), bad_poses="keep")
    objs = [o for f in frames for o in f.objects]
    infos = load_models_info(models / "models_info.json")
    strict, _ = read_bop_inits(good, infos)  # catre.data.inits.sources.read_bop_inits
    for a, b in zip(strict, read_bop_inits(good, infos, bad_poses="keep")[0], strict=True):  # in step
        assert (a.frame_id, a.source) == (b.frame_id, b.source)
        for x, y in zip(a.objects, b.objects, strict=True):
            assert (x.category, x.class_id, x.source, x.index, x.score, y.error) == (
                y.category, y.class_id, y.source, y.index, y.score, "")  # fmt: skip
            for k in ("R", "t", "s"):
                np.testing.assert_array_equal(getattr(x, k), getattr(y, k))
    assert [o.index for o in objs if o.error] == [n] and rows[n].error == kept[n].error
    assert objs[[o.index for o in objs].index(n)].source == f"{bad}: row {n + 1}"
    with pytest.raises(ValueError, match="bad_poses must be 'refuse' or 'keep'"):
        read_bop_results(bad, bad_poses="guess")  # type: ignore[arg-type]

    head = "scene_id,im_id,obj_id,score,R,t,time"
    eye = "1 0 0 0 1 0 0 0 1"
    cases = {
        "nan": ("1,0,1,0.5,nan 0 0 0 1 0 0 0 1,0 0 500,-1", "R contains NaN or inf"),
        "skew": ("1,0,1,0.5,1 0.2 0 0 1 0 0 0 1,0 0 500,-1", "R is not a rotation matrix (orthonormal"),
        "t_inf": (f"1,0,1,0.5,{eye},0 inf 500,-1", "t contains NaN or inf"),
    }
    for name, (row, why) in cases.items():
        p = tmp_path / f"{name}.csv"
        p.write_text(f"{head}\n{SCENE_ID},0,2,0.9,{eye},0 0 500,-1\n{row}\n")
        got = read_bop_results(p, bad_poses="keep")
        assert got[0].error == "" and got[1].error.startswith(f"{p} line 3: {why}"), name
        if name == "nan":
            assert np.isnan(got[1].R[0, 0])  # as given, never a guessed pose
        with pytest.raises(ValueError, match=rf"{p} line 3: "):
            read_bop_results(p)
        check_millimetres(got, p)  # the bad row does not count: mm, not refused
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # NaN / inf kept as they are, quietly
            fr, _ = read_bop_inits(p, infos, bad_poses="keep")
        assert [o.error for f in fr for o in f.objects] == ["", got[1].error]
    # a malformed row is no pose problem: refused in both modes
    p = tmp_path / "short.csv"
    p.write_text(f"{head}\n1,0,1,0.5,1 0 0 0 1 0 0 0,0 0 500,-1\n")
    with pytest.raises(ValueError, match=rf"{p} line 2: R must have 9 space-separated numbers, got 8"):
        read_bop_results(p, bad_poses="keep")
