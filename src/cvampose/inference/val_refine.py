"""What the refinement buys on the validation crops: AR_MSSD / AR_MSPD of the unrefined, the verified and the
refined poses of a seeded subset of the store's val rows (held-out crops of the training split, whose GT
pose, box and K the store keeps).

Per row, as :class:`cvampose.inference.predict.Predictor` does for a detection: the run's mean code of the
crop (``RUN/latents/val``), the heads' (or the LUT's) pose from it, the candidates of
:meth:`cvampose.inference.refining.Refinement.candidates`, then against the row's image (the source split of
the store, e.g. ``train_pbr``) with the dataset's ``models/``: the first candidate as it is (``unrefined``:
the heads' or the LUT's pose), :meth:`cvampose.refine.refiner.Refiner.refine` with ``verify_only``
(``verified``) and without (``refined``). Scores as the heads' val score (:func:`cvampose.eval.val_score.pose_ar`:
one estimate per crop, BOP thresholds). The rows are grouped by image, an image a task, over ``workers``
processes; the poses do not depend on the worker count, only the seconds do.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
from tqdm import tqdm

from cvampose.bop.dataset import BopDataset
from cvampose.data.store import CropStore
from cvampose.errors import CvamInputError
from cvampose.refine.config import RefineSettings
from cvampose.refine.pool import ImageJob, map_images
from cvampose.refine.refiner import Refiner, RefineResult
from cvampose.run.folder import Run
from cvampose.settings import settings_dict

log = logging.getLogger(__name__)

CHUNK = 256  # rows through the heads and the candidates at a time (as the Predictor's PREDICT_CHUNK)



def val_rows(run: Any, rows: int = 300, seed: int = 0) -> dict[str, Any]:
    """A seeded subset of the run's val rows with a full GT pose (at most ``rows``; all of them where the split
    has fewer), in store order: ``store_rows`` (N,) row numbers of ``STORE/val``, ``mu`` (N, n) float32 their
    mean codes (``RUN/latents/val``), the store's columns ``obj_id, scene_id, im_id, bbox, K, R, t`` of those
    rows, ``split`` the dataset split the rows were cut from and ``dataset`` the folder the store records."""
    if isinstance(rows, bool) or not isinstance(rows, (int, np.integer)) or rows < 1:
        raise CvamInputError(None, "rows", f"expected a positive integer, got {rows!r:.40}")
    run = Run.open(run)
    store = CropStore(run.store_root() / "val")
    lat = run.load_latents("val")
    index = lat["index"].long().numpy()
    meta = store.meta
    n_store = len(meta["obj_id"])
    if index.size and index.max() >= n_store:
        raise CvamInputError(run.latents_path("val"), "index", f"points outside the store's val split ({n_store} rows)")
    objects = set(run.config.objects)
    R, t = meta["R"][index].astype(np.float64), meta["t"][index].astype(np.float64)
    bbox, K = meta["bbox"][index].astype(np.float64), meta["K"][index].astype(np.float64)
    ok = (np.isfinite(R).all((1, 2)) & np.isfinite(t).all(1) & np.isfinite(bbox).all(1) & np.isfinite(K).all((1, 2))
          & np.isin(meta["obj_id"][index], sorted(objects)))
    usable = np.nonzero(ok)[0]
    usable = usable[np.argsort(index[usable], kind="stable")]  # store order, whatever the latents' order
    if not len(usable):
        raise CvamInputError(store.path, "meta.npz", "no val row with a ground-truth pose of the run's objects")
    rng = np.random.default_rng(seed)
    pick = usable[np.sort(rng.choice(len(usable), size=min(int(rows), len(usable)), replace=False))]
    rows_ = index[pick]
    source = store.manifest.get("source") or {}
    return {
        "store_rows": rows_, "mu": lat["mu"].float().numpy()[pick],
        "obj_id": meta["obj_id"][rows_].astype(np.int64), "scene_id": meta["scene_id"][rows_].astype(np.int64),
        "im_id": meta["im_id"][rows_].astype(np.int64), "bbox": bbox[pick], "K": K[pick], "R": R[pick], "t": t[pick],
        "split": str(source.get("split") or "train_pbr"), "dataset": source.get("dataset"),
    }


def candidate_poses(predictor: Any, rows: dict[str, Any], image_wh: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, list]:
    """The predictor's own poses (R (N, 3, 3), t (N, 3) mm) of the rows' codes and each row's candidates, as
    :meth:`Predictor.predict` makes them for a detection with that code, box and K."""
    import torch  # local: the workers import this module for their job and never need torch

    R_out, t_out, cands = [], [], []
    obj_ids = rows["obj_id"]
    labels = np.asarray([predictor.label_of[int(o)] for o in obj_ids], np.int64)
    with torch.inference_mode():
        for s in range(0, len(obj_ids), CHUNK):
            sl = slice(s, s + CHUNK)
            mu = torch.as_tensor(rows["mu"][sl], device=predictor.device).float()
            R, t = predictor._poses_from_codes(mu, labels[sl], obj_ids[sl], rows["bbox"][sl], rows["K"][sl], image_wh)
            R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
            cands += predictor.refinement.candidates(predictor, mu, labels[sl], obj_ids[sl], rows["bbox"][sl],
                                                     rows["K"][sl], R, t)
            R_out.append(R)
            t_out.append(t)
    return np.concatenate(R_out), np.concatenate(t_out), cands


def image_jobs(rows: dict[str, Any], candidates: Sequence[list], rgb_path: Any) -> tuple[list[ImageJob], list[list[int]]]:
    """The rows that have candidates grouped by image (and K), in the order of their first row: the jobs and,
    per job, its rows. ``rgb_path(scene_id, im_id)`` gives an image's file."""
    groups: dict[tuple, list[int]] = {}
    for i in range(len(rows["obj_id"])):
        if candidates[i]:
            key = (int(rows["scene_id"][i]), int(rows["im_id"][i]), rows["K"][i].tobytes())
            groups.setdefault(key, []).append(i)
    jobs, members = [], []
    for (scene, im, _), idx in groups.items():
        jobs.append(ImageJob(str(rgb_path(scene, im)), rows["K"][idx[0]],
                             [(rows["bbox"][i], int(rows["obj_id"][i]), candidates[i]) for i in idx]))
        members.append(idx)
    return jobs, members


