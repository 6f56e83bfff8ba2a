"""The rotation decoder ``rerank``: the LUT's nearest training poses re-ranked by the grid head.

The LUT returns one real training pose (the nearest code's), which MSSD/MSPD accept where look-alike views
are close to a symmetry; the grid head returns a distribution over rotations learned from every training
crop. Where training crops are few (a foreign dataset of ~800 crops per object) the head generalizes worse
than the nearest neighbour, yet it still knows which of a few look-alike neighbours is likely. ``rerank``
takes the ``k`` most cosine-similar training codes of the same object and returns the rotation of the one
that maximises ``log p_grid(cell of its rotation) + weight * cosine similarity``, carried from its viewing ray
to the test box's as the LUT does. ``train heads --rotation-decoder auto`` keeps it where the val split
scores it higher than the head's own pose (docs/experiments/2026-12-17-rerank.md); the choice is the heads
config's ``rotation_decoder`` (:meth:`cvampose.run.folder.Run.rotation_decoder`).
"""

from __future__ import annotations

import numpy as np
import torch

from cvampose.baselines.lut import LutBaseline, top_same_object
from cvampose.models.rotation_grid import rotmat_to_quaternion

__all__ = ["RERANK_CANDIDATES", "RERANK_SIMILARITY_WEIGHT", "rerank_rotations"]

RERANK_CANDIDATES = 3  # unseen-mesh val AR_MSSD/MSPD 0.185 (k 3) vs 0.181 (k 10), head 0.170, LUT rotation 0.178
RERANK_SIMILARITY_WEIGHT = 10.0  # per unit of cosine similarity, against the grid's log-probability


def rerank_rotations(grid_logits: torch.Tensor, grid_quats: torch.Tensor, lut: LutBaseline, coding,
                     mu: torch.Tensor, obj_ids: np.ndarray, bbox: np.ndarray, K: np.ndarray,
                     k: int = RERANK_CANDIDATES, weight: float = RERANK_SIMILARITY_WEIGHT) -> np.ndarray:
    """Camera-frame R_m2c (N, 3, 3) float64: per test code, the candidate training pose (module docstring)
    the grid head's logits (N, C) over ``grid_quats`` (C, 4), in ``coding``'s rotation frame, find most likely.
    NaN rows where the LUT has no code of that object. ``bbox`` (N, 4) xywh px and ``K`` (3,3) or (N,3,3) are
    the test boxes and cameras."""
    obj_ids = np.asarray(obj_ids, np.int64).reshape(-1)
    n = len(obj_ids)
    bbox = np.asarray(bbox, np.float64).reshape(-1, 4)
    K = np.broadcast_to(np.asarray(K, np.float64), (n, 3, 3))
    idx, sim = top_same_object(lut.codes, torch.as_tensor(lut.obj_ids), mu, torch.as_tensor(obj_ids), k)
    idx, sim = idx.cpu(), sim.cpu()
    out = np.full((n, 3, 3), np.nan)
    valid = (idx[:, 0] >= 0).numpy()
    if not valid.any():
        return out
    cand = idx[valid].clamp_min(0)  # (V, k); padded slots score -inf below
    flat = cand.reshape(-1).numpy()
    R_frame = coding.encode_rotation(lut.R[flat], lut.bbox[flat], lut.K[flat])  # the head's frame
    q = rotmat_to_quaternion(torch.as_tensor(R_frame, dtype=torch.float32))
    cells = (q @ grid_quats.float().cpu().T).abs().argmax(dim=1).reshape(cand.shape)  # nearest cell (double cover)
    log_p = torch.log_softmax(grid_logits.float().cpu()[torch.as_tensor(valid)], dim=1).gather(1, cells)
    score = log_p + float(weight) * sim[valid]
    best = score.argmax(dim=1)
    chosen = R_frame.reshape(len(cand), -1, 3, 3)[np.arange(len(cand)), best.numpy()]
    out[valid] = coding.decode_rotation(chosen, bbox[valid], K[valid])
    return out
