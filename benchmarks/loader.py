"""Benchmark CropDataset (one memmap fancy index per batch) against a loader that reads one PNG per sample
(input and target, as the published code does), over the same crops. Prints one JSON object with
samples/s of each and their ratio, measured in the same run (timings on a shared CPU are noisy).

Usage: python benchmarks/loader.py [STORE/train] [--quick] [--batch-size 128] [--loader-workers 0]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def synthetic_store(path: Path, n: int, size: int, seed: int = 0):
    """A store of ``n`` smooth, object-like crops (low-frequency colour fields + a disc), PNG-compressible
    like real crops, so the PNG side is not penalised by incompressible noise."""
    import cv2

    from cvampose.data.store import empty_meta, write_split

    rng = np.random.default_rng(seed)
    inputs = np.empty((n, size, size, 3), np.uint8)
    targets = np.zeros((n, size, size, 3), np.uint8)
    yy, xx = np.mgrid[:size, :size]
    for i in range(n):
        low = rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)
        inputs[i] = cv2.resize(low, (size, size), interpolation=cv2.INTER_CUBIC)
        r = rng.uniform(0.2, 0.45) * size
        disc = (yy - size / 2) ** 2 + (xx - size / 2) ** 2 < r * r
        col = rng.integers(60, 255, 3)
        shade = (0.6 + 0.4 * (1 - xx / size))[..., None]
        inputs[i][disc] = (col * shade[disc]).astype(np.uint8)
        targets[i][disc] = (col * shade[disc]).astype(np.uint8)
    meta = empty_meta(n)
    meta["label"][:] = rng.integers(0, 8, n)
    meta["obj_id"][:] = np.array([1, 5, 6, 8, 9, 10, 11, 12])[meta["label"]]
    meta["bbox"][:] = rng.uniform(0, 300, (n, 4))
    meta["K"][:] = np.eye(3)
    meta["R"][:] = np.eye(3)
    meta["t"][:] = [0, 0, 800]
    meta["centre"][:] = 0
    return write_split(path, inputs, targets, meta, {"objects": [1, 5, 6, 8, 9, 10, 11, 12], "border": "pad"})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog="Example: python benchmarks/loader.py --quick")
    ap.add_argument("--quick", action="store_true", help="1,024 crops instead of 4,096")
    ap.add_argument("store", metavar="STORE_SPLIT", nargs="?", default=None,
                    help="an existing store split with targets, e.g. STORE/train (default: synthetic)")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--loader-workers", type=int, default=0, metavar="N", help="DataLoader worker processes (default 0)")
    ap.add_argument("--epochs", type=int, default=2)
    args = ap.parse_args(argv)

    import cv2
    import torch

    from cvampose.data.loader import CropDataset, make_loader
    from cvampose.data.store import CropStore

    torch.manual_seed(0)
    tmp = tempfile.TemporaryDirectory(prefix="cvam-bench-loader-")
    work = Path(tmp.name)
    if args.store:
        store = CropStore(args.store)
    else:
        store = synthetic_store(work / "store" / "train", 1024 if args.quick else 4096, args.size)
    if store.targets is None:
        print("benchmark: the store has no targets (a test split); use a train/val split", file=sys.stderr)
        return 2
    n = len(store)
    # The same crops as one PNG per sample (input + target), as the published loader reads them.
    (work / "png" / "inputs").mkdir(parents=True)
    (work / "png" / "targets").mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(work / "png" / "inputs" / f"{i:06d}.png"), np.ascontiguousarray(store.inputs[i][:, :, ::-1]))
        cv2.imwrite(str(work / "png" / "targets" / f"{i:06d}.png"), np.ascontiguousarray(store.targets[i][:, :, ::-1]))
    png_bytes = sum(p.stat().st_size for p in (work / "png").rglob("*.png"))
    meta = store.meta
    L = len(store.objects)

    class PngDataset(torch.utils.data.Dataset):
        """One file open + PNG decode per image per sample; the same keys as CropDataset."""

        def __len__(self):
            return n

        def __getitem__(self, i):
            img = cv2.imread(str(work / "png" / "inputs" / f"{i:06d}.png"), cv2.IMREAD_COLOR)[:, :, ::-1]
            tgt = cv2.imread(str(work / "png" / "targets" / f"{i:06d}.png"), cv2.IMREAD_COLOR)[:, :, ::-1]
            label = int(meta["label"][i])
            return {
                "image": torch.from_numpy(img.copy()).permute(2, 0, 1).float() / 255,
                "target": torch.from_numpy(tgt.copy()).permute(2, 0, 1).float() / 255,
                "label": torch.nn.functional.one_hot(torch.tensor(label), L).float(),
                "label_index": torch.tensor(label),
                "bbox": torch.from_numpy(meta["bbox"][i].astype(np.float32)),
                "K": torch.from_numpy(meta["K"][i].astype(np.float32)),
                "R": torch.from_numpy(meta["R"][i].astype(np.float32)),
                "t": torch.from_numpy(meta["t"][i].astype(np.float32)),
                "centre": torch.from_numpy(meta["centre"][i].astype(np.float32)),
                "index": torch.tensor(i),
            }

    def rate(loader) -> float:
        next(iter(loader))  # warm-up (worker start, first reads)
        seen = 0
        t0 = time.perf_counter()
        for _ in range(args.epochs):
            for batch in loader:
                seen += batch["image"].shape[0]
        return seen / (time.perf_counter() - t0)

    crop_loader = make_loader(CropDataset(store), args.batch_size, shuffle=True, seed=0, num_workers=args.loader_workers)
    png_loader = torch.utils.data.DataLoader(PngDataset(), batch_size=args.batch_size, shuffle=True,
                                             generator=torch.Generator().manual_seed(0), num_workers=args.loader_workers)
    crop_rate = rate(crop_loader)
    png_rate = rate(png_loader)
    store_bytes = sum(p.stat().st_size for p in store.path.iterdir() if p.is_file())
    out = {
        "crops": n, "size": store.size, "batch_size": args.batch_size, "loader_workers": args.loader_workers,
        "epochs": args.epochs, "torch_threads": torch.get_num_threads(),
        "crop_store_samples_per_s": round(crop_rate, 1),
        "png_per_sample_samples_per_s": round(png_rate, 1),
        "ratio": round(crop_rate / png_rate, 2),
        "meets_5x": crop_rate / png_rate >= 5,
        "store_mb_per_1000_crops": round(store_bytes / n * 1000 / 2**20, 2),
        "png_mb_per_1000_crops": round(png_bytes / n * 1000 / 2**20, 2),
        "note": "same process, same crops, warm page cache; shared CPU: absolute rates noisy",
    }
    print(json.dumps(out, indent=2))
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
