"""The one error type for malformed user input: it names the file and the field."""

from __future__ import annotations

from os import PathLike


class CvamInputError(Exception):
    """A user-supplied file, folder or value is missing or malformed.

    The message reads ``PATH: FIELD: PROBLEM`` so the CLI can print it as one line and exit with code 2.
    """

    def __init__(self, path: str | PathLike | None, field: str | None, problem: str):
        self.path = None if path is None else str(path)
        self.field = field
        self.problem = problem
        parts = [p for p in (self.path, field, problem) if p]
        super().__init__(": ".join(parts))

    def __reduce__(self):  # rebuilt intact in another process (a worker's error reaches the parent)
        return type(self), (self.path, self.field, self.problem)


class TrainingDiverged(RuntimeError):
    """A training's loss became non-finite: no input was malformed, the run needs other settings.

    The CLI prints it as one line and exits with code 3."""

    def __init__(self, epoch: int, what: str = "train"):
        self.epoch, self.what = epoch, what
        super().__init__(f"{what}: training diverged (non-finite loss at epoch {epoch}); lower --lr or set "
                         "--grad-clip")

    def __reduce__(self):
        return type(self), (self.epoch, self.what)
