"""Camera-frame ↔ allocentric rotations about the viewing ray of a crop.

A crop shows its object as a camera looking along the ray through the crop's centre would. Two objects
with the same camera-frame rotation ``R_m2c`` look different in crops from the image centre and from a
corner (up to ~29° apart with the Linemod camera), so ``R_m2c`` is not a function of the crop's pixels.
The *allocentric* rotation ``R_allo = R_ray^T R_m2c`` is: ``R_ray`` is the smallest rotation that turns
the optical axis (0, 0, 1) onto the ray through the box centre (as GDR-Net and others regress). The
rotation head predicts ``R_allo`` and prediction turns it back with the test box's ray.
"""

from __future__ import annotations

import numpy as np


def view_ray_rotation(K: np.ndarray, bbox_xywh: np.ndarray) -> np.ndarray:
    """(N, 3, 3): the smallest rotations turning the optical axis onto the rays through the box centres.

    K is (N, 3, 3) or one (3, 3); bbox_xywh (N, 4) px. The ray of image point (u, v) is K^-1 [u, v, 1].
    """
    bbox = np.asarray(bbox_xywh, dtype=np.float64).reshape(-1, 4)
    K = np.broadcast_to(np.asarray(K, dtype=np.float64), (len(bbox), 3, 3))
    uv1 = np.stack([bbox[:, 0] + 0.5 * bbox[:, 2], bbox[:, 1] + 0.5 * bbox[:, 3], np.ones(len(bbox))], 1)
    d = np.linalg.solve(K, uv1[..., None])[..., 0]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # Rodrigues with the unnormalised axis a = z × d = (-d_y, d_x, 0) (|a| = sin, d_z = cos):
    # R = I + [a]x + [a]x^2 (1 - cos) / sin^2 = I + [a]x + [a]x^2 / (1 + cos), stable as the angle -> 0.
    ax, ay = -d[:, 1], d[:, 0]
    A = np.zeros((len(d), 3, 3))
    A[:, 0, 2], A[:, 1, 2], A[:, 2, 0], A[:, 2, 1] = ay, -ax, -ay, ax
    return np.eye(3)[None] + A + (A @ A) / (1.0 + d[:, 2])[:, None, None]


def to_allocentric(R_m2c: np.ndarray, K: np.ndarray, bbox_xywh: np.ndarray) -> np.ndarray:
    """(N, 3, 3) R_allo = R_ray^T R_m2c for the rays through the box centres."""
    return np.swapaxes(view_ray_rotation(K, bbox_xywh), -1, -2) @ np.asarray(R_m2c, dtype=np.float64)


def to_camera(R_allo: np.ndarray, K: np.ndarray, bbox_xywh: np.ndarray) -> np.ndarray:
    """(N, 3, 3) R_m2c = R_ray R_allo, the inverse of :func:`to_allocentric`."""
    return view_ray_rotation(K, bbox_xywh) @ np.asarray(R_allo, dtype=np.float64)
