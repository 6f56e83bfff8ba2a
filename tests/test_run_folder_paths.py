"""One module opens run folders: nothing in ``src/cvampose`` but :mod:`cvampose.run.folder` builds a path inside
one (issue 31).

Walks every module with :mod:`ast` and flags, with ``file:line``, each expression that makes a path into a run
folder:

* ``X / NAME``, ``X.joinpath(NAME)`` or ``os.path.join(X, NAME)`` where NAME is one of the run folder's own
  entries (``config.json``, ``cvae``, ``latents``, ``heads``, ``export``, ``results``, ``eval``, ``report``, the
  checkpoint files) or an f-string naming a ``.safetensors`` / ``.onnx`` file;
* any such join (and ``Path(X)``-wrapped ones) whose left side is a run folder by its name: a variable or
  attribute ``run``, ``run_dir``, ``run_folder``, ``run_root`` (``run / heads``, ``Path(args.run) / args.heads``),
  a run folder's ``.folder``, or a path ending in ``/ "run"`` (the demo's run: ``out / "run" / "heads"``);
* an f-string that writes ``{run_dir}/...``.

The walk is tested on snippets it must flag and must pass, and on :mod:`cvampose.run.folder` itself, where
the paths are built (so a walk that sees nothing cannot pass).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "cvampose"
RUN_MODULE = PACKAGE / "run" / "folder.py"

RUN_ENTRIES = {"config.json", "cvae", "latents", "heads", "export", "results", "eval", "report",
               "model.safetensors", "last.safetensors", "state.safetensors", "state.json", "metrics.csv"}
RUN_NAMES = {"run", "run_dir", "run_folder", "run_root"}
FILE_SUFFIXES = (".safetensors", ".onnx")


def _is_run(node: ast.AST) -> bool:
    """Whether an expression is a run folder by its name (module docstring)."""
    if isinstance(node, ast.Name):
        return node.id in RUN_NAMES
    if isinstance(node, ast.Attribute):  # args.run, self.run_dir, run.folder
        return node.attr in RUN_NAMES or (node.attr == "folder" and _is_run(node.value))
    if isinstance(node, ast.Call) and node.args and isinstance(node.func, ast.Name) \
            and node.func.id in ("Path", "PurePath", "str", "fspath"):
        return _is_run(node.args[0])
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):  # out / "run"
        return (isinstance(node.right, ast.Constant) and node.right.value == "run") or _is_run(node.left)
    return False


def _is_entry(node: ast.AST) -> bool:
    """Whether a path part is one of a run folder's own entries (module docstring)."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value.strip("/") in RUN_ENTRIES
    if isinstance(node, ast.JoinedStr) and node.values:
        last = node.values[-1]
        return isinstance(last, ast.Constant) and str(last.value).endswith(FILE_SUFFIXES)
    return False


def _joins(tree: ast.AST):
    """(node, left side, parts) of every path join: ``a / b``, ``a.joinpath(b, ...)``, ``os.path.join(a, b, ...)``."""
    for node in ast.walk(tree):
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
            yield node, node.left, [node.right]
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            if node.func.attr == "joinpath":
                yield node, node.func.value, list(node.args)
            elif node.func.attr == "join" and ast.unparse(node.func.value) == "os.path" and node.args:
                yield node, node.args[0], list(node.args[1:])


def _fstring_paths(tree: ast.AST):
    """Every f-string part ``{run...}/`` (a run folder's path written as text)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.JoinedStr):
            for a, b in zip(node.values, node.values[1:]):
                if isinstance(a, ast.FormattedValue) and _is_run(a.value) and isinstance(b, ast.Constant) \
                        and str(b.value).startswith("/"):
                    yield node


def run_paths(source: str) -> list[tuple[int, str]]:
    """(line, expression) of every path into a run folder that ``source`` builds."""
    tree = ast.parse(source)
    found = {(n.lineno, ast.unparse(n)) for n, left, parts in _joins(tree) if _is_run(left) or any(map(_is_entry, parts))}
    found |= {(n.lineno, ast.unparse(n)) for n in _fstring_paths(tree)}
    return sorted(found)


@pytest.mark.parametrize("source", [
    'run_dir / "config.json"',
    'Path(run_dir) / "cvae" / "model.safetensors"',
    'run / heads',
    'run / name / "x.json"',
    'Path(args.run) / args.heads',
    'self.run_dir / "anything"',
    'run.folder / "notes.txt"',
    'out / "run" / "heads" / "config.json"',
    'root / "results" / f"{slug}.csv"',
    'demo_dir / "ablations" / "eval"',
    'folder / "latents" / f"{split}.safetensors"',
    'x / f"{heads}.onnx"',
    'out_dir / "state.safetensors"',
    'Path(r).joinpath("export")',
    'os.path.join(run_dir, "latents")',
    'f"exported from other weights than {run_dir}/{heads}"',
])
def test_the_walk_flags_a_path_into_a_run_folder(source):
    assert run_paths(source), source


@pytest.mark.parametrize("source", [
    'store_root / split / "manifest.json"',
    'run.resolve_store(store) / split / "manifest.json"',
    'out / "run"',
    'out / "summary.json"',
    'dataset / "detections" / "synth-detector_test.json"',
    'run.heads_dir(name)',
    'f"rerun `cvampose train cvae --out {run_dir} --resume`"',
    'Path(args.out)',
])
def test_the_walk_passes_other_paths(source):
    assert not run_paths(source), source


def test_the_walk_sees_the_run_module():
    """Where the paths are built, the walk finds them: a pattern that matches nothing would pass vacuously."""
    found = run_paths(RUN_MODULE.read_text(encoding="utf-8"))
    assert len(found) >= 10, found
    built = " ".join(expr for _, expr in found)
    for name in ("config.json", "cvae", "latents", "export", "results", "eval", "report", "model.safetensors"):
        assert f"'{name}'" in built, name


def test_only_the_run_module_builds_paths_into_a_run_folder():
    files = sorted(p for p in PACKAGE.rglob("*.py") if p != RUN_MODULE)
    assert len(files) > 50  # the walk sees the package
    found = [f"{path.relative_to(PACKAGE.parent).as_posix()}:{line}: {expr}"
             for path in files for line, expr in run_paths(path.read_text(encoding="utf-8"))]
    assert not found, ("paths into a run folder built outside cvampose.run.folder (ask its Run for them):\n"
                       + "\n".join(found))
