"""The compact training step in four forms on this machine: eager NCHW, channels_last, torch.compile and the
pose-aware step of the ``cpu`` recipe (``pose_grid``: eager, plus the auxiliary pose heads and their grid
cross-entropy at the recipe's weight). Prints JSON: crops/s (median of the timed steps), spread (max − min) /
median and the first step's seconds (for torch.compile: the compilation, which a short training must win back).

    python benchmarks/step_variants.py [--batch 128] [--steps 12] [--threads 2] [--variants eager,channels_last,compile,pose_grid]

Each variant is timed in this one process, in turn, after two untimed steps, at the dtype the demo uses here
(bf16 autocast only where the CPU has it natively).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch


def time_variant(variant: str, batch: int, steps: int, bf16: bool) -> dict:
    """Seconds per step of one variant (forward, plain-sum ELBO, with pose_grid + W x the pose terms, backward,
    AdamW step) as crops/s."""
    from cvampose.models import build_cvae, elbo_loss
    from cvampose.models.coding import HeadCoding
    from cvampose.models.rotation_grid import quaternion_to_rotmat
    from cvampose.recipes import load_recipe
    from cvampose.train.pose_aware import PoseAwareCvae, pose_terms

    torch.manual_seed(0)
    model = build_cvae("compact", 8).train()
    if variant == "pose_grid":
        model = PoseAwareCvae(model, 8, rotation="grid").train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    x = torch.rand(batch, 3, 64, 64, generator=g)
    target = x.flip(-1)
    y = torch.nn.functional.one_hot(torch.randint(0, 8, (batch,), generator=g), 8).float()
    pose_loss = None
    if variant == "pose_grid":  # the pose heads' inputs and targets, random but well-formed
        q = torch.nn.functional.normalize(torch.randn(batch, 4, generator=g), dim=1)
        pose_batch = {"label": y, "feat": torch.randn(batch, 4, generator=g), "rot_t": quaternion_to_rotmat(q),
                      "centre_t": torch.randn(batch, 2, generator=g), "dist_t": torch.randn(batch, 1, generator=g),
                      "bbox": torch.tensor([[100.0, 100.0, 80.0, 80.0]]).expand(batch, 4),
                      "K": torch.eye(3).expand(batch, 3, 3), "centre": torch.full((batch, 2), 140.0),
                      "t": torch.tensor([[0.0, 0.0, 800.0]]).expand(batch, 3)}
        coding = HeadCoding(mode="paper", rotation="allocentric")
        weight = load_recipe("cpu").resolved("train_cvae").pose_weight

        def pose_loss(out):
            return weight * pose_terms(out, pose_batch, coding, [torch.eye(3)[None]] * 8, model.pose.rotation)["pose"]
    if variant == "channels_last":
        model = model.to(memory_format=torch.channels_last)
        x, target = (a.contiguous(memory_format=torch.channels_last) for a in (x, target))
    net = torch.compile(model) if variant == "compile" else model
    times = []
    for i in range(steps + 2):
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            if pose_loss is None:
                recon, mu, logvar = net(x, y)
            else:
                recon, mu, logvar, out = net(x, y, pose_batch["feat"])
        loss = elbo_loss(recon, target, mu, logvar, alpha=0.1, bootstrap=1.0)["loss"]
        if pose_loss is not None:
            loss = loss + pose_loss(out)
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    timed = times[2:]
    med = statistics.median(timed)
    return {"crops_per_s": batch / med, "spread": (max(timed) - min(timed)) / med, "first_step_s": times[0]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="Example: python benchmarks/step_variants.py --variants eager,channels_last")
    ap.add_argument("--batch", type=int, default=128, help="the demo's batch")
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--variants", default="eager,channels_last,compile,pose_grid")
    args = ap.parse_args(argv)
    from cvampose.hardware import native_bf16

    torch.set_num_threads(args.threads)
    bf16 = native_bf16("cpu")
    out = {"batch": args.batch, "threads": args.threads, "bf16": bf16, "variants": {}}
    for variant in args.variants.split(","):
        if variant not in ("eager", "channels_last", "compile", "pose_grid"):
            ap.error(f"--variants: unknown variant {variant!r}")
        out["variants"][variant] = time_variant(variant, args.batch, args.steps, bf16)
    eager = out["variants"].get("eager")
    if eager:
        out["ratio_to_eager"] = {k: v["crops_per_s"] / eager["crops_per_s"] for k, v in out["variants"].items()}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
