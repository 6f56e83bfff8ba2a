"""What more compute buys: the demo pipeline at several budgets, AR of CVAM-Pose and of the LUT against minutes.

A budget b scales the demo's synthetic training images (b × the demo's 2,500) at the demo's epochs, so synthesis,
cropping and every CVAE epoch scale together with b (the test split is the same at every budget: the
generator draws it independently of the training images). Each budget runs as `cvampose demo` does, in
``DIR/b<b>/`` (resumable: finished stages are skipped), with ``--demo-dir`` reusing an existing demo folder
as the 1× point. Writes ``DIR/budget.json`` (per budget: minutes, AR, AR_VSD, AR_MSSD, AR_MSPD for cvam and
lut) and ``DIR/budget.png`` (AR against minutes, both methods).

    python benchmarks/accuracy_budget.py --out DIR [--budgets 0.5,1,2] [--demo-dir demo_out]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
from pathlib import Path

PRESET_TRAIN_IMAGES = 5000  # `synth --preset demo` without --train-images (what older demo folders used)


def run_budget(out: Path, budget: float, demo_dir: Path | None, reuse: dict[float, Path]) -> dict:
    """One budget's demo run (or the existing demo folder for b = 1); returns its budget.json row."""
    from cvampose.demo.demo import DemoSettings, run_demo

    base = DemoSettings()
    settings = dataclasses.replace(base, train_images=int(round(base.train_images * budget)))
    folder = out / f"b{budget:g}"
    reused = reuse.get(budget)
    if reused is not None:  # a finished demo folder run with these settings (e.g. earlier, by hand)
        folder = reused
        summary = json.loads((reused / "summary.json").read_text())
        if (summary["settings"].get("train_images") or PRESET_TRAIN_IMAGES) != settings.train_images:
            raise SystemExit(f"accuracy_budget: {reused}: its train_images differ from budget {budget:g}")
    elif demo_dir is not None and budget == 1.0:
        folder = demo_dir
        summary_path = demo_dir / "summary.json"
        summary = json.loads(summary_path.read_text()) if summary_path.is_file() else run_demo(demo_dir, base)
    else:
        summary = run_demo(folder, settings)
    row = {"budget": budget, "train_images": settings.train_images, "folder": str(folder),
           "minutes": round(summary["total_seconds"] / 60.0, 2), "stage_seconds": summary["stage_seconds"]}
    for method in ("cvam", "lut"):
        row[method] = {k: summary[method][k] for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD")}
    row["heads_val"] = heads_val(folder / "run")
    return row


def heads_val(run: Path) -> dict:
    """The heads' validation errors (mean rotation degrees, centre px, distance mm) of a demo run: what the
    code gives at this budget, read before any test figure."""
    results = json.loads((run / "heads" / "config.json").read_text())["results"]
    return {name: {k: v for k, v in r.items() if k.startswith("val_")} for name, r in results.items()}


def plot(rows: list[dict], path: Path) -> None:
    """AR against minutes for both methods, one point per budget (labelled with its multiple)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for method, label, style in (("cvam", "CVAM-Pose", "o-"), ("lut", "LUT baseline", "s--")):
        xs = [r["minutes"] for r in rows]
        ys = [r[method]["AR"] for r in rows]
        ax.plot(xs, ys, style, label=label)
        if method == "cvam":
            for r in rows:
                ax.annotate(f"{r['budget']:g}×", (r["minutes"], r[method]["AR"]), textcoords="offset points",
                            xytext=(4, 6), fontsize=8)
    ax.set_xlabel("minutes on this machine (all stages)")
    ax.set_ylabel("AR (BOP19)")
    ax.set_title("Accuracy against compute (demo pipeline)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    shutil.move(tmp, path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="Example: python benchmarks/accuracy_budget.py --out /tmp/budget --demo-dir demo_out")
    ap.add_argument("--out", required=True)
    ap.add_argument("--budgets", default="0.5,1,2", help="comma-separated multiples of the demo's budget")
    ap.add_argument("--demo-dir", help="an existing (or to be made) `cvampose demo` folder used as the 1x point")
    ap.add_argument("--reuse", action="append", default=[], metavar="B=DIR",
                    help="take budget B from a finished demo folder DIR (its summary.json) instead of running it")
    args = ap.parse_args(argv)
    try:
        budgets = sorted(float(b) for b in args.budgets.split(","))
    except ValueError:
        print(f"accuracy_budget: error: --budgets: expected numbers, got {args.budgets!r}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    reuse = {float(k): Path(v) for k, v in (item.split("=", 1) for item in args.reuse)}
    budgets = sorted(set(budgets) | set(reuse))
    rows = [run_budget(out, b, Path(args.demo_dir) if args.demo_dir else None, reuse) for b in budgets]
    from cvampose.fileio import write_json

    write_json(out / "budget.json", {"budgets": rows})
    plot(rows, out / "budget.png")
    print(json.dumps({"budgets": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
