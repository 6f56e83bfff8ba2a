"""Training speed, printed as JSON: compact-preset training crops/s, paper-preset ms per crop for
forward+backward, and the paper encoder's eager forward ms per crop (with its FLOP floor on this machine,
from a 2048³ matmul measured in the same run, and the ratio to that floor).

    python benchmarks/train.py [--quick] [--device cpu|cuda|cuda:N] [--labels 8] [--bf16] [--threads N]

Timings on a shared CPU are noisy; every figure is the median of the timed steps.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _batch(cfg, batch: int, device: torch.device):
    g = torch.Generator().manual_seed(0)
    x = torch.rand(batch, 3, cfg.input_size, cfg.input_size, generator=g)
    labels = torch.randint(0, cfg.num_labels, (batch,), generator=g)
    y = torch.nn.functional.one_hot(labels, cfg.num_labels).float()
    return x.to(device), x.flip(-1).to(device), y.to(device)


def train_steps(preset: str, labels: int, batch: int, steps: int, device: torch.device, bf16: bool) -> list[float]:
    """Seconds per training step (forward + bootstrapped ELBO + backward + AdamW step)."""
    from cvampose.models import build_cvae, elbo_loss

    torch.manual_seed(0)
    model = build_cvae(preset, labels).to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.01)
    x, t, y = _batch(model.config, batch, device)
    times = []
    for i in range(steps + 1):  # first step is warm-up
        _sync(device)
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            recon, mu, logvar = model(x, y)
        elbo_loss(recon, t, mu, logvar, alpha=0.1, bootstrap=0.25)["loss"].backward()
        opt.step()
        _sync(device)
        if i:
            times.append(time.perf_counter() - t0)
    return times


def encoder_forward(labels: int, batch: int, reps: int, device: torch.device) -> tuple[list[float], int]:
    """Seconds per eager paper-encoder forward (eval, no grad) and its FLOPs per crop."""
    from cvampose.models import build_cvae
    from cvampose.models.flops import count_flops

    torch.manual_seed(0)
    model = build_cvae("paper", labels).to(device).eval()
    x, _, y = _batch(model.config, batch, device)
    flops = count_flops(model.encode, x[:1], y[:1])
    times = []
    with torch.no_grad():
        for i in range(reps + 1):
            _sync(device)
            t0 = time.perf_counter()
            model.encode(x, y)
            _sync(device)
            if i:
                times.append(time.perf_counter() - t0)
    return times, flops


def matmul_gflops(device: torch.device, n: int = 2048, reps: int = 3) -> float:
    """fp32 GFLOP/s of an n³ matrix product (the machine's practical dense floor)."""
    a = torch.rand(n, n, device=device)
    b = torch.rand(n, n, device=device)
    a @ b
    best = float("inf")
    for _ in range(reps):
        _sync(device)
        t0 = time.perf_counter()
        a @ b
        _sync(device)
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="Example: python benchmarks/train.py --quick")
    ap.add_argument("--quick", action="store_true", help="fewer steps")
    ap.add_argument("--device", default=None, metavar="DEV", help="cpu, cuda or cuda:N (default: cuda if available)")
    ap.add_argument("--labels", type=int, default=8)
    ap.add_argument("--bf16", action="store_true", help="bfloat16 autocast for the training steps")
    ap.add_argument("--compact-batch", type=int, default=32)
    ap.add_argument("--paper-batch", type=int, default=2)
    ap.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    args = ap.parse_args(argv)
    from cvampose.devices import resolve_device

    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    compact_steps = 8 if args.quick else 30
    paper_steps = 2 if args.quick else 4

    ct = train_steps("compact", args.labels, args.compact_batch, compact_steps, device, args.bf16)
    pt = train_steps("paper", args.labels, args.paper_batch, paper_steps, device, args.bf16)
    et, enc_flops = encoder_forward(args.labels, args.paper_batch, paper_steps, device)
    gflops = matmul_gflops(device)
    enc_ms = statistics.median(et) / args.paper_batch * 1e3
    floor_ms = enc_flops / (gflops * 1e9) * 1e3
    out = {
        "device": str(device), "torch_threads": torch.get_num_threads(), "bf16": args.bf16, "labels": args.labels,
        "compact_train_crops_per_s": args.compact_batch / statistics.median(ct),
        "compact_batch": args.compact_batch, "compact_steps": len(ct),
        "paper_train_ms_per_crop": statistics.median(pt) / args.paper_batch * 1e3,
        "paper_batch": args.paper_batch, "paper_steps": len(pt),
        "paper_encoder_forward_ms_per_crop": enc_ms,
        "paper_encoder_gflop_per_crop": enc_flops / 1e9,
        "matmul_2048_gflops": gflops,
        "paper_encoder_floor_ms_per_crop": floor_ms,
        "paper_encoder_ratio_to_floor": enc_ms / floor_ms,
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
