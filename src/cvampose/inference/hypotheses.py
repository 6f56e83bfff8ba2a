"""The pose-hypotheses file of ``predict --hypotheses K``: the K most likely poses of every estimate.

``NAME_hypotheses.json`` beside the one-pose BOP CSV ``NAME.csv`` (which stays the default output):
``{"format": HYPOTHESES_FORMAT, "estimates": [{scene_id, im_id, obj_id, score, hypotheses: [{R (9 numbers,
row-major), t (3 numbers, mm), probability}]}]}``, one entry per CSV row in the CSV's order, most likely
hypothesis first (the first K of the rotation head's ranking: :meth:`cvampose.inference.predict.Predictor.predict`),
every hypothesis at the row's own t. For symmetric and ambiguous objects and for a refiner downstream.

The CSV and this file are one output: ``predict`` writes both or neither, removes the file of an earlier
CSV it replaces, and :func:`read_hypotheses` refuses a file that is not the CSV's.
"""

from __future__ import annotations

import contextlib
import logging
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cvampose.bop.results import results_csv_text, write_results_csv
from cvampose.checks import is_integer, is_number, numbers_problem, rotation_problem
from cvampose.errors import CvamInputError
from cvampose.fileio import atomic_path, json_text, read_json, write_text

HYPOTHESES_FORMAT = "cvampose pose hypotheses 1"


HYPOTHESES_SUFFIX = "_hypotheses.json"
log = logging.getLogger(__name__)


def hypotheses_path(csv_path: str | Path) -> Path:
    """Where ``predict --hypotheses K`` writes them: ``NAME_hypotheses.json`` beside ``NAME.csv``."""
    csv_path = Path(csv_path)
    return csv_path.with_name(csv_path.stem + HYPOTHESES_SUFFIX)


def write_results(csv_path: str | Path, estimates: Sequence[Any], hypotheses: Sequence[list[dict]] | None) -> None:
    """The results CSV and its hypotheses file as one output: with ``hypotheses``, both files are written in
    full before either replaces what was there (a full disk leaves the old pair, not a new CSV without its
    hypotheses); without, the CSV, and the hypotheses file of the CSV it replaces is removed (it described
    other rows)."""
    csv_path = Path(csv_path)
    companion = hypotheses_path(csv_path)
    if hypotheses is None:
        write_results_csv(csv_path, estimates)
        if companion.is_file():
            companion.unlink()
            log.warning("removed %s: the hypotheses of the results CSV this one replaces", companion)
        return
    texts = results_csv_text(estimates, csv_path), hypotheses_text(estimates, hypotheses)
    with atomic_path(csv_path) as csv_tmp, atomic_path(companion) as companion_tmp:  # renamed when both are written
        csv_tmp.write_text(texts[0], encoding="utf-8")
        companion_tmp.write_text(texts[1], encoding="utf-8")


def estimate_key(e: Any) -> tuple[int, int, int, float]:
    """What identifies a results row across files: (scene_id, im_id, obj_id, score rounded to 1e-6)."""
    return int(e.scene_id), int(e.im_id), int(e.obj_id), round(float(e.score), 6)


def write_hypotheses(path: str | Path, estimates: Sequence[Any], hypotheses: Sequence[list[dict]]) -> None:
    """Write the hypotheses (per estimate ``[{R, t, probability}]``) of the PoseEstimate rows ``estimates``."""
    write_text(path, hypotheses_text(estimates, hypotheses))


def hypotheses_text(estimates: Sequence[Any], hypotheses: Sequence[list[dict]]) -> str:
    """The JSON text :func:`write_hypotheses` writes."""
    rows = [{"scene_id": int(e.scene_id), "im_id": int(e.im_id), "obj_id": int(e.obj_id), "score": float(e.score),
             "hypotheses": [{"R": np.asarray(h["R"], np.float64).reshape(9).tolist(),
                             "t": np.asarray(h["t"], np.float64).reshape(3).tolist(),
                             "probability": float(h["probability"])} for h in hyps]}
            for e, hyps in zip(estimates, hypotheses)]
    return json_text({"format": HYPOTHESES_FORMAT, "estimates": rows})


MAX_PER_ESTIMATE = 1024
"""Most hypotheses one estimate may have in a file (more than any rotation head gives: a 16,384-cell grid
has 304 distinct modes, a hypotheses head at most 64)."""
BYTES_PER_HYPOTHESIS = 1024  # a written hypothesis takes ~450 bytes (12 numbers, one per line)


def max_file_bytes(n_estimates: int) -> int:
    """The largest hypotheses file read for a CSV of ``n_estimates`` rows (a bound on what it can make us
    parse): 64 KiB plus, per row, :data:`MAX_PER_ESTIMATE` hypotheses of :data:`BYTES_PER_HYPOTHESIS`."""
    return 65536 + int(n_estimates) * MAX_PER_ESTIMATE * BYTES_PER_HYPOTHESIS


