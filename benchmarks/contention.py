"""Compact-preset training speed in the demo's configuration, idle and beside one busy process, per thread
policy; with the net's FLOP floor from a matmul timed in the same run. Prints JSON.

    python benchmarks/contention.py [--quick] [--repeats 3] [--policies default,passive,one,auto]

Each (policy, load) cell runs in its own process (the OpenMP wait policy is read when the runtime starts),
``--repeats`` times; the JSON gives every repeat, the median and the spread (max − min) / median. The busy
process is a pure-Python spin loop at ``nice 19``, the kind of neighbour a laptop always has.
``train_compact_contended_ratio`` = crops/s beside the busy process ÷ idle, for the ``auto`` policy (the default
of ``cvampose train``). The step runs at the demo's dtype (bf16 only where native) and so does the matmul
behind the FLOP floor; each cell records the hypervisor's steal share, a VM's noise that no policy fixes.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

SRC = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src")  # this checkout's package

# policy -> (environment additions, --threads value or None)
POLICIES = {
    "default": ({"OMP_WAIT_POLICY": ""}, "2"),       # torch's default: 2 threads, libgomp's spinning waits
    "passive": ({"OMP_WAIT_POLICY": "PASSIVE"}, "2"),  # 2 threads that sleep instead of spinning at barriers
    "one": ({"OMP_WAIT_POLICY": ""}, "1"),
    "auto": ({}, None),                                 # what cvampose.threads chooses (the CLI's default)
}

_CHILD = r"""
import json, sys, time
sys.path.insert(0, {src!r})
from cvampose.threads import configure_threads
threads = configure_threads({threads})  # before torch loads OpenMP: the CLI's order
import torch
from cvampose.hardware import native_bf16
from cvampose.models import build_cvae, elbo_loss
bf16 = native_bf16("cpu")  # the demo's dtype on this machine (recipe cpu: bf16 where native)
torch.manual_seed(0)
model = build_cvae("compact", 8).train()
opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.01)
g = torch.Generator().manual_seed(0)
x = torch.rand({batch}, 3, 64, 64, generator=g); y = torch.nn.functional.one_hot(torch.randint(0, 8, ({batch},), generator=g), 8).float()
def step():
    opt.zero_grad(set_to_none=True)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        recon, mu, logvar = model(x, y)
    elbo_loss(recon, x, mu, logvar, alpha=0.1, bootstrap=1.0)["loss"].backward()
    opt.step()
step(); step()
t0 = time.perf_counter(); n = 0
while n < {steps} or time.perf_counter() - t0 < {seconds}:
    step(); n += 1
print(json.dumps({{"crops_per_s": n * {batch} / (time.perf_counter() - t0), "threads": torch.get_num_threads(),
                  "bf16": bf16}}))
"""


def _busy() -> subprocess.Popen:
    return subprocess.Popen(["nice", "-n", "19", sys.executable, "-c", "while True: pass"])


def run_cell(policy: str, contended: bool, batch: int, steps: int, seconds: float) -> dict:
    env_add, threads = POLICIES[policy]
    env = dict(os.environ)
    for k, v in env_add.items():
        if v:
            env[k] = v
        else:
            env.pop(k, None)
    from cvampose.hardware import cpu_ticks, steal_share

    code = _CHILD.format(src=SRC, threads=threads, batch=batch, steps=steps, seconds=seconds)
    busy = _busy() if contended else None
    try:
        if busy is not None:
            time.sleep(1.0)  # let the neighbour get going (and the load average see it)
        before = cpu_ticks()
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
        after = cpu_ticks()
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
    result = json.loads(out.stdout.strip().splitlines()[-1])
    result["steal"] = steal_share(before, after)  # a VM's noise that no thread policy can fix
    return result


def flop_floor(batch: int) -> dict:
    """The compact net's training FLOP per crop (forward × 3 for forward + backward) and the matmul rate of
    this CPU at the demo's dtype (bf16 where native, else fp32), measured now."""
    import torch

    from cvampose.hardware import native_bf16
    from cvampose.models import build_cvae
    from cvampose.models.flops import count_flops

    dtype = torch.bfloat16 if native_bf16("cpu") else torch.float32

    model = build_cvae("compact", 8).eval()
    x = torch.rand(1, 3, 64, 64)
    y = torch.nn.functional.one_hot(torch.zeros(1, dtype=torch.long), 8).float()
    fwd = count_flops(lambda a, b: model(a, b)[0], x, y)
    a, b = torch.rand(2048, 2048).to(dtype), torch.rand(2048, 2048).to(dtype)
    a @ b
    best = min(_timed(lambda: a @ b) for _ in range(3))
    rate = 2 * 2048**3 / best
    return {"train_gflop_per_crop": 3 * fwd / 1e9, "dtype": str(dtype).replace("torch.", ""),
            "matmul_gflops": rate / 1e9, "floor_crops_per_s": rate / (3 * fwd)}


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="Example: python benchmarks/contention.py --quick")
    ap.add_argument("--quick", action="store_true", help="shorter cells (3 s each)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batch", type=int, default=128, help="the demo's batch")
    ap.add_argument("--policies", default=",".join(POLICIES))
    args = ap.parse_args(argv)
    sys.path.insert(0, SRC)  # the parent reads cvampose too (steal, FLOPs), from the same checkout as the cells
    seconds = 3.0 if args.quick else 8.0
    cells: dict[str, dict] = {}
    for policy in args.policies.split(","):
        for contended in (False, True):
            runs = [run_cell(policy, contended, args.batch, 3, seconds) for _ in range(args.repeats)]
            speeds = [r["crops_per_s"] for r in runs]
            med = statistics.median(speeds)
            cells[f"{policy}_{'contended' if contended else 'idle'}"] = {
                "crops_per_s": speeds, "median": med, "spread": (max(speeds) - min(speeds)) / med,
                "threads": runs[0]["threads"], "bf16": runs[0]["bf16"], "steal": [r["steal"] for r in runs]}
    out: dict = {"batch": args.batch, "repeats": args.repeats, "cells": cells, **flop_floor(args.batch)}
    for policy in args.policies.split(","):
        idle, busy = cells[f"{policy}_idle"]["median"], cells[f"{policy}_contended"]["median"]
        out[f"{policy}_contended_ratio"] = busy / idle
    if "auto" in args.policies.split(","):
        out["train_compact_crops_per_s"] = cells["auto_idle"]["median"]
        out["train_compact_contended_ratio"] = out["auto_contended_ratio"]
        out["train_compact_ratio_to_floor"] = out["floor_crops_per_s"] / cells["auto_idle"]["median"]
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
