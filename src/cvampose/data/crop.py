"""Crop-and-resize of one object box (DESIGN.md point 1): the square of side max(w, h) centred on the box.

Pixel convention (ARCHITECTURE.md): pixel (u, v) covers [u, u+1) x [v, v+1), and a box ``[x, y, w, h]``
covers the continuous interval [x, x+w) x [y, y+h), i.e. pixel columns x .. x+w-1 for an integer BOP box.
The square is snapped to whole pixels: side ``s = ceil(max(w, h))`` and top-left corner
``round(c - s/2)`` (ties rounded up), so the crop of an integer box with even-sized sides is exact.

Border modes:
  * ``pad`` (default): keep the square, fill pixels outside the image with 0 (aspect ratio preserved);
  * ``clip`` (the published code): clip the square to the image and resize the clipped, possibly
    non-square patch to ``size x size`` (truncated objects get stretched).

Interpolation: bicubic (``cv2.INTER_CUBIC``) as the paper, except for large downscales (square side more
than twice ``size``), where ``cv2.INTER_AREA`` is used instead to avoid aliasing (``interpolation="auto"``).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from cvampose.data.config import BORDER_MODES, INTERPOLATIONS


class CropError(ValueError):
    """A box that cannot be cropped (zero/negative size, non-finite, entirely outside the image).

    ``reason`` is a short key (``"non_finite"``, ``"zero_size"``, ``"outside_image"``) used to count skips.
    """

    def __init__(self, reason: str, message: str):
        self.reason = reason
        super().__init__(message)

    def __reduce__(self):  # rebuilt intact in another process
        return type(self), (self.reason, str(self))


def square_box(bbox_xywh) -> tuple[float, float, float]:
    """The square around ``bbox_xywh = [x, y, w, h]`` (px): ``(cx, cy, side)`` with ``cx = x + w/2``,
    ``cy = y + h/2`` and ``side = max(w, h)`` (continuous, before snapping to pixels)."""
    x, y, w, h = _as_box(bbox_xywh)
    return x + w / 2.0, y + h / 2.0, max(w, h)


def square_bounds(bbox_xywh) -> tuple[int, int, int]:
    """The pixel-snapped square ``(x0, y0, side)`` that is cut out: columns x0 .. x0+side-1, rows
    y0 .. y0+side-1 (may extend beyond the image)."""
    cx, cy, s = square_box(bbox_xywh)
    side = max(1, int(math.ceil(s - 1e-9)))
    x0 = int(math.floor(cx - side / 2.0 + 0.5))
    y0 = int(math.floor(cy - side / 2.0 + 0.5))
    return x0, y0, side


MIN_BOX_SIDE = 2.0
"""Boxes whose longer side is below this (px) are refused: a crop upsampled from a few pixels carries no
pose, and the distance the box size implies would be a wild guess (a 1x1 px box: tens of metres)."""
MAX_BOX_FACTOR = 4.0
"""Boxes whose longer side exceeds this many times the image's longer side are refused (bounds the square
a crop allocates: a 1e7 px box would need terabytes)."""


def context_box(bbox_xywh, context: float) -> np.ndarray:
    """[x, y, w, h] of the square of ``context`` × max(w, h) centred on the box (continuous px): the stored
    area of a context crop (``cvampose preprocess --context``, :mod:`cvampose.data.jitter`)."""
    x, y, w, h = (float(v) for v in np.asarray(bbox_xywh, dtype=np.float64).reshape(4))
    side = context * max(w, h)
    return np.array([x + w / 2 - side / 2, y + h / 2 - side / 2, side, side])


def context_size(size: int, context: float) -> int:
    """Side in px of a stored context crop for a network input of ``size`` px."""
    return int(round(size * context))


def check_box(bbox_xywh, image_wh: tuple[int, int]) -> None:
    """Raise :class:`CropError` unless the box is finite, has positive size, is neither tiny (longer side <
    :data:`MIN_BOX_SIDE`) nor huge (> :data:`MAX_BOX_FACTOR` x the image) and overlaps the image
    (``image_wh = (width, height)``)."""
    x, y, w, h = _as_box(bbox_xywh)
    width, height = image_wh
    if w <= 0 or h <= 0:
        raise CropError("zero_size", f"box {[x, y, w, h]} has zero or negative size")
    if max(w, h) < MIN_BOX_SIDE:
        raise CropError("too_small", f"box {[x, y, w, h]} is under {MIN_BOX_SIDE:g} px")
    if max(w, h) > MAX_BOX_FACTOR * max(width, height):
        raise CropError("too_large", f"box {[x, y, w, h]} is over {MAX_BOX_FACTOR:g}x the {width}x{height} image")
    if x >= width or y >= height or x + w <= 0 or y + h <= 0:
        raise CropError("outside_image", f"box {[x, y, w, h]} lies outside the {width}x{height} image")


def crop_and_resize(
    image: np.ndarray,
    bbox_xywh,
    size: int,
    border: Literal["pad", "clip"] = "pad",
    interpolation: str = "auto",
) -> np.ndarray:
    """Cut the square around ``bbox_xywh`` out of ``image`` (H,W,C or H,W uint8) and resize it to
    ``(size, size, C)`` uint8. ``border``: ``pad`` (zeros outside the image) or ``clip`` (see module doc).
    Raises :class:`CropError` for a degenerate box."""
    import cv2  # local: OpenCV is slow to import; it loads on the first crop

    if border not in BORDER_MODES:
        raise ValueError(f"border must be one of {BORDER_MODES}, got {border!r}")
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
    if image.ndim not in (2, 3):
        raise ValueError(f"image must be HxW or HxWxC, got shape {image.shape}")
    height, width = image.shape[:2]
    check_box(bbox_xywh, (width, height))
    x0, y0, side = square_bounds(bbox_xywh)
    # Overlap of the square with the image.
    ux0, uy0 = max(x0, 0), max(y0, 0)
    ux1, uy1 = min(x0 + side, width), min(y0 + side, height)
    if ux1 <= ux0 or uy1 <= uy0:  # cannot happen after check_box, kept as a guard
        raise CropError("outside_image", f"square of box {list(bbox_xywh)} does not overlap the image")
    if border == "pad":
        if (ux0, uy0, ux1, uy1) == (x0, y0, x0 + side, y0 + side):
            patch = image[y0 : y0 + side, x0 : x0 + side]
        else:
            patch = np.zeros((side, side) + image.shape[2:], dtype=image.dtype)
            patch[uy0 - y0 : uy1 - y0, ux0 - x0 : ux1 - x0] = image[uy0:uy1, ux0:ux1]
    else:
        patch = image[uy0:uy1, ux0:ux1]
    ph, pw = patch.shape[:2]
    if (ph, pw) == (size, size):
        out = np.ascontiguousarray(patch)
    else:
        out = cv2.resize(np.ascontiguousarray(patch), (size, size), interpolation=_cv2_flag(interpolation, max(ph, pw), size))
    if out.ndim == 2 and image.ndim == 3:  # cv2 drops a single channel axis
        out = out[:, :, None]
    return out


def _cv2_flag(interpolation: str, side: int, size: int) -> int:
    import cv2  # local: OpenCV is slow to import; it loads on the first crop

    if interpolation == "auto":
        interpolation = "area" if side > 2 * size else "cubic"
    return {
        "cubic": cv2.INTER_CUBIC,
        "area": cv2.INTER_AREA,
        "linear": cv2.INTER_LINEAR,
        "nearest": cv2.INTER_NEAREST,
    }[interpolation]


def _as_box(bbox_xywh) -> tuple[float, float, float, float]:
    box = np.asarray(bbox_xywh, dtype=np.float64).reshape(-1)
    if box.shape != (4,):
        raise CropError("bad_shape", f"box must have 4 numbers [x, y, w, h], got {box.shape[0]}")
    if not np.all(np.isfinite(box)):
        raise CropError("non_finite", f"box {box.tolist()} is not finite")
    x, y, w, h = (float(v) for v in box)
    return x, y, w, h
