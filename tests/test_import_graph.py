"""The package's imports form no circle.

Walks every module of ``src/cvampose`` with :mod:`ast`: module-level and function-local ``import`` /
``from ... import`` (relative names resolved; ``from cvampose.x import y`` counts as an import of the
submodule ``cvampose.x.y`` where there is one), and fails on any strongly connected group of modules,
printing each circle with the lines that close it. Importing a submodule also runs its packages'
``__init__``; those implicit edges are left out (a package's ``__init__`` may re-export lazily).
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "cvampose"


def _modules() -> dict[str, tuple[Path, bool]]:
    """Dotted module name → (file, is a package ``__init__``)."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_pkg else parts)] = (path, is_pkg)
    return out


def import_graph() -> dict[str, dict[str, int]]:
    """Module → {imported package module: line of its first import}, every import in the file."""
    mods = _modules()
    graph: dict[str, dict[str, int]] = {}
    for name, (path, is_pkg) in mods.items():
        base = name.split(".") if is_pkg else name.split(".")[:-1]
        edges: dict[str, int] = {}
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    parent = base[: len(base) - (node.level - 1)]
                    module = ".".join(parent + ([node.module] if node.module else []))
                else:
                    module = node.module or ""
                targets = [f"{module}.{a.name}" if f"{module}.{a.name}" in mods else module for a in node.names]
            else:
                continue
            for target in targets:
                if target in mods and target != name:
                    edges.setdefault(target, node.lineno)
        graph[name] = edges
    return graph


def circles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected groups of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                found.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_walk_sees_the_package():
    graph = import_graph()
    assert "cvampose.inference.predict" in graph and "cvampose.eval.bop19" in graph
    assert "cvampose.run.folder" in graph["cvampose.inference.predict"]  # from cvampose.run.folder import ...
    assert "cvampose.eval.context" in graph["cvampose.eval.paper"]
    assert "cvampose.inference.predict" in graph["cvampose"]  # a function-local import counts too


def test_circles_are_found():
    graph = {"a": {"b": 1}, "b": {"c": 2}, "c": {"a": 3}, "d": {"a": 4}}
    assert circles(graph) == [["a", "b", "c"]]


def test_no_import_circles():
    graph = import_graph()
    groups = circles(graph)
    lines = []
    for group in groups:
        lines.append("circle: " + " ↔ ".join(group))
        lines += [f"    {a} (line {ln}) imports {b}" for a in group for b, ln in graph[a].items() if b in group]
    assert not groups, "\n".join(lines)


# The command line and the shared plumbing; everything else lives in a room (a subpackage: bop, render, synth,
# data, models, run, train, eval, baselines, inference, demo, refine, commands, recipes).
ROOT_MODULES = {"__init__", "__main__", "cli", "version", "errors", "fileio", "settings", "settings_cli", "checks",
                "devices", "threads", "hardware", "workers", "interrupts", "forkserver_preload"}


def test_the_package_root_holds_only_the_cli_and_the_plumbing():
    loose = {p.stem for p in PACKAGE.glob("*.py")} - ROOT_MODULES
    assert not loose, f"modules at the package root that belong in a room: {sorted(loose)}"
    rooms = [p for p in PACKAGE.iterdir() if p.is_dir() and p.name != "__pycache__"]
    assert {"inference", "demo", "run"} <= {p.name for p in rooms}
    assert all((p / "__init__.py").is_file() for p in rooms), "every room is a package"
