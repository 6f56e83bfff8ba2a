"""``cvampose ablate NAME``: one of the paper's ablations on the demo data."""

from __future__ import annotations

import argparse
import sys

from cvampose.devices import add_device_argument, resolve_device
from cvampose.threads import add_threads_argument, check_count
from cvampose.train.config import MAX_EPOCHS

NAMES = ("label-embedding", "alpha", "latent-dim", "pose-weight")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "ablate",
        help="run one of the paper's ablations (label embedding, alpha, latent size) on the demo data",
        description=(
            "Train, predict and evaluate every variant of one ablation on the demo's dataset and crop store "
            "(made first if missing), and write DEMO/ablations/NAME.md (a table in the paper's format) and "
            "NAME.json. Variants equal to the demo configuration reuse the demo's run. Resumable."
        ),
        epilog="Example: cvampose ablate label-embedding --demo-dir demo_out --epochs 20",
    )
    p.add_argument("name", choices=NAMES, help="which ablation")
    p.add_argument("--demo-dir", default="demo_out", help="the demo's output folder (default: demo_out)")
    p.add_argument("--epochs", type=int, default=None,
                   help=f"CVAE epochs per variant (default: the demo's) [range 1..{MAX_EPOCHS}]")
    p.add_argument("--quick", action="store_true", help="tiny data and the smoke preset (for tests)")
    add_threads_argument(p, help="torch threads of the training and prediction stages (default: every available "
                         "core), as `cvampose demo --threads`")
    add_device_argument(p, help="compute device of the training and prediction stages: cpu, cuda or cuda:N "
                        "(default: cuda if available, else cpu)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # local: numpy and the demo's stages load when the command runs, not when the CLI builds its parser
    from cvampose.checks import check_output_dir, integer
    from cvampose.demo.ablate import ablation_table, run_ablation
    from cvampose.demo.pipeline import StageFailed

    check_output_dir(args.demo_dir, "--demo-dir")
    integer(args.epochs, "--epochs", low=1, high=MAX_EPOCHS, allow_none=True)  # train cvae --epochs' range
    if args.threads is not None:
        check_count(args.threads, "--threads")
    resolve_device(args.device)

    try:
        result = run_ablation(args.name, args.demo_dir, args.epochs, args.quick, args.threads, args.device)
    except StageFailed as exc:
        print(f"cvampose ablate: error: {exc}; rerun the same command to resume", file=sys.stderr)
        return 2
    print(ablation_table(args.name, result["variants"]))
    return 0
