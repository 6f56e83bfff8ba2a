"""Generate the embedded synthetic BOP dataset (``cvampose synth``): an ``lmo``-like folder on disk.

Layout (``docs/ARCHITECTURE.md``): ``camera.json``, ``models/`` + ``models_eval/`` (PLY + models_info),
``train_pbr/SSSSSS/`` (scenes of up to ``images_per_scene`` images), ``test/000002/``,
``test_targets_bop19.json``, ``detections/synth-detector_test.json`` and ``synth_config.json`` (what
made the folder, so a rerun with other settings is refused instead of mixing two datasets).

Depth PNGs use ``depth_scale`` 0.1 (like BOP PBR: a PNG value of 10 is 1 mm). ``px_count_all`` and
``bbox_obj`` count the part of a truncated object outside the image too, as the BOP toolkit does (its
full mask is rendered on a canvas 3x the image); the ``mask/`` PNGs hold the in-image part.

Every image is drawn from its own generator seeded with (seed, split, scene, image), so the output does
not depend on the worker count. A scene is complete when its three JSON files exist: they are written
last, atomically; a rerun skips complete scenes and regenerates the others.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from tqdm import tqdm

from cvampose import fileio
from cvampose.bop import layout
from cvampose.bop.detections import read_detections, write_detections
from cvampose.bop.files import (
    read_scene_gt,
    read_scene_gt_info,
    read_test_targets,
    write_camera,
    write_models_info,
    write_scene_camera,
    write_scene_gt,
    write_scene_gt_info,
    write_test_targets,
)
from cvampose.bop.model_checks import model_files
from cvampose.bop.models import compute_object_info, load_model, save_model_ply
from cvampose.bop.records import Camera, GtPose, ObjectInfo, ObjectModel, SceneCamera
from cvampose.errors import CvamInputError
from cvampose.render.gt_info import gt_info_from_masks
from cvampose.render.raycast import RenderModel, render
from cvampose.synth.backgrounds import random_background
from cvampose.synth.detections import imitate_detections, test_targets
from cvampose.synth.objects import distractor_models, plain_colors, procedural_objects
from cvampose.synth.scene import LayoutParams, noise_bank, random_shading, sample_layout, sensor_effects
from cvampose.workers import WorkerPool

LM_CAMERA = (572.4114, 573.57043, 325.2611, 242.04899)  # fx, fy, cx, cy (Linemod, 640x480)
TRAIN_SPLIT = "train_pbr"
TEST_SPLIT = "test"
DETECTIONS_NAME = "synth-detector_test.json"
CONFIG_NAME = "synth_config.json"
_SPLIT_CODE = {TRAIN_SPLIT: 0, TEST_SPLIT: 1}


@dataclass(frozen=True)
class SynthConfig:
    """Everything that decides the generated dataset (sizes, seeds, camera, scene statistics)."""

    train_images: int = 5000
    test_images: int = 100
    seed: int = 0
    images_per_scene: int = 1000  # train_pbr scenes hold up to this many images
    test_scene_id: int = 2  # as in lmo
    objects_per_image: tuple[int, int] = (8, 8)  # annotated objects per image (clipped to the object count)
    distractors_per_image: tuple[int, int] = (2, 4)
    n_distractor_models: int = 12
    z_range: tuple[float, float] = (400.0, 1500.0)  # mm
    distractor_z_range: tuple[float, float] = (450.0, 1600.0)  # mm
    spread_range: tuple[float, float] = (0.35, 1.3)  # cluster std / mean projected diameter
    truncation_prob: float = 0.06
    width: int = 640
    height: int = 480
    camera: tuple[float, float, float, float] = LM_CAMERA  # fx, fy, cx, cy
    depth_scale: float = 0.1
    jpeg_quality: int = 92
    min_visib_fract: float = 0.1  # test targets: instances at least this visible
    det_miss_rate: float = 0.05
    det_jitter: float = 0.03  # box sides jittered by this fraction of the box size (std)
    det_false_positives: float = 0.3  # mean false positives per test image
    preset: str = "custom"

    @property
    def K(self) -> np.ndarray:
        """The 3x3 intrinsics of every image."""
        fx, fy, cx, cy = self.camera
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    @classmethod
    def preset_config(cls, name: str, **overrides: Any) -> "SynthConfig":
        """A named preset (``demo``, ``tiny``) with some fields replaced (None values are ignored)."""
        if name not in PRESETS:
            raise CvamInputError(None, "preset", f"unknown preset {name!r} (choose from {', '.join(PRESETS)})")
        overrides = {k: v for k, v in overrides.items() if v is not None}
        return dataclasses.replace(PRESETS[name], **overrides)

    def validate(self) -> None:
        """Raise CvamInputError for impossible settings (negative counts, bad ranges)."""
        for name in ("train_images", "test_images"):
            if getattr(self, name) < 0:
                raise CvamInputError(None, name, f"must be >= 0, got {getattr(self, name)}")
        if self.images_per_scene < 1:
            raise CvamInputError(None, "images_per_scene", "must be >= 1")
        for name in ("objects_per_image", "distractors_per_image", "z_range", "distractor_z_range"):
            lo, hi = getattr(self, name)
            if lo > hi or lo < 0:
                raise CvamInputError(None, name, f"expected 0 <= min <= max, got {(lo, hi)}")
        if self.objects_per_image[1] < 1:
            raise CvamInputError(None, "objects_per_image", "need at least one object per image")
        if self.z_range[0] <= 0:
            raise CvamInputError(None, "z_range", "distances must be positive (mm)")


PRESETS: dict[str, SynthConfig] = {
    # ~4,400 training crops per object (after the val split), ~700 test targets; see benchmarks/synth.py.
    # 2,500 images (half) let the compact CVAE overfit within the demo's budget (README, "Demo diagnosis").
    "demo": SynthConfig(preset="demo"),
    # seconds: 2 train scenes (resume is exercised), a handful of test images
    "tiny": SynthConfig(train_images=10, test_images=6, images_per_scene=6, n_distractor_models=4, preset="tiny"),
}


# ------------------------------------------------------------------------------------------- objects


@dataclass
class ObjectSet:
    """The objects of a dataset: models (float32-exact vertices, colours) and their models_info entries."""

    models: list[ObjectModel]
    infos: dict[int, ObjectInfo]
    names: list[str] = field(default_factory=list)

    @property
    def obj_ids(self) -> list[int]:
        """Object ids in model order."""
        return [m.obj_id for m in self.models]


def _float32_exact(model: ObjectModel, colors: np.ndarray | None) -> ObjectModel:
    """The model with vertices rounded to float32, as the PLY stores them (so renders match the file)."""
    v = np.asarray(model.vertices, dtype=np.float32).astype(np.float64)
    return dataclasses.replace(model, vertices=v, faces=np.asarray(model.faces, np.int64), vertex_colors=colors)


def procedural_object_set() -> ObjectSet:
    """The 8 procedural objects with Linemod-Occluded ids and their models_info (symmetries declared)."""
    models, infos, names = [], {}, []
    for obj in procedural_objects():
        m = _float32_exact(obj.model, obj.model.vertex_colors)
        models.append(m)
        infos[m.obj_id] = compute_object_info(m, obj.symmetries_discrete, obj.symmetries_continuous)
        names.append(obj.name)
    return ObjectSet(models, infos, names)


def user_object_set(models_dir: str | os.PathLike, progress: bool | None = None) -> ObjectSet:
    """The user's meshes: a BOP ``models/`` folder (with models_info.json) or plain PLY/OBJ files in mm.

    Plain files get ids from their names where all are ``obj_NNNNNN``, else 1..N in name order, and computed
    info (no symmetries; :func:`cvampose.bop.model_checks.model_files`). Meshes without vertex
    colours get a plain colour each. A malformed mesh raises CvamInputError naming the file. ``progress``
    shows the diameter's progress where it is long (None: on a terminal; False: never).
    """
    files, given, _ = model_files(models_dir)  # the ids as cvampose.bop.model_checks reads them
    palette = plain_colors(len(files))
    models, infos, names = [], {}, []
    for k, (obj_id, p) in enumerate(files):
        m = load_model(p, obj_id)
        if len(m.faces) == 0:
            raise CvamInputError(p, "face", "the mesh has no triangles (a point cloud cannot be rendered)")
        colors = m.vertex_colors if m.vertex_colors is not None else np.tile(palette[k], (len(m.vertices), 1))
        m = _float32_exact(m, colors)
        info = compute_object_info(m, progress=progress)  # a round mesh of 100k+ hull vertices takes minutes
        if info.diameter <= 0:
            raise CvamInputError(p, "vertex", "the mesh is degenerate (all vertices coincide)")
        if given is not None:  # keep the user's symmetries, recompute the geometry from the mesh
            g = given[obj_id]
            info = dataclasses.replace(info, symmetries_discrete=g.symmetries_discrete,
                                       symmetries_continuous=g.symmetries_continuous)
        models.append(m)
        infos[obj_id] = info
        names.append(p.name)
    return ObjectSet(models, infos, names)


def _write_models(root: Path, objects: ObjectSet) -> None:
    for eval_ in (False, True):
        for m in objects.models:
            save_model_ply(layout.model_path(root, m.obj_id, eval=eval_), m)
        write_models_info(layout.models_info_path(root, eval=eval_), objects.infos)


def _fingerprint(config: SynthConfig, objects: ObjectSet) -> dict:
    h = hashlib.sha256()
    for m in objects.models:
        h.update(np.int64(m.obj_id).tobytes())
        h.update(np.ascontiguousarray(m.vertices).tobytes())
        h.update(np.ascontiguousarray(m.faces).tobytes())
        if m.vertex_colors is not None:
            h.update(np.ascontiguousarray(m.vertex_colors).tobytes())
    cfg = dataclasses.asdict(config)
    cfg.pop("preset")
    return {"config": json.loads(json.dumps(cfg)), "objects_sha256": h.hexdigest(), "obj_ids": objects.obj_ids}


# ------------------------------------------------------------------------------------------- workers

_WORKER: dict[str, Any] = {}


def _init_worker(root: str, config: SynthConfig, models: list[ObjectModel]) -> None:
    """Build the Embree scenes of the objects and distractors once per process."""
    import cv2  # local: OpenCV is slow to import; it loads in the processes that render

    cv2.setNumThreads(1)
    scale = distance_scale(models)
    dmodels = distractor_models(np.random.default_rng([config.seed, 99]), config.n_distractor_models)
    if scale != 1.0:
        dmodels = [dataclasses.replace(m, vertices=m.vertices * scale) for m in dmodels]
    _WORKER.update(
        distance_scale=scale,
        depth_scale=effective_depth_scale(config, models),
        root=Path(root),
        config=config,
        objects=[RenderModel(m) for m in models],
        obj_ids=[m.obj_id for m in models],
        diameters=np.array([_radius_diameter(m) for m in models]),
        distractors=[RenderModel(m) for m in dmodels],
        d_diameters=np.array([_radius_diameter(m) for m in dmodels]),
        hulls=[_hull(m.vertices) for m in models],
        noise=noise_bank(np.random.default_rng([config.seed, 98]), config.height, config.width),
    )


def distance_scale(models: list[ObjectModel]) -> float:
    """How much farther (or nearer) to place objects than ``z_range`` says: 1 for objects of the usual
    60-250 mm (median bounding-box diagonal); else median / 150, so large or tiny user meshes still
    fill a similar part of the image (distractors are scaled alike)."""
    med = float(np.median([_radius_diameter(m) for m in models]))
    return 1.0 if 60.0 <= med <= 250.0 else med / 150.0


def effective_depth_scale(config: SynthConfig, models: list[ObjectModel]) -> float:
    """``config.depth_scale``, or a coarser one where the farthest possible surface would not fit a
    16-bit PNG (placement pushed far for large user meshes): depth is never clipped silently."""
    scale = distance_scale(models)
    reach = max(config.z_range[1], config.distractor_z_range[1]) * scale
    reach += max(max(_radius_diameter(m) for m in models), 180.0 * scale)  # object or distractor depth extent
    ds = float(config.depth_scale)
    if reach / ds > 65000:
        ds = math.ceil(reach / 65000 * 10) / 10
    return ds


def _hull(vertices: np.ndarray) -> np.ndarray:
    """Convex-hull vertices (their projection bounds the silhouette); all vertices if qhull refuses."""
    from scipy.spatial import ConvexHull  # local: SciPy is slow to import; it loads in the processes that render

    try:
        return vertices[ConvexHull(vertices).vertices]
    except Exception:  # flat or degenerate meshes
        return vertices


def _radius_diameter(model: ObjectModel) -> float:
    """A cheap diameter proxy for placement: twice the bounding-box half diagonal."""
    v = model.vertices
    return float(np.linalg.norm(v.max(0) - v.min(0)))


def image_rng(seed: int, split: str, scene_id: int, im_id: int) -> np.random.Generator:
    """The generator of one image, from (seed, split, scene, image) only."""
    return np.random.default_rng([int(seed), _SPLIT_CODE[split], int(scene_id), int(im_id)])


def _truncated(mask: np.ndarray) -> bool:
    """Whether the in-image silhouette may continue outside the image (touches the border, or is empty)."""
    if not mask.any():
        return True
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def _full_canvas(hull: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, W: int, H: int):
    """(x0, y0, x1, y1) of the smallest canvas holding the image and the instance's projected box, inside
    the BOP toolkit's canvas [-W, 2W) x [-H, 2H) (where it renders full masks)."""
    p = hull @ R.T + t
    if np.any(p[:, 2] <= 1e-6):
        return -W, -H, 2 * W, 2 * H
    q = p @ K.T
    x, y = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
    x0 = max(min(0, int(np.floor(x.min() - 0.5)) - 1), -W)
    y0 = max(min(0, int(np.floor(y.min() - 0.5)) - 1), -H)
    x1 = min(max(W, int(np.ceil(x.max() - 0.5)) + 2), 2 * W)
    y1 = min(max(H, int(np.ceil(y.max() - 0.5)) + 2), 2 * H)
    return x0, y0, x1, y1


