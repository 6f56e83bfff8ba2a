"""Run the stages of the method one after another through the CLI, skipping those already finished.

The demo and the ablations are sequences of ``cvampose`` commands; each stage records its completion and
its wall time in ``OUT/stages.json`` only after it succeeded, so a rerun (after a kill or a crash) skips
finished stages and redoes the one that was interrupted (every stage is itself resumable or restartable).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from cvampose import cli
from cvampose.errors import CvamInputError
from cvampose.fileio import read_json, write_json

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Stage:
    """One step: a name, the ``cvampose`` argv that performs it, and what it leaves behind."""

    name: str
    argv: list[str]
    outputs: tuple[Path, ...] = ()  # files that must exist for the stage to count as finished


def read_state(path: Path) -> dict:
    """``OUT/stages.json`` as ``{"stages": {name: {"argv": [str, ...], "seconds": float}}}`` (empty where the
    file is missing). A file that is no JSON is a torn state file: the stages start afresh (one logged note,
    it only costs their rerun); JSON of another shape (a hand edit, another tool) is a CvamInputError naming
    the file and the field, since its records would decide which stages are skipped."""
    path = Path(path)
    if not path.exists():
        return {"stages": {}}
    try:
        state = read_json(path, kind=None)
    except CvamInputError:
        _log.warning("%s: torn state file: the stages start afresh", path)
        return {"stages": {}}
    stages = state.get("stages") if isinstance(state, dict) else None
    if not isinstance(stages, dict):
        raise CvamInputError(path, "stages", "expected an object of finished stages (delete the file to run "
                             "every stage again)")
    for name, record in stages.items():
        argv = record.get("argv") if isinstance(record, dict) else None
        seconds = record.get("seconds") if isinstance(record, dict) else None
        if not isinstance(argv, list) or not all(isinstance(a, str) for a in argv) \
                or isinstance(seconds, bool) or not isinstance(seconds, (int, float)) \
                or not 0 <= seconds < float("inf"):
            raise CvamInputError(path, f"stages.{name}", "expected {\"argv\": [strings], \"seconds\": a number >= 0} "
                                 "(delete the file to run every stage again)")
    return state


class StageRunner:
    """Runs :class:`Stage` s in order, records times in ``state_path``, skips stages already done."""

    def __init__(self, state_path: Path, log: Callable[[str], None] | None = None):
        self.state_path = Path(state_path)
        self.log = log or _log.info
        self.state: dict = read_state(self.state_path)

    def is_done(self, stage: Stage) -> bool:
        record = self.state["stages"].get(stage.name)
        return bool(record and record.get("argv") == stage.argv and all(p.exists() for p in stage.outputs))

    def run(self, stage: Stage, index: int, total: int) -> float:
        """Run ``stage`` unless finished; return its wall time (the recorded one when skipped)."""
        if self.is_done(stage):
            seconds = float(self.state["stages"][stage.name]["seconds"])
            self.log(f"[{index}/{total}] {stage.name}: done already ({seconds:.0f} s), skipped")
            return seconds
        self.log(f"[{index}/{total}] {stage.name}: cvampose {' '.join(stage.argv)}")
        start = time.perf_counter()
        code = cli.main(stage.argv)
        seconds = time.perf_counter() - start
        if code != 0:
            raise StageFailed(stage.name, code)
        missing = [str(p) for p in stage.outputs if not p.exists()]
        if missing:
            raise StageFailed(stage.name, 1, f"did not write {', '.join(missing)}")
        self.state["stages"][stage.name] = {"argv": stage.argv, "seconds": round(seconds, 2)}
        write_json(self.state_path, self.state)
        self.log(f"[{index}/{total}] {stage.name}: finished in {seconds:.0f} s")
        return seconds

    def run_all(self, stages: list[Stage]) -> dict[str, float]:
        """Run every stage in order; return stage name → seconds."""
        return {s.name: self.run(s, i + 1, len(stages)) for i, s in enumerate(stages)}


class StageFailed(RuntimeError):
    """A stage's command exited non-zero (its own error line has been printed already)."""

    def __init__(self, name: str, code: int, detail: str = ""):
        self.name, self.code, self.detail = name, code, detail
        super().__init__(f"stage '{name}' failed (exit {code}){': ' + detail if detail else ''}")

    def __reduce__(self):  # rebuilt intact in another process
        return type(self), (self.name, self.code, self.detail)
