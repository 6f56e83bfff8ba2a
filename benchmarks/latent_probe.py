"""How much rotation a trained run's latent space holds: nearest-neighbour rotation error on the val split.

For each of N validation crops, the training crop of the same object nearest by (a) the CVAE's latent code
mu (cosine similarity) and (b) the clean reconstruction target's pixels gives a rotation; the geodesic
error to the crop's GT rotation is summarised. (b) says whether the data determine rotation at all, (a)
whether the encoder has learned it; random pairs give the chance level; with trained heads in RUN/heads,
(c) the rotation head on the same crops says whether regression reads the code as well as a look-up does.
Angles are to the closest symmetric equivalent of the GT (symmetries from the source dataset's
models_info, as the heads report them; ``--plain-angles``: without). Prints one JSON object.

Example: python benchmarks/latent_probe.py demo_out/run --n 300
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


def angle_errors(R_pred: np.ndarray, R_gt: np.ndarray, labels: np.ndarray, syms: list | None) -> np.ndarray:
    """Angles (N,) in degrees; with ``syms`` (per label (S,3,3) torch tensors) to the closest symmetric
    equivalent of R_gt."""
    if syms is None:
        return geodesic_deg(R_pred, R_gt)
    import torch

    from cvampose.models.losses import symmetric_rotation_deg

    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64)  # noqa: E731
    return symmetric_rotation_deg(t(R_pred), t(R_gt), torch.as_tensor(labels).long(),
                                  [S.double() for S in syms]).numpy()


def nn_rotation_errors(feat_train: np.ndarray, feat_val: np.ndarray, lab_train: np.ndarray, lab_val: np.ndarray,
                       R_train: np.ndarray, R_val: np.ndarray, cosine: bool, syms: list | None = None) -> np.ndarray:
    """Rotation error of the same-object nearest training neighbour of every val row."""
    if cosine:
        feat_train = feat_train / np.linalg.norm(feat_train, axis=1, keepdims=True)
        feat_val = feat_val / np.linalg.norm(feat_val, axis=1, keepdims=True)
    nearest = np.empty(len(feat_val), dtype=np.int64)
    for i in range(len(feat_val)):
        rows = np.flatnonzero(lab_train == lab_val[i])
        if cosine:
            nearest[i] = rows[np.argmax(feat_train[rows] @ feat_val[i])]
        else:
            nearest[i] = rows[np.argmin(((feat_train[rows] - feat_val[i]) ** 2).sum(1))]
    return angle_errors(R_train[nearest], R_val, lab_val, syms)


def head_rotation_errors(run: Path, mu_val: np.ndarray, lab_val: np.ndarray, R_val: np.ndarray, syms: list | None) -> np.ndarray:
    """Rotation error of the run's trained rotation head (RUN/heads) on the val codes, in its own frame."""
    import torch

    from cvampose.models.rotation import rot6d_to_rotmat
    from cvampose.run.folder import Run

    heads, _ = Run(run).load_heads(device="cpu")
    y = torch.nn.functional.one_hot(torch.as_tensor(lab_val).long(), heads.config.num_labels).float()
    with torch.no_grad():
        R = rot6d_to_rotmat(heads.rotation(torch.as_tensor(mu_val).float(), y)).double().numpy()
    return angle_errors(R, R_val, lab_val, syms)


def _summary(errs: np.ndarray) -> dict:
    return {"median_deg": round(float(np.median(errs)), 2), "mean_deg": round(float(np.mean(errs)), 2),
            "frac_below_15deg": round(float(np.mean(errs < 15)), 3),
            "frac_below_30deg": round(float(np.mean(errs < 30)), 3)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="Example: python benchmarks/latent_probe.py demo_out/run --n 300")
    ap.add_argument("run", metavar="RUN", help="run folder with latents/ (cvampose train cvae)")
    ap.add_argument("--n", type=int, default=300, help="validation crops probed (default 300)")
    ap.add_argument("--frame", choices=["allocentric", "camera"], default="allocentric",
                    help="compare rotations about the crops' viewing rays (default: what a crop shows) or R_m2c")
    ap.add_argument("--plain-angles", action="store_true", help="ignore the objects' symmetries")
    args = ap.parse_args(argv)

    from safetensors.numpy import load_file

    from cvampose.data.store import CropStore

    run = Path(args.run)
    run_cfg = json.loads((run / "config.json").read_text())
    store_root = Path(run_cfg["store"])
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
    syms = None
    if not args.plain_angles:
        from cvampose.train.common import rotation_symmetries

        syms, _ = rotation_symmetries(store_root, list(run_cfg["objects"]))
    pix_t = np.asarray(train.targets).reshape(len(train), -1).astype(np.float32) / 255
    pix_v = np.asarray(val.targets[:n]).reshape(n, -1).astype(np.float32) / 255
    rng = np.random.default_rng(0)
    out = {
        "run": str(run), "val_crops": n, "frame": args.frame, "symmetric_angles": syms is not None,
        "latent_nn": _summary(nn_rotation_errors(mu_t, mu_v, lab_t, lab_v, R_t, R_v, cosine=True, syms=syms)),
        "clean_target_pixel_nn": _summary(nn_rotation_errors(pix_t, pix_v, lab_t, lab_v, R_t, R_v, cosine=False, syms=syms)),
        "random_pairs": _summary(angle_errors(R_t[rng.integers(0, len(train), n)], R_v, lab_v, syms)),
    }
    if (run / "heads" / "model.safetensors").is_file():
        heads_cfg = json.loads((run / "heads" / "config.json").read_text())
        if heads_cfg.get("coding", {}).get("rotation", "camera") == args.frame:
            out["rotation_head"] = _summary(head_rotation_errors(run, mu_v, lab_v, R_v, syms))
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
