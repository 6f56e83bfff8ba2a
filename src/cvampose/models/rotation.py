"""Continuous 6D rotation representation (Zhou et al., CVPR 2019) ↔ rotation matrices.

The 6D vector is the first two *columns* of R, ``r6 = [R[:, 0], R[:, 1]]``; decoding orthonormalises them
by Gram–Schmidt and takes the third column as their cross product, so any 6D vector (with two
non-parallel halves) maps to a proper rotation (det +1). Works on torch tensors of any float dtype with
any leading batch shape, and on numpy arrays (returned as numpy of the same dtype).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

_EPS = 1e-12


def _normalize(v: Tensor) -> Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(_EPS)


def rot6d_to_rotmat(r6: Tensor | np.ndarray) -> Tensor | np.ndarray:
    """(..., 6) → (..., 3, 3): columns b1 = a1/|a1|, b2 = the part of a2 orthogonal to b1, normalised,
    b3 = b1 × b2 (a1 = r6[..., :3], a2 = r6[..., 3:])."""
    if isinstance(r6, np.ndarray):
        return rot6d_to_rotmat(torch.from_numpy(np.ascontiguousarray(r6))).numpy()
    if r6.shape[-1] != 6:
        raise ValueError(f"r6: expected last dimension 6, got shape {tuple(r6.shape)}")
    a1, a2 = r6[..., :3], r6[..., 3:]
    b1 = _normalize(a1)
    b2 = _normalize(a2 - (b1 * a2).sum(dim=-1, keepdim=True) * b1)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-1)


def rotmat_to_rot6d(R: Tensor | np.ndarray) -> Tensor | np.ndarray:
    """(..., 3, 3) → (..., 6): the first two columns of R, concatenated (column 0 first)."""
    if isinstance(R, np.ndarray):
        return np.concatenate((R[..., :, 0], R[..., :, 1]), axis=-1)
    if tuple(R.shape[-2:]) != (3, 3):
        raise ValueError(f"R: expected (..., 3, 3), got shape {tuple(R.shape)}")
    return torch.cat((R[..., :, 0], R[..., :, 1]), dim=-1)


def rotation_angle_deg(R_pred: Tensor, R_gt: Tensor) -> Tensor:
    """Geodesic angle (...,) in degrees between two batches of rotation matrices (..., 3, 3)."""
    cos = ((R_pred.transpose(-1, -2) @ R_gt).diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) * 0.5
    return torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0)))
