"""How well a pose explains a detection's window: the render-and-compare score.

At a pose the model's visible surface is cast at a few rays per window pixel (:func:`surface_samples`). Each
hit predicts the colour the camera sees there from the model's vertex colour (albedo) and a lighting fitted
to the window: per channel ``c = albedo_c * (a_c + g_c . n)`` (n the camera-frame normal), a Lambert light of
any direction and colour plus ambient, fitted by least squares with Huber weights so occluders do not pull it.
The score is the log-likelihood ratio summed over the silhouette, each hit weighted by its share of a pixel:

    S = sum_hits w * (log p_obj(I(u)) - log p_bg(I(u)))

``p_obj``: a Gaussian of std ``sigma`` around the predicted colour, mixed with the uniform density at
``outlier`` (an occluder is unlikely under both models, not impossible); ``p_bg``: the window's background
colour histogram (:mod:`cvampose.refine.window`). A silhouette too large covers background (negative
terms), one too small leaves object pixels uncounted (positive terms lost), a wrong rotation mispredicts
colours and shading: S peaks where the rendered object lies on the image's object.

:class:`PoseScore` also scores poses *near* the one it was rendered at without casting rays again: the hits
move rigidly with the pose (their normals turn with it, their pixel share scales with (z / z')^2), which holds
for small moves (no surface appears or hides). The search uses it to try many moves for the cost of one
render, and re-renders where it lands.
"""

from __future__ import annotations

import math

import numpy as np

from cvampose.refine.window import UNIFORM_DENSITY, Window
from cvampose.render.raycast import RenderModel

HUBER_GREY = 20.0  # grey levels: residuals beyond this weigh less in the lighting fit (occluders, wrong parts)
LIGHT_ITERATIONS = 2  # reweighted least-squares passes after the first
_REMAP_WIDTH = 256
_DIAG = np.arange(4)
AREA_CAP = 3.0  # a grazing hit turned to face the camera grows at most this much


