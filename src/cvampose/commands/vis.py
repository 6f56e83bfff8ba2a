"""``cvampose vis``: draw a results CSV's estimated poses over the test images (estimate vs GT, errors)."""

from __future__ import annotations

import argparse
from pathlib import Path

from cvampose.errors import CvamInputError
from cvampose.threads import add_threads_argument, configure_threads


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "vis",
        help="draw a results CSV's poses over the test images: PNGs + index.html",
        description=(
            "For N images of the results CSV (spread evenly over its images, or the one given by --scene and "
            "--image), draw the model outline at each estimated pose (green) and at its ground-truth pose "
            "(magenta) over the dimmed image, the object id above each estimate and, in a panel below the "
            "image, the legend and per estimate its score, MSSD (mm), MSPD (px), rotation error (deg, up to "
            "symmetry) and translation error (mm). Per object the k highest-scoring estimates are drawn (k = "
            "its GT instances in the image, at least 1), each paired with the GT instance of lowest MSSD. "
            "Writes OUT/vis_SCENE_IMAGE.png and OUT/index.html."
        ),
        epilog=("Example: cvampose vis demo_out/synlmo demo_out/run/results/cvam_synlmo-test.csv "
                "--out demo_out/vis --n 8\n"
                "         cvampose vis DATA RUN/results/cvam_DATA-test.csv --out vis --hypotheses "
                "RUN/results/cvam_DATA-test_hypotheses.json"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dataset", help="BOP dataset folder")
    p.add_argument("results", help="BOP19 results CSV (scene_id,im_id,obj_id,score,R,t,time)")
    p.add_argument("--out", required=True, help="output folder (PNGs and index.html)")
    p.add_argument("--split", default="test", help="split the CSV was predicted on (default: test)")
    p.add_argument("--n", type=int, default=10, help="number of images (default 10; 0 = all) [range 0..1000000]")
    p.add_argument("--scene", type=int, default=None, help="only this scene [range 0..999999]")
    p.add_argument("--image", type=int, default=None, help="only this image (needs --scene) [range 0..999999]")
    p.add_argument("--hypotheses", default=None, metavar="FILE",
                   help="also draw each estimate's other pose hypotheses (amber) from the NAME_hypotheses.json "
                        "that `predict --hypotheses K` wrote beside the CSV (checked to be that CSV's: one entry "
                        "per row, rotations, the row's t, probabilities in [0, 1])")
    add_threads_argument(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # local: numpy and the renderer load when the command runs, not when the CLI builds its parser
    from cvampose.bop.dataset import BopDataset
    from cvampose.bop.results import read_results_csv
    from cvampose.checks import check_output_dir, integer
    from cvampose.eval.vis import write_vis
    from cvampose.inference.hypotheses import read_hypotheses

    configure_threads(args.threads, torch_threads=False)
    if args.image is not None and args.scene is None:
        raise CvamInputError(None, "--image", "needs --scene")
    integer(args.n, "--n", low=0, high=1_000_000)
    for flag, value in (("--scene", args.scene), ("--image", args.image)):
        integer(value, flag, low=0, high=999_999, allow_none=True)  # BOP's 6-digit folder and file names
    csv = Path(args.results)
    if not csv.is_file():
        raise CvamInputError(csv, None, "results file not found")
    hyp_path = Path(args.hypotheses) if args.hypotheses else None
    if hyp_path is not None and not hyp_path.is_file():
        raise CvamInputError(hyp_path, "--hypotheses", "hypotheses file not found")
    check_output_dir(args.out, "--out", inputs=(args.dataset, csv, *([hyp_path] if hyp_path else [])))
    dataset = BopDataset(args.dataset, split=args.split)
    estimates = read_results_csv(csv)
    hypotheses = read_hypotheses(hyp_path, estimates) if hyp_path is not None else None  # this CSV's, checked
    res = write_vis(dataset, estimates, args.out, n=args.n, scene=args.scene, image=args.image,
                    csv_name=csv.name, progress=not args.quiet, hypotheses=hypotheses)
    print(f"{len(res['pngs'])} images drawn -> {res['index']}")
    return 0