def read_hypotheses(path: str | Path, estimates: Sequence[Any] | None = None
                    ) -> dict[tuple[int, int, int, float], list[dict]]:
    """The file as {:func:`estimate_key`: [{R (3,3), t (3,) mm, probability}]}, checked as a results CSV is
    (CvamInputError naming the field): R a rotation (:func:`cvampose.checks.rotation_problem`), t 3 finite
    numbers, probability in [0, 1] with at most 1 per estimate, 1 to :data:`MAX_PER_ESTIMATE` hypotheses.

    With ``estimates`` (the CSV's PoseEstimate rows) the file must be theirs: one entry per row, in the CSV's
    order, with the row's key and every hypothesis at the row's t (a file of another CSV, or a stale one of
    another run on the same detections, is refused), and no larger than :func:`max_file_bytes`."""
    path = Path(path)
    if estimates is not None:
        limit = max_file_bytes(len(estimates))
        with contextlib.suppress(OSError):  # a missing or unreadable file: read_json names it
            if path.stat().st_size > limit:
                raise CvamInputError(path, None, f"{path.stat().st_size:,} bytes, more than the hypotheses of "
                                     f"{len(estimates)} results rows can take ({limit:,}): not this CSV's file")
    data = read_json(path)
    if data.get("format") != HYPOTHESES_FORMAT or not isinstance(data.get("estimates"), list):
        raise CvamInputError(path, "format", f"not a `predict --hypotheses` file ({HYPOTHESES_FORMAT!r})")
    rows = [_read_row(path, i, row) for i, row in enumerate(data["estimates"])]
    if estimates is not None:
        _check_rows_match(path, rows, estimates)
    return {key: hyps for key, hyps in rows}


def _read_row(path: Path, i: int, row: Any) -> tuple[tuple[int, int, int, float], list[dict]]:
    """One entry of the file: its key and checked hypotheses."""
    where = f"estimates[{i}]"
    if not isinstance(row, dict) or not all(is_integer(row.get(k)) for k in ("scene_id", "im_id", "obj_id")) \
            or not is_number(row.get("score")) or not math.isfinite(row["score"]) \
            or not isinstance(row.get("hypotheses"), list):
        raise CvamInputError(path, where, "expected integers scene_id, im_id, obj_id, a finite score and a list "
                             "of hypotheses")
    hyps = row["hypotheses"]
    if not 1 <= len(hyps) <= MAX_PER_ESTIMATE:
        raise CvamInputError(path, f"{where}.hypotheses", f"expected 1 to {MAX_PER_ESTIMATE}, got {len(hyps)}")
    out = []
    for j, h in enumerate(hyps):
        field = f"{where}.hypotheses[{j}]"
        if not isinstance(h, dict) or numbers_problem(h.get("R"), 9) or numbers_problem(h.get("t"), 3):
            raise CvamInputError(path, field, "expected R (9 numbers, row-major), t (3 numbers, mm) and a "
                                 "probability")
        R = np.asarray(h["R"], np.float64).reshape(3, 3)
        problem = rotation_problem(R)
        if problem:
            raise CvamInputError(path, f"{field}.R", problem)
        t = np.asarray(h["t"], np.float64).reshape(3)
        if not np.all(np.isfinite(t)):
            raise CvamInputError(path, f"{field}.t", "not finite")
        prob = h.get("probability")
        if not is_number(prob) or not 0.0 <= prob <= 1.0:
            raise CvamInputError(path, f"{field}.probability", f"expected a number in [0, 1], got {prob!r:.40}")
        out.append({"R": R, "t": t, "probability": float(prob)})
    total = sum(h["probability"] for h in out)
    if total > 1.0 + 1e-6 * len(out):
        raise CvamInputError(path, f"{where}.hypotheses", f"probabilities sum to {total:.6g}, more than 1")
    key = (int(row["scene_id"]), int(row["im_id"]), int(row["obj_id"]), round(float(row["score"]), 6))
    return key, out


def _check_rows_match(path: Path, rows: list[tuple[tuple, list[dict]]], estimates: Sequence[Any]) -> None:
    """Refuse a file that is not the hypotheses of ``estimates``: its keys, row for row, and the row's t."""
    keys = [estimate_key(e) for e in estimates]
    matching = sum(1 for (key, _), want in zip(rows, keys) if key == want)
    if len(rows) != len(keys) or matching != len(keys):
        raise CvamInputError(path, "estimates", f"{len(rows)} entries, of which {matching} match the "
                             f"{len(keys)} rows of the results CSV in order: not the hypotheses of this CSV "
                             "(predict --hypotheses writes them beside it)")
    for i, ((_, hyps), e) in enumerate(zip(rows, estimates)):
        t = np.asarray(e.t_m2c, np.float64).reshape(3)
        for j, h in enumerate(hyps):
            if not np.allclose(h["t"], t, rtol=1e-9, atol=1e-6):
                raise CvamInputError(path, f"estimates[{i}].hypotheses[{j}].t", f"{h['t'].tolist()} mm, but the "
                                     f"results row's t is {t.tolist()}: a file of another prediction")
