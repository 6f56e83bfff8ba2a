"""The candidate poses the refinement (:mod:`cvampose.refine`) verifies, per detection and per method.

- ``cvam``: the heads' pose first, then the rotation head's first ``modes`` hypotheses (one ranking,
  :meth:`cvampose.models.heads.PoseHeads`' ``rotation.hypotheses``), then the rotations of the ``neighbours``
  nearest training codes of the run's codebook (the LUT's), all at the heads' translation (the distance
  head beats the box-scaled distance of a neighbour);
- ``lut``: the ``neighbours`` nearest training codes' poses as the LUT gives them (rotation carried to the
  test box's viewing ray, distance scaled by the box), nearest first.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from cvampose.refine.refiner import Candidate


def decoded_hypotheses(heads: Any, coding: Any, mu: torch.Tensor, y: torch.Tensor, bbox: np.ndarray, K: np.ndarray,
                       k: int) -> tuple[np.ndarray, np.ndarray]:
    """The rotation head's first ``k`` hypotheses of N crops as camera-frame rotations: (R (N, k, 3, 3) float64,
    probability (N, k)), decoded as the heads' own pose is."""
    p = next(heads.parameters())
    raw = heads.rotation(mu.to(p.dtype), y.to(p.dtype))
    R_k, prob = heads.rotation.hypotheses(raw, k)
    R_k, prob = R_k.double().cpu().numpy(), prob.double().cpu().numpy()
    n = len(R_k)
    bbox_k = np.repeat(np.asarray(bbox, np.float64).reshape(n, 1, 4), k, axis=1).reshape(-1, 4)
    K_n = np.broadcast_to(np.asarray(K, np.float64), (n, 3, 3)) if np.ndim(K) == 2 else np.asarray(K, np.float64)
    K_k = np.repeat(K_n[:, None], k, axis=1).reshape(-1, 3, 3)
    R_cam = np.asarray(coding.decode_rotation(R_k.reshape(-1, 3, 3), bbox_k, K_k)).reshape(n, k, 3, 3)
    return R_cam, prob


def cvam_candidates(R_head: np.ndarray, t_head: np.ndarray, R_modes: np.ndarray | None,
                    R_neighbours: np.ndarray | None, neighbours_valid: np.ndarray | None) -> list[list[Candidate]]:
    """Per detection: the heads' pose (R_head (N, 3, 3), t_head (N, 3) mm), then the modes (N, k, 3, 3) and
    the valid neighbours' rotations (N, m, 3, 3), all at the heads' translation."""
    out = []
    for i in range(len(R_head)):
        t = np.asarray(t_head[i], np.float64)
        cands = [Candidate(np.asarray(R_head[i], np.float64), t, "head")]
        if R_modes is not None:
            cands += [Candidate(R, t, "mode") for R in R_modes[i]]
        if R_neighbours is not None:
            cands += [Candidate(R, t, "lut") for R, ok in zip(R_neighbours[i], neighbours_valid[i]) if ok]
        out.append(cands)
    return out


def lut_candidates(R_neighbours: np.ndarray, t_neighbours: np.ndarray, valid: np.ndarray) -> list[list[Candidate]]:
    """Per detection: its valid neighbours' poses (R (N, m, 3, 3), t (N, m, 3) mm), nearest first."""
    return [[Candidate(R, t, "lut") for R, t, ok in zip(R_neighbours[i], t_neighbours[i], valid[i]) if ok]
            for i in range(len(valid))]


__all__ = ["decoded_hypotheses", "cvam_candidates", "lut_candidates"]
