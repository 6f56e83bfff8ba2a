"""Local search of a pose on the render-and-compare score: compass moves tried on the moved hits of one
render (:meth:`cvampose.refine.score.PoseScore.at`), the best move rendered and kept only if the rendered
score rises, the step halved where nothing rises.

A move is six numbers in the terms a crop shows: the object's projected centre shifted by (du, dv) window
pixels at its depth, its depth scaled by exp(dlogz) along its viewing ray (the projection of its origin stays),
and a rotation (wx, wy, wz) radians about its origin, wz about the viewing ray (in-plane) and wx, wy about
two axes across it (out of plane).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from cvampose.refine.score import PoseScore

TRANSLATION_DIMS = (0, 1, 2)
ALL_DIMS = (0, 1, 2, 3, 4, 5)


def _axis_angle(w: tuple[float, float, float]) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w`` radians (Rodrigues)."""
    th = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    if th < 1e-15:
        return np.eye(3)
    x, y, z = w[0] / th, w[1] / th, w[2] / th
    c, s = math.cos(th), math.sin(th)
    v = 1.0 - c
    return np.array([[c + x * x * v, x * y * v - z * s, x * z * v + y * s],
                     [y * x * v + z * s, c + y * y * v, y * z * v - x * s],
                     [z * x * v - y * s, z * y * v + x * s, c + z * z * v]])


def move_pose(R_m2c: np.ndarray, t_m2c: np.ndarray, K: np.ndarray, d: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """(R, t mm) after the move ``d = (du, dv, dlogz, wx, wy, wz)`` (module docstring) with intrinsics K
    [[fx, s, cx], [0, fy, cy], [0, 0, 1]]. Scalar arithmetic: it runs thousands of times per detection."""
    du, dv, dlogz, wx, wy, wz = (float(x) for x in d)
    tx, ty, tz = (float(x) for x in t_m2c)
    fx, sk, cx, fy, cy = float(K[0, 0]), float(K[0, 1]), float(K[0, 2]), float(K[1, 1]), float(K[1, 2])
    # the origin's projection (u, v), shifted, back-projected at the new depth
    u = (fx * tx + sk * ty + cx * tz) / tz + du
    v = (fy * ty + cy * tz) / tz + dv
    z = tz * math.exp(dlogz)
    yn = (v - cy) / fy
    xn = (u - cx - sk * yn) / fx
    t2 = np.array([xn * z, yn * z, z])
    if not (wx or wy or wz):
        return np.asarray(R_m2c, np.float64), t2
    n = math.sqrt(xn * xn + yn * yn + 1.0)
    rx, ry, rz = xn / n, yn / n, 1.0 / n  # the viewing ray
    ax, ay, az = 1.0 - rx * rx, -rx * ry, -rx * rz  # camera x minus its part along the ray
    na = math.sqrt(ax * ax + ay * ay + az * az) or 1e-12
    ax, ay, az = ax / na, ay / na, az / na
    bx, by, bz = ry * az - rz * ay, rz * ax - rx * az, rx * ay - ry * ax  # ray x across
    w = (wx * ax + wy * bx + wz * rx, wx * ay + wy * by + wz * ry, wx * az + wy * bz + wz * rz)
    return _axis_angle(w) @ R_m2c, t2


@dataclass
class SearchResult:
    """The best pose found, its rendered score, and what it cost (renders, moves tried on moved hits)."""

    R: np.ndarray
    t: np.ndarray
    score: PoseScore
    renders: int
    moves: int


def compass_search(start: PoseScore, render: Callable[[np.ndarray, np.ndarray], PoseScore], K: np.ndarray,
                   steps: np.ndarray, dims: Sequence[int] = ALL_DIMS, min_scale: float = 1 / 8,
                   max_renders: int = 200, rendered_dims: Sequence[int] = ()) -> SearchResult:
    """From the rendered pose ``start``, rounds of +-step moves along ``dims`` (``steps`` (6,) x scale): each
    scored on the moved hits of the current render, or rendered where its dimension is in ``rendered_dims``
    (rotations change the silhouette, which moved hits follow only roughly). Per dimension the three values give
    a parabola: its peak where it has one within the bracket, else a full step uphill; the sum of these moves
    (or the best single move, where that scores higher) is rendered and kept if its rendered score rises, the
    scale halving once the moves fall inside half the bracket; anything else halves the scale. Ends when the
    scale is below ``min_scale`` or ``max_renders`` renders were made. Never returns a pose scoring below
    ``start`` (rendered)."""
    cur, scale, renders, moves = start, 1.0, 0, 0
    steps = np.asarray(steps, np.float64)
    dims = list(dims)
    rendered_dims = set(rendered_dims)
    while scale >= min_scale and renders < max_renders:
        f0, f0_moved = cur.value, cur.moved_value  # rendered moves compare with the first, moved hits the second
        best_gain, best_d, best_rendered = 0.0, None, None
        newton = np.zeros(6)
        for i in dims:
            h = steps[i] * scale
            f = []
            for sign in (1.0, -1.0):
                d = np.zeros(6)
                d[i] = sign * h
                pose = move_pose(cur.R, cur.t, K, d)
                if i in rendered_dims:
                    scored = render(*pose)
                    renders += 1
                    gain = scored.value - f0
                else:
                    scored = None
                    gain = cur.at(*pose) - f0_moved
                    moves += 1
                f.append(gain)
                if gain > best_gain:
                    best_gain, best_d, best_rendered = gain, d, scored
            gp, gm = f
            curv = gp + gm
            if curv < 0 and max(gp, gm) <= -0.5 * curv:  # a peak inside the bracket
                newton[i] = float(np.clip(0.5 * h * (gm - gp) / -curv, -h, h))
            elif max(gp, gm) > 0:
                newton[i] = h if gp >= gm else -h
        trial, trial_gain = None, -math.inf
        if np.count_nonzero(newton) > 1:  # the combined move (a single one is among the moves tried)
            pose = move_pose(cur.R, cur.t, K, newton)
            if any(newton[i] for i in rendered_dims):
                trial = render(*pose)
                renders += 1
                trial_gain = trial.value - f0
            else:
                trial_gain = cur.at(*pose) - f0_moved
                moves += 1
        if trial_gain > best_gain:
            d, scored = newton, trial
        elif best_d is not None:
            d, scored = best_d, best_rendered
        else:
            scale *= 0.5
            continue
        if scored is None:
            scored = render(*move_pose(cur.R, cur.t, K, d))
            renders += 1
        if scored.value > cur.value:
            cur = scored
            if np.all(np.abs(d[dims]) <= 0.5 * steps[dims] * scale + 1e-12):
                scale *= 0.5
        else:
            scale *= 0.5
    return SearchResult(R=cur.R, t=cur.t, score=cur, renders=renders, moves=moves)


__all__ = ["move_pose", "compass_search", "SearchResult", "TRANSLATION_DIMS", "ALL_DIMS"]
