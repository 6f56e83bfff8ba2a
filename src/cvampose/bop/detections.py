"""BOP'22 default-detection JSON: a list of ``{scene_id, image_id, category_id, score, bbox, time}`` with an
optional ``segmentation`` (RLE, kept verbatim). ``bbox`` is ``[x, y, w, h]`` in pixels, ``time`` seconds.
"""

from __future__ import annotations

import os
from typing import Iterable, Sequence

from cvampose import fileio
from cvampose.bop.files import _floats, _kind, as_float, as_int, as_vector, field_name, format_list, require
from cvampose.bop.records import Detection
from cvampose.errors import CvamInputError
from cvampose.fileio import read_json

PathLike = str | os.PathLike


def read_detections(path: PathLike, known_obj_ids: Iterable[int] | None = None) -> list[Detection]:
    """All detections of a BOP'22 JSON file, in file order.

    With ``known_obj_ids``, a ``category_id`` outside it is a CvamInputError naming the entry index.
    A box with negative width or height, a NaN score or a missing key is also an error.
    """
    obj = read_json(path, kind=None)
    if not isinstance(obj, list):
        raise CvamInputError(path, None, f"expected a JSON list of detections, got {_kind(obj)}")
    known = None if known_obj_ids is None else {int(i) for i in known_obj_ids}
    out = []
    for i, e in enumerate(obj):
        w = (i,)
        scene_id = as_int(require(e, "scene_id", path, w), path, field_name(i, "scene_id"))
        im_id = as_int(require(e, "image_id", path, w), path, field_name(i, "image_id"))
        obj_id = as_int(require(e, "category_id", path, w), path, field_name(i, "category_id"))
        if known is not None and obj_id not in known:
            raise CvamInputError(
                path, field_name(i, "category_id"), f"unknown obj_id {obj_id} (known: {sorted(known)})"
            )
        score = as_float(require(e, "score", path, w), path, field_name(i, "score"))
        bbox = as_vector(require(e, "bbox", path, w), 4, path, field_name(i, "bbox"))
        if bbox[2] < 0 or bbox[3] < 0:
            raise CvamInputError(path, field_name(i, "bbox"), f"negative width or height in {bbox.tolist()}")
        time = as_float(e.get("time", -1.0), path, field_name(i, "time"))
        seg = e.get("segmentation")
        if seg is not None and not isinstance(seg, dict):
            raise CvamInputError(path, field_name(i, "segmentation"), f"expected an RLE object, got {_kind(seg)}")
        out.append(Detection(scene_id, im_id, obj_id, score, bbox, time, seg))
    return out


def write_detections(path: PathLike, detections: Sequence[Detection]) -> None:
    """Write a BOP'22 detection JSON (one detection per line, in the given order; floats exact)."""
    content = []
    for i, d in enumerate(detections):
        e = {
            "bbox": _floats(d.bbox_xywh, 4, field_name(i, "bbox"), path),
            "category_id": int(d.obj_id),
            "image_id": int(d.im_id),
            "scene_id": int(d.scene_id),
            "score": _floats([d.score], 1, field_name(i, "score"), path)[0],
            "time": _floats([d.time], 1, field_name(i, "time"), path)[0],
        }
        if d.segmentation is not None:
            e["segmentation"] = d.segmentation
        content.append(e)
    fileio.write_text(path, format_list(content))


def group_by_image(detections: Iterable[Detection]) -> dict[tuple[int, int], list[Detection]]:
    """Detections grouped by ``(scene_id, im_id)``, keys sorted, file order kept within an image."""
    out: dict[tuple[int, int], list[Detection]] = {}
    for d in detections:
        out.setdefault((d.scene_id, d.im_id), []).append(d)
    return dict(sorted(out.items()))


__all__ = ["read_detections", "write_detections", "group_by_image"]


def require_detections(detections: Sequence[Detection], path: PathLike, images: Iterable[tuple[int, int]] | None = None,
                       obj_ids: Iterable[int] | None = None, what: str = "") -> list[Detection]:
    """The detections, refused when there is nothing to estimate: an empty list, none on an image of
    ``images`` ((scene, im) pairs of the split) or none of an object of ``obj_ids`` (one CvamInputError naming
    ``path``; ``what`` says which selection left none, e.g. "with a score above 0.9 for a target")."""
    if not detections:
        raise CvamInputError(path, None, f"contains no detections{' ' + what if what else ''}")
    if images is not None:
        images = {(int(s), int(i)) for s, i in images}
        if not any((int(d.scene_id), int(d.im_id)) in images for d in detections):
            raise CvamInputError(path, None, "no detection refers to an image of the split (a detection file of "
                                 "another dataset or split?)")
    if obj_ids is not None:
        known = {int(o) for o in obj_ids}
        if not any(int(d.obj_id) in known for d in detections):
            raise CvamInputError(path, None, f"none of its {len(detections)} detections is of an object "
                                 f"{sorted(known)} of the run: there is nothing to estimate")
    return list(detections)
