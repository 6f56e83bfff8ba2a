"""``cvampose preprocess``: crop a BOP split into a packed crop store (train/val from GT, test from detections)."""

from __future__ import annotations

import argparse
import json

from cvampose.data.config import TEST_ONLY, TRAIN_ONLY, PreprocessConfig
from cvampose.errors import CvamInputError
from cvampose.settings_cli import add_stage_arguments, explicit_values, print_config, stage_settings
from cvampose.threads import add_threads_argument, check_count, configure_threads, count_range_text


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "preprocess",
        usage="%(prog)s DATASET --out STORE [--split S] [--detections FILE] [--workers N] [--threads N] "
        "[--recipe NAME] [--config FILE] [--print-config] [options ...]",
        help="crop a BOP split into a packed crop store (train/val or test)",
        description=(
            "Crop every instance into SIZE x SIZE uint8 arrays (memory-mapped .npy), with a metadata table and a "
            "manifest written last. Without --detections: GT instances (visib_fract >= --visib-min, cropped from "
            "bbox_visib, clean targets rendered from the model) go to STORE/train and STORE/val (stratified per "
            "object, seed 0). With --detections: for each target of test_targets_bop19.json, that object's "
            "highest-scoring detections (up to inst_count) go to STORE/test; targets without one are listed in "
            "STORE/test/misses.json. A killed run restarts the split cleanly; a finished one with the same "
            "settings is skipped."
        ),
        epilog=(
            "Example: cvampose preprocess data/lmo --split train_pbr --out store --objects 1,5,6,8,9,10,11,12\n"
            "         cvampose preprocess data/lmo --split test --detections data/lmo/detections/dets.json --out store"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dataset", metavar="DATASET", nargs="?",
                   help="BOP dataset folder (with camera.json, models/, SPLIT/)")
    p.add_argument("--split", default="train_pbr", help="split folder to crop (default: train_pbr)")
    p.add_argument("--dataset-name", default=None,
                   help="BOP dataset name (lmo, tless, ycbv, itodd, ...; default: the folder's name)")
    p.add_argument("--out", metavar="STORE", help="store folder to write (required; gets train/ and val/, or test/)")
    p.add_argument("--objects", default=None, help="comma-separated obj ids (label order = sorted); default: all")
    p.add_argument("--detections", default=None, metavar="FILE", help="BOP'22 detection JSON: build STORE/test")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help=f"processes (default: every available core) {count_range_text()}")
    add_threads_argument(p)
    p.add_argument("--overwrite", action="store_true", help="rebuild even if a finished store has these settings")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_stage_arguments(p, PreprocessConfig, "preprocess")
    p.set_defaults(func=run)


def _parse_objects(text: str | None) -> list[int] | None:
    if text is None or text.strip() == "":
        return None
    try:
        ids = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise CvamInputError(None, "--objects", f"expected comma-separated integers, got {text!r}") from None
    if any(o < 0 for o in ids):
        raise CvamInputError(None, "--objects", f"obj ids are non-negative, got {text!r}")
    return ids


def _refuse_settings_of_the_other_split(args: argparse.Namespace) -> None:
    """A setting typed for the kind of split it does nothing for (``--score-min`` without --detections,
    ``--visib-min`` with it, ...; :data:`cvampose.data.config.TRAIN_ONLY` / ``TEST_ONLY``) is refused."""
    typed = explicit_values(args, PreprocessConfig)
    test = args.detections is not None
    for name in (TRAIN_ONLY if test else TEST_ONLY):
        if name in typed:
            flag = "--" + name.replace("_", "-")
            what = "the GT crops of a training split (train/val)" if test else "a test split's detection crops"
            raise CvamInputError(None, flag, f"applies only to {what}, not {'with' if test else 'without'} "
                                 "--detections: drop it")


def run(args: argparse.Namespace) -> int:
    """Crop the split (train/val from GT, or test from --detections), or print the settings."""
    # local: numpy, not when the CLI builds its parser
    from cvampose.checks import check_input_file, check_output_dir

    config = stage_settings(args, PreprocessConfig, "preprocess")  # checked, --print-config or not
    _refuse_settings_of_the_other_split(args)
    for flag, value in (("--workers", args.workers), ("--threads", args.threads)):
        if value is not None:
            check_count(value, flag)
    if args.print_config:
        print_config(config, "preprocess", args.recipe)
        return 0
    for name, flag in (("dataset", "DATASET"), ("out", "--out")):
        if getattr(args, name) is None:
            raise CvamInputError(None, flag, "is required")
    check_output_dir(args.out, "--out", inputs=(args.dataset,))
    if args.detections is not None:
        check_input_file(args.detections, "--detections", "detection file")
    # local: numpy, not when the CLI builds its parser
    from cvampose.data.preprocess import preprocess_gt, preprocess_test

    configure_threads(args.threads, torch_threads=False)
    objects = _parse_objects(args.objects)
    common = dict(objects=objects, config=config, workers=args.workers, progress=not args.quiet,
                  overwrite=args.overwrite, dataset_name=args.dataset_name)
    if args.detections is not None:
        man = preprocess_test(args.dataset, args.split, args.detections, args.out, **common)
        summary = {"test": {k: man[k] for k in ("count", "per_object", "misses", "skipped")}}
    else:
        mans = preprocess_gt(args.dataset, args.split, args.out, **common)
        summary = {s: {k: m[k] for k in ("count", "per_object", "skipped")} for s, m in mans.items()}
    print(json.dumps(summary))
    return 0
