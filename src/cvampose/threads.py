"""CPU threads that survive a shared machine.

torch's OpenMP threads wait for each other at every layer. With libgomp's default spinning waits, one busy
neighbour process on a 2-core laptop stalls every barrier of a 2-thread training step (measured: 730 → 51
crops/s for the compact preset, while 1 thread kept 302). Two remedies, both applied by default:

* threads that *sleep* while they wait (``OMP_WAIT_POLICY=PASSIVE``), set before torch loads its OpenMP
  runtime (:func:`prefer_passive_wait`, called first thing by the CLI) unless the user set the variable;
* every available core as the thread count (:func:`default_threads`), fixed for the whole run, so results do
  not depend on what else runs. With passive waits this is also the fastest choice beside a busy process:
  ``benchmarks/contention.py`` on a 2-core Skylake (fp32, batch 128, median of 3) gave 2 passive threads
  110 crops/s beside a ``nice 19`` spinner (0.81 of idle) where 1 thread gave 81 and 2 spinning threads 90;
  the earlier policy, one thread fewer per busy core, took 1 thread there (0.63 of idle).

``--threads N`` overrides the count; without it, a positive ``OMP_NUM_THREADS`` in the environment is taken
as the user's choice (as torch itself does), e.g. one thread per process beside other jobs.
"""

from __future__ import annotations

import argparse
import numbers
import os
import sys
from typing import Any

from cvampose.errors import CvamInputError

THREADS_HELP = ("CPU threads of torch and OpenCV in this process (default: every available core, or "
                "OMP_NUM_THREADS where it is set; worker processes run one each)")


PER_CORE = 4
"""Threads or processes a flag may ask for per available core: more only queue for the cores (and each
process holds its own memory: ``--loader-workers 1000`` started hundreds on 2 cores)."""


def most_per_machine() -> int:
    """The largest ``--threads``, ``--workers`` or ``--loader-workers``: :data:`PER_CORE` per available core."""
    return PER_CORE * available_cores()


def count_range_text(low: int = 1) -> str:
    """The range of a thread or process count, as ``--help`` shows it."""
    return f"[range {low}..{most_per_machine()}: {PER_CORE} per core]"


def check_count(value: Any, flag: str, low: int = 1) -> int:
    """``value`` as an int from ``low`` to :func:`most_per_machine` (a Python or numpy integer), else a
    CvamInputError naming ``flag``."""
    most = most_per_machine()
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not low <= value <= most:
        raise CvamInputError(None, flag, f"must be an integer from {low} to {most} ({PER_CORE} per core of the "
                             f"{available_cores()} this process may use), got {value!r}")
    return int(value)


def add_threads_argument(parser: argparse.ArgumentParser | Any, help: str = THREADS_HELP) -> None:
    """``--threads N`` (default None: :func:`default_threads`), applied by :func:`configure_threads`."""
    parser.add_argument("--threads", type=int, default=None, metavar="N", help=f"{help} {count_range_text()}")


def prefer_passive_wait() -> bool:
    """Set ``OMP_WAIT_POLICY=PASSIVE`` if the user has not chosen one and torch is not loaded yet; returns
    whether the passive policy is (now) in force for this process."""
    if "OMP_WAIT_POLICY" not in os.environ and "torch" not in sys.modules:
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    return os.environ.get("OMP_WAIT_POLICY", "").upper() == "PASSIVE"


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def default_threads() -> int:
    """The thread count of a run without ``--threads``: ``OMP_NUM_THREADS`` where the user set it to a
    positive integer, else every available core (see the module docstring)."""
    chosen = os.environ.get("OMP_NUM_THREADS", "").strip()
    if chosen.isdigit() and int(chosen) >= 1:
        return int(chosen)
    return available_cores()


def configure_threads(threads: int | None = None, *, torch_threads: bool = True, opencv: bool = True,
                      recorded: bool = False) -> int:
    """The one place a command's ``--threads`` is applied: ``threads`` (an integer from 1 to
    :func:`most_per_machine`, else a CvamInputError naming ``--threads``; ``recorded``: the count a run
    recorded, which a resume keeps on any machine, so no upper bound) or :func:`default_threads`, set as
    torch's intra-op threads (with ``torch_threads``, or whenever torch is loaded already) and OpenCV's
    (``opencv``); returns the count in force, which a run records so that a rerun can pass it back."""
    if threads is not None:
        if recorded and isinstance(threads, int) and not isinstance(threads, bool) and threads > most_per_machine():
            threads = int(threads)  # a run's own count, kept for a bit-identical resume on a smaller machine
        else:
            threads = check_count(threads, "--threads")
    prefer_passive_wait()
    n = int(threads) if threads is not None else default_threads()
    if torch_threads or "torch" in sys.modules:
        import torch  # local: only commands that compute with torch load it (the CLI parser imports this module)

        torch.set_num_threads(n)
        n = torch.get_num_threads()
    if opencv:
        try:
            import cv2  # local: OpenCV is slow to import; only commands that use it set its threads
        except ImportError:  # pragma: no cover - a dependency
            pass
        else:
            cv2.setNumThreads(n)
    return n
