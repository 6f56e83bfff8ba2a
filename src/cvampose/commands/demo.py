"""``cvampose demo``: the whole method on the embedded synthetic dataset, one command."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="synthesise, preprocess, train, predict, evaluate and report, end to end",
        description=(
            "Generate the embedded synthetic BOP dataset, crop it, train the compact CVAE and the pose heads, "
            "predict the test split with CVAM-Pose and the LUT baseline, evaluate both with the BOP19 protocol "
            "and write the report. Finished stages are skipped on a rerun. Writes OUT/summary.json."
        ),
        epilog="Example: cvampose demo --out demo_out      (about 20 minutes on 2 CPU cores; --quick: < 2 min)",
    )
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.add_argument("--quick", action="store_true", help="a tiny version in under 2 minutes (smoke test)")
    p.add_argument("--threads", type=int, metavar="N",
                   help="torch threads of the training stages (default: every available core; recorded in "
                   "summary.json as threads_used: pass that N to reproduce a summary on another machine)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cvampose.checks import check_output_dir, integer
    from cvampose.demo import main_demo

    check_output_dir(args.out, "--out")
    integer(args.threads, "--threads", low=1, allow_none=True)
    return main_demo(args.out, args.quick, args.threads)
