"""BOP19 results CSV and targets files (catre.data.formats.bop_results)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from catre.data.formats.bop_results import (
    BOP_CSV_HEADER,
    BopEstimate,
    group_by_image,
    read_bop_results,
    read_bop_targets,
    write_bop_results,
)
from catre.geometry.rotations import random_rotation

GOOD_R = " ".join(["1", "0", "0", "0", "1", "0", "0", "0", "1"])


def _estimates() -> list[BopEstimate]:
    rng = np.random.default_rng(0)
    R = random_rotation(4, rng=rng)
    return [
        BopEstimate(48, 1, 5, 0.93, R[0], [12.5, -3.25, 812.0], 0.4),
        BopEstimate(48, 1, 9, 1 / 3, R[1], rng.normal(size=3) * 100, 0.4),
        BopEstimate(49, 7, 5, 1.0, R[2], [0.0, 0.0, 1e-7], -1.0),
        BopEstimate(2, 0, 1, 0.0, R[3], [1e5, 2.0, 3.0], 12.0),
    ]


def test_round_trip_is_exact(tmp_path: Path) -> None:
    ests = _estimates()
    p = write_bop_results(tmp_path / "sub" / "res.csv", ests)
    lines = p.read_text().splitlines()
    assert lines[0] == BOP_CSV_HEADER and len(lines) == 5
    assert lines[1].split(",")[:4] == ["48", "1", "5", "0.93"] and len(lines[1].split(",")[4].split()) == 9
    got = read_bop_results(p)
    assert len(got) == len(ests)
    for a, b in zip(got, ests, strict=True):
        assert (a.scene_id, a.im_id, a.obj_id, a.score, a.time) == (
            b.scene_id,
            b.im_id,
            b.obj_id,
            b.score,
            b.time,
        )
        np.testing.assert_array_equal(a.R, b.R)  # bit for bit
        np.testing.assert_array_equal(a.t, b.t)
    assert group_by_image(got) == {(48, 1): [0, 1], (49, 7): [2], (2, 0): [3]}


def _write(tmp_path: Path, *rows: str, header: str = BOP_CSV_HEADER) -> Path:
    p = tmp_path / "bad.csv"
    p.write_text("\n".join([header, *rows]) + "\n")
    return p


@pytest.mark.parametrize(
    ("row", "match"),
    [
        (f"1,2,3,0.5,{GOOD_R},1 2 3", "7 comma-separated columns"),
        (f"1,x,3,0.5,{GOOD_R},1 2 3,-1", "im_id must be an integer"),
        (f"1,2,-3,0.5,{GOOD_R},1 2 3,-1", "obj_id must be >= 0"),
        (f"1,2,3,nan,{GOOD_R},1 2 3,-1", "score contains NaN or inf"),
        (f"1,2,3,0.5,{GOOD_R},1 inf 3,-1", "t contains NaN or inf"),
        ("1,2,3,0.5,1 0 0 0 1 0 0 0,1 2 3,-1", "R must have 9"),
        ("1,2,3,0.5,1 0 0 0 1 0 0 0 -1,1 2 3,-1", "R is not a rotation"),
        ("1,2,3,0.5,2 0 0 0 1 0 0 0 1,1 2 3,-1", "R is not a rotation"),
        (f"1,2,3,0.5,{GOOD_R},1 2 a,-1", "t holds a non-number"),
        (f"1,2,3,0.5,{GOOD_R},1 2 3,-2", "time must be >= 0"),
    ],
)
def test_malformed_rows_name_file_and_line(tmp_path: Path, row: str, match: str) -> None:
    good = f"1,2,3,0.5,{GOOD_R},1 2 3,-1"
    p = _write(tmp_path, good, row)
    with pytest.raises(ValueError, match=match) as exc:
        read_bop_results(p)
    assert f"{p} line 3" in str(exc.value)


def test_file_level_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"nope\.csv"):
        read_bop_results(tmp_path / "nope.csv")
    with pytest.raises(ValueError, match="line 1: expected the header"):
        read_bop_results(_write(tmp_path, f"1,2,3,0.5,{GOOD_R},1 2 3,-1", header="a,b,c"))
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(ValueError, match="empty file"):
        read_bop_results(tmp_path / "empty.csv")
    # one image, two times: BOP times are per image
    p = _write(tmp_path, f"1,2,3,0.5,{GOOD_R},1 2 3,0.5", f"1,2,4,0.5,{GOOD_R},1 2 3,0.7")
    with pytest.raises(ValueError, match=r"line 3: time 0\.7 differs"):
        read_bop_results(p)
    # header only and a trailing blank line: no estimates, no error
    assert read_bop_results(_write(tmp_path, "")) == []


def test_write_refuses_bad_estimates(tmp_path: Path) -> None:
    bad = BopEstimate(1, 2, 3, 0.5, np.diag([1.0, 1, -1]), [0, 0, 1])
    with pytest.raises(ValueError, match="not a rotation"):
        write_bop_results(tmp_path / "r.csv", [bad])
    with pytest.raises(ValueError, match="NaN"):
        write_bop_results(tmp_path / "r.csv", [BopEstimate(1, 2, 3, float("nan"), np.eye(3), [0, 0, 1])])
    assert not (tmp_path / "r.csv").exists()


def test_targets(tmp_path: Path) -> None:
    p = tmp_path / "targets.json"
    p.write_text(json.dumps([{"scene_id": 1, "im_id": 0, "obj_id": 2, "inst_count": 1}]))
    (t,) = read_bop_targets(p)
    assert (t.scene_id, t.im_id, t.obj_id, t.inst_count) == (1, 0, 2, 1)
    p.write_text(json.dumps([{"scene_id": 1, "im_id": 0, "obj_id": 2, "inst_count": 1.5}]))
    with pytest.raises(ValueError, match="entry 0: inst_count"):
        read_bop_targets(p)
