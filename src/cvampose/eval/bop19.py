"""The BOP19 evaluation protocol (``eval_bop19_pose.py``): errors, matching, recalls and AR.

What the toolkit does, and so what this module does:

1. Targets come from ``test_targets_bop19.json``: per (scene, image, object) an ``inst_count``.
2. Per target (scene, image, object), the top ``inst_count`` estimates by score are kept (``n_top = -1``);
   estimates of images or objects that are not targets are ignored.
3. Each kept estimate gets VSD (10 taus), MSSD and MSPD against every GT instance of its object in the image,
   with the script's shortcuts (VSD = 1 when the projected bounding spheres do not overlap, MSSD = inf when
   ``|t_e - t_g| >= diameter``).
4. Valid GTs (the targets): per image, the ``inst_count`` most visible instances of each target object
   (``visib_gt_min = -1`` in the current toolkit; the same set as visib_fract >= 0.1 for BOP's targets
   files). Other instances are never matched.
5. Per threshold setting (VSD: 10 taus x 10 thresholds on the error; MSSD: 10 thresholds on error / diameter;
   MSPD: 10 thresholds on error * 640 / width), greedy matching by decreasing score
   (:mod:`cvampose.eval.matching`); recall = matched targets / all targets, pooled over the dataset.
6. AR_VSD / AR_MSSD / AR_MSPD = mean recall over their settings; AR = mean of the three.

``protocol="paper"`` is the CVAM-Pose authors' published protocol instead (:mod:`cvampose.eval.paper`:
detections scoring > 0.9 decide the targets, VSD on the ten diagonal settings, recall per object, then the
mean over objects).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from cvampose.bop import layout
from cvampose.bop.dataset import BopDataset
from cvampose.bop.images import read_depth
from cvampose.bop.records import Detection, PoseEstimate, TestTarget
from cvampose.errors import CvamInputError
from cvampose.eval import pose_error as pe
from cvampose.eval.context import ErrorContext, project_centre
from cvampose.eval.matching import assign_unthresholded, greedy_match, valid_gt_mask
from cvampose.eval.paper import evaluate_paper
from cvampose.render.raycast import render_depth
from cvampose.workers import WorkerPool

PROTOCOLS = ("bop", "paper")
N_VSD = len(pe.VSD_TAUS) * len(pe.VSD_THRESHOLDS)
N_MSSD = len(pe.MSSD_THRESHOLDS)
N_MSPD = len(pe.MSPD_THRESHOLDS)


@dataclass
class _Group:
    """The kept estimates of one target (scene, image, object), in descending score order."""

    obj_id: int
    inst_count: int
    est_index: np.ndarray  # (E,) int64, row in the estimates list
    score: np.ndarray  # (E,)
    R: np.ndarray  # (E, 3, 3)
    t: np.ndarray  # (E, 3)


@dataclass
class _ImageJob:
    scene_id: int
    im_id: int
    groups: list[_Group]


# ----------------------------------------------------------------------------------------------------------
# Per-image error computation (runs in worker processes).

_CONTEXT: ErrorContext | None = None


def _init_worker(root: str, split: str, name: str, vsd_delta: float, max_sym_disc_step: float) -> None:
    global _CONTEXT
    _CONTEXT = ErrorContext(BopDataset(root, split=split, dataset_name=name), vsd_delta, max_sym_disc_step)


def _worker_run(job: _ImageJob) -> dict:
    assert _CONTEXT is not None
    return _image_errors(_CONTEXT, job)


def _image_errors(ctx: ErrorContext, job: _ImageJob) -> dict:
    """Errors of every kept estimate of one image against every GT instance of its object."""
    ds = ctx.dataset
    ann = ds.annotations(job.scene_id, job.im_id)
    if ann.gt_infos is None:
        raise CvamInputError(ds.root, f"scene {job.scene_id} scene_gt_info.json", "missing: visib_fract is needed")
    gt_obj_ids = [int(g.obj_id) for g in ann.gts]
    gt_visib = [float(i.visib_fract) for i in ann.gt_infos]
    K = np.asarray(ann.camera.K, dtype=np.float64)
    out: dict[str, Any] = {
        "scene_id": job.scene_id,
        "im_id": job.im_id,
        "gt_obj_ids": gt_obj_ids,
        "gt_visib": gt_visib,
        "gt_t": [np.asarray(g.t_m2c, dtype=np.float64).reshape(3) for g in ann.gts],
        "gt_R": [np.asarray(g.R_m2c, dtype=np.float64).reshape(3, 3) for g in ann.gts],
        "K": K,
        "groups": [],
    }
    depth_test = None
    for group in job.groups:
        gt_idx = [g for g, o in enumerate(gt_obj_ids) if o == group.obj_id]
        E, G = len(group.est_index), len(gt_idx)
        vsd = np.ones((E, G, len(pe.VSD_TAUS)))
        mssd = np.full((E, G), np.inf)
        mspd = np.full((E, G), np.inf)
        if E and G:
            pts, R_syms, t_syms, diameter = ctx.object(group.obj_id)
            if depth_test is None:
                depth_path = ds.depth_path(job.scene_id, job.im_id)
                if depth_path is None or not os.path.exists(depth_path):
                    raise CvamInputError(depth_path, "depth", "test depth image missing: VSD needs it")
                depth_test = read_depth(depth_path, ann.camera.depth_scale).astype(np.float32)
            gt_depth_cache: dict[int, np.ndarray] = {}
            for j, g in enumerate(gt_idx):
                R_g = np.asarray(ann.gts[g].R_m2c, dtype=np.float64)
                t_g = np.asarray(ann.gts[g].t_m2c, dtype=np.float64).reshape(3)
                for i in range(E):
                    R_e, t_e = group.R[i], group.t[i]
                    if not (np.all(np.isfinite(R_e)) and np.all(np.isfinite(t_e))):
                        continue  # never correct: VSD 1, MSSD/MSPD inf
                    if pe.sphere_projections_overlap(0.5 * diameter, t_e, t_g):
                        if g not in gt_depth_cache:
                            h, w = depth_test.shape
                            gt_depth_cache[g] = render_depth(ctx.render_model(group.obj_id), R_g, t_g, K, w, h)
                        vsd[i, j] = pe.vsd(
                            R_e, t_e, R_g, t_g, depth_test, K, ctx.vsd_delta, pe.VSD_TAUS, diameter,
                            ctx.render_model(group.obj_id), depth_gt=gt_depth_cache[g],
                        )
                    if pe.spheres_overlap(diameter, t_e, t_g):
                        mssd[i, j] = pe.mssd(R_e, t_e, R_g, t_g, pts, R_syms, t_syms)
                    mspd[i, j] = pe.mspd(R_e, t_e, R_g, t_g, K, pts, R_syms, t_syms)
        out["groups"].append({"gt_idx": gt_idx, "vsd": vsd, "mssd": mssd, "mspd": mspd})
    return out


# ----------------------------------------------------------------------------------------------------------
# Inputs.

def validate_estimates(
    dataset, estimates: Sequence[PoseEstimate], path: str | os.PathLike | None = None,
    line_numbers: Sequence[int] | None = None,
) -> None:
    """Reject estimates the dataset cannot evaluate: unknown obj_id, an image not in the split, a non-finite
    score, or different ``time`` values within one image (as the toolkit's timing check, 1 ms tolerance).

    Raises CvamInputError naming ``path`` and the line (``line_numbers[i]``, else the 1-based data row).
    """
    obj_ids = set(int(o) for o in dataset.obj_ids)
    images = set((int(s), int(i)) for s, i in dataset.images())
    times: dict[tuple[int, int], tuple[float, int]] = {}

    def where(i: int) -> str:
        return f"line {line_numbers[i]}" if line_numbers is not None else f"row {i + 1}"

    for i, est in enumerate(estimates):
        if int(est.obj_id) not in obj_ids:
            raise CvamInputError(path, where(i), f"obj_id {est.obj_id} is not an object of the dataset {sorted(obj_ids)}")
        key = (int(est.scene_id), int(est.im_id))
        if key not in images:
            raise CvamInputError(path, where(i), f"scene {key[0]} image {key[1]} is not in split '{dataset.split}'")
        if not math.isfinite(float(est.score)):
            raise CvamInputError(path, where(i), f"score {est.score} is not finite")
        if key in times and abs(times[key][0] - float(est.time)) > 0.001:
            raise CvamInputError(
                path, where(i),
                f"time {est.time} differs from {times[key][0]} ({where(times[key][1])}) for the same image; "
                "BOP19 needs one time per image",
            )
        times.setdefault(key, (float(est.time), i))


def _organize_targets(targets: Sequence[TestTarget]) -> dict[tuple[int, int], dict[int, int]]:
    """(scene, image) -> {obj_id: inst_count}, in file order; a repeated target replaces the earlier one."""
    org: dict[tuple[int, int], dict[int, int]] = {}
    for tg in targets:
        org.setdefault((int(tg.scene_id), int(tg.im_id)), {})[int(tg.obj_id)] = int(tg.inst_count)
    return org


def _build_jobs(targets_org, estimates: Sequence[PoseEstimate]) -> tuple[list[_ImageJob], int]:
    by_key: dict[tuple[int, int, int], list[int]] = {}
    for i, est in enumerate(estimates):
        by_key.setdefault((int(est.scene_id), int(est.im_id), int(est.obj_id)), []).append(i)
    jobs, n_kept = [], 0
    for (scene_id, im_id), objs in targets_org.items():
        groups = []
        for obj_id, inst_count in objs.items():
            idx = by_key.get((scene_id, im_id, obj_id), [])
            idx = sorted(idx, key=lambda i: float(estimates[i].score), reverse=True)[: max(inst_count, 0)]
            n_kept += len(idx)
            groups.append(
                _Group(
                    obj_id=obj_id,
                    inst_count=inst_count,
                    est_index=np.array(idx, dtype=np.int64),
                    score=np.array([float(estimates[i].score) for i in idx], dtype=np.float64),
                    R=np.array([np.asarray(estimates[i].R_m2c, dtype=np.float64).reshape(3, 3) for i in idx]).reshape(-1, 3, 3),
                    t=np.array([np.asarray(estimates[i].t_m2c, dtype=np.float64).reshape(3) for i in idx]).reshape(-1, 3),
                )
            )
        jobs.append(_ImageJob(scene_id, im_id, groups))
    return jobs, n_kept


# ----------------------------------------------------------------------------------------------------------
# Matching and scores.

def _settings_errors(group_err: dict, diameter: float, width: int) -> np.ndarray:
    """Normalised errors (N_VSD + N_MSSD + N_MSPD, E, G) in the order of :func:`_thresholds`."""
    vsd, mssd, mspd = group_err["vsd"], group_err["mssd"], group_err["mspd"]
    E, G = mssd.shape
    v = np.transpose(vsd, (2, 0, 1))  # (taus, E, G)
    v = np.repeat(v, len(pe.VSD_THRESHOLDS), axis=0)  # tau-major: tau_0 x all thresholds, tau_1 x ...
    m = np.broadcast_to(mssd / diameter, (N_MSSD, E, G))
    p = np.broadcast_to((640.0 / width) * mspd, (N_MSPD, E, G))
    return np.concatenate([v, m, p], axis=0)


def _thresholds() -> np.ndarray:
    vsd_th = np.tile(np.array(pe.VSD_THRESHOLDS), len(pe.VSD_TAUS))
    return np.concatenate([vsd_th, pe.MSSD_THRESHOLDS, pe.MSPD_THRESHOLDS]).astype(np.float64)


def _ar_from_recalls(recalls: np.ndarray) -> dict[str, float]:
    ar_vsd = float(np.mean(recalls[:N_VSD]))
    ar_mssd = float(np.mean(recalls[N_VSD:N_VSD + N_MSSD]))
    ar_mspd = float(np.mean(recalls[N_VSD + N_MSSD:]))
    return {"AR": (ar_vsd + ar_mssd + ar_mspd) / 3.0, "AR_VSD": ar_vsd, "AR_MSSD": ar_mssd, "AR_MSPD": ar_mspd}


def _none_if_not_finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _target_record(ctx: ErrorContext, job: _ImageJob, res: dict, group: _Group, gerr: dict, j: int, e: int) -> dict:
    """The record of valid GT ``gerr["gt_idx"][j]``: its pose and, if estimate ``e`` >= 0 is assigned to it
    (greedy on MSPD without threshold), that estimate's errors."""
    g = gerr["gt_idx"][j]
    K, t_gt = res["K"], res["gt_t"][g]
    rec = {
        "scene_id": job.scene_id, "im_id": job.im_id, "obj_id": group.obj_id, "gt_idx": int(g),
        "visib_fract": float(res["gt_visib"][g]), "counted": True,
        "est_index": None, "score": None, "vsd": None, "mssd": None, "mspd": None,
        "t_gt": [float(x) for x in t_gt], "t_est": None, "centre_gt": project_centre(K, t_gt), "centre_est": None,
    }
    if e < 0:
        return rec
    t_e = group.t[e]
    mssd_val = float(gerr["mssd"][e, j])
    if not math.isfinite(mssd_val) and np.all(np.isfinite(t_e)) and np.all(np.isfinite(group.R[e])):
        # The toolkit's shortcut said "inf"; the record keeps the real (>= diameter) distance.
        pts, R_syms, t_syms, _ = ctx.object(group.obj_id)
        mssd_val = pe.mssd(group.R[e], t_e, res["gt_R"][g], t_gt, pts, R_syms, t_syms)
    rec.update(
        est_index=int(group.est_index[e]), score=float(group.score[e]),
        vsd=[float(x) for x in gerr["vsd"][e, j]], mssd=_none_if_not_finite(mssd_val),
        mspd=_none_if_not_finite(float(gerr["mspd"][e, j])),
        t_est=[float(x) for x in t_e], centre_est=project_centre(K, t_e),
    )
    return rec


def evaluate_bop19(
    dataset,
    estimates: Sequence[PoseEstimate],
    protocol: str = "bop",
    workers: int | None = None,
    progress: bool = True,
    *,
    targets: Sequence[TestTarget] | None = None,
    targets_filename: str = "test_targets_bop19.json",
    vsd_delta: float | None = None,
    max_sym_disc_step: float = 0.01,
    detections: Sequence[Detection] | None = None,
) -> dict:
    """Evaluate pose estimates on a BOP dataset split as ``eval_bop19_pose.py`` does (or the paper's way).

    ``dataset`` is a :class:`cvampose.bop.dataset.BopDataset`; ``targets`` (default: the dataset's targets
    file) lists what to estimate. Returns ``AR, AR_VSD, AR_MSSD, AR_MSPD``, ``per_object`` (obj_id -> the same
    four), ``n_targets``, ``n_estimates`` (evaluated, i.e. kept), ``n_estimates_total``, ``protocol``,
    ``recalls`` (per setting) and ``targets``: one record per target instance with the estimate attached by
    greedy matching on MSPD without threshold and its errors (``vsd`` list over tau, ``mssd`` mm, ``mspd``
    px; null without estimate). Work is spread over ``workers`` processes (default min(cpu, 4)).
    The dataset's conventions give the VSD δ (``vsd_delta`` overrides it; ITODD 5 mm, else 15 mm), the image
    width the MSPD thresholds scale with, and the models (``models_eval/``) and diameters
    (``models_eval/models_info.json``). ``detections`` (BOP'22 records) are used by the paper protocol only.
    """
    if vsd_delta is None:
        vsd_delta = float(getattr(dataset, "vsd_delta", pe.VSD_DELTA))
    if protocol not in PROTOCOLS:
        raise CvamInputError(None, "protocol", f"unknown protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    if targets is None:
        targets = dataset.test_targets(targets_filename)
    if not len(targets):
        raise CvamInputError(None, "targets", "the targets list is empty: there is nothing to score (an AR over "
                             "zero targets is no score)")
    require_ground_truth(dataset, {int(t.scene_id) for t in targets}, visibility=protocol == "bop")
    if protocol == "paper":
        return evaluate_paper(dataset, estimates, targets, detections, vsd_delta=vsd_delta,
                              max_sym_disc_step=max_sym_disc_step, progress=progress)
    targets_org = _organize_targets(targets)
    jobs, n_kept = _build_jobs(targets_org, estimates)
    if workers is None:
        workers = min(os.cpu_count() or 1, 4)
    workers = max(1, min(int(workers), len(jobs) or 1))
    results = _run_jobs(dataset, jobs, workers, progress, vsd_delta, max_sym_disc_step)

    width = int(dataset.image_size[0])
    thresholds = _thresholds()
    diameters = {int(k): float(v.diameter) for k, v in dataset.eval_models_info.items()}
    obj_tp: dict[int, np.ndarray] = {}
    obj_n: dict[int, int] = {}
    records: list[dict] = []
    rec_ctx = ErrorContext(dataset, vsd_delta, max_sym_disc_step)
    for job, res in zip(jobs, results):
        inst_counts = {g.obj_id: g.inst_count for g in job.groups}
        valid = valid_gt_mask(res["gt_obj_ids"], res["gt_visib"], inst_counts)
        for group, gerr in zip(job.groups, res["groups"]):
            gt_idx = gerr["gt_idx"]
            g_valid = valid[gt_idx] if gt_idx else np.zeros(0, dtype=bool)
            n_valid = int(g_valid.sum())
            if n_valid == 0:
                continue
            tp = obj_tp.setdefault(group.obj_id, np.zeros(len(thresholds)))
            obj_n[group.obj_id] = obj_n.get(group.obj_id, 0) + n_valid
            assigned = np.full(len(gt_idx), -1)
            if len(group.est_index) > 0:
                errs = _settings_errors(gerr, diameters[group.obj_id], width)
                gt_est = greedy_match(errs, thresholds, group.score, g_valid)
                tp += (gt_est[:, g_valid] >= 0).sum(axis=1)
                assigned = assign_unthresholded(gerr["mspd"], group.score, g_valid)
            records += [_target_record(rec_ctx, job, res, group, gerr, j, int(assigned[j]))
                        for j in range(len(gt_idx)) if g_valid[j]]

    if not obj_n:
        raise CvamInputError(None, "targets", f"none of the {len(targets)} targets has a GT instance in the split's "
                             "annotations: there is nothing to score (an AR over zero targets is no score)")
    return _bop_result(obj_tp, obj_n, records, n_kept, len(estimates), protocol, vsd_delta, width,
                       max_sym_disc_step)


def require_ground_truth(dataset, scene_ids, visibility: bool = True) -> None:
    """Refuse, before any work, to evaluate scenes whose ``scene_gt.json`` (and, with ``visibility``,
    ``scene_gt_info.json``) is not there (a BOP-challenge test split hides its GT): one CvamInputError naming
    the first missing file."""
    for scene_id in sorted(scene_ids):
        needed = [(layout.scene_gt_path(dataset.root, dataset.split, scene_id), "the GT poses")]
        if visibility:
            needed.append((layout.scene_gt_info_path(dataset.root, dataset.split, scene_id), "the GT visibilities"))
        for path, what in needed:
            if not path.is_file():
                dataset.scene_cameras(scene_id)  # an unknown scene is named as such
                raise CvamInputError(path, None, f"not there: evaluating needs {what} of the split (a test split "
                                     "with its GT hidden, as in the BOP challenge, is scored by the BOP server)")


def _bop_result(obj_tp: dict, obj_n: dict, records: list[dict], n_kept: int, n_total: int, protocol: str,
                vsd_delta: float, width: int, max_sym_disc_step: float) -> dict:
    """The result dict of :func:`evaluate_bop19` from the true positives and target counts per object."""
    thresholds = _thresholds()
    n_targets = int(sum(obj_n.values()))
    per_object = {}
    for obj_id in sorted(obj_n):
        if obj_n[obj_id] > 0:
            per_object[obj_id] = _ar_from_recalls(obj_tp[obj_id] / obj_n[obj_id])
            per_object[obj_id]["n_targets"] = obj_n[obj_id]
    total_tp = sum(obj_tp.values()) if obj_tp else np.zeros(len(thresholds))
    recalls = total_tp / n_targets if n_targets else np.zeros(len(thresholds))
    scores = _ar_from_recalls(np.asarray(recalls, dtype=np.float64))
    return {
        **scores,
        "per_object": per_object,
        "n_targets": n_targets,
        "n_estimates": int(n_kept),
        "n_estimates_total": n_total,
        "protocol": protocol,
        "recalls": {
            "vsd": np.asarray(recalls[:N_VSD]).reshape(len(pe.VSD_TAUS), len(pe.VSD_THRESHOLDS)).tolist(),
            "mssd": np.asarray(recalls[N_VSD:N_VSD + N_MSSD]).tolist(),
            "mspd": np.asarray(recalls[N_VSD + N_MSSD:]).tolist(),
        },
        "settings": {
            "vsd_delta": vsd_delta, "vsd_taus": list(pe.VSD_TAUS), "vsd_thresholds": list(pe.VSD_THRESHOLDS),
            "mssd_thresholds": list(pe.MSSD_THRESHOLDS), "mspd_thresholds_px_at_640": list(pe.MSPD_THRESHOLDS),
            "image_width": width, "max_sym_disc_step": max_sym_disc_step,
        },
        "targets": records,
    }


def _run_jobs(dataset, jobs: list[_ImageJob], workers: int, progress: bool, vsd_delta: float, step: float) -> list[dict]:
    bar = dict(total=len(jobs), desc="evaluate", unit="img", disable=not progress, dynamic_ncols=True)
    if workers <= 1:
        ctx = ErrorContext(dataset, vsd_delta, step)
        return [_image_errors(ctx, job) for job in tqdm(jobs, **bar)]
    chunk = max(1, min(8, len(jobs) // (4 * workers)))
    init_args = (str(dataset.root), str(dataset.split), dataset.name, vsd_delta, step)
    with WorkerPool(workers, _init_worker, init_args) as pool:  # the first worker error stops every worker
        return list(tqdm(pool.imap(_worker_run, jobs, chunksize=chunk), **bar))


def format_table(result: dict) -> str:
    """A plain-text table: one row per object and the mean (AR_VSD, AR_MSSD, AR_MSPD, AR, targets)."""
    head = f"{'object':>8} {'AR_VSD':>7} {'AR_MSSD':>7} {'AR_MSPD':>7} {'AR':>7} {'targets':>8}"
    lines = [head, "-" * len(head)]
    for obj_id, s in sorted(result["per_object"].items(), key=lambda kv: int(kv[0])):
        lines.append(
            f"{int(obj_id):>8d} {s['AR_VSD']:7.4f} {s['AR_MSSD']:7.4f} {s['AR_MSPD']:7.4f} {s['AR']:7.4f} "
            f"{s.get('n_targets', 0):>8d}"
        )
    lines.append("-" * len(head))
    lines.append(
        f"{'mean':>8} {result['AR_VSD']:7.4f} {result['AR_MSSD']:7.4f} {result['AR_MSPD']:7.4f} {result['AR']:7.4f} "
        f"{result['n_targets']:>8d}"
    )
    note = (
        "protocol: bop (BOP toolkit: misses count, recall pooled over all targets)"
        if result["protocol"] == "bop"
        else "protocol: paper (the authors' scripts: targets with a detection scoring > 0.9, VSD on the ten "
        "diagonal settings, recall per object, then over objects)"
    )
    lines.append(f"{result['n_estimates']} estimates evaluated; {note}")
    return "\n".join(lines)
