"""Readers and writers of the BOP JSON files (camera, scene camera/gt/gt_info, models_info, test targets).

Readers validate every field they use and raise :class:`~cvampose.errors.CvamInputError` naming the file
and the field (as a JSON path such as ``["12"][0].cam_R_m2c``). Writers produce the exact BOP layout (keys
as strings sorted by their integer value, ``cam_R_m2c`` as a flat row-major list, ints for boxes and pixel
counts) and are deterministic: the same records always give a byte-identical file. Floats are written with
Python's shortest round-trip repr, so ``read(write(x)) == x`` bit for bit.
"""

from __future__ import annotations

import json
import math
import os
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from cvampose import fileio
from cvampose.bop.records import Camera, GtInfo, GtPose, ObjectInfo, SceneCamera, TestTarget
from cvampose.checks import check_intrinsics, check_rotation
from cvampose.errors import CvamInputError
from cvampose.fileio import read_json

PathLike = str | os.PathLike

MAX_IMAGE_SIDE = 100_000
"""Largest image width or height accepted from a camera file (bounds what an input can make us allocate)."""

# --------------------------------------------------------------------------------------------------
# Reading helpers (shared with detections.py and dataset.py)
# --------------------------------------------------------------------------------------------------


def field_name(*keys: str | int) -> str:
    """A JSON path for messages: ``field_name("12", 0, "cam_R_m2c") == '["12"][0].cam_R_m2c'``."""
    out = ""
    for k in keys:
        if isinstance(k, int):
            out += f"[{k}]"
        elif k.isidentifier():
            out += f".{k}" if out else k
        else:
            out += f'["{k}"]'
    return out


def require(obj: Any, key: str, path: PathLike, where: Sequence[str | int] = ()) -> Any:
    """``obj[key]``, or a CvamInputError naming the missing key."""
    if not isinstance(obj, dict):
        raise CvamInputError(path, field_name(*where) or None, f"expected a JSON object, got {_kind(obj)}")
    if key not in obj:
        raise CvamInputError(path, field_name(*where, key), "missing key")
    return obj[key]


def as_float(value: Any, path: PathLike, field: str) -> float:
    """A finite JSON number as float; bools, strings, NaN and infinities are CvamInputErrors."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CvamInputError(path, field, f"expected a number, got {_kind(value)} {_short(value)}")
    try:
        v = float(value)
    except OverflowError:
        raise CvamInputError(path, field, f"number out of range: {_short(value)}") from None
    if not math.isfinite(v):
        raise CvamInputError(path, field, f"expected a finite number, got {value}")
    return v


def as_int(value: Any, path: PathLike, field: str) -> int:
    """A JSON integer (an integral float such as ``3.0`` is accepted) as int."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CvamInputError(path, field, f"expected an integer, got {_kind(value)} {_short(value)}")
    if isinstance(value, float):
        if not (math.isfinite(value) and value.is_integer()):
            raise CvamInputError(path, field, f"expected an integer, got {value}")
        return int(value)
    return value


def as_vector(value: Any, n: int, path: PathLike, field: str) -> np.ndarray:
    """A JSON list of exactly ``n`` finite numbers as a float64 array of shape (n,)."""
    if isinstance(value, list) and len(value) == n and all(type(v) is float or type(v) is int for v in value):
        try:
            arr = np.array(value, dtype=np.float64)  # fast path: well-formed lists (the common case)
        except OverflowError:
            arr = None
        if arr is not None and all(map(math.isfinite, arr.tolist())):
            return arr
    if not isinstance(value, list):
        raise CvamInputError(path, field, f"expected a list of {n} numbers, got {_kind(value)}")
    if len(value) != n:
        raise CvamInputError(path, field, f"expected {n} numbers, got {len(value)}")
    return np.array([as_float(v, path, f"{field}[{i}]") for i, v in enumerate(value)], dtype=np.float64)


def int_key(key: str, path: PathLike) -> int:
    """A top-level key such as ``"12"`` as int (only non-negative decimal integers are ids)."""
    if not (key.isascii() and key.isdigit()):
        raise CvamInputError(path, f'["{key}"]', "expected a non-negative integer id as key")
    return int(key)


