"""The layer rule of docs/ARCHITECTURE.md, checked import by import (function-level imports too)."""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "catre"

#: Which areas each area may import (its own area is always allowed). Lower layers first.
ALLOWED: dict[str, set[str]] = {
    "geometry": set(),
    "checks": {"geometry"},
    "data": {"geometry", "checks"},
    "model": {"geometry", "checks"},
    "eval": {"geometry", "checks", "data"},
    "viz": {"geometry", "checks", "data", "model"},
    "refiner": {"geometry", "checks", "data", "model"},
    "baselines": {"geometry", "checks", "data", "model", "refiner"},
    "track": {"geometry", "checks", "data", "model", "refiner"},
    "train": {"geometry", "checks", "data", "model", "eval"},
    "bench": {"geometry", "checks", "data", "model", "refiner", "train"},
    "pipeline": {"geometry", "checks", "data", "model", "eval", "viz", "refiner", "baselines", "track"},
    "cli": {"*"},
    "__init__": {"geometry", "checks", "model", "refiner", "track"},
    "__main__": {"cli"},
}


def _area(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _imports(src: Path = SRC) -> Iterator[tuple[str, str, list[str], int]]:
    """``(importing module, imported module, imported names, line)`` for every catre import."""
    for f in sorted(src.rglob("*.py")):
        parts = f.relative_to(src.parent).with_suffix("").parts
        module = ".".join(parts)
        package = module[: -len(".__init__")] if module.endswith(".__init__") else module.rpartition(".")[0]
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if target.split(".")[0] == "catre":
                    yield module, target, [a.name for a in node.names], node.lineno
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.split(".")[0] == "catre":
                        yield module, a.name, [], node.lineno


def _violations(src: Path = SRC) -> list[str]:
    bad = []
    for module, target, _, line in _imports(src):
        a, b = _area(module), _area(target)
        if a != b and "*" not in ALLOWED.get(a, set()) and b not in ALLOWED.get(a, set()):
            bad.append(f"{module}:{line} imports {target} ({a} -> {b})")
    return bad


def test_every_area_imports_only_the_layers_below() -> None:
    areas = {_area(m) for m, *_ in _imports()}
    assert areas <= set(ALLOWED), f"areas without a rule: {sorted(areas - set(ALLOWED))}"
    bad = _violations()
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("lower", ["eval", "data", "geometry", "model"])
def test_metrics_and_data_never_import_the_layers_above(lower: str) -> None:
    above = {"train", "cli", "pipeline", "refiner", "baselines", "track", "bench"}
    hits = [f"{m}: {t}" for m, t, _, _ in _imports() if _area(m) == lower and _area(t) in above]
    assert not hits


def test_nothing_but_main_imports_cli() -> None:
    hits = [
        f"{m}: {t}" for m, t, _, _ in _imports() if _area(t) == "cli" and _area(m) not in ("cli", "__main__")
    ]
    assert not hits


def test_no_private_name_is_imported_from_another_module() -> None:
    hits = [
        f"{m}: from {t} import {n}"
        for m, t, names, _ in _imports()
        for n in names
        if n.startswith("_") and not n.startswith("__") and t != m
    ]
    assert not hits, "\n".join(hits)


def test_the_checker_catches_a_violation(tmp_path: Path) -> None:
    """The checker itself: lazy and relative imports upward are reported, downward ones are not."""
    pkg = tmp_path / "catre"
    (pkg / "eval").mkdir(parents=True)
    (pkg / "eval" / "bad.py").write_text(
        "from ..data import io\n\ndef f():\n"
        "    from ..train.trainer import validate\n"
        "    import catre.cli.main\n"
    )
    bad = _violations(pkg)
    assert len(bad) == 2 and "catre.train.trainer (eval -> train)" in bad[0] and "cli" in bad[1]