def sample_window(window: Window, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bilinear samples at window points ``uv`` (P, 2) (pixel u covers [u, u+1)): (colours (P, 3) float32, log
    background density (P,) float32, inside (P,) bool: every pixel the sample reads lies in the image)."""
    import cv2  # local: OpenCV is slow to import; it loads when a pose is scored

    n, channels = len(uv), window.stack.shape[2]
    if n == 0:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.zeros(0, bool)
    rows = -(-n // _REMAP_WIDTH)  # OpenCV maps are images: the points go in rows of _REMAP_WIDTH
    maps = np.full((rows * _REMAP_WIDTH, 2), -2.0, np.float32)  # padding reads outside: zeros
    maps[:n] = np.asarray(uv, np.float32) - np.float32(0.5)
    v = cv2.remap(window.stack, maps.reshape(rows, _REMAP_WIDTH, 2), None, cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    v = v.reshape(-1, channels)[:n]
    return v[:, :3], v[:, 3], v[:, 4] > 0.999


def fit_lighting(albedo: np.ndarray, normals_cam: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """(3, 4) per-channel [ambient, light vector]: ``observed_c ~ albedo_c * (a_c + g_c . n)`` over the hits
    (albedo (P, 3), camera-frame normals (P, 3), observed colours (P, 3)), Huber-reweighted."""
    basis = np.concatenate([np.ones((len(albedo), 1), np.float32), normals_cam.astype(np.float32)], axis=1)
    F = np.ascontiguousarray(albedo.T)[:, :, None] * basis[None]  # (3, P, 4): per channel its features
    obs = np.ascontiguousarray(observed.T)[:, :, None]  # (3, P, 1)
    w = np.ones((1, len(albedo), 1), np.float32)
    theta = np.zeros((3, 4))
    for it in range(LIGHT_ITERATIONS + 1):
        Ft = (F * w).transpose(0, 2, 1)  # (3, 4, P)
        G = (Ft @ F).astype(np.float64)
        diag = G[:, _DIAG, _DIAG]
        G[:, _DIAG, _DIAG] = diag + (1e-4 * diag.sum(axis=1, keepdims=True) / 4.0 + 1e-6)  # flat faces: one normal
        theta = np.linalg.solve(G, (Ft @ obs).astype(np.float64))[..., 0]
        if it == LIGHT_ITERATIONS:
            break
        r = np.sqrt(((obs[..., 0] - (F @ theta.astype(np.float32)[..., None])[..., 0]) ** 2).sum(axis=0))
        w = np.where(r < HUBER_GREY, 1.0, HUBER_GREY / np.maximum(r, 1e-6)).astype(np.float32)[None, :, None]
    return theta


def predict_colors(theta: np.ndarray, albedo: np.ndarray, normals_cam: np.ndarray) -> np.ndarray:
    """(P, 3) colours of hits under the fitted lighting ``theta`` (3, 4)."""
    shade = theta[:, 0][None, :] + normals_cam @ theta[:, 1:].T  # (P, 3)
    return albedo * shade.astype(np.float32)


class PoseScore:
    """The score of one pose in one window (:attr:`value`), rendered once, and of poses near it (:meth:`at`)."""

    def __init__(self, window: Window, model: RenderModel, R_m2c: np.ndarray, t_m2c: np.ndarray, *,
                 supersample: int = 2, sigma: float = 12.0, outlier: float = 0.1, move_stride: int = 1):
        self.window = window
        self.move_stride = int(move_stride)
        self.R = np.asarray(R_m2c, np.float64)
        self.t = np.asarray(t_m2c, np.float64)
        self._c_gauss = math.log(1.0 - outlier) - 1.5 * math.log(2.0 * math.pi * sigma ** 2)
        self._c_outlier = math.log(outlier * UNIFORM_DENSITY)
        self._inv_2var = 1.0 / (2.0 * sigma ** 2)
        s = window.sample_camera(supersample).samples(model, self.R, self.t)
        self.hits = len(s.points)
        self.weight = 1.0 / float(s.supersample ** 2)
        self.points = s.points
        self.depth = s.depth.astype(np.float64)
        n_cam = s.normals @ self.R.T
        self.normals = s.normals
        self._n_dot_x = (s.normals * s.points).sum(axis=1)  # n . X in the model frame: n_cam . X_cam = n . X + n . R^T t
        self._inv_facing = 1.0 / np.maximum(-(self._n_dot_x + s.normals @ (self.R.T @ self.t)), 1e-9)
        observed, log_bg, inside = sample_window(window, s.uv)
        self.theta = np.zeros((3, 4))
        if inside.sum() >= 4:
            self.theta = fit_lighting(s.colors[inside], n_cam[inside], observed[inside])
        # the colours each hit predicts. A move keeps them: a light of any direction is fitted, and a turned
        # object is the same object under a turned light, so a refit would follow the turn (turning the normals
        # under this fit instead would penalise every turn)
        self.predicted = predict_colors(self.theta, s.colors, n_cam)
        terms = self._terms(observed, log_bg, inside, None)
        self.value = float(terms.sum())
        k = self.move_stride  # the hits that moves are scored on: every k-th (their share of a pixel times k)
        self._moved = (self.points[::k], self.depth[::k], self.normals[::k], self._n_dot_x[::k],
                       self._inv_facing[::k], self.predicted[::k])
        self.moved_value = float(terms[::k].sum()) * k
        """:attr:`value` as :meth:`at` scores it (on every ``move_stride``-th hit): what moves compare with."""

    def _terms(self, observed: np.ndarray, log_bg: np.ndarray, inside: np.ndarray,
               area: np.ndarray | None) -> np.ndarray:
        """Per hit: its pixel share times (log p_obj - log p_bg) of the window samples; 0 outside the image."""
        r2 = ((observed - self.predicted) ** 2).sum(axis=1)
        log_obj = np.logaddexp(self._c_gauss - r2 * self._inv_2var, self._c_outlier)
        w = self.weight if area is None else self.weight * area
        return np.where(inside, w * (log_obj - log_bg), 0.0)

    def at(self, R_m2c: np.ndarray, t_m2c: np.ndarray) -> float:
        """The score of a pose near the rendered one, from the same hits moved rigidly (module docstring), on
        every ``move_stride``-th hit (compare it with :attr:`moved_value`)."""
        if self.hits == 0:
            return 0.0
        points, depth, normals, n_dot_x, inv_facing, predicted = self._moved
        KR = self.window.K @ R_m2c
        p = points @ KR.T + self.window.K @ t_m2c  # (P, 3) projective window coordinates; p_z = depth
        z = p[:, 2]
        if np.any(z <= 1e-6):
            return -math.inf
        observed, log_bg, inside = sample_window(self.window, p[:, :2] / z[:, None])
        # a hit's image area is (pixel share) * |n . X| / Z^3 up to constants: it follows the move, turning
        # to the camera grows it, turning away shrinks it (to nothing once the face turns its back)
        facing = np.maximum(-(n_dot_x + normals @ (R_m2c.T @ t_m2c)), 0.0)
        area = np.minimum(facing * inv_facing * (depth / z) ** 3, AREA_CAP) * self.move_stride
        r2 = ((observed - predicted) ** 2).sum(axis=1)
        log_obj = np.logaddexp(self._c_gauss - r2 * self._inv_2var, self._c_outlier)
        return float(np.where(inside, self.weight * area * (log_obj - log_bg), 0.0).sum())


__all__ = ["PoseScore", "fit_lighting", "predict_colors", "sample_window"]
