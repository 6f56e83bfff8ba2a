"""``cvampose demo``: the whole method on the embedded synthetic dataset (or on the user's meshes), one command."""

from __future__ import annotations

import argparse

from cvampose.demo.sizes import SIZE_NAMES, size_named, sizes_table
from cvampose.devices import add_device_argument, resolve_device
from cvampose.errors import CvamInputError
from cvampose.recipes import load_recipe
from cvampose.threads import add_threads_argument, check_count

MAX_MINUTES = 10080.0  # a week: more than the largest size takes anywhere (the 16x demo is ~1.5 h on 2 cores)


def add_parser(sub: argparse._SubParsersAction) -> None:
    epochs = load_recipe("cpu").resolved("train_cvae").resolved_epochs()
    p = sub.add_parser(
        "demo",
        help="synthesise, preprocess, train, predict, evaluate and report, end to end",
        description=(
            "Generate the embedded synthetic BOP dataset, crop it, train the compact CVAE and the pose heads,\n"
            "predict the test split with CVAM-Pose and the LUT baseline, refine both with the objects' meshes\n"
            "(the cpu recipe; also kept unrefined, --no-refine), evaluate all with the BOP19 protocol and write\n"
            "the report. Without --size it first measures this machine (~30 s), prints the predicted\n"
            "minutes of every size and runs the largest predicted to take at most 90 % of --minutes (the rest\n"
            "is headroom for the prediction). The size is recorded in OUT/demo_size.json before the first\n"
            "stage: a rerun resumes it, skipping the finished stages.\n"
            "Writes OUT/summary.json (AR refined and unrefined, the refinement's seconds, size, calibration,\n"
            "predicted and actual minutes).\n"
            "With --models MESHES the objects are yours: a BOP models/ folder (models_info.json, obj_NNNNNN.ply)\n"
            "or PLY/OBJ files in millimetres. They are checked first (ids, units, vertex colours, surfaces,\n"
            "symmetries: one line each; metres, duplicate ids or an empty mesh stop with one error line), then\n"
            "the same stages run on OUT/objects; OUT/run is what `cvampose predict` and Predictor.from_run take\n"
            "for your own images of those objects.\n\n"
            "Sizes (each next one doubles the training images at the same epochs; the test split is the same):\n"
            + sizes_table(epochs)
        ),
        epilog=("Example: cvampose demo --out demo_out      (the largest size that fits 20 minutes here, with headroom)\n"
                "         cvampose demo --out demo_4x --size 4x\n"
                "         cvampose demo --models my_cad/models --out mine --size 1x   (your objects)\n"
                "         cvampose demo --out demo_quick --quick   (a tiny version in under 2 minutes)"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.add_argument("--size", default=None, metavar="SIZE",
                   help=f"run this size ({', '.join(SIZE_NAMES)}) without choosing by --minutes")
    p.add_argument("--minutes", type=float, default=None, metavar="M",
                   help="choose the largest size predicted to finish within 90 %% of M minutes (default: 20) "
                        f"[range (0, {MAX_MINUTES:g}]; not with --size or --quick]")
    p.add_argument("--calibrate", action="store_true",
                   help="with --size: measure the machine anyway, to print and record the predicted minutes (not "
                        "with --quick)")
    p.add_argument("--quick", action="store_true", help="a tiny version in under 2 minutes (smoke test; no calibration)")
    p.add_argument("--models", metavar="MESHES", default=None,
                   help="your objects instead of the procedural ones: a BOP models/ folder with models_info.json, "
                        "or PLY/OBJ files in mm (ids from obj_NNNNNN names, else 1..N in name order)")
    add_threads_argument(p, help="torch threads of the training and prediction stages (default: every available "
                         "core; recorded in summary.json as threads_used: pass that N to reproduce a summary on "
                         "another machine)")
    add_device_argument(p, help="compute device of the training and prediction stages: cpu, cuda or cuda:N "
                        "(default: cuda if available, else cpu)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # local: numpy and the demo's stages load when the command runs, not when the CLI builds its parser
    from cvampose.checks import check_output_dir, finite_number
    from cvampose.demo.demo import DEFAULT_MINUTES, main_demo

    check_output_dir(args.out, "--out", inputs=(args.models,))
    if args.threads is not None:
        check_count(args.threads, "--threads")
    resolve_device(args.device)
    finite_number(args.minutes, "--minutes", low=0, low_open=True, high=MAX_MINUTES, allow_none=True)
    # flags that cannot apply together are refused (as a settings flag typed where it does nothing is)
    if args.size is not None:
        if args.quick:
            raise CvamInputError(None, "--size", "cannot be combined with --quick (the quick demo has one size)")
        size_named(args.size)
    if args.minutes is not None and (args.quick or args.size is not None):
        raise CvamInputError(None, "--minutes", f"chooses a size: it does nothing with {'--quick' if args.quick else '--size'}")
    if args.calibrate and args.quick:
        raise CvamInputError(None, "--calibrate", "the quick demo runs no calibration: drop --calibrate or --quick")
    minutes = args.minutes if args.minutes is not None else DEFAULT_MINUTES
    return main_demo(args.out, args.quick, args.threads, args.device, size=args.size, minutes=minutes,
                     calibrate=args.calibrate, models=args.models)
