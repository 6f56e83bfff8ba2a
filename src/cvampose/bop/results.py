"""BOP19 results CSV: header ``scene_id,im_id,obj_id,score,R,t,time``; R = 9 numbers row-major and t = 3
numbers in mm, each separated by spaces; time = seconds per image (the same for every row of an image).

Floats are written with Python's shortest round-trip repr, so ``read_results_csv(write_results_csv(x))``
gives back every number bit for bit.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from cvampose import fileio
from cvampose.bop.records import PoseEstimate
from cvampose.checks import rotation_problem
from cvampose.errors import CvamInputError

PathLike = str | os.PathLike

HEADER = "scene_id,im_id,obj_id,score,R,t,time"
COLUMNS = HEADER.split(",")


def results_filename(method: str, dataset: str, split: str) -> str:
    """``METHOD_DATASET-SPLIT.csv``; BOP forbids ``_`` inside METHOD, so it is replaced by ``-``."""
    if not method or not dataset or not split:
        raise CvamInputError(None, "results file name", "method, dataset and split must be non-empty")
    check_results_dataset_name(dataset)
    return f"{method.replace('_', '-')}_{dataset}-{split}.csv"


def check_results_dataset_name(dataset: str, what: str = "dataset name", path: PathLike | None = None) -> str:
    """Refuse a dataset name the results-file convention cannot carry: ``_`` and ``-`` separate the parts of
    ``METHOD_DATASET-SPLIT.csv``, so ``my-data`` would be read back as dataset ``my``, split ``data``."""
    if "_" in dataset or "-" in dataset:
        plain = re.sub(r"[-_]+", "", dataset) or "data"
        raise CvamInputError(path, what, f"{dataset!r} cannot go into a results file name METHOD_DATASET-SPLIT.csv "
                             f"('_' and '-' separate its parts, so it would be read back as another dataset and "
                             f"split): pass --dataset-name without them (e.g. {plain})")
    return dataset


def check_results_name_matches(path: PathLike, folder_name: str) -> None:
    """Refuse a results file named ``METHOD_FOLDER-SPLIT.csv`` for a dataset folder whose name holds ``-`` or
    ``_``: the toolkit's reading of that name gives another dataset and split than the folder's."""
    parts = results_name_parts(path)
    if parts is None or parts.dataset == folder_name or ("_" not in folder_name and "-" not in folder_name):
        return
    if parts.result_name.startswith(f"{parts.method}_{folder_name}-"):
        check_results_dataset_name(folder_name, "dataset folder name", path)


def parse_results_filename(name: str) -> tuple[str, str, str]:
    """The inverse of :func:`results_filename`: ``(method, dataset, split)`` from ``METHOD_DATASET-SPLIT.csv``."""
    m = re.match(r"^([^_]+)_([^-_]+)-(.+)\.csv$", Path(name).name)
    if not m:
        raise CvamInputError(name, "file name", "expected METHOD_DATASET-SPLIT.csv")
    return m.group(1), m.group(2), m.group(3)


@dataclass(frozen=True)
class ResultsName:
    """The parts of a results file name as the BOP toolkit's ``parse_result_filename`` reads them:
    ``METHOD_DATASET-SPLIT[-SPLITTYPE][_ID].csv``."""

    result_name: str  # the name before the first dot: the toolkit's folder name for its scores
    method: str
    dataset: str
    split: str
    split_type: str | None

    @property
    def split_folder(self) -> str:
        """``SPLIT_SPLITTYPE`` (``test_primesense``) or ``SPLIT``; the dataset's default type is applied later."""
        return self.split if self.split_type is None else f"{self.split}_{self.split_type}"


def results_name_parts(path: PathLike) -> ResultsName | None:
    """The :class:`ResultsName` of a results file, or None where the name is not ``METHOD_DATASET-SPLIT...``."""
    result_name = Path(path).name.split(".")[0]
    parts = result_name.split("_")
    if len(parts) < 2:
        return None
    info = parts[1].split("-")
    if len(info) < 2 or not parts[0] or not info[0] or not info[1]:
        return None
    return ResultsName(result_name, parts[0], info[0], info[1], info[2] if len(info) > 2 and info[2] else None)


