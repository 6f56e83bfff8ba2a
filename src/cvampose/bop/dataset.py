"""``BopDataset``: one split of a BOP dataset folder, read lazily.

Construction reads only the camera file (``camera.json``; ``camera_primesense.json`` for T-LESS and HB,
``camera_uw.json`` for YCB-V) and ``models_info.json`` (both required). The dataset's name (the folder's, or
``dataset_name``) selects its :mod:`~cvampose.bop.conventions`: camera file, split folder (``test`` ->
``test_primesense`` for T-LESS), image files (ITODD: ``gray/*.tif``), VSD δ. Scenes are the six-digit
folders of the split, images the keys of each scene's ``scene_camera.json``; a scene's JSON files are read
once, on first use, and cached.
"""

from __future__ import annotations

import os
from pathlib import Path

from cvampose.bop import files, layout, models
from cvampose.bop.conventions import DatasetConventions, SplitFolder, conventions_for, name_from_root
from cvampose.bop.records import (
    Camera,
    GtInfo,
    GtPose,
    ImageAnnotations,
    ObjectInfo,
    ObjectModel,
    SceneCamera,
    TestTarget,
)
from cvampose.errors import CvamInputError

PathLike = str | os.PathLike


class BopDataset:
    """One split (``test``, ``train_pbr``, ...) of a BOP dataset folder ``root``.

    ``.name`` is the dataset's name (``dataset_name``, else the folder's), ``.conventions`` its
    :class:`~cvampose.bop.conventions.DatasetConventions`, ``.split`` the split *folder* (``split="test"`` on
    T-LESS gives ``test_primesense``; a dataset whose default folder is absent but has ``split`` itself keeps it).
    """

    def __init__(self, root: PathLike, split: str = "test", dataset_name: str | None = None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise CvamInputError(self.root, None, "dataset folder not found")
        self.name: str = dataset_name or name_from_root(self.root)
        self.conventions: DatasetConventions = conventions_for(self.name)
        self.split = self.conventions.resolve_split(split)
        if not layout.split_dir(self.root, self.split).is_dir() and layout.split_dir(self.root, split).is_dir():
            self.split = split
        self.camera: Camera = files.read_camera(self._camera_path())
        info_path = layout.find_models_info(self.root)
        if info_path is None:
            raise CvamInputError(layout.models_info_path(self.root), None,
                                 "file not found (nor models_eval/models_info.json)")
        self.models_info_path = info_path
        self.models_info: dict[int, ObjectInfo] = files.read_models_info(info_path)
        split_dir = layout.split_dir(self.root, self.split)
        if not split_dir.is_dir():
            present = sorted(p.name for p in self.root.iterdir() if p.is_dir())
            raise CvamInputError(split_dir, None, f"split folder not found (folders here: {', '.join(present)})")
        self.scene_ids: list[int] = layout.list_scene_ids(self.root, self.split)
        self._cameras: dict[int, dict[int, SceneCamera]] = {}
        self._gts: dict[int, dict[int, list[GtPose]] | None] = {}
        self._gt_infos: dict[int, dict[int, list[GtInfo]] | None] = {}
        self._models: dict[tuple[int, bool], ObjectModel] = {}

    def __repr__(self) -> str:
        return f"BopDataset({str(self.root)!r}, split={self.split!r}, dataset_name={self.name!r})"

    def _camera_path(self) -> Path:
        path = layout.camera_path(self.root, self.conventions.camera_file)
        if not path.is_file():
            present = sorted(p.name for p in self.root.glob("camera*.json"))
            raise CvamInputError(path, None, f"file not found (the camera file of dataset {self.name!r})"
                                 + (f" (present: {', '.join(present)}; --dataset-name sets the dataset)" if present else ""))
        return path

    @property
    def eval_models_info(self) -> dict[int, ObjectInfo]:
        """``models_eval/models_info.json`` (what BOP19 evaluation reads), else ``models_info``; read once."""
        if not hasattr(self, "_eval_info"):
            p = layout.models_info_path(self.root, eval=True)
            self._eval_info = files.read_models_info(p) if p.is_file() and p != self.models_info_path else self.models_info
        return self._eval_info

    @property
    def split_folder(self) -> SplitFolder:
        """The tabulated facts of this split folder (image size, modality, image and depth suffixes)."""
        return self.conventions.folder(self.split)

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) px of the split's images: the table's for a known dataset, else the camera file's.
        The BOP19 MSPD thresholds scale with this width."""
        return self.split_folder.size_wh or (int(self.camera.width), int(self.camera.height))

    @property
    def vsd_delta(self) -> float:
        """The VSD misalignment tolerance δ of the dataset in mm (ITODD 5, else 15)."""
        return float(self.conventions.vsd_delta)

    @property
    def results_split(self) -> str:
        """The SPLIT part of this split's results file name ``METHOD_DATASET-SPLIT.csv`` (``test`` for T-LESS'
        ``test_primesense``, ``test-kinect`` for ``test_kinect``)."""
        return self.conventions.results_split(self.split)

    @property
    def obj_ids(self) -> list[int]:
        """Object ids of ``models_info.json``, sorted."""
        return sorted(self.models_info)

    # -- per-scene JSON, cached ------------------------------------------------------------------

    def _check_scene(self, scene_id: int) -> None:
        if scene_id not in self.scene_ids:
            raise CvamInputError(
                layout.scene_dir(self.root, self.split, scene_id), None, f"no such scene in split {self.split!r}"
            )

    def scene_cameras(self, scene_id: int) -> dict[int, SceneCamera]:
        """``scene_camera.json`` of a scene as ``{im_id: SceneCamera}`` (read once)."""
        if scene_id not in self._cameras:
            self._check_scene(scene_id)
            self._cameras[scene_id] = files.read_scene_camera(layout.scene_camera_path(self.root, self.split, scene_id))
        return self._cameras[scene_id]

    def scene_gt(self, scene_id: int) -> dict[int, list[GtPose]] | None:
        """``scene_gt.json`` of a scene, or None if the split has no GT there (read once)."""
        if scene_id not in self._gts:
            self._check_scene(scene_id)
            p = layout.scene_gt_path(self.root, self.split, scene_id)
            self._gts[scene_id] = files.read_scene_gt(p) if p.is_file() else None
        return self._gts[scene_id]

    def scene_gt_info(self, scene_id: int) -> dict[int, list[GtInfo]] | None:
        """``scene_gt_info.json`` of a scene, or None if absent (read once)."""
        if scene_id not in self._gt_infos:
            self._check_scene(scene_id)
            p = layout.scene_gt_info_path(self.root, self.split, scene_id)
            self._gt_infos[scene_id] = files.read_scene_gt_info(p) if p.is_file() else None
        return self._gt_infos[scene_id]

    # -- images ----------------------------------------------------------------------------------

    def image_ids(self, scene_id: int) -> list[int]:
        """Image ids of a scene (the keys of its ``scene_camera.json``), sorted."""
        return sorted(self.scene_cameras(scene_id))

    def images(self) -> list[tuple[int, int]]:
        """Every ``(scene_id, im_id)`` of the split, sorted."""
        return [(s, i) for s in self.scene_ids for i in self.image_ids(s)]

    def annotations(self, scene_id: int, im_id: int) -> ImageAnnotations:
        """Camera, GT poses and GT infos of one image (gts empty, gt_infos None where the split has none)."""
        cams = self.scene_cameras(scene_id)
        if im_id not in cams:
            raise CvamInputError(
                layout.scene_camera_path(self.root, self.split, scene_id), f'["{im_id}"]', "no such image"
            )
        gt = self.scene_gt(scene_id)
        info = self.scene_gt_info(scene_id)
        gts = list(gt.get(im_id, [])) if gt is not None else []
        infos = None
        if info is not None:
            infos = list(info.get(im_id, []))
            if len(infos) != len(gts):
                raise CvamInputError(
                    layout.scene_gt_info_path(self.root, self.split, scene_id),
                    f'["{im_id}"]',
                    f"{len(infos)} entries but scene_gt.json has {len(gts)}",
                )
        return ImageAnnotations(scene_id=scene_id, im_id=im_id, camera=cams[im_id], gts=gts, gt_infos=infos)

    def find_image(self, scene_id: int, im_id: int) -> Path | None:
        """The image file of ``(scene, im)``, the dataset's own kind first (``rgb/*.png``, PBR ``rgb/*.jpg``,
        ITODD ``gray/*.tif``), then any other rgb/gray png/jpg/tif; None if there is none."""
        f = self.split_folder
        return layout.find_image_path(self.root, self.split, scene_id, im_id, (f.modality, f.image_ext))

    def rgb_path(self, scene_id: int, im_id: int) -> Path:
        """The image of ``(scene, im)`` (see :meth:`find_image`; grey images are read as three channels)."""
        p = self.find_image(scene_id, im_id)
        if p is None:
            f = self.split_folder
            missing = layout.image_path(self.root, self.split, scene_id, im_id, f.modality, f.image_ext)
            raise CvamInputError(missing.with_suffix(""), None,
                                 f"{f.modality} image not found (no rgb/ or gray/ file with suffix .png, .jpg or .tif)")
        return p

    def depth_path(self, scene_id: int, im_id: int) -> Path:
        """``depth/{im:06d}.png`` (ITODD ``.tif``) of ``(scene, im)``, whichever suffix exists (may not exist:
        not every split has depth)."""
        return layout.find_depth_path(self.root, self.split, scene_id, im_id, self.split_folder.depth_ext)

    def mask_path(self, scene_id: int, im_id: int, gt_idx: int) -> Path:
        """``mask/{im:06d}_{gt:06d}.png``: the full silhouette of GT instance ``gt_idx``."""
        return layout.mask_path(self.root, self.split, scene_id, im_id, gt_idx)

    def mask_visib_path(self, scene_id: int, im_id: int, gt_idx: int) -> Path:
        """``mask_visib/{im:06d}_{gt:06d}.png``: the visible part of GT instance ``gt_idx``."""
        return layout.mask_visib_path(self.root, self.split, scene_id, im_id, gt_idx)

    # -- models and targets ----------------------------------------------------------------------

    def model_path(self, obj_id: int, eval: bool = False) -> Path:
        """``models[_eval]/obj_{id:06d}.ply`` (or ``.obj`` if only that exists)."""
        p = layout.model_path(self.root, obj_id, eval)
        if not p.is_file():
            alt = layout.model_path(self.root, obj_id, eval, suffix=".obj")
            if alt.is_file():
                return alt
        return p

    def load_model(self, obj_id: int, eval: bool = False) -> ObjectModel:
        """The 3D model of ``obj_id`` (mm) from ``models/`` or ``models_eval/``, loaded once and cached."""
        key = (int(obj_id), bool(eval))
        if key not in self._models:
            if obj_id not in self.models_info:
                raise CvamInputError(self.models_info_path, f'["{obj_id}"]', "unknown obj_id")
            self._models[key] = models.load_model(self.model_path(obj_id, eval), obj_id)
        return self._models[key]

    def test_targets(self, filename: str = layout.TEST_TARGETS_BOP19) -> list[TestTarget]:
        """The BOP19 test targets of the dataset (``ROOT/test_targets_bop19.json``)."""
        return files.read_test_targets(layout.test_targets_path(self.root, filename))
