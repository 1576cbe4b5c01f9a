"""``catre demo`` runs end to end, prints the before/after table and writes the picture."""

from __future__ import annotations

import contextlib
import io
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from catre.cli.main import main
from catre.geometry.symmetry import CATEGORIES

_HEADER = re.compile(r"(\d+) of (\d+) objects detected, weights: (\w+),")
_NUM = r"(-?\d+\.\d|nan|inf|-inf)"
_CELL = rf"{_NUM}\s+->\s+{_NUM}"
_ROW = re.compile(rf"^\s*(\d+)\s+(\w+)\s+{_CELL}\s+{_CELL}\s+{_CELL}\s+{_NUM}(.*)$")
_MEAN = re.compile(rf"^\s+mean\s+{_CELL}\s+{_CELL}\s+{_CELL}\s+{_NUM}\s*$")

#: |mean of the rows printed to 0.1 - the mean printed to 0.1|: each row's rounding (0.05) plus
#: the mean's own (0.05), and a float margin.
_PRINT_TOL = 0.1 + 1e-9


@dataclass
class Demo:
    rc: int
    text: str
    out: Path
    n_detected: int
    n_objects: int
    weights: str
    rows: np.ndarray  # (n, 7): rot0, rot1, trans0, trans1, iou0, iou1, fit (%)
    categories: list[str]
    flags: list[str]
    mean: np.ndarray  # (7,)


def _parse(text: str) -> tuple[int, int, str, np.ndarray, list[str], list[str], np.ndarray]:
    head = _HEADER.search(text)
    assert head, text
    rows, cats, flags, mean = [], [], [], None
    for line in text.splitlines():
        if m := _MEAN.match(line):
            assert mean is None, "two mean rows"
            mean = np.array([float(v) for v in m.groups()])
        elif m := _ROW.match(line):
            assert mean is None, "an object row after the mean row"
            assert int(m.group(1)) == len(rows), line  # rows numbered 0, 1, ...
            cats.append(m.group(2))
            rows.append([float(v) for v in m.groups()[2:9]])
            flags.append(m.group(10).strip())
    assert mean is not None, text
    return int(head[1]), int(head[2]), head[3], np.array(rows).reshape(-1, 7), cats, flags, mean


def _run(tmp: Path, *args: str) -> Demo:
    out = tmp / "demo" / "demo.png"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["demo", *args, "--out", str(out)])
    text = buf.getvalue()
    return Demo(rc, text, out, *_parse(text))


@pytest.fixture(scope="module")
def shipped(tmp_path_factory: pytest.TempPathFactory) -> Demo:
    """``catre demo`` as the README runs it: the shipped model on the default scene."""
    return _run(tmp_path_factory.mktemp("demo_shipped"))


def _check_table(d: Demo) -> None:
    assert d.rc == 0, d.text
    assert "rot err (deg)" in d.text and "3D IoU (%)" in d.text
    assert "SPD error profile" in d.text
    # one row per detected object, of a known category
    assert 1 <= d.n_detected <= d.n_objects
    assert len(d.rows) == len(d.categories) == d.n_detected
    assert set(d.categories) <= set(CATEGORIES)
    assert np.isfinite(d.rows).all() and np.isfinite(d.mean).all(), d.text
    errs = d.rows[:, :4]
    assert (errs >= 0).all()
    # rotation errors are at most 180 degrees
    assert (d.rows[:, :2] <= 180.0).all()
    ious = d.rows[:, 4:6]
    assert ((ious >= 0.0) & (ious <= 100.0)).all()
    assert ((d.rows[:, 6] >= 0) & (d.rows[:, 6] <= 100)).all()  # fit score, percent
    np.testing.assert_allclose(d.mean, d.rows.mean(axis=0), rtol=0, atol=_PRINT_TOL)
    assert re.search(r"refined in \d+ ms: \d+\.\d ms per object", d.text)
    assert f"wrote {d.out}" in d.text
    assert d.out.is_file()
    with Image.open(d.out) as im:
        assert im.format == "PNG"
        assert im.size == (640, 480)
        im.load()  # the whole file decodes
        assert np.asarray(im).std() > 0  # not a blank picture


def test_demo_shipped_table_and_picture(shipped: Demo) -> None:
    assert shipped.weights == "shipped"
    assert shipped.flags == [""] * shipped.n_detected  # every object refined ("not refined: ..." absent)
    assert "random weights" not in shipped.text
    _check_table(shipped)


def test_demo_shipped_improves_translation_and_iou(shipped: Demo) -> None:
    """What the README promises of the default demo: the refined poses are better on average."""
    rot0, rot1, tr0, tr1, iou0, iou1, _ = shipped.mean
    assert tr1 < tr0, shipped.text
    assert iou1 > iou0, shipped.text
    # the printed mean is consistent with the rows (the same conclusion without rounding)
    rows = shipped.rows.mean(axis=0)
    assert rows[3] < rows[2] and rows[5] > rows[4]
    assert math.isfinite(rot0) and math.isfinite(rot1)


def test_demo_random_weights(tmp_path: Path) -> None:
    d = _run(tmp_path, "--random-weights", "--config", "catre_256")
    assert d.weights == "random"
    assert "(random weights: the 'refined' poses are not meaningful" in d.text
    _check_table(d)


def test_demo_rejects_non_image_out(tmp_path, capsys) -> None:
    assert main(["demo", "--random-weights", "--out", str(tmp_path / "demo")]) == 1
    assert "--out must name a .png or .jpg image" in capsys.readouterr().err
    assert not (tmp_path / "demo").exists()
