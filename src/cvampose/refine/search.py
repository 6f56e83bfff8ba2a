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


def _axis_angle(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w`` (3,) radians (Rodrigues)."""
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = w / th
    Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(th) * Kx + (1.0 - math.cos(th)) * (Kx @ Kx)


def move_pose(R_m2c: np.ndarray, t_m2c: np.ndarray, K: np.ndarray, d: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """(R, t mm) after the move ``d = (du, dv, dlogz, wx, wy, wz)`` (module docstring) with intrinsics K."""
    du, dv, dlogz, wx, wy, wz = (float(x) for x in d)
    p = K @ t_m2c
    z = float(t_m2c[2]) * math.exp(dlogz)
    t2 = z * np.linalg.solve(K, np.array([p[0] / p[2] + du, p[1] / p[2] + dv, 1.0]))
    ray = t2 / np.linalg.norm(t2)
    across = np.array([1.0, 0.0, 0.0]) - ray[0] * ray
    across /= max(float(np.linalg.norm(across)), 1e-12)
    w = wx * across + wy * np.cross(ray, across) + wz * ray
    if not (wx or wy or wz):
        return np.asarray(R_m2c, np.float64), t2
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
        f0 = cur.value
        best_val, best_d, best_rendered = f0, None, None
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
                    val = scored.value
                else:
                    scored, val = None, cur.at(*pose)
                    moves += 1
                f.append(val)
                if val > best_val:
                    best_val, best_d, best_rendered = val, d, scored
            fp, fm = f
            curv = fp - 2.0 * f0 + fm
            if curv < 0 and max(fp, fm) <= f0 - 0.5 * curv:  # a peak inside the bracket
                newton[i] = float(np.clip(0.5 * h * (fm - fp) / -curv, -h, h))
            elif max(fp, fm) > f0:
                newton[i] = h if fp >= fm else -h
        trial, trial_val = None, -math.inf
        if np.count_nonzero(newton) > 1:  # the combined move (a single one is among the moves tried)
            pose = move_pose(cur.R, cur.t, K, newton)
            if any(newton[i] for i in rendered_dims):
                trial = render(*pose)
                renders += 1
                trial_val = trial.value
            else:
                trial_val = cur.at(*pose)
                moves += 1
        if trial_val > best_val:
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
