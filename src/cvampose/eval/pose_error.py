"""Pose error functions of the BOP benchmark: VSD, MSSD and MSPD, as the BOP toolkit defines them.

Conventions: ``R`` (3, 3) model-to-camera rotations, ``t`` (3,) translations in mm, ``pts`` (N, 3) model
vertices in mm (those of ``models_eval/``), ``R_syms`` (S, 3, 3) / ``t_syms`` (S, 3) mm the symmetry
transformations of :func:`cvampose.bop.symmetries.symmetry_transforms` (identity first). MSSD is in mm,
MSPD in pixels, VSD a fraction in [0, 1] per misalignment tolerance tau.

The evaluation script's shortcuts live here too (:func:`sphere_projections_overlap`,
:func:`spheres_overlap`); :func:`cvampose.eval.bop19.evaluate_bop19` applies them exactly where the
toolkit's ``eval_calc_errors.py`` does: VSD = 1 for every tau when the projections of the bounding spheres do
not overlap, MSSD = inf when ``|t_e - t_g| >= diameter``. MSPD has no shortcut.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from cvampose.render.raycast import render_depth

# The BOP19 settings (eval_bop19_pose.py): the floating-point values of np.arange, not rounded ones.
VSD_TAUS: tuple[float, ...] = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))
VSD_THRESHOLDS: tuple[float, ...] = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))
MSSD_THRESHOLDS: tuple[float, ...] = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))
MSPD_THRESHOLDS: tuple[float, ...] = tuple(float(x) for x in np.arange(5, 51, 5))  # px at width 640
VSD_DELTA: float = 15.0  # mm, lmo/lm/tless/ycbv/...; itodd uses 5

# Vertices x symmetries processed per chunk, so a 630-symmetry object stays within ~50 MB.
_CHUNK_ELEMS = 2_000_000


def _as_pose(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if R.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"expected R (3, 3) and t (3,), got {R.shape} and {t.shape}")
    return R, t


def _check_syms(R_syms: np.ndarray, t_syms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R_syms = np.asarray(R_syms, dtype=np.float64).reshape(-1, 3, 3)
    t_syms = np.asarray(t_syms, dtype=np.float64).reshape(-1, 3)
    if len(R_syms) != len(t_syms) or len(R_syms) == 0:
        raise ValueError(f"need S >= 1 symmetries with matching R (S,3,3) and t (S,3): {R_syms.shape}, {t_syms.shape}")
    return R_syms, t_syms


def _gt_sym_poses(R_g, t_g, R_syms, t_syms) -> tuple[np.ndarray, np.ndarray]:
    """The GT pose composed with every symmetry: R_g R_s (S,3,3) and R_g t_s + t_g (S,3)."""
    return R_g @ R_syms, t_syms @ R_g.T + t_g


def _min_over_syms_of_max_dist(points_est: np.ndarray, make_gt, n_syms: int) -> float:
    """min_s max_n |points_est[n] - gt_s[n]|, with ``make_gt(s0, s1) -> (s1-s0, N, D)`` built in chunks."""
    n = max(1, len(points_est))
    step = max(1, _CHUNK_ELEMS // n)
    best = np.inf
    for s0 in range(0, n_syms, step):
        gt = make_gt(s0, min(n_syms, s0 + step))
        d2 = np.sum((gt - points_est[None]) ** 2, axis=-1)  # (s, N)
        best = min(best, float(np.sqrt(d2.max(axis=1)).min()))
    return best


def mssd(
    R_e: np.ndarray,
    t_e: np.ndarray,
    R_g: np.ndarray,
    t_g: np.ndarray,
    pts: np.ndarray,
    R_syms: np.ndarray,
    t_syms: np.ndarray,
) -> float:
    """Maximum Symmetry-aware Surface Distance (mm): min over symmetries of the max vertex distance.

    ``min_s max_x |(R_e x + t_e) - (R_g (R_s x + t_s) + t_g)|``, vectorised as (S,3,3) @ (N,3).
    """
    R_e, t_e = _as_pose(R_e, t_e)
    R_g, t_g = _as_pose(R_g, t_g)
    R_syms, t_syms = _check_syms(R_syms, t_syms)
    pts = np.asarray(pts, dtype=np.float64)
    pts_e = pts @ R_e.T + t_e
    Rgs, tgs = _gt_sym_poses(R_g, t_g, R_syms, t_syms)

    def make_gt(s0: int, s1: int) -> np.ndarray:
        return pts[None] @ Rgs[s0:s1].transpose(0, 2, 1) + tgs[s0:s1, None, :]

    return _min_over_syms_of_max_dist(pts_e, make_gt, len(R_syms))


def project_points(pts: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Pinhole projection of model points (N,3) mm at pose (R, t) with intrinsics K -> (N,2) px."""
    R, t = _as_pose(R, t)
    P = np.asarray(K, dtype=np.float64) @ np.hstack([R, t[:, None]])
    x = np.asarray(pts, dtype=np.float64) @ P[:, :3].T + P[:, 3]
    return x[:, :2] / x[:, 2:3]


