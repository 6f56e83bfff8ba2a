"""``cvampose preprocess``: BOP dataset -> packed crop store (train/val from GT, test from detections).

The parent process plans every crop from the annotations first (so N is known and the arrays are
preallocated), then a fork Pool of workers, one task per image, reads the image once, cuts each crop,
renders its clean target (``render_object_view``, one RenderModel per object per worker) and writes both
straight into the store's memmaps. The parent assembles the meta table and writes the manifest last.

A killed run leaves no manifest; the next run of the same split restarts it from scratch (no resume).
A rerun with identical settings over a complete store is skipped (``overwrite=True`` forces a rebuild).
"""

from __future__ import annotations

import hashlib
import logging
import os
import sys
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from cvampose.bop.dataset import BopDataset
from cvampose.bop.detections import read_detections
from cvampose.bop.images import check_image_size, read_rgb
from cvampose.data.config import PreprocessConfig
from cvampose.data.crop import CropError, check_box, context_box, context_size, crop_and_resize
from cvampose.data.store import CropStore, StoreWriter, clear_split, empty_meta, open_slots, read_manifest, store_lock
from cvampose.errors import CvamInputError
from cvampose.fileio import write_json
from cvampose.render.object_view import render_target_view
from cvampose.render.raycast import RenderModel
from cvampose.version import __version__
from cvampose.workers import WorkerPool

TRAIN, VAL, TEST = "train", "val", "test"
log = logging.getLogger(__name__)


@dataclass
class _Plan:
    """All crops of one or more store splits, planned before any image is read."""

    splits: list[str]
    rows: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # split -> meta columns
    tasks: list[tuple] = field(default_factory=list)  # (scene_id, im_id, rgb_path, items)
    skipped: Counter = field(default_factory=Counter)
    ignored: Counter = field(default_factory=Counter)

    def box_usable(self, bbox_xywh, image_wh: tuple[int, int]) -> bool:
        """Whether a box can be cropped; if not, count it under its reason in ``skipped``."""
        try:
            check_box(bbox_xywh, image_wh)
        except CropError as exc:
            self.skipped[exc.reason] += 1
            return False
        return True


# --------------------------------------------------------------------------------------------------
# public entry points
# --------------------------------------------------------------------------------------------------


def preprocess_gt(dataset_root: str | os.PathLike, split: str, out: str | os.PathLike, **kwargs: Any) -> dict[str, dict]:
    """Crop every GT instance (visib_fract >= visib_min) of ``split`` into ``OUT/train`` and ``OUT/val``,
    holding the store's lock (keyword arguments: ``objects, config, workers, progress, overwrite``).

    Returns ``{"train": manifest, "val": manifest}``. Boxes are ``bbox_visib``; targets are clean renders.
    """
    with store_lock(out):
        return _preprocess_gt(dataset_root, split, out, **kwargs)


def preprocess_test(dataset_root: str | os.PathLike, split: str, detections: str | os.PathLike,
                    out: str | os.PathLike, **kwargs: Any) -> dict:
    """Crop, for every target of ``test_targets_bop19.json``, that object's best detections into
    ``OUT/test`` (see :func:`_preprocess_test`), holding the store's lock. Returns the manifest."""
    with store_lock(out):
        return _preprocess_test(dataset_root, split, detections, out, **kwargs)


