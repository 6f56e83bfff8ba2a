"""Imported by the forkserver process at its start (see :func:`cvampose.workers.worker_context`): a client
that vanishes mid-request leaves that process quiet, and the workers it starts ignore Ctrl-C from their first
instruction.

Python 3.11's forkserver dies with an ``EOFError`` traceback on the command's stderr when a client closes
its connection before sending its file descriptors, which is what Ctrl-C does to a command interrupted
while a DataLoader or a worker pool starts its workers; a worker forked just before prints, through the
same hook, what it met reading its process object (cut off, or naming semaphores the client took with it).
The server's exit is harmless (the next client starts a new one); its traceback would be the second line of
an interrupt that must print one.

The server gives each worker the SIGINT disposition it had when its preloads were imported; ignoring it here
closes the window between a worker's start and its ``worker_init_fn`` (which ignores it too) where Ctrl-C from a
terminal would print the worker's own KeyboardInterrupt traceback. The parent alone answers an interrupt.
"""

from __future__ import annotations

import os
import pickle
import signal
import sys

_default_hook = sys.excepthook


_CUT_OFF = (pickle.UnpicklingError, ConnectionError, FileNotFoundError)
"""What a worker forked for a client that vanished meets while it reads its process object: half of it
(``pickle data was truncated``), a closed pipe, or the client's semaphores already gone (``SemLock._rebuild``:
``FileNotFoundError``)."""


def _reading_its_process_object(tb) -> bool:
    """Whether the traceback passes through :func:`multiprocessing.spawn._main`, where a new worker reads
    what its client sent (before any code of the worker's own runs)."""
    while tb is not None:
        code = tb.tb_frame.f_code
        if code.co_name == "_main" and code.co_filename.endswith(os.path.join("multiprocessing", "spawn.py")):
            return True
        tb = tb.tb_next
    return False


def _quiet_when_a_client_vanished(exc_type, exc, tb) -> None:
    """The default hook, except for the errors of a client that closed its connection early: the server's
    ``EOFError``, and a new worker's :data:`_CUT_OFF` errors while it reads its process object."""
    if isinstance(exc_type, type) and (issubclass(exc_type, EOFError)
                                       or (issubclass(exc_type, _CUT_OFF) and _reading_its_process_object(tb))):
        return
    _default_hook(exc_type, exc, tb)


sys.excepthook = _quiet_when_a_client_vanished
signal.signal(signal.SIGINT, signal.SIG_IGN)
