"""``catre baseline`` is gone (``catre refine --method icp|none`` runs the baselines): its stub
names the replacement in one line and exits 2, whatever it is given."""

from __future__ import annotations

import pytest

from catre.cli.main import main


@pytest.mark.parametrize(
    ("argv", "wants"),
    [
        (["baseline", "icp", "--data", "d", "--init", "i", "--out", "o", "--method", "plane"],
         ["catre baseline icp: error: removed; use `catre refine --method icp", "--icp-method",
          "--n-points"]),
        (["baseline", "none", "--init", "i", "--out", "o", "--no-progress"],
         ["catre baseline none: error: removed; use `catre refine --method none"]),
        (["baseline"], ["catre baseline: error: removed", "--method icp", "--method none"]),
        (["baseline", "--help"], ["catre baseline: error: removed", "--method icp", "--method none"]),
        (["baseline", "-h", "icp"], ["catre baseline: error: removed", "--method icp", "--method none"]),
    ],
)  # fmt: skip
def test_the_baseline_stub_names_its_replacement(argv: list[str], wants: list[str], capsys) -> None:
    assert main(argv) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.splitlines()) == 1 and "Traceback" not in err
    for w in wants:
        assert w in err, (w, err)


def test_other_commands_still_refuse_unknown_arguments(capsys) -> None:
    """The stub takes any arguments; no other command does (main() parses known args first)."""
    with pytest.raises(SystemExit) as exc:
        main(["eval", "nocs", "somewhere", "--bogus"])
    assert exc.value.code == 2
    assert "unrecognized arguments: --bogus" in capsys.readouterr().err


def test_the_command_list_marks_baseline_removed(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "removed: use catre refine --method icp|none" in " ".join(capsys.readouterr().out.split())