def _preprocess_gt(
    dataset_root: str | os.PathLike,
    split: str,
    out: str | os.PathLike,
    objects: list[int] | None = None,
    config: PreprocessConfig | None = None,
    workers: int | None = None,
    progress: bool = True,
    overwrite: bool = False,
    dataset_name: str | None = None,
) -> dict[str, dict]:
    """Crop every GT instance (visib_fract >= visib_min) of ``split`` into ``OUT/train`` and ``OUT/val``.

    Returns ``{"train": manifest, "val": manifest}``. Boxes are ``bbox_visib``; targets are clean renders.
    ``split`` and ``dataset_name`` resolve as in :class:`~cvampose.bop.dataset.BopDataset` (grey images become
    three channels; K per image from ``scene_camera.json``).
    """
    config = config or PreprocessConfig()
    config.validate()
    dataset = BopDataset(dataset_root, split=split, dataset_name=dataset_name)
    split = dataset.split
    objects = _select_objects(dataset, objects)
    out = Path(out)
    settings = _settings(dataset, split, objects, config, extra={})
    if not overwrite:
        done = {s: read_manifest(out / s) for s in (TRAIN, VAL)}
        if all(m is not None and m.get("settings") == settings for m in done.values()):
            _say(progress, f"preprocess: {out} train/val already complete with these settings, skipped")
            return done  # type: ignore[return-value]
    for s in (TRAIN, VAL):
        clear_split(out / s)

    plan = _plan_gt(dataset, objects, config)
    base = _manifest_base(dataset, split, objects, config, settings, __version__)
    results = _execute(plan, dataset, out, config, workers, progress, with_targets=config.clean_targets)
    manifests = {}
    for s in (TRAIN, VAL):
        rows, keep, failed, writer = results[s]
        per_object = Counter(int(o) for o in rows["obj_id"][keep])
        skipped = dict(plan.skipped + failed)
        manifest = dict(base, split=s, per_object={str(o): per_object.get(o, 0) for o in objects},
                        skipped=skipped, ignored=dict(plan.ignored), context=_split_context(config, s))
        writer.finalize(rows, manifest, keep)
        manifests[s] = read_manifest(out / s)
    return manifests


def _preprocess_test(
    dataset_root: str | os.PathLike,
    split: str,
    detections: str | os.PathLike,
    out: str | os.PathLike,
    objects: list[int] | None = None,
    config: PreprocessConfig | None = None,
    workers: int | None = None,
    progress: bool = True,
    overwrite: bool = False,
    dataset_name: str | None = None,
) -> dict:
    """Crop, for every target of ``test_targets_bop19.json``, that object's best detections (up to
    ``inst_count``, score >= score_min) into ``OUT/test``; targets without one are misses
    (``misses.json``). Returns the manifest."""
    config = config or PreprocessConfig()
    config.validate()
    dataset = BopDataset(dataset_root, split=split, dataset_name=dataset_name)
    split = dataset.split
    out = Path(out)
    objects = _select_objects(dataset, objects if objects else _train_objects(out))
    detections = Path(detections)
    # Test crops have no clean targets: their settings do not depend on the target options of a recipe.
    settings = _settings(dataset, split, objects, config,
                         extra={"detections": str(detections.resolve()), "detections_sha1": _sha1(detections)})
    settings.update(target_view=None, target_supersample=None)
    if not overwrite:
        done = read_manifest(out / TEST)
        if done is not None and done.get("settings") == settings:
            _say(progress, f"preprocess: {out / TEST} already complete with these settings, skipped")
            return done
    clear_split(out / TEST)

    dets = read_detections(detections)
    plan, misses, n_targets, n_instances = _plan_test(dataset, objects, config, dets, detections, progress)
    base = _manifest_base(dataset, split, objects, config, settings, __version__)
    base.update(target_supersample=None, target_view=None)  # test crops have no targets
    results = _execute(plan, dataset, out, config, workers, progress, with_targets=False)
    rows, keep, failed, writer = results[TEST]
    # A target whose every planned crop failed in the worker becomes a miss as well.
    misses = _late_misses(misses, rows, keep, failed)
    per_object = Counter(int(o) for o in rows["obj_id"][keep])
    manifest = dict(
        base,
        split=TEST,
        per_object={str(o): per_object.get(o, 0) for o in objects},
        skipped=dict(plan.skipped + failed),
        ignored=dict(plan.ignored),
        misses=len(misses),
        missing_instances=int(sum(m["missing_instances"] for m in misses)),
        targets=n_targets,
        target_instances=n_instances,
        detections=str(detections),
    )
    write_json(out / TEST / "misses.json", misses)  # before the manifest: the manifest is last
    writer.finalize(rows, manifest, keep)
    return read_manifest(out / TEST)  # type: ignore[return-value]


# --------------------------------------------------------------------------------------------------
# planning
# --------------------------------------------------------------------------------------------------


def _train_objects(store_root: Path) -> list[int] | None:
    """The objects of a finished train split in the same store (the label space the test crops must use)."""
    if not (store_root / TRAIN / "manifest.json").is_file():
        return None
    return list(CropStore(store_root / TRAIN).objects)


