"""Image files of a BOP split: RGB or grey (jpg/png/tif), 16-bit depth PNGs or TIFFs and instance masks.

In memory, colour images are RGB uint8 HxWx3 (cv2's BGR order is converted here, at the file boundary),
depth is float32 millimetres HxW with 0 = no data (PNG value * depth_scale), masks are bool HxW.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cvampose import fileio
from cvampose.errors import CvamInputError

PathLike = str | os.PathLike

_WRITE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif")


def _imread(path: PathLike, flags: int) -> np.ndarray:
    import cv2  # local: OpenCV is slow to import; it loads on the first image read

    path = Path(path)
    if not path.is_file():
        raise CvamInputError(path, None, "image file not found")
    _check_complete(path)
    img = cv2.imread(str(path), flags)
    if img is None:
        raise CvamInputError(path, None, "cannot decode the image (corrupt or unsupported format)")
    return img


def _check_complete(path: Path) -> None:
    """Refuse a truncated PNG (no IEND chunk at the end) or JPEG (no end-of-image marker): cv2 would decode
    the part that is there, and the missing rows would become black crops without a word."""
    suffix = path.suffix.lower()
    if suffix not in (".png", ".jpg", ".jpeg"):
        return
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        size = f.tell()
        f.seek(max(0, size - 64))
        tail = f.read()
    complete = b"IEND" in tail[-16:] if suffix == ".png" else tail.rstrip(b"\x00").endswith(b"\xff\xd9")
    if not complete:
        raise CvamInputError(path, None, "cannot decode the image: truncated or not an image (no end marker)")


def check_image_size(rgb: np.ndarray, width: int, height: int, path: PathLike) -> None:
    """Refuse an image whose size contradicts the camera (crops and K would be at different scales)."""
    h, w = rgb.shape[:2]
    if (w, h) != (int(width), int(height)):
        raise CvamInputError(path, None, f"image is {w}x{h} px but camera.json says {width}x{height}")


def _imwrite(path: PathLike, img: np.ndarray, params: list[int] | None = None) -> None:
    import cv2  # local: OpenCV is slow to import; it loads on the first image write

    path = Path(path)
    if path.suffix.lower() not in _WRITE_SUFFIXES:
        raise CvamInputError(path, None, f"unsupported image suffix {path.suffix!r} (expected .png, .jpg or .tif)")
    with fileio.atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), img, params or []):
            raise OSError(f"cv2 could not write {path}")


def read_rgb(path: PathLike) -> np.ndarray:
    """An RGB uint8 (H,W,3) image from a jpg/png/tif (grey images, ITODD's, are expanded to three channels)."""
    import cv2  # local: OpenCV is slow to import; it loads on the first image read

    img = _imread(path, cv2.IMREAD_COLOR)
    return np.ascontiguousarray(img[:, :, ::-1])


def write_rgb(path: PathLike, rgb: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write an RGB uint8 (H,W,3) image as jpg or png, chosen by the suffix of ``path``."""
    import cv2  # local: OpenCV is slow to import; it loads on the first image write

    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise CvamInputError(path, "rgb", f"expected uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if Path(path).suffix.lower() != ".png" else []
    _imwrite(path, np.ascontiguousarray(rgb[:, :, ::-1]), params)


def read_depth(path: PathLike, depth_scale: float) -> np.ndarray:
    """Depth in mm, float32 (H,W): the 16-bit PNG (or TIFF, 16-bit or float) value times ``depth_scale``
    (0 stays 0 = no data)."""
    import cv2  # local: OpenCV is slow to import; it loads on the first image read

    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.ndim != 2 or img.dtype not in (np.uint16, np.uint8, np.float32):
        raise CvamInputError(path, "depth", f"expected a one-channel 16-bit image, got {img.dtype} {img.shape}")
    return (img.astype(np.float64) * float(depth_scale)).astype(np.float32)


def write_depth(path: PathLike, depth_mm: np.ndarray, depth_scale: float) -> None:
    """Write depth (mm, HxW) as a 16-bit PNG (or TIFF, by suffix) of ``round(depth / depth_scale)``, clipped
    to [0, 65535].

    NaN and negative depths become 0 (no data).
    """
    d = np.asarray(depth_mm, dtype=np.float64)
    if d.ndim != 2:
        raise CvamInputError(path, "depth", f"expected an (H, W) array, got shape {d.shape}")
    if not depth_scale > 0:
        raise CvamInputError(path, "depth_scale", f"must be positive, got {depth_scale}")
    v = np.nan_to_num(d / float(depth_scale), nan=0.0, posinf=65535.0, neginf=0.0)
    _imwrite(path, np.clip(np.rint(v), 0, 65535).astype(np.uint16))


def read_mask(path: PathLike) -> np.ndarray:
    """A mask PNG (0 = outside, anything else = inside) as bool (H,W)."""
    import cv2  # local: OpenCV is slow to import; it loads on the first image read

    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.ndim == 3:
        img = img[:, :, 0]
    return img > 0


def write_mask(path: PathLike, mask: np.ndarray) -> None:
    """Write a bool/0-1 (H,W) mask as a uint8 PNG with values 0 and 255 (the BOP convention)."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise CvamInputError(path, "mask", f"expected an (H, W) array, got shape {m.shape}")
    if Path(path).suffix.lower() != ".png":
        raise CvamInputError(path, None, "masks are written as .png (lossless)")
    _imwrite(path, np.where(m.astype(bool), 255, 0).astype(np.uint8))
