"""What a :class:`cvampose.inference.predict.Predictor` needs to refine its poses (:mod:`cvampose.refine`):
the settings (a recipe's ``refine`` section), the objects' model files and, for CVAM-Pose's candidates, the
run's codebook; the candidates of a batch of detections; the refinement of one image's poses in this process.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from cvampose.data.store import read_manifest
from cvampose.errors import CvamInputError
from cvampose.inference.candidates import cvam_candidates, decoded_hypotheses, lut_candidates
from cvampose.recipes import load_recipe, recipe_names
from cvampose.refine.config import RefineSettings
from cvampose.refine.pool import load_render_models
from cvampose.refine.refiner import Candidate, Refiner, RefineResult
from cvampose.run.folder import Run

log = logging.getLogger(__name__)


def run_recipe_name(run: Run) -> str | None:
    """The name of the recipe the run was trained with, where it is one this package ships (else None: the
    default recipe)."""
    name = (run.config.value("recipe", {}) or {}).get("name")
    return name if name in recipe_names() else None


def run_refine_settings(run: Run) -> RefineSettings:
    """The ``refine`` settings of the recipe the run was trained with (the default recipe's where the run
    names none this package ships)."""
    return load_recipe(run_recipe_name(run)).resolved("refine")


def folder_model_paths(folder: str | Path, obj_ids: Sequence[int]) -> dict[int, Path]:
    """{obj_id: mesh file} of a models folder (a BOP ``models/``, or PLY/OBJ meshes named or listed as
    :func:`cvampose.bop.model_checks.model_files` reads them) for the objects ``obj_ids`` it has."""
    from cvampose.bop.model_checks import model_files  # local: trimesh and scipy load with the meshes

    files, _, _ = model_files(folder)
    wanted = {int(o) for o in obj_ids}
    return {o: p for o, p in files if o in wanted}


def dataset_model_paths(dataset: Any, obj_ids: Sequence[int]) -> dict[int, Path]:
    """{obj_id: mesh file} of a BopDataset's ``models/`` for the objects ``obj_ids`` that have one."""
    paths = {int(o): dataset.model_path(int(o)) for o in obj_ids}
    return {o: p for o, p in paths.items() if p.is_file()}


def training_models_folder(run: Run) -> Path | None:
    """The ``models/`` folder of the dataset the run's training store was cut from, where it still exists."""
    manifest = read_manifest(run.store_root() / "train")
    source = (manifest or {}).get("source") or {}
    folder = Path(source["dataset"]) / "models" if isinstance(source.get("dataset"), str) else None
    return folder if folder is not None and folder.is_dir() else None


class Refinement:
    """The refinement of one Predictor: ``settings``, ``model_paths`` ({obj_id: mesh file}) and a loader of
    the run's codebook (the LUT's nearest training poses are CVAM-Pose's candidates too)."""

    def __init__(self, settings: RefineSettings, model_paths: Mapping[int, str | Path] | None = None,
                 codebook: Callable[[], Any] | None = None):
        settings.validate()  # a library caller's settings are checked as the flags are
        self.settings = settings
        self.model_paths = {int(o): Path(p) for o, p in (model_paths or {}).items()}
        self._codebook_loader, self._codebook = codebook, None
        self._refiner: Refiner | None = None

    def with_models(self, model_paths: Mapping[int, str | Path]) -> "Refinement":
        """The same refinement with other model files."""
        return Refinement(self.settings, model_paths, self._codebook_loader)

    def codebook(self) -> Any:
        """The run's LUT codebook (loaded on first use), or None where the Predictor has no run."""
        if self._codebook is None and self._codebook_loader is not None:
            self._codebook = self._codebook_loader()
        return self._codebook

    def candidates(self, predictor: Any, mu: torch.Tensor, labels: np.ndarray, obj_ids: np.ndarray,
                   boxes: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> list[list[Candidate]]:
        """Per detection its candidates (:mod:`cvampose.inference.candidates`) for the predictor's method."""
        s = self.settings
        if predictor.method == "lut":
            R_n, t_n, valid = predictor.lut.neighbours(mu, obj_ids, boxes, K, s.candidate_neighbours)
            return lut_candidates(R_n, t_n, valid)
        R_modes = None
        k = min(s.candidate_modes, predictor.heads.rotation.max_hypotheses)
        if k > 0:
            R_modes, _ = decoded_hypotheses(predictor.heads, predictor.coding, mu, predictor._labels_onehot(labels),
                                            boxes, K, k)
        R_n, valid = None, None
        lut = self.codebook()
        if lut is not None:
            R_n, _, valid = lut.neighbours(mu, obj_ids, boxes, K, s.candidate_neighbours)
        return cvam_candidates(R, t, R_modes, R_n, valid)

    def refine_here(self, rgb: np.ndarray, K: np.ndarray, boxes: Sequence[np.ndarray], obj_ids: Sequence[int],
                    candidates: Sequence[list[Candidate]]) -> list[RefineResult]:
        """Refine one image's detections in this process (the render models built on first use)."""
        if self._refiner is None:
            self._refiner = Refiner(load_render_models(self.model_paths), self.settings)
        return [self._refiner.refine(rgb, K, b, int(o), c) for b, o, c in zip(boxes, obj_ids, candidates)]


def apply_result(pose: dict, result: RefineResult) -> dict:
    """``pose`` (a Predictor's dict) with the refined R, t and a ``refine`` record; ``unrefined`` keeps its own.
    Its ``hypotheses`` (the rotation head's) move to the refined t: every hypothesis is at its pose's t."""
    pose = {**pose, "unrefined": {"R": pose["R"], "t": pose["t"]}}
    pose["R"], pose["t"] = np.asarray(result.R, np.float64), np.asarray(result.t, np.float64)
    if "hypotheses" in pose:
        pose["hypotheses"] = [{**h, "t": pose["t"]} for h in pose["hypotheses"]]
    pose["refine"] = {"score": result.score, "source": result.source, "verified_score": result.verified_score,
                      "skipped": result.skipped, "renders": result.renders, "seconds": result.seconds}
    return pose


def require_models(refinement: Refinement, obj_ids: Sequence[int], where: str) -> None:
    """A CvamInputError where none of ``obj_ids`` has a model to refine with (a refinement asked for); a
    logged note for each object without one (its poses stay the unrefined ones)."""
    have = set(refinement.model_paths)
    missing = sorted({int(o) for o in obj_ids} - have)
    if not have:
        raise CvamInputError(None, "refine", f"needs the objects' models, and {where} has none of objects "
                             f"{sorted({int(o) for o in obj_ids})}: give a models folder, or --no-refine")
    if missing:
        log.warning("no model of objects %s in %s: their poses are not refined", missing, where)


__all__ = ["Refinement", "run_recipe_name", "run_refine_settings", "folder_model_paths", "dataset_model_paths", "training_models_folder",
           "apply_result", "require_models"]
