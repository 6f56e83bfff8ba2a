"""The ``cvampose`` command: one subcommand per stage, each in ``cvampose.commands.<name>``.

Every command module defines ``add_parser(subparsers)`` (registering its parser with ``func=run``) and
``run(args) -> int``; heavy imports (torch, trimesh) happen inside ``run`` so that ``--help`` is instant.
A :class:`~cvampose.errors.CvamInputError` becomes one line on stderr and exit code 2, a
:class:`~cvampose.errors.TrainingDiverged` one line and exit code 3. The library reports through
:mod:`logging` (logger ``cvampose``): info messages go to stderr as they come; warnings (e.g. an unknown
dataset name) are printed as notes when the command has succeeded, so a failing command still prints
exactly one line.
"""

from __future__ import annotations

from cvampose import interrupts

interrupts.guard_start_up()  # first: an interrupt while the command's modules import ends it quietly

import argparse  # noqa: E402  (after the start-up guard)
import functools  # noqa: E402
import gc  # noqa: E402
import importlib  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
import traceback  # noqa: E402

from cvampose.errors import CvamInputError, TrainingDiverged  # noqa: E402
from cvampose.threads import prefer_passive_wait  # noqa: E402
from cvampose.version import __version__  # noqa: E402

# Order is the order of the pipeline, as shown by `cvampose --help`.
COMMANDS = (
    "info",
    "inspect",
    "synth",
    "preprocess",
    "train",
    "predict",
    "evaluate",
    "report",
    "vis",
    "export",
    "demo",
    "ablate",
    "recipes",
)


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every available subcommand."""
    parser = argparse.ArgumentParser(
        prog="cvampose",
        description="CVAM-Pose: multi-object 6-DoF pose estimation with one label-embedded CVAE, on BOP data.",
        epilog="Example: cvampose demo --out demo_out   (synthesise, train, predict, evaluate, report)",
    )
    parser.add_argument("--version", action="version", version=f"cvampose {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        importlib.import_module(f"cvampose.commands.{name}").add_parser(sub)
    _no_abbreviations(parser)
    return parser


def _no_abbreviations(parser: argparse.ArgumentParser) -> None:
    """Every flag only as spelt: no prefix matching, so a removed flag is an error rather than another one
    (``report RUN --dataset D`` would otherwise be read as ``--dataset-name D``)."""
    parser.allow_abbrev = False
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _no_abbreviations(sub)


@functools.lru_cache(maxsize=1)
def _shared_parser() -> argparse.ArgumentParser:
    """:func:`build_parser`, built once per process: argparse keeps no state between ``parse_args`` calls,
    and in-process callers (the demo's stages, the test suite) run hundreds of commands."""
    return build_parser()


class _StderrHandler(logging.StreamHandler):
    """A handler writing to whatever ``sys.stderr`` is at the time of each message."""

    @property
    def stream(self):  # type: ignore[override]
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


def _show_log_messages() -> None:
    """The library's :mod:`logging` info messages on stderr, as plain lines, for the CLI (warnings and up
    are kept by :class:`_NoteCollector` and printed once the command has succeeded)."""
    logger = logging.getLogger("cvampose")
    if not any(isinstance(h, _StderrHandler) for h in logger.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("%(message)s"))
        handler.addFilter(lambda record: record.levelno < logging.WARNING)
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)


_depth = [0]  # main() inside main(): the demo's and the ablations' stages run as nested commands


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the process exit code.

    Ctrl-C (SIGINT) at any moment is one line and exit 130 (:mod:`cvampose.interrupts`); in a nested call
    (a stage of the demo) the interrupt goes on to the outer command, which prints that line."""
    outer = _depth[0] == 0
    _depth[0] += 1
    command = "cvampose"
    notes = _NoteCollector()
    logger = logging.getLogger("cvampose")
    try:
        if outer:
            interrupts.take_interrupts()  # also when SIGINT was ignored at start (`cmd &` from a script)
        prefer_passive_wait()  # before anything loads torch's OpenMP runtime
        args = _shared_parser().parse_args(argv)
        command = f"cvampose {args.command}"
        _show_log_messages()
        logger.addHandler(notes)
        rc = int(args.func(args) or 0)
        if interrupts.pending():  # swallowed on its way (a library's `except BaseException`), not resent yet
            raise KeyboardInterrupt
        for msg in dict.fromkeys(notes.messages):  # each once (two readers of one file may note the same)
            print(f"{command}: note: {msg}", file=sys.stderr)
        return rc
    except BaseException as exc:  # noqa: BLE001 - every way out of a command is one line and a code
        return _failed(command, exc, outer)
    finally:
        logger.removeHandler(notes)
        _depth[0] -= 1
        if outer:
            interrupts.give_back(ignore=interrupts.started_as_the_command())


def _failed(command: str, exc: BaseException, outer: bool) -> int:
    """The one line and exit code of a command that raised ``exc``: an interrupt (also an error raised while
    one unwound) 130, bad input 2, a diverged training 3; anything else is re-raised."""
    if isinstance(exc, KeyboardInterrupt) or interrupts.pending():
        if not outer:
            raise KeyboardInterrupt from None  # the outer command answers it, with its one line
        interrupts.answer()
        _free_interrupted_frames(exc)  # first: what the frames held (a progress bar) finishes before the line
        print(f"{command}: interrupted", file=sys.stderr)
        return 130
    if isinstance(exc, CvamInputError):
        print(f"{command}: error: {exc}", file=sys.stderr)
        return 2
    if isinstance(exc, TrainingDiverged):
        print(f"{command}: error: {exc}", file=sys.stderr)
        return 3
    if isinstance(exc, OSError):  # a path the checks could not foresee (disk full, permissions changed mid-run)
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"{command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    raise exc


def _free_interrupted_frames(exc: BaseException) -> None:
    """Free what the interrupted frames held (those of ``exc`` and of the exceptions it was raised from: a
    stage's interrupt re-raised by the demo), with the reports of failing finalizers silenced: an interrupt
    can land inside a constructor (a DataLoader iterator starting its workers), and the half-built object's
    ``__del__`` would print a traceback of its own after the command's one line."""
    hook = sys.unraisablehook
    sys.unraisablehook = lambda _report: None
    try:
        seen: list[BaseException] = []
        while exc is not None and all(exc is not e for e in seen) and len(seen) < 100:
            seen.append(exc)
            traceback.clear_frames(exc.__traceback__)
            exc = exc.__context__ or exc.__cause__
        gc.collect()
    finally:
        sys.unraisablehook = hook


class _NoteCollector(logging.Handler):
    """Keeps the messages of the ``cvampose`` logger (warnings and above) until the command has finished."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
