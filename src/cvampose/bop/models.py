"""3D object models (PLY/OBJ in millimetres) and the ``models_info`` entry computed from one.

Models are loaded with trimesh and ``process=False`` so the vertex order of the file is kept (BOP's
``models_eval`` vertices are the points MSSD/MSPD are measured on). :func:`save_model_ply` writes a
little-endian binary PLY (float32 x, y, z; uchar red, green, blue; uchar-int face lists) that the BOP
toolkit's ``inout.load_ply``, MeshLab and trimesh read.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm import tqdm

from cvampose import fileio
from cvampose.bop.records import ObjectInfo, ObjectModel
from cvampose.errors import CvamInputError

_PAIR_BLOCK_BYTES = 64 << 20  # float64 pair distances per block of the diameter's all-pairs pass

PathLike = str | os.PathLike

MODEL_SUFFIXES = (".ply", ".obj")


def load_model(path: PathLike, obj_id: int) -> ObjectModel:
    """Load a PLY or OBJ model (mm) as an :class:`ObjectModel`; vertex colours (RGB uint8) if present.

    Textured models get per-vertex colours sampled from the texture; untextured, uncoloured ones None.
    """
    import trimesh  # local: trimesh is slow to import; only reading a mesh file needs it

    path = Path(path)
    if not path.is_file():
        raise CvamInputError(path, None, "model file not found")
    if path.suffix.lower() not in MODEL_SUFFIXES:
        raise CvamInputError(path, None, f"unsupported model format {path.suffix!r} (expected .ply or .obj)")
    kwargs = {"maintain_order": True} if path.suffix.lower() == ".obj" else {}
    try:
        mesh = trimesh.load(str(path), process=False, force="mesh", **kwargs)
    except Exception as exc:  # trimesh raises many types for malformed files
        raise CvamInputError(path, None, f"cannot read the mesh: {exc}") from None
    vertices = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    if len(vertices) == 0:
        raise CvamInputError(path, "vertex", "the model has no vertices")
    if not np.all(np.isfinite(vertices)):
        raise CvamInputError(path, "vertex", "the model has NaN or infinite vertex coordinates")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise CvamInputError(path, "face", "a face refers to a vertex that does not exist")
    return ObjectModel(
        obj_id=int(obj_id),
        vertices=vertices,
        faces=faces,
        vertex_colors=_vertex_colors(mesh, len(vertices)),
        path=str(path),
    )


def _vertex_colors(mesh, n: int) -> np.ndarray | None:
    visual = getattr(mesh, "visual", None)
    kind = getattr(visual, "kind", None)
    if kind is None:
        return None
    try:
        if kind == "texture":
            visual = visual.to_color()
        colors = np.asarray(visual.vertex_colors)
    except Exception:  # a texture that cannot be sampled: treat as uncoloured
        return None
    if colors.ndim != 2 or colors.shape[0] != n or colors.shape[1] < 3:
        return None
    return np.ascontiguousarray(colors[:, :3], dtype=np.uint8)


def save_model_ply(path: PathLike, model: ObjectModel) -> None:
    """Write ``model`` as a binary little-endian PLY (float32 mm vertices, RGB colours if present)."""
    v = np.asarray(model.vertices, dtype=np.float64)
    f = np.asarray(model.faces, dtype=np.int64).reshape(-1, 3)
    if v.ndim != 2 or v.shape[1] != 3:
        raise CvamInputError(path, "vertices", f"expected shape (N, 3), got {v.shape}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise CvamInputError(path, "faces", "a face refers to a vertex that does not exist")
    colors = model.vertex_colors
    header = ["ply", "format binary_little_endian 1.0", "comment written by cvampose", f"element vertex {len(v)}"]
    header += ["property float x", "property float y", "property float z"]
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != (len(v), 3):
            raise CvamInputError(path, "vertex_colors", f"expected shape ({len(v)}, 3), got {colors.shape}")
        header += ["property uchar red", "property uchar green", "property uchar blue"]
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    header += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    vert = np.empty(len(v), dtype=fields)
    for i, a in enumerate("xyz"):
        vert[a] = v[:, i]
    if colors is not None:
        for i, c in enumerate(("red", "green", "blue")):
            vert[c] = colors[:, i]
    face = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = f
    data = ("\n".join(header) + "\n").encode("ascii") + vert.tobytes() + face.tobytes()
    fileio.write_bytes(path, data)


def max_pairwise_distance(points: np.ndarray, progress: bool | None = None) -> float:
    """The maximum distance between two of ``points`` (N,3), exact to float64 rounding; pass hull vertices.

    A lower bound from two farthest-point sweeps first; a point whose distance to the centroid plus the
    largest such distance stays under it can be in no longer pair and is dropped (for an elongated shape,
    nearly all). The rest are compared all against all as |a|² + |b|² − 2a·b in blocks of bounded memory
    (a matrix product per block), the best pair of each block recomputed as |a − b|². A round object keeps
    every hull vertex: 160k of them take about a minute, shown by a progress bar (``progress``: None, on a
    terminal with more than 20,000 of them; False: never)."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 2:
        return 0.0
    q = p - p.mean(axis=0)
    r = np.linalg.norm(q, axis=1)
    i = int(r.argmax())
    j = int(np.linalg.norm(q - q[i], axis=1).argmax())
    k = int(np.linalg.norm(q - q[j], axis=1).argmax())
    best = max(float(np.sum((q[i] - q[j]) ** 2)), float(np.sum((q[j] - q[k]) ** 2)))
    q = q[r + r.max() >= np.sqrt(best) * (1.0 - 1e-9)]  # the rest cannot reach the bound with any partner
    sq = np.einsum("ij,ij->i", q, q)
    rows = max(1, _PAIR_BLOCK_BYTES // (8 * len(q)))
    starts = range(0, len(q), rows)
    if progress is None:
        progress = len(q) > 20_000 and sys.stderr.isatty()
    for s in tqdm(starts, desc=f"diameter of {len(q):,} hull vertices", unit="block", disable=not progress,
                  leave=False, file=sys.stderr):
        block = q[s:s + rows] @ q[s:].T  # pairs (i, j >= s) cover every pair once
        block *= -2.0
        block += sq[s:s + rows, None]
        block += sq[None, s:]
        a_, b_ = np.unravel_index(int(block.argmax()), block.shape)
        best = max(best, float(np.sum((q[s + a_] - q[s + b_]) ** 2)))
    return float(np.sqrt(best))


def model_diameter(vertices: np.ndarray, progress: bool | None = None) -> float:
    """Max distance between two vertices (mm), exact: the farthest pair lies on the convex hull."""
    # local: SciPy is slow to import; only a new model's diameter needs it
    from scipy.spatial import ConvexHull, QhullError

    v = np.unique(np.asarray(vertices, dtype=np.float64), axis=0)
    if len(v) < 2:
        return 0.0
    try:
        candidates = v[ConvexHull(v).vertices]
    except (QhullError, ValueError):  # flat or degenerate point sets: compare all pairs
        candidates = v
    return max_pairwise_distance(candidates, progress)


def compute_object_info(
    model: ObjectModel,
    symmetries_discrete: Sequence[np.ndarray] = (),
    symmetries_continuous: Sequence[tuple[np.ndarray, np.ndarray]] = (),
    progress: bool | None = None,
) -> ObjectInfo:
    """The ``models_info.json`` entry of a model: exact diameter, bounding box min/size (mm), symmetries given
    (``progress``: the diameter's progress bar, see :func:`max_pairwise_distance`)."""
    v = np.asarray(model.vertices, dtype=np.float64)
    if len(v) == 0:
        raise CvamInputError(model.path, "vertices", "the model has no vertices")
    mn, mx = v.min(axis=0), v.max(axis=0)
    return ObjectInfo(
        obj_id=int(model.obj_id),
        diameter=model_diameter(v, progress),
        min_xyz=mn,
        size_xyz=mx - mn,
        symmetries_discrete=tuple(np.asarray(s, dtype=np.float64).reshape(4, 4) for s in symmetries_discrete),
        symmetries_continuous=tuple(
            (np.asarray(a, dtype=np.float64).reshape(3), np.asarray(o, dtype=np.float64).reshape(3))
            for a, o in symmetries_continuous
        ),
    )
