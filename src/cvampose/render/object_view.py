"""Clean object views, the CVAE's reconstruction target (DESIGN.md point 4).

The model is placed at rotation ``R_m2c`` with its origin on the optical axis, ``distance`` in front of the
camera (default :data:`VIEW_DISTANCE_RADII` bounding-sphere radii, about four diameters: a view much like
a Linemod object seen from a metre). The tight bounding square of its silhouette (side = max(w, h) of the
silhouette's box, centred on the box) is found analytically from the projected convex-hull vertices, and a
grid of ``size * supersample`` rays is cast over exactly that square (no full-frame render, no crop); the
supersampled image is then resized to ``size``. Black background, uint8 RGB, Lambert shading as
:func:`cvampose.render.render`.

Resizing: the default is ``interpolation="area"`` (cv2.INTER_AREA: each output pixel averages its
supersample x supersample block, i.e. the pixel-area integral a camera sensor takes). Measured with
``benchmarks/render.py`` (size 64, supersample 2, mean absolute error against a supersample-8 area-filtered
reference): area 0.34 grey levels, bicubic 0.58, no supersampling 0.92, so area aliases less than the
published bicubic resize; ``interpolation="cubic"`` (cv2.INTER_CUBIC) is offered for fidelity to it.
"""

from __future__ import annotations

import numpy as np

from cvampose.data.crop import square_bounds
from cvampose.errors import CvamInputError
from cvampose.models.view_ray import to_allocentric
from cvampose.render.raycast import RenderModel, Shading, render

VIEW_DISTANCE_RADII = 8.0  # default camera distance, in radii of the model's bounding sphere about its origin
_INTERPOLATIONS = ("cubic", "area")


