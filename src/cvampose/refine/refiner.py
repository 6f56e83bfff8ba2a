"""The refinement of one detection: its candidate poses verified against the image, the best one refined.

1. **Verify.** Every candidate is rendered once in a small window (``verify_size`` px, one ray a pixel) and
   scored (:class:`cvampose.refine.score.PoseScore`); the ``verify_align`` best get their translation
   aligned (a compass search over the projected centre and the depth on moved hits) and the highest aligned
   score wins.
2. **Refine.** From that pose a compass search over all six dimensions: first in the verification window
   with its rotations rendered, until the step is ``coarse_scale`` of the first; then in a finer window
   (``refine_size`` px, ``supersample`` rays a side) on moved hits, down to ``min_scale``
   (:func:`cvampose.refine.search.compass_search`).

Each search keeps only rendered rises, so the refined pose never scores below the verified one in the
windows it was compared in, nor the verified one below the best candidate as first rendered.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from cvampose.refine.config import RefineSettings
from cvampose.refine.score import PoseScore
from cvampose.refine.search import ALL_DIMS, TRANSLATION_DIMS, compass_search
from cvampose.refine.window import Window, cut_window, window_fraction_valid, window_square
from cvampose.render.raycast import RenderModel

ROTATION_DIMS = (3, 4, 5)
ALIGN_MIN_SCALE = 0.25  # the translation alignment of a candidate: two halvings of its first step
ALIGN_RENDERS = 3
MIN_VALID_SHARE = 0.25  # a window less inside the image than this is not scored: the pose is kept as it is


@dataclass(frozen=True)
class Candidate:
    """A pose to verify: R_m2c (3, 3), t_m2c (3,) mm and where it came from (``head``, ``mode``, ``lut``)."""

    R: np.ndarray
    t: np.ndarray
    source: str


@dataclass
class RefineResult:
    """What :meth:`Refiner.refine` found for one detection: the pose, its score in the last window it was
    scored in (nan where skipped), the candidate it started from, the verified pose, and the cost."""

    R: np.ndarray
    t: np.ndarray
    score: float
    source: str
    verified_R: np.ndarray
    verified_t: np.ndarray
    verified_score: float
    renders: int = 0
    moves: int = 0
    seconds: float = 0.0
    skipped: str = ""  # why the first candidate was kept as it came ("" where the detection was scored)


def search_steps(size: int, context: float, translation: float, rotation_deg: float) -> np.ndarray:
    """(6,) first steps of the search in a ``size`` px window: the centre by ``translation`` x the box side
    (in window px), the depth by ``translation`` (log), each rotation by ``rotation_deg`` degrees."""
    side = size / context
    r = math.radians(rotation_deg)
    return np.array([translation * side, translation * side, translation, r, r, r])


class Refiner:
    """Verifies and refines candidate poses of detections with the objects' models (a :class:`RenderModel`
    per obj_id) and :class:`RefineSettings`."""

    def __init__(self, models: Mapping[int, RenderModel], settings: RefineSettings | None = None):
        self.models = dict(models)
        self.settings = settings or RefineSettings(refine=True)
        self.settings.validate()  # a library caller's settings are checked as the command line's are

    def _scorer(self, window: Window, model: RenderModel, supersample: int, stride: int = 1):
        s = self.settings
        return lambda R, t: PoseScore(window, model, R, t, supersample=supersample, sigma=s.sigma,  # noqa: E731
                                      outlier=s.outlier, move_stride=stride)

    def refine(self, rgb: np.ndarray, K: np.ndarray, bbox_xywh, obj_id: int, candidates: Sequence[Candidate],
               verify_only: bool = False) -> RefineResult:
        """Verify the ``candidates`` of one detection (box ``bbox_xywh`` px of object ``obj_id`` in ``rgb`` with
        intrinsics K) and refine the best (``verify_only``: stop after the verification). The first candidate
        comes back unchanged, with ``skipped`` saying why, where the detection cannot be scored: no model of the
        object, a window mostly outside the image, no candidate showing the object in its window."""
        t0 = time.perf_counter()
        s = self.settings
        if not candidates:
            raise ValueError("refine: no candidate poses")
        first = candidates[0]
        out = RefineResult(R=first.R, t=first.t, score=math.nan, source=first.source, verified_R=first.R,
                           verified_t=first.t, verified_score=math.nan)
        model = self.models.get(int(obj_id))
        if model is None:
            out.skipped = f"no model of object {obj_id}"
            return out
        box = np.asarray(bbox_xywh, np.float64).reshape(-1)
        if box.shape != (4,) or not np.all(np.isfinite(box)) or max(box[2], box[3]) <= 0:
            out.skipped = "the detection's box is empty or not finite"
            return out
        x0, y0, side = window_square(box, s.context)
        height, width = rgb.shape[:2]
        inside = max(min(x0 + side, width) - max(x0, 0.0), 0.0) * max(min(y0 + side, height) - max(y0, 0.0), 0.0)
        if inside < MIN_VALID_SHARE * side * side:  # before the window is cut: a huge box blurs for minutes
            out.skipped = "the detection's window lies mostly outside the image"
            return out
        candidates = [c for c in candidates if np.all(np.isfinite(c.R)) and np.all(np.isfinite(c.t)) and c.t[2] > 1e-6]
        if not candidates:
            out.skipped = "no candidate lies in front of the camera"
            return out
        window = cut_window(rgb, K, box, s.verify_size, context=s.context, outlier=s.outlier)
        if window_fraction_valid(window) < MIN_VALID_SHARE:
            out.skipped = "the detection's window lies mostly outside the image"
            return out
        render = self._scorer(window, model, 1)
        scored = sorted(((render(c.R, c.t), c) for c in candidates), key=lambda x: -x[0].value)
        out.renders = len(scored)
        if scored[0][0].hits == 0:
            out.skipped = "no candidate shows the object inside its window"
            out.seconds = time.perf_counter() - t0
            return out
        steps = search_steps(s.verify_size, s.context, s.translation_step, s.rotation_step)
        best, best_cand = None, None
        for score, cand in scored[:s.verify_align]:
            r = compass_search(score, render, window.K, steps, TRANSLATION_DIMS, ALIGN_MIN_SCALE, ALIGN_RENDERS)
            out.renders, out.moves = out.renders + r.renders, out.moves + r.moves
            if best is None or r.score.value > best.value:
                best, best_cand = r.score, cand
        out.R, out.t, out.score, out.source = best.R, best.t, best.value, best_cand.source
        out.verified_R, out.verified_t, out.verified_score = best.R, best.t, best.value
        if not verify_only:
            r = compass_search(best, render, window.K, steps, ALL_DIMS, s.coarse_scale, s.max_renders,
                               rendered_dims=ROTATION_DIMS)
            out.renders, out.moves = out.renders + r.renders, out.moves + r.moves
            fine = cut_window(rgb, K, bbox_xywh, s.refine_size, context=s.context, outlier=s.outlier)
            render_f = self._scorer(fine, model, s.supersample, s.move_stride)
            fine_steps = search_steps(s.refine_size, s.context, s.translation_step, s.rotation_step) * s.coarse_scale
            r = compass_search(render_f(r.R, r.t), render_f, fine.K, fine_steps, ALL_DIMS,
                               s.min_scale / s.coarse_scale, s.max_renders)
            out.renders, out.moves = out.renders + 1 + r.renders, out.moves + r.moves
            out.R, out.t, out.score = r.R, r.t, r.score.value
        out.seconds = time.perf_counter() - t0
        return out


__all__ = ["Candidate", "RefineResult", "Refiner", "search_steps"]
