"""The BOP folder and file names, in one place, so nobody else formats ``{:06d}`` names.

A BOP dataset folder looks like::

    ROOT/camera.json
    ROOT/models/obj_000001.ply, models_info.json      (models_eval/ likewise)
    ROOT/test_targets_bop19.json
    ROOT/{split}/{scene:06d}/scene_camera.json, scene_gt.json, scene_gt_info.json
    ROOT/{split}/{scene:06d}/rgb/{im:06d}.png|jpg, depth/{im:06d}.png   (ITODD: gray/{im:06d}.tif, depth .tif)
    ROOT/{split}/{scene:06d}/mask/{im:06d}_{gt:06d}.png, mask_visib/{im:06d}_{gt:06d}.png

Every function takes and returns :class:`pathlib.Path` (any ``os.PathLike`` or ``str`` is accepted).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

PathLike = str | os.PathLike

RGB_SUFFIXES = (".png", ".jpg")  # the order in which an existing rgb file is looked for
IMAGE_MODALITIES = ("rgb", "gray")  # image folders of a scene
IMAGE_SUFFIXES = (".png", ".jpg", ".tif")
DEPTH_SUFFIXES = (".png", ".tif")
TEST_TARGETS_BOP19 = "test_targets_bop19.json"

_ID_RE = re.compile(r"^\d{6}$")


def id_name(i: int) -> str:
    """The six-digit zero-padded name of a scene or image id (``2 -> "000002"``)."""
    i = int(i)
    if i < 0:
        raise ValueError(f"BOP ids are non-negative, got {i}")
    return f"{i:06d}"


def is_id_name(name: str) -> bool:
    """Whether ``name`` is a six-digit BOP id name such as ``000002``."""
    return bool(_ID_RE.match(name))


def image_name(im_id: int, suffix: str = ".png") -> str:
    """``{im:06d}{suffix}``: the file name of an rgb/depth image."""
    return f"{id_name(im_id)}{suffix}"


def mask_name(im_id: int, gt_idx: int) -> str:
    """``{im:06d}_{gt:06d}.png``: the file name of one instance mask."""
    return f"{id_name(im_id)}_{id_name(gt_idx)}.png"


def model_name(obj_id: int, suffix: str = ".ply") -> str:
    """``obj_{id:06d}.ply``: the file name of an object model."""
    return f"obj_{id_name(obj_id)}{suffix}"


def camera_path(root: PathLike, filename: str = "camera.json") -> Path:
    """``ROOT/camera.json`` (``camera_primesense.json`` for T-LESS and HB, ``camera_uw.json`` for YCB-V)."""
    return Path(root) / filename


def models_dir(root: PathLike, eval: bool = False) -> Path:
    """``ROOT/models`` or ``ROOT/models_eval``."""
    return Path(root) / ("models_eval" if eval else "models")


def models_info_path(root: PathLike, eval: bool = False) -> Path:
    """``ROOT/models[_eval]/models_info.json``."""
    return models_dir(root, eval) / "models_info.json"


def find_models_info(root: PathLike) -> Path | None:
    """``models/models_info.json`` if present, else ``models_eval/models_info.json``, else None."""
    for path in (models_info_path(root), models_info_path(root, eval=True)):
        if path.is_file():
            return path
    return None


def model_path(root: PathLike, obj_id: int, eval: bool = False, suffix: str = ".ply") -> Path:
    """``ROOT/models[_eval]/obj_{id:06d}.ply``."""
    return models_dir(root, eval) / model_name(obj_id, suffix)


def test_targets_path(root: PathLike, filename: str = TEST_TARGETS_BOP19) -> Path:
    """``ROOT/test_targets_bop19.json`` (or another targets file name)."""
    return Path(root) / filename


def detections_dir(root: PathLike) -> Path:
    """``ROOT/detections``: where default-detection JSON files are looked for."""
    return Path(root) / "detections"


def split_dir(root: PathLike, split: str) -> Path:
    """``ROOT/{split}`` (``test``, ``train_pbr``, ...)."""
    return Path(root) / split


def scene_dir(root: PathLike, split: str, scene_id: int) -> Path:
    """``ROOT/{split}/{scene:06d}``."""
    return split_dir(root, split) / id_name(scene_id)


def scene_camera_path(root: PathLike, split: str, scene_id: int) -> Path:
    """``.../{scene:06d}/scene_camera.json``."""
    return scene_dir(root, split, scene_id) / "scene_camera.json"


def scene_gt_path(root: PathLike, split: str, scene_id: int) -> Path:
    """``.../{scene:06d}/scene_gt.json``."""
    return scene_dir(root, split, scene_id) / "scene_gt.json"


def scene_gt_info_path(root: PathLike, split: str, scene_id: int) -> Path:
    """``.../{scene:06d}/scene_gt_info.json``."""
    return scene_dir(root, split, scene_id) / "scene_gt_info.json"


def rgb_path(root: PathLike, split: str, scene_id: int, im_id: int, suffix: str = ".png") -> Path:
    """``.../{scene:06d}/rgb/{im:06d}.png`` (``suffix=".jpg"`` for PBR images)."""
    return scene_dir(root, split, scene_id) / "rgb" / image_name(im_id, suffix)


def image_path(root: PathLike, split: str, scene_id: int, im_id: int, modality: str, suffix: str) -> Path:
    """``.../{scene:06d}/{modality}/{im:06d}{suffix}``: ``rgb/000003.png``, ``gray/000003.tif``."""
    return scene_dir(root, split, scene_id) / modality / image_name(im_id, suffix)


def depth_path(root: PathLike, split: str, scene_id: int, im_id: int, suffix: str = ".png") -> Path:
    """``.../{scene:06d}/depth/{im:06d}.png`` (16-bit PNG; ITODD: ``.tif``)."""
    return scene_dir(root, split, scene_id) / "depth" / image_name(im_id, suffix)


def mask_path(root: PathLike, split: str, scene_id: int, im_id: int, gt_idx: int) -> Path:
    """``.../{scene:06d}/mask/{im:06d}_{gt:06d}.png``: the full (un-occluded) silhouette."""
    return scene_dir(root, split, scene_id) / "mask" / mask_name(im_id, gt_idx)


def mask_visib_path(root: PathLike, split: str, scene_id: int, im_id: int, gt_idx: int) -> Path:
    """``.../{scene:06d}/mask_visib/{im:06d}_{gt:06d}.png``: the visible part of the instance."""
    return scene_dir(root, split, scene_id) / "mask_visib" / mask_name(im_id, gt_idx)


def find_rgb_path(root: PathLike, split: str, scene_id: int, im_id: int) -> Path | None:
    """The existing rgb file of an image (``.png`` tried first, then ``.jpg``), or None if neither exists."""
    for suffix in RGB_SUFFIXES:
        p = rgb_path(root, split, scene_id, im_id, suffix)
        if p.is_file():
            return p
    return None


def find_image_path(root: PathLike, split: str, scene_id: int, im_id: int,
                    prefer: tuple[str, str] = ("rgb", ".png")) -> Path | None:
    """The existing image file of an image: ``prefer`` (modality, suffix) first, then every other
    modality and suffix in the order of IMAGE_MODALITIES and IMAGE_SUFFIXES; None if there is none."""
    order = [prefer] + [(m, s) for m in IMAGE_MODALITIES for s in IMAGE_SUFFIXES if (m, s) != prefer]
    for modality, suffix in order:
        p = image_path(root, split, scene_id, im_id, modality, suffix)
        if p.is_file():
            return p
    return None


def find_depth_path(root: PathLike, split: str, scene_id: int, im_id: int, prefer: str = ".png") -> Path:
    """The existing depth file of an image (``prefer`` suffix first); the preferred path if none exists."""
    for suffix in (prefer,) + tuple(s for s in DEPTH_SUFFIXES if s != prefer):
        p = depth_path(root, split, scene_id, im_id, suffix)
        if p.is_file():
            return p
    return depth_path(root, split, scene_id, im_id, prefer)


def list_scene_ids(root: PathLike, split: str) -> list[int]:
    """Scene ids of a split: the sorted six-digit folder names under ``ROOT/{split}``."""
    d = split_dir(root, split)
    if not d.is_dir():
        return []
    return sorted(int(p.name) for p in d.iterdir() if p.is_dir() and is_id_name(p.name))
