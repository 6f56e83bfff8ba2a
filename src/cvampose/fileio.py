"""Atomic file writes: write to a temporary file in the same folder, then rename over the target.

A killed run therefore never leaves a file that looks complete.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import inspect
import json
import os
import shutil
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from cvampose.errors import CvamInputError

_DISK_FULL = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC), errno.EFBIG}


def write_error(path: str | os.PathLike, exc: BaseException) -> CvamInputError:
    """The one-line error of a failed write of ``path`` (full disk, quota, read-only file system, permission
    changed mid-run): a CvamInputError naming the file being written (the CLI: one line, exit 2)."""
    code = getattr(exc, "errno", None)
    if code in _DISK_FULL or "No space left" in str(exc) or "os error 28" in str(exc):
        reason = "no space left on the device (the disk is full; free space and run the command again)"
    elif code == errno.EROFS:
        reason = "the file system is read-only"
    elif code in (errno.EACCES, errno.EPERM):
        reason = "permission denied"
    else:
        reason = getattr(exc, "strerror", None) or (str(exc).splitlines() or [type(exc).__name__])[0]
        with contextlib.suppress(OSError):
            if shutil.disk_usage(_existing_folder(Path(path))).free < 1 << 20:
                reason += " (the disk is full)"
    return CvamInputError(path, None, f"cannot write it: {reason}")


def _existing_folder(path: Path) -> Path:
    p = path.absolute().parent
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix, so cv2 picks the format); rename on success.

    A write that fails for want of space (or any OSError of the temporary file or the rename) removes the
    temporary file and becomes one :func:`write_error` naming ``path``: nothing is left that looks complete.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise write_error(path, exc) from None
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:
        if exc.filename is not None and os.fspath(exc.filename) not in (str(tmp), str(path)):
            raise  # an error of another file (an input read inside the block): not this write's
        raise write_error(path, exc) from None
    finally:
        with contextlib.suppress(OSError):
            if tmp.exists() or tmp.is_symlink():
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
    write_text(path, json_text(obj, indent))


def json_text(obj: Any, indent: int | None = 2) -> str:
    """The text :func:`write_json` writes."""
    return json.dumps(obj, indent=indent, default=_json_default) + "\n"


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


# ----------------------------------------------------------------------------------------------------------
# Writer locks: one writer per store / run folder, readers beside it.

@contextlib.contextmanager
def folder_lock(folder: str | os.PathLike, busy: str, shared: bool = False) -> Iterator[None]:
    """Hold a lock on ``FOLDER/.lock`` (made if needed): exclusive for the one writer, ``shared`` for readers
    that must not see the folder rewritten under them. Taken at once or refused: a CvamInputError naming the
    folder with ``busy`` as its problem (no waiting). Released when the block ends (or the process dies)."""
    import fcntl  # local: POSIX only; fileio stays importable where fcntl is missing

    root = Path(folder)
    made = not root.exists()
    try:
        root.mkdir(parents=True, exist_ok=True)
        f = open(root / ".lock", "a+")
    except OSError as exc:
        raise write_error(root / ".lock", exc) from None
    try:
        with f:
            try:
                fcntl.flock(f.fileno(), (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
            except BlockingIOError:
                made = False
                raise CvamInputError(root, None, busy) from None
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)
    finally:
        if made:  # a folder made only to hold the lock of a command that wrote nothing: leave no trace
            with contextlib.suppress(OSError):
                if [p.name for p in root.iterdir()] == [".lock"]:
                    (root / ".lock").unlink()
                    root.rmdir()


def run_lock(run_dir: str | os.PathLike, command: str) -> contextlib.AbstractContextManager:
    """The writer lock of a run folder (``train cvae``, ``train heads``): a second trainer of the same folder
    is refused at once instead of silently replacing the first one's work."""
    return folder_lock(run_dir, f"another `cvampose {command}` (or another training) is writing this run "
                                "folder; wait for it to finish or choose another folder")


def main_process() -> bool:
    """True outside torchrun and on its rank 0 (the rank that writes a run's files and holds its lock)."""
    try:
        return int(os.environ.get("RANK", "0")) == 0
    except ValueError:
        return True


def holds_run_lock(command: str, run_arg: str, store_arg: str | None = None):
    """Decorator: the function (``train_cvae``, ``train_heads``) holds :func:`run_lock` on its argument
    ``run_arg`` while it runs (rank 0 only under torchrun) and, with ``store_arg``, a shared lock on that
    crop store, so that ``preprocess`` cannot rebuild the store while the training reads it."""
    def decorate(fn):
        sig = inspect.signature(fn)

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            if not main_process():
                return fn(*args, **kwargs)
            bound = sig.bind_partial(*args, **kwargs)
            with contextlib.ExitStack() as stack:
                run = bound.arguments.get(run_arg)
                if run is not None:
                    stack.enter_context(run_lock(run, command))
                store = bound.arguments.get(store_arg) if store_arg else None
                if store is not None and Path(store).is_dir():
                    stack.enter_context(folder_lock(store, f"`cvampose preprocess` is rewriting this store; wait "
                                                           f"for it to finish before `cvampose {command}`",
                                                    shared=True))
                return fn(*args, **kwargs)
        return wrapper
    return decorate
