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
from cvampose.render.raycast import RenderModel, surface_samples

HUBER_GREY = 20.0  # grey levels: residuals beyond this weigh less in the lighting fit (occluders, wrong parts)
LIGHT_ITERATIONS = 2  # reweighted least-squares passes after the first
_REMAP_WIDTH = 256
LIGHT_MODEL = 'linear'
FIXED_SHADING = True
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
        G += (1e-4 * np.trace(G, axis1=1, axis2=2)[:, None, None] / 4.0 + 1e-6) * np.eye(4)  # flat faces
        theta = np.linalg.solve(G, (Ft @ obs).astype(np.float64))[..., 0]
        if it == LIGHT_ITERATIONS:
            break
        r = np.sqrt(((obs[..., 0] - (F @ theta.astype(np.float32)[..., None])[..., 0]) ** 2).sum(axis=0))
        w = np.where(r < HUBER_GREY, 1.0, HUBER_GREY / np.maximum(r, 1e-6)).astype(np.float32)[None, :, None]
    return theta


def fit_lambert(albedo: np.ndarray, normals_cam: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """(3, 5): per channel [ambient, intensity] and (row 0, cols 2:5) one light direction: observed_c ~
    albedo_c * (a_c + k_c * max(0, n . l))."""
    theta = fit_lighting(albedo, normals_cam, observed)
    lvec = (theta[:, 1:] * np.abs(theta[:, :1]).clip(1e-6)).sum(axis=0)
    norm = float(np.linalg.norm(lvec))
    ldir = lvec / norm if norm > 1e-12 else np.array([0.0, 0.0, -1.0])
    lam = np.maximum(normals_cam @ ldir, 0.0).astype(np.float32)
    w = np.ones(len(albedo), np.float32)
    out = np.zeros((3, 5))
    out[:, 2:] = ldir
    for it in range(LIGHT_ITERATIONS + 1):
        for c in range(3):
            F = np.stack([albedo[:, c], albedo[:, c] * lam], axis=1)
            Fw = F * w[:, None]
            G = (Fw.T @ F).astype(np.float64) + (1e-4 * float(np.trace(Fw.T @ F)) / 2 + 1e-6) * np.eye(2)
            out[c, :2] = np.linalg.solve(G, (Fw.T @ observed[:, c]).astype(np.float64))
        if it == LIGHT_ITERATIONS:
            break
        r = np.sqrt(((observed - predict_colors(out, albedo, normals_cam)) ** 2).sum(axis=1))
        w = np.where(r < HUBER_GREY, 1.0, HUBER_GREY / np.maximum(r, 1e-6)).astype(np.float32)
    return out


def predict_colors(theta: np.ndarray, albedo: np.ndarray, normals_cam: np.ndarray) -> np.ndarray:
    """(P, 3) colours of hits under the fitted lighting ``theta`` (3, 4) (or (3, 5), :func:`fit_lambert`)."""
    if theta.shape[1] == 5:
        lam = np.maximum(normals_cam @ theta[0, 2:], 0.0)
        shade = theta[:, 0][None, :] + lam[:, None] * theta[:, 1][None, :]
        return albedo * shade.astype(np.float32)
    shade = theta[:, 0][None, :] + normals_cam @ theta[:, 1:].T  # (P, 3)
    return albedo * shade.astype(np.float32)


class PoseScore:
    """The score of one pose in one window (:attr:`value`), rendered once, and of poses near it (:meth:`at`)."""

    def __init__(self, window: Window, model: RenderModel, R_m2c: np.ndarray, t_m2c: np.ndarray, *,
                 supersample: int = 2, sigma: float = 12.0, outlier: float = 0.1):
        self.window = window
        self.R = np.asarray(R_m2c, np.float64)
        self.t = np.asarray(t_m2c, np.float64)
        self.sigma, self.outlier = float(sigma), float(outlier)
        self._log_norm = -1.5 * math.log(2.0 * math.pi * self.sigma ** 2)
        s = surface_samples(model, self.R, self.t, window.K, window.size, window.size, supersample)
        self.points = s.points
        self.normals = s.normals
        self.albedo = s.colors
        self.depth = s.depth.astype(np.float64)
        self.weight = 1.0 / float(s.supersample ** 2)
        self.hits = len(s.points)
        n_cam = self.normals @ self.R.T
        cam = self.points @ self.R.T + self.t
        self._inv_facing = 1.0 / np.maximum(-(n_cam * cam).sum(axis=1), 1e-9)
        self._n_cam = n_cam
        observed, log_bg, inside = sample_window(window, s.uv)
        self.theta = np.zeros((3, 4))
        if inside.sum() >= 4:
            fit = fit_lambert if LIGHT_MODEL == "lambert" else fit_lighting
            self.theta = fit(self.albedo[inside], n_cam[inside], observed[inside])
        self.value = float(self._terms(observed, log_bg, inside, n_cam, None).sum())

    def _terms(self, observed: np.ndarray, log_bg: np.ndarray, inside: np.ndarray, n_cam: np.ndarray,
               area: np.ndarray | None) -> np.ndarray:
        """Per hit: its pixel share times (log p_obj - log p_bg) of the window samples; 0 outside the image."""
        pred = predict_colors(self.theta, self.albedo, n_cam)
        r2 = ((observed - pred) ** 2).sum(axis=1)
        log_obj = np.logaddexp(math.log(1.0 - self.outlier) + self._log_norm - r2 / (2.0 * self.sigma ** 2),
                               math.log(self.outlier * UNIFORM_DENSITY))
        w = self.weight if area is None else self.weight * area
        return np.where(inside, w * (log_obj - log_bg), 0.0)

    def at(self, R_m2c: np.ndarray, t_m2c: np.ndarray) -> float:
        """The score of a pose near the rendered one, from the same hits moved rigidly (module docstring)."""
        if self.hits == 0:
            return 0.0
        cam = self.points @ R_m2c.T + t_m2c
        z = cam[:, 2]
        if np.any(z <= 1e-6):
            return -math.inf
        p = cam @ self.window.K.T
        observed, log_bg, inside = sample_window(self.window, p[:, :2] / p[:, 2:3])
        # the lighting was fitted at the rendered pose and a light of any direction is fitted: a turned object
        # is the same object under a turned light, so the colours stay those predicted at the rendered pose
        # (turning the normals under the fixed fit would penalise every turn, which a refit does not)
        n_cam = self.normals @ R_m2c.T
        # a hit's image area is (pixel share) * |n . X| / Z^3 up to constants: it follows the move, turning
        # to the camera grows it, turning away shrinks it (to nothing once the face turns its back)
        facing = np.maximum(-(n_cam * cam).sum(axis=1), 0.0)
        area = np.minimum(facing * self._inv_facing * (self.depth / z) ** 3, AREA_CAP)
        return float(self._terms(observed, log_bg, inside, self._n_cam if FIXED_SHADING else n_cam, area).sum())


__all__ = ["PoseScore", "fit_lighting", "predict_colors", "sample_window"]