def _select_objects(dataset, objects: list[int] | None) -> list[int]:
    known = sorted(int(o) for o in dataset.obj_ids)
    if objects is None or len(objects) == 0:
        return known
    chosen = sorted({int(o) for o in objects})
    unknown = [o for o in chosen if o not in known]
    if unknown:
        raise CvamInputError(dataset.root, "--objects", f"unknown obj ids {unknown} (the dataset has {known})")
    return chosen


def _plan_gt(dataset, objects: list[int], config: PreprocessConfig) -> _Plan:
    plan = _Plan(splits=[TRAIN, VAL])
    known = set(int(o) for o in dataset.obj_ids)
    label_of = {o: i for i, o in enumerate(objects)}
    cam = dataset.camera
    cand: dict[int, list[tuple]] = defaultdict(list)  # obj -> [(scene, im, gt_idx, info, gt, K, wh)]
    for scene_id, im_id in dataset.images():
        ann = dataset.annotations(scene_id, im_id)
        if ann.gt_infos is None:
            raise CvamInputError(dataset.root, f"{dataset.split}/{scene_id:06d}/scene_gt_info.json",
                                 "missing: needed for bbox_visib and visib_fract")
        for gt_idx, (gt, info) in enumerate(zip(ann.gts, ann.gt_infos)):
            if gt.obj_id not in known:
                plan.skipped["unknown_object"] += 1
                continue
            if gt.obj_id not in label_of:
                plan.ignored["object_not_selected"] += 1
                continue
            if not info.visib_fract >= config.visib_min:
                plan.skipped["below_visib_min"] += 1
                continue
            if not plan.box_usable(info.bbox_visib, (cam.width, cam.height)):
                continue
            cand[gt.obj_id].append((scene_id, im_id, gt_idx, info, gt, ann.camera.K))
    rng = np.random.default_rng(config.seed)
    assigned: dict[str, list[tuple]] = {TRAIN: [], VAL: []}
    for obj in objects:
        items = cand.get(obj, [])
        if config.limit_per_object is not None and len(items) > config.limit_per_object:
            pick = np.sort(rng.choice(len(items), size=config.limit_per_object, replace=False))
            plan.ignored["over_limit_per_object"] += len(items) - len(pick)
            items = [items[i] for i in pick]
        n = len(items)
        n_val = int(round(config.val_fraction * n))
        if config.val_fraction > 0 and n >= 2:
            n_val = min(max(n_val, 1), n - 1)
        is_val = np.zeros(n, dtype=bool)
        is_val[rng.permutation(n)[:n_val]] = True
        for item, v in zip(items, is_val):
            assigned[VAL if v else TRAIN].append(item)
    # Order crops by image so each worker task reads one image once; slots follow that order.
    tasks: dict[tuple[int, int], list] = defaultdict(list)
    for s in (TRAIN, VAL):
        items = sorted(assigned[s], key=lambda it: (it[0], it[1], it[2]))
        rows = empty_meta(len(items))
        for slot, (scene_id, im_id, gt_idx, info, gt, K) in enumerate(items):
            _fill_row(rows, slot, gt.obj_id, label_of[gt.obj_id], scene_id, im_id, gt_idx, -1, info.bbox_visib,
                      1.0, K, gt.R_m2c, gt.t_m2c, info.visib_fract, (cam.width, cam.height))
            tasks[(scene_id, im_id)].append((s, slot, np.asarray(info.bbox_visib, np.float64), gt.obj_id,
                                             (np.asarray(gt.R_m2c, np.float64), np.asarray(gt.t_m2c, np.float64),
                                              np.asarray(K, np.float64))))
        plan.rows[s] = rows
    plan.tasks = [(s, i, str(dataset.rgb_path(s, i)), items) for (s, i), items in sorted(tasks.items())]
    return plan