def _fmt(x: float) -> str:
    return repr(float(x))


def write_results_csv(path: PathLike, estimates: Sequence[PoseEstimate]) -> None:
    """Write a BOP19 results CSV (rows in the given order). Non-finite numbers are refused."""
    fileio.write_text(path, results_csv_text(estimates, path))


def results_csv_text(estimates: Sequence[PoseEstimate], path: PathLike | None = None) -> str:
    """The text of the BOP19 results CSV of ``estimates`` (``path`` names the file in errors)."""
    lines = [HEADER]
    for i, e in enumerate(estimates):
        R = np.asarray(e.R_m2c, dtype=np.float64).reshape(-1)
        t = np.asarray(e.t_m2c, dtype=np.float64).reshape(-1)
        if R.size != 9 or t.size != 3:
            raise CvamInputError(path, f"estimate {i}", f"R needs 9 numbers and t 3, got {R.size} and {t.size}")
        nums = [float(e.score), float(e.time), *R.tolist(), *t.tolist()]
        if not all(math.isfinite(v) for v in nums):
            raise CvamInputError(path, f"estimate {i}", "cannot write NaN or infinity (score, R, t or time)")
        lines.append(
            ",".join(
                [
                    str(int(e.scene_id)),
                    str(int(e.im_id)),
                    str(int(e.obj_id)),
                    _fmt(e.score),
                    " ".join(_fmt(v) for v in R),
                    " ".join(_fmt(v) for v in t),
                    _fmt(e.time),
                ]
            )
        )
    return "\n".join(lines) + "\n"


def _int(s: str, path: PathLike, line: int, col: str) -> int:
    try:
        return int(s.strip())
    except ValueError:
        raise CvamInputError(path, f"line {line}: {col}", f"expected an integer, got {s.strip()!r}") from None


def _nums(s: str, n: int, path: PathLike, line: int, col: str) -> list[float]:
    parts = s.split()
    if len(parts) != n:
        raise CvamInputError(path, f"line {line}: {col}", f"expected {n} numbers separated by spaces, got {len(parts)}")
    out = []
    for p in parts:
        try:
            v = float(p)
        except ValueError:
            raise CvamInputError(path, f"line {line}: {col}", f"expected a number, got {p!r}") from None
        if not math.isfinite(v):
            raise CvamInputError(path, f"line {line}: {col}", f"expected a finite number, got {p!r}")
        out.append(v)
    return out


def read_results_csv(path: PathLike) -> list[PoseEstimate]:
    """All rows of a BOP19 results CSV, in file order. A malformed row is a CvamInputError with its line number."""
    path = Path(path)
    text = fileio.read_user_text(path, "a results CSV")
    lines = text.splitlines()
    if not lines or [c.strip() for c in lines[0].split(",")] != COLUMNS:
        got = lines[0][:80] if lines else "an empty file"
        raise CvamInputError(path, "line 1: header", f"expected {HEADER!r}, got {got!r}")
    out = []
    for n, raw in enumerate(lines[1:], start=2):
        if not raw.strip():
            continue
        cols = raw.split(",")
        if len(cols) != len(COLUMNS):
            raise CvamInputError(path, f"line {n}", f"expected {len(COLUMNS)} columns ({HEADER}), got {len(cols)}")
        scene_id, im_id, obj_id = (_int(cols[k], path, n, COLUMNS[k]) for k in range(3))
        (score,) = _nums(cols[3], 1, path, n, "score")
        R = _nums(cols[4], 9, path, n, "R")
        problem = rotation_problem(np.array(R).reshape(3, 3))
        if problem:
            raise CvamInputError(path, f"line {n}: R", problem)
        t = _nums(cols[5], 3, path, n, "t")
        (time,) = _nums(cols[6], 1, path, n, "time")
        out.append(
            PoseEstimate(
                scene_id=scene_id,
                im_id=im_id,
                obj_id=obj_id,
                score=score,
                R_m2c=np.array(R, dtype=np.float64).reshape(3, 3),
                t_m2c=np.array(t, dtype=np.float64),
                time=time,
            )
        )
    return out
