"""``scene_gt_info`` fields from rendered masks, with the BOP toolkit's definitions (``calc_gt_info.py``).

- ``px_count_all``: pixels of the full (un-occluded) silhouette ``mask_full``;
- ``px_count_valid``: those of them with a valid depth measurement (all of them when ``depth_valid`` is
  None, as for a rendered depth map);
- ``px_count_visib``: pixels of the visible mask ``mask_visib``;
- ``visib_fract = px_count_visib / px_count_all`` (0 when ``px_count_all`` is 0);
- ``bbox_obj`` from ``mask_full``, ``bbox_visib`` from ``mask_visib``, both ``[x, y, w, h]`` with (x, y)
  the top-left pixel and ``w = max_x - min_x`` (the toolkit's ``calc_2d_bbox``: no +1, so the box spans
  columns x .. x+w inclusive; see :mod:`cvampose.bop.records`). As in the toolkit, both boxes are
  ``[-1, -1, -1, -1]`` when the object has no visible pixel.

The BOP toolkit counts ``px_count_all`` and ``bbox_obj`` on a canvas three times the image size, so the
truncated part of an object outside the image counts too: pass such a larger ``mask_full`` (and the
offset of the image inside it) to get the same numbers; with an image-sized mask they cover the image.
"""

from __future__ import annotations

import numpy as np

from cvampose.bop.records import GtInfo
from cvampose.errors import CvamInputError


def mask_bbox(mask: np.ndarray, offset: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Tight box (4,) float64 ``[x, y, w, h]`` of a bool mask as the BOP toolkit's ``calc_2d_bbox``
    computes it: w = max_x - min_x (no +1: a one-pixel mask has w = 0); [-1]*4 if empty.

    ``offset`` (x0, y0) is where pixel (0, 0) of the image sits in ``mask`` (for a padded canvas).
    """
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise CvamInputError(None, "mask", f"expected a 2D mask, got shape {mask.shape}")
    mask = mask.astype(bool, copy=False)
    cols = np.flatnonzero(mask.any(axis=0))
    if len(cols) == 0:
        return np.full(4, -1.0)
    rows = np.flatnonzero(mask.any(axis=1))
    x0, x1, y0, y1 = cols[0], cols[-1], rows[0], rows[-1]
    return np.array([x0 - offset[0], y0 - offset[1], x1 - x0, y1 - y0], dtype=np.float64)


def gt_info_from_masks(
    mask_full: np.ndarray,
    mask_visib: np.ndarray,
    depth_valid: np.ndarray | None = None,
    *,
    full_offset: tuple[int, int] = (0, 0),
) -> GtInfo:
    """BOP ``scene_gt_info`` record of one instance from its full and visible (H, W) bool masks.

    ``depth_valid`` (H, W) bool marks pixels with a depth measurement (None: all). ``mask_full`` may be a
    larger canvas with the image at ``full_offset`` (x0, y0) inside it, as the toolkit renders it.
    """
    mask_full = np.asarray(mask_full).astype(bool, copy=False)
    mask_visib = np.asarray(mask_visib).astype(bool, copy=False)
    if mask_visib.ndim != 2:
        raise CvamInputError(None, "mask_visib", f"expected a 2D mask, got shape {mask_visib.shape}")
    if mask_full.ndim != 2:
        raise CvamInputError(None, "mask_full", f"expected a 2D mask, got shape {mask_full.shape}")
    h, w = mask_visib.shape
    ox, oy = int(full_offset[0]), int(full_offset[1])
    if ox < 0 or oy < 0 or mask_full.shape[0] < oy + h or mask_full.shape[1] < ox + w:
        raise CvamInputError(
            None, "mask_full", f"shape {mask_full.shape} with offset {full_offset} does not contain the "
            f"image ({h}, {w}) of mask_visib"
        )
    full_in_image = mask_full[oy : oy + h, ox : ox + w]
    px_count_all = int(np.count_nonzero(mask_full))
    if depth_valid is None:
        px_count_valid = int(np.count_nonzero(full_in_image))
    else:
        depth_valid = np.asarray(depth_valid).astype(bool, copy=False)
        if depth_valid.shape != (h, w):
            raise CvamInputError(None, "depth_valid", f"expected shape {(h, w)}, got {depth_valid.shape}")
        px_count_valid = int(np.count_nonzero(full_in_image & depth_valid))
    px_count_visib = int(np.count_nonzero(mask_visib))
    # The visible mask is a subset of the full one by definition; a few pixels the two ray casts disagree on
    # must not give a fraction above 1 (BOP readers refuse it).
    visib_fract = min(1.0, px_count_visib / float(px_count_all)) if px_count_all > 0 else 0.0
    if px_count_visib > 0:
        bbox_obj = mask_bbox(mask_full, offset=(ox, oy))
        bbox_visib = mask_bbox(mask_visib)
    else:  # the toolkit leaves both boxes at -1 for an object with no visible pixel
        bbox_obj = np.full(4, -1.0)
        bbox_visib = np.full(4, -1.0)
    return GtInfo(
        bbox_obj=bbox_obj,
        bbox_visib=bbox_visib,
        px_count_all=px_count_all,
        px_count_valid=px_count_valid,
        px_count_visib=px_count_visib,
        visib_fract=float(visib_fract),
    )
