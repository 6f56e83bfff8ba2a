"""AR_MSSD and AR_MSPD of poses on the validation crops, with the BOP thresholds: a score of the test's kind.

Why not mean angles: a mean rotation error punishes picking the wrong one of two look-alike poses as much as
averaging them, while MSSD/MSPD accept a look-alike that is close to a symmetry and reject an average that
is none of the poses. On val crops the GT pose, K and the crop's box are known, so each crop is one target
with one estimate: recall at a threshold is the fraction of crops whose error is strictly below it, and
AR_MSSD / AR_MSPD are the means over the BOP thresholds (0.05..0.5 × diameter; 5..50 px × width / 640), as
:mod:`cvampose.eval.bop19` computes them on a test split. Errors follow :mod:`cvampose.eval.pose_error`
(the ``models_eval/`` vertices, symmetries discretised at 0.01, MSSD infinite when ‖t_e − t_g‖ ≥ the
diameter as in the BOP script), batched in torch so that scoring thousands of crops takes seconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cvampose.bop.dataset import BopDataset
from cvampose.bop.symmetries import symmetry_transforms
from cvampose.eval import pose_error as pe

_CHUNK = 2_000_000  # (row, symmetry) pairs x vertices per block (~24 MB of float32 xyz)
_BOUND_POINTS = 128  # spread vertices (spread_points) of the lower bounds that prune symmetries
_ROUND = 4  # symmetries per row computed in full per round of the pruned search


@dataclass
class ObjectGeometry:
    """What MSSD/MSPD need of one object: eval vertices (N,3) mm, symmetries (S,3,3) + (S,3), diameter."""

    pts: torch.Tensor
    R_syms: torch.Tensor
    t_syms: torch.Tensor
    diameter: float


def load_geometry(dataset_root: str | Path, obj_ids: list[int]) -> tuple[dict[int, ObjectGeometry], int]:
    """Per object its :class:`ObjectGeometry` from the dataset's ``models_eval/``, and the image width the
    MSPD thresholds scale with."""
    ds = BopDataset(dataset_root, split="train_pbr")
    out = {}
    for obj in obj_ids:
        info = ds.eval_models_info[obj]
        R_s, t_s = symmetry_transforms(info, max_sym_disc_step=0.01)
        out[obj] = ObjectGeometry(
            pts=torch.as_tensor(np.asarray(ds.load_model(obj, eval=True).vertices, np.float64)),
            R_syms=torch.as_tensor(np.asarray(R_s, np.float64).reshape(-1, 3, 3)),
            t_syms=torch.as_tensor(np.asarray(t_s, np.float64).reshape(-1, 3)), diameter=float(info.diameter))
    return out, int(ds.camera.width)


def mssd_mspd(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, K: np.ndarray,
              geometry: ObjectGeometry) -> tuple[np.ndarray, np.ndarray]:
    """(MSSD mm (B,), MSPD px (B,)) of B estimates of one object; MSSD is inf where ‖t_e − t_g‖ ≥ the diameter.

    Exact (in float32: errors of ~1e-4 mm at 1 m, far below any threshold), and fast where an object has
    many symmetries (a continuous one is ~300): both errors are a minimum over symmetries of a maximum over
    vertices, and the maximum over a subset of the vertices (:data:`_BOUND_POINTS`) bounds it from below.
    So each error is computed in full in the order of the bounds, and only at the
    symmetries whose bound is below the best value found so far: any other one cannot be the minimum."""
    f32 = lambda a: torch.as_tensor(np.asarray(a, np.float64), dtype=torch.float32)  # noqa: E731
    R_e, t_e, R_g, t_g, K = f32(R_e), f32(t_e), f32(R_g), f32(t_g), f32(K)
    pts, R_s, t_s = f32(geometry.pts), f32(geometry.R_syms), f32(geometry.t_syms)
    n, n_syms = len(R_e), len(R_s)
    R_gs = R_g[:, None] @ R_s[None]  # (B, S, 3, 3): the GT's symmetric equivalents
    t_gs = (R_g[:, None] @ t_s[None, :, :, None])[..., 0] + t_g[:, None]  # (B, S, 3)
    if n_syms == 1 or len(pts) <= _BOUND_POINTS:
        rows, syms = torch.arange(n).repeat_interleave(n_syms), torch.arange(n_syms).repeat(n)
        d3, d2 = _pair_errors(R_e, t_e, K, R_gs, t_gs, rows, syms, pts)
        mssd, mspd = d3.reshape(n, n_syms).amin(dim=1), d2.reshape(n, n_syms).amin(dim=1)
    else:
        mssd, mspd = _pruned_errors(R_e, t_e, K, R_gs, t_gs, pts)
    mssd[(t_e - t_g).norm(dim=1) >= geometry.diameter] = float("inf")
    return mssd.double().numpy(), mspd.double().numpy()


def _pruned_errors(R_e: torch.Tensor, t_e: torch.Tensor, K: torch.Tensor, R_gs: torch.Tensor, t_gs: torch.Tensor,
                   pts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(MSSD (B,), MSPD (B,)) over the (B, S) GT equivalents: lower bounds from :data:`_BOUND_POINTS` spread
    vertices rank each row's symmetries; the full errors are computed in that order, a few symmetries at a
    time, only where a bound is below the best error found so far."""
    n, n_syms = R_gs.shape[:2]
    every = (torch.arange(n).repeat_interleave(n_syms), torch.arange(n_syms).repeat(n))
    lb3, lb2 = (d.reshape(n, n_syms) for d in _pair_errors(R_e, t_e, K, R_gs, t_gs, *every, spread_points(pts, _BOUND_POINTS)))
    mssd, mspd = torch.full((n,), float("inf")), torch.full((n,), float("inf"))
    done = torch.zeros((n, n_syms), dtype=torch.bool)
    for bound in (lb3, lb2):  # each error's own ranking; a pair computed once serves both
        order = bound.argsort(dim=1)
        for start in range(0, n_syms, _ROUND):
            cand = order[:, start:start + _ROUND]
            need = (lb3.gather(1, cand) < mssd[:, None]) | (lb2.gather(1, cand) < mspd[:, None])
            need &= ~done.gather(1, cand)
            if not need.any():
                break
            r, j = torch.nonzero(need, as_tuple=True)
            s = cand[r, j]
            done[r, s] = True
            d3, d2 = _pair_errors(R_e, t_e, K, R_gs, t_gs, r, s, pts)
            mssd = mssd.scatter_reduce(0, r, d3, reduce="amin")
            mspd = mspd.scatter_reduce(0, r, d2, reduce="amin")
    return mssd, mspd


