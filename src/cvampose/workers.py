"""Process pools that never hang on a worker's error: every pool of the package goes through :class:`WorkerPool`.

A ``multiprocessing.Pool`` hangs for good when a worker's exception cannot be rebuilt in the parent (its
result thread dies while unpickling it), when a worker dies of an interrupt (its task is never answered), or
when an initializer raises (the pool respawns workers forever). Here a worker's initializer never raises (its
error is kept and raised by the first task), a task's exception is checked to survive pickling (else it
travels as a ``RuntimeError`` with its type and message), workers leave Ctrl-C to the parent (an interrupt that reaches
a task anyway becomes a ``KeyboardInterrupt`` in the parent), and the pool is terminated on the first error,
which the parent re-raises as it was (a :class:`~cvampose.errors.CvamInputError` is then one line of the CLI, exit 2).
"""

from __future__ import annotations

import functools
import multiprocessing
import pickle
import signal
import sys
from typing import Any, Callable, Iterable, Iterator

from cvampose.threads import check_count

_INIT_ERROR: BaseException | None = None


class WorkerInterrupted(Exception):
    """A worker process was interrupted (SIGINT): the parent raises ``KeyboardInterrupt`` instead."""


def portable(exc: BaseException) -> BaseException:
    """``exc`` if it survives a pickle round trip (so the parent gets it intact), else a ``RuntimeError``
    holding its type and first line; an interrupt becomes :class:`WorkerInterrupted`."""
    if isinstance(exc, KeyboardInterrupt):
        return WorkerInterrupted("interrupted")
    try:
        back = pickle.loads(pickle.dumps(exc))
        if type(back) is type(exc) and str(back) == str(exc):
            return exc
    except Exception:  # noqa: BLE001 - any failure to round-trip means: send plain data instead
        pass
    first = (str(exc).splitlines() or [""])[0]
    return RuntimeError(f"{type(exc).__module__}.{type(exc).__qualname__} in a worker process: {first}")


def leave_interrupts_to_parent(_worker_id: int | None = None) -> None:
    """In a worker process (a pool's, or a DataLoader's as its ``worker_init_fn``): ignore SIGINT. Ctrl-C
    reaches the whole process group; the parent alone answers it (stopping its workers, exit 130), where a
    worker would print a KeyboardInterrupt traceback of its own."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _safe_init(initializer: Callable | None, initargs: tuple) -> None:
    """Pool initializer that never raises: the error is kept and raised by the worker's first task."""
    global _INIT_ERROR
    _INIT_ERROR = None
    leave_interrupts_to_parent()
    if initializer is None:
        return
    try:
        initializer(*initargs)
    except BaseException as exc:  # noqa: BLE001 - a raising initializer makes the pool respawn forever
        _INIT_ERROR = portable(exc)


def _safe_call(fn: Callable, task: Any) -> Any:
    if _INIT_ERROR is not None:
        raise _INIT_ERROR
    try:
        return fn(task)
    except BaseException as exc:  # noqa: BLE001 - turned into something the parent can rebuild
        raise portable(exc) from None


def start_method() -> str:
    """``fork`` where the platform has it and the process has not loaded torch (no re-import, no start-up
    cost); ``forkserver`` once torch is loaded (an in-process caller such as the demo or a test suite): torch's
    OpenMP threads make a forked child hang, now and then, on a lock a thread held at the fork."""
    methods = multiprocessing.get_all_start_methods()
    if "fork" in methods and "torch" not in sys.modules:
        return "fork"
    return "forkserver" if "forkserver" in methods else "spawn"


#: What the forkserver imports at its start: the main module (Python's default) and the module that keeps the
#: server quiet when an interrupted client vanishes mid-request.
FORKSERVER_PRELOAD = ["__main__", "cvampose.forkserver_preload"]


def worker_context() -> multiprocessing.context.BaseContext:
    """The multiprocessing context of :func:`start_method`; a forkserver one preloads
    :data:`FORKSERVER_PRELOAD` (taken when this process starts its forkserver, i.e. before its first worker)."""
    method = start_method()
    context = multiprocessing.get_context(method)
    if method == "forkserver":
        context.set_forkserver_preload(list(FORKSERVER_PRELOAD))
    return context


def loader_worker_options(workers: int) -> dict:
    """The DataLoader keywords for ``workers`` loader processes: none for 0; else interrupts left to the parent
    and a start method that never forks a process running torch."""
    if check_count(workers, "loader_workers", low=0) == 0:
        return {}
    return {"num_workers": int(workers), "worker_init_fn": leave_interrupts_to_parent,
            "multiprocessing_context": worker_context()}


class WorkerPool:
    """A process pool used as a context manager; :meth:`imap` yields ``fn(task)`` per task and raises the
    first worker error (after terminating the pool). Leaving the ``with`` block, normally or not, terminates
    and joins the workers, so nothing outlives the command.

    ``fn`` and ``initializer`` must be module-level functions (they are sent to the workers by name).
    """

    def __init__(self, workers: int, initializer: Callable | None = None, initargs: tuple = ()):
        self._pool = None
        workers = check_count(workers, "workers")  # 1 to 4 per core: what the machine holds
        self._pool = worker_context().Pool(workers, initializer=_safe_init, initargs=(initializer, tuple(initargs)))

    def __enter__(self) -> "WorkerPool":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def close(self) -> None:
        """Terminate and join the workers (idempotent)."""
        if self._pool is not None:
            pool, self._pool = self._pool, None
            pool.terminate()
            pool.join()

    def imap(self, fn: Callable, tasks: Iterable, chunksize: int = 1, ordered: bool = True) -> Iterator:
        """``fn(task)`` for each task (in task order, or as they finish with ``ordered=False``)."""
        if self._pool is None:
            raise RuntimeError("the worker pool is closed")
        call = functools.partial(_safe_call, fn)
        it = (self._pool.imap if ordered else self._pool.imap_unordered)(call, tasks, max(1, int(chunksize)))
        try:
            yield from it
        except WorkerInterrupted:
            self.close()
            raise KeyboardInterrupt from None
        except BaseException:
            self.close()
            raise


def pool_map(fn: Callable, tasks: Iterable, workers: int, *, initializer: Callable | None = None,
             initargs: tuple = (), chunksize: int = 1, ordered: bool = True) -> list:
    """``[fn(task) for task in tasks]`` over ``workers`` processes (see :class:`WorkerPool`)."""
    with WorkerPool(workers, initializer, initargs) as pool:
        return list(pool.imap(fn, tasks, chunksize=chunksize, ordered=ordered))
