"""The pose-hypotheses file of ``predict --hypotheses K``: the K most likely poses of every estimate.

``NAME_hypotheses.json`` beside the one-pose BOP CSV ``NAME.csv`` (which stays the default output):
``{"format": HYPOTHESES_FORMAT, "estimates": [{scene_id, im_id, obj_id, score, hypotheses: [{R (9 numbers,
row-major), t (3 numbers, mm), probability}]}]}``, one entry per CSV row in the CSV's order, most likely
hypothesis first. For symmetric and ambiguous objects and for a refiner downstream.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cvampose.errors import CvamInputError
from cvampose.fileio import read_json, write_json

HYPOTHESES_FORMAT = "cvampose pose hypotheses 1"


def hypotheses_path(csv_path: str | Path) -> Path:
    """Where ``predict --hypotheses K`` writes them: ``NAME_hypotheses.json`` beside ``NAME.csv``."""
    csv_path = Path(csv_path)
    return csv_path.with_name(csv_path.stem + "_hypotheses.json")


def estimate_key(e: Any) -> tuple[int, int, int, float]:
    """What identifies a results row across files: (scene_id, im_id, obj_id, score rounded to 1e-6)."""
    return int(e.scene_id), int(e.im_id), int(e.obj_id), round(float(e.score), 6)


def write_hypotheses(path: str | Path, estimates: Sequence[Any], hypotheses: Sequence[list[dict]]) -> None:
    """Write the hypotheses (per estimate ``[{R, t, probability}]``) of the PoseEstimate rows ``estimates``."""
    rows = [{"scene_id": int(e.scene_id), "im_id": int(e.im_id), "obj_id": int(e.obj_id), "score": float(e.score),
             "hypotheses": [{"R": np.asarray(h["R"], np.float64).reshape(9).tolist(),
                             "t": np.asarray(h["t"], np.float64).reshape(3).tolist(),
                             "probability": float(h["probability"])} for h in hyps]}
            for e, hyps in zip(estimates, hypotheses)]
    write_json(path, {"format": HYPOTHESES_FORMAT, "estimates": rows})


def read_hypotheses(path: str | Path) -> dict[tuple[int, int, int, float], list[dict]]:
    """The file as {:func:`estimate_key`: [{R (3,3), t (3,), probability}]}; a file of another kind, or rows
    that are not 9 + 3 numbers, is a CvamInputError naming the field."""
    data = read_json(path)
    if data.get("format") != HYPOTHESES_FORMAT or not isinstance(data.get("estimates"), list):
        raise CvamInputError(path, "format", f"not a `predict --hypotheses` file ({HYPOTHESES_FORMAT!r})")
    out = {}
    for i, row in enumerate(data["estimates"]):
        try:
            key = (int(row["scene_id"]), int(row["im_id"]), int(row["obj_id"]), round(float(row["score"]), 6))
            out[key] = [{"R": np.asarray(h["R"], np.float64).reshape(3, 3),
                         "t": np.asarray(h["t"], np.float64).reshape(3),
                         "probability": float(h["probability"])} for h in row["hypotheses"]]
        except (KeyError, TypeError, ValueError):
            raise CvamInputError(path, f"estimates[{i}]", "expected scene_id, im_id, obj_id, score and hypotheses "
                                 "of R (9 numbers), t (3 numbers) and a probability") from None
    return out
