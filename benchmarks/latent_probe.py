"""How much rotation a trained run's latent space holds: nearest-neighbour rotation error on the val split.

For each of N validation crops, the training crop of the same object nearest by (a) the CVAE's latent code
mu (cosine similarity) and (b) the clean reconstruction target's pixels gives a rotation; the geodesic
error to the crop's GT rotation is summarised. (b) says whether the data determine rotation at all, (a)
whether the encoder has learned it; random pairs give the chance level. Prints one JSON object.

Example: python benchmarks/latent_probe.py --run demo_out/run --n 300
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def geodesic_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle (N,) in degrees between rotation batches (N,3,3)."""
    cos = (np.einsum("nij,nij->n", Ra, Rb) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def nn_rotation_errors(feat_train: np.ndarray, feat_val: np.ndarray, lab_train: np.ndarray, lab_val: np.ndarray,
                       R_train: np.ndarray, R_val: np.ndarray, cosine: bool) -> np.ndarray:
    """Rotation error of the same-object nearest training neighbour of every val row."""
    if cosine:
        feat_train = feat_train / np.linalg.norm(feat_train, axis=1, keepdims=True)
        feat_val = feat_val / np.linalg.norm(feat_val, axis=1, keepdims=True)
    errs = np.empty(len(feat_val))
    for i in range(len(feat_val)):
        rows = np.flatnonzero(lab_train == lab_val[i])
        if cosine:
            j = rows[np.argmax(feat_train[rows] @ feat_val[i])]
        else:
            j = rows[np.argmin(((feat_train[rows] - feat_val[i]) ** 2).sum(1))]
        errs[i] = geodesic_deg(R_train[j:j + 1], R_val[i:i + 1])[0]
    return errs


def _summary(errs: np.ndarray) -> dict:
    return {"median_deg": round(float(np.median(errs)), 2), "frac_below_30deg": round(float(np.mean(errs < 30)), 3)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="Example: python benchmarks/latent_probe.py --run demo_out/run --n 300")
    ap.add_argument("--run", required=True, help="run folder with latents/ (cvampose train cvae)")
    ap.add_argument("--n", type=int, default=300, help="validation crops probed (default 300)")
    ap.add_argument("--frame", choices=["allocentric", "camera"], default="allocentric",
                    help="compare rotations about the crops' viewing rays (default: what a crop shows) or R_m2c")
    args = ap.parse_args(argv)

    from safetensors.numpy import load_file

    from cvampose.data.store import CropStore

    run = Path(args.run)
    store_root = Path(json.loads((run / "config.json").read_text())["store"])
    train, val = CropStore(store_root / "train"), CropStore(store_root / "val")
    lat_t, lat_v = load_file(str(run / "latents" / "train.safetensors")), load_file(str(run / "latents" / "val.safetensors"))
    n = min(args.n, len(val))
    lab_t, lab_v = train.meta["label"], val.meta["label"][:n]
    R_t, R_v = train.meta["R"], val.meta["R"][:n]
    if args.frame == "allocentric":
        from cvampose.models.view_ray import to_allocentric

        R_t = to_allocentric(R_t, train.meta["K"], train.meta["bbox"])
        R_v = to_allocentric(R_v, val.meta["K"][:n], val.meta["bbox"][:n])
    mu_t = lat_t["mu"][np.argsort(lat_t["index"])]
    mu_v = lat_v["mu"][np.argsort(lat_v["index"])][:n]
    pix_t = np.asarray(train.targets).reshape(len(train), -1).astype(np.float32) / 255
    pix_v = np.asarray(val.targets[:n]).reshape(n, -1).astype(np.float32) / 255
    rng = np.random.default_rng(0)
    out = {
        "run": str(run), "val_crops": n, "frame": args.frame,
        "latent_nn": _summary(nn_rotation_errors(mu_t, mu_v, lab_t, lab_v, R_t, R_v, cosine=True)),
        "clean_target_pixel_nn": _summary(nn_rotation_errors(pix_t, pix_v, lab_t, lab_v, R_t, R_v, cosine=False)),
        "random_pairs": _summary(geodesic_deg(R_t[rng.integers(0, len(train), n)], R_v)),
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
