"""Random scene composition for the synthetic benchmark: poses, clustering, lights and sensor effects.

Conventions as everywhere (``docs/ARCHITECTURE.md``): rotations model-to-camera 3x3, translations in mm,
camera looking along +z, images RGB uint8. Every function draws only from the ``numpy.random.Generator``
it is given, so one per-image generator makes the whole image reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cvampose.render.raycast import Shading


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation matrix drawn uniformly on SO(3) (a normalised 4D Gaussian is a uniform unit quaternion)."""
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass(frozen=True)
class LayoutParams:
    """How instances are spread over the image.

    Instances gather around one random cluster centre with a standard deviation of ``spread`` (drawn per
    image from ``spread_range``) times the mean projected diameter, so that they occlude each other;
    with probability ``truncation_prob`` an instance is put across the image border instead.
    """

    z_range: tuple[float, float] = (400.0, 1500.0)  # mm, objects
    distractor_z_range: tuple[float, float] = (450.0, 1600.0)  # mm
    spread_range: tuple[float, float] = (0.35, 1.3)
    truncation_prob: float = 0.06
    center_margin: float = 0.15  # cluster centres lie in [margin, 1 - margin] of the image


def sample_layout(
    rng: np.random.Generator,
    diameters: np.ndarray,
    is_distractor: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    params: LayoutParams = LayoutParams(),
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Poses (R_m2c, t_m2c mm) for instances of the given diameters (mm): uniform rotations, clustered.

    Distances are uniform in ``z_range`` (``distractor_z_range`` for distractors); every instance's
    centre projects inside the image or at most 0.3 of its projected diameter outside it.
    """
    diameters = np.asarray(diameters, float)
    n = len(diameters)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    f = 0.5 * (fx + fy)
    m = params.center_margin
    center = np.array([rng.uniform(m, 1 - m) * width, rng.uniform(m, 1 - m) * height])
    spread = rng.uniform(*params.spread_range)
    z = np.where(
        is_distractor,
        rng.uniform(*params.distractor_z_range, n),
        rng.uniform(*params.z_range, n),
    )
    size_px = f * diameters / z
    sigma = spread * float(size_px[~is_distractor].mean() if (~is_distractor).any() else size_px.mean())
    poses = []
    for i in range(n):
        R = random_rotation(rng)
        uv = center + rng.normal(0.0, sigma, 2)
        if rng.random() < params.truncation_prob:
            side = int(rng.integers(4))
            edge = (0.0, float(width), 0.0, float(height))[side]
            off = rng.uniform(-0.3, 0.3) * size_px[i]
            if side < 2:
                uv[0] = edge + off
            else:
                uv[1] = edge + off
        else:  # keep the rest (mostly) inside the image
            lim = min(0.5 * size_px[i], 0.45 * height)
            uv = np.clip(uv, lim, np.array([width, height], float) - lim)
        lim = 0.3 * size_px[i]
        uv[0] = np.clip(uv[0], -lim, width + lim)
        uv[1] = np.clip(uv[1], -lim, height + lim)
        t = z[i] * np.array([(uv[0] - cx) / fx, (uv[1] - cy) / fy, 1.0])
        poses.append((R, t))
    return poses


def random_shading(rng: np.random.Generator):
    """A random :class:`cvampose.render.raycast.Shading`: light from the camera's side, random colour."""
    d = rng.standard_normal(3)
    d /= np.linalg.norm(d)
    d[2] = -abs(d[2])  # towards the camera's half-space (the camera looks along +z)
    d = d + np.array([0.0, 0.0, -0.4])
    d /= np.linalg.norm(d)
    tint = rng.uniform(0.7, 1.0, 3)
    tint /= tint.max()
    return Shading(
        light_dir=tuple(float(v) for v in d),
        light_rgb=tuple(float(v) for v in tint),
        intensity=float(rng.uniform(0.55, 1.15)),
        ambient=float(rng.uniform(0.15, 0.45)),
    )


def noise_bank(rng: np.random.Generator, height: int, width: int, margin: int = 64) -> np.ndarray:
    """Gaussian noise (std 32) in int16, a little larger than the image: per-image crops are cheap noise."""
    return np.rint(rng.standard_normal((height + margin, width + margin, 3)) * 32.0).astype(np.int16)


def sensor_effects(rng: np.random.Generator, rgb: np.ndarray, bank: np.ndarray) -> np.ndarray:
    """Camera imperfections on an (H, W, 3) uint8 image: optional Gaussian blur, channel gains and
    brightness (a lookup table), additive Gaussian noise of std 1-7 (a random crop of ``bank``)."""
    import cv2  # local: OpenCV is slow to import; it loads in the processes that render

    h, w = rgb.shape[:2]
    img = rgb
    if rng.random() < 0.7:
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=float(rng.uniform(0.4, 1.4)))
    gain = rng.uniform(0.88, 1.12, 3) * rng.uniform(0.85, 1.15)
    lut = np.clip(np.rint(np.arange(256)[:, None] * gain[None, :]), 0, 255).astype(np.uint8).reshape(256, 1, 3)
    img = cv2.LUT(img, lut)
    oy = int(rng.integers(0, bank.shape[0] - h + 1))
    ox = int(rng.integers(0, bank.shape[1] - w + 1))
    sigma = float(rng.uniform(1.0, 7.0))
    return cv2.addWeighted(img, 1.0, bank[oy : oy + h, ox : ox + w], sigma / 32.0, 0.0, dtype=cv2.CV_8U)
