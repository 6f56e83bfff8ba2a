"""Imported by the forkserver process at its start (see :func:`cvampose.workers.worker_context`): a client
that vanishes mid-request leaves that process quiet.

Python 3.11's forkserver dies with an ``EOFError`` traceback on the command's stderr when a client closes
its connection before sending its file descriptors, which is what Ctrl-C does to a command interrupted
while a DataLoader starts its workers. The server's exit is harmless (the next client starts a new one);
its traceback would be the second line of an interrupt that must print one.
"""

from __future__ import annotations

import sys

_default_hook = sys.excepthook


def _quiet_when_a_client_vanished(exc_type, exc, tb) -> None:
    """The default hook, except for an ``EOFError`` (a client that closed its connection early)."""
    if isinstance(exc_type, type) and issubclass(exc_type, EOFError):
        return
    _default_hook(exc_type, exc, tb)


sys.excepthook = _quiet_when_a_client_vanished
