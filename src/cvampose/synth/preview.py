"""A contact sheet of a BOP dataset: sample train and test images with visible boxes and obj ids drawn.

Works on any BOP folder laid out like the generated one (``train_pbr`` and/or ``test`` splits with
``scene_gt.json`` + ``scene_gt_info.json``), so a person can see at a glance what was made.
"""

from __future__ import annotations

import colorsys
import os
from pathlib import Path

import numpy as np

from cvampose import fileio
from cvampose.bop import layout
from cvampose.bop.files import read_scene_gt, read_scene_gt_info
from cvampose.bop.images import read_rgb
from cvampose.errors import CvamInputError


def _color(obj_id: int) -> tuple[int, int, int]:
    """A stable, distinct BGR colour per object id (golden-ratio hue steps)."""
    r, g, b = colorsys.hsv_to_rgb((obj_id * 0.618034) % 1.0, 0.85, 1.0)
    return int(b * 255), int(g * 255), int(r * 255)


def _samples(root: Path, split: str, count: int) -> list[tuple[str, int, int]]:
    """Up to ``count`` (split, scene, image) spread evenly over the split's annotated images."""
    ims = []
    for scene_id in layout.list_scene_ids(root, split):
        p = layout.scene_gt_path(root, split, scene_id)
        if p.is_file():
            ims += [(split, scene_id, im) for im in sorted(read_scene_gt(p))]
    if not ims or count <= 0:
        return []
    pick = np.unique(np.linspace(0, len(ims) - 1, min(count, len(ims))).round().astype(int))
    return [ims[i] for i in pick]


def _tile(root: Path, split: str, scene_id: int, im_id: int, tile_w: int, min_visib: float) -> np.ndarray:
    import cv2  # local: OpenCV is slow to import; it loads when a preview is drawn

    path = layout.find_rgb_path(root, split, scene_id, im_id)
    if path is None:
        raise CvamInputError(layout.scene_dir(root, split, scene_id) / "rgb", None, f"no image {im_id}")
    img = np.ascontiguousarray(read_rgb(path)[:, :, ::-1])  # BGR for drawing
    gts = read_scene_gt(layout.scene_gt_path(root, split, scene_id)).get(im_id, [])
    info_p = layout.scene_gt_info_path(root, split, scene_id)
    infos = read_scene_gt_info(info_p).get(im_id, []) if info_p.is_file() else []
    scale = tile_w / img.shape[1]
    img = cv2.resize(img, (tile_w, int(round(img.shape[0] * scale))), interpolation=cv2.INTER_AREA)
    for g, inf in zip(gts, infos):
        if inf.px_count_visib <= 0:
            continue
        x, y, w, h = (np.asarray(inf.bbox_visib) * scale).round().astype(int)
        col = _color(g.obj_id)
        thick = 2 if inf.visib_fract >= min_visib else 1
        cv2.rectangle(img, (x, y), (x + w - 1, y + h - 1), col, thick)
        label = f"{g.obj_id}:{inf.visib_fract:.2f}"
        cv2.putText(img, label, (x + 2, max(y - 3, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(img, label, (x + 2, max(y - 3, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.38, col, 1, cv2.LINE_AA)
    caption = f"{split}/{scene_id:06d}/{im_id:06d}"
    (tw, tht), _ = cv2.getTextSize(caption, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
    cv2.rectangle(img, (0, img.shape[0] - tht - 10), (tw + 8, img.shape[0]), (0, 0, 0), -1)
    cv2.putText(img, caption, (4, img.shape[0] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def contact_sheet(
    dataset_root: str | os.PathLike,
    out_png: str | os.PathLike,
    n_train: int = 8,
    n_test: int = 4,
    columns: int = 4,
    tile_width: int = 320,
    min_visib_fract: float = 0.1,
) -> Path:
    """Write a PNG grid of ``n_train`` train_pbr and ``n_test`` test images with their visible boxes.

    Boxes are ``bbox_visib`` in a per-object colour, labelled ``obj_id:visib_fract`` (thick for
    instances at least ``min_visib_fract`` visible). Returns the PNG path.
    """
    import cv2  # local: OpenCV is slow to import; it loads when a preview is drawn

    root = Path(dataset_root)
    picks = _samples(root, "train_pbr", n_train) + _samples(root, "test", n_test)
    if not picks:
        raise CvamInputError(root, None, "no annotated train_pbr or test images to preview")
    tiles = [_tile(root, sp, s, i, tile_width, min_visib_fract) for sp, s, i in picks]
    th = max(t.shape[0] for t in tiles)
    tiles = [np.pad(t, ((0, th - t.shape[0]), (0, 0), (0, 0))) for t in tiles]
    rows = []
    for r in range(0, len(tiles), columns):
        row = tiles[r : r + columns]
        row += [np.zeros_like(tiles[0])] * (columns - len(row))
        rows.append(np.concatenate(row, axis=1))
    sheet = np.concatenate(rows, axis=0)
    out = Path(out_png)
    if out.suffix.lower() != ".png":
        raise CvamInputError(out, None, "the contact sheet is written as .png")
    ok, buf = cv2.imencode(".png", sheet)
    if not ok:
        raise OSError(f"cv2 could not encode {out}")
    fileio.write_bytes(out, buf.tobytes())
    return out
