"""``catre demo`` runs end to end, prints the before/after table and writes the picture."""

from __future__ import annotations

from PIL import Image

from catre.cli.main import main


def test_demo_random_weights(tmp_path, capsys) -> None:
    out = tmp_path / "demo" / "demo.png"
    assert main(["demo", "--random-weights", "--config", "catre_256", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "rot err (deg)" in text and "3D IoU (%)" in text and "mean" in text
    assert "SPD error profile" in text
    assert "->" in text
    with Image.open(out) as im:
        assert im.size == (640, 480)


def test_demo_rejects_non_image_out(tmp_path, capsys) -> None:
    assert main(["demo", "--random-weights", "--out", str(tmp_path / "demo")]) == 1
    assert "--out must name a .png or .jpg image" in capsys.readouterr().err
