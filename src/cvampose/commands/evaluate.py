"""``cvampose evaluate``: BOP19 pose evaluation (VSD, MSSD, MSPD, AR) of a results CSV on a dataset split."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="BOP19 evaluation of a results CSV: AR_VSD, AR_MSSD, AR_MSPD, AR per object",
        description=(
            "Evaluate the pose estimates of a BOP19 results CSV on a BOP dataset split as the BOP toolkit's "
            "eval_bop19_pose.py does: the top inst_count estimates per target, VSD/MSSD/MSPD against the GT "
            "instances, greedy matching by score, recall pooled over all targets (misses count), AR = mean of "
            "AR_VSD, AR_MSSD and AR_MSPD. --protocol paper reproduces the CVAM-Pose authors' script instead "
            "(targets without any estimate dropped, recall averaged per object, then over objects)."
        ),
        epilog="Example: cvampose evaluate data/synth out/cvampose_synth-test.csv --out out/eval.json",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dataset", help="BOP dataset folder (camera.json, models_eval/, SPLIT/, test_targets_bop19.json)")
    p.add_argument("results", help="BOP19 results CSV (scene_id,im_id,obj_id,score,R,t,time)")
    p.add_argument("--split", default="test", help="split folder to evaluate on (default: test)")
    p.add_argument("--out", default=None, help="write the full result (scores, recalls, per-target records) as JSON")
    p.add_argument("--protocol", choices=("bop", "paper"), default="bop", help="bop (default) or paper")
    p.add_argument("--workers", type=int, default=None, help="processes (default: min(cpu count, 4))")
    p.add_argument(
        "--targets",
        default=None,
        help="targets JSON file (default: DATASET/test_targets_bop19.json)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def csv_line_numbers(path) -> list[int]:
    """Line numbers (1-based) of the data rows of a results CSV: non-blank lines after the header."""
    with open(path, encoding="utf-8", errors="replace") as f:
        return [n for n, line in enumerate(f, start=1) if n > 1 and line.strip()]


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from cvampose import fileio
    from cvampose.bop.dataset import BopDataset
    from cvampose.bop.files import read_test_targets
    from cvampose.bop.results import read_results_csv
    from cvampose.checks import check_input_file, check_output_file
    from cvampose.errors import CvamInputError
    from cvampose.eval.bop19 import evaluate_bop19, format_table, validate_estimates

    if args.workers is not None and args.workers < 1:
        raise CvamInputError(None, "--workers", f"must be at least 1, got {args.workers}")
    check_input_file(args.results, "RESULTS", "results CSV")
    if args.out:
        check_output_file(args.out, "--out", inputs=(args.dataset,))
    dataset = BopDataset(args.dataset, split=args.split)
    estimates = read_results_csv(args.results)
    lines = csv_line_numbers(args.results)
    validate_estimates(dataset, estimates, args.results, lines if len(lines) == len(estimates) else None)
    targets = None
    if args.targets is not None:
        if not Path(args.targets).is_file():
            raise CvamInputError(args.targets, None, "targets file not found")
        targets = read_test_targets(args.targets)
    result = evaluate_bop19(
        dataset, estimates, protocol=args.protocol, workers=args.workers, progress=not args.quiet, targets=targets
    )
    result["dataset"] = str(dataset.root)
    result["split"] = dataset.split
    result["results_file"] = str(args.results)
    print(format_table(result))
    if args.out:
        out = dict(result)
        out["per_object"] = {str(k): v for k, v in result["per_object"].items()}
        fileio.write_json(args.out, out)
        print(f"wrote {args.out}")
    return 0