def _detections_by_target(dataset, dets, det_path: Path, plan: _Plan) -> dict[tuple[int, int, int], list]:
    """(scene, im, obj) -> [(det_idx, detection)] of the detections on this split's images."""
    known = set(int(o) for o in dataset.obj_ids)
    images = set(dataset.images())
    if not dets:
        raise CvamInputError(det_path, None, "contains no detections")
    by_key: dict[tuple[int, int, int], list[tuple[int, Any]]] = defaultdict(list)
    foreign = 0
    for det_idx, d in enumerate(dets):
        if (d.scene_id, d.im_id) not in images:
            foreign += 1
            continue
        if d.obj_id not in known:
            plan.skipped["unknown_object"] += 1
            continue
        by_key[(d.scene_id, d.im_id, d.obj_id)].append((det_idx, d))
    if foreign == len(dets):
        raise CvamInputError(det_path, None, f"no detection refers to an image of {dataset.root}/{dataset.split} "
                                             "(a detection file of another dataset or split?)")
    if foreign:
        plan.skipped["image_not_in_split"] = foreign
        log.warning("%d of %d detections in %s refer to images not in %s (skipped)",
                    foreign, len(dets), det_path, dataset.split)
    return by_key


def _plan_test(dataset, objects, config, dets, det_path: Path, progress: bool):
    plan = _Plan(splits=[TEST])
    label_of = {o: i for i, o in enumerate(objects)}
    images = set(dataset.images())
    cam = dataset.camera
    by_key = _detections_by_target(dataset, dets, det_path, plan)
    targets = dataset.test_targets()
    used_keys = set()
    misses: list[dict] = []
    chosen: list[tuple] = []  # (scene, im, obj, det_idx, det, target_no)
    n_targets = n_instances = 0
    for target_no, tg in enumerate(targets):
        if tg.obj_id not in label_of:
            plan.ignored["target_object_not_selected"] += 1
            continue
        if (tg.scene_id, tg.im_id) not in images:
            raise CvamInputError(dataset.root, "test_targets_bop19.json",
                                 f"target scene {tg.scene_id} image {tg.im_id} is not in split {dataset.split}")
        n_targets += 1
        n_instances += tg.inst_count
        key = (tg.scene_id, tg.im_id, tg.obj_id)
        used_keys.add(key)
        usable = []
        for det_idx, d in by_key.get(key, []):
            if not d.score >= config.score_min:
                plan.skipped["below_score_min"] += 1
                continue
            if not plan.box_usable(d.bbox_xywh, (cam.width, cam.height)):
                continue
            usable.append((det_idx, d))
        usable.sort(key=lambda it: (-it[1].score, it[0]))
        if len(usable) > tg.inst_count:
            plan.skipped["beyond_inst_count"] += len(usable) - tg.inst_count
            usable = usable[: tg.inst_count]
        if not usable:
            misses.append({"scene_id": tg.scene_id, "im_id": tg.im_id, "obj_id": tg.obj_id,
                           "inst_count": tg.inst_count, "missing_instances": tg.inst_count,
                           "reason": "no usable detection"})
        elif len(usable) < tg.inst_count:
            plan.ignored["instances_without_detection"] += tg.inst_count - len(usable)
        for det_idx, d in usable:
            chosen.append((tg.scene_id, tg.im_id, tg.obj_id, det_idx, d, target_no, tg.inst_count))
    extra = sum(len(v) for k, v in by_key.items() if k not in used_keys)
    if extra:
        plan.ignored["detection_not_a_target"] = extra
    chosen.sort(key=lambda c: (c[0], c[1], c[2], -c[4].score, c[3]))
    rows = empty_meta(len(chosen))
    rows["target_no"] = np.full(len(chosen), -1, np.int64)
    rows["inst_count"] = np.zeros(len(chosen), np.int64)
    tasks: dict[tuple[int, int], list] = defaultdict(list)
    for slot, (scene_id, im_id, obj_id, det_idx, d, target_no, inst_count) in enumerate(chosen):
        ann = dataset.annotations(scene_id, im_id)
        gt_idx, gt, info = _best_gt(d, ann)
        _fill_row(rows, slot, obj_id, label_of[obj_id], scene_id, im_id, gt_idx, det_idx, d.bbox_xywh, d.score,
                  ann.camera.K, None if gt is None else gt.R_m2c, None if gt is None else gt.t_m2c,
                  np.nan if info is None else info.visib_fract, (cam.width, cam.height))
        rows["target_no"][slot] = target_no
        rows["inst_count"][slot] = inst_count
        tasks[(scene_id, im_id)].append((TEST, slot, np.asarray(d.bbox_xywh, np.float64), obj_id, None))
    plan.rows[TEST] = rows
    plan.tasks = [(s, i, str(dataset.rgb_path(s, i)), items) for (s, i), items in sorted(tasks.items())]
    return plan, misses, n_targets, n_instances


