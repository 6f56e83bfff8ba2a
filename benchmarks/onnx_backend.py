"""ONNX Runtime vs PyTorch for the Predictor's networks (CVAE encoder + the three heads + decoding), on the CPU.

Builds a run folder with random weights (speed does not depend on them) for a preset, exports it with
``cvampose.inference.export.export_onnx`` and times, on the same uint8 crops, labels and boxes:

* ``torch``: what ``Predictor.predict`` runs with the torch backend (``inference_mode``: encoder → mu → heads
  → decoding to R, t);
* ``onnx``: what it runs with ``--backend onnx`` (:meth:`cvampose.inference.export.OnnxPoseSession.poses`: the graph
  under ONNX Runtime, then the same decoding).

Both are called in turn (interleaved, after one warm-up each), ``--repeats`` times per batch size; the
median is reported, and the ratio torch / onnx of the medians measured in this run (> 1: ONNX Runtime is
faster). Both use the same number of threads, 1 and torch's default (``--threads``); torch's OpenMP threads
wait passively (``OMP_WAIT_POLICY=PASSIVE`` unless set), as under the ``cvampose`` CLI. Also reported: the export time, the ONNX
file size and the largest |onnx − torch| of the three raw outputs. On a shared CPU only the same-run ratio
means much.

Usage: python benchmarks/onnx_backend.py [--preset paper] [--batches 1,4] [--threads 1,2] [--repeats 5] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cvampose.threads import prefer_passive_wait

PASSIVE_WAIT = prefer_passive_wait()  # as the `cvampose` CLI does, before torch loads its OpenMP runtime
import torch  # noqa: E402

K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])


def make_run(run: Path, preset: str, num_labels: int) -> Path:
    """A run folder (config.json, cvae/, heads/) with random weights, normalized coding, allocentric frame."""
    from cvampose.models.coding import HeadCoding
    from cvampose.models.cvae import build_cvae
    from cvampose.models.heads import HeadsConfig, PoseHeads
    from cvampose.run.checkpoint import heads_config_dict, save_module

    torch.manual_seed(0)
    cvae = build_cvae(preset, num_labels).eval()
    objects = list(range(1, num_labels + 1))
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps({"store": "", "objects": objects, "border": "pad",
                                                 "crop_size": cvae.config.input_size, "cvae": cvae.config.to_dict()}))
    save_module(run / "cvae" / "model.safetensors", cvae)
    hc = HeadsConfig(latent_dim=cvae.config.latent_dim, num_labels=num_labels)
    boxes = np.array([[100, 80, 60, 60], [300, 200, 40, 50.0], [200, 300, 80, 70]])
    coding = HeadCoding(rotation="allocentric").fit(boxes, K, boxes[:, :2] + boxes[:, 2:] / 2,
                                                    np.array([[0, 0, 500], [0, 0, 800.0], [10, 0, 600]]))
    save_module(run / "heads" / "model.safetensors", PoseHeads(hc))
    (run / "heads" / "config.json").write_text(json.dumps(heads_config_dict(hc, coding)))
    return run


def time_interleaved(fns, repeats: int) -> list[list[float]]:
    """Seconds of each function over ``repeats`` rounds, calling them in turn (after one warm-up each)."""
    for f in fns:
        f()
    ts: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for i, f in enumerate(fns):
            t0 = time.perf_counter()
            f()
            ts[i].append(time.perf_counter() - t0)
    return ts


def bench(preset: str, num_labels: int, batches: list[int], threads: list[int], repeats: int, workdir: Path) -> dict:
    from cvampose.inference.export import OnnxPoseSession, export_onnx, parity_check
    from cvampose.inference.predict import Predictor

    run = make_run(workdir / preset, preset, num_labels)
    onnx_path = workdir / f"{preset}.onnx"
    t0 = time.perf_counter()
    export_onnx(run, onnx_path)
    res: dict = {"export_s": time.perf_counter() - t0, "onnx_mb": onnx_path.stat().st_size / 1e6}
    pred = Predictor.from_run(run, device="cpu")
    res["max_abs_diff_outputs"] = parity_check(run, onnx_path, n=2)
    S = pred.crop_size
    res["input_size"] = S
    rng = np.random.default_rng(0)
    for n_threads in threads:
        torch.set_num_threads(n_threads)
        sess = OnnxPoseSession(onnx_path, threads=n_threads)
        for b in batches:
            crops = rng.integers(0, 256, (b, S, S, 3), dtype=np.uint8)
            labels = np.arange(b) % num_labels
            boxes = np.tile([200.0, 150, 60, 80], (b, 1))

            def run_torch():
                with torch.inference_mode():
                    mu, _ = pred.cvae.encode(pred._to_input(crops), pred._labels_onehot(labels))
                    pred._poses_from_codes(mu.float(), labels, labels + 1, boxes, K, (640, 480))

            def run_onnx():
                sess.poses(crops, labels, boxes, K)

            t_torch, t_onnx = time_interleaved((run_torch, run_onnx), repeats)
            mt, mo = statistics.median(t_torch), statistics.median(t_onnx)
            res[f"threads_{n_threads}_batch_{b}"] = {
                "torch_ms": mt * 1e3, "onnx_ms": mo * 1e3, "torch_over_onnx": mt / mo,
                "torch_ms_all": [round(t * 1e3, 1) for t in t_torch],
                "onnx_ms_all": [round(t * 1e3, 1) for t in t_onnx]}
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="Example: python benchmarks/onnx_backend.py --preset paper --batches 1,4")
    ap.add_argument("--preset", default="paper", help="CVAE preset (default: paper)")
    ap.add_argument("--batches", default="1,4", help="crops per call, comma-separated (default 1,4)")
    ap.add_argument("--threads", default=None,
                    help="thread counts for both backends, comma-separated (default: 1 and torch's default)")
    ap.add_argument("--repeats", type=int, default=5, help="timed rounds per batch size (default 5)")
    ap.add_argument("--labels", type=int, default=8, help="number of objects (default 8)")
    ap.add_argument("--quick", action="store_true", help="one crop per call, 2 repeats")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    if args.quick:
        args.batches, args.repeats = "1", 2
    import onnxruntime

    out: dict = {"device": "cpu", "torch": torch.__version__, "onnxruntime": onnxruntime.__version__,
                 "omp_wait_policy": "PASSIVE" if PASSIVE_WAIT else "default (spinning)",
                 "preset": args.preset, "repeats": args.repeats,
                 "note": "median of interleaved repeats; torch_over_onnx > 1 means ONNX Runtime is faster"}
    threads = ([int(t) for t in args.threads.split(",")] if args.threads
               else sorted({1, torch.get_num_threads()}))
    with tempfile.TemporaryDirectory(prefix="cvampose-onnx-bench-") as tmp:
        out[args.preset] = bench(args.preset, args.labels, [int(b) for b in args.batches.split(",")], threads,
                                 args.repeats, Path(tmp))
    print(json.dumps(out, indent=2))
    if args.out:
        from cvampose.fileio import write_json

        write_json(args.out, out)  # the same text, written atomically
    return 0


if __name__ == "__main__":
    sys.exit(main())
