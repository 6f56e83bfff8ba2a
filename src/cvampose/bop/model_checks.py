"""The user's meshes checked before anything is rendered from them: files and ids, units, vertex colours, the
surface, and symmetries (declared in ``models_info.json``, or suspected from the geometry), each said in one
line; what cannot work is a :class:`~cvampose.errors.CvamInputError` naming the file (exit 2).

Layouts (:func:`model_files`, which ``cvampose synth --models`` reads too): a BOP ``models/`` folder
(``models_info.json`` and ``obj_NNNNNN.ply``: the ids are its keys), PLY/OBJ files all named ``obj_NNNNNN``
without ``models_info.json`` (ids from the names, the info computed from the meshes), or any PLY/OBJ files
(ids 1..N in name order, the info computed). Two files or two keys of one id are an error.

Units: BOP models are in millimetres; a diameter under :data:`MIN_DIAMETER_MM` (a mesh in metres: 0.1 for a
100 mm part) or over :data:`MAX_DIAMETER_MM` (micrometres, or a scene rather than an object) is an error that
names the scale to apply, not a silent rescale: the poses, the VSD tolerance (15 mm) and the placement
distances are all in mm, and a wrong guess would give a run whose translations are off by 1,000.

Symmetries are never changed here. Where none are declared, a few candidate rotations are tried about the
surface's principal axes and the model's x, y, z axes through the surface centroid: 180°, 120° and 90°, and
"continuous" (eight unrelated angles, all of which must pass). A rotation counts as a symmetry where the
largest distance of the rotated surface points (the vertices, up to 4,000 of them, and 2,000 area-weighted
samples) to the surface, exact point-to-triangle distances, is at most :data:`SYMMETRY_TOLERANCE` of the
diameter, and, with vertex colours, where the colours at the matched points agree (mean |ΔRGB| at most
:data:`COLOUR_TOLERANCE` of 255): a symmetric shape painted asymmetrically looks different from each side.
Each suspected symmetry is a warning with the rotation; declared ones are tested the same way and a declared
one that moves the surface by more than :data:`NEAR_MAX` of the diameter is a warning too.
"""

from __future__ import annotations

import json
import logging
import math
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable

import numpy as np
from tqdm import tqdm

from cvampose.bop import layout
from cvampose.bop.files import read_models_info
from cvampose.bop.models import MODEL_SUFFIXES, compute_object_info, load_model
from cvampose.bop.records import ObjectInfo, ObjectModel
from cvampose.bop.symmetries import axis_angle_to_rotmat
from cvampose.errors import CvamInputError
from cvampose.fileio import MAX_JSON_BYTES, read_user_text

log = logging.getLogger(__name__)

MIN_DIAMETER_MM = 5.0  # below: the mesh looks like metres
MAX_DIAMETER_MM = 5000.0  # above: micrometres (or a scene, not an object)
SYMMETRY_TOLERANCE = 0.01  # the largest surface distance of a symmetry, as a fraction of the diameter
NEAR_MEAN, NEAR_MAX = 0.01, 0.05  # a near symmetry (look-alike views): mean and largest distance / diameter
COLOUR_TOLERANCE = 0.05  # mean |ΔRGB| / 255 at matched points beyond which colours break a symmetry
DISCRETE_ANGLES = (180.0, 120.0, 90.0)  # degrees
CONTINUOUS_ANGLES = (17.0, 41.0, 73.0, 109.0, 151.0, 199.0, 241.0, 307.0)  # no simple fraction of a turn
_REFERENCE_SAMPLES = 30_000  # area-weighted surface points (plus every face's centroid) of the KD-tree
_QUERY_SAMPLES = 2_000
_QUERY_VERTICES = 4_000
_CANDIDATE_FACES = 12  # triangles tried per query point: those of its nearest reference points
_BOP_NAME = re.compile(r"^obj_(\d+)$")


# ------------------------------------------------------------------------------------------- the files


