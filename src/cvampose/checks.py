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


def check_output_file(path: PathLike, flag: str, inputs: Iterable[PathLike | None] = ()) -> Path:
    """Refuse, before any work, an output file that cannot be written: an existing folder, a parent that is
    a file or not writable, or a path inside one of the ``inputs`` folders (never write into a dataset)."""
    path = Path(path)
    if path.is_dir():
        raise CvamInputError(path, flag, "is a folder, expected a file path")
    if path.exists() and not os.access(path, os.W_OK):
        raise CvamInputError(path, flag, "exists and is not writable")
    _check_writable_parent(path, flag)
    root = _inside(path, inputs)
    if root is not None:
        raise CvamInputError(path, flag, f"is inside the input folder {root}; write outputs elsewhere")
    return path


def check_output_dir(path: PathLike, flag: str, inputs: Iterable[PathLike | None] = ()) -> Path:
    """Refuse, before any work, an output folder that cannot be made or written: an existing file, a parent
    that is a file, no write permission, or a folder inside (or equal to) one of the ``inputs``."""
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
    return path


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
    import torch

    for name, t in tensors.items():
        if isinstance(t, torch.Tensor) and t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise CvamInputError(path, name, "holds NaN or infinite values (a diverged or corrupted training?)")


def finite_number(value: Any, flag: str, *, low: float | None = None, high: float | None = None,
                  low_open: bool = False, allow_none: bool = False) -> None:
    """Refuse a flag value that is not a finite number in [low, high] (``low_open``: (low, high])."""
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CvamInputError(None, flag, f"must be a finite number, got {value!r}")
    if low is not None and (value < low or (low_open and value == low)):
        raise CvamInputError(None, flag, f"must be {'>' if low_open else '>='} {low:g}, got {value!r}")
    if high is not None and value > high:
        raise CvamInputError(None, flag, f"must be <= {high:g}, got {value!r}")


def integer(value: Any, flag: str, *, low: int | None = None, allow_none: bool = False) -> None:
    """Refuse a flag value that is not an integer >= ``low``."""
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, int):
        raise CvamInputError(None, flag, f"must be an integer, got {value!r}")
    if low is not None and value < low:
        raise CvamInputError(None, flag, f"must be >= {low}, got {value}")


def device_name(value: Any, flag: str = "--device") -> None:
    """Refuse a device that is not ``cpu``, ``cuda`` or ``cuda:N`` (None = automatic)."""
    if value is None:
        return
    ok = isinstance(value, str) and (value in ("cpu", "cuda") or (value.startswith("cuda:") and value[5:].isdigit()))
    if not ok:
        raise CvamInputError(None, flag, f"must be cpu, cuda or cuda:N, got {value!r}")
