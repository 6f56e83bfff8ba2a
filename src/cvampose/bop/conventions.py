"""What differs between the BOP datasets, as data: object ids, camera file, split folders, image files, VSD δ.

The facts are those of the BOP toolkit (``bop_toolkit_lib/dataset_params.py``, ``eval_bop19_pose.py``) and
the BOP website, written here as one table. A dataset folder's name (``lmo``, ``tless``, ``ycbv``, ...)
selects its row; ``--dataset-name`` overrides it; an unknown name gets :data:`FALLBACK` (today's LM-O-like
defaults) and one logged warning.

Split names follow the toolkit: a split (``train``, ``val``, ``test``) and an optional split type, the folder
being ``SPLIT_TYPE`` (``test_primesense``, ``train_pbr``). ``--split test`` on T-LESS resolves to the
dataset's default type (``test_primesense``) as the toolkit's ``get_split_params`` does; an explicit folder
name (``--split test_kinect``) is taken as it is.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("cvampose")

PathLike = str | os.PathLike

VSD_DELTA_MM = 15.0  # the toolkit's VSD misalignment tolerance; ITODD's is 5 mm
SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class SplitFolder:
    """One split folder of a dataset: its image size (px) and its image files (modality, suffixes)."""

    size_wh: tuple[int, int] | None  # None: not tabulated (camera.json's size is used)
    modality: str = "rgb"  # "rgb" or "gray": the image folder inside a scene
    image_ext: str = ".png"  # suffix of the image files
    depth_ext: str = ".png"  # suffix of the depth files


@dataclass(frozen=True)
class DatasetConventions:
    """How one BOP dataset lays out its files and how BOP19 evaluates it."""

    name: str
    obj_ids: tuple[int, ...]  # every object of the dataset (a folder may hold a subset)
    camera_file: str  # the root camera file of the default sensor
    folders: dict[str, SplitFolder]  # split folder name -> its size and image files
    default_types: dict[str, str] = field(default_factory=dict)  # split -> default split type
    vsd_delta: float = VSD_DELTA_MM  # mm
    known: bool = True  # False for the fallback of an unknown name

    def resolve_split(self, split: str) -> str:
        """The folder of ``split``: ``test`` -> ``test_primesense`` for T-LESS; an explicit folder unchanged."""
        if split in self.folders:
            return split
        kind = self.default_types.get(split)
        return f"{split}_{kind}" if kind else split

    def folder(self, split_folder: str) -> SplitFolder:
        """The tabulated facts of a split folder; an untabulated one gets the dataset's usual files."""
        if split_folder in self.folders:
            return self.folders[split_folder]
        base = next(iter(self.folders.values()), SplitFolder(None))
        pbr = split_folder.endswith("_pbr")
        return SplitFolder(None, "rgb" if pbr else base.modality, ".jpg" if pbr else base.image_ext,
                           ".png" if pbr else base.depth_ext)

    def split_parts(self, split_folder: str) -> tuple[str, str | None]:
        """``(split, split_type)`` of a folder as the toolkit's results file names give them: ``test_primesense``
        -> ``("test", "primesense")``; a dataset's default type is implied, so T-LESS' test folder gives
        ``("test", None)`` and results are named ``METHOD_tless-test.csv``."""
        split, _, kind = split_folder.partition("_")
        if not kind:
            return split, None
        if self.default_types.get(split) == kind:
            return split, None
        return split, kind

    def results_split(self, split_folder: str) -> str:
        """The ``SPLIT`` part of ``METHOD_DATASET-SPLIT.csv`` for a folder: ``test``, ``test-kinect``, ``train-pbr``."""
        split, kind = self.split_parts(split_folder)
        return split if kind is None else f"{split}-{kind}"


def _folders(size: tuple[int, int] | None, names: tuple[str, ...], **kw) -> dict[str, SplitFolder]:
    """Split folders sharing one size; ``*_pbr`` folders get the PBR files (jpg rgb, png depth)."""
    out = {}
    for n in names:
        if n.endswith("_pbr"):
            out[n] = SplitFolder(size, "rgb", ".jpg", ".png")
        else:
            out[n] = SplitFolder(size, **kw)
    return out


_VGA = (640, 480)


