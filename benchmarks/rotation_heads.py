"""Which rotation head: train head variants on one run's latents and compare them on the validation split.

Each variant is `cvampose train heads RUN --heads NAME` with the recipe's settings plus the variant's flags
(e.g. `--rotation-head grid`), so it writes ``RUN/NAME/`` beside the run's other heads and is resumable by
name (a variant whose folder holds a finished config with the same flags is read, not retrained). Prints one
JSON object: per variant its flags, the val score of the BOP kind (AR_MSSD, AR_MSPD of the heads and of the
LUT on the same val crops, :mod:`cvampose.eval.val_score`), the heads' mean val errors and seconds per head.
No test figure is read: choose on this, then look at test AR.

    python benchmarks/rotation_heads.py RUN [--recipe cpu] \
        [--variant regress=--rotation-head,regress] [--variant grid=--rotation-head,grid] ...
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DEFAULT_VARIANTS = {
    "regress": ["--rotation-head", "regress"],
    "grid": ["--rotation-head", "grid"],
    "hypotheses": ["--rotation-head", "hypotheses"],
}


def parse_variant(text: str) -> tuple[str, list[str]]:
    """'NAME=--flag,value,...' → (NAME, ['--flag', 'value', ...])."""
    name, _, flags = text.partition("=")
    if not name or not flags:
        raise argparse.ArgumentTypeError(f"expected NAME=--flag,value,..., got {text!r}")
    return name, flags.split(",")


def variant_row(run: Path, name: str, flags: list[str], recipe: str, threads: int | None) -> dict:
    """Train (or read) one variant's heads in ``RUN/heads-NAME`` and return its row."""
    from cvampose import cli

    folder = f"heads-{name}"
    config = run / folder / "config.json"
    done = json.loads(config.read_text()) if config.is_file() else None
    if done is None or done.get("benchmark_flags") != flags:
        argv = ["train", "heads", str(run), "--heads", folder, "--recipe", recipe, "--quiet", *flags]
        if threads:
            argv += ["--threads", str(threads)]
        if cli.main(argv) != 0:
            raise SystemExit(f"rotation_heads: variant {name}: `cvampose {' '.join(argv)}` failed")
        done = json.loads(config.read_text())
        done["benchmark_flags"] = flags
        config.write_text(json.dumps(done, indent=2))
    return {
        "flags": flags,
        "val_score": done.get("val_score"),
        "val_errors": {h: {k: v for k, v in r.items() if k.startswith("val_") and k != "val_loss"}
                       for h, r in done["results"].items()},
        "seconds": {h: round(r["seconds"], 1) for h, r in done["results"].items()},
        "total_seconds": round(done["seconds"], 1),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a run folder with a trained CVAE and its latents")
    ap.add_argument("--recipe", default="cpu", help="the recipe every variant starts from (default: cpu)")
    ap.add_argument("--variant", action="append", type=parse_variant, default=None,
                    help="NAME=--flag,value,... (repeatable; default: regress, grid, hypotheses)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads of each training")
    args = ap.parse_args(argv)
    variants = dict(args.variant) if args.variant else DEFAULT_VARIANTS
    rows = {name: variant_row(args.run, name, flags, args.recipe, args.threads) for name, flags in variants.items()}
    json.dump({"run": str(args.run), "recipe": args.recipe, "variants": rows}, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