def _kind(value: Any) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean", type(None): "null"}.get(
        type(value), type(value).__name__
    )


def _short(value: Any) -> str:
    s = json.dumps(value) if not isinstance(value, float) else repr(value)
    return s if len(s) <= 40 else s[:37] + "..."


def _id_dict(obj: Any, path: PathLike, parse: Callable[[Any, tuple], Any]) -> dict[int, Any]:
    """A top-level ``{"id": entry}`` object as ``{int: parse(entry)}``, sorted by id."""
    if not isinstance(obj, dict):
        raise CvamInputError(path, None, f"expected a JSON object keyed by id, got {_kind(obj)}")
    out = {}
    for key, entry in obj.items():
        out[int_key(key, path)] = parse(entry, (key,))
    return dict(sorted(out.items()))


def _id_lists(obj: Any, path: PathLike, parse: Callable[[Any, tuple], Any]) -> dict[int, list]:
    """A top-level ``{"id": [entry, ...]}`` object as ``{int: [parse(entry), ...]}``."""

    def parse_list(entries: Any, where: tuple) -> list:
        if not isinstance(entries, list):
            raise CvamInputError(path, field_name(*where), f"expected a list, got {_kind(entries)}")
        return [parse(e, (*where, i)) for i, e in enumerate(entries)]

    return _id_dict(obj, path, parse_list)


# --------------------------------------------------------------------------------------------------
# Writing helpers
# --------------------------------------------------------------------------------------------------


def _dumps(value: Any) -> str:
    return json.dumps(value, sort_keys=True, allow_nan=False)


def format_id_dict(content: Mapping[int, Any]) -> str:
    """``{"id": value}`` with one entry per line, ids sorted numerically (the BOP toolkit's layout)."""
    items = sorted((int(k), v) for k, v in content.items())
    if not items:
        return "{}\n"
    lines = [f'  "{k}": {_dumps(v)}' for k, v in items]
    return "{\n" + ",\n".join(lines) + "\n}\n"


def format_list(content: Iterable[Any]) -> str:
    """A JSON list with one entry per line."""
    lines = [f"  {_dumps(v)}" for v in content]
    if not lines:
        return "[]\n"
    return "[\n" + ",\n".join(lines) + "\n]\n"


def _floats(a: Any, n: int, name: str, path: PathLike) -> list[float]:
    arr = np.asarray(a, dtype=np.float64).reshape(-1)
    if arr.size != n:
        raise CvamInputError(path, name, f"expected {n} numbers, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise CvamInputError(path, name, "cannot write NaN or infinity")
    return [float(x) for x in arr]


def _ints(a: Any, n: int, name: str, path: PathLike) -> list[int]:
    return [int(round(x)) for x in _floats(a, n, name, path)]


# --------------------------------------------------------------------------------------------------
# camera.json
# --------------------------------------------------------------------------------------------------


def read_camera(path: PathLike) -> Camera:
    """``camera.json`` (fx, fy, cx, cy, width, height, depth_scale) as a :class:`Camera`."""
    obj = read_json(path, kind=None)
    if not isinstance(obj, dict):
        raise CvamInputError(path, None, f"expected a JSON object, got {_kind(obj)}")
    fx, fy, cx, cy = (as_float(require(obj, k, path), path, k) for k in ("fx", "fy", "cx", "cy"))
    width = as_int(require(obj, "width", path), path, "width")
    height = as_int(require(obj, "height", path), path, "height")
    depth_scale = as_float(obj.get("depth_scale", 1.0), path, "depth_scale")
    if width <= 0 or height <= 0:
        raise CvamInputError(path, "width" if width <= 0 else "height", "must be positive")
    if width > MAX_IMAGE_SIDE or height > MAX_IMAGE_SIDE:
        raise CvamInputError(path, "width" if width > MAX_IMAGE_SIDE else "height",
                             f"larger than {MAX_IMAGE_SIDE} px; not a camera of this format")
    if not (fx > 0 and fy > 0):
        raise CvamInputError(path, "fx" if not fx > 0 else "fy", "focal lengths must be positive")
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)
    return Camera(K=K, width=width, height=height, depth_scale=depth_scale)


