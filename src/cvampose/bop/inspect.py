"""``inspect_dataset``: validate one split of a BOP dataset folder and summarise it (behind ``cvampose inspect``).

Checks: every JSON file parses and is well formed; every GT ``obj_id`` is in models_info; scene_gt and
scene_gt_info agree image by image; rgb files exist for a sample of images of each scene; the test targets
and detections refer to images of the split and to known objects. Problems are collected (not raised) so
the summary is complete; missing ``camera.json`` / ``models_info.json`` / split folder still raise.
"""

from __future__ import annotations

import glob
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from cvampose.bop import layout
from cvampose.bop.dataset import BopDataset
from cvampose.bop.detections import read_detections
from cvampose.bop.images import check_image_size, read_rgb
from cvampose.bop.symmetries import symmetry_kind
from cvampose.errors import CvamInputError

PathLike = str | os.PathLike

MAX_PROBLEMS = 50  # problems listed in the report; ``n_problems`` counts them all


class _Problems:
    def __init__(self) -> None:
        self.items: list[dict[str, Any]] = []
        self.count = 0

    def add(self, path: PathLike | None, field: str | None, problem: str) -> None:
        self.count += 1
        if len(self.items) < MAX_PROBLEMS:
            self.items.append({"path": None if path is None else str(path), "field": field, "problem": problem})

    def add_first(self, path: PathLike, bad: list[int], key: str, what: str, describe) -> None:
        """Record the first of the entries ``bad`` (indices into the file's list) and how many there are."""
        if bad:
            self.add(path, f"[{bad[0]}].{key}", f"{describe(bad[0])} ({len(bad)} such {what})")

    def add_error(self, exc: CvamInputError) -> None:
        self.add(exc.path, exc.field, exc.problem)


def _sample(ids: list[int], n: int) -> list[int]:
    if len(ids) <= n:
        return list(ids)
    idx = np.unique(np.linspace(0, len(ids) - 1, n).round().astype(int))
    return [ids[i] for i in idx]


def default_detection_files(root: PathLike) -> list[Path]:
    """``ROOT/detections/*.json``, sorted (empty if the folder is absent)."""
    return [Path(p) for p in sorted(glob.glob(str(layout.detections_dir(root) / "*.json")))]


def inspect_dataset(
    root: PathLike,
    split: str = "test",
    detections: PathLike | list[PathLike] | None = None,
    rgb_sample: int = 5,
    progress: bool = False,
    dataset_name: str | None = None,
) -> dict:
    """Validate and summarise split ``split`` of the BOP folder ``root``; returns a JSON-ready dict.

    Keys: ``objects`` (ids), ``object_info``, ``scenes``, ``n_images``, ``n_instances``,
    ``instances_per_object`` (str obj_id -> count), ``visib_hist`` (10 bins over [0, 1]), ``targets``,
    ``detections``, ``problems`` (first MAX_PROBLEMS of ``n_problems``, each {path, field, problem}), ``ok``.
    ``detections`` overrides the default ``ROOT/detections/*.json``. ``split`` resolves as in
    :class:`BopDataset` (``test`` -> ``test_primesense`` on T-LESS); ``dataset_name`` overrides the folder's name.
    """
    ds = BopDataset(root, split, dataset_name=dataset_name)  # missing camera / models_info / split: CvamInputError
    split = ds.split
    problems = _Problems()
    report = _header(ds)
    tally = _Tally()
    if not ds.scene_ids:
        problems.add(layout.split_dir(ds.root, split), None, "no scene folders (six-digit names) in the split")
    if ds.conventions.known:
        foreign = sorted(set(ds.obj_ids) - set(ds.conventions.obj_ids))
        if foreign:
            problems.add(ds.models_info_path, f'["{foreign[0]}"]',
                         f"obj_id {foreign[0]} is not an object of {ds.name} ({len(foreign)} such objects)")
    scenes = ds.scene_ids
    if progress:
        scenes = tqdm(scenes, desc=f"inspect {split}", unit="scene", leave=False)
    for scene_id in scenes:
        _inspect_scene(ds, split, scene_id, problems, tally, rgb_sample)
    report.update(tally.summary(ds.scene_ids))
    _check_models(ds, problems)
    is_test = split.startswith("test")
    report["targets"] = _inspect_targets(ds, problems, tally.images, tally.gt_count, check=is_test)
    report["detections"] = _inspect_detections(ds, problems, tally.images, detections, is_test)
    report["n_problems"] = problems.count
    report["problems"] = problems.items
    report["ok"] = problems.count == 0
    return report


