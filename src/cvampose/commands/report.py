"""``cvampose report RUN``: the run's Markdown report (AR and MAE tables, box plots, reconstructions, overlays)."""

from __future__ import annotations

import argparse

from cvampose.threads import add_threads_argument, configure_threads


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report",
        help="write RUN/report/report.md with tables and figures (CVAM-Pose vs LUT)",
        description=(
            "Write one Markdown page with the BOP19 AR table (CVAM-Pose vs the LUT baseline, mean and per "
            "object), the protocol used, the MAE table (centre px, distance mm, rotation AR_MSPD), box plots "
            "of MSPD recall and centre error per visibility bin, reconstruction grids, pose overlays and the "
            "run settings; plus summary.json with the tables' numbers. Reads RUN/eval/{cvam,lut}.json and "
            "RUN/results/*.csv; missing pieces are stated on the page."
        ),
        epilog="Example: cvampose report demo_out/run demo_out/synlmo\n"
               "         cvampose report RUN   (the dataset the run's crop store was cut from)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run", metavar="RUN", help="run folder")
    p.add_argument("dataset", metavar="DATASET", nargs="?", default=None,
                   help="BOP dataset folder (default: the crop store's source dataset)")
    p.add_argument("--split", default="test",
                   help="evaluated split (default: test, the dataset's default test folder, e.g. test_primesense)")
    p.add_argument("--dataset-name", default=None,
                   help="BOP dataset name (lmo, tless, ycbv, itodd, ...; default: the folder's name)")
    p.add_argument("--out", default=None, help="output folder (default: RUN/report)")
    add_threads_argument(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # local: numpy and the report's readers load when the command runs, not when the CLI builds its parser
    from cvampose.eval.report import build_report

    configure_threads(args.threads)
    md = build_report(args.run, dataset=args.dataset, out_dir=args.out, split=args.split,
                      dataset_name=args.dataset_name, progress=not args.quiet)
    print(f"report: {md}")
    return 0
