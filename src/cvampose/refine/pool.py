"""The refinement of a whole split, an image a task, over worker processes (:class:`cvampose.workers.WorkerPool`).

Each worker builds the objects' :class:`RenderModel` once (Embree scenes cannot be sent between processes) and
reads each image itself, so a task carries only the image's path, its K and its detections' candidates.
One worker runs in this process, without a pool.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator, Mapping

import numpy as np

from cvampose.refine.config import RefineSettings
from cvampose.refine.refiner import Candidate, Refiner, RefineResult
from cvampose.settings import settings_dict

_REFINER: Refiner | None = None


@dataclass
class ImageJob:
    """One image's refinement: its file, K (3, 3), and per detection (bbox xywh (4,), obj_id, candidates)."""

    rgb_path: str
    K: np.ndarray
    detections: list[tuple[np.ndarray, int, list[Candidate]]]


def load_render_models(model_paths: Mapping[int, str | Path]) -> dict:
    """{obj_id: RenderModel} of mesh files (mm) by object id."""
    from cvampose.bop.models import load_model  # local: trimesh loads with the first model, not on import
    from cvampose.render.raycast import RenderModel  # local: embreex loads with the first model

    return {int(o): RenderModel(load_model(p, int(o))) for o, p in model_paths.items()}


def _init_worker(model_paths: dict[int, str], settings: dict) -> None:
    global _REFINER
    _REFINER = Refiner(load_render_models(model_paths), RefineSettings(**settings))


def refine_one(refiner: Refiner, rgb: np.ndarray, K: np.ndarray, bbox: np.ndarray, obj_id: int,
               candidates: list[Candidate]) -> RefineResult:
    """The refinement of one detection: what :func:`refine_images` does per detection."""
    return refiner.refine(rgb, K, bbox, obj_id, candidates)


def _run_job(per_detection: Callable, job: ImageJob) -> list:
    from cvampose.bop.images import read_rgb  # local: OpenCV loads in the worker that reads images

    rgb = read_rgb(job.rgb_path)
    return [per_detection(_REFINER, rgb, job.K, bbox, obj_id, cands) for bbox, obj_id, cands in job.detections]


def map_images(jobs: Iterable[ImageJob], model_paths: Mapping[int, str | Path], settings: RefineSettings,
               per_detection: Callable = refine_one, workers: int = 1) -> Iterator[list]:
    """Per job, in order, ``per_detection(refiner, rgb, K, bbox, obj_id, candidates)`` of each of its
    detections (a module-level function: it travels to the workers by name), over ``workers`` processes, each
    with one :class:`Refiner` of the meshes; one worker runs in this process."""
    paths = {int(o): str(p) for o, p in model_paths.items()}
    values = settings_dict(settings)
    task = functools.partial(_run_job, per_detection)
    if workers <= 1:
        _init_worker(paths, values)
        for job in jobs:
            yield task(job)
        return
    from cvampose.workers import WorkerPool  # local: multiprocessing only where workers run

    with WorkerPool(workers, _init_worker, (paths, values)) as pool:
        yield from pool.imap(task, jobs)


def refine_images(jobs: Iterable[ImageJob], model_paths: Mapping[int, str | Path], settings: RefineSettings,
                  workers: int = 1) -> Iterator[list[RefineResult]]:
    """Per job, in order, the :class:`RefineResult` of each of its detections, over ``workers`` processes."""
    return map_images(jobs, model_paths, settings, refine_one, workers)


__all__ = ["ImageJob", "refine_images", "map_images", "refine_one", "load_render_models"]