def _header(ds: BopDataset) -> dict[str, Any]:
    """The part of the report that needs no scene: dataset, conventions, camera, objects."""
    cam = ds.camera
    return {
        "dataset": str(ds.root),
        "dataset_name": ds.name,
        "known_dataset": ds.conventions.known,
        "split": ds.split,
        "conventions": {
            "camera_file": ds.conventions.camera_file,
            "image_size": list(ds.image_size),
            "modality": ds.split_folder.modality,
            "image_ext": ds.split_folder.image_ext,
            "depth_ext": ds.split_folder.depth_ext,
            "vsd_delta": ds.vsd_delta,
        },
        "camera": {
            "width": cam.width,
            "height": cam.height,
            "fx": float(cam.K[0, 0]),
            "fy": float(cam.K[1, 1]),
            "cx": float(cam.K[0, 2]),
            "cy": float(cam.K[1, 2]),
            "depth_scale": cam.depth_scale,
        },
        "models_info": str(ds.models_info_path),
        "objects": ds.obj_ids,
        "object_info": {
            str(i): {
                "diameter": o.diameter,
                "symmetry": symmetry_kind(o),
                "n_symmetries_discrete": len(o.symmetries_discrete),
                "n_symmetries_continuous": len(o.symmetries_continuous),
            }
            for i, o in sorted(ds.models_info.items())
        },
    }


@dataclass
class _Tally:
    """What the scenes of a split add up to."""

    images: set[tuple[int, int]] = field(default_factory=set)
    images_per_scene: dict[str, int] = field(default_factory=dict)
    inst: Counter = field(default_factory=Counter)
    gt_count: dict[tuple[int, int, int], int] = field(default_factory=dict)  # (scene, im, obj) -> GT instances
    visib: list[float] = field(default_factory=list)
    n_with_gt: int = 0
    n_with_info: int = 0
    n_rgb_checked: int = 0

    def summary(self, scene_ids: list[int]) -> dict[str, Any]:
        """The per-split counts of the report."""
        counts, edges = np.histogram(np.asarray(self.visib, dtype=np.float64), bins=10, range=(0.0, 1.0))
        return {
            "scenes": scene_ids,
            "n_scenes": len(scene_ids),
            "images_per_scene": self.images_per_scene,
            "n_images": len(self.images),
            "n_instances": int(sum(self.inst.values())),
            "instances_per_object": {str(k): int(v) for k, v in sorted(self.inst.items())},
            "scenes_with_gt": self.n_with_gt,
            "scenes_with_gt_info": self.n_with_info,
            "visib_hist": {
                "edges": [round(float(e), 10) for e in edges],
                "counts": [int(c) for c in counts],
                "n": len(self.visib),
            },
            "rgb_checked": self.n_rgb_checked,
        }


