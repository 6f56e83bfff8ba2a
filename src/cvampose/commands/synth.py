"""``cvampose synth``: write the embedded synthetic BOP dataset (an ``lmo``-like folder)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cvampose.errors import CvamInputError
from cvampose.threads import add_threads_argument, available_cores, check_count, configure_threads, count_range_text

MAX_IMAGES = 1_000_000  # 20 hours of synthesis on 2 cores (the 16x demo has 40,000)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synth",
        help="generate the embedded synthetic BOP dataset (8 objects, occlusion, clutter, symmetries)",
        description=(
            "Write a complete BOP-format dataset laid out like Linemod-Occluded: camera.json, models/ and "
            "models_eval/ with models_info.json, train_pbr/ scenes, test/000002/, test_targets_bop19.json and "
            "detections/synth-detector_test.json (imitation detector). Resumable: complete scenes are kept, "
            "the others regenerated; the same seed gives byte-identical annotation files. Depth PNGs use "
            "depth_scale 0.1."
        ),
        epilog=(
            "Example: cvampose synth data/synth --preset demo --preview    "
            "(or: cvampose synth data/mine --models my_meshes/ --train-images 3000)"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("out_dir", metavar="DATASET", help="dataset folder to write (or complete)")
    p.add_argument("--preset", choices=("demo", "tiny"), default="demo",
                   help="sizes: demo (default: 5,000 train + 100 test images, ~230 CPU-seconds, about 2 min "
                        "on 2 free cores) or tiny (16 images, seconds, for tests)")
    p.add_argument("--models", metavar="DIR", default=None,
                   help="your meshes instead of the procedural objects: a BOP models/ folder with "
                        "models_info.json, or PLY/OBJ files in mm (ids from obj_NNNNNN names, else 1..N in name order)")
    p.add_argument("--seed", type=int, default=None, help="random seed (default 0) [range 0..4294967295]")
    p.add_argument("--train-images", type=int, default=None, metavar="N",
                   help=f"train_pbr images (preset's by default) [range 0..{MAX_IMAGES}]")
    p.add_argument("--test-images", type=int, default=None, metavar="N",
                   help=f"test images (preset's by default) [range 0..{MAX_IMAGES}]")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help=f"processes (default: every available core) {count_range_text()}")
    add_threads_argument(p)
    p.add_argument("--preview", nargs="?", const="", default=None, metavar="PNG",
                   help="also write a contact sheet (default DATASET/preview.png)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the counts as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # local: numpy and the generator load when the command runs, not when the CLI builds its parser
    from cvampose.checks import check_output_dir, check_output_file
    from cvampose.synth.generate import SynthConfig, generate_dataset
    from cvampose.synth.preview import contact_sheet

    for name in ("train_images", "test_images"):
        v = getattr(args, name)
        if v is not None and not 0 <= v <= MAX_IMAGES:
            raise CvamInputError(None, "--" + name.replace("_", "-"), f"must be in 0..{MAX_IMAGES}, got {v}")
    if args.workers is not None:
        check_count(args.workers, "--workers")
    if args.seed is not None and not 0 <= args.seed < 2**32:
        raise CvamInputError(None, "--seed", f"must be in 0..2**32-1, got {args.seed}")
    check_output_dir(args.out_dir, "DATASET", inputs=(args.models,), dataset=True)
    png = None
    if args.preview is not None:
        png = Path(args.preview) if args.preview else Path(args.out_dir) / "preview.png"
        check_output_file(png, "--preview", inputs=(args.models,), own_dataset=args.out_dir)
    configure_threads(args.threads, torch_threads=False)
    config = SynthConfig.preset_config(
        args.preset, seed=args.seed, train_images=args.train_images, test_images=args.test_images
    )
    counts = generate_dataset(args.out_dir, config, models_dir=args.models,
                              workers=args.workers if args.workers is not None else available_cores(),
                              progress=not args.quiet)
    if png is not None:
        counts["preview"] = str(contact_sheet(args.out_dir, png))
    if args.json:
        print(json.dumps(counts, indent=2))
    else:
        _summary(args.out_dir, counts, sys.stdout)
    return 0


def _summary(out_dir: str, counts: dict, stream) -> None:
    print(f"wrote {out_dir} in {counts['seconds']:.1f} s ({counts['generated_images']} images generated, "
          f"{counts['workers']} workers)", file=stream)
    for split in ("train_pbr", "test"):
        d = counts.get(split)
        if not d:
            continue
        per = d["visible_per_object"]
        lo = min(per.values()) if per else 0
        print(f"  {split}: {d['images']} images, {d['instances']} instances, visible (>= 0.1) per object "
              f"{lo}..{max(per.values()) if per else 0}, {100 * (d['below_0.7_of_visible'] or 0):.0f} % of them "
              f"below visib 0.7", file=stream)
    if "test_targets" in counts:
        print(f"  test targets: {counts['test_targets']}, detections: {counts.get('detections', 0)}", file=stream)
    if "preview" in counts:
        print(f"  preview: {counts['preview']}", file=stream)
