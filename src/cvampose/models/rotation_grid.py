"""A fixed, near-uniform grid of rotations for the classification rotation head, and its maths.

The grid is a super-Fibonacci spiral on the unit quaternions (Alexa, "Super-Fibonacci Spirals: Fast,
Low-Discrepancy Sampling of SO(3)", CVPR 2022): cell i's quaternion follows in closed form from i and the
cell count, so any count is possible, the grid needs no package and no file, and a run stores only its
count. (A HEALPix × in-plane grid comes only in counts 72 · 8^k and would add a compiled dependency for
what is 10 lines here.) With 4,096 cells the nearest neighbour of a cell is ~11° away on average.

What the head does with it:

- training: soft labels p_j ∝ exp(−θ_j² / 2σ²), θ_j the geodesic angle from cell j to the closest
  symmetric equivalent of the ground truth, kept on the cells nearest to it (:func:`sparse_soft_labels`;
  :func:`soft_labels` is the dense reference), against the head's logits by cross-entropy
  (:func:`soft_label_cross_entropy`); a symmetric object gets one peak per equivalent;
- prediction: the arg-max cell, refined as the probability-weighted mean of the quaternions of it and its
  nearest cells (:func:`refine_argmax`): a real rotation near the most likely cell, never the average of
  two distant look-alikes;
- hypotheses: the modes in the order greedy suppression finds them, by peak probability, each with its
  probability mass (:func:`top_modes`); the first is the prediction, and K modes are the first K of any more.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

# psi: the real root of psi^4 = psi + 4 (Alexa 2022), the second irrational of the spiral (the first is sqrt 2).
_PSI = 1.5337511687552042
_SYM_BLOCK = 16  # symmetric equivalents per block of the cell-angle maximum (memory traffic, not FLOPs)


def super_fibonacci_quaternions(n: int) -> Tensor:
    """(n, 4) float64 unit quaternions (w, x, y, z) of a super-Fibonacci spiral, w ≥ 0 (one per rotation)."""
    if int(n) < 1:
        raise ValueError(f"n: the grid needs at least one cell, got {n}")
    s = torch.arange(int(n), dtype=torch.float64) + 0.5
    frac = s / int(n)
    r, R = frac.sqrt(), (1.0 - frac).sqrt()
    alpha = 2.0 * math.pi * s / math.sqrt(2.0)
    beta = 2.0 * math.pi * s / _PSI
    q = torch.stack((r * alpha.sin(), r * alpha.cos(), R * beta.sin(), R * beta.cos()), dim=1)
    q = q[:, [3, 0, 1, 2]]  # any fixed order is a valid spiral; w first, as quaternion_to_rotmat takes it
    return torch.where(q[:, :1] < 0, -q, q)


def quaternion_to_rotmat(q: Tensor) -> Tensor:
    """(..., 4) quaternions (w, x, y, z), any norm > 0 → (..., 3, 3) rotation matrices."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    )
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def rotmat_to_quaternion(R: Tensor) -> Tensor:
    """(..., 3, 3) rotation matrices → (..., 4) unit quaternions (w, x, y, z), w ≥ 0 (Shepperd's branches)."""
    m = R.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cands = torch.stack((
        torch.stack((1 + tr, m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]), -1),
        torch.stack((m[:, 2, 1] - m[:, 1, 2], 1 + 2 * m[:, 0, 0] - tr, m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0]), -1),
        torch.stack((m[:, 0, 2] - m[:, 2, 0], m[:, 0, 1] + m[:, 1, 0], 1 + 2 * m[:, 1, 1] - tr, m[:, 1, 2] + m[:, 2, 1]), -1),
        torch.stack((m[:, 1, 0] - m[:, 0, 1], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1], 1 + 2 * m[:, 2, 2] - tr), -1),
    ), dim=1)  # (B, 4 branches, 4): branch b's quaternion times 4 q_b
    pivot = torch.stack((tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]), -1).argmax(-1)
    q = cands[torch.arange(len(m)), pivot]
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    q = torch.where(q[:, :1] < 0, -q, q)
    return q.reshape(*R.shape[:-2], 4)


def grid_neighbours(quats: Tensor, k: int, chunk: int = 1024) -> Tensor:
    """(n, k) int64: per cell the indices of its k nearest other cells (largest |q_i · q_j|)."""
    k = min(int(k), len(quats) - 1)
    out = []
    for s in range(0, len(quats), chunk):
        dots = (quats[s:s + chunk] @ quats.T).abs()
        dots[torch.arange(dots.shape[0]), torch.arange(s, s + dots.shape[0])] = -1.0
        out.append(dots.topk(k, dim=1).indices)
    return torch.cat(out) if out else torch.zeros((0, k), dtype=torch.int64)


