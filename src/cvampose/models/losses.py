"""The CVAE's ELBO loss: squared-error reconstruction (plain or bootstrapped, as in AAE) + alpha · KL."""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor

from cvampose.models.rotation import rotation_angle_deg


def reconstruction_error(recon: Tensor, target: Tensor, bootstrap: float | None = 0.25) -> Tensor:
    """Per-image (B,) sum of squared errors. With ``bootstrap=f`` the squared errors are summed over
    channels per pixel, and only the largest ``ceil(f·H·W)`` pixels of each image are summed."""
    if recon.shape != target.shape or recon.dim() != 4:
        raise ValueError(f"recon/target: expected equal (B, C, H, W) shapes, got {tuple(recon.shape)} "
                         f"and {tuple(target.shape)}")
    sq = (recon.float() - target.float()).square()
    if bootstrap is None:
        return sq.flatten(1).sum(dim=1)
    if not 0.0 < bootstrap <= 1.0:
        raise ValueError(f"bootstrap: must be in (0, 1] or None, got {bootstrap}")
    per_pixel = sq.sum(dim=1).flatten(1)  # (B, H*W)
    k = min(per_pixel.shape[1], math.ceil(bootstrap * per_pixel.shape[1]))
    if k == per_pixel.shape[1]:
        return per_pixel.sum(dim=1)
    return per_pixel.topk(k, dim=1, sorted=False).values.sum(dim=1)


def kl_divergence(mu: Tensor, logvar: Tensor) -> Tensor:
    """Per-image (B,) KL(N(mu, exp(logvar)) || N(0, I)) = −0.5 Σ (1 + logvar − mu² − exp(logvar))."""
    mu, logvar = mu.float(), logvar.float()
    return -0.5 * (1.0 + logvar - mu.square() - logvar.exp()).sum(dim=1)


def elbo_loss(
    recon: Tensor,
    target: Tensor,
    mu: Tensor,
    logvar: Tensor,
    alpha: float = 0.1,
    bootstrap: float | None = 0.25,
) -> dict[str, Tensor]:
    """dict(loss, recon, kl), each a scalar mean over the batch: loss = recon + alpha · kl.

    recon (B, C, H, W) and target in [0, 1]; mu, logvar (B, n). Computed in float32 whatever the input
    dtype (bf16 autocast). ``bootstrap=None`` is the plain sum (used for validation).
    """
    rec = reconstruction_error(recon, target, bootstrap)
    kl = kl_divergence(mu, logvar)
    rec_m, kl_m = rec.mean(), kl.mean()
    return {"loss": rec_m + alpha * kl_m, "recon": rec_m, "kl": kl_m}


def _closest_symmetric(err, R_pred: Tensor, R_gt: Tensor, label: Tensor, syms: Sequence[Tensor]) -> Tensor:
    """Per-sample (B,) ``err(R_pred, R_gt)``, for rows of symmetric labels the minimum of ``err`` over the
    equivalents R_gt · S, S in ``syms[label]``. ``err`` maps (..., 3, 3) pairs to (...,)."""
    out = err(R_pred, R_gt)
    for lab in torch.unique(label).tolist():
        S = syms[lab]
        if len(S) < 2:
            continue
        rows = label == lab
        cand = R_gt[rows].unsqueeze(1) @ S.to(R_gt)  # (b, S, 3, 3)
        out = out.masked_scatter(rows, err(R_pred[rows].unsqueeze(1).expand_as(cand), cand).amin(dim=1))
    return out


def symmetric_rotation_l1(R_pred: Tensor, R_gt: Tensor, label: Tensor, syms: Sequence[Tensor]) -> Tensor:
    """Per-sample (B,) L1 (mean over the 9 entries) between R_pred and the closest symmetric equivalent
    R_gt · S of the ground truth, S over the object's symmetry rotations.

    Why: the plain L1 to one arbitrary GT of a symmetric object asks for the mean of all equivalent
    rotations, which is not a rotation (the can's or eggbox's head learns garbage). ``syms[l]`` is the
    (S_l, 3, 3) symmetry rotations of label l, identity first; a label with S_l == 1 gets the published
    plain L1. Only the rows of symmetric objects pay for the minimum over their S_l candidates.
    """
    return _closest_symmetric(lambda A, B: (A - B).abs().mean(dim=(-1, -2)), R_pred, R_gt, label, syms)


def symmetric_rotation_deg(R_pred: Tensor, R_gt: Tensor, label: Tensor, syms: Sequence[Tensor]) -> Tensor:
    """Per-sample (B,) geodesic angle in degrees to the closest symmetric equivalent R_gt · S."""
    return _closest_symmetric(rotation_angle_deg, R_pred, R_gt, label, syms)
