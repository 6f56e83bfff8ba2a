"""Checks of user input shared by every stage: rotations, intrinsics, output paths, finite weights.

Each check raises :class:`~cvampose.errors.CvamInputError` naming the file and the field, so a command
prints one line and exits with code 2 before any work is done or anything is written.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from cvampose.errors import CvamInputError
from cvampose.fileio import read_json

PathLike = str | os.PathLike

ROTATION_TOL = 0.05
"""Largest ‖RᵀR − I‖ (Frobenius) and |det R − 1| accepted as a rotation. Published BOP results files store
float32 rotations printed with few digits (‖RᵀR − I‖ up to ~1e-2); a reflection (det −1), a scaled or an
all-zero matrix is far outside (≥ 1.7)."""


def rotation_problem(R: Any, tol: float = ROTATION_TOL) -> str | None:
    """Why ``R`` is not a 3×3 rotation within ``tol`` (None if it is one)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        return f"expected a 3x3 matrix, got shape {R.shape}"
    if not np.all(np.isfinite(R)):
        return "not finite"
    ortho = float(np.linalg.norm(R.T @ R - np.eye(3)))
    det = float(np.linalg.det(R))
    if ortho > tol or abs(det - 1.0) > tol:
        return f"not a rotation (|R^T R - I| = {ortho:.3g}, det = {det:.3g}; tolerance {tol})"
    return None


def check_rotation(R: Any, path: PathLike | None, field: str, tol: float = ROTATION_TOL) -> np.ndarray:
    """``R`` as a float64 (3, 3) array, or a CvamInputError naming ``field`` if it is not a rotation."""
    problem = rotation_problem(R, tol)
    if problem:
        raise CvamInputError(path, field, problem)
    return np.asarray(R, dtype=np.float64)


def intrinsics_problem(K: Any) -> str | None:
    """Why ``K`` is not a pinhole intrinsic matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] (None if it is)."""
    if numbers_problem(K) is not None:  # strings are refused, not converted (numbers_problem)
        return "expected a 3x3 matrix of numbers"
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        return "expected a 3x3 matrix of numbers"
    if K.shape != (3, 3):
        return f"expected a 3x3 matrix, got shape {K.shape}"
    if not np.all(np.isfinite(K)):
        return "not finite"
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        return f"focal lengths must be positive, got fx={K[0, 0]:g}, fy={K[1, 1]:g}"
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or abs(K[2, 2] - 1.0) > 1e-6:
        return "the last row must be [0, 0, 1] and K[1, 0] must be 0"
    return None


def check_intrinsics(K: Any, path: PathLike | None, field: str) -> np.ndarray:
    """``K`` as a float64 (3, 3) array, or a CvamInputError naming ``field``."""
    problem = intrinsics_problem(K)
    if problem:
        raise CvamInputError(path, field, problem)
    return np.asarray(K, dtype=np.float64)


