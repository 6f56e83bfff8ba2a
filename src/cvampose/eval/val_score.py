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

import numpy as np
import torch

from cvampose.eval import pose_error as pe

_CHUNK = 2_000_000  # rows x symmetries x vertices per block (~24 MB of float32 xyz)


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
    from cvampose.bop.dataset import BopDataset
    from cvampose.bop.symmetries import symmetry_transforms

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
    """(MSSD mm (B,), MSPD px (B,)) of B estimates of one object; MSSD is inf where ‖t_e − t_g‖ ≥ diameter.

    In float32 (errors of ~1e-4 mm at 1 m, far below any threshold) and in blocks of rows × symmetries, the GT
    points of each block serving both errors."""
    f32 = lambda a: torch.as_tensor(np.asarray(a, np.float64), dtype=torch.float32)  # noqa: E731
    R_e, t_e, R_g, t_g, K = f32(R_e), f32(t_e), f32(R_g), f32(t_g), f32(K)
    pts, R_s, t_s = f32(geometry.pts), f32(geometry.R_syms), f32(geometry.t_syms)
    n_pts, n_syms = len(pts), len(R_s)
    rows = max(1, _CHUNK // max(1, n_pts * n_syms))
    step = max(1, _CHUNK // max(1, rows * n_pts))
    mssd, mspd = [], []
    for r0 in range(0, len(R_e), rows):
        sl = slice(r0, r0 + rows)
        est = pts[None] @ R_e[sl].transpose(1, 2) + t_e[sl, None]  # (b, N, 3)
        est_uv = _project(est, K[sl])
        best_s = torch.full((len(est),), float("inf"))
        best_p = torch.full((len(est),), float("inf"))
        for s0 in range(0, n_syms, step):
            Rgs = R_g[sl, None] @ R_s[None, s0:s0 + step]  # (b, s, 3, 3)
            tgs = (R_g[sl, None] @ t_s[None, s0:s0 + step, :, None])[..., 0] + t_g[sl, None]  # (b, s, 3)
            gt = pts[None, None] @ Rgs.transpose(-1, -2) + tgs[:, :, None]  # (b, s, N, 3)
            best_s = torch.minimum(best_s, (gt - est[:, None]).norm(dim=-1).amax(dim=-1).amin(dim=1))
            uv = _project(gt, K[sl, None])
            best_p = torch.minimum(best_p, (uv - est_uv[:, None]).norm(dim=-1).amax(dim=-1).amin(dim=1))
        best_s[(t_e[sl] - t_g[sl]).norm(dim=1) >= geometry.diameter] = float("inf")
        mssd.append(best_s)
        mspd.append(best_p)
    cat = lambda parts: torch.cat(parts).double().numpy() if parts else np.zeros(0)  # noqa: E731
    return cat(mssd), cat(mspd)


def _project(xyz: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """(..., N, 3) camera points mm and (..., 3, 3) K → (..., N, 2) pixels."""
    x = xyz @ K.transpose(-1, -2)
    return x[..., :2] / x[..., 2:3]


def pose_ar(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, K: np.ndarray,
            obj_ids: np.ndarray, geometry: dict[int, ObjectGeometry], image_width: int) -> dict[str, float]:
    """AR_MSSD, AR_MSPD (and their mean, ``AR_MSSD_MSPD``) of one estimate per crop against its GT pose.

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
    return {"AR_MSSD": ar_mssd, "AR_MSPD": ar_mspd, "AR_MSSD_MSPD": 0.5 * (ar_mssd + ar_mspd), "crops": int(n)}
