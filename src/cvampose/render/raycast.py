"""CPU ray-cast renderer on Embree (embreex): depth, instance ids, full masks and Lambert-shaded RGB.

Pixel convention (the BOP toolkit's): pixel (u, v) covers [u, u+1) x [v, v+1) and shows the surface seen
through the image point (u + 0.5, v + 0.5). Its camera-frame ray is d = K^-1 [u + 0.5, v + 0.5, 1]^T, whose
z component is 1, so the hit distance along d *is* the depth Z (mm) of the surface point.

Each :class:`RenderModel` holds one Embree BVH of the model in its own frame, built once. A pose (R, t)
never rebuilds it: the camera rays are moved into the model frame (o' = -R^T t, d' = R^T d) and cast
there. Only the rays inside an instance's projected bounding polygon are cast (a 16-gon around the
projected convex-hull vertices, clipped to the image); an instance entirely behind
the camera or outside the image casts nothing. Several instances are combined with a z-buffer: a pixel
shows the nearest hit over all instances. Rays start at the camera centre, so surfaces behind the camera
are never seen.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from cvampose.bop.records import ObjectModel
from cvampose.errors import CvamInputError

_MISS = 1e30  # Embree reports a miss as tfar ~ 1e37; anything above this is "no hit"
_NEAR = 1e-6  # mm: projected points closer than this to the camera plane make a box unbounded


@dataclass(frozen=True)
class Shading:
    """Lambert shading: ``rgb = clip(color * (ambient + intensity * light_rgb * max(0, n . l)))``.

    ``light_dir`` is in the camera frame and points *towards* the light ((0, 0, -1): a light at the
    camera). ``smooth=True`` interpolates per-vertex normals (area-weighted) instead of face normals.
    """

    light_dir: tuple[float, float, float] = (0.0, 0.0, -1.0)
    light_rgb: tuple[float, float, float] = (1.0, 1.0, 1.0)
    intensity: float = 1.0
    ambient: float = 0.3
    smooth: bool = False


@dataclass
class RenderResult:
    """What :func:`render` returns; see the module docstring for the pixel convention.

    ``depth`` (H, W) float32 mm, 0 = background; ``inst_ids`` (H, W) int32, -1 = background, else the
    index into ``instances``; ``rgb`` (H, W, 3) uint8 (black background) or None; ``full_masks`` a list
    (one per instance) of (H, W) bool un-occluded silhouettes, or None.
    """

    depth: np.ndarray
    inst_ids: np.ndarray
    rgb: np.ndarray | None = None
    full_masks: list[np.ndarray] | None = None


class RenderModel:
    """An Embree BVH of one model in its own frame (built once), with face normals and vertex colours.

    Not picklable (Embree scenes live in C): build one per worker process; it takes milliseconds.
    """

    def __init__(self, model: ObjectModel, default_color: Sequence[int] = (170, 170, 170)):
        # local: Embree loads on the first model built, not for MSSD/MSPD, which import this module too
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        where = model.path
        vertices = np.asarray(model.vertices, dtype=np.float64)
        faces = np.asarray(model.faces)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
            raise CvamInputError(where, "vertices", f"expected a non-empty (N, 3) array, got {vertices.shape}")
        if not np.all(np.isfinite(vertices)):
            raise CvamInputError(where, "vertices", "contains NaN or infinite coordinates")
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise CvamInputError(where, "faces", f"expected a non-empty (F, 3) array of triangles, got {faces.shape}")
        if not np.issubdtype(faces.dtype, np.integer):
            raise CvamInputError(where, "faces", f"expected integer vertex indices, got {faces.dtype}")
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise CvamInputError(where, "faces", f"vertex index out of range [0, {len(vertices)})")
        color = np.asarray(default_color, dtype=np.float64)
        if color.shape != (3,):
            raise CvamInputError(None, "default_color", f"expected 3 values (R, G, B), got {color.shape}")

        self.obj_id = int(model.obj_id)
        self.path = model.path  # where the model came from (for error messages), None if built in memory
        self.vertices = vertices
        self.faces = faces.astype(np.int64)
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(self._scene, vertices.astype(np.float32), self.faces.astype(np.int32))

        tri = vertices[self.faces]  # (F, 3, 3)
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area2 = np.linalg.norm(cross, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            self.face_normals = np.where(area2[:, None] > 0, cross / area2[:, None], 0.0)
        self._n_dot_a = np.einsum("ij,ij->i", self.face_normals, tri[:, 0])  # plane offsets n . a
        # area-weighted vertex normals (cross is 2 * area * unit normal), summed over each vertex's faces
        flat = self.faces.ravel()
        vn = np.stack(
            [np.bincount(flat, weights=np.repeat(cross[:, c], 3), minlength=len(vertices)) for c in range(3)], 1
        )
        norm = np.linalg.norm(vn, axis=1, keepdims=True)
        self.vertex_normals = np.where(norm > 0, vn / np.maximum(norm, 1e-300), 0.0)

        if model.vertex_colors is not None:
            vc = np.asarray(model.vertex_colors)
            if vc.shape != vertices.shape:
                raise CvamInputError(where, "vertex_colors", f"expected shape {vertices.shape}, got {vc.shape}")
            self.vertex_colors = vc.astype(np.float32)
        else:
            self.vertex_colors = np.broadcast_to(color.astype(np.float32), vertices.shape).copy()
        self._colors_uniform = bool(np.all(self.vertex_colors == self.vertex_colors[0]))

        lo, hi = vertices.min(axis=0), vertices.max(axis=0)
        self.aabb_min, self.aabb_max = lo, hi
        self.aabb_corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        self.hull_vertices = _hull_points(vertices)  # (P, 3): projected, they bound the silhouette
        self.radius = float(np.linalg.norm(vertices, axis=1).max())  # bounding sphere about the origin

    def __reduce__(self):  # pragma: no cover - explicit, so the error says what to do
        raise TypeError("RenderModel is not picklable (Embree scene); build one per worker process")

    # -- ray casting in the model frame ---------------------------------------------------------------
    def _cast(self, origin: np.ndarray, dirs: np.ndarray, full: bool):
        """Cast rays from one model-frame ``origin`` (3,) along ``dirs`` (N, 3) float32.

        Returns tfar (N,) float32 (>= ``_MISS`` for a miss) or, with ``full``, Embree's dict with ``tfar``,
        ``primID`` (-1 for a miss) and the barycentrics ``u``, ``v`` (weights of the triangle's 2nd and 3rd
        vertex).
        """
        origins = np.broadcast_to(origin.astype(np.float32), dirs.shape)  # a stride-0 view: embreex reads it
        if not full:
            return self._scene.run(origins, dirs, query="DISTANCE")
        return self._scene.run(origins, dirs, output=1)


def _hull_points(vertices: np.ndarray) -> np.ndarray:
    """Vertices of the convex hull: their projection bounds the silhouette exactly (all, if degenerate)."""
    if len(vertices) <= 64:
        return vertices.copy()
    try:
        # local: SciPy is slow to import; only a model of over 64 vertices needs it
        from scipy.spatial import ConvexHull

        return vertices[ConvexHull(vertices).vertices]
    except Exception:  # flat or degenerate model: qhull refuses; every vertex still bounds it
        return vertices.copy()


def _check_pose(R: np.ndarray, t: np.ndarray, index: int) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise CvamInputError(None, f"instances[{index}].R_m2c", f"expected a finite 3x3 matrix, got {R.shape}")
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise CvamInputError(None, f"instances[{index}].t_m2c", f"expected 3 finite values (mm), got {t.shape}")
    return R, t


def _check_camera(K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Validated (K, K^-1) of a pinhole camera [[fx, s, cx], [0, fy, cy], [0, 0, 1]]."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise CvamInputError(None, "K", f"expected a finite 3x3 intrinsic matrix, got shape {K.shape}")
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    off = max(abs(K[1, 0]), abs(K[2, 0]), abs(K[2, 1]), abs(K[2, 2] - 1.0))
    if off > 1e-9 or fx == 0 or fy == 0:  # (round-off in the zeros is tolerated and ignored)
        raise CvamInputError(None, "K", "expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy != 0")
    for name, val in (("width", width), ("height", height)):
        if int(val) != val or val <= 0:
            raise CvamInputError(None, name, f"expected a positive integer, got {val!r}")
    Kinv = np.array(
        [[1 / fx, -s / (fx * fy), (s * cy - cx * fy) / (fx * fy)], [0.0, 1 / fy, -cy / fy], [0.0, 0.0, 1.0]]
    )
    return K, Kinv


_DOP_ANGLES = np.arange(-3, 4) * (np.pi / 8)  # 7 directions, with the rows (y) they bound a 16-gon
_DOP_COS, _DOP_SIN = np.cos(_DOP_ANGLES), np.sin(_DOP_ANGLES)
_DOP_CS = np.ascontiguousarray(np.c_[np.stack([_DOP_COS, _DOP_SIN]), [0.0, 1.0]])  # (2, 8): x.cos + y.sin, y
_SPAN_MARGIN = 1e-2  # px: cast a ray whose image point is this close outside the bounding polygon too


def _pixel_spans(points_cam: np.ndarray, K: np.ndarray, width: int, height: int):
    """Pixels whose ray points (u + .5, v + .5) lie in the 16-gon bounding the projection of
    ``points_cam`` (convex-hull vertices in the camera frame): (v0, ul, ur) with row ``v0 + r`` spanning
    columns ul[r] .. ur[r] inclusive (ur < ul: empty), or None when nothing can be seen."""
    z = points_cam[:, 2]
    if np.all(z <= _NEAR):
        return None  # entirely behind (or on) the camera plane
    if np.any(z <= _NEAR):  # straddles the camera plane: the projection is unbounded
        return 0, np.zeros(height, np.int64), np.full(height, width - 1, np.int64)
    p = points_cam @ K.T
    xy = p[:, :2] / p[:, 2:]
    proj = xy @ _DOP_CS  # (P, 8): extent along each direction, then y
    lo, hi = proj.min(axis=0), proj.max(axis=0)
    v0 = max(int(np.ceil(lo[-1] - 0.5 - _SPAN_MARGIN)), 0)
    v1 = min(int(np.floor(hi[-1] - 0.5 + _SPAN_MARGIN)), height - 1)
    if v1 < v0:
        return None
    lo, hi = lo[:-1], hi[:-1]
    yc = np.arange(v0, v1 + 1, dtype=np.float64) + 0.5
    xl = ((lo[None, :] - yc[:, None] * _DOP_SIN) / _DOP_COS).max(axis=1)  # (rows,)
    xr = ((hi[None, :] - yc[:, None] * _DOP_SIN) / _DOP_COS).min(axis=1)
    ul = np.maximum(np.ceil(xl - 0.5 - _SPAN_MARGIN), 0).astype(np.int64)
    ur = np.minimum(np.floor(xr - 0.5 + _SPAN_MARGIN), width - 1).astype(np.int64)
    if not np.any(ur >= ul):
        return None
    return v0, ul, ur


def span_rays(spans, R: np.ndarray, Kinv: np.ndarray):
    """The model-frame rays of the pixels in ``spans`` (:func:`_pixel_spans`): (v0, u_lo, rows, cols, dirs),
    ray i through pixel (u_lo + cols[i], v0 + rows[i]), direction ``R^T K^-1 [u + .5, v + .5, 1]`` (N, 3) float32."""
    v0, ul, ur = spans
    lens = np.maximum(ur - ul + 1, 0).astype(np.int32)
    n_rays = int(lens.sum())
    u_lo, u_hi = int(ul.min()), int(ur.max())
    rows = np.repeat(np.arange(len(lens), dtype=np.int32), lens)
    cols = np.arange(n_rays, dtype=np.int32)  # becomes the column relative to u_lo
    cols -= np.repeat((np.cumsum(lens) - lens - (ul - u_lo)).astype(np.int32), lens)
    M = R.T @ Kinv
    col = ((np.arange(u_lo, u_hi + 1) + 0.5)[:, None] * M[:, 0]).astype(np.float32)
    row = ((np.arange(v0, v0 + len(lens)) + 0.5)[:, None] * M[:, 1] + M[:, 2]).astype(np.float32)
    dirs = row[rows]
    dirs += col[cols]
    return v0, u_lo, rows, cols, dirs


def render(
    instances: Sequence[tuple[RenderModel, np.ndarray, np.ndarray]],
    K: np.ndarray,
    width: int,
    height: int,
    *,
    rgb: bool = False,
    full_masks: bool = False,
    shading: Shading | None = None,
) -> RenderResult:
    """Render posed models: depth (mm), instance ids, optional Lambert RGB and un-occluded masks.

    ``instances`` are (RenderModel, R_m2c (3,3), t_m2c (3,) mm); ``K`` 3x3; output is ``height`` x
    ``width``. Pixel (u, v) shows the surface through image point (u + 0.5, v + 0.5).
    """
    K, Kinv = _check_camera(K, width, height)
    width, height = int(width), int(height)
    if rgb and shading is None:
        shading = Shading()

    zbuf = np.full(height * width, np.inf, dtype=np.float32)  # flat views: pixel index v * width + u
    inst_ids = np.full(height * width, -1, dtype=np.int32)
    image = np.zeros((height * width, 3), dtype=np.uint8) if rgb else None
    masks: list[np.ndarray] | None = [] if full_masks else None
    drawn = False

    for i, inst in enumerate(instances):
        if len(inst) != 3 or not isinstance(inst[0], RenderModel):
            raise CvamInputError(None, f"instances[{i}]", "expected (RenderModel, R_m2c, t_m2c)")
        model = inst[0]
        R, t = _check_pose(inst[1], inst[2], i)
        mask_i = np.zeros(height * width, dtype=bool) if full_masks else None
        spans = _pixel_spans(model.hull_vertices @ R.T + t, K, width, height)
        if spans is not None:
            v0, u_lo, rows, cols, dirs = span_rays(spans, R, Kinv)
            res = model._cast(-R.T @ t, dirs, full=rgb)
            tfar = res["tfar"] if rgb else res
            hit = np.flatnonzero(tfar < _MISS)
            pix = rows[hit]
            pix += v0
            pix *= width
            pix += cols[hit]
            pix += u_lo
            t_hit = tfar[hit]
            if full_masks:
                mask_i[pix] = True
            if drawn:  # z-test against the instances drawn so far
                win = np.flatnonzero(t_hit < zbuf[pix])
                pix, t_hit, sel = pix[win], t_hit[win], hit[win]
            else:  # nothing drawn yet: every hit wins
                sel = hit
            drawn = drawn or len(pix) > 0
            zbuf[pix] = t_hit
            inst_ids[pix] = i
            if rgb:  # shade the pixels this instance wins now (a nearer later one may overwrite them)
                image[pix] = _shade(model, R, -R.T @ t, res["primID"][sel], res["u"][sel], res["v"][sel], shading)
        if full_masks:
            masks.append(mask_i.reshape(height, width))

    depth = np.where(inst_ids >= 0, zbuf, np.float32(0.0)).reshape(height, width)
    return RenderResult(
        depth=depth,
        inst_ids=inst_ids.reshape(height, width),
        rgb=None if image is None else image.reshape(height, width, 3),
        full_masks=masks,
    )


def _shade(
    model: RenderModel,
    R: np.ndarray,
    origin: np.ndarray,
    prim: np.ndarray,
    bu: np.ndarray,
    bv: np.ndarray,
    shading: Shading,
) -> np.ndarray:
    """Lambert colours (P, 3) uint8 of P hits, from the hit triangles ``prim`` and Embree barycentrics
    (``bu``, ``bv``: weights of vertices 2 and 3); ``origin`` is the camera centre in the model frame.

    Computed in the model frame (n . l_cam = n_model . R^T l_cam), per face where possible: a face's normal
    is flipped when the camera is behind its plane, the same for every ray that hits it.
    """
    light = np.asarray(shading.light_dir, dtype=np.float64)
    light = R.T @ (light / max(float(np.linalg.norm(light)), 1e-12))
    back = model._n_dot_a > model.face_normals @ origin  # (F,) camera behind the face's plane
    sign = np.where(back, -1.0, 1.0)
    light_rgb = shading.intensity * np.asarray(shading.light_rgb, dtype=np.float64)
    if not shading.smooth:
        lam = np.maximum(sign * (model.face_normals @ light), 0.0)  # (F,)
        if model._colors_uniform:  # one colour per face: shade the faces, then look them up
            lut = model.vertex_colors[0].astype(np.float64) * (shading.ambient + lam[:, None] * light_rgb)
            return np.clip(np.rint(lut), 0, 255).astype(np.uint8)[prim]
        lam_p = lam[prim][:, None]
    b1 = bu[:, None]  # float32 from Embree: plenty for colours
    b2 = bv[:, None]
    b0 = np.float32(1.0) - b1 - b2
    fv = model.faces[prim]
    if shading.smooth:
        vn = model.vertex_normals
        n = b0 * vn[fv[:, 0]] + b1 * vn[fv[:, 1]] + b2 * vn[fv[:, 2]]
        n_l = (n @ light) / np.maximum(np.linalg.norm(n, axis=1), 1e-12)
        lam_p = np.maximum(sign[prim] * n_l, 0.0)[:, None]
    factor = (shading.ambient + lam_p * light_rgb).astype(np.float32)
    if model._colors_uniform:
        color = model.vertex_colors[0][None, :]
    else:
        vc = model.vertex_colors
        color = b0 * vc[fv[:, 0]] + b1 * vc[fv[:, 1]] + b2 * vc[fv[:, 2]]
    return np.clip(np.rint(color * factor), 0, 255).astype(np.uint8)


@dataclass
class SurfaceSamples:
    """The surface one model shows a camera, one row per ray hit (what :func:`surface_samples` returns).

    The image is cast at ``supersample`` x its resolution: ``pixel`` (P,) int64 is the index ``v * width + u``
    of the output pixel each hit falls in, ``uv`` (P, 2) float64 the hit's image point in output pixels
    (pixel u covers [u, u+1)), ``points`` (P, 3) float64 the hit in the model frame (mm), ``normals`` (P, 3)
    float64 its face normal in the model frame turned towards the camera, ``colors`` (P, 3) float32 the
    interpolated vertex colours (the model's default colour where it has none), ``depth`` (P,) float32 mm.
    """

    pixel: np.ndarray
    uv: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    depth: np.ndarray
    width: int
    height: int
    supersample: int

    def coverage(self) -> np.ndarray:
        """(height, width) float32: the fraction of each pixel's rays that hit the model."""
        n = np.bincount(self.pixel, minlength=self.width * self.height).astype(np.float32)
        return (n / float(self.supersample ** 2)).reshape(self.height, self.width)


def surface_samples(model: RenderModel, R_m2c: np.ndarray, t_m2c: np.ndarray, K: np.ndarray, width: int,
                    height: int, supersample: int = 1) -> SurfaceSamples:
    """The hits of ``supersample``² rays per pixel of a ``width`` x ``height`` image of one model at
    (R_m2c, t_m2c mm) with intrinsics K, as :class:`SurfaceSamples` (the pixel convention of :func:`render`;
    sample (i, j) of pixel (u, v) looks through (u + (i + .5) / s, v + (j + .5) / s)). For render-and-compare:
    every hit's model point, normal and colour, without shading or a z-buffer of several instances."""
    s = int(supersample)
    if s < 1 or s != supersample:
        raise CvamInputError(None, "supersample", f"expected an integer >= 1, got {supersample!r}")
    K_s, Kinv = _check_camera(np.diag([s, s, 1.0]) @ np.asarray(K, np.float64), int(width) * s, int(height) * s)
    R, t = _check_pose(R_m2c, t_m2c, 0)
    return SampleCamera(K_s, Kinv, int(width), int(height), s).samples(model, R, t)


class SampleCamera:
    """A checked camera for many :func:`surface_samples` calls of one image size (the refinement scores
    hundreds of poses in one window): ``K_s`` and ``Kinv`` of the supersampled image."""

    def __init__(self, K_s: np.ndarray, Kinv: np.ndarray, width: int, height: int, supersample: int):
        self.K_s, self.Kinv, self.width, self.height, self.s = K_s, Kinv, width, height, supersample

    @classmethod
    def of(cls, K: np.ndarray, width: int, height: int, supersample: int = 1) -> "SampleCamera":
        """The camera of a ``width`` x ``height`` image with intrinsics K, cast at ``supersample`` rays a side."""
        s = int(supersample)
        if s < 1 or s != supersample:
            raise CvamInputError(None, "supersample", f"expected an integer >= 1, got {supersample!r}")
        K_s, Kinv = _check_camera(np.diag([s, s, 1.0]) @ np.asarray(K, np.float64), int(width) * s, int(height) * s)
        return cls(K_s, Kinv, int(width), int(height), s)

    def samples(self, model: RenderModel, R: np.ndarray, t: np.ndarray) -> SurfaceSamples:
        """:func:`surface_samples` of ``model`` at a finite pose (R (3, 3), t (3,) mm float64, not checked)."""
        s, width, height = self.s, self.width, self.height
        spans = _pixel_spans(model.hull_vertices @ R.T + t, self.K_s, width * s, height * s)
        if spans is None:
            empty = np.zeros((0, 3))
            return SurfaceSamples(np.zeros(0, np.int64), np.zeros((0, 2)), empty, empty, np.zeros((0, 3), np.float32),
                                  np.zeros(0, np.float32), width, height, s)
        v0, u_lo, rows, cols, dirs = span_rays(spans, R, self.Kinv)
        origin = -R.T @ t
        res = model._cast(origin, dirs, full=True)
        hit = np.flatnonzero(res["tfar"] < _MISS)
        r, c = rows[hit].astype(np.int64) + v0, cols[hit].astype(np.int64) + u_lo
        tfar = res["tfar"][hit]
        points = origin + tfar[:, None].astype(np.float64) * dirs[hit].astype(np.float64)
        prim = res["primID"][hit]
        fv = model.faces[prim]
        if model._colors_uniform:
            colors = np.broadcast_to(model.vertex_colors[0], (len(hit), 3)).astype(np.float32)
        else:
            b1, b2 = res["u"][hit][:, None], res["v"][hit][:, None]
            vc = model.vertex_colors
            colors = (np.float32(1.0) - b1 - b2) * vc[fv[:, 0]] + b1 * vc[fv[:, 1]] + b2 * vc[fv[:, 2]]
        normals = model.face_normals[prim]
        back = model._n_dot_a[prim] > normals @ origin  # the camera behind the face's plane: it shows its back
        normals = np.where(back[:, None], -normals, normals)
        uv = np.empty((len(hit), 2))
        uv[:, 0] = c
        uv[:, 1] = r
        uv += 0.5
        uv /= s
        return SurfaceSamples(pixel=(r // s) * width + (c // s), uv=uv, points=points, normals=normals,
                              colors=np.asarray(colors, np.float32), depth=tfar.astype(np.float32), width=width,
                              height=height, supersample=s)


def render_depth(
    model: RenderModel, R_m2c: np.ndarray, t_m2c: np.ndarray, K: np.ndarray, width: int, height: int
) -> np.ndarray:
    """Depth (H, W) float32 mm of one object at (R_m2c, t_m2c), 0 = background (used by VSD)."""
    return render([(model, R_m2c, t_m2c)], K, width, height).depth
