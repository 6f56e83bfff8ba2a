"""CPU threads that survive a shared machine.

torch's OpenMP threads wait for each other at every layer. With libgomp's default spinning waits, one busy
neighbour process on a 2-core laptop stalls every barrier of a 2-thread training step (measured: 730 → 51
crops/s for the compact preset, while 1 thread kept 302). Two remedies, both applied by default:

* threads that *sleep* while they wait (``OMP_WAIT_POLICY=PASSIVE``), set before torch loads its OpenMP
  runtime (:func:`prefer_passive_wait`, called first thing by the CLI) unless the user set the variable;
* a thread count from the cores that are free now (:func:`free_cores`: the idle share of ``/proc/stat``
  over a short window), fixed for the whole run so that results stay reproducible for a given count.

``--threads N`` overrides the count. ``benchmarks/contention.py`` measures both, idle and contended.
"""

from __future__ import annotations

import os
import sys
import time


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


def _cpu_times() -> tuple[int, int] | None:
    try:
        with open("/proc/stat") as f:
            parts = f.readline().split()
    except OSError:  # pragma: no cover - non-Linux
        return None
    values = [int(v) for v in parts[1:]]
    idle = values[3] + (values[4] if len(values) > 4 else 0)  # idle + iowait
    return idle, sum(values)


def free_cores(window_s: float = 0.3) -> float | None:
    """How many cores sat idle over the last ``window_s`` seconds (None where /proc/stat is missing)."""
    a = _cpu_times()
    time.sleep(window_s)
    b = _cpu_times()
    if a is None or b is None or b[1] <= a[1]:
        return None
    share = (b[0] - a[0]) / (b[1] - a[1])
    return share * (os.cpu_count() or 1)


def choose_threads(cores: int | None = None, free: float | None = None) -> int:
    """The thread count for a run: every available core when they are free, one fewer for each busy one
    (a core counts as free when at least 60 % of it idled), never below 1."""
    cores = available_cores() if cores is None else cores
    if free is None:
        return cores
    return max(1, min(cores, int(free + 0.4)))


def configure_threads(threads: int | None = None) -> int:
    """Set torch's intra-op threads: ``threads`` if given, else :func:`choose_threads` from the load now;
    returns the count in force."""
    prefer_passive_wait()
    import torch

    n = int(threads) if threads is not None else choose_threads(free=free_cores())
    torch.set_num_threads(max(1, n))
    return torch.get_num_threads()