def _verify_and_refine(refiner: Refiner, rgb: np.ndarray, K: np.ndarray, bbox: np.ndarray, obj_id: int,
                       candidates: list) -> tuple[RefineResult, RefineResult]:
    """One detection's verification alone and its full refinement."""
    return (refiner.refine(rgb, K, bbox, obj_id, candidates, verify_only=True),
            refiner.refine(rgb, K, bbox, obj_id, candidates))


def verify_and_refine(jobs: Sequence[ImageJob], model_paths: dict, settings: RefineSettings,
                      workers: int = 1) -> Iterator[list[tuple[RefineResult, RefineResult]]]:
    """Per job, in order, (verified, refined) :class:`RefineResult` of each detection, over ``workers``
    processes (one: in this process)."""
    return map_images(jobs, model_paths, settings, _verify_and_refine, workers)


def _ar(score: dict) -> dict[str, float]:
    return {"AR_MSSD": score["AR_MSSD"], "AR_MSPD": score["AR_MSPD"], "AR": score["AR_MSSD_MSPD"]}


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else math.nan


def refinement_val_scores(run: Any, dataset_root: str | Path, method: str = "cvam",
                          settings: RefineSettings | None = None, rows: int = 300, seed: int = 0, workers: int = 1,
                          progress: bool = False, heads: str = "heads", device: str | None = "cpu",
                          poses_out: dict | None = None) -> dict[str, Any]:
    """AR_MSSD, AR_MSPD and their mean (``AR``) of the ``unrefined``, ``verified`` and ``refined`` poses of
    :func:`val_rows` ``(run, rows, seed)`` for ``method`` (``cvam``: the heads, ``lut``: the LUT), with the
    refinement ``settings`` (default: the run's recipe's), the images of ``dataset_root`` (the dataset the
    store was cut from) and its ``models/``; ``seconds_per_detection`` and ``renders_per_detection`` of the
    verification alone and of the whole refinement, ``candidates_per_detection``, ``sources`` (the candidate
    each refined pose started from), ``skipped`` (refinements that kept the first candidate, by reason) and
    ``no_candidates`` (rows without any: their poses stay the unrefined ones). JSON-ready.

    ``poses_out`` (a dict) receives ``store_rows`` and the (R, t) arrays of ``unrefined``, ``verified`` and
    ``refined``."""
    # local: torch loads in the parent only (the workers import this module for their job function)
    from cvampose.eval.val_score import load_geometry, pose_ar
    from cvampose.inference.predict import Predictor

    if method not in ("cvam", "lut"):
        raise CvamInputError(None, "method", f"must be 'cvam' or 'lut', not {method!r}")
    picked = val_rows(run, rows, seed)
    dataset_root = Path(dataset_root)
    if picked["dataset"] and Path(picked["dataset"]).resolve() != dataset_root.resolve():
        log.warning("the store was cut from %s, not %s: the val rows index that dataset's %s images",
                    picked["dataset"], dataset_root, picked["split"])
    dataset = BopDataset(dataset_root, split=picked["split"])
    predictor = Predictor.from_run(run, device=device, heads=heads, method=method, refine=settings,
                                   models=dataset_root / "models")
    settings = predictor.refinement.settings
    model_paths = predictor.refinement.model_paths
    missing = sorted(set(picked["obj_id"].tolist()) - set(model_paths))
    if missing:
        raise CvamInputError(dataset_root / "models", None, f"no model of objects {missing}: the refinement needs them")
    R0, t0, cands = candidate_poses(predictor, picked, dataset.image_size)
    jobs, members = image_jobs(picked, cands, dataset.rgb_path)
    n = len(R0)
    R_v, t_v, R_r, t_r = R0.copy(), t0.copy(), R0.copy(), t0.copy()
    secs_v, secs_r, rend_v, rend_r = [], [], [], []
    sources, skipped = Counter(), Counter()
    bar = tqdm(total=sum(len(m) for m in members), desc=f"refine val ({method})", unit="det", disable=not progress)
    for idx, results in zip(members, verify_and_refine(jobs, model_paths, settings, workers)):
        for i, (ver, ref) in zip(idx, results):
            R_v[i], t_v[i], R_r[i], t_r[i] = ver.R, ver.t, ref.R, ref.t
            secs_v.append(ver.seconds)
            secs_r.append(ref.seconds)
            rend_v.append(ver.renders)
            rend_r.append(ref.renders)
            sources[ref.source] += 1
            if ref.skipped:
                skipped[ref.skipped] += 1
        bar.update(len(idx))
    bar.close()
    geometry, width = load_geometry(dataset_root, sorted(set(picked["obj_id"].tolist())))
    gt = (picked["R"], picked["t"], picked["K"], picked["obj_id"], geometry, width)
    poses = {"unrefined": (R0, t0), "verified": (R_v, t_v), "refined": (R_r, t_r)}
    if poses_out is not None:
        poses_out.update(poses, store_rows=picked["store_rows"])
    out: dict[str, Any] = {"rows": n, "method": method, "seed": seed, "images": len(jobs),
                           "split": picked["split"], "settings": settings_dict(settings)}
    for name, (R, t) in poses.items():
        out[name] = _ar(pose_ar(R, t, gt[0], gt[1], gt[2], gt[3], gt[4], gt[5]))
    out["seconds_per_detection"] = {"verify": _mean(secs_v), "refine": _mean(secs_r)}
    out["renders_per_detection"] = {"verify": _mean(rend_v), "refine": _mean(rend_r)}
    out["candidates_per_detection"] = _mean([len(c) for c in cands])
    out["sources"] = dict(sorted(sources.items()))
    out["skipped"] = dict(sorted(skipped.items()))
    out["no_candidates"] = int(sum(1 for c in cands if not c))
    return out


__all__ = ["refinement_val_scores", "val_rows", "candidate_poses", "image_jobs", "verify_and_refine"]