def _write_png(path: Path, img: np.ndarray) -> None:
    """PNG via cv2.imencode (its fast default settings), written atomically."""
    import cv2  # local: OpenCV is slow to import; it loads in the processes that render

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"cv2 could not encode {path}")
    fileio.write_bytes(path, buf.tobytes())


def _write_jpg(path: Path, rgb: np.ndarray, quality: int) -> None:
    import cv2  # local: OpenCV is slow to import; it loads in the processes that render

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise OSError(f"cv2 could not encode {path}")
    fileio.write_bytes(path, buf.tobytes())


def render_image(split: str, scene_id: int, im_id: int) -> dict:
    """Make one image (rgb, depth, masks written to disk) and return its annotations.

    Returns ``{"im_id", "camera": SceneCamera, "gts": [GtPose], "infos": [GtInfo]}``.
    """
    import cv2  # local: OpenCV is slow to import; it loads in the processes that render

    w = _WORKER
    cfg: SynthConfig = w["config"]
    root: Path = w["root"]
    W, H, K = cfg.width, cfg.height, cfg.K
    rng = image_rng(cfg.seed, split, scene_id, im_id)

    n_obj = len(w["objects"])
    lo, hi = min(cfg.objects_per_image[0], n_obj), min(cfg.objects_per_image[1], n_obj)
    k = int(rng.integers(lo, hi + 1))
    chosen = np.sort(rng.choice(n_obj, size=k, replace=False))
    nd = int(rng.integers(cfg.distractors_per_image[0], cfg.distractors_per_image[1] + 1))
    dchosen = rng.integers(0, len(w["distractors"]), size=nd) if w["distractors"] else np.zeros(0, int)

    models = [w["objects"][i] for i in chosen] + [w["distractors"][j] for j in dchosen]
    diam = np.concatenate([w["diameters"][chosen], w["d_diameters"][dchosen]])
    is_d = np.r_[np.zeros(k, bool), np.ones(nd, bool)]
    zs = w["distance_scale"]
    params = LayoutParams(z_range=(cfg.z_range[0] * zs, cfg.z_range[1] * zs),
                          distractor_z_range=(cfg.distractor_z_range[0] * zs, cfg.distractor_z_range[1] * zs),
                          spread_range=cfg.spread_range, truncation_prob=cfg.truncation_prob)
    poses = sample_layout(rng, diam, is_d, K, W, H, params)
    shading = random_shading(rng)
    background = random_background(rng, H, W)

    res = render([(m, R, t) for m, (R, t) in zip(models, poses)], K, W, H, rgb=True, full_masks=True, shading=shading)
    fg = (res.inst_ids >= 0).view(np.uint8)
    cv2.copyTo(res.rgb, fg, background)
    rgb = sensor_effects(rng, background, w["noise"])
    depth_valid = res.depth > 0

    sd = layout.scene_dir(root, split, scene_id)
    _write_jpg(sd / "rgb" / layout.image_name(im_id, ".jpg"), rgb, cfg.jpeg_quality)
    depth_scale = w["depth_scale"]
    depth_png = np.minimum(res.depth * np.float32(1.0 / depth_scale) + np.float32(0.5), 65535.0)
    _write_png(layout.depth_path(root, split, scene_id, im_id), depth_png.astype(np.uint16))

    gts, infos = [], []
    for gt_idx in range(k):
        model = models[gt_idx]
        R, t = poses[gt_idx]
        full = res.full_masks[gt_idx]
        visib = res.inst_ids == gt_idx
        if _truncated(full):  # count the silhouette outside the image too, as the BOP toolkit does
            x0, y0, x1, y1 = _full_canvas(w["hulls"][chosen[gt_idx]], R, t, K, W, H)
            Kc = K.copy()
            Kc[0, 2] -= x0
            Kc[1, 2] -= y0
            big = render([(model, R, t)], Kc, x1 - x0, y1 - y0).inst_ids == 0
            info = gt_info_from_masks(big, visib, depth_valid, full_offset=(-x0, -y0))
        else:
            info = gt_info_from_masks(full, visib, depth_valid)
        _write_png(layout.mask_path(root, split, scene_id, im_id, gt_idx), full.view(np.uint8) * np.uint8(255))
        _write_png(layout.mask_visib_path(root, split, scene_id, im_id, gt_idx), visib.view(np.uint8) * np.uint8(255))
        gts.append(GtPose(obj_id=w["obj_ids"][chosen[gt_idx]], R_m2c=R, t_m2c=t))
        infos.append(info)
    return {"im_id": im_id, "camera": SceneCamera(K=K, depth_scale=depth_scale), "gts": gts, "infos": infos}


