"""Imported by the forkserver process at its start (see :func:`cvampose.workers.worker_context`): a client
that vanishes mid-request leaves that process quiet, and the workers it starts ignore Ctrl-C from their first
instruction.

Python 3.11's forkserver dies with an ``EOFError`` traceback on the command's stderr when a client closes
its connection before sending its file descriptors, which is what Ctrl-C does to a command interrupted
while a DataLoader starts its workers. The server's exit is harmless (the next client starts a new one);
its traceback would be the second line of an interrupt that must print one.

The server gives each worker the SIGINT disposition it had when its preloads were imported; ignoring it here
closes the window between a worker's start and its ``worker_init_fn`` (which ignores it too) where Ctrl-C from a
terminal would print the worker's own KeyboardInterrupt traceback. The parent alone answers an interrupt.
"""

from __future__ import annotations

import signal
import sys

_default_hook = sys.excepthook


def _quiet_when_a_client_vanished(exc_type, exc, tb) -> None:
    """The default hook, except for an ``EOFError`` (a client that closed its connection early)."""
    if isinstance(exc_type, type) and issubclass(exc_type, EOFError):
        return
    _default_hook(exc_type, exc, tb)


sys.excepthook = _quiet_when_a_client_vanished
signal.signal(signal.SIGINT, signal.SIG_IGN)