def _inspect_scene(ds: BopDataset, split: str, scene_id: int, problems: _Problems, tally: _Tally,
                   rgb_sample: int) -> None:
    """Check one scene's camera, GT and GT-info files and a sample of its images; add to ``tally``."""
    cam_path = layout.scene_camera_path(ds.root, split, scene_id)
    if not cam_path.is_file():
        problems.add(cam_path, None, "file not found (every scene needs one)")
        return
    try:
        im_ids = ds.image_ids(scene_id)
    except CvamInputError as exc:
        problems.add_error(exc)
        return
    tally.images_per_scene[str(scene_id)] = len(im_ids)
    tally.images.update((scene_id, i) for i in im_ids)
    gt = info = None
    try:
        gt = ds.scene_gt(scene_id)
    except CvamInputError as exc:
        problems.add_error(exc)
    try:
        info = ds.scene_gt_info(scene_id)
    except CvamInputError as exc:
        problems.add_error(exc)
    if gt is not None:
        _tally_gt(ds, split, scene_id, gt, set(im_ids), problems, tally)
    if info is not None:
        _tally_gt_info(ds, split, scene_id, gt, info, set(im_ids), problems, tally)
    for im_id in _sample(im_ids, rgb_sample):
        tally.n_rgb_checked += 1
        _check_rgb(ds, problems, scene_id, im_id)


def _tally_gt(ds: BopDataset, split: str, scene_id: int, gt: dict, im_set: set[int], problems: _Problems,
              tally: _Tally) -> None:
    gt_path = layout.scene_gt_path(ds.root, split, scene_id)
    known = set(ds.obj_ids)
    tally.n_with_gt += 1
    _check_keys(problems, gt_path, set(gt), im_set)
    for im_id, poses in gt.items():
        for k, g in enumerate(poses):
            if g.obj_id not in known:
                problems.add(gt_path, f'["{im_id}"][{k}].obj_id', f"obj_id {g.obj_id} not in models_info")
            tally.inst[g.obj_id] += 1
            key = (scene_id, im_id, g.obj_id)
            tally.gt_count[key] = tally.gt_count.get(key, 0) + 1


def _tally_gt_info(ds: BopDataset, split: str, scene_id: int, gt: dict | None, info: dict, im_set: set[int],
                   problems: _Problems, tally: _Tally) -> None:
    info_path = layout.scene_gt_info_path(ds.root, split, scene_id)
    tally.n_with_info += 1
    _check_keys(problems, info_path, set(info), im_set)
    if not layout.scene_gt_path(ds.root, split, scene_id).is_file():
        problems.add(info_path, None, "present but scene_gt.json is missing")
    for im_id, infos in info.items():
        tally.visib.extend(x.visib_fract for x in infos)
        if gt is not None and im_id in gt and len(gt[im_id]) != len(infos):
            problems.add(info_path, f'["{im_id}"]', f"{len(infos)} entries but scene_gt.json has {len(gt[im_id])}")


def _check_rgb(ds: BopDataset, problems: _Problems, scene_id: int, im_id: int) -> None:
    """The rgb file exists, decodes completely and has the camera's size."""
    path = ds.find_image(scene_id, im_id)
    if path is None:
        f = ds.split_folder
        p = layout.image_path(ds.root, ds.split, scene_id, im_id, f.modality, "")
        problems.add(p, None, f"{f.modality} image not found (no rgb/ or gray/ file with suffix .png, .jpg or .tif)")
        return
    try:
        check_image_size(read_rgb(path), ds.camera.width, ds.camera.height, path)
    except CvamInputError as exc:
        problems.add_error(exc)


def _check_models(ds: BopDataset, problems: _Problems) -> None:
    """Every model file present for an object of models_info loads (finite vertices, valid faces); a
    missing one is left to the stages that need it (evaluation uses models_eval/)."""
    for obj_id in ds.obj_ids:
        for evaluation in (False, True):
            try:
                path = ds.model_path(obj_id, evaluation)
            except CvamInputError:
                continue
            if not path.is_file():
                continue
            try:
                ds.load_model(obj_id, evaluation)
            except CvamInputError as exc:
                problems.add_error(exc)


def _check_keys(problems: _Problems, path: Path, keys: set[int], im_set: set[int]) -> None:
    extra, missing = sorted(keys - im_set), sorted(im_set - keys)
    if extra:
        problems.add(path, f'["{extra[0]}"]', f"{len(extra)} image(s) not in scene_camera.json")
    if missing:
        problems.add(path, f'["{missing[0]}"]', f"missing: {len(missing)} image(s) of scene_camera.json have no entry")


