"""What the compute device does fast: whether bfloat16 is native (and so worth autocasting to).

On CPUs without bf16 instructions (no AMX, no AVX512_BF16: e.g. Skylake/Cascade Lake Xeons) torch emulates
bf16 and autocast makes the compact preset's training step ~1.4x *slower* than fp32 (measured here: 79 vs
113 crops/s), while on AMX CPUs it is several times faster; so the demo autocasts only where it is native.
On a VM the hypervisor can take part of the CPU (steal): :func:`cpu_ticks` and :func:`steal_share` say how
much, so that the benchmarks can tell a slow figure from a stolen one.
"""

from __future__ import annotations

import platform
from pathlib import Path

BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


def cpu_flags(cpuinfo: str | Path = "/proc/cpuinfo") -> set[str]:
    """The CPU's feature flags (empty where /proc/cpuinfo is missing)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def cpu_model(cpuinfo: str | Path = "/proc/cpuinfo") -> str:
    """The CPU's model name as ``lscpu`` prints it (from /proc/cpuinfo; the platform's name where it is missing),
    what every figure is reported beside."""
    try:
        for line in Path(cpuinfo).read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def native_bf16(device: str = "cpu", flags: set[str] | None = None) -> bool:
    """True where bf16 arithmetic is native: a CUDA GPU that supports it, or a CPU with AMX/AVX512_BF16."""
    if device == "cuda":
        import torch  # local: for a CUDA device only; train.config, read on --help, imports this module

        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    flags = cpu_flags() if flags is None else flags
    return any(f in flags for f in BF16_CPU_FLAGS)


def cpu_ticks(stat: str | Path = "/proc/stat") -> list[int]:
    """The machine's CPU ticks so far (user, nice, system, idle, iowait, irq, softirq, steal, ...); zeros
    where the file is missing (non-Linux)."""
    try:
        with open(stat) as f:
            return [int(v) for v in f.readline().split()[1:]]
    except OSError:
        return [0] * 8


def steal_share(before: list[int], after: list[int]) -> float | None:
    """The hypervisor's share of all CPU ticks between two :func:`cpu_ticks` readings (None: nothing
    elapsed, or no steal column)."""
    total = sum(after) - sum(before)
    return (after[7] - before[7]) / total if total > 0 and len(after) > 7 else None
