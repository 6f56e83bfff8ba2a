"""``cvampose predict``: a trained run + a BOP split + a detection file → a BOP19 results CSV."""

from __future__ import annotations

import argparse
import logging
import sys
import warnings
from pathlib import Path

from cvampose.devices import add_device_argument, resolve_device
from cvampose.errors import CvamInputError
from cvampose.refine.config import RefineSettings
from cvampose.settings_cli import add_stage_arguments, explicit_values, print_config, resolve_settings
from cvampose.threads import add_threads_argument, available_cores, check_count, configure_threads


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "predict",
        help="estimate poses for a BOP split from 2D detections (BOP19 results CSV)",
        description=(
            "Crop every detection of every image, encode it with the run's CVAE and regress the pose with its "
            "heads (--method cvam) or look it up in the training codebook (--method lut, the AAE-style "
            "baseline). Writes a BOP19 results CSV whose `time` column is the measured seconds per image "
            "(reading, cropping, networks; not the detector). Detections of objects the run was not trained "
            "on are ignored; all others are kept, so the evaluation's top-inst_count rule selects.\n\n"
            "Refinement (the refine settings below; on where the run's recipe turns it on, as cpu does; off for "
            "the paper recipe): every detection's candidate poses (the heads' pose, the rotation head's modes and "
            "the codebook's nearest training poses; --method lut: the LUT's nearest poses) are rendered with the "
            "object's mesh from DATASET/models/ and scored against the image, and the best is refined by a "
            "search over rotation and translation. --no-refine gives the heads' (or the LUT's) poses as they "
            "are. --recipe defaults to the run's own recipe."
        ),
        epilog=(
            "Example: cvampose predict demo_out/run demo_out/synlmo --split test "
            "--detections demo_out/synlmo/detections/synth-detector_test.json --out demo_out/run/results/\n"
            "         cvampose predict RUN DATA --detections DET.json --out RUN/results/ --heads heads-nolabels "
            "--device cuda:0\n"
            "         cvampose predict RUN DATA --detections DET.json --out RUN/results/ --hypotheses 5\n"
            "         cvampose predict RUN DATA --detections DET.json --out RUN/results/ --no-refine\n"
            "         cvampose predict RUN DATA --detections DET.json --out RUN/results/ --method lut --refine "
            "--workers 2"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run", metavar="RUN", help="run folder (config.json, cvae/, heads/, latents/)")
    p.add_argument("dataset", metavar="DATASET", help="BOP dataset folder")
    p.add_argument("--split", default="test",
                   help="split to predict (default: test, the dataset's default test folder, e.g. test_primesense)")
    p.add_argument("--dataset-name", default=None,
                   help="BOP dataset name (lmo, tless, ycbv, itodd, ...; default: the folder's name); it names the CSV")
    p.add_argument("--detections", required=True, help="BOP'22 default-detection JSON")
    p.add_argument("--out", required=True,
                   help="results CSV; a folder (existing, or ending with /) gets METHOD_DATASET-SPLIT.csv inside")
    p.add_argument("--method", choices=("cvam", "lut"), default="cvam",
                   help="cvam: the regression heads (default); lut: the AAE-style nearest-code baseline")
    p.add_argument("--heads", default="heads", metavar="NAME",
                   help="the heads folder inside RUN, as `train heads --heads` wrote it (default: heads)")
    p.add_argument("--score-min", type=float, default=None, help="drop detections scoring below this")
    p.add_argument("--hypotheses", type=int, default=0, metavar="K",
                   help="also write the K most likely poses of every estimate, with probabilities, to "
                        "NAME_hypotheses.json beside the CSV (the rotation head's modes, also for heads that "
                        "re-rank the LUT's poses; --method cvam)")
    p.add_argument("--protocol", choices=("bop", "paper"), default="bop",
                   help="bop: every detection (default); paper: per target of test_targets_bop19.json only the "
                        "first detection in file order with score > 0.9, as the authors' detection_bop.py")
    add_device_argument(p, help="compute device: cpu, cuda or cuda:N (default: cuda if available, else cpu; "
                        "cpu with --backend onnx)")
    add_threads_argument(p)
    p.add_argument("--backend", choices=("torch", "onnx"), default="torch",
                   help="torch (default) or onnx: encoder + heads as one ONNX graph under ONNX Runtime on the CPU "
                        "(needs pip install 'cvampose[onnx]'; exported to RUN/export/ on first use)")
    p.add_argument("--onnx", default=None, help="with --backend onnx: a file from `cvampose export` of this run")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="processes that refine, an image each at a time (default: every available core)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_stage_arguments(p.add_argument_group("refinement (recipe section refine)"), RefineSettings, "refine")
    p.set_defaults(func=run)


def refine_settings(args: argparse.Namespace, run_recipe: str | None) -> RefineSettings:
    """The refinement settings of ``predict``: ``--recipe`` (default: the recipe the run was trained with)
    < ``--config`` < typed flags."""
    return resolve_settings(RefineSettings, "refine", args.recipe or run_recipe, explicit_values(args, RefineSettings),
                            args.config)


def output_path(out: str, method: str, dataset_name: str, split: str) -> Path:
    """Where the CSV goes: ``OUT`` itself, or ``OUT/METHOD_DATASET-SPLIT.csv`` if OUT is a folder or ends with /
    (``split`` is the name's SPLIT part: ``test`` for T-LESS' test_primesense, as the BOP toolkit reads it)."""
    from cvampose.bop.results import results_filename  # local: numpy, not when the CLI builds its parser

    if out.endswith(("/", "\\")) or Path(out).is_dir():
        return Path(out) / results_filename(method, dataset_name, split)
    return Path(out)


def run(args: argparse.Namespace) -> int:
    # local: torch and numpy load when the command runs, not when the CLI builds its parser
    from cvampose.bop.dataset import BopDataset
    from cvampose.bop.detections import read_detections, require_detections
    from cvampose.checks import check_output_file, finite_number
    from cvampose.eval.paper import first_confident_detections
    from cvampose.inference.hypotheses import HYPOTHESES_SUFFIX, hypotheses_path, write_results
    from cvampose.inference.predict import Predictor
    from cvampose.inference.refining import run_recipe_name
    from cvampose.run.folder import Run

    resolve_device(args.device)  # refused before any work
    run_recipe = run_recipe_name(Run.open(args.run))
    settings = refine_settings(args, run_recipe)
    if args.print_config:
        print_config(settings, "predict", args.recipe or run_recipe)
        return 0
    typed_refine = explicit_values(args, RefineSettings).get("refine")
    if typed_refine and args.backend == "onnx":
        raise CvamInputError(None, "--refine", "the refinement's candidates come from the torch heads: use "
                             "--backend torch, or --no-refine")
    workers = check_count(args.workers, "--workers") if args.workers is not None else available_cores()
    configure_threads(args.threads)
    finite_number(args.score_min, "--score-min", allow_none=True)
    dataset = BopDataset(args.dataset, split=args.split, dataset_name=args.dataset_name)
    out = output_path(args.out, args.method, dataset.name, dataset.results_split)
    onnx = [args.onnx, Path(args.onnx).with_suffix(".json")] if args.onnx else []
    if out.name.endswith(HYPOTHESES_SUFFIX):
        raise CvamInputError(out, "--out", f"is the name of a results CSV's hypotheses file "
                             f"({out.name[:-len(HYPOTHESES_SUFFIX)]}.csv's): name the CSV, e.g. METHOD_DATASET-SPLIT.csv")
    # the CSV and its hypotheses file are one output: both written (--hypotheses), or the CSV and an earlier
    # CSV's hypotheses file removed
    check_output_file(out, "--out", inputs=(args.dataset, args.detections, *onnx, *Run(args.run).inputs()),
                      companions=(hypotheses_path(out),))
    det_path = Path(args.detections)
    if not det_path.is_file():
        raise CvamInputError(det_path, None, "detection file not found")
    detections = read_detections(det_path, known_obj_ids=dataset.obj_ids)
    if args.protocol == "paper":
        detections = [detections[i] for i in sorted(first_confident_detections(detections, dataset.test_targets()).values())]
    require_detections(detections, det_path, dataset.images(),
                       what="scoring > 0.9 for a target (--protocol paper)" if args.protocol == "paper" else "")
    device = "cpu" if args.backend == "onnx" and args.device is None else args.device
    predictor = Predictor.from_run(args.run, device=device, heads=args.heads, method=args.method,
                                   backend=args.backend, onnx_path=args.onnx, refine=settings)
    require_detections(detections, det_path, obj_ids=predictor.label_of)
    predictor.check_hypotheses(args.hypotheses, "--hypotheses")  # at most what the run's rotation head gives
    if args.hypotheses and predictor.rerank_lut is not None:
        logging.getLogger("cvampose").warning(
            "%s re-ranks the LUT's poses (rotation_decoder: rerank): the CSV's R is the re-ranked pose, the "
            "first hypothesis the grid head's own rotation", Run(args.run).heads_dir(args.heads))
    if args.backend == "onnx" and typed_refine is None and settings.refine:
        logging.getLogger("cvampose").warning("the onnx backend does not refine (its graph ends at the heads): "
                                              "poses as the heads give them")
    n_known = sum(1 for d in detections if d.obj_id in predictor.label_of)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        hypotheses: list = []
        estimates = predictor.predict_many(dataset, detections, progress=not args.quiet,
                                           score_min=args.score_min, hypotheses=args.hypotheses,
                                           hypotheses_out=hypotheses if args.hypotheses else None,
                                           refine=typed_refine, workers=workers)
    if args.hypotheses and predictor.last_refined:
        logging.getLogger("cvampose").warning(
            "the CSV's poses are refined, the hypotheses are the rotation head's (at the refined t): the first "
            "hypothesis need not be the CSV's R (--no-refine for the heads' poses)")
    for w in caught[:20]:
        print(f"cvampose predict: warning: {w.message}", file=sys.stderr)
    if len(caught) > 20:
        print(f"cvampose predict: warning: ... {len(caught) - 20} more skipped detections", file=sys.stderr)
    write_results(out, estimates, hypotheses if args.hypotheses else None)
    n_img = len({(e.scene_id, e.im_id) for e in estimates})
    mean_t = sum({(e.scene_id, e.im_id): e.time for e in estimates}.values()) / max(n_img, 1)
    refined = "refined" if predictor.last_refined else "not refined"
    print(f"{len(estimates)} estimates for {n_img} images from {n_known} detections of the run's objects "
          f"({args.method}, {refined}, {mean_t * 1000:.1f} ms per image, {predictor.backend} on {predictor.device})"
          f" -> {out}")
    return 0