def model_files(models_dir: str | Path) -> tuple[list[tuple[int, Path]], dict[int, ObjectInfo] | None, str]:
    """``([(obj_id, mesh path)], the declared models_info or None, how the ids were read)`` of a folder of
    meshes (see the module docstring); a missing folder, no mesh, an id listed without its file and two
    files or keys of one id are CvamInputErrors."""
    d = Path(models_dir)
    if not d.is_dir():
        raise CvamInputError(d, None, "--models must be a folder of PLY/OBJ meshes (or a BOP models/ folder)")
    info_path = d / "models_info.json"
    if info_path.is_file():
        _refuse_duplicate_keys(info_path)
        given = read_models_info(info_path)
        files = []
        for obj_id in sorted(given):
            p = d / layout.model_name(obj_id)
            if not p.is_file():
                raise CvamInputError(p, None, f"models_info.json lists obj_id {obj_id} but its model file is missing")
            files.append((obj_id, p))
        return files, given, "from models_info.json"
    paths = sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in MODEL_SUFFIXES)
    if not paths:
        raise CvamInputError(d, None, "no .ply or .obj meshes found")
    named = [_BOP_NAME.match(p.stem) for p in paths]
    if all(named):
        seen: dict[int, Path] = {}
        for p, m in zip(paths, named):
            obj_id = int(m.group(1))
            if obj_id in seen:
                raise CvamInputError(p, None, f"duplicate obj_id {obj_id}: {seen[obj_id].name} has it too "
                                     "(keep one file per object)")
            if obj_id < 1:
                raise CvamInputError(p, None, "BOP object ids start at 1")
            seen[obj_id] = p
        return sorted(seen.items()), None, "from the file names (obj_NNNNNN)"
    return [(i + 1, p) for i, p in enumerate(paths)], None, "1..N in file-name order"


def _refuse_duplicate_keys(path: Path) -> None:
    """Two top-level keys of one id in ``models_info.json`` (``"1"`` twice, or ``"1"`` and ``"01"``) are a
    CvamInputError: a JSON reader would keep the last silently."""
    pairs: list[list[tuple[str, Any]]] = []

    def hook(items: list[tuple[str, Any]]) -> dict:
        pairs.append(items)
        return dict(items)

    try:
        json.loads(read_user_text(path, "a JSON file", MAX_JSON_BYTES), object_pairs_hook=hook)
    except ValueError:
        return  # malformed JSON: read_models_info names the line
    if not pairs:
        return
    seen: dict[int, str] = {}
    for key, _ in pairs[-1]:  # the top level is the last object the hook sees
        try:
            obj_id = int(key)
        except ValueError:
            return  # read_models_info names the key
        if obj_id in seen:
            raise CvamInputError(path, f'"{key}"', f"duplicate obj_id {obj_id} (the key \"{seen[obj_id]}\" has it "
                                 "too): one entry per object")
        seen[obj_id] = key


# ------------------------------------------------------------------------------------------- the surface


@dataclass(frozen=True)
class SurfaceStats:
    """What the triangle list says of the surface: edges with one triangle (holes) or more than two."""

    boundary_edges: int
    nonmanifold_edges: int
    degenerate_faces: int

    @property
    def closed(self) -> bool:
        """Whether every edge joins exactly two triangles (a closed, manifold surface)."""
        return self.boundary_edges == 0 and self.nonmanifold_edges == 0


def surface_stats(model: ObjectModel) -> SurfaceStats:
    """Boundary, non-manifold edges and zero-area faces, after merging vertices at the same position (files
    often repeat a vertex per face, which is no hole)."""
    v = np.asarray(model.vertices, np.float64)
    f = np.asarray(model.faces, np.int64).reshape(-1, 3)
    scale = max(float(np.ptp(v, axis=0).max()), 1e-12)
    _, merged = np.unique(np.round(v / (scale * 1e-7)), axis=0, return_inverse=True)
    f = merged.reshape(-1)[f]
    degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    f = f[~degenerate]
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return SurfaceStats(int(np.sum(counts == 1)), int(np.sum(counts > 2)), int(degenerate.sum()))