def mean_neighbour_deg(quats: Tensor) -> float:
    """Mean geodesic angle (degrees) from a cell to its nearest other cell: the grid's resolution."""
    nb = grid_neighbours(quats, 1)[:, 0]
    dots = (quats * quats[nb]).sum(-1).abs().clamp(max=1.0)
    return float(torch.rad2deg(2.0 * torch.arccos(dots)).mean())


def _best_dots(quats: Tensor, R_gt: Tensor, label: Tensor, syms: list[Tensor]) -> Tensor:
    """(B, n) |cos(θ/2)| from every cell to the closest symmetric equivalent R_gt · S of each row's GT."""
    q_gt = rotmat_to_quaternion(R_gt)  # (B, 4)
    best = (q_gt.to(quats) @ quats.T).abs()  # (B, n)
    for lab in torch.unique(label).tolist():
        S = syms[lab]
        if len(S) < 2:
            continue
        rows = torch.nonzero(label == lab, as_tuple=True)[0]
        q_eq = rotmat_to_quaternion(R_gt[rows].unsqueeze(1) @ S.to(R_gt)[None]).to(quats)  # (b, S, 4)
        part = best[rows]
        for s0 in range(0, q_eq.shape[1], _SYM_BLOCK):  # (b, block, n) at a time: a continuous symmetry has ~300
            part = torch.maximum(part, (q_eq[:, s0:s0 + _SYM_BLOCK] @ quats.T).abs().amax(dim=1))
        best[rows] = part
    return best


def cell_angles(quats: Tensor, R_gt: Tensor, label: Tensor, syms: list[Tensor]) -> Tensor:
    """(B, n) geodesic angles (radians) from every cell to the closest symmetric equivalent R_gt · S of
    each row's ground truth (``syms[label]`` (S, 3, 3), identity first)."""
    return 2.0 * torch.arccos(_best_dots(quats, R_gt, label, syms).clamp(max=1.0))


def soft_labels(quats: Tensor, R_gt: Tensor, label: Tensor, syms: list[Tensor], sigma_rad: float) -> Tensor:
    """(B, n) target distributions: p_j ∝ exp(−θ_j² / 2σ²) over the cells (see :func:`cell_angles`)."""
    theta = cell_angles(quats, R_gt, label, syms)
    return torch.softmax(-0.5 * (theta / float(sigma_rad)) ** 2, dim=1)


def sparse_soft_labels(quats: Tensor, R_gt: Tensor, label: Tensor, syms: list[Tensor], sigma_rad: float,
                       k: int = 128) -> tuple[Tensor, Tensor]:
    """:func:`soft_labels` on the ``k`` cells nearest to the GT (or its equivalents): (cells (B, k) int64,
    p (B, k)). The cells past ~3σ carry almost nothing, and the dense (B, n) targets cost more memory
    traffic than the head itself."""
    dots, cells = _best_dots(quats, R_gt, label, syms).topk(min(int(k), len(quats)), dim=1)
    theta = 2.0 * torch.arccos(dots.clamp(max=1.0))
    return cells, torch.softmax(-0.5 * (theta / float(sigma_rad)) ** 2, dim=1)


def soft_label_cross_entropy(logits: Tensor, cells: Tensor, p: Tensor) -> Tensor:
    """(B,) cross-entropy of the softmax of ``logits`` (B, n) against the sparse targets (cells, p), whose
    rows sum to 1. Through ``log_softmax``, one fused kernel each way on a CPU: logsumexp's max, subtract and
    exp ran as separate passes over the (B, n) logits and cost half of the grid head's training step."""
    return -(p * torch.log_softmax(logits, dim=1).gather(1, cells)).sum(dim=1)


def refine_argmax(logits: Tensor, quats: Tensor, neighbours: Tensor) -> Tensor:
    """(B, 4) quaternions: the arg-max cell refined by the softmax-weighted mean of it and its neighbours
    (sign-aligned to the arg-max cell, so the mean stays on the same side of the double cover)."""
    cells = torch.cat((logits.argmax(dim=1, keepdim=True), neighbours[logits.argmax(dim=1)]), dim=1)  # (B, 1+k)
    return _weighted_mean(logits, quats, cells)