def mspd(
    R_e: np.ndarray,
    t_e: np.ndarray,
    R_g: np.ndarray,
    t_g: np.ndarray,
    K: np.ndarray,
    pts: np.ndarray,
    R_syms: np.ndarray,
    t_syms: np.ndarray,
) -> float:
    """Maximum Symmetry-aware Projection Distance (px): as :func:`mssd` on the projections with K.

    Not normalised: the BOP19 protocol multiplies it by 640 / image width before thresholding.
    """
    R_e, t_e = _as_pose(R_e, t_e)
    R_g, t_g = _as_pose(R_g, t_g)
    R_syms, t_syms = _check_syms(R_syms, t_syms)
    K = np.asarray(K, dtype=np.float64)
    pts = np.asarray(pts, dtype=np.float64)
    proj_e = project_points(pts, K, R_e, t_e)
    Rgs, tgs = _gt_sym_poses(R_g, t_g, R_syms, t_syms)
    KR = K @ Rgs  # (S,3,3)
    Kt = tgs @ K.T  # (S,3)

    def make_gt(s0: int, s1: int) -> np.ndarray:
        x = pts[None] @ KR[s0:s1].transpose(0, 2, 1) + Kt[s0:s1, None, :]
        return x[..., :2] / x[..., 2:3]

    return _min_over_syms_of_max_dist(proj_e, make_gt, len(R_syms))


def sphere_projections_overlap(radius: float, t_1: np.ndarray, t_2: np.ndarray) -> bool:
    """Whether the (approximate) image projections of two spheres of ``radius`` mm at t_1, t_2 overlap.

    As the toolkit's ``misc.overlapping_sphere_projections``: False if either centre has Z = 0.
    """
    t_1 = np.asarray(t_1, dtype=np.float64).reshape(3)
    t_2 = np.asarray(t_2, dtype=np.float64).reshape(3)
    if t_1[2] == 0 or t_2[2] == 0:
        return False
    proj_dist = np.linalg.norm((t_1 / t_1[2])[:2] - (t_2 / t_2[2])[:2])
    return bool(proj_dist < radius * (1.0 / t_1[2] + 1.0 / t_2[2]))


def spheres_overlap(diameter: float, t_1: np.ndarray, t_2: np.ndarray) -> bool:
    """Whether the bounding spheres (radius diameter/2) at t_1 and t_2 overlap: |t_1 - t_2| < diameter."""
    d = np.linalg.norm(np.asarray(t_1, dtype=np.float64).reshape(3) - np.asarray(t_2, dtype=np.float64).reshape(3))
    return bool(d < diameter)


def depth_to_dist(depth: np.ndarray, K: np.ndarray, x0: int = 0, y0: int = 0) -> np.ndarray:
    """Distance from the camera centre (float64 mm) per pixel of a depth map (mm, 0 = none).

    Uses integer pixel coordinates ``X = (u - c_x) Z / f_x`` as the toolkit's
    ``misc.depth_im_to_dist_im_fast``; ``(x0, y0)`` is the top-left pixel when ``depth`` is a crop.
    """
    h, w = depth.shape
    K = np.asarray(K, dtype=np.float64)
    pre_x = (np.arange(x0, x0 + w) - K[0, 2]) / np.float64(K[0, 0])
    pre_y = (np.arange(y0, y0 + h) - K[1, 2]) / np.float64(K[1, 1])
    return np.sqrt(
        np.multiply(pre_x[None, :], depth) ** 2
        + np.multiply(pre_y[:, None], depth) ** 2
        + depth.astype(np.float64) ** 2
    )