def _inspect_targets(ds: BopDataset, problems: _Problems, images: set, gt_count: dict, check: bool) -> dict:
    path = layout.test_targets_path(ds.root)
    out: dict[str, Any] = {"file": str(path), "present": path.is_file(), "checked": False}
    if not out["present"]:
        return out
    try:
        targets = ds.test_targets()
    except CvamInputError as exc:
        problems.add_error(exc)
        out["consistent"] = False
        return out
    per_obj = Counter()
    for t in targets:
        per_obj[t.obj_id] += t.inst_count
    out.update(
        {
            "n_targets": len(targets),
            "n_images": len({(t.scene_id, t.im_id) for t in targets}),
            "n_instances": int(sum(per_obj.values())),
            "instances_per_object": {str(k): int(v) for k, v in sorted(per_obj.items())},
        }
    )
    if not check:
        out["note"] = f"targets refer to a test split; not checked against {ds.split!r}"
        return out
    out["checked"] = True
    before = problems.count
    bad_im = [i for i, t in enumerate(targets) if (t.scene_id, t.im_id) not in images]
    bad_obj = [i for i, t in enumerate(targets) if t.obj_id not in ds.models_info]
    problems.add_first(path, bad_im, "im_id", "targets", lambda i: f"scene {targets[i].scene_id} image "
                       f"{targets[i].im_id} is not in split {ds.split!r}")
    problems.add_first(path, bad_obj, "obj_id", "targets", lambda i: f"obj_id {targets[i].obj_id} not in models_info")
    if gt_count:
        over = [i for i, t in enumerate(targets)
                if i not in bad_im and t.inst_count > gt_count.get((t.scene_id, t.im_id, t.obj_id), 0)]
        problems.add_first(path, over, "inst_count", "targets", lambda i: f"{targets[i].inst_count} instances but "
                           f"scene_gt.json has {gt_count.get((targets[i].scene_id, targets[i].im_id, targets[i].obj_id), 0)}")
    out["consistent"] = problems.count == before
    return out


def _inspect_detections(ds: BopDataset, problems: _Problems, images: set,
                        detections: PathLike | list[PathLike] | None, is_test: bool) -> dict:
    explicit = detections is not None
    if detections is None:
        paths = default_detection_files(ds.root)
    elif isinstance(detections, (list, tuple)):
        paths = [Path(p) for p in detections]
    else:
        paths = [Path(detections)]
    out: dict[str, Any] = {"files": [str(p) for p in paths], "present": bool(paths), "checked": False}
    if not paths:
        return out
    check = explicit or is_test
    before = problems.count
    n_det, n_imgs, per_obj = 0, set(), Counter()
    for path in paths:
        if explicit and not path.is_file():
            problems.add(path, None, "detections file not found")
            continue
        try:
            dets = read_detections(path)
        except CvamInputError as exc:
            problems.add_error(exc)
            continue
        n_det += len(dets)
        n_imgs.update((d.scene_id, d.im_id) for d in dets)
        per_obj.update(d.obj_id for d in dets)
        bad_obj = [i for i, d in enumerate(dets) if d.obj_id not in ds.models_info]
        problems.add_first(path, bad_obj, "category_id", "detections", lambda i: f"unknown obj_id {dets[i].obj_id}")
        if check:
            bad_im = [i for i, d in enumerate(dets) if (d.scene_id, d.im_id) not in images]
            problems.add_first(path, bad_im, "image_id", "detections", lambda i: f"scene {dets[i].scene_id} image "
                               f"{dets[i].im_id} is not in split {ds.split!r}")
    out.update(
        {
            "checked": check,
            "n_detections": n_det,
            "n_images": len(n_imgs),
            "per_object": {str(k): int(v) for k, v in sorted(per_obj.items())},
            "consistent": problems.count == before,
        }
    )
    if not check:
        out["note"] = f"detections refer to a test split; images not checked against {ds.split!r}"
    return out