def _existing_ancestor(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _inside(path: Path, folders: Iterable[PathLike | None]) -> Path | None:
    target = path.resolve()
    for folder in folders:
        if folder is None:
            continue
        root = Path(folder).resolve()
        if target == root or root in target.parents:
            return root
    return None


def _check_writable_parent(path: Path, flag: str) -> None:
    anc = _existing_ancestor(path.parent if path.parent != path else path)
    if not anc.is_dir():
        raise CvamInputError(path, flag, f"cannot create it: {anc} is a file, not a folder")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise CvamInputError(path, flag, f"cannot write there: {anc} is not writable")


def _refuse_input(path: Path, flag: str, inputs: Iterable[PathLike | None], what: str = "",
                  shown: Path | None = None) -> None:
    """A CvamInputError (naming ``shown``, default ``path``) if ``path`` is one of the ``inputs`` (files or
    folders) or lies inside one."""
    root = _inside(path, inputs)
    if root is None:
        return
    if root == path.resolve():
        raise CvamInputError(shown or path, flag, f"{what}is an input of this command; write outputs elsewhere")
    raise CvamInputError(shown or path, flag, f"{what}is inside the input folder {root}; write outputs elsewhere")


def bop_dataset_holding(path: PathLike) -> Path | None:
    """The BOP dataset folder that ``path`` is or lies inside (a folder with a ``camera*.json`` file and a
    ``models/`` or ``models_eval/`` folder), or None."""
    target = Path(path).resolve()
    for folder in (target, *target.parents):
        if ((folder / "models").is_dir() or (folder / "models_eval").is_dir()) \
                and any(p.is_file() for p in folder.glob("camera*.json")):
            return folder
    return None


def _refuse_dataset(path: Path, flag: str, itself_ok: bool = False) -> None:
    """A CvamInputError if ``path`` is (unless ``itself_ok``) or lies inside a BOP dataset folder: no command
    writes into a dataset, its own input or another one."""
    root = bop_dataset_holding(path.parent if itself_ok else path)
    if root is None:
        return
    where = "is the BOP dataset folder" if root == path.resolve() else "is inside the BOP dataset"
    raise CvamInputError(path, flag, f"{where} {root}; write outputs elsewhere")


def check_output_file(path: PathLike, flag: str, inputs: Iterable[PathLike | None] = (),
                      companions: Iterable[PathLike] = (), own_dataset: PathLike | None = None) -> Path:
    """Refuse, before any work, an output file that cannot be written: an existing folder, a parent that is
    a file or not writable, or a path equal to one of the ``inputs`` (files or folders: the dataset, the run's
    own files, the store, the detections, targets or results the command reads) or inside one. Each of the
    ``companions`` (the files written beside it, e.g. the ``.json`` of an ``.onnx``) is held to the same rule.
    No output goes into a BOP dataset folder, except into ``own_dataset``, the one the command writes."""
    path = Path(path)
    inputs = [p for p in inputs if p is not None]
    if path.is_dir():
        raise CvamInputError(path, flag, "is a folder, expected a file path")
    if path.exists() and not os.access(path, os.W_OK):
        raise CvamInputError(path, flag, "exists and is not writable")
    _check_writable_parent(path, flag)
    _refuse_input(path, flag, inputs)
    if own_dataset is None or _inside(path, [own_dataset]) is None:
        _refuse_dataset(path, flag)
    for other in companions:
        other = Path(other)
        if other.is_dir():
            raise CvamInputError(path, flag, f"its companion file {other} would replace a folder")
        _refuse_input(other, flag, inputs, f"writes {other} beside it, which ", shown=path)
    return path


def check_output_dir(path: PathLike, flag: str, inputs: Iterable[PathLike | None] = (),
                     dataset: bool = False) -> Path:
    """Refuse, before any work, an output folder that cannot be made or written: an existing file, a parent
    that is a file, no write permission, a folder inside (or equal to) one of the ``inputs``, or one that is
    or lies inside a BOP dataset folder (``dataset``: the output is a dataset, so only inside one)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise CvamInputError(path, flag, "is a file, expected a folder")
    if path.is_dir():
        if not os.access(path, os.W_OK | os.X_OK):
            raise CvamInputError(path, flag, "folder is not writable")
    else:
        _check_writable_parent(path, flag)
    root = _inside(path, inputs)
    if root is not None:
        raise CvamInputError(path, flag, f"is inside the input folder {root}; write outputs elsewhere")
    _refuse_dataset(path, flag, itself_ok=dataset)
    return path


def store_inputs(store_dir: PathLike | None) -> list[Path]:
    """A crop store folder and the dataset folders its split manifests name (``source.dataset``)."""
    if store_dir is None:
        return []

    store = Path(store_dir)
    out = [store]
    for split in ("train", "val", "test"):
        try:
            source = read_json(store / split / "manifest.json").get("source")
        except (CvamInputError, OSError):
            continue
        if isinstance(source, dict) and isinstance(source.get("dataset"), str) and source["dataset"]:
            out.append(Path(source["dataset"]))
    return out


def check_input_file(path: PathLike, flag: str | None, what: str = "file") -> Path:
    """An existing regular file, else a CvamInputError (missing, or a folder)."""
    path = Path(path)
    if path.is_dir():
        raise CvamInputError(path, flag, f"is a folder, expected a {what}")
    if not path.is_file():
        raise CvamInputError(path, flag, f"{what} not found")
    return path


def check_finite_tensors(tensors: dict, path: PathLike) -> None:
    """Refuse a checkpoint or latent file holding NaN or infinite floating-point values (names the tensor)."""
    import torch  # local: torch, for checkpoint files only (the CLI's checks run without it)

    for name, t in tensors.items():
        if isinstance(t, torch.Tensor) and t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise CvamInputError(path, name, "holds NaN or infinite values (a diverged or corrupted training?)")


def is_integer(value: Any) -> bool:
    """The package's one rule for an integer of the Python API and the CLI: a Python or numpy integer, not a
    bool, a float or a string (``np.int64(3)`` yes, ``True``, ``3.0`` and ``"3"`` no)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def is_number(value: Any) -> bool:
    """The one rule for a number: a Python or numpy integer or float, not a bool or a string."""
    return is_integer(value) or isinstance(value, (float, np.floating))


def numbers_problem(values: Any, n: int | None = None) -> str | None:
    """Why ``values`` (a number, a nested sequence or an array) is not ``n`` numbers by :func:`is_number`'s
    rule (None if it is): strings, bools and other objects are refused, not converted (``["1", "2"]`` is not
    two numbers)."""
    count, stack = 0, [values]
    while stack:
        item = stack.pop()
        if isinstance(item, np.ndarray):
            if item.dtype.kind in "iuf":  # the dtype says numbers
                count += item.size
                continue
            if item.dtype.kind != "O":
                return f"expected numbers, got {'strings' if item.dtype.kind in 'SU' else item.dtype}"
            stack.extend(item.reshape(-1).tolist())
        elif isinstance(item, (list, tuple)):
            stack.extend(item)
        elif type(item) is float or type(item) is int or is_number(item):
            count += 1
        else:
            return f"expected numbers, got {type(item).__name__} {item!r:.20}"
    if n is not None and count != n:
        return f"expected {n} numbers, got {count}"
    return None


def finite_number(value: Any, flag: str, *, low: float | None = None, high: float | None = None,
                  low_open: bool = False, allow_none: bool = False) -> None:
    """Refuse a flag value that is not a finite number in [low, high] (``low_open``: (low, high])."""
    if value is None and allow_none:
        return
    if not is_number(value) or not math.isfinite(value):
        raise CvamInputError(None, flag, f"must be a finite number, got {value!r}")
    if low is not None and (value < low or (low_open and value == low)):
        raise CvamInputError(None, flag, f"must be {'>' if low_open else '>='} {low:g}, got {value!r}")
    if high is not None and value > high:
        raise CvamInputError(None, flag, f"must be <= {high:g}, got {value!r}")


def integer(value: Any, flag: str, *, low: int | None = None, high: int | None = None,
            allow_none: bool = False, why_high: str = "") -> int | None:
    """Refuse a flag value that is not an integer (:func:`is_integer`) in [``low``, ``high``] (``why_high``:
    what the upper bound is, for the message); returns it as a Python int."""
    if value is None and allow_none:
        return None
    if not is_integer(value):
        raise CvamInputError(None, flag, f"must be an integer, got {value!r}")
    if low is not None and value < low:
        raise CvamInputError(None, flag, f"must be >= {low}, got {value}")
    if high is not None and value > high:
        raise CvamInputError(None, flag, f"must be <= {high}{' (' + why_high + ')' if why_high else ''}, got {value}")
    return int(value)