def spread_points(pts: torch.Tensor, k: int) -> torch.Tensor:
    """``k`` of ``pts`` (N, 3) spread over the shape by farthest-point sampling (from the point farthest from
    the centroid), deterministic: the extremes that the largest deviations come from."""
    if len(pts) <= k:
        return pts
    chosen = [int((pts - pts.mean(dim=0)).norm(dim=1).argmax())]
    dist = (pts - pts[chosen[0]]).norm(dim=1)
    for _ in range(k - 1):
        chosen.append(int(dist.argmax()))
        dist = torch.minimum(dist, (pts - pts[chosen[-1]]).norm(dim=1))
    return pts[chosen]


def _pair_errors(R_e: torch.Tensor, t_e: torch.Tensor, K: torch.Tensor, R_gs: torch.Tensor, t_gs: torch.Tensor,
                 rows: torch.Tensor, syms: torch.Tensor, pts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per (row, symmetry) pair: the largest 3D distance (mm) and the largest projected distance (px) over
    ``pts`` between estimate ``row`` and the GT equivalent ``R_gs[row, sym]``; in blocks of ``_CHUNK`` points."""
    step = max(1, _CHUNK // max(1, len(pts)))
    d3, d2 = [], []
    for p0 in range(0, len(rows), step):
        r, s = rows[p0:p0 + step], syms[p0:p0 + step]
        once, back = torch.unique(r, return_inverse=True)  # a row's estimate serves all of its symmetries
        est = pts[None] @ R_e[once].transpose(1, 2) + t_e[once, None]  # (rows, N, 3)
        est_uv = _project(est, K[once])
        gt = pts[None] @ R_gs[r, s].transpose(1, 2) + t_gs[r, s, None]  # (p, N, 3)
        d3.append((gt - est[back]).square().sum(dim=-1).amax(dim=-1).sqrt())
        d2.append((_project(gt, K[r]) - est_uv[back]).square().sum(dim=-1).amax(dim=-1).sqrt())
    empty = torch.zeros(0)
    return (torch.cat(d3) if d3 else empty), (torch.cat(d2) if d2 else empty)


def _project(xyz: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """(..., N, 3) camera points mm and (..., 3, 3) K → (..., N, 2) pixels."""
    x = xyz @ K.transpose(-1, -2)
    return x[..., :2] / x[..., 2:3]


def pose_ar(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, K: np.ndarray,
            obj_ids: np.ndarray, geometry: dict[int, ObjectGeometry], image_width: int) -> dict[str, Any]:
    """AR_MSSD, AR_MSPD (and their mean, ``AR_MSSD_MSPD``) of one estimate per crop against its GT pose, over
    all crops and per object (``per_object``: obj id as a string → the same keys and ``crops``).

    A non-finite estimate counts as wrong at every threshold (a miss, as on a test split)."""
    obj_ids = np.asarray(obj_ids).reshape(-1)
    n = len(obj_ids)
    mssd_rel, mspd_640 = np.full(n, np.inf), np.full(n, np.inf)
    finite = np.isfinite(np.asarray(R_e).reshape(n, -1)).all(1) & np.isfinite(np.asarray(t_e).reshape(n, -1)).all(1)
    for obj in np.unique(obj_ids).tolist():
        rows = np.nonzero((obj_ids == obj) & finite)[0]
        if len(rows) == 0:
            continue
        d_mssd, d_mspd = mssd_mspd(R_e[rows], t_e[rows], R_g[rows], t_g[rows], K[rows], geometry[int(obj)])
        mssd_rel[rows] = d_mssd / geometry[int(obj)].diameter
        mspd_640[rows] = d_mspd * (640.0 / float(image_width))
    th_mssd = np.asarray(pe.MSSD_THRESHOLDS, np.float64)
    th_mspd = np.asarray(pe.MSPD_THRESHOLDS, np.float64)
    ar_mssd = float((mssd_rel[:, None] < th_mssd[None]).mean()) if n else 0.0
    ar_mspd = float((mspd_640[:, None] < th_mspd[None]).mean()) if n else 0.0
    per_object = {}
    for obj in np.unique(obj_ids).tolist():
        rows = obj_ids == obj
        o_mssd = float((mssd_rel[rows, None] < th_mssd[None]).mean())
        o_mspd = float((mspd_640[rows, None] < th_mspd[None]).mean())
        per_object[str(int(obj))] = {"AR_MSSD": o_mssd, "AR_MSPD": o_mspd, "AR_MSSD_MSPD": 0.5 * (o_mssd + o_mspd),
                                     "crops": int(rows.sum())}
    return {"AR_MSSD": ar_mssd, "AR_MSPD": ar_mspd, "AR_MSSD_MSPD": 0.5 * (ar_mssd + ar_mspd), "crops": int(n),
            "per_object": per_object}

