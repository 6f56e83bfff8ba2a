"""Every function-local import says why it is local (issue 21).

A function-local ``import`` / ``from ... import`` is kept only where it saves real start-up time (torch in a
command that may not need it, OpenCV in a module that most callers use without images) or where the module
cannot be imported everywhere; each one carries a one-line reason. Walks every module of ``src/cvampose``
with :mod:`ast` and fails, naming ``file:line``, on a function-local import

* without a comment: a trailing one on the import's own lines, or a comment line directly above it within
  its block of consecutive imports (one comment may cover the block); a bare ``# noqa`` / ``# type:
  ignore`` / ``# pragma: no cover`` is no reason;
* of a module the file already imports at its top: that saves nothing.
"""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "cvampose"

# Files exempt from the check while they are reworked (none today: every module is checked).
AUDITED_SEPARATELY: set[str] = set()

# Comment directives that are not a reason on their own.
_DIRECTIVES = re.compile(r"noqa(:\s*[A-Z]+[0-9]+(\s*,\s*[A-Z]+[0-9]+)*)?|type:\s*ignore(\[[^\]]*\])?"
                         r"|pragma:\s*no\s*cover|isort:\s*skip|fmt:\s*(skip|off|on)")

_IMPORTS = (ast.Import, ast.ImportFrom)
_FUNCTIONS = (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)


def _comments(source: str) -> dict[int, bool]:
    """Line → whether the line is a comment line (True) or has a trailing comment (False); only comments
    that say something beyond a lint directive."""
    out: dict[int, bool] = {}
    lines = source.splitlines()
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type != tokenize.COMMENT:
            continue
        text = _DIRECTIVES.sub("", tok.string.lstrip("#"))
        if not re.search(r"[A-Za-z]{2}", text):
            continue
        row, col = tok.start
        own_line = lines[row - 1][:col].strip() == ""
        out[row] = out.get(row, False) or own_line
    return out


def _module_name(node: ast.Import | ast.ImportFrom, alias: ast.alias, package: list[str]) -> str:
    """The module an import statement's name loads (``from cvampose import checks`` → ``cvampose.checks``)."""
    if isinstance(node, ast.Import):
        return alias.name
    base = package[: len(package) - (node.level - 1)] if node.level else []
    module = ".".join(base + ([node.module] if node.module else []))
    sub = f"{module}.{alias.name}"
    parts = sub.split(".")
    if parts[0] == "cvampose":
        path = PACKAGE.parent.joinpath(*parts)
        if path.with_suffix(".py").is_file() or (path / "__init__.py").is_file():
            return sub
    return module


def _blocks(tree: ast.AST):
    """Each run of consecutive import statements in a function body (any depth), as a list."""
    def visit(node: ast.AST, in_function: bool):
        local = in_function or isinstance(node, _FUNCTIONS)
        if local:
            for field in ("body", "orelse", "finalbody"):
                stmts = getattr(node, field, None)
                if not isinstance(stmts, list):
                    continue
                run: list[ast.stmt] = []
                for stmt in stmts + [None]:
                    if isinstance(stmt, _IMPORTS):
                        run.append(stmt)
                    elif run:
                        yield run
                        run = []
        for child in ast.iter_child_nodes(node):
            yield from visit(child, local)

    yield from visit(tree, False)


def _top_level_modules(tree: ast.Module, package: list[str]) -> set[str]:
    """Modules imported when the module itself is (module level, ``if``/``try`` included, not
    ``if TYPE_CHECKING:``)."""
    found: set[str] = set()

    def visit(stmts: list[ast.stmt]) -> None:
        for stmt in stmts:
            if isinstance(stmt, _IMPORTS):
                found.update(_module_name(stmt, a, package) for a in stmt.names)
            elif isinstance(stmt, ast.If) and "TYPE_CHECKING" not in ast.unparse(stmt.test):
                visit(stmt.body)
                visit(stmt.orelse)
            elif isinstance(stmt, ast.Try):
                for part in (stmt.body, stmt.orelse, stmt.finalbody, *(h.body for h in stmt.handlers)):
                    visit(part)

    visit(tree.body)
    return found


def local_import_problems(source: str, name: str = "<string>", package: str = "cvampose") -> list[str]:
    """``name:line: why`` for every function-local import of ``source`` without a reason, or of a module
    the source imports at its top anyway. ``package``: the dotted package the source lives in."""
    tree = ast.parse(source, name)
    comments = _comments(source)
    pkg = package.split(".")
    top = _top_level_modules(tree, pkg)
    problems = []
    for block in _blocks(tree):
        above = block[0].lineno - 1  # the line directly above the block
        for stmt in block:
            trailing = any(ln in comments for ln in range(stmt.lineno, stmt.end_lineno + 1))
            commented_above = any(comments.get(ln) for ln in range(above, stmt.lineno))
            if not (trailing or commented_above):
                problems.append(f"{name}:{stmt.lineno}: function-local import without a one-line reason "
                                f"(a comment on it or directly above it): {ast.unparse(stmt)}")
            again = sorted({_module_name(stmt, a, pkg) for a in stmt.names} & top)
            if again:
                problems.append(f"{name}:{stmt.lineno}: function-local import of {', '.join(again)}, which the "
                                f"module imports at its top anyway: {ast.unparse(stmt)}")
    return problems


def _package_of(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1])


def test_the_checker_finds_an_import_without_a_reason():
    source = (
        "import os\n"
        "\n"
        "def ok():\n"
        "    # local: torch loads only when a model is built\n"
        "    import torch\n"
        "    from cvampose.models import cvae\n"
        "\n"
        "    import cv2  # local: OpenCV is slow to import\n"
        "    return torch, cvae, cv2\n"
        "\n"
        "def bad():\n"
        "    x = 1\n"
        "    import torch\n"
        "    import scipy  # noqa: F401\n"
        "    # a comment further up does not cover an import after other code\n"
        "    y = 2\n"
        "    import cv2\n"
        "    return x, y, torch, cv2\n"
        "\n"
        "def again():\n"
        "    import os  # local: needed here\n"
        "    return os\n"
    )
    problems = local_import_problems(source, "m.py")
    assert [p.split(": ")[0] for p in problems] == ["m.py:13", "m.py:14", "m.py:17", "m.py:21"], problems
    assert "imports at its top anyway" in problems[-1]


def test_the_allow_list_names_existing_files():
    missing = sorted(f for f in AUDITED_SEPARATELY if not (PACKAGE / f).is_file())
    assert not missing, f"not in src/cvampose any more, drop from AUDITED_SEPARATELY: {missing}"


def test_every_local_import_has_a_reason():
    problems = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).as_posix()
        if rel in AUDITED_SEPARATELY:
            continue
        problems += local_import_problems(path.read_text(encoding="utf-8"), f"src/cvampose/{rel}", _package_of(path))
    assert not problems, "\n".join(problems)