def _init_worker_safe(root: str, config: SynthConfig, models: list[ObjectModel]) -> None:
    """Pool initializer that never raises (a raising initializer makes the pool respawn forever)."""
    try:
        _init_worker(root, config, models)
    except CvamInputError as exc:
        _WORKER["error"] = (exc.path, exc.field, exc.problem)


def _render_task(task: tuple[str, int, int]) -> tuple[str, int, dict]:
    """One image in a worker; an input error travels back as data (CvamInputError does not unpickle)."""
    split, scene_id, im_id = task
    if "error" in _WORKER:
        return split, scene_id, {"error": _WORKER["error"]}
    try:
        return split, scene_id, render_image(split, scene_id, im_id)
    except CvamInputError as exc:
        return split, scene_id, {"error": (exc.path, exc.field, exc.problem)}


# ------------------------------------------------------------------------------------------- driver


def scene_plan(config: SynthConfig) -> list[tuple[str, int, int]]:
    """(split, scene_id, n_images) of every scene to generate, train scenes first."""
    plan = []
    n, s = config.train_images, 0
    while n > 0:
        m = min(n, config.images_per_scene)
        plan.append((TRAIN_SPLIT, s, m))
        n -= m
        s += 1
    if config.test_images > 0:
        plan.append((TEST_SPLIT, config.test_scene_id, config.test_images))
    return plan


