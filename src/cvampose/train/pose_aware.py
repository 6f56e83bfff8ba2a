"""A pose-aware code (beyond the paper): small pose heads on mu trained together with the CVAE.

``cvampose train cvae --pose-weight W`` adds W × (rotation loss + L1 of the coded centre + L1 of the coded
distance) of three small label-embedded MLPs on mu to the ELBO, so that the gradient of the pose flows into
the encoder and the code keeps what the pose needs, not only what the reconstruction needs. The rotation
loss is that of ``--pose-rotation``: ``regress``, the symmetric L1 of a 6D regression of the allocentric
rotation, or ``grid``, the cross-entropy of a classification over the rotation grid against soft labels up
to symmetry (:mod:`cvampose.models.rotation_grid`). An L1 regression is content with a code that mixes
look-alike views (their mean rotation is its optimum); the cross-entropy asks the code to tell them apart
(val: docs/experiments/2026-12-17-pose-aware-grid.md). The targets are those of ``cvampose train heads``
(:class:`HeadCoding`, normalised coding fitted on the training crops, allocentric rotation about the crop
box's viewing ray), computed per batch from the batch's own box, so a jittered box
(:mod:`cvampose.data.jitter`) gets consistent targets. After training, ``train heads`` runs as before on
the (now pose-aware) code. W = 0 is the published two-stage method: the CVAE is then trained exactly as
without this module.

The run folder keeps one weights file: ``RUN/cvae/model.safetensors`` holds ``cvae.*`` and ``pose.*``
tensors when ``RUN/config.json`` has a ``pose_heads`` entry; :meth:`cvampose.run.folder.Run.load_cvae`
takes the ``cvae.*`` part.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from cvampose.models.coding import HeadCoding
from cvampose.models.heads import HeadsConfig, PoseHeads
from cvampose.models.losses import symmetric_rotation_deg, symmetric_rotation_l1
from cvampose.models.rotation import rot6d_to_rotmat
from cvampose.models.rotation_grid import soft_label_cross_entropy, sparse_soft_labels
from cvampose.train.common import gt_pose_rows
from cvampose.train.config import POSE_ROTATIONS, HeadsTrainSettings

POSE_HIDDEN = (256, 128)
"""Hidden widths of the three auxiliary heads: small next to the encoder (their job is the gradient)."""
POSE_GRID_SIGMA_DEG = HeadsTrainSettings().grid_sigma
"""Width of the grid head's soft labels: ``train heads --grid-sigma``'s default."""


class PoseAwareCvae(nn.Module):
    """A :class:`~cvampose.models.cvae.Cvae` (``.cvae``) plus auxiliary :class:`PoseHeads` on mu (``.pose``)."""

    def __init__(self, cvae: nn.Module, num_labels: int, hidden: tuple[int, ...] = POSE_HIDDEN,
                 rotation: str = "regress"):
        super().__init__()
        if rotation not in POSE_ROTATIONS:
            raise ValueError(f"rotation: expected one of {', '.join(POSE_ROTATIONS)}, got {rotation!r}")
        self.cvae = cvae
        self.pose_config = HeadsConfig(latent_dim=cvae.config.latent_dim, num_labels=num_labels,
                                       rotation_hidden=hidden, translation_hidden=hidden, rotation_head=rotation)
        self.pose = PoseHeads(self.pose_config)

    @property
    def config(self):
        """The CVAE's config (latent extraction and checks read it)."""
        return self.cvae.config

    def encode(self, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
        return self.cvae.encode(x, y)

    def forward(self, x: Tensor, y: Tensor, feat: Tensor) -> tuple[Tensor, Tensor, Tensor, dict[str, Tensor]]:
        """(recon, mu, logvar, pose outputs) for crops x, labels y, box features: dict(r6, centre, dist) of a
        regression head, dict(logits, centre, dist) of a grid head (its arg-max has no gradient)."""
        recon, mu, logvar = self.cvae(x, y)
        if self.pose_config.rotation_head == "regress":
            return recon, mu, logvar, self.pose(mu, feat, y)
        out = self.pose.raw_outputs(mu, feat, y)
        return recon, mu, logvar, {"logits": out["rotation"], "centre": out["centre"], "dist": out["dist"]}


class PoseTargets:
    """Adds the pose heads' inputs and targets to a training/validation batch (CPU, float32 tensors).

    ``feat`` (B,4) box features, ``rot_t`` (B,3,3) allocentric GT rotation, ``centre_t`` (B,2) and
    ``dist_t`` (B,1) coded targets, all from the batch's ``bbox`` (the jittered one when jitter is on)."""

    def __init__(self, coding):
        self.coding = coding

    @classmethod
    def fitted_on(cls, meta: dict[str, np.ndarray]) -> "PoseTargets":
        """Targets with the normalised coding fitted on a store's rows (its ``meta``) that have a GT pose."""
        ok = gt_pose_rows(meta["R"], meta["t"], meta["centre"], meta["bbox"], meta["label"])
        coding = HeadCoding(mode="normalized", rotation="allocentric")
        coding.fit(meta["bbox"][ok], meta["K"][ok], meta["centre"][ok], meta["t"][ok])
        return cls(coding)

    def __call__(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        bbox = batch["bbox"].double().numpy()
        K = batch["K"].double().numpy()
        feat, _ = self.coding.encode_inputs(bbox, K)
        ct, dt = self.coding.encode_targets(bbox, K, batch["centre"].double().numpy(), batch["t"].double().numpy())
        rot = self.coding.encode_rotation(batch["R"].double().numpy(), bbox, K)
        f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
        return {**batch, "feat": f32(feat), "rot_t": f32(rot), "centre_t": f32(ct), "dist_t": f32(dt)}


def pose_terms(out: dict[str, Tensor], batch: dict[str, Tensor], coding, syms: list[Tensor],
               rotation_head: nn.Module | None = None) -> dict[str, Tensor]:
    """dict(pose, deg, px, mm): the summed pose loss (as ``train heads`` defines each head's loss: L1 of the
    6D regression, or with ``out["logits"]`` the grid cross-entropy over ``rotation_head``'s cells, plus L1 of
    centre and distance) and, without gradient, the rotation error (deg, up to symmetry, of the regressed
    or refined arg-max rotation), centre error (px) and distance error (mm)."""
    label = batch["label"].argmax(dim=1)
    centre, dist = out["centre"].float(), out["dist"].float()
    if "logits" in out:
        logits = out["logits"].float()
        with torch.no_grad():
            cells, p = sparse_soft_labels(rotation_head.grid_quats, batch["rot_t"], label, syms,
                                          math.radians(POSE_GRID_SIGMA_DEG))
            R = rot6d_to_rotmat(rotation_head.r6(logits.detach()).float())
        rotation_loss = soft_label_cross_entropy(logits, cells, p.float()).mean()
    else:
        R = rot6d_to_rotmat(out["r6"].float())
        rotation_loss = symmetric_rotation_l1(R, batch["rot_t"], label, syms).mean()
    loss = rotation_loss + (centre - batch["centre_t"]).abs().mean() + (dist - batch["dist_t"]).abs().mean()
    with torch.no_grad():
        deg = symmetric_rotation_deg(R, batch["rot_t"], label, syms).mean()
        c_px, t = coding.decode_outputs(batch["bbox"], batch["K"], centre, dist)
        px = (c_px - batch["centre"]).norm(dim=-1).mean()
        mm = (t[:, 2] - batch["t"][:, 2]).abs().mean()
    return {"pose": loss, "deg": deg, "px": px, "mm": mm}


def pose_heads_record(model: PoseAwareCvae, weight: float, coding) -> dict[str, Any]:
    """What ``RUN/config.json`` says under ``pose_heads``: the weight, the heads' shapes and their coding."""
    return {"weight": float(weight), "heads": model.pose_config.to_dict(), "coding": coding.to_dict()}