def _visib_mask(dist_test: np.ndarray, dist_model: np.ndarray, delta: float) -> np.ndarray:
    """BOP19 visibility: the model is visible where rendered and (not behind the scene by > delta, or no depth)."""
    d_diff = dist_model.astype(np.float32) - dist_test.astype(np.float32)
    return np.logical_and(np.logical_or(d_diff <= delta, dist_test == 0), dist_model > 0)


def vsd_from_depths(
    depth_est: np.ndarray,
    depth_gt: np.ndarray,
    depth_test: np.ndarray,
    K: np.ndarray,
    delta: float,
    taus: Sequence[float],
    diameter: float,
) -> np.ndarray:
    """VSD (T,) from the two rendered depth maps and the test depth (all (H,W) mm, 0 = none).

    Only the box around the rendered pixels is processed (everything outside has e = 0 contribution), which
    gives the same numbers as the toolkit's full-image computation.
    """
    taus = np.asarray(taus, dtype=np.float64)
    if depth_est.shape != depth_gt.shape or depth_est.shape != depth_test.shape:
        raise ValueError(f"depth maps differ in shape: {depth_est.shape}, {depth_gt.shape}, {depth_test.shape}")
    rendered = (depth_est > 0) | (depth_gt > 0)
    rows = np.flatnonzero(rendered.any(axis=1))
    if len(rows) == 0:
        return np.ones(len(taus))
    cols = np.flatnonzero(rendered.any(axis=0))
    y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    crop = (slice(y0, y1), slice(x0, x1))
    dist_test = depth_to_dist(depth_test[crop], K, x0, y0)
    dist_gt = depth_to_dist(depth_gt[crop], K, x0, y0)
    dist_est = depth_to_dist(depth_est[crop], K, x0, y0)
    visib_gt = _visib_mask(dist_test, dist_gt, delta)
    visib_est = np.logical_or(_visib_mask(dist_test, dist_est, delta), np.logical_and(visib_gt, dist_est > 0))
    inter = np.logical_and(visib_gt, visib_est)
    union_count = int(np.logical_or(visib_gt, visib_est).sum())
    if union_count == 0:
        return np.ones(len(taus))
    comp_count = union_count - int(inter.sum())
    dists = np.abs(dist_gt[inter] - dist_est[inter]) / diameter
    costs = (dists[None, :] >= taus[:, None]).sum(axis=1)
    return (costs + comp_count) / float(union_count)


def vsd(
    R_e: np.ndarray,
    t_e: np.ndarray,
    R_g: np.ndarray,
    t_g: np.ndarray,
    depth_test: np.ndarray,
    K: np.ndarray,
    delta: float,
    taus: Sequence[float],
    diameter: float,
    model,
    *,
    depth_gt: np.ndarray | None = None,
) -> np.ndarray:
    """Visible Surface Discrepancy (T,), one value per tau (step cost, distances / diameter, BOP19 masks).

    Renders ``model`` (a :class:`cvampose.render.raycast.RenderModel`) at both poses at the size of
    ``depth_test`` (H,W float32 mm); pass ``depth_gt`` to reuse a rendering of the GT pose. Without the
    script's sphere shortcut (see :func:`sphere_projections_overlap`).
    """
    R_e, t_e = _as_pose(R_e, t_e)
    R_g, t_g = _as_pose(R_g, t_g)
    h, w = depth_test.shape
    K = np.asarray(K, dtype=np.float64)
    depth_est = render_depth(model, R_e, t_e, K, w, h)
    if depth_gt is None:
        depth_gt = render_depth(model, R_g, t_g, K, w, h)
    return vsd_from_depths(depth_est, depth_gt, depth_test, K, delta, taus, diameter)