def _late_misses(misses: list[dict], rows: dict, keep: np.ndarray, failed: Counter) -> list[dict]:
    """Targets whose planned crops all failed in a worker (e.g. unreadable image) become misses too."""
    if keep.all():
        return misses
    out = list(misses)
    for t in np.unique(rows["target_no"][~keep]):
        sel = rows["target_no"] == t
        kept = int(keep[sel].sum())
        i = int(np.flatnonzero(sel)[0])
        if kept == 0:
            out.append({"scene_id": int(rows["scene_id"][i]), "im_id": int(rows["im_id"][i]),
                        "obj_id": int(rows["obj_id"][i]), "inst_count": int(rows["inst_count"][i]),
                        "missing_instances": int(rows["inst_count"][i]), "reason": "crop failed"})
    return out


def box_iou(a_xywh, b_xywh) -> float:
    """Intersection over union of two ``[x, y, w, h]`` boxes (0 if either is empty)."""
    ax, ay, aw, ah = (float(v) for v in a_xywh)
    bx, by, bw, bh = (float(v) for v in b_xywh)
    if aw <= 0 or ah <= 0 or bw <= 0 or bh <= 0:
        return 0.0
    iw = max(0.0, min(ax + aw, bx + bw) - max(ax, bx))
    ih = max(0.0, min(ay + ah, by + bh) - max(ay, by))
    inter = iw * ih
    union = aw * ah + bw * bh - inter
    return inter / union if union > 0 else 0.0


def _best_gt(det, ann):
    """The GT instance of the detection's object with the largest IoU (bbox_visib) > 0, or (-1, None, None)."""
    best = (-1, None, None)
    best_iou = 0.0
    if not ann.gts or ann.gt_infos is None:
        return best
    for gt_idx, (gt, info) in enumerate(zip(ann.gts, ann.gt_infos)):
        if gt.obj_id != det.obj_id:
            continue
        iou = box_iou(det.bbox_xywh, info.bbox_visib)
        if iou > best_iou:
            best_iou, best = iou, (gt_idx, gt, info)
    return best


def _fill_row(rows, slot, obj_id, label, scene_id, im_id, gt_idx, det_idx, bbox, score, K, R, t, visib, wh):
    rows["obj_id"][slot] = obj_id
    rows["label"][slot] = label
    rows["scene_id"][slot] = scene_id
    rows["im_id"][slot] = im_id
    rows["gt_idx"][slot] = gt_idx
    rows["det_idx"][slot] = det_idx
    rows["bbox"][slot] = bbox
    rows["score"][slot] = score
    rows["K"][slot] = K
    rows["image_wh"][slot] = wh
    if R is not None:
        rows["R"][slot] = R
        rows["t"][slot] = t
        rows["centre"][slot] = project_centre(K, t)
        rows["visib_fract"][slot] = visib


def project_centre(K: np.ndarray, t_m2c: np.ndarray) -> np.ndarray:
    """The projection (c_x, c_y) px of the model origin at ``t_m2c`` (mm): ``K t`` dehomogenised."""
    p = np.asarray(K, np.float64) @ np.asarray(t_m2c, np.float64)
    return p[:2] / p[2]


# --------------------------------------------------------------------------------------------------
# execution (worker processes)
# --------------------------------------------------------------------------------------------------

_W: dict[str, Any] = {}


def _init_worker(dataset_root: str, split: str, name: str, slot_paths: dict, config: dict,
                 with_targets: bool) -> None:
    """Per-process state: the store memmaps (r+), crop settings and a lazy RenderModel cache."""
    try:
        import cv2  # local: OpenCV is slow to import; only a cropping process sets its threads

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover
        pass
    _W.clear()
    _W["root"], _W["split"], _W["name"] = dataset_root, split, name
    _W["config"] = config
    _W["with_targets"] = with_targets
    _W["slots"] = {s: open_slots(Path(i), None if t is None else Path(t)) for s, (i, t) in slot_paths.items()}
    _W["models"] = {}
    _W["dataset"] = None
    _W["camera_wh"] = config.get("camera_wh")


