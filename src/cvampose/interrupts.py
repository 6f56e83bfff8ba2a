"""Ctrl-C means stop: a SIGINT at any moment of a command ends it with exit code 130 and one line.

Five things stand in the way, and this module answers each:

* a shell without job control starts ``cmd &`` with SIGINT ignored, and Python keeps it so: the command
  installs its own handler whatever disposition it inherited (:func:`take_interrupts`);
* libraries that swallow a ``KeyboardInterrupt``: trimesh guards its optional imports with ``except
  BaseException`` (a Ctrl-C while it loads, as ``preprocess`` does, was lost and the command ran on), and a
  bare ``except:`` anywhere does the same. After an interrupt a watchdog thread looks every
  :data:`RESEND_S` seconds at what the main thread is handling: while the interrupt unwinds (it, or an
  error raised while it unwinds, is the exception being handled) it waits; once it is swallowed it sends
  SIGINT again, until the command has answered the interrupt (:func:`answer`);
* an interrupt that turns into another error on its way (a cleanup that fails): the command still calls it
  an interrupt, since one is pending (:func:`pending`);
* an interrupt inside Python code that C++ called (torch's import registers its operators so, the ONNX
  exporter traces so): raised there, it aborts the process (``std::terminate``, exit 134), so it waits for
  the import or the :func:`deferred` block to end;
* an interrupt while the interpreter imports the command, before ``main`` runs: when this process was
  started as the ``cvampose`` command, :func:`guard_start_up` (the first lines of :mod:`cvampose.cli`)
  makes it end the process at once, quietly (nothing has been started or written yet).

Child processes leave interrupts to the parent (:func:`cvampose.workers.leave_interrupts_to_parent`); the
handler ignores one that reaches a forked child before that runs.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator

RESEND_S = 0.1
"""How often the watchdog looks; a swallowed interrupt is sent again after two looks."""

_lock = threading.RLock()  # re-entrant: the handler may run in the main thread while it holds the lock
_state: dict[str, object] = {"pending": False, "answered": False, "watchdog": None, "pid": None, "previous": None,
                             "deferring": 0}


def started_as_the_command() -> bool:
    """Whether this process runs the ``cvampose`` console script or ``python -m cvampose`` (not a script or
    a test that imports the package)."""
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    if spec is not None:
        return spec.name == "cvampose.__main__"
    return os.path.basename(str(getattr(main, "__file__", "") or "")) in ("cvampose", "cvampose.exe",
                                                                          "cvampose-script.py")


def _exit_at_start_up(signum: int, frame: object) -> None:
    """Before ``main``: nothing started, nothing written; end now, with the command's one line."""
    os.write(2, b"cvampose: interrupted\n")
    os._exit(130)


def guard_start_up() -> None:
    """In the ``cvampose`` command only, from its first lines: an interrupt before ``main`` takes over ends
    the process at once (an import would otherwise print a KeyboardInterrupt traceback, and a command
    started with SIGINT ignored would not hear it)."""
    if started_as_the_command():  # imported by the command's own first line: the main thread
        signal.signal(signal.SIGINT, _exit_at_start_up)


def take_interrupts() -> None:
    """The command's handler from now on, whatever SIGINT's disposition was (ignored, Python's, the start-up
    guard), with no interrupt pending; :func:`give_back` restores the one before."""
    if threading.current_thread() is not threading.main_thread():
        return
    with _lock:
        _state.update(pending=False, answered=False, pid=os.getpid())
        _state["previous"] = signal.signal(signal.SIGINT, _on_interrupt)


def give_back(ignore: bool = False) -> None:
    """After the command: no interrupt is sent again, and SIGINT is as it was before :func:`take_interrupts`,
    or ignored (``ignore``, or where that was the start-up guard: a process that only exits from here on)."""
    if threading.current_thread() is not threading.main_thread():
        return
    with _lock:
        _state["answered"] = True
        previous = _state["previous"]
        if ignore or previous is _exit_at_start_up:
            previous = signal.SIG_IGN
        elif previous is None or previous is _on_interrupt:  # set outside Python, or never taken
            previous = signal.default_int_handler
        signal.signal(signal.SIGINT, previous)


def pending() -> bool:
    """Whether an interrupt arrived that the command has not answered yet."""
    with _lock:
        return bool(_state["pending"] and not _state["answered"])


def answer() -> bool:
    """The command answers the interrupt (its one line, exit 130): nothing is sent again, and a late one is
    ignored. Returns whether one was pending."""
    with _lock:
        was = bool(_state["pending"])
        _state["answered"] = True
        return was


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Hold interrupts over a block whose Python code runs inside C++ (torch's ONNX exporter traces the
    module from C++): a KeyboardInterrupt raised there ends the process with std::terminate (SIGABRT). One
    that arrives meanwhile is raised when the block ends."""
    with _lock:
        _state["deferring"] = int(_state.get("deferring") or 0) + 1
    try:
        yield
    finally:
        with _lock:
            _state["deferring"] = int(_state["deferring"]) - 1
            due = _state["pending"] and not _state["answered"] and not _state["deferring"]
        if due and sys.exc_info()[0] is None:
            raise KeyboardInterrupt


def _held() -> bool:
    """Whether an interrupt must wait: inside :func:`deferred`, or while a torch module imports (its
    initialisation calls Python from C++, and an exception there aborts the process)."""
    if _state.get("deferring"):
        return True
    for name, module in list(sys.modules.items()):
        if (name == "torch" or name.startswith("torch.")) and getattr(getattr(module, "__spec__", None),
                                                                      "_initializing", False):
            return True
    return False


def _on_interrupt(signum: int, frame: object) -> None:
    with _lock:
        if os.getpid() != _state["pid"] or _state["answered"]:
            return  # a forked child before it ignores SIGINT, or a command that is ending: the parent answers
        _state["pending"] = True
        if _state["watchdog"] is None or not _state["watchdog"].is_alive():
            _state["watchdog"] = threading.Thread(target=_watch, args=(threading.main_thread().ident,),
                                                  name="cvampose-interrupt-watchdog", daemon=True)
            _state["watchdog"].start()
        if _held():
            return  # the watchdog sends it again, until it can be raised
    raise KeyboardInterrupt


def _unwinding(thread_id: int) -> bool:
    """Whether the thread is handling an interrupt: the exception it handles is a KeyboardInterrupt or was
    raised while one unwound (a cleanup's error)."""
    exc = sys._current_exceptions().get(thread_id)  # documented (sys): the exception each thread handles
    if isinstance(exc, tuple):  # Python < 3.12: exc_info triples
        exc = exc[1]
    seen = 0
    while exc is not None and seen < 100:
        if isinstance(exc, KeyboardInterrupt):
            return True
        exc, seen = exc.__context__, seen + 1
    return False


def _watch(thread_id: int) -> None:
    """Until the command answers: send SIGINT again once the main thread has been seen twice in a row, a
    :data:`RESEND_S` apart, not unwinding one (once could be the moment between two of its handlers)."""
    swallowed = 0
    while True:
        time.sleep(RESEND_S)
        with _lock:
            if _state["answered"] or not _state["pending"]:
                return
            swallowed = 0 if _unwinding(thread_id) else swallowed + 1
            if swallowed >= 2:
                os.kill(os.getpid(), signal.SIGINT)
                swallowed = 0
