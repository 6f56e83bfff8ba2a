"""The CVAM-Pose authors' own evaluation protocol (``--protocol paper``), reproduced from their scripts' facts.

What their pipeline does (``scripts_data/detection_bop.py`` builds the test set, ``scripts_method/eva.py``
scores it), and so what this module does:

1. Targets: for each entry (scene, image, object) of ``test_targets_bop19.json``, the detections of that
   object in that image with score > 0.9; the *first one in file order* is the target's crop. A target
   without such a detection is dropped (it is in no denominator). Without a detection file, the targets
   that have at least one results row are kept (the published pipeline predicts every kept target).
2. Every GT instance of the object in the image (all of them, whatever their visibility) is a sample,
   paired with the one estimate of its target.
3. The estimate of a target: its results row (several rows: the highest score, the earliest on ties; none:
   a miss, counted as wrong at every threshold, which stays in the denominators).
4. Per sample: VSD at the ten *diagonal* settings (tau_i, threshold_i) only, i = 1..10 (taus and thresholds
   both 0.05..0.5), not the 10 x 10 grid of BOP19; MSSD < threshold x diameter; MSPD < threshold x width / 640
   (their width is LM-O's 640, where the factor is 1). No sphere shortcuts for VSD or MSSD (their script has
   none). VSD uses the dataset's δ (15 mm; ITODD 5 mm), the test depth in mm, and the per-image K.
5. Recall per object (over its samples), then the mean over the objects that have at least one sample;
   AR = mean of AR_VSD, AR_MSSD and AR_MSPD.

Cases the published pipeline never meets (several rows per target, a kept target without a row, several GT
instances of an object in one image, an object without kept targets) follow the rules above.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from tqdm import tqdm

from cvampose.bop.images import read_depth
from cvampose.bop.records import Detection, PoseEstimate, TestTarget
from cvampose.errors import CvamInputError
from cvampose.eval import pose_error as pe
from cvampose.eval.context import ErrorContext, project_centre

SCORE_ABOVE = 0.9  # the authors keep detections with score > 0.9

Key = tuple[int, int, int]  # (scene_id, im_id, obj_id)


def first_confident_detections(
    detections: Sequence[Detection], targets: Sequence[TestTarget], score_above: float = SCORE_ABOVE
) -> dict[Key, int]:
    """Per target (scene, image, object) of ``targets``: the index of its first detection in file order with
    score > ``score_above``; targets without one are absent."""
    wanted = {(int(t.scene_id), int(t.im_id), int(t.obj_id)) for t in targets}
    out: dict[Key, int] = {}
    for i, d in enumerate(detections):
        key = (int(d.scene_id), int(d.im_id), int(d.obj_id))
        if key in wanted and key not in out and float(d.score) > score_above:
            out[key] = i
    return out


def best_rows(estimates: Sequence[PoseEstimate]) -> dict[Key, int]:
    """Per (scene, image, object): the row with the highest score, the earliest one on ties."""
    out: dict[Key, int] = {}
    for i, e in enumerate(estimates):
        key = (int(e.scene_id), int(e.im_id), int(e.obj_id))
        if key not in out or float(e.score) > float(estimates[out[key]].score):
            out[key] = i
    return out


def kept_targets(
    targets: Sequence[TestTarget], estimates: Sequence[PoseEstimate], detections: Sequence[Detection] | None
) -> list[Key]:
    """The targets the protocol scores, in targets-file order (each once): those with a detection scoring
    > 0.9, or, without detections, those with a results row."""
    have = set(first_confident_detections(detections, targets)) if detections is not None else set(best_rows(estimates))
    out, seen = [], set()
    for t in targets:
        key = (int(t.scene_id), int(t.im_id), int(t.obj_id))
        if key in have and key not in seen:
            seen.add(key)
            out.append(key)
    return out


def _sample_errors(ctx, ann, depth_test, obj_id: int, est: PoseEstimate | None) -> list[dict]:
    """One record per GT instance of ``obj_id`` in the image: its errors against ``est`` (None: a miss)."""
    K = np.asarray(ann.camera.K, dtype=np.float64)
    out = []
    for g, gt in enumerate(ann.gts):
        if int(gt.obj_id) != obj_id:
            continue
        R_g = np.asarray(gt.R_m2c, dtype=np.float64).reshape(3, 3)
        t_g = np.asarray(gt.t_m2c, dtype=np.float64).reshape(3)
        visib = float(ann.gt_infos[g].visib_fract) if ann.gt_infos is not None else float("nan")
        rec = {"scene_id": ann.scene_id, "im_id": ann.im_id, "obj_id": obj_id, "gt_idx": g, "visib_fract": visib,
               "counted": True, "est_index": None, "score": None, "vsd": None, "mssd": None, "mspd": None,
               "t_gt": t_g.tolist(), "t_est": None, "centre_gt": project_centre(K, t_g), "centre_est": None}
        if est is not None:
            pts, R_syms, t_syms, diameter = ctx.object(obj_id)
            R_e = np.asarray(est.R_m2c, dtype=np.float64).reshape(3, 3)
            t_e = np.asarray(est.t_m2c, dtype=np.float64).reshape(3)
            v = pe.vsd(R_e, t_e, R_g, t_g, depth_test(), K, ctx.vsd_delta, pe.VSD_TAUS, diameter,
                       ctx.render_model(obj_id))
            rec.update(score=float(est.score), vsd=[float(x) for x in v], t_est=t_e.tolist(),
                       mssd=float(pe.mssd(R_e, t_e, R_g, t_g, pts, R_syms, t_syms)),
                       mspd=float(pe.mspd(R_e, t_e, R_g, t_g, K, pts, R_syms, t_syms)), centre_est=project_centre(K, t_e))
        out.append(rec)
    return out


def sample_scores(rec: dict, diameter: float, width: int) -> np.ndarray:
    """(30,) 0/1 of one sample: VSD diagonal (10), MSSD (10), MSPD (10) settings; all 0 for a miss."""
    if rec["vsd"] is None:
        return np.zeros(30)
    v = np.asarray(rec["vsd"], dtype=np.float64) < np.asarray(pe.VSD_THRESHOLDS, dtype=np.float64)
    m = rec["mssd"] < np.asarray(pe.MSSD_THRESHOLDS, dtype=np.float64) * diameter
    p = rec["mspd"] < np.asarray(pe.MSPD_THRESHOLDS, dtype=np.float64) * (width / 640.0)
    return np.concatenate([v, m, p]).astype(np.float64)


def _scores(recalls: np.ndarray) -> dict[str, float]:
    ar_vsd, ar_mssd, ar_mspd = (float(np.mean(recalls[i:i + 10])) for i in (0, 10, 20))
    return {"AR": (ar_vsd + ar_mssd + ar_mspd) / 3.0, "AR_VSD": ar_vsd, "AR_MSSD": ar_mssd, "AR_MSPD": ar_mspd}


def evaluate_paper(
    dataset,
    estimates: Sequence[PoseEstimate],
    targets: Sequence[TestTarget],
    detections: Sequence[Detection] | None = None,
    *,
    vsd_delta: float | None = None,
    max_sym_disc_step: float = 0.01,
    progress: bool = True,
) -> dict:
    """Score ``estimates`` on ``dataset`` as the authors' scripts do (module doc); the same keys as
    :func:`cvampose.eval.bop19.evaluate_bop19`, ``recalls["vsd"]`` being the ten diagonal recalls."""
    vsd_delta = float(dataset.vsd_delta if vsd_delta is None else vsd_delta)
    ctx = ErrorContext(dataset, vsd_delta, max_sym_disc_step)
    rows = best_rows(estimates)
    keys = kept_targets(targets, estimates, detections)
    if not keys:
        why = (f"no detection scoring > {SCORE_ABOVE} for any of the {len(targets)} targets" if detections is not None
               else f"no results row for any of the {len(targets)} targets")
        raise CvamInputError(None, "--protocol paper", f"no target kept ({why}): there is nothing to score (an AR "
                             "over zero targets is no score)")
    records: list[dict] = []
    for scene_id, im_id, obj_id in tqdm(keys, desc="evaluate (paper)", unit="target", disable=not progress):
        ann = dataset.annotations(scene_id, im_id)
        cache: dict[str, np.ndarray] = {}

        def depth_test(scene_id=scene_id, im_id=im_id, ann=ann, cache=cache) -> np.ndarray:
            if "d" not in cache:
                cache["d"] = read_depth(dataset.depth_path(scene_id, im_id), ann.camera.depth_scale)
            return cache["d"]

        i = rows.get((scene_id, im_id, obj_id))
        recs = _sample_errors(ctx, ann, depth_test, obj_id, None if i is None else estimates[i])
        for r in recs:
            r["est_index"] = i
        records += recs
    if not records:
        raise CvamInputError(None, "--protocol paper", f"none of the {len(keys)} kept targets has a GT instance in "
                             "the split's annotations: there is nothing to score")
    return _summarise(dataset, records, len({k for k in keys if k in rows}), len(estimates), vsd_delta,
                      max_sym_disc_step)


def _summarise(dataset, records: list[dict], n_kept: int, n_total: int, vsd_delta: float, step: float) -> dict:
    width = int(dataset.image_size[0])
    diameters = {int(k): float(v.diameter) for k, v in dataset.eval_models_info.items()}
    per_obj: dict[int, list[np.ndarray]] = {}
    for r in records:
        per_obj.setdefault(r["obj_id"], []).append(sample_scores(r, diameters[r["obj_id"]], width))
    per_object, obj_recalls = {}, []
    for obj_id in sorted(per_obj):
        rec = np.mean(per_obj[obj_id], axis=0)
        obj_recalls.append(rec)
        per_object[obj_id] = dict(_scores(rec), n_targets=len(per_obj[obj_id]))
    recalls = np.mean(obj_recalls, axis=0) if obj_recalls else np.zeros(30)
    return {
        **_scores(recalls),
        "per_object": per_object,
        "n_targets": len(records),
        "n_estimates": int(n_kept),
        "n_estimates_total": int(n_total),
        "protocol": "paper",
        "recalls": {"vsd_diagonal": recalls[:10].tolist(), "mssd": recalls[10:20].tolist(),
                    "mspd": recalls[20:].tolist()},
        "settings": {
            "vsd_delta": vsd_delta, "vsd_taus": list(pe.VSD_TAUS), "vsd_thresholds": list(pe.VSD_THRESHOLDS),
            "vsd_settings": "diagonal (tau_i, threshold_i)", "mssd_thresholds": list(pe.MSSD_THRESHOLDS),
            "mspd_thresholds_px_at_640": list(pe.MSPD_THRESHOLDS), "image_width": width,
            "max_sym_disc_step": step, "detection_score_above": SCORE_ABOVE,
        },
        "targets": records,
    }