def format_summary(report: dict) -> str:
    """The human-readable summary of an :func:`inspect_dataset` report (several lines, no trailing newline)."""
    r = report
    cam = r["camera"]
    lines = [
        f"dataset  {r['dataset']}  name {r['dataset_name']}"
        f"{'' if r['known_dataset'] else ' (unknown: LM-O-like conventions)'}  split {r['split']}",
        f"files    {r['conventions']['camera_file']}, {r['conventions']['modality']}/*{r['conventions']['image_ext']}, "
        f"depth/*{r['conventions']['depth_ext']}, {r['conventions']['image_size'][0]}x"
        f"{r['conventions']['image_size'][1]} images, VSD delta {r['conventions']['vsd_delta']:g} mm",
        f"camera   {cam['width']}x{cam['height']}  fx {cam['fx']:g} fy {cam['fy']:g} cx {cam['cx']:g} "
        f"cy {cam['cy']:g}  depth_scale {cam['depth_scale']:g}",
        f"objects  {len(r['objects'])} (from {r['models_info']})",
    ]
    for oid, o in r["object_info"].items():
        sym = o["symmetry"]
        if sym != "none":
            sym += f" ({o['n_symmetries_discrete']} discrete, {o['n_symmetries_continuous']} continuous)"
        n = r["instances_per_object"].get(oid, 0)
        lines.append(f"  obj {int(oid):>4}  diameter {o['diameter']:9.3f} mm  symmetry {sym:<40} instances {n}")
    extra = sorted(set(r["instances_per_object"]) - set(r["object_info"]), key=int)
    for oid in extra:
        lines.append(f"  obj {int(oid):>4}  NOT IN models_info  instances {r['instances_per_object'][oid]}")
    lines.append(
        f"scenes   {r['n_scenes']}  images {r['n_images']}  instances {r['n_instances']}  "
        f"(scenes with scene_gt: {r['scenes_with_gt']}, with scene_gt_info: {r['scenes_with_gt_info']})"
    )
    vh = r["visib_hist"]
    if vh["n"]:
        lines.append(f"visib_fract histogram ({vh['n']} instances):")
        top = max(vh["counts"]) or 1
        for lo, hi, c in zip(vh["edges"][:-1], vh["edges"][1:], vh["counts"]):
            bracket = "]" if hi == 1.0 else ")"
            lines.append(f"  [{lo:.1f}, {hi:.1f}{bracket} {c:>8}  {'#' * round(40 * c / top)}")
    t = r["targets"]
    if not t["present"]:
        lines.append(f"targets  none ({t['file']} absent)")
    elif "n_targets" in t:
        state = ("consistent" if t.get("consistent") else "INCONSISTENT") if t["checked"] else "not checked"
        lines.append(f"targets  {t['n_targets']} targets, {t['n_instances']} instances in {t['n_images']} images: {state}")
    else:
        lines.append(f"targets  {t['file']}: unreadable")
    d = r["detections"]
    if not d["present"]:
        lines.append("detections  none (no --detections, no detections/*.json)")
    else:
        state = ("consistent" if d.get("consistent") else "INCONSISTENT") if d["checked"] else "not checked"
        lines.append(
            f"detections  {d.get('n_detections', 0)} in {d.get('n_images', 0)} images from "
            f"{len(d['files'])} file(s): {state}"
        )
        for f in d["files"]:
            lines.append(f"  {f}")
    if r["n_problems"]:
        lines.append(f"PROBLEMS {r['n_problems']}:")
        for p in r["problems"]:
            lines.append("  " + ": ".join(x for x in (p["path"], p["field"], p["problem"]) if x))
        if r["n_problems"] > len(r["problems"]):
            lines.append(f"  ... and {r['n_problems'] - len(r['problems'])} more")
    else:
        lines.append("OK: no problems found")
    return "\n".join(lines)
