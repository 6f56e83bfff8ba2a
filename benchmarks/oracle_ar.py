"""Which part of a pose estimate limits AR: swap ground-truth parts into a results CSV and re-evaluate.

For every estimate, the GT instance of the same object in the same image (nearest projected centre) gives
the parts; the variants replace the rotation, the distance T_z (keeping the estimate's viewing ray) or the
ray (keeping T_z) by the GT and run `cvampose evaluate` on each. ``all_gt`` is the ceiling the detections
allow (missed targets stay missed). Prints one JSON object of AR scores per variant.

Example: python benchmarks/oracle_ar.py demo_out/synlmo demo_out/run/results/cvam_synlmo-test.csv --out /tmp/oracle
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import tempfile
from pathlib import Path

import numpy as np


def _with_ray(t: np.ndarray, z: float) -> np.ndarray:
    """The point of t's viewing ray at depth z."""
    return np.array([t[0] / t[2] * z, t[1] / t[2] * z, z])


VARIANTS = {
    "estimate": lambda e, g: (e.R_m2c, e.t_m2c),
    "R_gt": lambda e, g: (g.R_m2c, e.t_m2c),
    "t_gt": lambda e, g: (e.R_m2c, g.t_m2c),
    "z_gt": lambda e, g: (e.R_m2c, _with_ray(e.t_m2c, g.t_m2c[2])),
    "R_gt_z_gt": lambda e, g: (g.R_m2c, _with_ray(e.t_m2c, g.t_m2c[2])),
    "R_gt_ray_gt": lambda e, g: (g.R_m2c, _with_ray(g.t_m2c, e.t_m2c[2])),
    "all_gt": lambda e, g: (g.R_m2c, g.t_m2c),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 epilog=__doc__.rsplit("\n\n", 1)[-1], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", help="BOP dataset folder")
    ap.add_argument("results", help="BOP19 results CSV (METHOD_DATASET-SPLIT.csv)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--out", help="folder for the variant CSVs and evaluations (default: a temporary one)")
    args = ap.parse_args(argv)

    from cvampose.bop.dataset import BopDataset
    from cvampose.bop.results import parse_results_filename, read_results_csv, results_filename

    ds = BopDataset(args.dataset, split=args.split)
    estimates = read_results_csv(args.results)
    _, dataset_name, split_name = parse_results_filename(args.results)
    gts: dict[tuple[int, int], list] = {}
    for e in estimates:
        key = (e.scene_id, e.im_id)
        if key not in gts:
            gts[key] = ds.annotations(*key).gts

    def gt_for(e):
        cands = [g for g in gts[(e.scene_id, e.im_id)] if g.obj_id == e.obj_id]
        if not cands:
            return None
        ray = e.t_m2c[:2] / e.t_m2c[2]
        return min(cands, key=lambda g: float(np.linalg.norm(g.t_m2c[:2] / g.t_m2c[2] - ray)))

    from cvampose.bop.results import write_results_csv
    from cvampose.cli import main as cli  # in this process: one interpreter start instead of one per variant

    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="oracle_ar_"))
    out.mkdir(parents=True, exist_ok=True)
    matched = [gt_for(e) for e in estimates]
    report: dict[str, dict[str, float]] = {}
    for name, swap in VARIANTS.items():
        rows = []
        for e, g in zip(estimates, matched):
            if g is None:  # a false positive stays as it is
                rows.append(e)
                continue
            R, t = swap(e, g)
            rows.append(dataclasses.replace(e, R_m2c=np.asarray(R, np.float64), t_m2c=np.asarray(t, np.float64)))
        csv_path = out / name / results_filename(name.replace("_", "-"), dataset_name, split_name)
        csv_path.parent.mkdir(parents=True, exist_ok=True)
        write_results_csv(csv_path, rows)
        eval_path = out / name / "eval.json"
        with contextlib.redirect_stdout(io.StringIO()):  # its table would mix with this script's JSON
            code = cli(["evaluate", str(ds.root), str(csv_path), "--split", args.split, "--out", str(eval_path),
                        "--quiet"])
        if code != 0:
            raise SystemExit(f"oracle_ar: evaluating variant {name} failed (exit {code})")
        scores = json.loads(eval_path.read_text())
        scores = scores.get("scores", scores)
        report[name] = {k: round(float(v), 4) for k, v in scores.items() if k.startswith("AR")}
    print(json.dumps({"results": str(args.results), "matched": sum(g is not None for g in matched),
                      "estimates": len(estimates), "variants": report}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