def object_view_camera(
    model: RenderModel, R_m2c: np.ndarray, pixels: int, distance: float | None = None,
    t_m2c: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(K (3,3), t_m2c (3,)) of a ``pixels`` x ``pixels`` image whose borders are the tight square of the
    silhouette of ``model`` at ``R_m2c``: with its origin on the optical axis at ``distance`` mm, or, given
    ``t_m2c``, at that full pose, seen by a pinhole camera at the origin (the published target)."""
    R = np.asarray(R_m2c, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise CvamInputError(None, "R_m2c", f"expected a finite 3x3 rotation, got shape {R.shape}")
    if model.radius <= 0:
        raise CvamInputError(model.path, "vertices", "the model has no extent (all vertices at the origin)")
    if t_m2c is None:
        dist = VIEW_DISTANCE_RADII * model.radius if distance is None else float(distance)
        if not dist > model.radius:
            raise CvamInputError(None, "distance", f"must exceed the model's radius {model.radius:.3f} mm, got {dist}")
        t = np.array([0.0, 0.0, dist])
    else:
        t = np.asarray(t_m2c, dtype=np.float64).reshape(3)
    p = model.hull_vertices @ R.T + t
    if not np.all(p[:, 2] > 0):
        raise CvamInputError(None, "t_m2c", f"the model at t = {t.tolist()} mm is not wholly in front of the camera")
    x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]  # normalised image coordinates (f = 1)
    x0, x1, y0, y1 = x.min(), x.max(), y.min(), y.max()
    side = max(x1 - x0, y1 - y0)
    if not side > 0:
        raise CvamInputError(model.path, "vertices", "the silhouette is a point")
    f = pixels / side
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    # pixel coordinate = f * x + c; the square [cx - side/2, cx + side/2] maps to [0, pixels]
    K = np.array([[f, 0.0, pixels / 2.0 - f * cx], [0.0, f, pixels / 2.0 - f * cy], [0.0, 0.0, 1.0]])
    return K, t


def render_object_view(
    model: RenderModel,
    R_m2c: np.ndarray,
    size: int,
    *,
    shading: Shading | None = None,
    supersample: int = 2,
    distance: float | None = None,
    interpolation: str = "area",
    t_m2c: np.ndarray | None = None,
) -> np.ndarray:
    """The clean CVAE target (size, size, 3) uint8: ``model`` at ``R_m2c`` on black, tight square, resized.

    Without ``t_m2c`` the object is centred on the optical axis; with it, it stays at its full pose and the
    square is cut around its projection through a camera at the origin, which is what the published
    ``scripts_data/recon.py`` does with a 2 rad field of view at 3200x2400 px: every pinhole camera at the
    origin sees the same rays, so casting them straight over the tight square gives that view without the
    full-frame render (and without its limit of 2 rad).

    Rendered at ``size * supersample`` pixels over the silhouette's bounding square, then resized to
    ``size`` with ``interpolation`` "area" (cv2.INTER_AREA, default: least aliasing, see the module
    docstring) or "cubic" (cv2.INTER_CUBIC, the published choice).
    """
    import cv2  # local: OpenCV is slow to import; it loads when a view is resized

    if int(size) != size or size <= 0:
        raise CvamInputError(None, "size", f"expected a positive integer, got {size!r}")
    if int(supersample) != supersample or supersample < 1:
        raise CvamInputError(None, "supersample", f"expected an integer >= 1, got {supersample!r}")
    if interpolation not in _INTERPOLATIONS:
        raise CvamInputError(None, "interpolation", f"expected one of {_INTERPOLATIONS}, got {interpolation!r}")
    size, supersample = int(size), int(supersample)
    n = size * supersample
    K, t = object_view_camera(model, R_m2c, n, distance, t_m2c)
    img = render([(model, R_m2c, t)], K, n, n, rgb=True, shading=shading).rgb
    if supersample == 1:
        return img
    flag = cv2.INTER_CUBIC if interpolation == "cubic" else cv2.INTER_AREA
    return cv2.resize(img, (size, size), interpolation=flag)


def crop_view_camera(K: np.ndarray, square_xy_side: tuple[int, int, int], pixels: int) -> np.ndarray:
    """K (3,3) of a ``pixels`` x ``pixels`` image covering the image square ``(x0, y0, side)`` (columns
    x0 .. x0+side-1) of a camera with intrinsics ``K``: image point u maps to (u - x0) * pixels / side."""
    x0, y0, side = square_xy_side
    s = pixels / float(side)
    A = np.array([[s, 0.0, -s * x0], [0.0, s, -s * y0], [0.0, 0.0, 1.0]])
    return A @ np.asarray(K, dtype=np.float64)


def render_crop_view(
    model: RenderModel,
    R_m2c: np.ndarray,
    t_m2c: np.ndarray,
    K: np.ndarray,
    bbox_xywh,
    size: int,
    *,
    shading: Shading | None = None,
    supersample: int = 2,
) -> np.ndarray:
    """The clean target in the *input crop's* frame (size, size, 3) uint8: ``model`` alone at its GT pose
    seen by the image camera, over exactly the square that :func:`cvampose.data.crop.crop_and_resize` cuts
    for ``bbox_xywh`` (pad mode), on black, area-resized from ``size * supersample``.

    Unlike :func:`render_object_view` (object centred and scaled to its tight square, as published) the
    object keeps its position and size in the crop, also the parts outside the visible box or the image:
    a latent that reconstructs it must encode where the whole object lies in the crop, which the centre and
    distance heads need when the box is a jittered or occluded one.
    """
    import cv2  # local: OpenCV is slow to import; it loads when a view is resized

    if int(size) != size or size <= 0:
        raise CvamInputError(None, "size", f"expected a positive integer, got {size!r}")
    if int(supersample) != supersample or supersample < 1:
        raise CvamInputError(None, "supersample", f"expected an integer >= 1, got {supersample!r}")
    size, supersample = int(size), int(supersample)
    n = size * supersample
    Kc = crop_view_camera(K, square_bounds(bbox_xywh), n)
    img = render([(model, np.asarray(R_m2c, np.float64), np.asarray(t_m2c, np.float64))], Kc, n, n,
                 rgb=True, shading=shading).rgb
    return img if supersample == 1 else cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)


TARGET_VIEWS = ("published", "allocentric", "camera", "crop")


def render_target_view(
    model: RenderModel,
    view: str,
    R_m2c: np.ndarray,
    t_m2c: np.ndarray,
    K: np.ndarray,
    bbox_xywh,
    size: int,
    *,
    supersample: int = 2,
) -> np.ndarray:
    """The clean CVAE target (size, size, 3) uint8 of one crop as ``preprocess --target-view`` renders it.

    ``view``: ``"published"`` → :func:`render_object_view` at the full pose (R and t) through a camera at the
    origin (the published recon.py); ``"crop"`` → :func:`render_crop_view` (the object where it lies in the crop's square);
    ``"allocentric"`` → :func:`render_object_view` at the crop's allocentric rotation (about the viewing ray
    through the centre of ``bbox_xywh``, :mod:`cvampose.models.view_ray`); ``"camera"`` →
    :func:`render_object_view` at ``R_m2c`` (the published target). ``t_m2c`` (mm), ``K`` and the box are
    used by the views that need them. One definition for preprocessing and the report's test grid.
    """
    if view not in TARGET_VIEWS:
        raise CvamInputError(None, "target_view", f"expected one of {TARGET_VIEWS}, got {view!r}")
    R = np.asarray(R_m2c, np.float64)
    if view == "crop":
        return render_crop_view(model, R, t_m2c, K, bbox_xywh, size, supersample=supersample)
    if view == "published":  # the model at its full pose seen from the origin, as the published recon.py
        return render_object_view(model, R, size, supersample=supersample, t_m2c=np.asarray(t_m2c, np.float64),
                                  interpolation="cubic")
    if view == "allocentric":
        R = to_allocentric(R[None], np.asarray(K, np.float64), np.asarray(bbox_xywh, np.float64)[None])[0]
    return render_object_view(model, R, size, supersample=supersample)