def write_camera(path: PathLike, camera: Camera) -> None:
    """Write ``camera.json``; the K must have zero skew (the format has no field for it)."""
    K = np.asarray(camera.K, dtype=np.float64)
    if K.shape != (3, 3):
        raise CvamInputError(path, "K", f"expected a 3x3 matrix, got shape {K.shape}")
    if K[0, 1] != 0.0:
        raise CvamInputError(path, "K", "camera.json cannot store a skewed K (K[0, 1] != 0)")
    content = {
        "cx": float(K[0, 2]),
        "cy": float(K[1, 2]),
        "depth_scale": float(camera.depth_scale),
        "fx": float(K[0, 0]),
        "fy": float(K[1, 1]),
        "height": int(camera.height),
        "width": int(camera.width),
    }
    _floats(list(content.values()), 7, "camera", path)
    fileio.write_text(path, json.dumps(content, indent=2, sort_keys=True, allow_nan=False) + "\n")


# --------------------------------------------------------------------------------------------------
# scene_camera.json
# --------------------------------------------------------------------------------------------------


def read_scene_camera(path: PathLike) -> dict[int, SceneCamera]:
    """``scene_camera.json`` as ``{im_id: SceneCamera}`` (cam_K row-major 9, depth_scale, optional w2c)."""

    def parse(e: Any, where: tuple) -> SceneCamera:
        K = as_vector(require(e, "cam_K", path, where), 9, path, field_name(*where, "cam_K")).reshape(3, 3)
        check_intrinsics(K, path, field_name(*where, "cam_K"))
        depth_scale = as_float(e.get("depth_scale", 1.0), path, field_name(*where, "depth_scale"))
        R = t = None
        if "cam_R_w2c" in e or "cam_t_w2c" in e:
            R = as_vector(require(e, "cam_R_w2c", path, where), 9, path, field_name(*where, "cam_R_w2c"))
            R = R.reshape(3, 3)
            t = as_vector(require(e, "cam_t_w2c", path, where), 3, path, field_name(*where, "cam_t_w2c"))
        return SceneCamera(K=K, depth_scale=depth_scale, R_w2c=R, t_w2c=t)

    return _id_dict(read_json(path, kind=None), path, parse)


def write_scene_camera(path: PathLike, cameras: Mapping[int, SceneCamera]) -> None:
    """Write ``scene_camera.json`` from ``{im_id: SceneCamera}``."""
    content = {}
    for im_id, c in cameras.items():
        e: dict[str, Any] = {
            "cam_K": _floats(c.K, 9, f'["{im_id}"].cam_K', path),
            "depth_scale": _floats([c.depth_scale], 1, f'["{im_id}"].depth_scale', path)[0],
        }
        if c.R_w2c is not None or c.t_w2c is not None:
            if c.R_w2c is None or c.t_w2c is None:
                raise CvamInputError(path, f'["{im_id}"]', "cam_R_w2c and cam_t_w2c go together")
            e["cam_R_w2c"] = _floats(c.R_w2c, 9, f'["{im_id}"].cam_R_w2c', path)
            e["cam_t_w2c"] = _floats(c.t_w2c, 3, f'["{im_id}"].cam_t_w2c', path)
        content[int(im_id)] = e
    fileio.write_text(path, format_id_dict(content))


# --------------------------------------------------------------------------------------------------
# scene_gt.json
# --------------------------------------------------------------------------------------------------


def read_scene_gt(path: PathLike) -> dict[int, list[GtPose]]:
    """``scene_gt.json`` as ``{im_id: [GtPose, ...]}`` in file order (the order defines gt_idx)."""

    def parse(e: Any, where: tuple) -> GtPose:
        obj_id = as_int(require(e, "obj_id", path, where), path, field_name(*where, "obj_id"))
        R = as_vector(require(e, "cam_R_m2c", path, where), 9, path, field_name(*where, "cam_R_m2c"))
        R = check_rotation(R.reshape(3, 3), path, field_name(*where, "cam_R_m2c"))
        t = as_vector(require(e, "cam_t_m2c", path, where), 3, path, field_name(*where, "cam_t_m2c"))
        if not t[2] > 0:
            raise CvamInputError(path, field_name(*where, "cam_t_m2c"),
                                 f"t_z must be positive (the object in front of the camera), got {t[2]:g}")
        return GtPose(obj_id=obj_id, R_m2c=R, t_m2c=t)

    return _id_lists(read_json(path, kind=None), path, parse)


