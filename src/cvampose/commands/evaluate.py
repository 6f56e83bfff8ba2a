"""``cvampose evaluate``: BOP19 pose evaluation (VSD, MSSD, MSPD, AR) of a results CSV on a dataset split."""

from __future__ import annotations

import argparse
from pathlib import Path

from cvampose.bop.conventions import DATASETS, name_from_root
from cvampose.errors import CvamInputError
from cvampose.threads import add_threads_argument, available_cores, check_count, configure_threads, count_range_text


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="BOP19 evaluation of a results CSV: AR_VSD, AR_MSSD, AR_MSPD, AR per object",
        description=(
            "Evaluate the pose estimates of a BOP19 results CSV on a BOP dataset split as the BOP toolkit's "
            "eval_bop19_pose.py does: the top inst_count estimates per target, VSD/MSSD/MSPD against the GT "
            "instances, greedy matching by score, recall pooled over all targets (misses count), AR = mean of "
            "AR_VSD, AR_MSSD and AR_MSPD. The dataset's conventions (VSD delta: itodd 5 mm, else 15 mm; the "
            "image width MSPD scales with; models_eval/) come from --dataset-name, else the CSV's name "
            "(METHOD_DATASET-SPLIT.csv, as the toolkit reads it), else the folder's name; a CSV naming another "
            "dataset than the folder or --dataset-name is refused.\n\n"
            "--protocol paper --detections DET.json reproduces the CVAM-Pose authors' scripts instead: per "
            "target of test_targets_bop19.json, the first detection in file order with score > 0.9 (targets "
            "without one are dropped); every GT instance of the object in the image is scored against the "
            "target's one estimate (its highest-scoring CSV row; none = a miss that still counts); VSD on the "
            "ten diagonal settings (tau_i, threshold_i) only, not the 10 x 10 grid; no sphere shortcuts; recall "
            "per object, then the mean over the objects with a kept target. Without --detections the targets "
            "with a CSV row are kept. Use it to compare with the paper's table; the BOP protocol is the default."
        ),
        epilog=(
            "Example: cvampose evaluate data/tless out/cvam_tless-test.csv --eval-dir out/eval\n"
            "         cvampose evaluate data/lmo out/cvam_lmo-test.csv --protocol paper "
            "--detections data/lmo/detections/cosypose_lmo-test.json"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dataset", help="BOP dataset folder (camera file, models_eval/, SPLIT/, test_targets_bop19.json)")
    p.add_argument("results", help="BOP19 results CSV (scene_id,im_id,obj_id,score,R,t,time)")
    p.add_argument("--split", default=None,
                   help="split to evaluate on (default: the CSV name's SPLIT part, else test; test on tless is "
                        "test_primesense)")
    p.add_argument("--dataset-name", default=None,
                   help="BOP dataset name (lmo, tless, ycbv, itodd, ...; default: from the CSV's name, else the "
                        "folder's)")
    p.add_argument("--out", default=None, help="write the full result (scores, recalls, per-target records) as JSON")
    p.add_argument("--eval-dir", default=None, metavar="DIR",
                   help="also write DIR/METHOD_DATASET-SPLIT/scores_bop19.json with the BOP toolkit's keys")
    p.add_argument("--protocol", choices=("bop", "paper"), default="bop",
                   help="bop (default, the BOP toolkit) or paper (the authors' scripts, see above)")
    p.add_argument("--detections", default=None, metavar="DET.json",
                   help="--protocol paper: the BOP'22 detections the targets were cropped from")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help=f"processes (default: every available core) {count_range_text()}")
    add_threads_argument(p)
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


