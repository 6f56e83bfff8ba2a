"""Run every benchmark script and write one JSON with the headline figures (and each script's full output).

Each script runs in its own process (so one's threads and caches do not colour another's timings) and
prints one JSON object; this script picks the headline keys out of them. With ``--repeats N`` (default 3)
every script runs N times, in rounds (all scripts once, then again), so a slow drift of the machine touches
every figure alike; each headline is the median of its N values, ``spread`` gives (max − min) / median per
headline and ``steal`` the hypervisor's share of the CPU per round (a VM's noise; a figure whose spread is
large or whose round had steal is not one to quote).

Example: python benchmarks/run_all.py --out benchmarks/results.json [--quick] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

HERE = Path(__file__).resolve().parent


def _dig(d: dict, *keys: str) -> Any:
    for k in keys:
        d = d[k]
    return d


# script → {headline key: extractor of that script's JSON}
HEADLINES: dict[str, dict[str, Callable[[dict], Any]]] = {
    "render.py": {
        "render_ms_per_frame": lambda j: _dig(j, "depth_20k", "at_400mm", "ms"),
        "render_ms_per_frame_every_pixel": lambda j: _dig(j, "depth_20k", "full_frame", "ms"),
        "render_multi_8_objects_rgb_masks_ms": lambda j: _dig(j, "multi_8x3k", "rgb_full_masks_ms"),
    },
    "preprocess.py": {
        "preprocess_crops_per_s": lambda j: _dig(j, "with_targets", "crops_per_s"),
        "preprocess_crops_per_s_without_targets": lambda j: _dig(j, "without_targets", "crops_per_s"),
        "store_mb_per_1000_crops": lambda j: _dig(j, "with_targets", "store_mb_per_1000_crops"),
    },
    "loader.py": {
        "loader_speedup_vs_png": lambda j: j["ratio"],
        "loader_samples_per_s": lambda j: j["crop_store_samples_per_s"],
    },
    "train.py": {
        "train_compact_crops_per_s": lambda j: j["compact_train_crops_per_s"],
        "paper_train_ms_per_crop": lambda j: j["paper_train_ms_per_crop"],
        "paper_encoder_forward_ms_per_crop": lambda j: j["paper_encoder_forward_ms_per_crop"],
    },
    "heads_step.py": {
        "heads_rotation_fp32_us_per_row": lambda j: _dig(j, "rotation", "fp32_us_per_row"),
        "heads_rotation_bf16_ratio": lambda j: _dig(j, "rotation", "bf16_ratio"),
        "heads_centre_bf16_ratio": lambda j: _dig(j, "centre", "bf16_ratio"),
    },
    "predict.py": {
        "paper_infer_ms_per_crop_eager": lambda j: j["paper_infer_ms_per_crop_eager"],
        "paper_infer_ms_per_crop_fast": lambda j: j["paper_infer_ms_per_crop_fast"],
        "paper_flop_floor_ms_per_crop": lambda j: j["paper_flop_floor_ms_per_crop"],
        "compact_infer_ms_per_crop_eager": lambda j: j["compact_infer_ms_per_crop_eager"],
        "compact_infer_ms_per_crop_fast": lambda j: j["compact_infer_ms_per_crop_fast"],
        "compact_infer_ms_per_image_8": lambda j: j["compact_infer_ms_per_image_8"],
        "paper_infer_ms_per_image_8_fast": lambda j: j["paper_infer_ms_per_image_8_fast"],
    },
    "onnx_backend.py": {
        "paper_onnx_ms_per_crop_1_thread": lambda j: _dig(j, "paper", "threads_1_batch_1", "onnx_ms"),
        "paper_torch_ms_per_crop_1_thread": lambda j: _dig(j, "paper", "threads_1_batch_1", "torch_ms"),
        "paper_torch_over_onnx_1_thread": lambda j: _dig(j, "paper", "threads_1_batch_1", "torch_over_onnx"),
    },
    "evaluate.py": {
        "eval_s_per_1000_estimates": lambda j: j["seconds_per_1000_estimates"]["workers=2"],
        "eval_s_per_1000_estimates_1_worker": lambda j: j["seconds_per_1000_estimates"]["workers=1"],
    },
    "refine.py": {
        "refine_s_per_detection": lambda j: _dig(j, "methods", "cvam", "seconds_per_detection", "refine"),
        "refine_verify_s_per_detection": lambda j: _dig(j, "methods", "cvam", "seconds_per_detection", "verify"),
        "refine_lut_s_per_detection": lambda j: _dig(j, "methods", "lut", "seconds_per_detection", "refine"),
    },
}


def run_script(name: str, quick: bool) -> tuple[dict | None, str, float]:
    """Run one benchmark script; return (its JSON or None, stderr tail, seconds)."""
    cmd = [sys.executable, str(HERE / name)] + (["--quick"] if quick else [])
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        return None, proc.stderr[-2000:], seconds
    text = proc.stdout
    try:
        return json.loads(text[text.index("{"):]), "", seconds
    except (ValueError, json.JSONDecodeError):
        return None, "no JSON on stdout: " + text[-500:], seconds


def _headlines(script: str, data: dict, errors: dict) -> dict[str, Any]:
    """The headline values of one script's JSON (a missing key is recorded in ``errors``)."""
    values: dict[str, Any] = {}
    for key, extract in HEADLINES[script].items():
        try:
            values[key] = extract(data)
        except (KeyError, TypeError):
            errors[f"{script}:{key}"] = "key missing in the script's output"
    return values