def write_scene_gt(path: PathLike, gts: Mapping[int, Sequence[GtPose]]) -> None:
    """Write ``scene_gt.json`` from ``{im_id: [GtPose, ...]}``."""
    content = {}
    for im_id, poses in gts.items():
        entries = []
        for i, g in enumerate(poses):
            where = f'["{im_id}"][{i}]'
            entries.append(
                {
                    "cam_R_m2c": _floats(g.R_m2c, 9, where + ".cam_R_m2c", path),
                    "cam_t_m2c": _floats(g.t_m2c, 3, where + ".cam_t_m2c", path),
                    "obj_id": int(g.obj_id),
                }
            )
        content[int(im_id)] = entries
    fileio.write_text(path, format_id_dict(content))


# --------------------------------------------------------------------------------------------------
# scene_gt_info.json
# --------------------------------------------------------------------------------------------------


def read_scene_gt_info(path: PathLike) -> dict[int, list[GtInfo]]:
    """``scene_gt_info.json`` as ``{im_id: [GtInfo, ...]}`` (same order as scene_gt.json)."""

    def parse(e: Any, where: tuple) -> GtInfo:
        def f(key: str) -> str:
            return field_name(*where, key)

        vf = as_float(require(e, "visib_fract", path, where), path, f("visib_fract"))
        if not 0.0 <= vf <= 1.0:
            raise CvamInputError(path, f("visib_fract"), f"expected a value in [0, 1], got {vf}")
        return GtInfo(
            bbox_obj=as_vector(require(e, "bbox_obj", path, where), 4, path, f("bbox_obj")),
            bbox_visib=as_vector(require(e, "bbox_visib", path, where), 4, path, f("bbox_visib")),
            px_count_all=as_int(require(e, "px_count_all", path, where), path, f("px_count_all")),
            px_count_valid=as_int(require(e, "px_count_valid", path, where), path, f("px_count_valid")),
            px_count_visib=as_int(require(e, "px_count_visib", path, where), path, f("px_count_visib")),
            visib_fract=vf,
        )

    return _id_lists(read_json(path, kind=None), path, parse)


def write_scene_gt_info(path: PathLike, infos: Mapping[int, Sequence[GtInfo]]) -> None:
    """Write ``scene_gt_info.json`` from ``{im_id: [GtInfo, ...]}`` (boxes and counts as ints)."""
    content = {}
    for im_id, entries in infos.items():
        out = []
        for i, g in enumerate(entries):
            where = f'["{im_id}"][{i}]'
            out.append(
                {
                    "bbox_obj": _ints(g.bbox_obj, 4, where + ".bbox_obj", path),
                    "bbox_visib": _ints(g.bbox_visib, 4, where + ".bbox_visib", path),
                    "px_count_all": int(g.px_count_all),
                    "px_count_valid": int(g.px_count_valid),
                    "px_count_visib": int(g.px_count_visib),
                    "visib_fract": _floats([g.visib_fract], 1, where + ".visib_fract", path)[0],
                }
            )
        content[int(im_id)] = out
    fileio.write_text(path, format_id_dict(content))


# --------------------------------------------------------------------------------------------------
# models_info.json
# --------------------------------------------------------------------------------------------------