def scene_complete(root: str | os.PathLike, split: str, scene_id: int) -> bool:
    """Whether a scene's three annotation files exist (they are written last)."""
    return all(
        p.is_file()
        for p in (layout.scene_camera_path(root, split, scene_id), layout.scene_gt_path(root, split, scene_id),
                  layout.scene_gt_info_path(root, split, scene_id))
    )


def _write_scene(root: Path, split: str, scene_id: int, results: dict[int, dict]) -> None:
    ids = sorted(results)
    write_scene_camera(layout.scene_camera_path(root, split, scene_id), {i: results[i]["camera"] for i in ids})
    write_scene_gt_info(layout.scene_gt_info_path(root, split, scene_id), {i: results[i]["infos"] for i in ids})
    write_scene_gt(layout.scene_gt_path(root, split, scene_id), {i: results[i]["gts"] for i in ids})


def _check_existing(root: Path, fingerprint: dict) -> None:
    path = root / CONFIG_NAME
    if not path.is_file():
        if root.is_dir() and any(root.iterdir()):
            raise CvamInputError(root, None, f"the folder is not empty and has no {CONFIG_NAME}: not made by "
                                 "cvampose synth, so nothing is written there (choose a new or empty DATASET folder)")
        return
    old = fileio.read_json(path, kind=None)
    if old != fingerprint:
        diff = sorted(k for k in fingerprint["config"] if old.get("config", {}).get(k) != fingerprint["config"][k])
        what = f"settings {', '.join(diff)}" if diff else "objects"
        raise CvamInputError(
            path, None, f"this folder was generated with different {what}; use a new DATASET folder or the same flags"
        )