def _render_model(obj_id: int):
    models = _W["models"]
    if obj_id not in models:
        if _W["dataset"] is None:
            _W["dataset"] = BopDataset(_W["root"], split=_W["split"], dataset_name=_W["name"])
        models[obj_id] = RenderModel(_W["dataset"].load_model(obj_id))
    return models[obj_id]


def _work(task) -> tuple[list[tuple[str, int, str | None]], tuple[int, int] | None, str | None]:
    """Crop (and render the target of) every planned item of one image; returns per-slot status, the
    image size and, for a broken image (without ``skip_broken``), its one-line error instead."""
    scene_id, im_id, rgb_path, items = task
    cfg = _W["config"]
    status: list[tuple[str, int, str | None]] = []
    try:
        rgb = read_rgb(rgb_path)
        if _W.get("camera_wh") is not None:
            check_image_size(rgb, *_W["camera_wh"], rgb_path)
    except Exception as exc:  # unreadable, missing or mis-sized image: an error unless --skip-broken
        if not cfg.get("skip_broken"):
            return [], None, str(exc)
        return [(s, slot, "unreadable_image") for s, slot, *_ in items], None, None
    wh = (int(rgb.shape[1]), int(rgb.shape[0]))
    for s, slot, bbox, obj_id, pose in items:
        context = _split_context(cfg, s)
        if context > 1.0:
            box, side = context_box(bbox, context), context_size(cfg["size"], context)
        else:
            box, side = bbox, cfg["size"]
        try:
            check_box(bbox, wh)
            crop = crop_and_resize(rgb, box, side, cfg["border"], cfg["interpolation"])
        except CropError as exc:
            status.append((s, slot, exc.reason))
            continue
        inputs, targets = _W["slots"][s]
        inputs[slot] = crop
        if targets is not None and pose is not None:
            targets[slot] = _render_target(obj_id, pose, box, dict(cfg, size=side) if cfg["target_view"] == "crop" else cfg)
        status.append((s, slot, None))
    return status, wh, None


def _render_target(obj_id: int, pose: tuple, bbox: np.ndarray, cfg: dict) -> np.ndarray:
    """The clean target of one crop as :attr:`PreprocessConfig.target_view` says.

    ``published`` renders the model at its full GT pose through a camera at the origin and cuts its tight
    square (``scripts_data/recon.py``: the object seen along its real viewing ray, bicubic resize);
    ``allocentric`` renders the centred view at the crop's allocentric rotation (about the viewing ray
    through the box centre, :mod:`cvampose.models.view_ray`), nearly the same view with the object moved
    onto the optical axis; ``camera`` the centred view at R_m2c, which two crops that look the same can see
    up to ~29° apart with the Linemod camera; ``crop`` the object alone, pixel-aligned with the input crop.
    """
    R, t, K = pose
    return render_target_view(_render_model(obj_id), cfg.get("target_view", "allocentric"), R, t, K, bbox,
                              cfg["size"], supersample=int(cfg["target_supersample"]))


