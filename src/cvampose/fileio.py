"""Atomic file writes: write to a temporary file in the same folder, then rename over the target.

A killed run therefore never leaves a file that looks complete.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from cvampose.errors import CvamInputError


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix, so cv2 picks the format); rename on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> None:
    """Write ``obj`` as JSON to ``path`` atomically (numpy scalars and arrays are converted)."""
    write_text(path, json.dumps(obj, indent=indent, default=_json_default) + "\n")


def save_npy(path: str | os.PathLike, array: np.ndarray) -> None:
    """Save ``array`` as .npy atomically."""
    with atomic_path(path) as tmp:
        np.save(tmp, array, allow_pickle=False)


MAX_JSON_BYTES = 2_000_000_000
"""Largest JSON file read (a bound on what an input can make us allocate)."""


def read_user_text(path: Path, what: str, max_bytes: int = MAX_JSON_BYTES) -> str:
    """The UTF-8 text of a user's file; missing, a folder, unreadable, too large or not UTF-8 is a
    CvamInputError naming the file (``what`` says what was expected, e.g. "a results CSV")."""
    try:
        if path.stat().st_size > max_bytes:
            raise CvamInputError(path, None, f"larger than {max_bytes} bytes; not {what} of this format")
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CvamInputError(path, None, "file not found") from None
    except (IsADirectoryError, NotADirectoryError):
        raise CvamInputError(path, None, f"is a folder (or under a file), expected {what}") from None
    except PermissionError:
        raise CvamInputError(path, None, "cannot read it (permission denied)") from None
    except UnicodeDecodeError as exc:
        raise CvamInputError(path, None, f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None


def read_json(path: str | os.PathLike, kind: type | None = dict) -> Any:
    """The one JSON reader: parse a file; a missing file, a folder, unreadable or too large, non-UTF-8
    bytes, bad syntax (with its position), nesting too deep, a number too long to convert or, with
    ``kind`` (default dict; None: anything), a top level of another type is a CvamInputError."""
    path = Path(path)
    text = read_user_text(path, "a JSON file", MAX_JSON_BYTES)
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CvamInputError(path, f"line {exc.lineno} column {exc.colno}", f"invalid JSON: {exc.msg}") from None
    except RecursionError:
        raise CvamInputError(path, None, "invalid JSON: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer literal longer than Python's 4,300-digit conversion limit
        raise CvamInputError(path, None, f"invalid JSON: {str(exc).splitlines()[0][:120]}") from None
    if kind is not None and not isinstance(obj, kind):
        want = "object" if kind is dict else ("array" if kind is list else kind.__name__)
        raise CvamInputError(path, None, f"expected a JSON {want}, got {type(obj).__name__}")
    return obj


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
