"""What the trainers share: the objects' symmetry rotations for the rotation loss and the store rows with a
full ground-truth pose (used by ``train heads`` and by the pose-aware ``train cvae``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from cvampose.bop import layout
from cvampose.bop.files import read_models_info
from cvampose.bop.symmetries import symmetry_transforms
from cvampose.errors import CvamInputError
from cvampose.fileio import read_json

__all__ = ["rotation_symmetries", "gt_pose_rows"]


def rotation_symmetries(store_root: Path, objects: list[int], step_deg: float = 10.0) -> tuple[list[torch.Tensor], str]:
    """Per label the (S_l, 3, 3) symmetry rotations (identity first) from the store's source dataset's
    models_info, and a note. Continuous symmetries are sampled every ``step_deg``. Without models_info
    (e.g. a moved dataset) every object gets the identity only: the published plain L1."""
    eye = [torch.eye(3)[None] for _ in objects]
    try:
        source = read_json(store_root / "train" / "manifest.json").get("source", {})
        root = Path(source["dataset"])
    except (CvamInputError, KeyError, TypeError):
        return eye, "no source dataset in the store manifest: no symmetries known"
    info_path = layout.find_models_info(root)
    if info_path is None:
        return eye, f"{root}: no models_info.json: no symmetries known"
    infos = read_models_info(info_path)
    per = [torch.from_numpy(symmetry_transforms(infos[o], np.radians(step_deg) / 2)[0]).float()
           if o in infos else torch.eye(3)[None] for o in objects]
    n_sym = sum(len(r) > 1 for r in per)
    return per, f"symmetry-aware rotation loss and angles ({n_sym} symmetric objects, from {info_path})"


def gt_pose_rows(R: np.ndarray, t: np.ndarray, centre: np.ndarray, bbox: np.ndarray, label: np.ndarray) -> np.ndarray:
    """(N,) bool: the store rows the heads (and the pose-aware CVAE) can learn from: a finite GT rotation,
    translation, projected centre and box, and a known object."""
    return (np.isfinite(R).all((1, 2)) & np.isfinite(t).all(1) & np.isfinite(centre).all(1)
            & np.isfinite(bbox).all(1) & (label >= 0))
