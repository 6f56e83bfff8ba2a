"""The demo's sizes: a fixed ladder of named workloads (:data:`SIZES`) and the choice of one by its predicted
minutes (:func:`choose_size`; the predictions: :mod:`cvampose.demo.time_model`, on the figures of
:mod:`cvampose.demo.calibration`).

``1x`` is the demo as it always was (2,500 synthetic training images, the ``cpu`` recipe's 3 CVAE epochs); each
next size doubles the training images at the same epochs, so the CVAE's crop-steps (training crops x epochs)
double too. That split, images rather than epochs, is the one measured to pay off
(``benchmarks/accuracy_budget.py``: 4x the images gave AR 0.249 against the LUT's 0.209, 8x gave 0.333 against
0.265; at 8x's crop-steps, 8x the images beat 4x the images for 6 epochs on val, AR_MSSD / AR_MSPD 0.319 /
0.597 against 0.282 / 0.559). The test split (100 images) is the same at every size. A size is deterministic:
the same size gives the same numbers at the same thread count. No torch or numpy here: ``cvampose demo --help``
prints the ladder.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

from cvampose.errors import CvamInputError

BASE_TRAIN_IMAGES = 2500  # the 1x size: the demo's training images before sizes existed
TEST_IMAGES = 100  # the demo preset's test split, the same at every size
# Crops per synthetic image, measured on the 1x demo (16,001 train + 1,779 val crops of 2,500 images; 693
# test crops of the 100 test images): what the ladder's crop-steps and the time model's crop counts use.
TRAIN_CROPS_PER_IMAGE = 16001 / 2500
VAL_CROPS_PER_IMAGE = 1779 / 2500
TEST_CROPS = 693
# The procedural objects, all annotated in every image; a demo of fewer user meshes has fewer crops per image.
PROCEDURAL_OBJECTS = 8


def crop_share(n_objects: int) -> float:
    """The crops per image of a demo of ``n_objects`` meshes against the procedural objects': an image holds
    min(n, 8) of them (the preset's 8 objects per image), so fewer meshes give proportionally fewer crops."""
    return min(int(n_objects), PROCEDURAL_OBJECTS) / PROCEDURAL_OBJECTS


@dataclass(frozen=True)
class DemoSize:
    """One rung of the ladder: a name (``4x``) and its synthetic training images."""

    name: str
    train_images: int

    @property
    def multiple(self) -> int:
        """The training images as a multiple of the 1x size's."""
        return self.train_images // BASE_TRAIN_IMAGES

    def train_crops(self) -> int:
        """The approximate training crops of this size (``TRAIN_CROPS_PER_IMAGE`` per image)."""
        return int(round(TRAIN_CROPS_PER_IMAGE * self.train_images))

    def crop_steps(self, epochs: int) -> int:
        """The approximate CVAE crop-steps (training crops x epochs) at ``epochs`` CVAE epochs."""
        return self.train_crops() * int(epochs)


SIZES: tuple[DemoSize, ...] = tuple(DemoSize(f"{2 ** k}x", BASE_TRAIN_IMAGES * 2 ** k) for k in range(5))
SIZE_NAMES = tuple(s.name for s in SIZES)
QUICK = "quick"  # what a --quick demo records as its size (not a rung of the ladder)


def size_named(name: str, flag: str = "--size") -> DemoSize:
    """The size called ``name`` (``1x`` ... ``16x``; ``4`` and ``4X`` are read as ``4x``); an unknown name
    is a CvamInputError naming ``flag``."""
    text = str(name).strip().lower()
    text = text if text.endswith("x") else text + "x"
    for size in SIZES:
        if size.name == text:
            return size
    raise CvamInputError(None, flag, f"unknown size {name!r} (choose from {', '.join(SIZE_NAMES)})")


def size_of_train_images(train_images: int | None) -> DemoSize | None:
    """The ladder's size with this many training images, or None."""
    return next((s for s in SIZES if s.train_images == train_images), None)


def _steps_text(n: int) -> str:
    return f"{n / 1000:,.0f}k" if n >= 10_000 else f"{n:,}"


def sizes_table(epochs: int) -> str:
    """The ladder as lines of text (for ``cvampose demo --help``): name, images, crop-steps."""
    lines = []
    for s in SIZES:
        lines.append(f"  {s.name:>4}  {s.train_images:>6,} training images, {epochs} CVAE epochs, "
                     f"~{_steps_text(s.crop_steps(epochs))} CVAE crop-steps")
    return "\n".join(lines)


# The share of --minutes a size's prediction may take: the headroom is for the prediction's error (within
# 5 % on the reference runs) and a virtual machine whose speed drifts, so that --minutes is a deadline.
FIT_SHARE = 0.9


def choose_size(predicted_minutes: Mapping[str, float], minutes: float) -> tuple[DemoSize, str]:
    """The largest size whose predicted minutes fit ``FIT_SHARE`` of ``minutes``, else the smallest; and a
    line saying which and why."""
    budget = FIT_SHARE * minutes
    fitting = [s for s in SIZES if s.name in predicted_minutes and predicted_minutes[s.name] <= budget]
    if fitting:
        size = fitting[-1]
        return size, f"running size {size.name}: the largest predicted to fit {minutes:g} minutes with " \
                     f"{100 * (1 - FIT_SHARE):.0f} % to spare ({predicted_minutes[size.name]:.1f} of {budget:.1f} min)"
    size = SIZES[0]
    return size, f"no size is predicted to fit {minutes:g} minutes: running the smallest, {size.name} " \
                 f"({predicted_minutes.get(size.name, math.nan):.1f} min)"
