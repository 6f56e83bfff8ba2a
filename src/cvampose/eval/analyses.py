"""The paper's supplementary analyses: centre / distance MAE and MSPD recall per visibility bin.

Every analysis starts from *per-target records*: one per BOP19 target instance (a valid GT instance of a
test target), with the estimate attached to it (the toolkit's greedy matching by decreasing score with no
threshold, on MSPD) or none. They come from the ``targets`` list of an :func:`evaluate_bop19` result when it
has them, else :func:`per_target_records` computes them from the dataset and the estimates.

* centre error = ``‖c_e − c_g‖₂`` (Euclidean, px) between the projections of t_e and t_g through the
  image's K (the per-axis |Δc_x|, |Δc_y| are reported beside it); distance error = ``|t_e,z − t_g,z|`` mm.
  MAEs are over matched targets only (a miss has no error to average), with the match count stated.
* MSPD recall per visibility bin: bins of visib_fract [0, 0.1), [0.1, 0.2), … [0.9, 1.0] (1.0 in the last),
  thresholds 1, 2, …, 50 px on MSPD × 640 / image width (as BOP19); a miss never counts as correct. Each
  bin gives 50 recalls — the samples of one box in the paper's box plot.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from cvampose.bop.symmetries import symmetry_transforms
from cvampose.eval.matching import assign_unthresholded, valid_gt_mask
from cvampose.eval.pose_error import mspd

__all__ = [
    "VISIB_BINS",
    "MSPD_THRESHOLDS_PX",
    "per_target_records",
    "records_from_eval",
    "mae_tables",
    "mspd_recall_by_visibility",
    "centre_error_by_visibility",
    "visibility_bin",
]

VISIB_BINS = np.round(np.arange(0.0, 1.01, 0.1), 10)  # 11 edges, 10 bins
MSPD_THRESHOLDS_PX = np.arange(1, 51, dtype=np.float64)


def visibility_bin(visib_fract: float) -> int:
    """Index 0..9 of the 10 % visibility bin (1.0 goes to the last bin); −1 for NaN."""
    if visib_fract is None or not math.isfinite(float(visib_fract)):
        return -1
    return int(min(9, max(0, math.floor(float(visib_fract) * 10 + 1e-9))))


def bin_label(b: int) -> str:
    """'0-10%' … '90-100%'."""
    return f"{10 * b}-{10 * (b + 1)}%"


def _project(K: np.ndarray, t: np.ndarray) -> np.ndarray:
    p = np.asarray(K, np.float64) @ np.asarray(t, np.float64)
    return p[:2] / p[2]


def _attach_errors(rec: dict, est: Any | None, gt_t: np.ndarray, K: np.ndarray) -> dict:
    if est is None:
        rec.update(centre_err=math.nan, centre_dx=math.nan, centre_dy=math.nan, tz_err=math.nan)
        return rec
    ce, cg = _project(K, est.t_m2c), _project(K, gt_t)
    rec.update(centre_err=float(np.linalg.norm(ce - cg)), centre_dx=float(abs(ce[0] - cg[0])),
               centre_dy=float(abs(ce[1] - cg[1])), tz_err=float(abs(est.t_m2c[2] - gt_t[2])))
    return rec


def per_target_records(dataset: Any, estimates: Sequence[Any], progress: bool = False) -> list[dict]:
    """Per-target records (see module doc) computed from a BopDataset and PoseEstimate records.

    Targets: ``dataset.test_targets()``; valid GTs as the toolkit (the inst_count most visible instances);
    per (scene, image, object) the top inst_count estimates by score, greedily attached by lowest MSPD.
    """
    by_key: dict[tuple[int, int, int], list[int]] = {}
    for i, e in enumerate(estimates):
        by_key.setdefault((int(e.scene_id), int(e.im_id), int(e.obj_id)), []).append(i)
    targets = dataset.test_targets()
    per_image: dict[tuple[int, int], dict[int, int]] = {}
    for tg in targets:
        per_image.setdefault((tg.scene_id, tg.im_id), {})[tg.obj_id] = tg.inst_count
    width = dataset.image_size[0]
    syms: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    pts: dict[int, np.ndarray] = {}
    records: list[dict] = []
    for (scene, im), counts in tqdm(sorted(per_image.items()), desc="analyses", unit="img", disable=not progress):
        ann = dataset.annotations(scene, im)
        K = ann.camera.K
        gt_objs = [g.obj_id for g in ann.gts]
        vis = [gi.visib_fract for gi in ann.gt_infos] if ann.gt_infos is not None else [1.0] * len(ann.gts)
        valid = valid_gt_mask(gt_objs, vis, counts)
        for obj, inst_count in sorted(counts.items()):
            gidx = [g for g in range(len(ann.gts)) if gt_objs[g] == obj and valid[g]]
            if not gidx:
                continue
            ests = sorted(by_key.get((scene, im, obj), []), key=lambda i: -float(estimates[i].score))[:inst_count]
            assigned = np.full(len(gidx), -1)
            errs = np.full((len(ests), len(gidx)), np.nan)
            if ests:
                if obj not in syms:
                    syms[obj] = symmetry_transforms(dataset.models_info[obj])
                    pts[obj] = dataset.load_model(obj, eval=True).vertices
                for a, i in enumerate(ests):
                    for b, g in enumerate(gidx):
                        errs[a, b] = mspd(estimates[i].R_m2c, estimates[i].t_m2c, ann.gts[g].R_m2c,
                                          ann.gts[g].t_m2c, K, pts[obj], *syms[obj]) * 640.0 / width
                scores = np.array([float(estimates[i].score) for i in ests])
                assigned = assign_unthresholded(errs, scores, np.ones(len(gidx), bool))
            for b, g in enumerate(gidx):
                a = int(assigned[b])
                est = estimates[ests[a]] if a >= 0 else None
                rec = {"scene_id": scene, "im_id": im, "obj_id": obj, "gt_idx": g, "visib_fract": float(vis[g]),
                       "est_index": int(ests[a]) if a >= 0 else -1,
                       "mspd": float(errs[a, b]) if a >= 0 else math.inf}
                records.append(_attach_errors(rec, est, ann.gts[g].t_m2c, K))
    return records


def records_from_eval(eval_result: dict, dataset: Any = None, estimates: Sequence[Any] | None = None
                      ) -> list[dict] | None:
    """Per-target records from an evaluate_bop19 result's ``targets`` list (None if it has none usable).

    Uses per target ``scene_id, im_id, obj_id, visib_fract, est_index`` (None/−1 = miss) and ``mspd`` (raw px,
    normalised here by 640 / image width), with ``centre_est``/``centre_gt`` (px) and ``t_est``/``t_gt`` (mm)
    when present; otherwise the errors are computed from ``dataset`` (GT) and ``estimates`` (the CSV rows).
    """
    targets = eval_result.get("targets") if isinstance(eval_result, dict) else None
    if not targets or not isinstance(targets, list):
        return None
    need = ("scene_id", "im_id", "obj_id", "visib_fract", "est_index", "mspd")
    if not all(isinstance(t, dict) and all(k in t for k in need) for t in targets):
        return None
    width = (eval_result.get("settings") or {}).get("image_width")
    if width is None:
        if dataset is None:
            return None
        width = dataset.image_size[0]
    records = []
    for t in targets:
        scene, im, obj = int(t["scene_id"]), int(t["im_id"]), int(t["obj_id"])
        ei = -1 if t["est_index"] is None else int(t["est_index"])
        m = t["mspd"]
        m = math.inf if (ei < 0 or m is None or not math.isfinite(float(m))) else float(m) * 640.0 / float(width)
        rec = {"scene_id": scene, "im_id": im, "obj_id": obj, "gt_idx": int(t.get("gt_idx", -1)),
               "visib_fract": float(t["visib_fract"]), "est_index": ei, "mspd": m}
        embedded = all(t.get(k) is not None for k in ("centre_est", "centre_gt", "t_est", "t_gt"))
        if ei < 0:
            records.append(_attach_errors(rec, None, None, None))
        elif embedded:
            ce, cg = np.asarray(t["centre_est"], float), np.asarray(t["centre_gt"], float)
            rec.update(centre_err=float(np.linalg.norm(ce - cg)), centre_dx=float(abs(ce[0] - cg[0])),
                       centre_dy=float(abs(ce[1] - cg[1])), tz_err=float(abs(t["t_est"][2] - t["t_gt"][2])))
            records.append(rec)
        else:
            if dataset is None or estimates is None or not 0 <= ei < len(estimates):
                return None
            est = estimates[ei]
            if (int(est.scene_id), int(est.im_id), int(est.obj_id)) != (scene, im, obj):
                return None  # indices refer to another ordering of the estimates: do not trust them
            ann = dataset.annotations(scene, im)
            g = rec["gt_idx"]
            if not 0 <= g < len(ann.gts):
                return None
            records.append(_attach_errors(rec, est, ann.gts[g].t_m2c, ann.camera.K))
    return records


def _mae(values: list[float]) -> float | None:
    v = [x for x in values if math.isfinite(x)]
    return float(np.mean(v)) if v else None


def mae_tables(records: Sequence[dict]) -> dict:
    """Centre MAE (Euclidean px, and per axis) and distance MAE (mm) over matched targets, per object and overall.

    Returns ``{"overall": {...}, "per_object": {obj_id: {...}}}`` with keys ``centre_px``, ``centre_x_px``,
    ``centre_y_px``, ``distance_mm``, ``n_matched``, ``n_targets`` (None where nothing is matched).
    """

    def table(recs: Sequence[dict]) -> dict:
        m = [r for r in recs if r["est_index"] >= 0]
        return {
            "centre_px": _mae([r["centre_err"] for r in m]),
            "centre_x_px": _mae([r["centre_dx"] for r in m]),
            "centre_y_px": _mae([r["centre_dy"] for r in m]),
            "distance_mm": _mae([r["tz_err"] for r in m]),
            "n_matched": len(m),
            "n_targets": len(recs),
        }

    objs = sorted({int(r["obj_id"]) for r in records})
    return {"overall": table(records),
            "per_object": {o: table([r for r in records if int(r["obj_id"]) == o]) for o in objs}}


def mspd_recall_by_visibility(records: Sequence[dict], thresholds: np.ndarray = MSPD_THRESHOLDS_PX) -> dict:
    """Per 10 % visibility bin: ``{bin: {"label", "n", "recalls" (len(thresholds),)}}`` for bins with targets.

    recall(th) = #{targets in bin with matched MSPD < th} / #targets in bin (misses count as wrong).
    """
    out = {}
    for b in range(10):
        m = np.array([r["mspd"] for r in records if visibility_bin(r["visib_fract"]) == b], np.float64)
        if len(m) == 0:
            continue
        recalls = (m[None, :] < np.asarray(thresholds, np.float64)[:, None]).mean(axis=1)
        out[b] = {"label": bin_label(b), "n": int(len(m)), "recalls": recalls.tolist()}
    return out


def centre_error_by_visibility(records: Sequence[dict]) -> dict:
    """Per 10 % visibility bin: ``{bin: {"label", "n", "errors" [px]}}`` over matched targets."""
    out = {}
    for b in range(10):
        e = [r["centre_err"] for r in records
             if visibility_bin(r["visib_fract"]) == b and r["est_index"] >= 0 and math.isfinite(r["centre_err"])]
        if e:
            out[b] = {"label": bin_label(b), "n": len(e), "errors": [float(x) for x in e]}
    return out