def summarise(rounds: list[dict[str, Any]]) -> tuple[dict[str, Any], dict[str, float]]:
    """(median of each headline over the rounds, its spread (max − min) / median); non-numbers: the first."""
    medians: dict[str, Any] = {}
    spreads: dict[str, float] = {}
    for key in dict.fromkeys(k for r in rounds for k in r):
        values = [r[key] for r in rounds if key in r]
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            med = statistics.median(values)
            medians[key] = round(med, 3) if isinstance(med, float) else med
            spreads[key] = round((max(values) - min(values)) / med, 3) if med else 0.0
        else:
            medians[key] = values[0]
    return medians, spreads


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="Example: python benchmarks/run_all.py --out benchmarks/results.json")
    ap.add_argument("--out", required=True, help="where to write the combined JSON")
    ap.add_argument("--quick", action="store_true", help="pass --quick to every script")
    ap.add_argument("--only", nargs="*", default=None, help="run only these scripts (e.g. render.py)")
    ap.add_argument("--repeats", type=int, default=3, help="rounds over the scripts (median and spread)")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        print("run_all: error: --repeats: must be >= 1", file=sys.stderr)
        return 2

    from cvampose.fileio import write_json
    from cvampose.hardware import cpu_ticks, steal_share

    scripts = [s for s in HEADLINES if not args.only or s in args.only]
    result: dict[str, Any] = {"quick": args.quick, "repeats": args.repeats, "scripts": {}, "errors": {},
                              "steal": []}
    rounds: list[dict[str, Any]] = []
    for r in range(args.repeats):
        values: dict[str, Any] = {}
        before = cpu_ticks()
        for script in scripts:
            print(f"run_all: round {r + 1}/{args.repeats}: {script} ...", file=sys.stderr, flush=True)
            data, err, seconds = run_script(script, args.quick)
            if data is None:
                result["errors"][f"{script} (round {r + 1})"] = err
                print(f"run_all: {script} failed:\n{err}", file=sys.stderr)
                continue
            result["scripts"].setdefault(script, []).append({"seconds": round(seconds, 1), "output": data})
            values.update(_headlines(script, data, result["errors"]))
        steal = steal_share(before, cpu_ticks())
        result["steal"].append(None if steal is None else round(steal, 3))
        rounds.append(values)
    medians, spreads = summarise(rounds)
    result.update(medians)
    result["spread"] = spreads
    write_json(args.out, result)
    headline = {k: v for k, v in result.items() if k not in ("scripts", "errors")}
    print(json.dumps(headline, indent=2))
    return 1 if result["errors"] else 0


if __name__ == "__main__":
    sys.exit(main())
