"""The documentation stays true to the repository.

- No absolute path of any machine (a scratch folder, a home directory) in the text files of README.md,
  docs/, src/ and benchmarks/: commands and figures name repository-relative paths or placeholders
  (DATA, STORE, RUN, demo_out).
- README.md stays a user's page: at most 300 lines, the two Quick-start commands exactly as `.ci/run` runs
  them, a Python snippet whose imports exist, no narrative of how the work went.
- docs/ARCHITECTURE.md names every module of the package; the repository files the docs cite exist; the
  experiment notes are dated.
"""

from __future__ import annotations

import ast
import importlib
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "cvampose"
README = ROOT / "README.md"
ARCHITECTURE = ROOT / "docs" / "ARCHITECTURE.md"
EXPERIMENTS = ROOT / "docs" / "experiments"
CHECKED_TREES = ("README.md", "docs", "src", "benchmarks")

# The start of an absolute path on some machine: scratch and home folders (POSIX) or a drive (Windows).
# System interfaces such as /proc/cpuinfo or /dev/null are not machine-specific and are not matched.
ABSOLUTE_PATH = re.compile(
    r"(?<![\w.~-])(?:/tmp/|/var/tmp/|/work/|/root/|/home/|/Users/|/mnt/|/scratch/)"
    r"|(?<![\w])[A-Za-z]:\\{1,2}[\w.$-]"
)

# Generic examples that may stay, each as (repository path, the exact text) with the reason. Every entry is
# a throwaway output folder in a usage example (`--help` epilog or docstring) of a benchmark script: /tmp
# exists on every POSIX machine and the example names no file of any particular machine, unlike a path of
# a folder where an experiment ran. Only these exact occurrences are allowed; a relative name would be
# better still, and then its entry can go.
ALLOWED_EXAMPLES: dict[tuple[str, str], str] = {
    ("benchmarks/accuracy_budget.py", "--out /tmp/budget"): "usage example: throwaway output folder",
    ("benchmarks/oracle_ar.py", "--out /tmp/oracle"): "usage example: throwaway output folder",
    ("benchmarks/unseen_dataset.py", "--out /tmp/unseen"): "usage example: throwaway output folder",
}

# Narrative of how the work went, which a user's page must not carry.
NARRATIVE = re.compile(
    r"\bthis round\b|\bthis session\b|\bprevious round\b|\bearlier round\b|\bthe issue's goal\b|\bwe tried\b",
    re.IGNORECASE,
)

QUICK_START = (
    'python3 -m venv .venv && . .venv/bin/activate && pip install -e ".[test]" && cvampose demo --out demo_out',
    "python -m pytest -q",
)


def _git_files(*extra: str) -> list[str]:
    out = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z", *extra, "--", *CHECKED_TREES],
                         check=True, capture_output=True).stdout
    return [name for name in out.decode("utf-8", "surrogateescape").split("\0") if name]


