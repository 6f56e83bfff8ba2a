"""Context crops and jittered boxes: the un-jittered window is the plain crop, a shifted box's window is the
crop of the shifted box, jitter statistics come back from box_error_stats, and the loader hands out
network-sized crops with the window's box."""

from __future__ import annotations

import numpy as np
import torch

from cvampose.data.crop import context_box, crop_and_resize
from cvampose.data.jitter import BoxJitter, box_error_stats, clamp_to_context, cut_windows


def _image(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (240, 320, 3), dtype=np.uint8)


def _chw(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(a).permute(2, 0, 1)[None].float()


def test_context_box_is_the_scaled_square_on_the_box_centre():
    np.testing.assert_allclose(context_box([100, 50, 40, 20], 1.5), [90, 30, 60, 60])


def test_unjittered_window_of_a_context_crop_is_the_plain_crop():
    img = _image()
    box = np.array([50.0, 60.0, 32.0, 24.0])  # square 32 px: 1:1 with a 32 px crop, context 48 px stored at 48
    ctx = crop_and_resize(img, context_box(box, 1.5), 48)
    plain = crop_and_resize(img, box, 32)
    cut = cut_windows(_chw(ctx), box[None], box[None], 1.5, 32, snap=True)
    np.testing.assert_allclose(cut[0].permute(1, 2, 0).numpy(), plain.astype(np.float32), atol=1e-3)


def test_a_shifted_window_is_the_crop_of_the_shifted_box():
    img = _image(1)
    box = np.array([100.0, 80.0, 40.0, 40.0])
    moved = box + np.array([6.0, -4.0, 0.0, 0.0])
    ctx = crop_and_resize(img, context_box(box, 1.5), 60)
    cut = cut_windows(_chw(ctx), box[None], moved[None], 1.5, 40, snap=False)
    np.testing.assert_allclose(cut[0].permute(1, 2, 0).numpy(), crop_and_resize(img, moved, 40).astype(np.float32),
                               atol=1e-3)


def test_jitter_spread_is_what_box_error_stats_measures():
    g = torch.Generator().manual_seed(0)
    boxes = torch.tensor([[100.0, 100.0, 80.0, 60.0]]).repeat(20000, 1)
    jittered = BoxJitter(shift=0.05, scale=0.1)(boxes, g)
    stats = box_error_stats(jittered.numpy(), boxes.numpy())
    assert abs(stats["shift_std"] - 0.05) < 0.003 and abs(stats["scale_std"] - 0.1) < 0.005
    assert BoxJitter().enabled is False and BoxJitter(scale=0.1).enabled is True


def test_clamp_keeps_windows_inside_the_context_square():
    store = np.array([[100.0, 100.0, 40.0, 40.0]])
    wild = np.array([[140.0, 100.0, 70.0, 70.0]])  # too big and too far right for a 1.5 context (60 px)
    out = clamp_to_context(wild, store, 1.5)[0]
    x0, y0, side = context_box(store[0], 1.5)[:3]
    assert max(out[2], out[3]) <= side + 1e-9
    assert x0 - 1e-9 <= out[0] and out[0] + out[2] <= x0 + side + 1e-9
    assert y0 - 1e-9 <= out[1] and out[1] + out[3] <= y0 + side + 1e-9


def test_loader_cuts_context_crops_to_the_network_size_and_reports_the_window(tmp_path):
    from cvampose.data.loader import CropDataset
    from cvampose.data.store import empty_meta, write_split

    img = _image(2)
    boxes = np.array([[50.0, 60.0, 32.0, 24.0], [150.0, 90.0, 30.0, 32.0]])
    inputs = np.stack([crop_and_resize(img, context_box(b, 1.5), 48) for b in boxes])
    meta = empty_meta(2)
    meta["bbox"], meta["label"], meta["obj_id"] = boxes.astype(np.float32), np.array([0, 0]), np.array([1, 1])
    write_split(tmp_path / "train", inputs, None, meta, {"objects": [1], "border": "pad"})
    import json

    man_path = tmp_path / "train" / "manifest.json"
    man = json.loads(man_path.read_text())
    man.update(size=32, input_size=48, context=1.5)
    man_path.write_text(json.dumps(man))
    plain = CropDataset(tmp_path / "train")[[0, 1]]
    assert plain["image"].shape == (2, 3, 32, 32)
    np.testing.assert_allclose(plain["image"][0].permute(1, 2, 0).numpy() * 255,
                               crop_and_resize(img, boxes[0], 32).astype(np.float32), atol=1e-2)
    torch.testing.assert_close(plain["bbox"], torch.from_numpy(boxes).float())
    jittered = CropDataset(tmp_path / "train", seed=3, jitter=BoxJitter(0.05, 0.05))[[0, 1]]
    assert jittered["image"].shape == (2, 3, 32, 32)
    assert not torch.allclose(jittered["bbox"], plain["bbox"])
