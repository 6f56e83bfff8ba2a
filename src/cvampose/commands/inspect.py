"""``cvampose inspect DATASET``: validate a BOP dataset folder and print a summary (or JSON)."""

from __future__ import annotations

import argparse
import json
import sys

from cvampose.errors import CvamInputError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "inspect",
        help="validate a BOP dataset folder and summarise one split",
        description=(
            "Validate one split of a BOP dataset folder (every JSON parses and is well formed, GT objects are in "
            "models_info, scene_gt and scene_gt_info agree, rgb files exist for a sample, test targets and "
            "detections refer to known images and objects) and print a summary: objects with diameters and "
            "symmetries, scenes, images, instances per object, a visib_fract histogram. Exit code 2 if a problem "
            "is found (the first one is printed as one line on stderr)."
        ),
        epilog="Example: cvampose inspect data/lmo --split test --json",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dataset", metavar="DATASET", help="BOP dataset folder (holds camera.json, models/, SPLIT/)")
    p.add_argument("--split", default="test",
                   help="split to inspect (default: test, the dataset's default test folder, e.g. test_primesense "
                        "for tless; or a folder: train_pbr, test_kinect)")
    p.add_argument("--dataset-name", default=None,
                   help="BOP dataset name (lmo, tless, ycbv, itodd, ...; default: the folder's name)")
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.add_argument(
        "--detections",
        metavar="FILE",
        action="append",
        default=None,
        help="BOP'22 detections JSON to check (repeatable; default: DATASET/detections/*.json if present)",
    )
    p.add_argument("--rgb-sample", type=int, default=5, metavar="N",
                   help="rgb files checked per scene, evenly spaced (default: 5) [range 0..1000000]")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # local: numpy and the BOP readers load when the command runs, not when the CLI builds its parser
    from cvampose.bop.inspect import format_summary, inspect_dataset
    from cvampose.checks import integer

    integer(args.rgb_sample, "--rgb-sample", low=0, high=1_000_000)
    report = inspect_dataset(
        args.dataset,
        args.split,
        detections=args.detections,
        rgb_sample=args.rgb_sample,
        progress=not args.quiet and sys.stderr.isatty(),
        dataset_name=args.dataset_name,
    )
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(format_summary(report))
    if report["n_problems"]:
        first = report["problems"][0]
        more = report["n_problems"] - 1
        suffix = f" (and {more} more problem{'s' if more > 1 else ''}; see the summary)" if more else ""
        raise CvamInputError(first["path"], first["field"], first["problem"] + suffix)
    return 0
