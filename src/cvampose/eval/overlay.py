"""Pose overlays: the model rendered at a pose, its silhouette outline drawn on the test image.

:func:`draw_pose_overlay` draws GT outlines (magenta) and estimated outlines (green) over the dimmed image,
pixel for pixel in the image's own frame; :func:`annotate_overlay` tags each estimate with its object id and
appends a panel below the image with the colour legend and one line of text per estimate. The image keeps
its pixels at the top left of the result, so an outline lands exactly where the pose projects it.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from cvampose.render import render_depth

__all__ = ["silhouette", "outline", "draw_pose_overlay", "annotate_overlay", "EST_COLOR", "GT_COLOR",
           "TAG_COLOR", "HYP_COLOR"]

EST_COLOR = (0, 255, 0)  # estimates: green
GT_COLOR = (255, 0, 255)  # ground truth: magenta
TAG_COLOR = (255, 255, 255)  # object-id tags and panel text: white
HYP_COLOR = (255, 200, 0)  # the other pose hypotheses of an estimate (predict --hypotheses): amber, thin
_FONT_SCALE = 0.45
_LINE_PX = 18
_PANEL_MIN_WIDTH = 560


def silhouette(model: Any, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) bool: where the model (a RenderModel) at pose R, t (mm) covers the image (un-occluded)."""
    return render_depth(model, np.asarray(R, np.float64), np.asarray(t, np.float64), K, width, height) > 0


def outline(mask: np.ndarray, thickness: int = 2) -> np.ndarray:
    """(H, W) bool: the boundary band of a mask, ``thickness`` px wide, inside the silhouette."""
    import cv2  # local: OpenCV is slow to import; it loads when an overlay is drawn

    m = np.ascontiguousarray(mask, dtype=np.uint8)
    if not m.any():
        return np.zeros(mask.shape, bool)
    k = np.ones((2 * thickness + 1, 2 * thickness + 1), np.uint8)
    eroded = cv2.erode(m, k, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return (m > 0) & (eroded == 0)


def _drawable(R: np.ndarray, t: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and t[2] > 0)


def draw_pose_overlay(
    rgb: np.ndarray,
    K: np.ndarray,
    estimates: Sequence[tuple[Any, np.ndarray, np.ndarray]],
    gts: Sequence[tuple[Any, np.ndarray, np.ndarray]] = (),
    thickness: int = 2,
    dim: float = 0.6,
    hypotheses: Sequence[tuple[Any, np.ndarray, np.ndarray]] = (),
) -> np.ndarray:
    """The test image (dimmed by ``dim``) with GT outlines (magenta) and estimated outlines (green) on top;
    ``hypotheses`` (other likely poses of the estimates) are drawn first, thin, in amber.

    ``estimates`` / ``gts`` / ``hypotheses``: (RenderModel, R (3,3), t (3,) mm) triples. Returns H×W×3 uint8.
    """
    rgb = np.asarray(rgb)
    h, w = rgb.shape[:2]
    out = (rgb.astype(np.float32) * dim).astype(np.uint8)
    for items, color, px in ((hypotheses, HYP_COLOR, 1), (gts, GT_COLOR, thickness), (estimates, EST_COLOR, thickness)):
        for model, R, t in items:
            if _drawable(R, t):
                out[outline(silhouette(model, R, t, K, w, h), px)] = color
    return out


def _text(img: np.ndarray, text: str, org: tuple[int, int], color=TAG_COLOR) -> None:
    """White (or ``color``) text with a 1 px black edge, baseline at ``org`` (x, y)."""
    import cv2  # local: OpenCV is slow to import; it loads when an overlay is drawn

    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, _FONT_SCALE, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, _FONT_SCALE, color, 1, cv2.LINE_AA)


def _tag_position(mask: np.ndarray) -> tuple[int, int] | None:
    """Baseline origin just above the top-left corner of a silhouette's box, inside the image; None if empty."""
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return None
    return int(max(xs.min(), 0)), int(max(ys.min() - 4, 12))


def annotate_overlay(
    overlay: np.ndarray,
    K: np.ndarray,
    tags: Sequence[tuple[Any, np.ndarray, np.ndarray, str]],
    lines: Sequence[str],
    title: str = "",
) -> np.ndarray:
    """``overlay`` (H×W×3, from :func:`draw_pose_overlay`) with object-id tags and a legend panel below.

    ``tags``: (RenderModel, R, t, text) per estimate, the text written above its silhouette's box (in the
    image; rows above the silhouette, never on its outline). ``lines``: one text line per estimate in the
    panel, under a legend that names the colours. The image occupies rows 0..H-1 and columns 0..W-1 of the
    result unchanged apart from the tags; the result is at least :data:`_PANEL_MIN_WIDTH` wide (black).
    """
    import cv2  # local: OpenCV is slow to import; it loads when an overlay is drawn

    h, w = overlay.shape[:2]
    img = overlay.copy()
    for model, R, t, text in tags:
        if _drawable(R, t):
            org = _tag_position(silhouette(model, R, t, K, w, h))
            if org is not None:
                _text(img, text, org)
    width = max(w, _PANEL_MIN_WIDTH)
    panel_rows = 1 + (1 if title else 0) + len(lines)
    out = np.zeros((h + panel_rows * _LINE_PX + 6, width, 3), np.uint8)
    out[:h, :w] = img
    y = h + _LINE_PX - 4
    if title:
        _text(out, title, (4, y))
        y += _LINE_PX
    for x0, color, label in ((4, EST_COLOR, "estimate"), (150, GT_COLOR, "ground truth")):
        cv2.line(out, (x0, y - 5), (x0 + 24, y - 5), color, 3)
        _text(out, label, (x0 + 30, y))
    y += _LINE_PX
    for line in lines:
        _text(out, line, (4, y))
        y += _LINE_PX
    return out
