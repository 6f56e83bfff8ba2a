"""Settings of ``cvampose preprocess`` (one definition each; see :mod:`cvampose.settings`).

The defaults are the published method (the ``paper`` recipe); the ``cpu`` recipe changes some of them.
Kept free of numpy/cv2 imports so that the command-line parsers build instantly.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from cvampose.errors import CvamInputError
from cvampose.settings import setting

BORDER_MODES = ("pad", "clip")
INTERPOLATIONS = ("auto", "cubic", "area", "linear", "nearest")
TARGET_VIEWS = ("published", "allocentric", "camera", "crop")


@dataclass
class PreprocessConfig:
    """Settings of one preprocess run (saved in the manifest under ``settings``)."""

    size: int = setting(128, "crop side in px (the network input size)")
    border: str = setting("clip", "clip: cut the square at the image border and resize the rest (published); "
                          "pad: zeros outside the image, keeps the aspect of truncated objects",
                          choices=BORDER_MODES)
    interpolation: str = setting("cubic", "resize filter (published: cubic); auto = bicubic, area for "
                                 "downscales over 2x", choices=INTERPOLATIONS)
    visib_min: float = setting(0.1, "GT instances with a lower visib_fract are skipped (train/val)")
    val_fraction: float = setting(0.1, "fraction of each object's instances that go to val (stratified, seeded)")
    seed: int = setting(0, "seed of the train/val split and of --limit-per-object subsampling")
    limit_per_object: int | None = setting(None, "keep at most N instances per object (seeded random subset; "
                                           "none = all)", metavar="N")
    score_min: float = setting(0.0, "test: detections scoring below this are skipped")
    clean_targets: bool = setting(True, "render the clean reconstruction targets of train/val (--no-clean-targets: "
                                  "inputs only, for quick looks; such a store cannot train a CVAE)")
    target_view: str = setting("published", "clean target: published (the model at its full GT pose through a "
                               "wide camera at the origin, tight square, as the published recon.py), allocentric "
                               "(centred, at the rotation the crop shows), camera (centred, at R_m2c) or crop "
                               "(pixel-aligned with the input crop; needs --border pad)", choices=TARGET_VIEWS)
    target_supersample: int = setting(2, "cast clean targets at F x SIZE px, then resize (1 is ~3x faster, "
                                      "aliased)", metavar="F")
    context: float = setting(1.0, "store training crops as the square of F x the box side (e.g. 1.5), so that "
                             "`train cvae --jitter-shift/--jitter-scale` can cut them with jittered boxes (1: "
                             "plain crops; val and test crops are always plain)", metavar="F")
    skip_broken: bool = setting(False, "count the crops of an unreadable, truncated or mis-sized image as "
                                "skipped (off: stop with an error naming the image)")

    def resolved(self) -> "PreprocessConfig":
        """A copy (no setting here has a derived default), as ``--print-config`` shows it."""
        return dataclasses.replace(self)

    def validate(self) -> None:
        """Raise CvamInputError for values that make no sense or do not go together."""
        if not 8 <= int(self.size) <= 1024:
            raise CvamInputError(None, "--size", f"expected 8..1024 px, got {self.size}")
        if self.border not in BORDER_MODES:
            raise CvamInputError(None, "--border", f"expected one of {BORDER_MODES}, got {self.border!r}")
        if self.interpolation not in INTERPOLATIONS:
            raise CvamInputError(None, "--interpolation", f"expected one of {INTERPOLATIONS}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise CvamInputError(None, "--val-fraction", f"expected 0 <= f < 1, got {self.val_fraction}")
        if not 0.0 <= self.visib_min <= 1.0:
            raise CvamInputError(None, "--visib-min", f"expected 0..1, got {self.visib_min}")
        if self.target_view not in TARGET_VIEWS:
            raise CvamInputError(None, "--target-view", f"expected one of {TARGET_VIEWS}, got {self.target_view!r}")
        if self.clean_targets and self.target_view == "crop" and self.border != "pad":
            raise CvamInputError(None, "--target-view", "crop targets are aligned with padded crops; "
                                 "--border clip would misalign input and target (use --border pad)")
        if int(self.target_supersample) != self.target_supersample or not 1 <= self.target_supersample <= 4:
            raise CvamInputError(None, "--target-supersample", f"expected 1..4, got {self.target_supersample}")
        if not 1.0 <= float(self.context) <= 3.0:
            raise CvamInputError(None, "--context", f"expected 1..3, got {self.context}")
        if self.context > 1.0 and self.border != "pad":
            raise CvamInputError(None, "--context", "context crops need --border pad (a clipped square cannot be re-cut)")
        if not math.isfinite(self.score_min):
            raise CvamInputError(None, "--score-min", f"expected a finite number, got {self.score_min}")
        if self.limit_per_object is not None and self.limit_per_object < 1:
            raise CvamInputError(None, "--limit-per-object", f"expected >= 1, got {self.limit_per_object}")
