"""Pose-aware CVAE training (``--pose-weight``): W = 0 is the plain CVAE training bit for bit; W > 0 trains
the auxiliary heads, moves the encoder, and leaves a run that the CVAE loader and the heads read."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from cvampose.train.config import CvaeTrainSettings
from cvampose.train.cvae import train_cvae
from test_train_store import make_store

pytestmark = pytest.mark.usefixtures("one_thread")  # conftest.py


def _settings(**kw) -> CvaeTrainSettings:
    base = dict(preset="smoke", epochs=3, batch_size=8, lr=2e-3, augment=False)
    base.update(kw)
    return CvaeTrainSettings(**base)


def _posed_store(root: Path) -> Path:
    """The toy store with poses that vary with the row: the square's size (row % 4) sets the distance."""
    from cvampose.data.store import CropStore

    make_store(root)
    for split in ("train", "val"):
        meta_path = root / split / "meta.npz"
        meta = dict(np.load(meta_path))
        n = len(meta["label"])
        meta["t"] = np.stack([np.zeros(n), np.zeros(n), 400.0 + 100.0 * (np.arange(n) % 4)], 1)
        angle = np.radians(30.0 * (np.arange(n) % 4))
        R = np.tile(np.eye(3), (n, 1, 1))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1] = np.cos(angle), -np.sin(angle), np.sin(angle), np.cos(angle)
        meta["R"] = R
        np.savez(meta_path, **meta)
        assert np.allclose(CropStore(root / split).meta["t"][:, 2], meta["t"][:, 2])
    return root


def test_weight_zero_is_the_plain_cvae_training_bit_for_bit(tmp_path):
    """W = 0 must train exactly what a plain ELBO loop over the same batches trains (the published method)."""
    from cvampose.data.loader import CropDataset
    from cvampose.models import elbo_loss
    from cvampose.models.cvae import Cvae
    from cvampose.models.presets import preset_config
    from cvampose.train.cvae import _crop_loader
    from cvampose.train.fit import FitConfig, epoch_generator, fit, seed_everything

    store = make_store(tmp_path / "store")
    s = _settings(pose_weight=0.0)
    train_cvae(s, store, tmp_path / "run", progress=False)

    from cvampose.data.store import CropStore

    train, val = CropStore(store / "train"), CropStore(store / "val")
    seed_everything(s.seed)
    model = Cvae(preset_config("smoke", 2))

    def batches(epoch):
        ds = CropDataset(train, augment=None, seed=s.seed * 100_003 + epoch)
        return _crop_loader(ds, torch.utils.data.RandomSampler(ds, generator=epoch_generator(s.seed, epoch)), 8, 0, False)

    def loss(boot):
        def fn(m, b):
            recon, mu, logvar = m(b["image"], b["label"])
            return elbo_loss(recon, b["target"], mu, logvar, alpha=0.1, bootstrap=boot)
        return fn

    cfg = FitConfig(lr=s.lr, max_epochs=3, patience=s.patience, early_stop=s.early_stop, min_lr=s.min_lr, seed=s.seed)
    fit(model, batches, lambda e: _crop_loader(CropDataset(val), list(range(len(val))), 64, 0, False),
        loss(s.bootstrap), loss(None), cfg, tmp_path / "ref", progress=False, tensorboard=False)
    ours = load_file(str(tmp_path / "run" / "cvae" / "model.safetensors"))
    ref = load_file(str(tmp_path / "ref" / "model.safetensors"))
    assert set(ours) == set(ref) and not any(k.startswith(("cvae.", "pose.")) for k in ours)
    for k in ref:
        assert torch.equal(ours[k], ref[k]), k