def read_models_info(path: PathLike) -> dict[int, ObjectInfo]:
    """``models_info.json`` as ``{obj_id: ObjectInfo}`` (diameter, min/size xyz, symmetries; mm)."""

    def parse(e: Any, where: tuple) -> ObjectInfo:
        def f(*key: str | int) -> str:
            return field_name(*where, *key)

        diameter = as_float(require(e, "diameter", path, where), path, f("diameter"))
        if diameter <= 0:
            raise CvamInputError(path, f("diameter"), f"expected a positive diameter, got {diameter}")
        min_xyz = np.array([as_float(require(e, f"min_{a}", path, where), path, f(f"min_{a}")) for a in "xyz"])
        size_xyz = np.array([as_float(require(e, f"size_{a}", path, where), path, f(f"size_{a}")) for a in "xyz"])
        disc = e.get("symmetries_discrete", [])
        if not isinstance(disc, list):
            raise CvamInputError(path, f("symmetries_discrete"), f"expected a list, got {_kind(disc)}")
        sym_d = tuple(
            as_vector(s, 16, path, f("symmetries_discrete", i)).reshape(4, 4) for i, s in enumerate(disc)
        )
        cont = e.get("symmetries_continuous", [])
        if not isinstance(cont, list):
            raise CvamInputError(path, f("symmetries_continuous"), f"expected a list, got {_kind(cont)}")
        sym_c = []
        for i, s in enumerate(cont):
            w = (*where, "symmetries_continuous", i)
            axis = as_vector(require(s, "axis", path, w), 3, path, field_name(*w, "axis"))
            offset = as_vector(require(s, "offset", path, w), 3, path, field_name(*w, "offset"))
            if not np.any(axis):
                raise CvamInputError(path, field_name(*w, "axis"), "the axis must not be zero")
            sym_c.append((axis, offset))
        return ObjectInfo(
            obj_id=int(where[0]),
            diameter=diameter,
            min_xyz=min_xyz,
            size_xyz=size_xyz,
            symmetries_discrete=sym_d,
            symmetries_continuous=tuple(sym_c),
        )

    return _id_dict(read_json(path, kind=None), path, parse)


def write_models_info(path: PathLike, infos: Mapping[int, ObjectInfo]) -> None:
    """Write ``models_info.json`` from ``{obj_id: ObjectInfo}`` (symmetry keys only where present)."""
    content = {}
    for obj_id, o in infos.items():
        where = f'["{obj_id}"]'
        mn = _floats(o.min_xyz, 3, where + ".min_xyz", path)
        sz = _floats(o.size_xyz, 3, where + ".size_xyz", path)
        e: dict[str, Any] = {"diameter": _floats([o.diameter], 1, where + ".diameter", path)[0]}
        for a, m, s in zip("xyz", mn, sz):
            e[f"min_{a}"] = m
            e[f"size_{a}"] = s
        if o.symmetries_discrete:
            e["symmetries_discrete"] = [
                _floats(s, 16, f"{where}.symmetries_discrete[{i}]", path) for i, s in enumerate(o.symmetries_discrete)
            ]
        if o.symmetries_continuous:
            e["symmetries_continuous"] = [
                {
                    "axis": _floats(ax, 3, f"{where}.symmetries_continuous[{i}].axis", path),
                    "offset": _floats(off, 3, f"{where}.symmetries_continuous[{i}].offset", path),
                }
                for i, (ax, off) in enumerate(o.symmetries_continuous)
            ]
        content[int(obj_id)] = e
    fileio.write_text(path, format_id_dict(content))


# --------------------------------------------------------------------------------------------------
# test_targets_bop19.json
# --------------------------------------------------------------------------------------------------


def read_test_targets(path: PathLike) -> list[TestTarget]:
    """``test_targets_bop19.json`` (a list of {scene_id, im_id, obj_id, inst_count}) in file order."""
    obj = read_json(path, kind=None)
    if not isinstance(obj, list):
        raise CvamInputError(path, None, f"expected a JSON list of targets, got {_kind(obj)}")
    out = []
    for i, e in enumerate(obj):
        vals = {k: as_int(require(e, k, path, (i,)), path, field_name(i, k)) for k in
                ("scene_id", "im_id", "obj_id", "inst_count")}
        if vals["inst_count"] < 1:
            raise CvamInputError(path, field_name(i, "inst_count"), f"expected >= 1, got {vals['inst_count']}")
        out.append(TestTarget(**vals))
    return out


def write_test_targets(path: PathLike, targets: Sequence[TestTarget]) -> None:
    """Write ``test_targets_bop19.json``, one target per line, in the given order."""
    content = [
        {"im_id": int(t.im_id), "inst_count": int(t.inst_count), "obj_id": int(t.obj_id), "scene_id": int(t.scene_id)}
        for t in targets
    ]
    fileio.write_text(path, format_list(content))
