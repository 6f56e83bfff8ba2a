"""The pose heads' training step in fp32 and under bf16 autocast, printed as JSON: microseconds per row of the
``cpu`` recipe's grid rotation head and centre head (minibatches of 1,024), and each bf16 figure as a
ratio to the fp32 one measured in the same run. ``train heads`` takes bf16 where the device has it natively
(AMX / AVX512_BF16 CPUs, bf16 GPUs); on a CPU without it torch emulates bf16 and the ratio is far above 1.

    python benchmarks/heads_step.py [--quick] [--steps 30] [--device cpu|cuda] [--threads N]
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


def step_seconds(head: str, bf16: bool, steps: int, device: torch.device) -> float:
    """The median seconds of one AdamW step of ``head`` (rotation or centre) at the cpu recipe's widths."""
    from cvampose.demo.calibration import heads_config_for
    from cvampose.models.heads import PoseHeads
    from cvampose.models.rotation_grid import soft_label_cross_entropy
    from cvampose.recipes import load_recipe

    settings = load_recipe("cpu").resolved("train_heads")
    torch.manual_seed(0)
    heads = PoseHeads(heads_config_for(settings, 256, 8)).to(device)
    module = getattr(heads, head)
    rows = int(settings.batch_size)
    mu = torch.randn(rows, 256, device=device)
    y = torch.nn.functional.one_hot(torch.randint(0, 8, (rows,)), 8).float().to(device)
    feat, target = torch.randn(rows, 4, device=device), torch.randn(rows, 2, device=device)
    cells = torch.randint(0, int(settings.rotation_cells), (rows, 128), device=device)
    p = torch.softmax(torch.randn(rows, 128, device=device), dim=1)
    opt = torch.optim.AdamW(module.parameters(), lr=float(settings.lr))
    seconds = []
    for i in range(steps + 3):  # 3 warm-up steps
        _sync(device)
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            out = module(mu, y) if head == "rotation" else module(mu, feat, y)
        loss = (soft_label_cross_entropy(out.float(), cells, p) if head == "rotation"
                else (out.float() - target).abs()).mean()
        loss.backward()
        opt.step()
        _sync(device)
        if i >= 3:
            seconds.append(time.perf_counter() - t0)
    return statistics.median(seconds)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--quick", action="store_true", help="5 timed steps per figure")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if args.quick:
        args.steps = 5
    from cvampose.hardware import native_bf16

    rows = 1024
    out: dict = {"device": str(device), "torch_threads": torch.get_num_threads(),
                 "native_bf16": native_bf16(device.type)}
    for head in ("rotation", "centre"):
        fp32 = step_seconds(head, False, args.steps, device)
        bf16 = step_seconds(head, True, args.steps, device)
        out[head] = {"fp32_us_per_row": round(1e6 * fp32 / rows, 2), "bf16_us_per_row": round(1e6 * bf16 / rows, 2),
                     "bf16_ratio": round(bf16 / fp32, 3)}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
