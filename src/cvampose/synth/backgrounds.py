"""Procedural backgrounds (numpy + cv2): smooth noise, gradients, stripes and random polygons, blended.

Each generator takes a ``numpy.random.Generator`` and returns an (H, W, 3) uint8 RGB image; the same
generator state gives the same image. They are cheap (a few ms for 640x480): noise is drawn at low
resolution and upsampled, stripes are one sinusoid of a random direction, polygons are cv2 fills.
"""

from __future__ import annotations

import numpy as np


def _color(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(0, 255, 3)


def value_noise(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Multi-octave smooth colour noise: random grids summed at low resolution, then upsampled once."""
    import cv2  # local: OpenCV is slow to import; it loads in the processes that render

    lh, lw = max(height // 4, 2), max(width // 4, 2)
    out = np.zeros((lh, lw, 3), np.float32)
    total = 0.0
    cells = int(rng.integers(2, 6))
    amp = 1.0
    for _ in range(4):
        grid = rng.uniform(-1, 1, (cells + 1, int(cells * width / height) + 1, 3)).astype(np.float32)
        out += amp * cv2.resize(grid, (lw, lh), interpolation=cv2.INTER_CUBIC)
        total += amp
        cells *= 2
        amp *= rng.uniform(0.35, 0.65)
    base, spread = _color(rng).astype(np.float32), rng.uniform(40, 110, 3).astype(np.float32)
    small = np.clip(base + spread * (out / total), 0, 255).astype(np.uint8)
    return cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR)


def gradient(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A linear or radial gradient between two random colours (drawn at 1/8 resolution, upsampled)."""
    import cv2  # local: OpenCV is slow to import; it loads in the processes that render

    c0, c1 = _color(rng).astype(np.float32), _color(rng).astype(np.float32)
    lh, lw = max(height // 8, 2), max(width // 8, 2)
    ys, xs = np.mgrid[0:lh, 0:lw].astype(np.float32)
    if rng.random() < 0.5:
        a = rng.uniform(0, 2 * np.pi)
        w = xs * np.cos(a) + ys * np.sin(a)
    else:
        cx, cy = rng.uniform(0, lw), rng.uniform(0, lh)
        w = np.hypot(xs - cx, ys - cy)
    w = (w - w.min()) / max(float(w.max() - w.min()), 1e-6)
    small = (c0 * (1 - w[..., None]) + c1 * w[..., None]).astype(np.uint8)
    return cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR)


def stripes(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Stripes of a random direction, period and sharpness between two random colours.

    One row of the profile is drawn, tiled and rotated with ``cv2.warpAffine`` (fast at full size).
    """
    import cv2  # local: OpenCV is slow to import; it loads in the processes that render

    c0, c1 = _color(rng).astype(np.float32), _color(rng).astype(np.float32)
    a = rng.uniform(0, 180)
    period = rng.uniform(8, 120)
    sharp = rng.uniform(1, 8)
    side = int(np.ceil(np.hypot(width, height))) + 2
    x = np.arange(side, dtype=np.float32)
    s = np.sin(x * np.float32(2 * np.pi / period) + np.float32(rng.uniform(0, 2 * np.pi)))
    w = 0.5 + 0.5 * np.tanh(sharp * s)
    row = (c0 * (1 - w[:, None]) + c1 * w[:, None]).astype(np.uint8)  # (side, 3)
    tile = np.ascontiguousarray(np.broadcast_to(row[None], (side, side, 3)))
    M = cv2.getRotationMatrix2D((side / 2, side / 2), a, 1.0)
    M[:, 2] -= [(side - width) / 2, (side - height) / 2]
    return cv2.warpAffine(tile, M, (width, height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def polygons(rng: np.random.Generator, height: int, width: int, base: np.ndarray | None = None) -> np.ndarray:
    """Random filled polygons and circles in random colours, over ``base`` or a flat colour."""
    import cv2  # local: OpenCV is slow to import; it loads in the processes that render

    img = np.empty((height, width, 3), np.uint8)
    img[:] = _color(rng).astype(np.uint8) if base is None else base
    for _ in range(int(rng.integers(4, 18))):
        color = tuple(int(c) for c in _color(rng))
        cx, cy = rng.uniform(-0.1, 1.1) * width, rng.uniform(-0.1, 1.1) * height
        r = rng.uniform(0.03, 0.35) * width
        if rng.random() < 0.25:
            cv2.circle(img, (int(cx), int(cy)), int(r), color, -1, lineType=cv2.LINE_AA)
            continue
        n = int(rng.integers(3, 8))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = r * rng.uniform(0.3, 1.0, n)
        pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1).astype(np.int32)
        cv2.fillPoly(img, [pts], color)
    return img


GENERATORS = {"noise": value_noise, "gradient": gradient, "stripes": stripes, "polygons": polygons}
WEIGHTS = {"noise": 0.35, "gradient": 0.2, "stripes": 0.15, "polygons": 0.3}  # how often each kind is drawn


def random_background(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """One random background (H, W, 3) uint8 RGB: a random kind (``WEIGHTS``), half the time blended with
    a second one (or overlaid with polygons)."""
    import cv2  # local: OpenCV is slow to import; it loads in the processes that render

    kinds = list(GENERATORS)
    p = np.array([WEIGHTS[k] for k in kinds])
    p = p / p.sum()
    first = kinds[int(rng.choice(len(kinds), p=p))]
    img = GENERATORS[first](rng, height, width)
    if rng.random() < 0.5:
        second = kinds[int(rng.choice(len(kinds), p=p))]
        if second == "polygons" and rng.random() < 0.6:
            return polygons(rng, height, width, base=img)
        other = GENERATORS[second](rng, height, width)
        a = float(rng.uniform(0.25, 0.75))
        img = cv2.addWeighted(img, a, other, 1.0 - a, 0.0)
    return img
