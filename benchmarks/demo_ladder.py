"""The demo's ladder measured: `cvampose demo --size S` at each given size, with the predicted and the actual
minutes and the AR of CVAM-Pose and of the LUT baseline (read from each folder's summary.json).

The machine is calibrated once (``DIR/calibration.json``, reused by a rerun) and every size is predicted from
that one calibration, as `cvampose demo` would; each size runs in ``DIR/<size>/`` exactly as `cvampose demo
--out DIR/<size> --size S` does (resumable: finished stages are skipped, a finished size only re-reads its
summary). Prints JSON (per size: predicted and actual minutes, per stage and total, the prediction's error,
AR of both methods) and writes it to ``DIR/ladder.json``, with the README's table in ``DIR/ladder.md``.

    python benchmarks/demo_ladder.py --sizes 1x,2x --out DIR [--threads N] [--device D] [--no-calibrate]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name and core count (``/proc/cpuinfo``), for the table's caption."""
    import os

    try:
        names = [line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                 if line.startswith("model name")]
    except OSError:
        names = []
    return f"{os.cpu_count()}-core {names[0] if names else 'unknown CPU'}"


def ladder_row(summary: dict, folder: Path) -> dict:
    """One size's row from its summary.json: predicted and actual minutes, the prediction's error, AR."""
    from cvampose.demo.sizes import size_named
    from cvampose.recipes import load_recipe

    size = size_named(summary["size"])
    epochs = load_recipe(summary["settings"]["recipe"]).resolved("train_cvae").resolved_epochs()
    predicted, actual = summary.get("predicted_minutes"), summary["actual_minutes"]
    row = {"size": size.name, "train_images": size.train_images, "crop_steps": size.crop_steps(epochs),
           "folder": str(folder), "predicted_minutes": predicted, "actual_minutes": actual,
           "prediction_error": (round(predicted["total"] / actual["total"] - 1.0, 3) if predicted else None)}
    for method in ("cvam", "lut"):
        row[method] = {k: round(summary[method][k], 4) for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD")}
    row["cvam_minus_lut"] = round(summary["cvam"]["AR"] - summary["lut"]["AR"], 4)
    return row


def markdown_table(rows: list[dict], machine: str) -> str:
    """The README's ladder table."""
    lines = [f"Measured on a {machine}:", "",
             "| size | training images | CVAE crop-steps | predicted min | actual min | CVAM-Pose AR | LUT AR |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        pred = f"{r['predicted_minutes']['total']:.1f}" if r["predicted_minutes"] else "-"
        lines.append(f"| {r['size']} | {r['train_images']:,} | {r['crop_steps'] / 1000:,.0f}k | {pred} | "
                     f"{r['actual_minutes']['total']:.1f} | {r['cvam']['AR']:.3f} | {r['lut']['AR']:.3f} |")
    return "\n".join(lines) + "\n"


def run_size(out: Path, name: str, calibration: dict | None, threads: int | None, device: str | None) -> dict:
    """Run (or resume) one size in ``OUT/<size>``; its row."""
    from dataclasses import replace

    from cvampose.demo.demo import DemoSettings, plan_size, run_demo

    folder = out / name
    record = plan_size(folder, name, calibration=calibration, calibrate=False, threads=threads, device=device,
                       say=lambda line: print(line, file=sys.stderr))
    if calibration is not None and record.get("calibration") is None:  # a folder pinned earlier without one
        print(f"demo_ladder: {folder} was started without a calibration: its prediction is left empty",
              file=sys.stderr)
    settings = replace(DemoSettings.for_size(record["size"]), threads=threads, device=device)
    return ladder_row(run_demo(folder, settings, record), folder)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="Example: python benchmarks/demo_ladder.py --sizes 1x,2x,4x --out ladder_out")
    ap.add_argument("--out", required=True, help="folder of the sizes' demo folders and ladder.json")
    ap.add_argument("--sizes", default="1x,2x", help="comma-separated sizes (default: 1x,2x)")
    ap.add_argument("--threads", type=int, default=None, help="as `cvampose demo --threads`")
    ap.add_argument("--device", default=None, help="as `cvampose demo --device`")
    ap.add_argument("--no-calibrate", action="store_true", help="no calibration: actual minutes and AR only")
    args = ap.parse_args(argv)
    from cvampose.demo.calibration import calibrate
    from cvampose.demo.sizes import size_named
    from cvampose.errors import CvamInputError
    from cvampose.fileio import read_json, write_json, write_text

    try:
        sizes = [size_named(s, "--sizes").name for s in args.sizes.split(",") if s.strip()]
    except CvamInputError as exc:
        print(f"demo_ladder: error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    calibration = None
    if not args.no_calibrate:
        cal_path = out / "calibration.json"
        if cal_path.is_file():
            calibration = read_json(cal_path)
        else:
            calibration = calibrate(threads=args.threads, device=args.device)
            write_json(cal_path, calibration)
    rows = [run_size(out, name, calibration, args.threads, args.device) for name in sizes]
    result = {"machine": cpu_model(), "calibration": calibration, "sizes": rows}
    write_json(out / "ladder.json", result)
    write_text(out / "ladder.md", markdown_table(rows, result["machine"]))
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