def closest_points_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (N,3) of the point of each triangle (a, b, c) (N,3) closest to p (N,3), exact
    (the Voronoi regions of the vertices, edges and face; C. Ericson, Real-Time Collision Detection, 5.1.5)."""
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v, w = vb / denom, vc / denom
        bary = np.stack([1.0 - v - w, v, w], axis=-1)  # inside the face
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        regions = [  # the later ones win: vertex regions over edge regions over the face
            (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), np.stack([0 * t, 1 - t, t], -1),  # edge bc
        ]
        t = d2 / (d2 - d6)
        regions += [(vb <= 0) & (d2 >= 0) & (d6 <= 0), np.stack([1 - t, 0 * t, t], -1)]  # edge ac
        t = d1 / (d1 - d3)
        regions += [(vc <= 0) & (d1 >= 0) & (d3 <= 0), np.stack([1 - t, t, 0 * t], -1)]  # edge ab
    one = np.ones_like(d1)
    zero = np.zeros_like(d1)
    regions += [(d6 >= 0) & (d5 <= d6), np.stack([zero, zero, one], -1),  # vertex c
                (d3 >= 0) & (d4 <= d3), np.stack([zero, one, zero], -1),  # vertex b
                (d1 <= 0) & (d2 <= 0), np.stack([one, zero, zero], -1)]  # vertex a
    for mask, value in zip(regions[::2], regions[1::2]):
        bary = np.where(mask[:, None], value, bary)
    return bary


class _Surface:
    """A mesh's triangles with a KD-tree of surface points, for nearest-surface distances and colours."""

    def __init__(self, model: ObjectModel, seed: int = 0):
        # local: SciPy is slow to import; only checking meshes needs its KD-tree
        from scipy.spatial import cKDTree

        v = np.asarray(model.vertices, np.float64)
        f = np.asarray(model.faces, np.int64).reshape(-1, 3)
        tri = v[f]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        keep = area > 0
        if not keep.any():
            raise CvamInputError(model.path, "face", "every triangle has zero area (a flat or degenerate mesh)")
        self.faces, self.tri, self.area = f[keep], tri[keep], area[keep]
        self.colors = None if model.vertex_colors is None else np.asarray(model.vertex_colors, np.float64)
        rng = np.random.default_rng([seed, 1])
        ref_face, ref_bary = self._draw(rng, _REFERENCE_SAMPLES)
        centroid_face = np.arange(len(self.faces))
        self.ref_face = np.concatenate([centroid_face, ref_face])
        samples = self._points(ref_face, ref_bary)
        centroids = self.tri.mean(axis=1)
        self.tree = cKDTree(np.concatenate([centroids, samples]))
        self.centroid = (centroids * self.area[:, None]).sum(0) / self.area.sum()
        # queries: vertices (where the features are) and area samples of another stream
        q_face, q_bary = self._draw(np.random.default_rng([seed, 2]), _QUERY_SAMPLES)
        used = np.unique(self.faces)
        if len(used) > _QUERY_VERTICES:
            used = np.sort(np.random.default_rng([seed, 3]).choice(used, _QUERY_VERTICES, replace=False))
        self.query = np.concatenate([v[used], self._points(q_face, q_bary)])
        self.query_colors = None
        if self.colors is not None:
            self.query_colors = np.concatenate([self.colors[used], self._colors(q_face, q_bary)])
        # the surface's exact second moments: a uniform triangle has E[x x^T] = (sum v v^T + s s^T) / 12, s = sum v
        tri_c = self.tri - self.centroid
        total = tri_c.sum(axis=1)
        moments = np.einsum("fkd,fke->fde", tri_c, tri_c) + np.einsum("fd,fe->fde", total, total)
        covariance = np.einsum("f,fde->de", self.area, moments) / (12.0 * self.area.sum())
        self.principal_axes = np.linalg.eigh(covariance)[1].T  # rows, smallest variance first

    def _draw(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        face = rng.choice(len(self.area), size=n, p=self.area / self.area.sum())
        r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
        return face, np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=-1)

    def _points(self, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
        return np.einsum("nk,nkd->nd", bary, self.tri[face])

    def _colors(self, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
        return np.einsum("nk,nkd->nd", bary, self.colors[self.faces[face]])

    def distances(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Each point's distance (mm) to the surface and, with vertex colours, the colour there (N,3)."""
        k = min(_CANDIDATE_FACES, self.tree.n)
        _, nearest = self.tree.query(points, k=k)
        nearest = np.asarray(nearest).reshape(len(points), k)
        face = self.ref_face[nearest].reshape(-1)
        p = np.repeat(points, k, axis=0)
        tri = self.tri[face]
        bary = closest_points_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
        dist = np.linalg.norm(p - np.einsum("nk,nkd->nd", bary, tri), axis=1).reshape(-1, k)
        best = dist.argmin(axis=1)
        rows = np.arange(len(points))
        colour = None
        if self.colors is not None:
            pick = best + rows * k
            colour = self._colors(face[pick], bary[pick])
        return dist[rows, best], colour


# ------------------------------------------------------------------------------------------- symmetries


@dataclass(frozen=True)
class SymmetryTest:
    """One candidate (or declared) transformation and how far it moves the surface."""

    kind: str  # "discrete" or "continuous"
    axis: tuple[float, float, float]  # unit axis in the model frame
    point: tuple[float, float, float]  # a point of the axis, mm (model frame)
    angle_deg: float | None  # None for continuous
    max_distance: float  # the largest distance of the moved surface points to the surface / diameter
    mean_distance: float  # their mean / diameter
    colour_difference: float | None  # mean |ΔRGB| / 255 at the matched points (None without vertex colours)

    @property
    def geometric(self) -> bool:
        """Whether the shape maps onto itself within :data:`SYMMETRY_TOLERANCE`."""
        return self.max_distance <= SYMMETRY_TOLERANCE

    @property
    def coloured_alike(self) -> bool:
        """Whether the colours agree too (always, without vertex colours)."""
        return self.colour_difference is None or self.colour_difference <= COLOUR_TOLERANCE

    @property
    def near(self) -> bool:
        """A near symmetry: not within the tolerance, but views related by it look alike."""
        return not self.geometric and self.mean_distance <= NEAR_MEAN and self.max_distance <= NEAR_MAX

    def describe(self) -> str:
        """``180° about [0, 0, 1] through [0, 0, 5] mm`` or ``continuous about ...``."""
        what = "continuous" if self.angle_deg is None else f"{self.angle_deg:g}°"
        return f"{what} about {_vec(self.axis, 3)} through {_vec(self.point, 1)} mm"


def describe_all(tests: list[SymmetryTest], most: int = 3) -> str:
    """The tests grouped by axis (``180° and 90° about [1, 0, 0] through [0, 0, 0] mm``), at most ``most``
    axes and how many more."""
    groups: dict[tuple, list[SymmetryTest]] = {}
    for t in tests:
        groups.setdefault((t.axis, t.point), []).append(t)
    parts = []
    for (axis, point), ts in groups.items():
        what = " and ".join("continuous" if t.angle_deg is None else f"{t.angle_deg:g}°" for t in ts)
        parts.append(f"{what} about {_vec(axis, 3)} through {_vec(point, 1)} mm")
    more = f"; and {len(parts) - most} more axes" if len(parts) > most else ""
    return "; ".join(parts[:most]) + more


def _vec(x: Iterable[float], digits: int) -> str:
    """``[0, 0.707, -0.707]``: rounded, trailing zeros and minus zeros dropped."""
    def one(v: float) -> str:
        text = f"{round(float(v), digits) + 0.0:.{digits}f}".rstrip("0").rstrip(".")
        return "0" if text in ("-0", "") else text

    return "[" + ", ".join(one(v) for v in x) + "]"


def _move(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return points @ R.T + t


def _score(surface: _Surface, diameter: float, transforms: list[tuple[np.ndarray, np.ndarray]]
           ) -> tuple[float, float, float | None]:
    """(max, mean distance / diameter, colour difference) over every transform (the worst of them)."""
    worst_max, worst_mean, worst_colour = 0.0, 0.0, None
    for R, t in transforms:
        dist, colour = surface.distances(_move(surface.query, R, t))
        worst_max = max(worst_max, float(dist.max()) / diameter)
        worst_mean = max(worst_mean, float(dist.mean()) / diameter)
        if colour is not None:
            diff = float(np.abs(colour - surface.query_colors).mean()) / 255.0
            worst_colour = diff if worst_colour is None else max(worst_colour, diff)
        if worst_max > NEAR_MAX:
            break  # already no symmetry, near or not
    return worst_max, worst_mean, worst_colour


def _about(axis: np.ndarray, point: np.ndarray, angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
    R = axis_angle_to_rotmat(axis, math.radians(angle_deg))
    return R, point - R @ point


def _candidate_axes(surface: _Surface) -> list[np.ndarray]:
    """The model's x, y, z axes, then the principal axes of the surface that are not within 3° of one of those
    (a CAD model is usually drawn along its symmetry axes; a principal axis is one wherever it is drawn)."""
    axes: list[np.ndarray] = []
    for a in [*np.eye(3), *surface.principal_axes[::-1]]:
        a = a / np.linalg.norm(a)
        a = a if a[np.argmax(np.abs(a))] > 0 else -a
        if all(abs(float(a @ b)) < math.cos(math.radians(3.0)) for b in axes):
            axes.append(a)
    return axes


def suspect_symmetries(surface: _Surface, diameter: float) -> list[SymmetryTest]:
    """The candidate rotations (module docstring) that map the shape within :data:`NEAR_MAX`; per axis the
    continuous one where it holds, else its discrete angles."""
    found = []
    c = surface.centroid
    for axis in _candidate_axes(surface):
        def test(kind: str, angles: tuple[float, ...], angle: float | None) -> SymmetryTest:
            worst = _score(surface, diameter, [_about(axis, c, a) for a in angles])
            return SymmetryTest(kind, tuple(float(x) for x in axis), tuple(float(x) for x in c), angle, *worst)

        cont = test("continuous", CONTINUOUS_ANGLES, None)
        if cont.geometric:
            found.append(cont)
            continue
        for angle in DISCRETE_ANGLES:
            t = test("discrete", (angle,), angle)
            if t.geometric or t.near:
                found.append(t)
    return found


def declared_symmetry_tests(surface: _Surface, info: ObjectInfo) -> list[SymmetryTest]:
    """How far each declared symmetry of ``info`` moves the surface (continuous: at the eight angles)."""
    out = []
    for m in info.symmetries_discrete:
        m = np.asarray(m, np.float64).reshape(4, 4)
        R, t = m[:3, :3], m[:3, 3]
        rotvec = _rotation_axis_angle(R)
        worst = _score(surface, info.diameter, [(R, t)])
        out.append(SymmetryTest("discrete", rotvec[0], tuple(float(x) for x in t), rotvec[1], *worst))
    for axis, offset in info.symmetries_continuous:
        a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
        o = np.asarray(offset, np.float64)
        worst = _score(surface, info.diameter, [_about(a, o, ang) for ang in CONTINUOUS_ANGLES])
        out.append(SymmetryTest("continuous", tuple(float(x) for x in a), tuple(float(x) for x in o), None, *worst))
    return out


def _rotation_axis_angle(R: np.ndarray) -> tuple[tuple[float, float, float], float]:
    """(unit axis, angle in degrees) of a rotation matrix (any axis for the identity)."""
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))))
    w, vecs = np.linalg.eig(R)
    axis = np.real(vecs[:, int(np.argmin(np.abs(w - 1.0)))])
    axis = axis / (np.linalg.norm(axis) or 1.0)
    return tuple(float(x) for x in axis), round(angle, 3)


# ------------------------------------------------------------------------------------------- the check


@dataclass(frozen=True)
class MeshCheck:
    """What one mesh was found to be."""

    obj_id: int
    path: str
    vertices: int
    faces: int
    info: ObjectInfo  # computed from the mesh, with the declared symmetries
    vertex_colors: bool
    plain_colour: bool  # one colour (or none: the generator gives it one)
    surface: SurfaceStats
    declared: tuple[SymmetryTest, ...] = ()
    suspected: tuple[SymmetryTest, ...] = ()
    declared_diameter: float | None = None  # models_info.json's, where there is one

    @property
    def name(self) -> str:
        """``obj 3 (bracket.ply)``: how the lines name it."""
        return f"obj {self.obj_id} ({Path(self.path).name})"


@dataclass
class ModelsCheck:
    """The check of a folder of meshes: the meshes, where the ids came from, the lines to say."""

    root: str
    ids_from: str
    has_models_info: bool
    meshes: list[MeshCheck]
    ignored: list[str] = field(default_factory=list)  # mesh files of a BOP folder not in models_info.json

    @property
    def infos(self) -> dict[int, ObjectInfo]:
        """The ``models_info`` entries the meshes give (geometry from the mesh, symmetries declared)."""
        return {m.obj_id: m.info for m in self.meshes}

    def found(self) -> list[str]:
        """One line each: the meshes and ids, models_info.json, the units, colours, surfaces, symmetries."""
        ms = self.meshes
        ids = ", ".join(str(m.obj_id) for m in ms)
        lines = [f"meshes: {len(ms)} in {self.root}, ids {ids} ({self.ids_from})"]
        if self.has_models_info:
            lines.append("models_info.json: read; the geometry (diameter, bounding box) is recomputed from the "
                         "meshes, the declared symmetries are kept")
        else:
            lines.append("models_info.json: none, computed from the meshes (exact diameter, bounding box; no "
                         "symmetries)")
        d = [m.info.diameter for m in ms]
        lines.append(f"units: millimetres assumed; diameters {min(d):,.1f}–{max(d):,.1f} mm (expected "
                     f"{MIN_DIAMETER_MM:g}–{MAX_DIAMETER_MM:,.0f})")
        coloured = [m.obj_id for m in ms if m.vertex_colors]
        plain = [m.obj_id for m in ms if m.plain_colour]
        lines.append(f"vertex colours: {_ids(coloured) or 'none'}; plain colour: {_ids(plain) or 'none'}"
                     + (" (no colours in the file: the generator gives each one plain colour)"
                        if any(not m.vertex_colors for m in ms) else ""))
        open_ = [m.obj_id for m in ms if not m.surface.closed]
        lines.append("surfaces: " + ("all closed" if not open_ else f"closed except {_ids(open_)} (see the "
                                     "warnings)"))
        declared = [f"obj {m.obj_id}: " + ", ".join(t.describe() for t in m.declared) for m in ms if m.declared]
        lines.append("symmetries declared: " + ("; ".join(declared) if declared else "none"))
        tested = [m for m in ms if not m.declared]
        if tested:
            sym = [m.obj_id for m in tested if any(t.geometric and t.coloured_alike for t in m.suspected)]
            near = [m.obj_id for m in tested if any(t.near and t.coloured_alike for t in m.suspected)]
            painted = [m.obj_id for m in tested if any(t.geometric and not t.coloured_alike for t in m.suspected)]
            lines.append(f"symmetries suspected where none are declared ({len(tested)} meshes tested: 180°, "
                         f"120°, 90°, continuous about the principal and x, y, z axes): {_ids(sym) or 'none'}"
                         + (f"; look-alike views (nearly symmetric): {_ids(near)}" if near else "")
                         + (f"; a symmetric shape with asymmetric colours (no symmetry): {_ids(painted)}"
                            if painted else ""))
        return lines

    def warnings(self) -> list[str]:
        """One line per doubt: undeclared symmetries, wrong declared ones, open surfaces, a declared
        diameter that is not the mesh's, mesh files that models_info.json does not list."""
        out = []
        for m in self.meshes:
            if not m.surface.closed:
                s = m.surface
                out.append(f"{m.name}: the surface is not closed and manifold ({s.boundary_edges} edges of one "
                           f"triangle: holes; {s.nonmanifold_edges} of more than two: parts joined along an edge): it "
                           "is used as it is (ray casting needs no closed surface, MSSD/MSPD use the vertices), but "
                           "a hole shows the inside in the training images")
            sym = [t for t in m.suspected if t.geometric and t.coloured_alike]
            if sym:
                worst = max(t.max_distance for t in sym)
                out.append(f"{m.name}: no symmetry declared, but the mesh looks symmetric under {describe_all(sym)} "
                           f"(the surface moves by at most {100 * worst:.2f} % of the diameter): the run treats it "
                           "as asymmetric; if its appearance is symmetric too, declare it in models_info.json "
                           "(symmetries_discrete / symmetries_continuous) and rerun")
            for t in m.declared:
                if t.max_distance > NEAR_MAX:
                    out.append(f"{m.name}: the declared symmetry {t.describe()} moves the surface by up to "
                               f"{100 * t.max_distance:.1f} % of the diameter: check models_info.json")
            if m.declared_diameter is not None and abs(m.declared_diameter - m.info.diameter) > 0.01 * m.info.diameter:
                out.append(f"{m.name}: models_info.json says diameter {m.declared_diameter:g} mm, the mesh's is "
                           f"{m.info.diameter:.2f} mm: the mesh's is used")
        if self.ignored:
            out.append(f"{self.root}: not in models_info.json, ignored: {', '.join(self.ignored)}")
        return out

    def to_json(self) -> dict[str, Any]:
        """JSON-ready: what was found per mesh, and the lines."""
        def test_json(t: SymmetryTest) -> dict:
            return {"kind": t.kind, "axis": list(t.axis), "point_mm": list(t.point), "angle_deg": t.angle_deg,
                    "max_distance": round(t.max_distance, 5), "mean_distance": round(t.mean_distance, 5),
                    "colour_difference": None if t.colour_difference is None else round(t.colour_difference, 4),
                    "symmetric": t.geometric and t.coloured_alike, "near": t.near}

        return {
            "root": self.root, "ids_from": self.ids_from, "models_info": self.has_models_info,
            "meshes": [{"obj_id": m.obj_id, "path": m.path, "vertices": m.vertices, "faces": m.faces,
                        "diameter_mm": round(m.info.diameter, 4), "vertex_colors": m.vertex_colors,
                        "plain_colour": m.plain_colour, "boundary_edges": m.surface.boundary_edges,
                        "nonmanifold_edges": m.surface.nonmanifold_edges,
                        "declared": [test_json(t) for t in m.declared],
                        "suspected": [test_json(t) for t in m.suspected]} for m in self.meshes],
            "ignored": self.ignored, "found": self.found(), "warnings": self.warnings(),
        }


def _ids(ids: list[int]) -> str:
    return ", ".join(str(i) for i in ids)


def check_units(path: str | Path, diameter: float) -> None:
    """A diameter outside :data:`MIN_DIAMETER_MM`..:data:`MAX_DIAMETER_MM` is a CvamInputError naming the scale."""
    if diameter < MIN_DIAMETER_MM:
        raise CvamInputError(path, "diameter", f"{diameter:.4g}: this looks like a mesh in metres (BOP models are "
                             f"in millimetres, an object {MIN_DIAMETER_MM:g}–{MAX_DIAMETER_MM:,.0f} mm across): "
                             "scale it by 1000 (trimesh: mesh.apply_scale(1000)) and rerun")
    if diameter > MAX_DIAMETER_MM:
        raise CvamInputError(path, "diameter", f"{diameter:,.0f}: this looks like micrometres or a whole scene (BOP "
                             f"models are in millimetres, an object {MIN_DIAMETER_MM:g}–{MAX_DIAMETER_MM:,.0f} mm "
                             "across): scale it by 0.001 if it is in micrometres")


def check_mesh(obj_id: int, path: Path, declared: ObjectInfo | None = None, symmetries: bool = True) -> MeshCheck:
    """Load and check one mesh (an empty, flat or wrongly scaled one is a CvamInputError); ``symmetries``:
    test the declared ones, or suspect some where none are declared."""
    model = load_model(path, obj_id)  # unreadable, no vertices, NaN: CvamInputError
    if len(model.faces) == 0:
        raise CvamInputError(path, "face", "the mesh has no triangles (a point cloud cannot be rendered)")
    info = compute_object_info(model)
    if info.diameter <= 0:
        raise CvamInputError(path, "vertex", "the mesh is degenerate (all vertices coincide)")
    check_units(path, info.diameter)
    if declared is not None:
        info = replace(info, symmetries_discrete=declared.symmetries_discrete,
                       symmetries_continuous=declared.symmetries_continuous)
    colors = model.vertex_colors
    plain = colors is None or len(np.unique(colors, axis=0)) == 1
    surface = _Surface(model)  # every triangle of zero area: CvamInputError
    tests_declared, suspected = (), ()
    if symmetries:
        if info.is_symmetric:
            tests_declared = tuple(declared_symmetry_tests(surface, info))
        else:
            suspected = tuple(suspect_symmetries(surface, info.diameter))
    return MeshCheck(obj_id=obj_id, path=str(path), vertices=len(model.vertices), faces=len(model.faces), info=info,
                     vertex_colors=colors is not None, plain_colour=plain, surface=surface_stats(model),
                     declared=tests_declared, suspected=suspected,
                     declared_diameter=None if declared is None else float(declared.diameter))


def check_models(models_dir: str | Path, symmetries: bool = True, progress: bool = True) -> ModelsCheck:
    """Check every mesh of a folder (:func:`model_files`, :func:`check_mesh`); the first mesh that cannot
    work is a CvamInputError naming it. A progress bar over the meshes unless ``progress`` is False."""
    files, given, ids_from = model_files(models_dir)
    root = Path(models_dir)
    listed = {p.name for _, p in files}
    ignored = sorted(p.name for p in root.iterdir() if p.is_file() and p.suffix.lower() in MODEL_SUFFIXES
                     and p.name not in listed) if given is not None else []
    meshes = [check_mesh(obj_id, p, None if given is None else given[obj_id], symmetries)
              for obj_id, p in tqdm(files, desc="checking meshes", unit="mesh", disable=not progress, leave=False)]
    return ModelsCheck(str(root), ids_from, given is not None, meshes, ignored)


def log_check(check: ModelsCheck) -> None:
    """The check's lines through :mod:`logging`: what was found and assumed (info), the doubts (warning)."""
    for line in check.found():
        log.info("%s", line)
    for line in check.warnings():
        log.warning("%s", line)
