"""``cvampose preprocess``: crop a BOP split into a packed crop store (train/val from GT, test from detections)."""

from __future__ import annotations

import argparse
import json


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "preprocess",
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
    p.add_argument("dataset", metavar="DATASET", help="BOP dataset folder (with camera.json, models/, SPLIT/)")
    p.add_argument("--split", default="train_pbr", help="split folder to crop (default: train_pbr)")
    p.add_argument("--dataset-name", default=None,
                   help="BOP dataset name (lmo, tless, ycbv, itodd, ...; default: the folder's name)")
    p.add_argument("--out", required=True, metavar="STORE", help="store folder (gets train/, val/ or test/)")
    p.add_argument("--objects", default=None, help="comma-separated obj ids (label order = sorted); default: all")
    p.add_argument("--size", type=int, default=128, help="crop side in px (default: 128)")
    p.add_argument("--border", choices=("pad", "clip"), default="pad",
                   help="pad: zeros outside the image, keeps the aspect (default); clip: as the published code")
    p.add_argument("--interpolation", choices=("auto", "cubic", "area", "linear"), default="auto",
                   help="resize filter; auto = bicubic, area for downscales over 2x (default: auto)")
    p.add_argument("--visib-min", type=float, default=0.1, help="minimum visib_fract of GT instances (default 0.1)")
    p.add_argument("--val-fraction", type=float, default=0.1, help="validation fraction per object (default 0.1)")
    p.add_argument("--limit-per-object", type=int, default=None, metavar="N",
                   help="keep at most N instances per object (seeded random subset)")
    p.add_argument("--detections", default=None, metavar="FILE", help="BOP'22 detection JSON: build STORE/test")
    p.add_argument("--score-min", type=float, default=0.0, help="skip detections scoring below this (default 0)")
    p.add_argument("--target-supersample", type=int, default=2, metavar="F",
                   help="cast clean targets at F x SIZE px, then resize (default 2; 1 is ~3x faster, aliased)")
    p.add_argument("--target-view", choices=["allocentric", "camera", "crop"], default="allocentric",
                   help="clean target: allocentric (default; centred, at the rotation the crop shows), camera "
                   "(centred, at R_m2c as the published code) or crop (pixel-aligned with the input crop)")
    p.add_argument("--context", type=float, default=1.0, metavar="F",
                   help="store training crops as the square of F x the box side (e.g. 1.5), so that `train cvae "
                   "--jitter-shift/--jitter-scale` can cut them with jittered boxes (default 1: plain crops)")
    p.add_argument("--no-targets", action="store_true", help="do not render clean targets (quick looks only)")
    p.add_argument("--workers", type=int, default=None, metavar="N", help="processes (default: all cores)")
    p.add_argument("--skip-broken", action="store_true",
                   help="count the crops of an unreadable, truncated or mis-sized image as skipped (default: stop "
                   "with an error naming the image)")
    p.add_argument("--overwrite", action="store_true", help="rebuild even if a finished store has these settings")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _parse_objects(text: str | None) -> list[int] | None:
    from cvampose.errors import CvamInputError

    if text is None or text.strip() == "":
        return None
    try:
        ids = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise CvamInputError(None, "--objects", f"expected comma-separated integers, got {text!r}") from None
    if any(o < 0 for o in ids):
        raise CvamInputError(None, "--objects", f"obj ids are non-negative, got {text!r}")
    return ids


def run(args: argparse.Namespace) -> int:
    from cvampose.checks import check_input_file, check_output_dir, integer
    from cvampose.data.preprocess import PreprocessConfig, preprocess_gt, preprocess_test

    integer(args.workers, "--workers", low=1, allow_none=True)
    check_output_dir(args.out, "--out", inputs=(args.dataset,))
    if args.detections is not None:
        check_input_file(args.detections, "--detections", "detection file")

    config = PreprocessConfig(
        size=args.size,
        border=args.border,
        interpolation=args.interpolation,
        visib_min=args.visib_min,
        val_fraction=args.val_fraction,
        limit_per_object=args.limit_per_object,
        score_min=args.score_min,
        targets=not args.no_targets,
        target_supersample=args.target_supersample,
        target_view=args.target_view,
        context=args.context,
        skip_broken=args.skip_broken,
    )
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
