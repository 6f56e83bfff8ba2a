"""How the heads' bbox features and translation targets are coded — one definition for training and
prediction.

Two modes:

* ``"paper"`` (as published): centre features = raw box [x, y, w, h] px, distance features = [w, h] px;
  centre target = projected object centre (c_x, c_y) px, distance target = T_z mm.
* ``"normalized"`` (default): with K's principal point (c_x⁰, c_y⁰), focal lengths f_x, f_y, f̄ = (f_x+f_y)/2
  and s = max(w, h): centre features = [(x + w/2 − c_x⁰)/f_x, (y + h/2 − c_y⁰)/f_y, w/f_x, h/f_y]
  (camera-independent: the box as viewing-ray angles), distance features = [w/f_x, h/f_y];
  centre target = (c − box centre) / s (the offset in box units); distance target = T_z · s / f̄ (the
  object's apparent size in mm, which depends on the object and its rotation only); T_z = target · f̄ / s.

Both modes then standardise features and targets with a mean and std fitted on the training set
(:meth:`HeadCoding.fit`), stored in the dataclass and saved to JSON. The distance features are always the
last two columns of the centre features (same columns, same statistics). Translation is decoded as
T_x = (c_x − c_x⁰) T_z / f_x, T_y = (c_y − c_y⁰) T_z / f_y.

Inputs may be numpy arrays (computed in float64, returned as float64 numpy) or torch tensors (computed
in their dtype on their device, differentiable; use float64 for exact round trips). K may be (N, 3, 3)
or one (3, 3) shared by all rows.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from cvampose.models.view_ray import to_allocentric, to_camera

MODES = ("normalized", "paper")
ROTATION_FRAMES = ("allocentric", "camera")

try:  # torch is a hard dependency of models/, but keep this module usable from numpy alone
    import torch
except ImportError:  # pragma: no cover
    torch = None  # type: ignore[assignment]


def _is_torch(a: Any) -> bool:
    return torch is not None and isinstance(a, torch.Tensor)


def _prep(a: Any, like: Any = None):
    """numpy/list → float64 numpy, torch stays torch; with ``like``, converted to like's kind (and
    for torch, its dtype and device)."""
    if like is None:
        return a if _is_torch(a) else np.asarray(a, dtype=np.float64)
    if _is_torch(like):
        if _is_torch(a):
            return a.to(dtype=like.dtype, device=like.device)
        return torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=like.dtype, device=like.device)
    return _np(a)


def _stack(cols: Sequence[Any]):
    if _is_torch(cols[0]):
        return torch.stack(list(cols), dim=-1)
    return np.stack(cols, axis=-1)


def _maximum(a: Any, b: Any):
    return torch.maximum(a, b) if _is_torch(a) else np.maximum(a, b)


def _check(name: str, a: Any, cols: int | None) -> None:
    shape = tuple(a.shape)
    if cols is None:
        if shape[-2:] != (3, 3) or len(shape) not in (2, 3):
            raise ValueError(f"{name}: expected (N, 3, 3) or (3, 3), got {shape}")
    elif len(shape) != 2 or shape[1] != cols:
        raise ValueError(f"{name}: expected (N, {cols}), got {shape}")


def _intrinsics(K: Any):
    """(fx, fy, cx0, cy0, fbar), each (N,) or scalar-like, from K (N,3,3) or (3,3)."""
    fx, fy = K[..., 0, 0], K[..., 1, 1]
    return fx, fy, K[..., 0, 2], K[..., 1, 2], 0.5 * (fx + fy)


@dataclass
class HeadCoding:
    """Feature/target coding of the centre and distance heads, with its fitted standardisation."""

    mode: str = "normalized"
    """'normalized' (camera-independent, default) or 'paper' (raw pixels and mm, as published)."""
    feat_mean: list[float] | None = None
    """Mean of the 4 centre features (the distance features are its last 2 columns); None = not fitted."""
    feat_std: list[float] | None = None
    """Std of the 4 centre features."""
    centre_mean: list[float] | None = None
    """Mean of the 2 centre targets."""
    centre_std: list[float] | None = None
    """Std of the 2 centre targets."""
    distance_mean: list[float] | None = None
    """Mean of the 1 distance target."""
    distance_std: list[float] | None = None
    """Std of the 1 distance target."""
    rotation: str = "camera"
    """Frame of the rotation head's output: 'camera' (R_m2c, as published; also what a coding saved without
    this key means) or 'allocentric' (relative to the viewing ray through the box centre, see
    :mod:`cvampose.models.view_ray`; what `cvampose train heads` uses by default)."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode: must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.rotation not in ROTATION_FRAMES:
            raise ValueError(f"rotation: must be one of {', '.join(ROTATION_FRAMES)}, got {self.rotation!r}")
        for f, n in (("feat_mean", 4), ("feat_std", 4), ("centre_mean", 2), ("centre_std", 2),
                     ("distance_mean", 1), ("distance_std", 1)):
            v = getattr(self, f)
            if v is not None:
                if isinstance(v, (str, bytes)) or any(isinstance(t, (bool, str, bytes)) for t in v):
                    raise ValueError(f"{f}: expected {n} numbers, got {v!r:.60}")
                v = [float(t) for t in v]
                if len(v) != n or not all(np.isfinite(v)):
                    raise ValueError(f"{f}: expected {n} finite numbers, got {v}")
                if f.endswith("_std") and min(v) <= 0:
                    raise ValueError(f"{f}: standard deviations must be > 0, got {v}")
                setattr(self, f, v)

    @property
    def is_fitted(self) -> bool:
        """True once :meth:`fit` has set the standardisation (before: identity)."""
        return self.feat_mean is not None

    # --- raw (unstandardised) coding ---------------------------------------------------------------
    def raw_inputs(self, bbox_xywh: Any, K: Any):
        """Unstandardised (centre_feat (N,4), distance_feat (N,2))."""
        bbox = _prep(bbox_xywh)
        K = _prep(K, bbox)
        _check("bbox_xywh", bbox, 4)
        _check("K", K, None)
        x, y, w, h = bbox[:, 0], bbox[:, 1], bbox[:, 2], bbox[:, 3]
        if self.mode == "paper":
            feat = _stack([x, y, w, h])
        else:
            fx, fy, cx0, cy0, _ = _intrinsics(K)
            feat = _stack([(x + 0.5 * w - cx0) / fx, (y + 0.5 * h - cy0) / fy, w / fx, h / fy])
        return feat, feat[:, 2:]

    def raw_targets(self, bbox_xywh: Any, K: Any, centre_px: Any, t_m2c: Any):
        """Unstandardised (centre_target (N,2), distance_target (N,1))."""
        bbox = _prep(bbox_xywh)
        K, c, t = _prep(K, bbox), _prep(centre_px, bbox), _prep(t_m2c, bbox)
        _check("bbox_xywh", bbox, 4)
        _check("K", K, None)
        _check("centre_px", c, 2)
        _check("t_m2c", t, 3)
        if self.mode == "paper":
            return c, t[:, 2:3]
        x, y, w, h = bbox[:, 0], bbox[:, 1], bbox[:, 2], bbox[:, 3]
        s = _maximum(w, h)
        _, _, _, _, fbar = _intrinsics(K)
        ct = _stack([(c[:, 0] - (x + 0.5 * w)) / s, (c[:, 1] - (y + 0.5 * h)) / s])
        dt = (t[:, 2] * s / fbar)[:, None]
        return ct, dt

    # --- fitting and standardisation ---------------------------------------------------------------
    def fit(self, bbox_xywh: Any, K: Any, centre_px: Any, t_m2c: Any) -> "HeadCoding":
        """Fit mean/std of features and targets on training rows (rows with a non-finite value are
        skipped); sets them on self and returns self."""
        feat, _ = self.raw_inputs(np.asarray(_np(bbox_xywh)), np.asarray(_np(K)))
        ct, dt = self.raw_targets(_np(bbox_xywh), _np(K), _np(centre_px), _np(t_m2c))
        ok = np.isfinite(feat).all(1) & np.isfinite(ct).all(1) & np.isfinite(dt).all(1)
        if not ok.any():
            raise ValueError("fit: no row with finite box, K, centre and translation")

        def stats(a: np.ndarray) -> tuple[list[float], list[float]]:
            a = a[ok]
            std = a.std(axis=0)
            std = np.where(std > 1e-12 * np.maximum(1.0, np.abs(a.mean(axis=0))), std, 1.0)
            return a.mean(axis=0).tolist(), std.tolist()

        self.feat_mean, self.feat_std = stats(feat)
        self.centre_mean, self.centre_std = stats(ct)
        self.distance_mean, self.distance_std = stats(dt)
        return self

    def _stats(self, name: str, like: Any, n: int):
        mean, std = getattr(self, f"{name}_mean"), getattr(self, f"{name}_std")
        if mean is None:
            mean, std = [0.0] * n, [1.0] * n
        return _prep(mean, like), _prep(std, like)

    def encode_inputs(self, bbox_xywh: Any, K: Any):
        """bbox (N,4) px, K → standardised (centre_feat (N,4), distance_feat (N,2)) for the heads."""
        feat, _ = self.raw_inputs(bbox_xywh, K)
        mean, std = self._stats("feat", feat, 4)
        feat = (feat - mean) / std
        return feat, feat[:, 2:]

    def encode_targets(self, bbox_xywh: Any, K: Any, centre_px: Any, t_m2c: Any):
        """GT projected centre (N,2) px and t_m2c (N,3) mm → standardised (centre_target (N,2),
        distance_target (N,1)), the heads' regression targets."""
        ct, dt = self.raw_targets(bbox_xywh, K, centre_px, t_m2c)
        cm, cs = self._stats("centre", ct, 2)
        dm, ds = self._stats("distance", dt, 1)
        return (ct - cm) / cs, (dt - dm) / ds

    def decode_outputs(self, bbox_xywh: Any, K: Any, centre_out: Any, distance_out: Any):
        """Head outputs (standardised targets) → (centre_px (N,2), t_m2c (N,3) mm)."""
        bbox = _prep(bbox_xywh)
        K = _prep(K, bbox)
        co = _prep(centre_out, bbox)
        do = _prep(distance_out, bbox)
        _check("bbox_xywh", bbox, 4)
        _check("K", K, None)
        _check("centre_out", co, 2)
        do = do.reshape(-1, 1)
        if do.shape[0] != bbox.shape[0]:
            raise ValueError(f"distance_out: expected {bbox.shape[0]} rows, got {do.shape[0]}")
        cm, cs = self._stats("centre", co, 2)
        dm, ds = self._stats("distance", do, 1)
        ct, dt = co * cs + cm, (do * ds + dm)[:, 0]
        fx, fy, cx0, cy0, fbar = _intrinsics(K)
        if self.mode == "paper":
            c, tz = ct, dt
        else:
            x, y, w, h = bbox[:, 0], bbox[:, 1], bbox[:, 2], bbox[:, 3]
            s = _maximum(w, h)
            c = _stack([x + 0.5 * w + ct[:, 0] * s, y + 0.5 * h + ct[:, 1] * s])
            tz = dt * fbar / s
        t = _stack([(c[:, 0] - cx0) * tz / fx, (c[:, 1] - cy0) * tz / fy, tz])
        return c, t

    # --- rotation --------------------------------------------------------------------------------
    def encode_rotation(self, R_m2c: Any, bbox_xywh: Any, K: Any) -> np.ndarray:
        """GT camera-frame rotations (N,3,3) → the rotation head's targets (float64 numpy)."""
        if self.rotation == "camera":
            return np.asarray(_np(R_m2c))

        return to_allocentric(_np(R_m2c), _np(K), _np(bbox_xywh))

    def decode_rotation(self, R_out: Any, bbox_xywh: Any, K: Any) -> np.ndarray:
        """The rotation head's output rotations (N,3,3) → camera-frame R_m2c (float64 numpy)."""
        if self.rotation == "camera":
            return np.asarray(_np(R_out))

        return to_camera(_np(R_out), _np(K), _np(bbox_xywh))

    # --- JSON ------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict; :meth:`from_dict` reads it back."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "HeadCoding":
        """Build from a (JSON) dict; an unknown key raises ValueError naming it."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"{unknown[0]}: unknown head coding field (known: {', '.join(sorted(names))})")
        return cls(**dict(d))


def _np(a: Any) -> np.ndarray:
    """Any array-like (numpy, torch, list) → float64 numpy."""
    if _is_torch(a):
        return a.detach().cpu().double().numpy()
    return np.asarray(a, dtype=np.float64)
