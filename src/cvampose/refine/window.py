"""The image region a detection's poses are compared with: a square around its box, resampled to a few
dozen pixels, with the intrinsics of that small image and a colour model of the background around the box.

Pixel conventions as everywhere (pixel u covers [u, u+1)): window pixel j covers the image interval
[x0 + j / a, x0 + (j + 1) / a) with a = size / side, so a pose rendered with :attr:`Window.K` lands on the
window's pixels exactly as on the image's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cvampose.render.raycast import SampleCamera

# A colour outside every histogram bin of the background still has this density (an occluder, a colour the
# ring does not show): the uniform density over the RGB cube, per grey level cubed.
UNIFORM_DENSITY = 1.0 / 256.0 ** 3


@dataclass
class Window:
    """One detection's window: ``image`` (size, size, 3) float32 RGB, ``valid`` (size, size) bool (inside the
    image), ``K`` (3, 3) the intrinsics that project camera points into it, the square ``(x0, y0, side)`` in
    image pixels, and ``log_background`` (size, size) float32: the log density of each pixel's colour under
    the background model (colour histogram of the ring between the box and the window's border)."""

    image: np.ndarray
    valid: np.ndarray
    K: np.ndarray
    square: tuple[float, float, float]
    log_background: np.ndarray

    def sample_camera(self, supersample: int) -> SampleCamera:
        """The checked camera that casts ``supersample`` rays a side per window pixel (made once per count)."""
        cams = self.__dict__.setdefault("_cameras", {})
        if supersample not in cams:
            cams[supersample] = SampleCamera.of(self.K, self.size, self.size, supersample)
        return cams[supersample]

    def __post_init__(self) -> None:
        self.stack = np.concatenate([self.image, self.log_background[..., None],
                                     self.valid[..., None].astype(np.float32)], axis=2)
        """(size, size, 5) float32: RGB, log background density, inside-the-image, for bilinear sampling."""

    @property
    def size(self) -> int:
        return int(self.image.shape[0])

    @property
    def scale(self) -> float:
        """Window pixels per image pixel."""
        return self.size / self.square[2]


def window_square(bbox_xywh, context: float) -> tuple[float, float, float]:
    """(x0, y0, side) of the square of ``context`` x max(w, h) centred on the box (continuous image px)."""
    x, y, w, h = (float(v) for v in np.asarray(bbox_xywh, np.float64).reshape(4))
    side = context * max(w, h)
    return x + w / 2.0 - side / 2.0, y + h / 2.0 - side / 2.0, side


def window_camera(K: np.ndarray, square: tuple[float, float, float], size: int) -> np.ndarray:
    """K (3, 3) of a ``size`` x ``size`` image of the square ``(x0, y0, side)`` of a camera with intrinsics K."""
    x0, y0, side = square
    a = size / side
    return np.array([[a, 0.0, -a * x0], [0.0, a, -a * y0], [0.0, 0.0, 1.0]]) @ np.asarray(K, np.float64)


def resample(rgb: np.ndarray, square: tuple[float, float, float], size: int) -> tuple[np.ndarray, np.ndarray]:
    """The square of ``rgb`` (H, W, 3) uint8 at ``size`` px: (image (size, size, 3) float32, valid (size, size)
    bool). Bilinear at each window pixel's centre after a Gaussian prefilter of the image where the window
    shrinks it (sigma = half a window pixel, in image pixels), so a small window does not alias."""
    import cv2  # local: OpenCV is slow to import; it loads when a window is cut

    x0, y0, side = square
    a = size / side
    sigma = 0.5 / a if a < 0.75 else 0.0
    # only the part of the image the window reads (plus the prefilter's reach) is blurred and warped
    pad = int(math.ceil(3.0 * sigma)) + 2
    h, w = rgb.shape[:2]
    c0, r0 = max(int(math.floor(x0)) - pad, 0), max(int(math.floor(y0)) - pad, 0)
    c1, r1 = min(int(math.ceil(x0 + side)) + pad, w), min(int(math.ceil(y0 + side)) + pad, h)
    if c1 <= c0 or r1 <= r0:  # the window lies outside the image
        return np.zeros((size, size, 3), np.float32), np.zeros((size, size), bool)
    src = rgb[r0:r1, c0:c1]
    if sigma > 0:
        src = cv2.GaussianBlur(src, (0, 0), sigma)
    # window pixel j's centre (j + .5) / a + x0 in continuous coordinates is (j + .5) / a + x0 - .5 in OpenCV's
    # (integer pixel centres), minus the region's corner; WARP_INVERSE_MAP takes that window -> region map
    M = np.array([[1.0 / a, 0.0, 0.5 / a + x0 - 0.5 - c0], [0.0, 1.0 / a, 0.5 / a + y0 - 0.5 - r0]])
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    out = cv2.warpAffine(src, M, (size, size), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    # inside the image: the window pixel's centre lies within the image (bilinear reads stay within a pixel)
    g = (np.arange(size) + 0.5) / a
    in_x = (x0 + g >= 0.0) & (x0 + g <= w)
    in_y = (y0 + g >= 0.0) & (y0 + g <= h)
    return out.astype(np.float32), in_y[:, None] & in_x[None, :]


def background_log_density(image: np.ndarray, valid: np.ndarray, square: tuple[float, float, float],
                           bbox_xywh, ring: float, bins: int, outlier: float) -> np.ndarray:
    """(size, size) float32: log of (1 - outlier) * histogram density + outlier * uniform density of each
    window pixel's colour, the histogram (``bins`` per channel) taken over the valid pixels outside the square
    of ``ring`` x max(w, h) around the box: what lies around the object, which its silhouette should not cover."""
    size = image.shape[0]
    x, y, w, h = (float(v) for v in np.asarray(bbox_xywh, np.float64).reshape(4))
    half = 0.5 * ring * max(w, h)
    g = (np.arange(size) + 0.5) * (square[2] / size)
    near_x = np.abs(square[0] + g - (x + w / 2.0)) < half
    near_y = np.abs(square[1] + g - (y + h / 2.0)) < half
    ring_px = valid & ~(near_y[:, None] & near_x[None, :])
    q = np.clip((image * (bins / 256.0)).astype(np.int64), 0, bins - 1)
    code = (q[..., 0] * bins + q[..., 1]) * bins + q[..., 2]
    counts = np.bincount(code[ring_px], minlength=bins ** 3).astype(np.float64)
    total = counts.sum()
    density = counts / (total * (256.0 / bins) ** 3) if total > 0 else np.zeros_like(counts)
    return np.log((1.0 - outlier) * density[code] + outlier * UNIFORM_DENSITY).astype(np.float32)


def cut_window(rgb: np.ndarray, K: np.ndarray, bbox_xywh, size: int, context: float = 1.5, ring: float = 1.15,
               bins: int = 16, outlier: float = 0.1) -> Window:
    """The :class:`Window` of one detection box in an RGB image with intrinsics K."""
    square = window_square(bbox_xywh, context)
    image, valid = resample(rgb, square, size)
    log_bg = background_log_density(image, valid, square, bbox_xywh, ring, bins, outlier)
    return Window(image=image, valid=valid, K=window_camera(K, square, size), square=square, log_background=log_bg)


def window_fraction_valid(window: Window) -> float:
    """The share of the window's pixels that lie inside the image."""
    return float(window.valid.mean()) if window.valid.size else 0.0


__all__ = ["Window", "UNIFORM_DENSITY", "cut_window", "window_square", "window_camera", "resample",
           "background_log_density", "window_fraction_valid"]
