"""Settings of the refinement after the heads (the recipes' ``refine`` section, ``predict --refine``).

The defaults are the published method, which has no refinement (``refine: false``: the ``paper`` recipe);
the ``cpu`` recipe turns it on. One definition per setting (:func:`cvampose.settings.setting`): the flags of
``cvampose predict``, ``--config`` files and what ``--print-config`` shows come from these fields. What each
value was chosen on: ``docs/experiments/2026-12-24-refinement.md``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from cvampose.errors import CvamInputError
from cvampose.settings import check_ranges, setting

MAX_CANDIDATES = 147  # the grid head's modes every row has at 4,096 cells (the most it gives)
MAX_WINDOW = 256  # px: a window's side (its renders cast up to (side x supersample)^2 rays)


@dataclass
class RefineSettings:
    """Everything the refinement of ``cvampose predict`` uses (:class:`cvampose.refine.refiner.Refiner`)."""

    refine: bool = setting(False, "render-and-compare after the heads: verify candidate poses against the image "
                           "with the object's model, refine the best (the published method has none)")
    candidate_modes: int = setting(12, "candidates from the rotation head: its most likely modes, at the heads' "
                                   "translation (besides the heads' pose; --method cvam)", low=0,
                                   high=MAX_CANDIDATES, metavar="K")
    candidate_neighbours: int = setting(12, "candidates from the codebook: the poses of the nearest training codes "
                                        "of the same object (cvam: their rotations at the heads' translation; "
                                        "lut: as the LUT gives them)", low=1, high=64, metavar="K")
    verify_size: int = setting(32, "side in px of the window the candidates are scored in", low=8, high=MAX_WINDOW)
    verify_align: int = setting(2, "candidates, best first, whose translation is aligned before the best is "
                                "chosen", low=1, high=MAX_CANDIDATES + 65)
    refine_size: int = setting(48, "side in px of the window the chosen pose is refined in", low=8, high=MAX_WINDOW)
    supersample: int = setting(2, "rays per window pixel and side when refining (1 when verifying)", low=1, high=4)
    context: float = setting(1.5, "the window's side over the box's longer side", low=1.05, high=4.0)
    sigma: float = setting(12.0, "grey levels: std of an object pixel's colour around the rendered one", low=1.0,
                           high=128.0)
    outlier: float = setting(0.1, "share of pixels that neither model explains (occluders, highlights)",
                             low=0.001, high=0.9)
    translation_step: float = setting(0.05, "first step of the search: the centre by this share of the box side, "
                                      "the depth by this share", low=0.001, high=0.5)
    rotation_step: float = setting(10.0, "first step of the search in degrees, about each axis", low=0.1,
                                   high=90.0)
    coarse_scale: float = setting(0.5, "the search runs all six dimensions in the verification window (rotations "
                                  "rendered) until its step is this share of the first, then in the refinement "
                                  "window", low=0.001, high=1.0)
    min_scale: float = setting(0.125, "the search stops when its step is below this share of the first",
                               low=0.001, high=1.0)
    move_stride: int = setting(3, "moves in the refinement window are scored on every K-th hit of its render "
                               "(rendered poses on all)", low=1, high=16, metavar="K")
    max_renders: int = setting(200, "renders per search: no round of moves starts past it (a round renders up "
                               "to 7)", low=1, high=10_000)

    def validate(self) -> None:
        """Refuse a setting outside its range and steps that end before they start (CvamInputError)."""
        check_ranges(self)
        if self.min_scale > self.coarse_scale:
            raise CvamInputError(None, "--min-scale", f"must not exceed --coarse-scale ({self.coarse_scale}), "
                                 f"got {self.min_scale}")

    def resolved(self) -> "RefineSettings":
        """A copy (no derived defaults: ``--print-config`` shows the settings as they are)."""
        return dataclasses.replace(self)


__all__ = ["RefineSettings", "MAX_CANDIDATES"]
