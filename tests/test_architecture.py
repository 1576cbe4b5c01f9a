"""The rules of docs/ARCHITECTURE.md: the layers, checked import by import (function-level imports
too), no import circle through the modules' top-level imports, and function-level imports only
where its "Function-level imports" table allows them."""

from __future__ import annotations

import ast
import re
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from fnmatch import fnmatchcase
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "catre"
ARCHITECTURE = ROOT / "docs" / "ARCHITECTURE.md"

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


#: Inside data/: which parts each part may import (its own part always). "base" is data/*.py.
DATA_ALLOWED: dict[str, set[str]] = {
    "base": set(),
    "formats": {"base"},
    "sim": {"base"},
    "dataset": {"base", "formats", "sim"},
    "inits": {"base", "formats", "sim", "dataset"},
}


def _data_part(module: str) -> str:
    parts = module.split(".")
    if len(parts) < 3 or parts[2] == "__init__":
        return "package"
    if parts[2] == "dataset":
        return "dataset"
    return parts[2] if parts[2] in DATA_ALLOWED else "base"


def test_data_parts_import_only_the_parts_below() -> None:
    """ARCHITECTURE.md: the base, then formats and sim, then dataset, then inits; the package's
    ``__init__`` may re-export any of them."""
    bad = []
    for m, t, _, line in _imports():
        if _area(m) != "data" or _area(t) != "data":
            continue
        a, b = _data_part(m), _data_part(t)
        if a != "package" and a != b and b not in DATA_ALLOWED[a]:
            bad.append(f"{m}:{line} imports {t} ({a} -> {b})")
    assert not bad, "\n".join(bad)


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


