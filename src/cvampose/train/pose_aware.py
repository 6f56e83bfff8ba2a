"""A pose-aware code (beyond the paper): small pose heads on mu trained together with the CVAE.

``cvampose train cvae --pose-weight W`` adds W × (symmetric L1 of the allocentric rotation + L1 of the coded
centre + L1 of the coded distance) of three small label-embedded MLPs on mu to the ELBO, so that the
gradient of the pose flows into the encoder and the code keeps what the pose needs, not only what the
reconstruction needs. The targets are those of ``cvampose train heads`` (:class:`HeadCoding`, normalised
coding fitted on the training crops, allocentric rotation about the crop box's viewing ray), computed per
batch from the batch's own box, so a jittered box (:mod:`cvampose.data.jitter`) gets consistent targets.
After training, ``train heads`` runs as before on the (now pose-aware) code. W = 0 is the published
two-stage method: the CVAE is then trained exactly as without this module.

The run folder keeps one weights file: ``RUN/cvae/model.safetensors`` holds ``cvae.*`` and ``pose.*``
tensors when ``RUN/config.json`` has a ``pose_heads`` entry; :func:`cvampose.train.checkpoint.load_cvae`
takes the ``cvae.*`` part.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from cvampose.models.coding import HeadCoding
from cvampose.models.heads import HeadsConfig, PoseHeads
from cvampose.models.losses import symmetric_rotation_deg, symmetric_rotation_l1
from cvampose.models.rotation import rot6d_to_rotmat
from cvampose.train.common import gt_pose_rows

POSE_HIDDEN = (256, 128)
"""Hidden widths of the three auxiliary heads: small next to the encoder (their job is the gradient)."""


class PoseAwareCvae(nn.Module):
    """A :class:`~cvampose.models.cvae.Cvae` (``.cvae``) plus auxiliary :class:`PoseHeads` on mu (``.pose``)."""

    def __init__(self, cvae: nn.Module, num_labels: int, hidden: tuple[int, ...] = POSE_HIDDEN):
        super().__init__()
        self.cvae = cvae
        self.pose_config = HeadsConfig(latent_dim=cvae.config.latent_dim, num_labels=num_labels,
                                       rotation_hidden=hidden, translation_hidden=hidden)
        self.pose = PoseHeads(self.pose_config)

    @property
    def config(self):
        """The CVAE's config (latent extraction and checks read it)."""
        return self.cvae.config

    def encode(self, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
        return self.cvae.encode(x, y)

    def forward(self, x: Tensor, y: Tensor, feat: Tensor) -> tuple[Tensor, Tensor, Tensor, dict[str, Tensor]]:
        """(recon, mu, logvar, pose outputs dict(r6, centre, dist)) for crops x, labels y, box features."""
        recon, mu, logvar = self.cvae(x, y)
        return recon, mu, logvar, self.pose(mu, feat, y)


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


def pose_terms(out: dict[str, Tensor], batch: dict[str, Tensor], coding, syms: list[Tensor]) -> dict[str, Tensor]:
    """dict(pose, deg, px, mm): the summed L1 pose loss (as ``train heads`` defines each head's loss) and,
    without gradient, the rotation error (deg, up to symmetry), centre error (px) and distance error (mm)."""
    R = rot6d_to_rotmat(out["r6"].float())
    label = batch["label"].argmax(dim=1)
    centre, dist = out["centre"].float(), out["dist"].float()
    loss = (symmetric_rotation_l1(R, batch["rot_t"], label, syms).mean()
            + (centre - batch["centre_t"]).abs().mean() + (dist - batch["dist_t"]).abs().mean())
    with torch.no_grad():
        deg = symmetric_rotation_deg(R, batch["rot_t"], label, syms).mean()
        c_px, t = coding.decode_outputs(batch["bbox"], batch["K"], centre, dist)
        px = (c_px - batch["centre"]).norm(dim=-1).mean()
        mm = (t[:, 2] - batch["t"][:, 2]).abs().mean()
    return {"pose": loss, "deg": deg, "px": px, "mm": mm}


def pose_heads_record(model: PoseAwareCvae, weight: float, coding) -> dict[str, Any]:
    """What ``RUN/config.json`` says under ``pose_heads``: the weight, the heads' shapes and their coding."""
    return {"weight": float(weight), "heads": model.pose_config.to_dict(), "coding": coding.to_dict()}
