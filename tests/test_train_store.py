"""Tiny crop stores for the training tests (built in the store layout with the data package's writer)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cvampose.data.store import CropStore, empty_meta, write_split

K_TOY = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


def make_store(root: Path, size: int = 16, counts=(("train", 24), ("val", 8), ("test", 5)), labels: int = 2,
               seed: int = 0) -> Path:
    """A learnable toy store: the clean target is a grey square whose brightness is the label and whose
    size cycles with the row; the input is the target plus noise. Poses are finite (identity, 500 mm)."""
    rng = np.random.default_rng(seed)
    for split, n in counts:
        lab = rng.integers(0, labels, n)
        tgt = np.zeros((n, size, size, 3), np.uint8)
        for i in range(n):
            r = 2 + (i % (size // 4))
            tgt[i, size // 2 - r : size // 2 + r, size // 2 - r : size // 2 + r] = 60 + 150 * lab[i] // max(1, labels - 1)
        inp = np.clip(tgt.astype(int) + rng.integers(0, 40, tgt.shape), 0, 255).astype(np.uint8)
        meta = empty_meta(n)
        meta["label"] = lab.astype(np.int32)
        meta["obj_id"] = (lab + 1).astype(np.int32)
        meta["bbox"] = np.tile([10.0, 20.0, 40.0, 40.0], (n, 1)).astype(np.float32)
        meta["K"] = np.tile(K_TOY, (n, 1, 1))
        meta["R"] = np.tile(np.eye(3), (n, 1, 1))
        meta["t"] = np.tile([0.0, 0.0, 500.0], (n, 1))
        meta["centre"] = np.tile([320.0, 240.0], (n, 1))
        write_split(root / split, inp, tgt if split != "test" else None, meta,
                    {"objects": list(range(1, labels + 1)), "border": "pad"})
    return root


def test_toy_store_opens_with_expected_shapes(tmp_path):
    root = make_store(tmp_path / "store")
    train = CropStore(root / "train")
    assert train.inputs.shape == (24, 16, 16, 3) and train.targets.shape == (24, 16, 16, 3)
    assert CropStore(root / "test").targets is None
    assert train.objects == [1, 2]

pytestmark = pytest.mark.usefixtures("one_thread")  # conftest.py
