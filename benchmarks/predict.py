"""Inference speed of the Predictor's networks (CVAE encoder + heads), per crop and per image of 8 crops.

Prints JSON: for the compact and paper presets (random weights: speed does not depend on them), eager
(``torch.no_grad``, NCHW) vs the fast path (``torch.inference_mode`` + channels_last memory format), each
also as a ratio to a FLOP floor = the encoder+heads FLOPs / the fp32 throughput of a 2048³ matrix product
timed in the same run. BatchNorm cannot be folded into the convolutions here: the published network applies
SiLU *before* BatchNorm, so no conv is followed directly by a BN. Timings on a shared CPU are noisy.

Usage: python benchmarks/predict.py [--quick] [--compile] [--out FILE]
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import sys
import time

import torch


def _time(fn, repeats: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def _time_interleaved(fns, repeats: int) -> list[float]:
    """Median seconds of each function, calling them in turn ``repeats`` times (after one warm-up each)."""
    for f in fns:
        f()
    ts = [[] for _ in fns]
    for _ in range(repeats):
        for i, f in enumerate(fns):
            t0 = time.perf_counter()
            f()
            ts[i].append(time.perf_counter() - t0)
    return [statistics.median(t) for t in ts]


def matmul_gflops(n: int = 2048, repeats: int = 3) -> float:
    """fp32 GFLOP/s of an n³ matrix product (2 n³ FLOPs), median of ``repeats``."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    s = _time(lambda: a @ b, repeats)
    return 2 * n**3 / s / 1e9


def bench_preset(preset: str, num_labels: int, batches: tuple[int, ...], repeats: int, gflops: float,
                 use_compile: bool) -> dict:
    from cvampose.inference.predict import Predictor
    from cvampose.models.coding import HeadCoding
    from cvampose.models.cvae import build_cvae
    from cvampose.models.flops import count_flops
    from cvampose.models.heads import HeadsConfig, PoseHeads

    torch.manual_seed(0)
    cvae = build_cvae(preset, num_labels).eval()
    heads = PoseHeads(HeadsConfig(latent_dim=cvae.config.latent_dim, num_labels=num_labels)).eval()
    S = cvae.config.input_size
    pred = Predictor(cvae, heads, HeadCoding(), list(range(1, num_labels + 1)), S, device="cpu")
    res: dict = {"input_size": S}
    x1 = torch.rand(1, 3, S, S)
    y1 = torch.nn.functional.one_hot(torch.zeros(1, dtype=torch.long), num_labels).float()
    enc_flops = count_flops(lambda x, y: cvae.encode(x, y), x1, y1)
    res["encoder_gflop_per_crop"] = enc_flops / 1e9
    floor_ms = enc_flops / (gflops * 1e9) * 1e3
    res["flop_floor_ms_per_crop"] = floor_ms
    import numpy as np

    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])

    def run(x, y, boxes):
        mu, _ = cvae.encode(x, y)
        return pred._poses_from_codes(mu.float(), np.zeros(len(boxes), np.int64), np.ones(len(boxes), np.int64),
                                      boxes, K, (640, 480))

    compiled = None
    if use_compile:
        try:
            compiled = torch.compile(cvae.encoder if hasattr(cvae, "encoder") else cvae.encode)
        except Exception as exc:  # noqa: BLE001
            res["compile_error"] = str(exc)
    for b in batches:
        x = torch.rand(b, 3, S, S)
        y = torch.nn.functional.one_hot(torch.zeros(b, dtype=torch.long), num_labels).float()
        boxes = np.tile([100.0, 100, 50, 50], (b, 1))

        def eager():
            with torch.no_grad():
                run(x, y, boxes)

        xc = x.contiguous(memory_format=torch.channels_last)
        cvae_cl = copy.deepcopy(cvae).to(memory_format=torch.channels_last)

        def inf():
            _inference(run, x, y, boxes)

        def fast():
            with torch.inference_mode():
                mu, _ = cvae_cl.encode(xc, y)
                pred._poses_from_codes(mu.float(), np.zeros(b, np.int64), np.ones(b, np.int64), boxes, K, (640, 480))

        # interleaved, so that the shared CPU's load drifts affect all three alike
        t_e, t_f2, t_f = _time_interleaved((eager, inf, fast), repeats)
        key = "per_crop" if b == 1 else f"per_image_{b}"
        per = b if b == 1 else 1
        res[f"eager_ms_{key}"] = t_e * 1e3 / per
        res[f"inference_mode_ms_{key}"] = t_f2 * 1e3 / per
        res[f"inference_mode_channels_last_ms_{key}"] = t_f * 1e3 / per
        best = min(("no_grad (eager)", t_e), ("inference_mode", t_f2), ("inference_mode+channels_last", t_f),
                   key=lambda p: p[1])  # keep what wins in this run
        res[f"fast_path_{key}"] = best[0]
        res[f"fast_ms_{key}"] = best[1] * 1e3 / per
        floor = floor_ms * b / per
        res[f"eager_over_floor_{key}"] = t_e * 1e3 / per / floor
        res[f"fast_over_floor_{key}"] = best[1] * 1e3 / per / floor
        res[f"eager_over_fast_{key}"] = t_e / best[1]
        if compiled is not None and "compile_error" not in res:
            try:
                def comp():
                    with torch.inference_mode():
                        compiled(x, y)
                res[f"compile_encoder_ms_{key}"] = _time(comp, repeats, warmup=2) * 1e3 / per
            except Exception as exc:  # noqa: BLE001
                res["compile_error"] = str(exc)
    return res


def _inference(run, x, y, boxes):
    with torch.inference_mode():
        run(x, y, boxes)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="Example: python benchmarks/predict.py --quick")
    ap.add_argument("--quick", action="store_true", help="fewer repeats (paper preset: 1 repeat)")
    ap.add_argument("--compile", action="store_true", help="also time torch.compile of the encoder (slow to build)")
    ap.add_argument("--labels", type=int, default=8)
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    torch.manual_seed(0)
    gflops = matmul_gflops(1024 if args.quick else 2048)
    out: dict = {"device": "cpu", "torch_threads": torch.get_num_threads(), "matmul_gflops": gflops,
                 "note": "shared CPU: noisy; fast path = inference_mode (+ channels_last if it wins)"}
    out["compact"] = bench_preset("compact", args.labels, (1, 8), 3 if args.quick else 10, gflops, args.compile)
    out["paper"] = bench_preset("paper", args.labels, (1, 8), 1 if args.quick else 3, gflops, args.compile)
    p, c = out["paper"], out["compact"]
    out.update(
        paper_infer_ms_per_crop_eager=p["eager_ms_per_crop"],
        paper_infer_ms_per_crop_fast=p["fast_ms_per_crop"],
        paper_flop_floor_ms_per_crop=p["flop_floor_ms_per_crop"],
        paper_infer_ms_per_image_8_eager=p["eager_ms_per_image_8"],
        paper_infer_ms_per_image_8_fast=p["fast_ms_per_image_8"],
        compact_infer_ms_per_crop_eager=c["eager_ms_per_crop"],
        compact_infer_ms_per_crop_fast=c["fast_ms_per_crop"],
        compact_infer_ms_per_image_8=c["fast_ms_per_image_8"],
        compact_infer_ms_per_image_8_eager=c["eager_ms_per_image_8"],
    )
    print(json.dumps(out, indent=2))
    if args.out:
        from cvampose.fileio import write_json

        write_json(args.out, out)  # the same text, written atomically
    return 0


if __name__ == "__main__":
    sys.exit(main())