# ----------------------------------------------------------------------------- import circles
def _modules(src: Path = SRC) -> dict[str, Path]:
    """``{dotted module name: file}``; a package is named by its ``__init__.py``."""
    out = {}
    for f in sorted(src.rglob("*.py")):
        parts = f.relative_to(src.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def _package(module: str, f: Path) -> str:
    return module if f.name == "__init__.py" else module.rpartition(".")[0]


def _resolve(node: ast.ImportFrom, package: str) -> str:
    if not node.level:
        return node.module or ""
    parts = package.split(".")
    base = parts[: len(parts) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _top_level_imports(body: Iterable[ast.stmt]) -> Iterator[ast.Import | ast.ImportFrom]:
    """The imports a module runs when it is imported: its body, ``if`` / ``try`` / ``with`` /
    class bodies included, ``if TYPE_CHECKING:`` and function bodies not."""
    for node in body:
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        elif isinstance(node, ast.If):
            if not _is_type_checking(node.test):
                yield from _top_level_imports(node.body)
            yield from _top_level_imports(node.orelse)
        elif isinstance(node, ast.Try):
            for block in (node.body, *(h.body for h in node.handlers), node.orelse, node.finalbody):
                yield from _top_level_imports(block)
        elif isinstance(node, ast.With | ast.ClassDef):
            yield from _top_level_imports(node.body)


def _import_graph(src: Path = SRC) -> dict[str, set[str]]:
    """``{module: the catre modules its top-level imports need}``.

    Importing ``a.b.c`` runs ``a.b.c`` and the packages ``a.b`` and ``a`` (those that contain the
    importer are already running and are left out); ``from p import x`` needs ``p.x`` when ``x``
    is a module, else the name ``x`` of ``p`` itself, even when ``p`` contains the importer.
    """
    mods = _modules(src)
    graph: dict[str, set[str]] = {}
    for m, f in mods.items():
        package = _package(m, f)
        runs: set[str] = set()
        edges: set[str] = set()
        for node in _top_level_imports(ast.parse(f.read_text(), str(f)).body):
            if isinstance(node, ast.ImportFrom):
                base = _resolve(node, package)
                for a in node.names:
                    if f"{base}.{a.name}" in mods:
                        runs.add(f"{base}.{a.name}")
                    else:
                        runs.add(base)
                        if base in mods and base != m:
                            edges.add(base)
            else:
                runs.update(a.name for a in node.names)
        for t in runs:
            parts = t.split(".")
            for i in range(1, len(parts) + 1):
                a = ".".join(parts[:i])
                if a in mods and m != a and not m.startswith(a + "."):
                    edges.add(a)
        graph[m] = edges
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One circle ``[a, b, ..., a]`` per strongly connected group of modules (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    groups: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = set()
            while True:
                w = stack.pop()
                group.add(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(group)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    out = []
    for group in groups:  # the shortest way back from the group's first module to itself
        start = min(group)
        paths = {start: [start]}
        todo = [start]
        circle = None
        while todo and circle is None:
            v = todo.pop(0)
            for w in sorted(graph[v] & group):
                if w == start:
                    circle = [*paths[v], start]
                    break
                if w not in paths:
                    paths[w] = [*paths[v], w]
                    todo.append(w)
        out.append(circle or sorted(group))
    return out


def test_no_import_circle_through_top_level_imports() -> None:
    circles = _cycles(_import_graph())
    assert not circles, "import circles:\n" + "\n".join(" -> ".join(c) for c in circles)


def test_the_lazy_front_ends_reach_no_library_at_import() -> None:
    """``import catre`` and ``catre --help`` import no torch: the top-level imports of
    ``catre/__init__.py`` and ``catre/cli/*`` reach only each other."""
    graph = _import_graph()
    light = {m for m in graph if m == "catre" or m == "catre.cli" or m.startswith("catre.cli.")}
    hits = sorted(f"{m} -> {t}" for m in light for t in graph[m] - light)
    assert not hits, "\n".join(hits)


def test_the_circle_checker_catches_a_circle(tmp_path: Path) -> None:
    pkg = tmp_path / "catre"
    (pkg / "data").mkdir(parents=True)
    (pkg / "__init__.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from . import top\n"
    )
    (pkg / "top.py").write_text("import catre\n")
    (pkg / "data" / "__init__.py").write_text("from .a import f\n")
    (pkg / "data" / "a.py").write_text("from . import b\n\ndef f():\n    pass\n")
    (pkg / "data" / "b.py").write_text(
        "import os\ntry:\n    from .c import g\nexcept ImportError:\n    pass\n"
    )
    (pkg / "data" / "c.py").write_text("def g():\n    from .a import f\n")  # lazy: no circle
    graph = _import_graph(pkg)
    assert _cycles(graph) == []
    (pkg / "data" / "c.py").write_text("from catre.data.a import f\n")
    assert _cycles(_import_graph(pkg)) == [["catre.data.a", "catre.data.b", "catre.data.c", "catre.data.a"]]
    (pkg / "data" / "c.py").write_text("import catre.top\n")  # runs catre/__init__ (no circle)
    assert _cycles(_import_graph(pkg)) == []
    (pkg / "data" / "c.py").write_text("from catre import data\n")  # the running package: no circle
    assert _cycles(_import_graph(pkg)) == []
    (pkg / "data" / "c.py").write_text("from catre.data import f\n")  # a name it defines after a
    assert _cycles(_import_graph(pkg)) == [
        ["catre.data", "catre.data.a", "catre.data.b", "catre.data.c", "catre.data"]
    ]


# ----------------------------------------------------------------------------- function-level imports
@dataclass(frozen=True)
class _LazyRule:
    """One row of ARCHITECTURE.md's "Function-level imports" table."""

    files: tuple[str, ...]
    modules: tuple[str, ...]
    excluded: tuple[str, ...]
    line: int

    def allows(self, path: str, module: str) -> bool:
        return (
            any(fnmatchcase(path, g) for g in self.files)
            and any(_matches(module, p) for p in self.modules)
            and not any(_matches(module, p) for p in self.excluded)
        )


def _matches(module: str, pattern: str) -> bool:
    """``x`` matches ``x`` and its submodules, ``x.*`` its submodules only."""
    if pattern.endswith(".*"):
        return module.startswith(pattern[:-1])
    return module == pattern or module.startswith(pattern + ".")


def _lazy_rules(doc: Path = ARCHITECTURE) -> list[_LazyRule]:
    lines = doc.read_text().splitlines()
    start = lines.index("## Function-level imports")
    rules = []
    for i, line in enumerate(lines[start + 1 :], start + 2):
        if line.startswith("## "):
            break
        cells = [c.strip() for c in line.strip().strip("|").split("|")] if line.startswith("|") else []
        if len(cells) < 3 or cells[0] == "files" or set(cells[0]) <= set("-: "):
            continue
        files, modules, excluded = (tuple(re.findall(r"`([^`]+)`", c)) for c in cells[:3])
        assert files and modules, f"{doc.name}:{i}: a row needs files and modules in backquotes"
        rules.append(_LazyRule(files, modules, excluded, i))
    assert rules, f"{doc.name}: the Function-level imports table is empty"
    return rules


def _function_level_imports(src: Path = SRC) -> Iterator[tuple[str, int, str]]:
    """``(path under src/, line, imported module)`` of every import inside a function, stdlib
    left out. ``from p import x`` names ``p.x`` when that is a catre module."""
    mods = _modules(src)
    for m, f in mods.items():
        package = _package(m, f)
        path = f.relative_to(src.parent).as_posix()
        inside: list[ast.Import | ast.ImportFrom] = []
        for fn in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
                inside += [n for n in ast.walk(fn) if isinstance(n, ast.Import | ast.ImportFrom)]
        seen = set()
        for node in inside:
            if id(node) in seen:  # nested functions are walked twice
                continue
            seen.add(id(node))
            if isinstance(node, ast.ImportFrom):
                base = _resolve(node, package)
                names = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            else:
                names = [a.name for a in node.names]
            for name in dict.fromkeys(names):
                if name.split(".")[0] not in sys.stdlib_module_names:
                    yield path, node.lineno, name


def _lazy_violations(src: Path = SRC, rules: list[_LazyRule] | None = None) -> list[str]:
    rules = _lazy_rules() if rules is None else rules
    return [
        f"{path}:{line} imports {name} inside a function"
        for path, line, name in _function_level_imports(src)
        if not any(r.allows(path, name) for r in rules)
    ]


def test_function_level_imports_are_the_ones_architecture_md_allows() -> None:
    bad = _lazy_violations()
    assert not bad, (
        "move these imports to the top of their module, or add the case to the table in "
        "docs/ARCHITECTURE.md (## Function-level imports):\n" + "\n".join(bad)
    )


def test_every_allowed_function_level_import_is_used() -> None:
    """A row of the table that no import needs any more is taken out (the doc stays true)."""
    found = list(_function_level_imports())
    unused = [
        f"ARCHITECTURE.md:{r.line} {', '.join(r.modules)}"
        for r in _lazy_rules()
        if not any(r.allows(path, name) for path, _, name in found)
    ]
    assert not unused, "rows that allow no import in use:\n" + "\n".join(unused)


def test_the_function_level_checker(tmp_path: Path) -> None:
    """Lazy catre and third-party imports are reported unless a row allows them; stdlib is not."""
    doc = tmp_path / "ARCH.md"
    doc.write_text(
        "# x\n\n## Function-level imports\n\n| files | may import | except | why |\n|---|---|---|---|\n"
        "| `catre/*` | `open3d` | | optional |\n"
        "| `catre/cli/*` | `catre.*`, `torch` | `catre.cli` | torch-free CLI |\n\n## Next\n"
        "| `catre/*` | `numpy` | | not in the section |\n"
    )
    rules = _lazy_rules(doc)
    assert [r.modules for r in rules] == [("open3d",), ("catre.*", "torch")]
    pkg = tmp_path / "catre"
    (pkg / "cli").mkdir(parents=True)
    (pkg / "data").mkdir()
    (pkg / "cli" / "run.py").write_text(
        "def run():\n    import torch\n    import json\n    from catre.data import io\n"
        "    from . import common\n    from catre import __version__\n"
    )
    (pkg / "cli" / "common.py").write_text("")
    (pkg / "data" / "io.py").write_text(
        "import numpy\n\ndef f():\n    import open3d.geometry\n    import copy\n\n"
        "    def g():\n        import numpy as np\n"
    )
    (pkg / "data" / "a.py").write_text(
        "class A:\n    def m(self):\n        from .io import f\n        import torch\n"
    )
    bad = _lazy_violations(pkg, rules)
    assert bad == [
        "catre/cli/run.py:5 imports catre.cli.common inside a function",
        "catre/cli/run.py:6 imports catre inside a function",
        "catre/data/a.py:3 imports catre.data.io inside a function",
        "catre/data/a.py:4 imports torch inside a function",
        "catre/data/io.py:8 imports numpy inside a function",
    ], bad