def _checked_files() -> list[Path]:
    """Tracked files plus untracked, non-ignored ones (not yet committed work counts too); a tracked file
    deleted from the working tree is gone."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout: the tracked files are unknown")
    names = set(_git_files()) | set(_git_files("--others", "--exclude-standard"))
    return sorted(ROOT / n for n in names if (ROOT / n).is_file())


def _text(path: Path) -> str | None:
    data = path.read_bytes()
    if b"\0" in data:
        return None  # binary (PNG, ...)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def _markdown_files() -> list[Path]:
    return [README, *sorted((ROOT / "docs").rglob("*.md"))]


def _without_fences(text: str) -> str:
    return re.sub(r"^```.*?^```", "", text, flags=re.DOTALL | re.MULTILINE)


# ---------------------------------------------------------------------------------------- machine paths
def test_no_absolute_machine_path_in_text_files():
    found = []
    for path in _checked_files():
        text = _text(path)
        if text is None:
            continue
        rel = path.relative_to(ROOT).as_posix()
        allowed = [example for (file, example) in ALLOWED_EXAMPLES if file == rel]
        for lineno, line in enumerate(text.splitlines(), 1):
            for example in allowed:
                line = line.replace(example, "")
            for m in ABSOLUTE_PATH.finditer(line):
                found.append(f"{rel}:{lineno}: {line.strip()[:120]!r} ({m.group(0)!r})")
    assert not found, "absolute machine paths (use repository-relative paths or placeholders):\n" + "\n".join(found)


@pytest.mark.parametrize("line, bad", [
    ("python benchmarks/oracle_ar.py /tmp/demo4/synlmo", True),
    ("cvampose demo --out /work/exp/r4/demo_after", True),
    ("see /home/alice/data and /root/x", True),
    ("C:\\Users\\me\\bop", True),
    ('"C:\\\\data\\\\lmo"', True),
    ("cvampose demo --out demo_out", False),
    ("reads /proc/cpuinfo and writes to /dev/null", False),
    ("https://example.org/home/page and RUN/home/x", False),
    ("ratio 1:\\n", False),
])
def test_absolute_path_pattern(line, bad):
    assert bool(ABSOLUTE_PATH.search(line)) is bad


def test_allowed_examples_are_generic():
    for (file, example), reason in ALLOWED_EXAMPLES.items():
        assert reason and ABSOLUTE_PATH.search(example), (file, example)
        assert example.count("/") == 2, f"{example!r}: only a one-level throwaway folder counts as generic"


# ---------------------------------------------------------------------------------------- README
def test_readme_at_most_300_lines():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= 300, f"README.md has {n} lines; move history to docs/experiments/, reasoning to docs/design.md"


def test_readme_quick_start_is_what_ci_runs():
    lines = README.read_text(encoding="utf-8").splitlines()
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    for command in QUICK_START:
        assert command in lines, f"the Quick start must show exactly: {command}"
    assert 'pip install -e ".[test]"' in ci and "python -m pytest -q" in ci


def test_no_narrative_in_readme_and_docs():
    found = []
    for path in _markdown_files():
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for m in NARRATIVE.finditer(line):
                found.append(f"{path.relative_to(ROOT).as_posix()}:{lineno}: {m.group(0)!r}")
    assert not found, "narrative of how the work went:\n" + "\n".join(found)


def test_readme_python_snippet_imports_exist():
    blocks = re.findall(r"^```python\n(.*?)^```", README.read_text(encoding="utf-8"), re.DOTALL | re.MULTILINE)
    assert blocks, "the README shows the Python API"
    for block in blocks:
        tree = ast.parse(block)  # it is valid Python
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                module = importlib.import_module(node.module)
                for alias in node.names:
                    assert hasattr(module, alias.name), f"README: {node.module} has no {alias.name}"
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    importlib.import_module(alias.name)


# ---------------------------------------------------------------------------------------- ARCHITECTURE
def _module_names() -> list[tuple[str, str]]:
    """(dotted name, repository path) of every .py file of the package."""
    mods = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent)
        parts = list(rel.with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods.append((".".join(parts), path.relative_to(ROOT).as_posix()))
    return mods


def _names_module(text: str, dotted: str, path: str) -> bool:
    """The module is named by its dotted name (not only as the prefix of a submodule's) or its path."""
    by_name = re.search(rf"(?<![\w.]){re.escape(dotted)}(?!\w|\.\w)", text)
    short = path.removeprefix("src/")
    by_path = re.search(rf"(?<![\w/])(?:src/)?{re.escape(short)}(?!\w)", text)
    return bool(by_name or by_path)


def test_architecture_names_every_module():
    text = ARCHITECTURE.read_text(encoding="utf-8")
    missing = [f"{dotted} ({path})" for dotted, path in _module_names() if not _names_module(text, dotted, path)]
    assert not missing, "docs/ARCHITECTURE.md does not name these modules (add each with its one job):\n" + \
        "\n".join(missing)


def test_module_naming_rule():
    assert _names_module("`cvampose.eval.vis`", "cvampose.eval.vis", "src/cvampose/eval/vis.py")
    assert _names_module("see src/cvampose/eval/vis.py.", "cvampose.eval.vis", "src/cvampose/eval/vis.py")
    assert not _names_module("`cvampose.eval.visual`", "cvampose.eval.vis", "src/cvampose/eval/vis.py")
    assert not _names_module("`cvampose.eval.vis.render`", "cvampose.eval", "src/cvampose/eval/__init__.py")
    assert _names_module("`cvampose.eval` (package)", "cvampose.eval", "src/cvampose/eval/__init__.py")


# ---------------------------------------------------------------------------------------- cited files
REPO_PATH = re.compile(r"^(?:docs|src|tests|benchmarks|\.ci)/[\w./-]+$")
NOTE_NAME = re.compile(r"^\d{4}-\d{2}-\d{2}-[a-z0-9-]+\.(?:md|json|png)$")
# Upper-case words that stand for a name the reader chooses (`src/cvampose/recipes/NAME.yaml`).
PLACEHOLDERS = {"NAME", "DATA", "DATASET", "STORE", "RUN", "DIR", "FILE", "OUT", "SPLIT", "METHOD", "SCENE"}


def test_cited_repository_files_exist():
    """Every inline `path` of a Markdown page that is a repository path (or an experiment note's name)
    exists, so no page points to a file that is not there."""
    missing = []
    for page in _markdown_files():
        for span in re.findall(r"`([^`\s]+)`", _without_fences(page.read_text(encoding="utf-8"))):
            span = span.rstrip(".,;:")
            if set(re.split(r"[/._-]", span)) & PLACEHOLDERS:
                continue
            if REPO_PATH.match(span):
                target = ROOT / span
            elif NOTE_NAME.match(span):
                target = EXPERIMENTS / span
            else:
                continue
            if not target.exists():
                missing.append(f"{page.relative_to(ROOT).as_posix()}: {span}")
    assert not missing, "cited files that do not exist:\n" + "\n".join(missing)


def test_experiment_notes_are_dated():
    names = [p.name for p in EXPERIMENTS.iterdir() if p.name != "README.md"]
    assert names, "docs/experiments/ holds the dated notes"
    bad = [n for n in names if not NOTE_NAME.match(n)]
    assert not bad, f"experiment files must be named YYYY-MM-DD-topic.md (.json, .png beside a note): {bad}"
    for note in EXPERIMENTS.glob("*.md"):
        if note.name == "README.md":
            continue
        text = note.read_text(encoding="utf-8")
        for part in ("**Question.**", "**CPU.**", "**Commands", "**Figures", "**Conclusion.**"):
            assert part in text, f"{note.name}: no {part} section"