def _execute(plan: _Plan, dataset, out: Path, config: PreprocessConfig, workers: int | None, progress: bool,
             with_targets: bool) -> dict[str, tuple]:
    """Preallocate each split, run the tasks (Pool over images), return (rows, keep, failed, writer)."""
    writers = {s: StoreWriter(out / s, len(plan.rows[s]["obj_id"]), config.size, with_targets,
                              *_stored_sizes(config, s)) for s in plan.splits}
    slot_paths = {}
    for s, w in writers.items():
        i, t = w.partial_paths()
        slot_paths[s] = (str(i), None if t is None else str(t))
    keep = {s: np.zeros(len(plan.rows[s]["obj_id"]), dtype=bool) for s in plan.splits}
    failed: dict[str, Counter] = {s: Counter() for s in plan.splits}
    worker_cfg = dict(asdict(config), camera_wh=(dataset.camera.width, dataset.camera.height))
    init_args = (str(dataset.root), dataset.split, dataset.name, slot_paths, worker_cfg, with_targets)
    total = sum(len(t[3]) for t in plan.tasks)
    n_workers = _n_workers(workers, len(plan.tasks))
    bar = tqdm(total=total, unit="crop", desc=f"preprocess {dataset.split}", disable=not progress, file=sys.stderr)

    def consume(results):
        for status, wh, broken in results:
            if broken is not None:
                raise CvamInputError(None, None, broken + " (--skip-broken counts such images as skipped)")
            for s, slot, reason in status:
                if reason is None:
                    keep[s][slot] = True
                    if wh is not None:
                        plan.rows[s]["image_wh"][slot] = wh
                else:
                    failed[s][reason] += 1
            bar.update(len(status))

    try:
        if n_workers <= 1:
            _init_worker(*init_args)
            consume(map(_work, plan.tasks))
            _W.clear()
        else:
            chunk = max(1, min(8, len(plan.tasks) // (n_workers * 8)))
            with WorkerPool(n_workers, _init_worker, init_args) as pool:  # the first error stops every worker
                consume(pool.imap(_work, plan.tasks, chunksize=chunk, ordered=False))
    finally:
        bar.close()
    return {s: (plan.rows[s], keep[s], failed[s], writers[s]) for s in plan.splits}


def _split_context(config: PreprocessConfig | dict, split: str) -> float:
    """The context factor of a store split's crops: the configured one for ``train``, 1 elsewhere."""
    context = float(config["context"] if isinstance(config, dict) else config.context)
    return context if split == TRAIN else 1.0


def _stored_sizes(config: PreprocessConfig, split: str) -> tuple[int, int]:
    """(input side, target side) in px of a split's stored crops: context crops for a ``train`` split with
    ``context`` > 1, and pixel-aligned (``crop``) targets over the same squares."""
    side = context_size(config.size, _split_context(config, split))
    return side, side if config.target_view == "crop" else int(config.size)


def _n_workers(workers: int | None, n_tasks: int) -> int:
    if workers is None:
        workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(int(workers), n_tasks))


# --------------------------------------------------------------------------------------------------
# manifest helpers
# --------------------------------------------------------------------------------------------------


def _settings(dataset, split: str, objects: list[int], config: PreprocessConfig, extra: dict) -> dict:
    return dict(asdict(config), dataset=str(Path(dataset.root).resolve()), split=split, objects=objects,
                inputs=inputs_fingerprint(dataset.root, split), **extra)


def inputs_fingerprint(root: str | os.PathLike, split: str) -> str:
    """SHA-1 over (path, size, mtime) of every file of the split, the models and camera.json: a store made
    from other inputs (an edited annotation, a replaced image) is rebuilt rather than reported complete."""
    root = Path(root)
    h = hashlib.sha1()
    folders = [root / split, root / "models", root / "models_eval"]
    for folder in folders:
        for dirpath, dirnames, filenames in os.walk(folder):
            dirnames.sort()
            for name in sorted(filenames):
                st = os.stat(os.path.join(dirpath, name))
                h.update(f"{os.path.relpath(os.path.join(dirpath, name), root)}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    cam = root / "camera.json"
    if cam.is_file():
        h.update(f"camera.json|{cam.stat().st_size}|{cam.stat().st_mtime_ns}".encode())
    return h.hexdigest()


def _manifest_base(dataset, split, objects, config, settings, version) -> dict:
    return {
        "objects": objects,
        "size": int(config.size),
        "border": config.border,
        "interpolation": config.interpolation,
        "target_supersample": int(config.target_supersample) if config.clean_targets else None,
        "target_view": config.target_view if config.clean_targets else None,
        "source": {"dataset": str(Path(dataset.root).resolve()), "split": split},
        "tool_version": f"cvampose {version}",
        "settings": settings,
    }


def _sha1(path: Path) -> str:
    try:
        h = hashlib.sha1()
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        return h.hexdigest()
    except OSError as exc:
        raise CvamInputError(path, None, f"cannot read detections ({exc.strerror})") from None


def _say(progress: bool, msg: str) -> None:
    """A progress message (logging, INFO) when progress is shown."""
    if progress:
        log.info(msg)
