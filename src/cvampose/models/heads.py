"""Label-embedded MLP heads regressing rotation (6D), projected centre and distance from mu (DESIGN.md 5).

Every layer's input (the first, the hidden ones and the output layer) is the previous activation
concatenated with the conditioning vector: y for the rotation head, [bbox features, y] for the centre and
distance heads. ``use_labels=False`` drops y everywhere (the paper's "MLPs without labels" ablation); the
bbox features stay. What the bbox features and the targets are is defined in ``cvampose.models.coding``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from cvampose.models.rotation import rot6d_to_rotmat, rotmat_to_rot6d
from cvampose.models.rotation_grid import (
    grid_neighbours,
    guaranteed_modes,
    mean_neighbour_deg,
    quaternion_to_rotmat,
    refine_argmax,
    super_fibonacci_quaternions,
    top_modes,
)

_ACTIVATIONS = {"silu": nn.SiLU, "relu": nn.ReLU, "gelu": nn.GELU, "tanh": nn.Tanh}
ROTATION_HEADS = ("regress", "grid", "hypotheses")
GRID_NEIGHBOURS = 12  # cells averaged with the arg-max cell when a grid prediction is refined


@dataclass
class HeadsConfig:
    """The shapes of the three pose heads."""

    latent_dim: int = 256
    """n, the size of the mu input."""
    num_labels: int = 8
    """L, the size of the one-hot label y."""
    use_labels: bool = True
    """Concatenate y to every layer's input (paper); False = the "MLPs without labels" ablation."""
    rotation_hidden: tuple[int, ...] = (128, 64, 32, 16)
    """Hidden widths of the rotation head ([mu, y] → 6D)."""
    translation_hidden: tuple[int, ...] = (128, 64, 32, 16, 8, 4)
    """Hidden widths of the centre and distance heads."""
    activation: str = "silu"
    """Hidden activation: silu (paper), relu, gelu or tanh."""
    centre_in: int = 4
    """Number of bbox features fed to the centre head (4: box position and size)."""
    distance_in: int = 2
    """Number of bbox features fed to the distance head (2: box size)."""
    rotation_head: str = "regress"
    """regress: 6D regression (published); grid: classification over a rotation grid; hypotheses: K 6D
    hypotheses with confidences (relaxed winner-takes-all)."""
    rotation_cells: int = 4096
    """Cells of the rotation grid (``rotation_head="grid"``, :mod:`cvampose.models.rotation_grid`)."""
    rotation_hypotheses: int = 6
    """K, hypotheses of ``rotation_head="hypotheses"``."""

    def __post_init__(self) -> None:
        self.rotation_hidden = tuple(int(w) for w in self.rotation_hidden)
        self.translation_hidden = tuple(int(w) for w in self.translation_hidden)
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"activation: must be one of {', '.join(_ACTIVATIONS)}, got {self.activation!r}")
        for name in ("latent_dim", "num_labels"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be positive, got {getattr(self, name)}")
        for name in ("centre_in", "distance_in"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        if self.rotation_head not in ROTATION_HEADS:
            raise ValueError(f"rotation_head: must be one of {', '.join(ROTATION_HEADS)}, got {self.rotation_head!r}")
        for name, low in (("rotation_cells", 2), ("rotation_hypotheses", 1)):
            if int(getattr(self, name)) < low:
                raise ValueError(f"{name}: must be >= {low}, got {getattr(self, name)}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "HeadsConfig":
        """Build from a (JSON) dict; an unknown key raises ValueError naming it."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"{unknown[0]}: unknown heads config field (known: {', '.join(sorted(names))})")
        return cls(**dict(d))


class ConditionedMLP(nn.Module):
    """MLP whose every layer sees [previous activation, conditioning]; ``forward(x, *conds)``."""

    def __init__(self, in_dim: int, cond_dim: int, hidden: Sequence[int], out_dim: int, activation: str):
        super().__init__()
        self.cond_dim = cond_dim
        dims = [in_dim, *hidden]
        self.layers = nn.ModuleList([nn.Linear(d + cond_dim, h) for d, h in zip(dims[:-1], dims[1:])])
        self.out = nn.Linear(dims[-1] + cond_dim, out_dim)
        self.act = _ACTIVATIONS[activation]()

    def forward(self, x: Tensor, *conds: Tensor | None) -> Tensor:
        parts = [c.to(x.dtype) for c in conds if c is not None and c.shape[-1] > 0]
        cond = torch.cat(parts, dim=-1) if parts else None
        if (0 if cond is None else cond.shape[-1]) != self.cond_dim:
            got = 0 if cond is None else cond.shape[-1]
            raise ValueError(f"conditioning: expected {self.cond_dim} features, got {got}")
        for layer in self.layers:
            x = self.act(layer(x if cond is None else torch.cat((x, cond), dim=-1)))
        return self.out(x if cond is None else torch.cat((x, cond), dim=-1))


class _RotationHead(ConditionedMLP):
    """[mu, y] → the rotation head's raw output: 6D (regress), one logit per grid cell (grid), or K 6D
    hypotheses then K confidence logits (hypotheses). :meth:`r6` turns it into the one chosen rotation,
    :meth:`hypotheses` into the K most likely with probabilities."""

    def __init__(self, in_dim: int, cond_dim: int, hidden: Sequence[int], activation: str, kind: str = "regress",
                 cells: int = 4096, hypotheses: int = 6):
        out_dim = {"regress": 6, "grid": int(cells), "hypotheses": 7 * int(hypotheses)}[kind]
        super().__init__(in_dim, cond_dim, hidden, out_dim, activation)
        self.kind, self.num_hypotheses = kind, int(hypotheses)
        if kind == "grid":
            quats = super_fibonacci_quaternions(int(cells))
            self.register_buffer("grid_quats", quats.float(), persistent=False)
            self.register_buffer("grid_neighbours", grid_neighbours(quats, GRID_NEIGHBOURS), persistent=False)
            self.grid_resolution_deg = mean_neighbour_deg(quats)

    def forward(self, mu: Tensor, y: Tensor | None = None) -> Tensor:  # type: ignore[override]
        return super().forward(mu, y if self.use_labels else None)

    def split_hypotheses(self, raw: Tensor) -> tuple[Tensor, Tensor]:
        """(B, 7K) → (6D hypotheses (B, K, 6), confidence logits (B, K))."""
        k = self.num_hypotheses
        return raw[:, :6 * k].reshape(-1, k, 6), raw[:, 6 * k:]

    def r6(self, raw: Tensor) -> Tensor:
        """(B, 6): the 6D code of the one rotation the head chooses."""
        if self.kind == "regress":
            return raw
        if self.kind == "grid":
            return rotmat_to_rot6d(quaternion_to_rotmat(refine_argmax(raw.float(), self.grid_quats, self.grid_neighbours)))
        hyps, conf = self.split_hypotheses(raw)  # a gather, not an index by arange: it exports as (batch, 6)
        return hyps.gather(1, conf.argmax(dim=1)[:, None, None].expand(-1, 1, 6))[:, 0]

    @property
    def mode_radius_rad(self) -> float:
        """A grid head's suppression radius between two of its modes: 2.5 x the grid's resolution."""
        return math.radians(2.5 * self.grid_resolution_deg)

    @property
    def max_hypotheses(self) -> int:
        """The most rotations :meth:`hypotheses` gives, each a distinct one: 1 for a regression head, K for a
        hypotheses head, and for a grid head the modes every row has whatever its logits
        (:func:`~cvampose.models.rotation_grid.guaranteed_modes`: 147 of a 4,096-cell grid)."""
        if self.kind == "regress":
            return 1
        if self.kind == "hypotheses":
            return self.num_hypotheses
        if getattr(self, "_max_modes", None) is None:  # n^2 work once, only where hypotheses are asked for
            self._max_modes = guaranteed_modes(self.grid_quats, self.mode_radius_rad)
        return self._max_modes

    def hypotheses(self, raw: Tensor, k: int) -> tuple[Tensor, Tensor]:
        """The first ``k`` (1 .. :attr:`max_hypotheses`) of one ranking of distinct rotations: (R (B, k, 3, 3),
        probability (B, k)); the first is the head's own rotation (:meth:`r6`), and a smaller ``k`` gives a
        prefix of a larger one. A hypotheses head ranks by confidence; a grid head's modes come by their peak
        cell's probability, each with its mass (:func:`~cvampose.models.rotation_grid.top_modes`), so a later
        mode may hold more; a regression head has its one rotation at probability 1."""
        k = int(k)
        if not 1 <= k <= self.max_hypotheses:
            raise ValueError(f"k: this {self.kind} head gives 1 to {self.max_hypotheses} rotations, not {k}")
        # every rotation through its 6D code in float64, as heads_poses decodes r6: the first is the pose, bit for bit
        if self.kind == "regress":
            return rot6d_to_rotmat(raw.double())[:, None], torch.ones(len(raw), 1, device=raw.device)
        if self.kind == "grid":
            q, p = top_modes(raw.float(), self.grid_quats, self.grid_neighbours, k, self.mode_radius_rad)
            return rot6d_to_rotmat(rotmat_to_rot6d(quaternion_to_rotmat(q)).double()), p
        hyps, conf = self.split_hypotheses(raw)
        order = conf.argsort(dim=1, descending=True, stable=True)[:, :k]  # ties as argmax breaks them, as r6
        R = rot6d_to_rotmat(hyps.gather(1, order[..., None].expand(-1, -1, 6)).double())
        return R, torch.softmax(conf.float(), dim=1).gather(1, order)


class _TranslationHead(ConditionedMLP):
    def forward(self, mu: Tensor, bbox_feat: Tensor, y: Tensor | None = None) -> Tensor:  # type: ignore[override]
        return super().forward(mu, bbox_feat, y if self.use_labels else None)


class PoseHeads(nn.Module):
    """The three heads. ``.rotation(mu, y) -> (B, 6)``, ``.centre(mu, bbox_feat, y) -> (B, 2)``,
    ``.distance(mu, bbox_feat, y) -> (B, 1)``; with ``use_labels=False`` y is accepted and ignored."""

    def __init__(self, config: HeadsConfig | Mapping[str, Any]):
        super().__init__()
        if not isinstance(config, HeadsConfig):
            config = HeadsConfig.from_dict(config)
        self.config = dataclasses.replace(config)
        c = self.config
        L = c.num_labels if c.use_labels else 0
        self.rotation = _RotationHead(c.latent_dim, L, c.rotation_hidden, c.activation, c.rotation_head,
                                      c.rotation_cells, c.rotation_hypotheses)
        self.centre = _TranslationHead(c.latent_dim, c.centre_in + L, c.translation_hidden, 2, c.activation)
        self.distance = _TranslationHead(c.latent_dim, c.distance_in + L, c.translation_hidden, 1, c.activation)
        for head in (self.rotation, self.centre, self.distance):
            head.use_labels = c.use_labels

    def raw_outputs(self, mu: Tensor, bbox_feat: Tensor, y: Tensor, distance_feat: Tensor | None = None
                    ) -> dict[str, Tensor]:
        """The three heads' raw outputs, differentiable: dict(rotation (the rotation head's own output: 6D,
        grid logits or hypotheses), centre (B,2), dist (B,1)), in the coding's target space.

        ``bbox_feat`` (B, centre_in) are the centre head's features; the distance head gets
        ``distance_feat``, by default the last ``distance_in`` columns of ``bbox_feat`` — exactly what
        ``HeadCoding.encode_inputs`` returns as distance features in both codings (box w, h last).
        """
        if distance_feat is None:
            distance_feat = bbox_feat[..., bbox_feat.shape[-1] - self.config.distance_in:]
        return {
            "rotation": self.rotation(mu, y),
            "centre": self.centre(mu, bbox_feat, y),
            "dist": self.distance(mu, distance_feat, y),
        }

    def predict(self, mu: Tensor, bbox_feat: Tensor, y: Tensor, distance_feat: Tensor | None = None
                ) -> dict[str, Tensor]:
        """All three outputs: dict(r6 (B,6): the one rotation the head chooses, centre (B,2), dist (B,1)),
        from :meth:`raw_outputs`."""
        out = self.raw_outputs(mu, bbox_feat, y, distance_feat)
        return {"r6": self.rotation.r6(out["rotation"]), "centre": out["centre"], "dist": out["dist"]}

    def forward(self, mu: Tensor, bbox_feat: Tensor, y: Tensor, distance_feat: Tensor | None = None
                ) -> dict[str, Tensor]:
        """Same as :meth:`predict` (so DDP / hooks see a normal forward)."""
        return self.predict(mu, bbox_feat, y, distance_feat)


def heads_poses(heads: PoseHeads, coding: Any, mu: Tensor, y: Tensor, bbox: Any, K: Any):
    """The heads' poses of a batch of codes: R (B,3,3), projected centre (B,2) px, t (B,3) mm, float64 numpy.

    ``coding`` is the run's :class:`cvampose.models.coding.HeadCoding`; ``bbox`` (B,4) xywh px, ``K`` (3,3)
    or (B,3,3). Features are coded in float64 and fed as the heads' dtype; outputs are decoded in float64,
    so T_x = (c_x − p_x) T_z / f_x holds to float64 precision.
    """
    bbox = np.asarray(bbox, np.float64).reshape(-1, 4)
    K = np.asarray(K, np.float64)
    feat, dfeat = coding.encode_inputs(bbox, K)
    p = next(heads.parameters())
    feat_t = torch.as_tensor(np.asarray(feat), dtype=p.dtype, device=p.device)
    dfeat_t = torch.as_tensor(np.asarray(dfeat), dtype=p.dtype, device=p.device)
    out = heads.predict(mu.to(p.dtype), feat_t, y.to(p.dtype), dfeat_t)
    R = coding.decode_rotation(rot6d_to_rotmat(out["r6"].double()).cpu().numpy(), bbox, K)
    centre, t = coding.decode_outputs(bbox, K, out["centre"].double().cpu().numpy(), out["dist"].double().cpu().numpy())
    return R, np.asarray(centre, np.float64), np.asarray(t, np.float64)