def generate_dataset(
    out_dir: str | os.PathLike,
    config: SynthConfig | str | None = None,
    models_dir: str | os.PathLike | None = None,
    workers: int | None = None,
    progress: bool = True,
) -> dict:
    """Write (or complete) the synthetic BOP dataset in ``out_dir``; returns counts and the time taken.

    ``config``: a SynthConfig or a preset name (default ``demo``). ``models_dir``: the user's meshes instead
    of the procedural objects (see :func:`user_object_set`).
    ``workers``: processes over images (default: the CPU count); the output does not depend on it.
    """
    t0 = time.perf_counter()
    cpu0 = _cpu_seconds()
    config = SynthConfig.preset_config(config) if isinstance(config, str) else (config or PRESETS["demo"])
    config.validate()
    root = Path(out_dir)
    if root.exists() and not root.is_dir():
        raise CvamInputError(root, None, "DATASET exists and is not a folder")
    if models_dir is not None:
        objects = user_object_set(models_dir, None if progress else False)  # --quiet: no bar at all
    else:
        objects = procedural_object_set()
    fingerprint = _fingerprint(config, objects)
    _check_existing(root, fingerprint)
    root.mkdir(parents=True, exist_ok=True)
    fileio.write_json(root / CONFIG_NAME, fingerprint)
    write_camera(layout.camera_path(root), Camera(K=config.K, width=config.width, height=config.height,
                                                  depth_scale=effective_depth_scale(config, objects.models)))
    _write_models(root, objects)

    plan = scene_plan(config)
    todo = [(split, s, n) for split, s, n in plan if not scene_complete(root, split, s)]
    tasks = [(split, s, i) for split, s, n in todo for i in range(n)]
    expected = {(split, s): n for split, s, n in todo}
    pending: dict[tuple[str, int], dict[int, dict]] = {key: {} for key in expected}
    workers = max(1, int(workers or os.cpu_count() or 1))
    workers = min(workers, max(1, len(tasks)))

    bar = tqdm(total=len(tasks), desc="synth images", unit="img", disable=not progress or not tasks)

    def collect(split: str, scene_id: int, result: dict) -> None:
        if "error" in result:
            raise CvamInputError(*result["error"])
        key = (split, scene_id)
        pending[key][result["im_id"]] = result
        bar.update(1)
        if len(pending[key]) == expected[key]:
            _write_scene(root, split, scene_id, pending.pop(key))

    if tasks:
        _render_tasks(tasks, root, config, objects, workers, collect)
    bar.close()

    if config.test_images > 0:
        _write_targets_and_detections(root, config, objects.obj_ids)
    counts = dataset_counts(root, config)
    counts["seconds"] = round(time.perf_counter() - t0, 2)
    counts["cpu_seconds"] = round(_cpu_seconds() - cpu0, 2)
    counts["generated_images"] = len(tasks)
    counts["workers"] = workers
    return counts