def test_pose_weight_trains_the_heads_moves_the_encoder_and_loads(tmp_path):
    from cvampose.run.folder import Run

    store = _posed_store(tmp_path / "store")
    train_cvae(_settings(epochs=4), store, tmp_path / "plain", progress=False)
    train_cvae(_settings(epochs=4, pose_weight=100.0), store, tmp_path / "posed", progress=False)
    with open(tmp_path / "posed" / "cvae" / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for col in ("train_pose", "val_pose", "val_deg", "val_px", "val_mm"):
        assert col in rows[0], col
    assert float(rows[-1]["train_pose"]) < float(rows[0]["train_pose"])  # the auxiliary heads learn

    weights = load_file(str(tmp_path / "posed" / "cvae" / "model.safetensors"))
    assert any(k.startswith("pose.") for k in weights) and any(k.startswith("cvae.") for k in weights)
    plain, posed = Run(tmp_path / "plain").load_cvae(), Run(tmp_path / "posed").load_cvae()
    # Same seed, same CVAE init and batches: only the pose gradient through mu can make the encoders differ.
    a = dict(plain.named_parameters())
    b = dict(posed.named_parameters())
    assert a.keys() == b.keys()
    assert any(not torch.equal(a[k], b[k]) for k in a if "encoder" in k or k.startswith(("mu", "logvar")))
    # The latents were written by the pose-aware CVAE and the heads train on them as before.
    from cvampose.train.config import HeadsTrainSettings
    from cvampose.train.heads import train_heads

    out = train_heads(HeadsTrainSettings(epochs=2), tmp_path / "posed", progress=False)
    assert set(out["heads"]) == {"rotation", "centre", "distance"}


def test_grid_rotation_loss_is_lowest_at_the_ground_truth_cell():
    """The grid pose term: logits peaked at the GT's cell give a smaller cross-entropy and a rotation error
    under the grid's spacing; peaked at a cell far from the GT, a larger one and a large error."""
    from cvampose.models.coding import HeadCoding
    from cvampose.models.heads import HeadsConfig, PoseHeads
    from cvampose.train.pose_aware import pose_terms

    head = PoseHeads(HeadsConfig(latent_dim=4, num_labels=1, rotation_head="grid", rotation_cells=512)).rotation
    q = head.grid_quats.double()
    g = torch.Generator().manual_seed(0)
    axis = torch.nn.functional.normalize(torch.randn(6, 3, generator=g, dtype=torch.float64), dim=1)
    angle = torch.rand(6, 1, generator=g, dtype=torch.float64) * 3.0
    from cvampose.models.rotation_grid import quaternion_to_rotmat

    R_gt = quaternion_to_rotmat(torch.cat((torch.cos(angle / 2), axis * torch.sin(angle / 2)), dim=1)).float()
    nearest = (torch.cat((torch.cos(angle / 2), axis * torch.sin(angle / 2)), dim=1) @ q.T).abs().argmax(dim=1)
    farthest = (torch.cat((torch.cos(angle / 2), axis * torch.sin(angle / 2)), dim=1) @ q.T).abs().argmin(dim=1)
    batch = {"label": torch.ones(6, 1), "rot_t": R_gt, "centre_t": torch.zeros(6, 2), "dist_t": torch.zeros(6, 1),
             "bbox": torch.tensor([[10.0, 10.0, 20.0, 20.0]] * 6), "K": torch.eye(3).expand(6, 3, 3),
             "centre": torch.full((6, 2), 20.0), "t": torch.tensor([[0.0, 0.0, 500.0]] * 6)}
    coding = HeadCoding(mode="paper", rotation="allocentric")
    zeros = {"centre": torch.zeros(6, 2), "dist": torch.zeros(6, 1)}

    def peaked(cells):
        logits = torch.zeros(6, len(q))
        logits[torch.arange(6), cells] = 30.0
        return pose_terms({"logits": logits, **zeros}, batch, coding, [torch.eye(3)[None]], head)

    good, bad = peaked(nearest), peaked(farthest)
    assert float(good["pose"]) < float(bad["pose"]) - 1.0
    assert float(good["deg"]) < 15.0 and float(bad["deg"]) > 90.0


def test_grid_pose_rotation_trains_records_and_loads(tmp_path):
    """--pose-rotation grid: the auxiliary grid head learns, the run records its kind, and the CVAE loader,
    the latents and the heads read the run as before; its encoder differs from the regression's."""
    import json

    from cvampose.run.folder import Run
    from cvampose.train.config import HeadsTrainSettings
    from cvampose.train.heads import train_heads

    store = _posed_store(tmp_path / "store")
    train_cvae(_settings(epochs=4, pose_weight=100.0), store, tmp_path / "l1", progress=False)
    train_cvae(_settings(epochs=4, pose_weight=100.0, pose_rotation="grid"), store, tmp_path / "grid", progress=False)
    with open(tmp_path / "grid" / "cvae" / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert float(rows[-1]["train_pose"]) < float(rows[0]["train_pose"])
    assert "val_deg" in rows[0]
    record = json.loads((tmp_path / "grid" / "config.json").read_text())["pose_heads"]
    assert record["heads"]["rotation_head"] == "grid" and record["weight"] == 100.0
    a = dict(Run(tmp_path / "l1").load_cvae().named_parameters())
    b = dict(Run(tmp_path / "grid").load_cvae().named_parameters())
    assert any(not torch.equal(a[k], b[k]) for k in a if "encoder" in k)
    out = train_heads(HeadsTrainSettings(epochs=2), tmp_path / "grid", progress=False)
    assert set(out["heads"]) == {"rotation", "centre", "distance"}


def test_an_unknown_pose_rotation_is_one_line():
    from cvampose.errors import CvamInputError

    with pytest.raises(CvamInputError, match="--pose-rotation"):
        _settings(pose_rotation="hypotheses").validate()
