"""Training crops that look like test crops: the network's input cut on the fly from a context crop with a
randomly shifted and scaled box (GDR-Net's dynamic zoom-in, with the spread matched to the detector).

``cvampose preprocess --context F`` stores each *training* crop as the square of F × the box side around the
box centre, at round(F × size) px (:func:`cvampose.data.crop.context_box`); val and test crops stay plain crops of their box.
:func:`cut_windows` resamples the network's ``size`` px input from it (bilinear) for a given box: the box's own
pixel-snapped square when there is no jitter, exactly what :func:`cvampose.data.crop.crop_and_resize` cuts;
with :class:`BoxJitter` the box centre moves by N(0, shift·w), N(0, shift·h) and each side is scaled by
exp(N(0, scale)). The jittered box replaces the batch's ``bbox``, so the pose targets and box features come
from the box the network saw. A pixel-aligned (``crop``) target is stored over the same context square and
cut with the same window; the centred (``allocentric``, ``camera``) targets do not depend on the box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F

from cvampose.data.crop import context_box, square_bounds


@dataclass(frozen=True)
class BoxJitter:
    """Random box shift (σ as a fraction of the box side) and log-scale (σ of log(side ratio)) per crop."""

    shift: float = 0.0
    scale: float = 0.0

    @property
    def enabled(self) -> bool:
        return self.shift > 0 or self.scale > 0

    def __call__(self, bbox: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """(B, 4) float [x, y, w, h] → jittered boxes, same dtype."""
        b = bbox.double()
        eps = torch.randn((len(b), 4), generator=generator, dtype=torch.float64)
        w = b[:, 2] * torch.exp(self.scale * eps[:, 2])
        h = b[:, 3] * torch.exp(self.scale * eps[:, 3])
        cx = b[:, 0] + b[:, 2] / 2 + self.shift * b[:, 2] * eps[:, 0]
        cy = b[:, 1] + b[:, 3] / 2 + self.shift * b[:, 3] * eps[:, 1]
        return torch.stack([cx - w / 2, cy - h / 2, w, h], 1).to(bbox.dtype)


def _snapped_squares(bbox: np.ndarray) -> np.ndarray:
    """(B, 3) pixel-snapped (x0, y0, side) of each box's square, as crop_and_resize cuts it."""
    return np.array([square_bounds(b) for b in bbox], dtype=np.float64).reshape(-1, 3)


def _continuous_squares(bbox: np.ndarray) -> np.ndarray:
    """(B, 3) (x0, y0, side) of each box's square, not snapped (for jittered boxes)."""
    side = np.maximum(bbox[:, 2], bbox[:, 3])
    return np.stack([bbox[:, 0] + bbox[:, 2] / 2 - side / 2, bbox[:, 1] + bbox[:, 3] / 2 - side / 2, side], 1)


def cut_windows(stored: torch.Tensor, store_bbox: np.ndarray, window_bbox: np.ndarray, context: float,
                size: int, snap: bool) -> torch.Tensor:
    """The ``size`` px crops of the boxes ``window_bbox`` out of context crops ``stored`` (B, 3, S, S).

    ``store_bbox`` (B, 4) are the boxes the context crops were made for (their context squares are
    recomputed exactly as preprocess cut them); ``snap`` uses each window box's pixel-snapped square (no
    jitter: the plain crop), otherwise its continuous square. Outside the context crop is black (pad)."""
    ctx = _snapped_squares(np.stack([context_box(b, context) for b in store_bbox]) if len(store_bbox)
                           else np.zeros((0, 4)))
    win = _snapped_squares(window_bbox) if snap else _continuous_squares(window_bbox)
    steps = (np.arange(size) + 0.5) / size  # output pixel centres as fractions of the window side
    # grid_sample (align_corners=False): -1 and +1 are the outer edges of the context crop.
    gx = 2 * (win[:, :1] + steps[None] * win[:, 2:3] - ctx[:, :1]) / ctx[:, 2:3] - 1
    gy = 2 * (win[:, 1:2] + steps[None] * win[:, 2:3] - ctx[:, 1:2]) / ctx[:, 2:3] - 1
    grid = np.stack(np.broadcast_arrays(gx[:, None, :], gy[:, :, None]), axis=-1)  # (B, size, size, 2)
    grid_t = torch.from_numpy(grid).to(stored.dtype)
    return F.grid_sample(stored, grid_t, mode="bilinear", padding_mode="zeros", align_corners=False)


def clamp_to_context(window_bbox: np.ndarray, store_bbox: np.ndarray, context: float) -> np.ndarray:
    """Window boxes moved and shrunk just enough that their squares stay inside the context squares (a
    jitter larger than the stored context would otherwise show black borders no test crop has)."""
    out = window_bbox.astype(np.float64).copy()
    for i, (wb, sb) in enumerate(zip(out, store_bbox)):
        cx0, cy0, cs = context_box(sb, context)[[0, 1, 2]]
        side = max(wb[2], wb[3])
        if side > cs:
            wb[2:] *= cs / side
            side = cs
        cx, cy = wb[0] + wb[2] / 2, wb[1] + wb[3] / 2
        cx = min(max(cx, cx0 + side / 2), cx0 + cs - side / 2)
        cy = min(max(cy, cy0 + side / 2), cy0 + cs - side / 2)
        wb[0], wb[1] = cx - wb[2] / 2, cy - wb[3] / 2
    return out


def box_error_stats(det_bbox: np.ndarray, gt_bbox: np.ndarray) -> dict[str, float]:
    """How detected boxes differ from the true ones, in the terms of :class:`BoxJitter`: the std of the
    centre offset over the box side (x and y pooled) and of log(side ratio) (w and h pooled)."""
    det, gt = np.asarray(det_bbox, np.float64).reshape(-1, 4), np.asarray(gt_bbox, np.float64).reshape(-1, 4)
    dx = (det[:, 0] + det[:, 2] / 2 - gt[:, 0] - gt[:, 2] / 2) / gt[:, 2]
    dy = (det[:, 1] + det[:, 3] / 2 - gt[:, 1] - gt[:, 3] / 2) / gt[:, 3]
    lw, lh = np.log(det[:, 2] / gt[:, 2]), np.log(det[:, 3] / gt[:, 3])
    shift = np.concatenate([dx, dy])
    scale = np.concatenate([lw, lh])
    return {"n": int(len(det)), "shift_std": float(np.std(shift)), "scale_std": float(np.std(scale)),
            "shift_median_abs": float(np.median(np.abs(shift))), "scale_median_abs": float(np.median(np.abs(scale))),
            "robust_shift_std": float(1.4826 * np.median(np.abs(shift - np.median(shift)))),
            "robust_scale_std": float(1.4826 * np.median(np.abs(scale - np.median(scale))))}


__all__ = ["BoxJitter", "box_error_stats", "clamp_to_context", "cut_windows"]