def _render_tasks(tasks: list, root: Path, config: SynthConfig, objects, workers: int,
                  collect: Callable[..., None]) -> None:
    """Render every (split, scene, image) task, in this process or a fork pool, handing each to ``collect``."""
    if workers == 1:
        import cv2  # local: OpenCV is slow to import; it loads in the processes that render

        threads = cv2.getNumThreads()
        try:
            _init_worker(str(root), config, objects.models)
            for task in tasks:
                collect(*_render_task(task))
        finally:
            cv2.setNumThreads(threads)
            _WORKER.clear()
        return

    chunk = max(1, min(8, len(tasks) // (workers * 4)))
    with WorkerPool(workers, _init_worker_safe, (str(root), config, objects.models)) as pool:
        for out in pool.imap(_render_task, tasks, chunksize=chunk, ordered=False):
            collect(*out)


def _cpu_seconds() -> float:
    """CPU time (user + system) of this process and its finished children (the worker pool)."""
    try:
        import resource  # local: Unix only; without it the process' own CPU time is used
    except ImportError:  # pragma: no cover - not on Unix
        return time.process_time()
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        r = resource.getrusage(who)
        total += r.ru_utime + r.ru_stime
    return total


def _write_targets_and_detections(root: Path, config: SynthConfig, obj_ids: list[int]) -> None:
    s = config.test_scene_id
    gts = read_scene_gt(layout.scene_gt_path(root, TEST_SPLIT, s))
    infos = read_scene_gt_info(layout.scene_gt_info_path(root, TEST_SPLIT, s))
    annotations = {(s, im): (gts[im], infos[im]) for im in sorted(gts)}
    write_test_targets(layout.test_targets_path(root), test_targets(annotations, config.min_visib_fract))
    dets = imitate_detections(
        annotations, obj_ids, config.width, config.height, np.random.default_rng([config.seed, 2]),
        miss_rate=config.det_miss_rate, jitter=config.det_jitter, false_positives=config.det_false_positives,
        min_visib_fract=config.min_visib_fract,
    )
    write_detections(layout.detections_dir(root) / DETECTIONS_NAME, dets)


def dataset_counts(root: str | os.PathLike, config: SynthConfig) -> dict:
    """Counts of a generated folder: images, instances, instances with visib >= min per object, targets."""
    root = Path(root)
    out: dict[str, Any] = {}
    for split, s, _ in scene_plan(config):
        if not scene_complete(root, split, s):
            continue
        gts = read_scene_gt(layout.scene_gt_path(root, split, s))
        infos = read_scene_gt_info(layout.scene_gt_info_path(root, split, s))
        d = out.setdefault(split, {"images": 0, "instances": 0, "visible_per_object": {}, "visib_fract": []})
        d["images"] += len(gts)
        for im in gts:
            for g, inf in zip(gts[im], infos[im]):
                d["instances"] += 1
                d["visib_fract"].append(inf.visib_fract)
                if inf.visib_fract >= config.min_visib_fract:
                    d["visible_per_object"][g.obj_id] = d["visible_per_object"].get(g.obj_id, 0) + 1
    for d in out.values():
        v = np.asarray(d.pop("visib_fract"))
        d["visible_per_object"] = {int(k): d["visible_per_object"][k] for k in sorted(d["visible_per_object"])}
        vis = v[v >= config.min_visib_fract]
        d["visib_fract_min_visible"] = round(float(vis.min()), 4) if len(vis) else None
        d["visib_fract_max"] = round(float(v.max()), 4) if len(v) else None
        d["below_0.7_of_visible"] = round(float(np.mean(vis < 0.7)), 4) if len(vis) else None
    tp = layout.test_targets_path(root)
    if tp.is_file():
        out["test_targets"] = len(read_test_targets(tp))
    dp = layout.detections_dir(root) / DETECTIONS_NAME
    if dp.is_file():
        out["detections"] = len(read_detections(dp))
    return out
