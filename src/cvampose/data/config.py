"""Settings of ``cvampose preprocess`` (one definition each; see :mod:`cvampose.settings`).

The defaults are the published method (the ``paper`` recipe); the ``cpu`` recipe changes some of them.
Kept free of numpy/cv2 imports so that the command-line parsers build instantly.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from cvampose.errors import CvamInputError
from cvampose.settings import check_ranges, setting

BORDER_MODES = ("pad", "clip")
INTERPOLATIONS = ("auto", "cubic", "area", "linear", "nearest")
TARGET_VIEWS = ("published", "allocentric", "camera", "crop")


@dataclass
class PreprocessConfig:
    """Settings of one preprocess run (saved in the manifest under ``settings``)."""

    size: int = setting(128, "crop side in px (the network input size)", low=8, high=1024)
    border: str = setting("clip", "clip: cut the square at the image border and resize the rest (published); "
                          "pad: zeros outside the image, keeps the aspect of truncated objects",
                          choices=BORDER_MODES)
    interpolation: str = setting("cubic", "resize filter (published: cubic); auto = bicubic, area for "
                                 "downscales over 2x", choices=INTERPOLATIONS)
    visib_min: float = setting(0.1, "GT instances with a lower visib_fract are skipped (train/val)", low=0, high=1)
    val_fraction: float = setting(0.1, "fraction of each object's instances that go to val (stratified, seeded)",
                                  low=0, high=1, high_open=True)
    seed: int = setting(0, "seed of the train/val split and of --limit-per-object subsampling", low=0, high=2**32 - 1)
    limit_per_object: int | None = setting(None, "keep at most N instances per object (seeded random subset; "
                                           "none = all)", metavar="N", low=1, high=10**9)
    score_min: float = setting(0.0, "test: detections scoring below this are skipped")
    clean_targets: bool = setting(True, "render the clean reconstruction targets of train/val (--no-clean-targets: "
                                  "inputs only, for quick looks; such a store cannot train a CVAE)")
    target_view: str = setting("published", "clean target: published (the model at its full GT pose through a "
                               "wide camera at the origin, tight square, as the published recon.py), allocentric "
                               "(centred, at the rotation the crop shows), camera (centred, at R_m2c) or crop "
                               "(pixel-aligned with the input crop; needs --border pad)", choices=TARGET_VIEWS,
                               only_with=("clean_targets", (True,)))
    target_supersample: int = setting(2, "cast clean targets at F x SIZE px, then resize (1 is ~3x faster, "
                                      "aliased)", metavar="F", low=1, high=4, only_with=("clean_targets", (True,)))
    context: float = setting(1.0, "store training crops as the square of F x the box side (e.g. 1.5), so that "
                             "`train cvae --jitter-shift/--jitter-scale` can cut them with jittered boxes (1: "
                             "plain crops; val and test crops are always plain)", metavar="F", low=1, high=3)
    skip_broken: bool = setting(False, "count the crops of an unreadable, truncated or mis-sized image as "
                                "skipped (off: stop with an error naming the image)")

    def resolved(self) -> "PreprocessConfig":
        """A copy (no setting here has a derived default), as ``--print-config`` shows it."""
        return dataclasses.replace(self)

    def validate(self) -> None:
        """Raise CvamInputError for values out of their range (:func:`cvampose.settings.check_ranges`) or
        that do not go together."""
        check_ranges(self)
        for name, choices in (("border", BORDER_MODES), ("interpolation", INTERPOLATIONS), ("target_view", TARGET_VIEWS)):
            if getattr(self, name) not in choices:
                raise CvamInputError(None, "--" + name.replace("_", "-"), f"expected one of {choices}, got "
                                     f"{getattr(self, name)!r}")
        if self.clean_targets and self.target_view == "crop" and self.border != "pad":
            raise CvamInputError(None, "--target-view", "crop targets are aligned with padded crops; "
                                 "--border clip would misalign input and target (use --border pad)")
        if self.context > 1.0 and self.border != "pad":
            raise CvamInputError(None, "--context", "context crops need --border pad (a clipped square cannot be re-cut)")


# Settings that do something for one kind of split only: the GT crops of a training split (train/val) or the
# detection crops of a test split (--detections); typed for the other kind, they are refused.
TRAIN_ONLY = ("visib_min", "val_fraction", "seed", "limit_per_object", "clean_targets", "target_view",
              "target_supersample", "context")
TEST_ONLY = ("score_min",)