def _weighted_mean(logits: Tensor, quats: Tensor, cells: Tensor) -> Tensor:
    """(B, 4): mean of ``quats[cells]`` weighted by the softmax of ``logits`` over those cells."""
    q = quats[cells]  # (B, m, 4)
    sign = torch.where((q * q[:, :1]).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(q)
    w = torch.softmax(logits.gather(1, cells), dim=1).unsqueeze(-1)
    mean = (q * sign * w).sum(dim=1)
    return mean / mean.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def top_modes(logits: Tensor, quats: Tensor, neighbours: Tensor, k: int, radius_rad: float
              ) -> tuple[Tensor, Tensor]:
    """The first ``k`` modes of each row's one ranking: (quaternions (B, k, 4), probabilities (B, k)).

    Greedy non-maximum suppression: the most likely cell left is the next mode, refined as in
    :func:`refine_argmax` (so the first mode is exactly the head's own rotation), and every cell left within
    ``radius_rad`` of that cell is its mass and leaves the pool. Modes come in the order they are found, by
    their peak cell's probability, which does not depend on ``k``: a smaller ``k`` gives a prefix of a larger
    one. A mode's probability is its mass, which may exceed an earlier mode's (a broad peak below a sharp
    one). Only past :func:`guaranteed_modes` can a row run out of cells; its last mode then repeats at 0.
    Each mode costs one pass over the (B, n) logits (the balls of cells are computed once per grid and radius).
    """
    logits = logits.float()
    B, n = logits.shape
    balls = _balls(quats, radius_rad).to(logits.device)  # (n, m) cells within the radius of each cell, n: none
    # the pool: logits, -inf once taken (no probability underflows to 0 there), and a column n that is never
    # anything; a mode's mass from float64 probabilities, as exact as the float32 logits allow
    pool = torch.cat((logits, logits.new_full((B, 1), -math.inf)), dim=1)
    prob = torch.cat(((logits.double() - torch.logsumexp(logits.double(), dim=1, keepdim=True)).exp(),
                      logits.new_zeros((B, 1), dtype=torch.float64)), dim=1)
    rows = torch.arange(B, device=logits.device)
    quats_f = quats.float()
    out_q, out_p = [], []
    for _ in range(int(k)):
        best = pool[:, :n].argmax(dim=1)  # (B,): the first pass is logits.argmax, as refine_argmax's
        alive = torch.isfinite(pool[rows, best])
        q = _weighted_mean(logits, quats_f, torch.cat((best[:, None], neighbours[best]), dim=1))
        ball = balls[best]  # (B, m)
        left = torch.isfinite(pool.gather(1, ball))
        mass = (prob.gather(1, ball) * left).sum(dim=1).float()
        pool.scatter_(1, ball, -math.inf)
        if out_q:
            q = torch.where(alive[:, None], q, out_q[-1])
        out_q.append(q)
        out_p.append(torch.where(alive, mass, torch.zeros_like(mass)))
    if not out_q:
        return logits.new_zeros((B, 0, 4)), logits.new_zeros((B, 0))
    return torch.stack(out_q, dim=1), torch.stack(out_p, dim=1)


_BALLS: dict[tuple, Tensor] = {}  # (the grid's bytes, radius) -> balls: a few grids per process at most


def _balls(quats: Tensor, radius_rad: float, chunk: int = 1024) -> Tensor:
    """(n, m) int64: per cell the cells within ``radius_rad`` of it (itself included), padded with n; m is the
    largest such ball. Computed once per grid and radius (n^2 dot products)."""
    key = (quats.detach().cpu().numpy().tobytes(), float(radius_rad))
    if key not in _BALLS:
        if len(_BALLS) >= 4:
            _BALLS.pop(next(iter(_BALLS)))
        q = quats.detach().cpu()
        cos_r = math.cos(float(radius_rad) / 2.0)
        n = len(q)

        def dots(s: int) -> Tensor:  # (chunk, n) |cos(angle / 2)|, a cell to itself always in its ball
            d = (q[s:s + chunk] @ q.T).abs()
            d[torch.arange(d.shape[0]), torch.arange(s, s + d.shape[0])] = 2.0
            return d

        starts = range(0, n, chunk)  # two passes of chunks: a 16,384-cell grid's n^2 would be a gigabyte
        m = max((int((dots(s) >= cos_r).sum(dim=1).max()) for s in starts), default=1)
        table = []
        for s in starts:
            vals, idx = dots(s).topk(m, dim=1)
            table.append(torch.where(vals >= cos_r, idx, torch.full_like(idx, n)))
        _BALLS[key] = torch.cat(table) if table else torch.zeros((0, m), dtype=torch.int64)
    return _BALLS[key]


def guaranteed_modes(quats: Tensor, radius_rad: float) -> int:
    """How many modes :func:`top_modes` finds in every row, whatever the logits: each mode takes at most
    the largest ball of cells within ``radius_rad`` of a cell, so ceil(n / that ball) modes always exist."""
    return math.ceil(len(quats) / _balls(quats, radius_rad).shape[1])
