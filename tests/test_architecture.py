"""The package's layers: no import cycle between subpackages, no import from a lower layer to a higher one.

Every ``import`` of the whole file counts (module level, inside functions, inside
``try`` blocks); only the block under ``if TYPE_CHECKING:`` is left out, since it
never runs.  The order is written once, in :data:`LAYERS`, and again in
docs/ARCHITECTURE.md (this test checks that the two agree); ``docs/draw_layers.py``
draws docs/img/layers.png from :data:`LAYERS` and :func:`import_edges`.
"""

from __future__ import annotations

import ast
import re
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "bayesgrasp"

LAYERS: tuple[str, ...] = (
    "models",
    "geometry",
    "inference",
    "distributions",
    "sim",
    "perception",
    "nre",
    "data",
    "planning",
    "benchmark",
    "viz",
    "experiments",
    "cli",
)
"""Subpackages from the bottom up: each may import only those before it (and the
top-level modules ``bayesgrasp``, ``_checks``, ``rng``, ``_shared``, which import no
subpackage)."""


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST, module: str, is_package: bool):
    """(line, imported module) for every import of ``tree`` (``module`` is the file's dotted name)."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = module.split(".")
                base = parts if is_package else parts[:-1]
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            yield node.lineno, target
            if target == "bayesgrasp":  # ``from bayesgrasp import sim`` imports the subpackage
                for alias in node.names:
                    yield node.lineno, f"bayesgrasp.{alias.name}"
        stack.extend(ast.iter_child_nodes(node))


def _subpackage(dotted: str) -> str | None:
    parts = dotted.split(".")
    if parts[0] != "bayesgrasp" or len(parts) < 2 or not (PACKAGE / parts[1]).is_dir():
        return None
    return parts[1]


def import_edges() -> dict[tuple[str, str], list[str]]:
    """(importing subpackage, imported subpackage) -> ["file:line module", ...], between subpackages only."""
    edges: dict[tuple[str, str], list[str]] = defaultdict(list)
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent)
        is_package = path.name == "__init__.py"
        module = ".".join(rel.with_suffix("").parts[:-1] if is_package else rel.with_suffix("").parts)
        source = _subpackage(module)
        if source is None:
            continue
        for line, target in _imports(ast.parse(path.read_text(), str(path)), module, is_package):
            dest = _subpackage(target)
            if dest is not None and dest != source:
                edges[(source, dest)].append(f"{rel}:{line} {target}")
    return {k: sorted(set(v)) for k, v in edges.items()}


def test_every_subpackage_has_a_layer():
    found = {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").is_file()}
    assert found == set(LAYERS), f"not in LAYERS: {sorted(found - set(LAYERS))}; gone: {sorted(set(LAYERS) - found)}"


def test_the_top_level_modules_import_no_subpackage():
    for path in PACKAGE.glob("*.py"):
        name = path.stem
        module = "bayesgrasp" if name == "__init__" else f"bayesgrasp.{name}"
        bad = [f"{path.name}:{line} {t}" for line, t in _imports(ast.parse(path.read_text()), module, name == "__init__")
               if _subpackage(t) is not None]
        assert not bad, bad


def test_no_import_runs_up_the_layers():
    rank = {name: i for i, name in enumerate(LAYERS)}
    upward = {f"{a} -> {b}": where for (a, b), where in import_edges().items() if rank[a] < rank[b]}
    assert not upward, "imports from a lower layer to a higher one:\n" + "\n".join(
        f"{edge}: {', '.join(where)}" for edge, where in sorted(upward.items()))


def test_no_cycle_between_subpackages():
    graph: dict[str, set[str]] = defaultdict(set)
    for a, b in import_edges():
        graph[a].add(b)
    state: dict[str, int] = {}  # 1 on the path, 2 done

    def visit(node: str, path: list[str]) -> list[str] | None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [node, nxt] if nxt in path else [node, nxt]
            if nxt not in state and (cycle := visit(nxt, path + [node])):
                return cycle
        state[node] = 2
        return None

    edges = import_edges()
    for start in sorted(graph):
        if start not in state:
            cycle = visit(start, [])
            assert cycle is None, "import cycle: " + " -> ".join(cycle) + "\n" + "\n".join(
                f"{a} -> {b}: {', '.join(edges[(a, b)])}" for a, b in zip(cycle, cycle[1:]))


def test_the_checker_sees_a_cycle_and_an_upward_edge(tmp_path, monkeypatch):
    """The checks can fail: an upward import hidden in a function is found, named by file and line,
    and makes a cycle; an import under ``if TYPE_CHECKING:`` is exempt."""
    pkg = tmp_path / "bayesgrasp"
    for name, text in {"__init__.py": "", "geometry/__init__.py": "",
                       "geometry/a.py": "def f():\n    from bayesgrasp.sim import world\n",
                       "geometry/b.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import bayesgrasp.viz\n",
                       "sim/__init__.py": "", "sim/world.py": "from ..geometry import a\n",
                       "viz/__init__.py": ""}.items():
        (pkg / name).parent.mkdir(parents=True, exist_ok=True)
        (pkg / name).write_text(text)
    monkeypatch.setitem(globals(), "PACKAGE", pkg)
    edges = import_edges()
    assert set(edges) == {("geometry", "sim"), ("sim", "geometry")}
    assert edges[("geometry", "sim")] == ["bayesgrasp/geometry/a.py:2 bayesgrasp.sim"]
    with pytest.raises(AssertionError, match=r"geometry -> sim: bayesgrasp/geometry/a\.py:2 bayesgrasp\.sim"):
        test_no_import_runs_up_the_layers()
    with pytest.raises(AssertionError, match=r"import cycle: .*geometry.*sim"):
        test_no_cycle_between_subpackages()


def test_docs_state_the_same_layers():
    text = (ROOT / "docs" / "ARCHITECTURE.md").read_text()
    match = re.search(r"Layers, bottom to top: (.+)", text)
    assert match, "docs/ARCHITECTURE.md has no 'Layers, bottom to top:' line"
    assert tuple(re.findall(r"`(\w+)`", match.group(1))) == LAYERS