def _table() -> dict[str, DatasetConventions]:
    r = lambda a, b: tuple(range(a, b + 1))  # noqa: E731 - inclusive id ranges, as the website lists them
    rows = [
        DatasetConventions("lm", r(1, 15), "camera.json", _folders(_VGA, ("train", "train_pbr", "test"))),
        DatasetConventions("lmo", (1, 5, 6, 8, 9, 10, 11, 12), "camera.json",
                           _folders(_VGA, ("train", "train_pbr", "test"))),
        DatasetConventions(
            "tless", r(1, 30), "camera_primesense.json",
            {
                "train_primesense": SplitFolder((400, 400)), "train_kinect": SplitFolder((400, 400)),
                "train_canon": SplitFolder((1900, 1900)), "train_render_reconst": SplitFolder((1280, 1024)),
                "train_pbr": SplitFolder((720, 540), "rgb", ".jpg"),
                "test_primesense": SplitFolder((720, 540)), "test_kinect": SplitFolder((720, 540)),
                "test_canon": SplitFolder((2560, 1920)),
            },
            default_types={"train": "primesense", "test": "primesense"},
        ),
        DatasetConventions(
            "itodd", r(1, 28), "camera.json",
            {**_folders((1280, 960), ("val", "test"), modality="gray", image_ext=".tif", depth_ext=".tif"),
             "train_pbr": SplitFolder((1280, 960), "rgb", ".jpg")},
            vsd_delta=5.0,
        ),
        DatasetConventions(
            "hb", r(1, 33), "camera_primesense.json",
            {"train_pbr": SplitFolder(_VGA, "rgb", ".jpg"),
             "val_primesense": SplitFolder(_VGA), "test_primesense": SplitFolder(_VGA),
             "val_kinect": SplitFolder((1920, 1080)), "test_kinect": SplitFolder((1920, 1080))},
            default_types={"val": "primesense", "test": "primesense"},
        ),
        DatasetConventions("icbin", r(1, 2), "camera.json", _folders(_VGA, ("train", "train_pbr", "test"))),
        DatasetConventions("tudl", r(1, 3), "camera.json",
                           _folders(_VGA, ("train_render", "train_real", "train_pbr", "test")),
                           default_types={"train": "render"}),
        DatasetConventions("tyol", r(1, 21), "camera.json", _folders(_VGA, ("train", "test"))),
        DatasetConventions("ruapc", r(1, 14), "camera.json", _folders(_VGA, ("train", "test"))),
        DatasetConventions("icmi", r(1, 6), "camera.json", _folders(_VGA, ("train", "test"))),
        DatasetConventions("ycbv", r(1, 21), "camera_uw.json",
                           _folders(_VGA, ("train_real", "train_synt", "train_pbr", "test")),
                           default_types={"train": "real"}),
        DatasetConventions("hope", r(1, 28), "camera.json", _folders((1920, 1080), ("val", "test"))),
        DatasetConventions("hopev2", r(1, 28), "camera.json", _folders((1920, 1080), ("train_pbr", "val", "test"))),
        DatasetConventions("handal", r(1, 40), "camera.json",
                           _folders((1920, 1440), ("train_pbr", "val", "test"), image_ext=".jpg")),
    ]
    return {c.name: c for c in rows}


DATASETS: dict[str, DatasetConventions] = _table()

FALLBACK = DatasetConventions("", (), "camera.json", _folders(None, ("train_pbr", "test")), known=False)

_warned: set[str] = set()


def conventions_for(name: str) -> DatasetConventions:
    """The conventions of dataset ``name``; an unknown name gets LM-O-like defaults and one logged warning."""
    if name in DATASETS:
        return DATASETS[name]
    if name not in _warned:
        _warned.add(name)
        log.warning("dataset name %r is not a known BOP dataset (%s): using LM-O-like conventions "
                    "(camera.json, rgb .png/.jpg images, VSD delta 15 mm); --dataset-name sets the name",
                    name, ", ".join(DATASETS))
    return DatasetConventions(name, FALLBACK.obj_ids, FALLBACK.camera_file, FALLBACK.folders, known=False)


def name_from_root(root: PathLike) -> str:
    """A dataset's name as the toolkit reads it: the folder's name (``/data/bop/tless`` -> ``tless``), as the
    user wrote it: a symlink ``tless`` to ``tless_base`` is ``tless`` (``.`` and ``..`` are made absolute
    first, without following links)."""
    return Path(os.path.abspath(root)).name
