"""What both evaluation protocols share: the per-process error context and the projected centre.

:class:`ErrorContext` holds the dataset and, built on first use per object, its eval model's vertices,
symmetries, diameter and ray-casting model; :func:`project_centre` is the pinhole projection of a
translation that the per-target records report. Used by :mod:`cvampose.eval.bop19` and
:mod:`cvampose.eval.paper`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cvampose.bop.symmetries import symmetry_transforms
from cvampose.errors import CvamInputError
from cvampose.render.raycast import RenderModel

__all__ = ["ErrorContext", "project_centre"]


class ErrorContext:
    """What computing errors needs, built once per process: the dataset, eval models, symmetries, BVHs."""

    def __init__(self, dataset, vsd_delta: float, max_sym_disc_step: float):
        self.dataset = dataset
        self.vsd_delta = vsd_delta
        self.max_sym_disc_step = max_sym_disc_step
        self._objects: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, float]] = {}
        self._render_models: dict[int, Any] = {}

    def object(self, obj_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(vertices (N,3) mm, R_syms (S,3,3), t_syms (S,3), diameter mm) of an eval model."""
        if obj_id not in self._objects:
            info = self.dataset.eval_models_info.get(obj_id)
            if info is None:
                raise CvamInputError(self.dataset.root, f"models_info obj_id {obj_id}", "object not in models_info.json")
            model = self.dataset.load_model(obj_id, eval=True)
            R_syms, t_syms = symmetry_transforms(info, max_sym_disc_step=self.max_sym_disc_step)
            self._objects[obj_id] = (
                np.asarray(model.vertices, dtype=np.float64),
                np.asarray(R_syms, dtype=np.float64).reshape(-1, 3, 3),
                np.asarray(t_syms, dtype=np.float64).reshape(-1, 3),
                float(info.diameter),
            )
        return self._objects[obj_id]

    def render_model(self, obj_id: int):
        """The ray-casting model of an eval model (for VSD), built on first use."""
        if obj_id not in self._render_models:
            self._render_models[obj_id] = RenderModel(self.dataset.load_model(obj_id, eval=True))
        return self._render_models[obj_id]


def project_centre(K: np.ndarray, t: np.ndarray) -> list[float] | None:
    """The pixel [u, v] that ``K`` projects the translation ``t`` (mm) to; None behind the camera plane
    (t_z = 0) or for a non-finite t."""
    if t[2] == 0 or not np.all(np.isfinite(t)):
        return None
    x = K @ t
    return [float(x[0] / x[2]), float(x[1] / x[2])]