def dataset_and_split(dataset_root: str, results: str, dataset_name: str | None, split: str | None
                      ) -> tuple[str, str]:
    """The dataset name and split to evaluate ``results`` on: ``dataset_name``, else the CSV name's dataset
    part, else the folder's name; ``split``, else the name's split part, else ``test``. A CSV whose dataset part
    contradicts ``dataset_name`` or a folder named like a known BOP dataset is a CvamInputError."""
    # local: numpy, not when the CLI builds its parser
    from cvampose.bop.results import check_results_name_matches, results_name_parts

    parts = results_name_parts(results)
    folder = name_from_root(dataset_root)
    if dataset_name is None:
        check_results_name_matches(results, folder)  # `cvam_my-data-test.csv` is not dataset `my`, split `data`
    claimed = dataset_name or (folder if folder in DATASETS else None)
    if parts is not None and claimed is not None and parts.dataset != claimed:
        source = "--dataset-name" if dataset_name else f"the folder {dataset_root}"
        raise CvamInputError(results, "file name", f"names dataset {parts.dataset!r} but {source} is {claimed!r} "
                             f"(BOP results are named METHOD_{claimed}-SPLIT.csv)")
    name = dataset_name or (parts.dataset if parts is not None else folder)
    if split is None:
        split = parts.split_folder if parts is not None else "test"
    return name, split


def scores_bop19(result: dict, estimates) -> dict:
    """The toolkit's ``scores_bop19.json`` content: its five keys, from an evaluation result and the CSV rows
    (mean time per image over the CSV's images; -1 if a time is missing or negative, as the toolkit)."""
    times: dict[tuple[int, int], float] = {}
    available = True
    for e in estimates:
        if float(e.time) < 0:
            available = False
            continue
        times.setdefault((int(e.scene_id), int(e.im_id)), float(e.time))
    mean_time = sum(times.values()) / len(times) if available and times else -1.0
    return {
        "bop19_average_recall": float(result["AR"]),
        "bop19_average_recall_mspd": float(result["AR_MSPD"]),
        "bop19_average_recall_mssd": float(result["AR_MSSD"]),
        "bop19_average_recall_vsd": float(result["AR_VSD"]),
        "bop19_average_time_per_image": float(mean_time),
    }


def run(args: argparse.Namespace) -> int:
    # local: numpy and the BOP readers load when the command runs, not when the CLI builds its parser
    from cvampose import fileio
    from cvampose.bop.dataset import BopDataset
    from cvampose.bop.detections import read_detections
    from cvampose.bop.files import read_test_targets
    from cvampose.bop.results import read_results_csv
    from cvampose.checks import check_input_file, check_output_dir, check_output_file
    from cvampose.eval.bop19 import evaluate_bop19, format_table, validate_estimates

    if args.workers is not None:
        check_count(args.workers, "--workers")
    configure_threads(args.threads, torch_threads=False)
    check_input_file(args.results, "RESULTS", "results CSV")
    inputs = (args.dataset, args.results, args.targets, args.detections)
    if args.out:
        check_output_file(args.out, "--out", inputs=inputs)
    if args.eval_dir:
        check_output_dir(args.eval_dir, "--eval-dir", inputs=inputs)
    if args.detections is not None and args.protocol != "paper":
        raise CvamInputError(args.detections, "--detections", "only the paper protocol reads detections")
    name, split = dataset_and_split(args.dataset, args.results, args.dataset_name, args.split)
    dataset = BopDataset(args.dataset, split=split, dataset_name=name)
    estimates = read_results_csv(args.results)
    lines = csv_line_numbers(args.results)
    validate_estimates(dataset, estimates, args.results, lines if len(lines) == len(estimates) else None)
    targets = None
    if args.targets is not None:
        if not Path(args.targets).is_file():
            raise CvamInputError(args.targets, None, "targets file not found")
        targets = read_test_targets(args.targets)
    detections = None
    if args.detections is not None:
        if not Path(args.detections).is_file():
            raise CvamInputError(args.detections, None, "detection file not found")
        detections = read_detections(args.detections, known_obj_ids=dataset.obj_ids)
    workers = args.workers if args.workers is not None else available_cores()
    result = evaluate_bop19(dataset, estimates, protocol=args.protocol, workers=workers,
                            progress=not args.quiet, targets=targets, detections=detections)
    result.update(dataset=str(dataset.root), dataset_name=dataset.name, split=dataset.split,
                  results_file=str(args.results))
    print(format_table(result))
    if args.out:
        out = dict(result)
        out["per_object"] = {str(k): v for k, v in result["per_object"].items()}
        fileio.write_json(args.out, out)
        print(f"wrote {args.out}")
    if args.eval_dir:
        path = Path(args.eval_dir) / Path(args.results).name.split(".")[0] / "scores_bop19.json"
        fileio.write_json(path, scores_bop19(result, estimates))
        print(f"wrote {path}")
    return 0
