"""`cvampose train heads` on a learnable toy: latents that encode the pose, heads that must find it."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from cvampose import cli
from cvampose.data.store import empty_meta, write_split
from cvampose.fileio import write_json
from cvampose.models.rotation import rot6d_to_rotmat, rotation_angle_deg
from cvampose.models.view_ray import to_allocentric
from cvampose.run.checkpoint import save_tensors
from cvampose.run.folder import Run
from test_train_store import K_TOY

pytestmark = pytest.mark.usefixtures("one_thread")  # conftest.py

LATENT = 16


def _toy_run(root, n_train=96, n_val=32):
    """A run folder (config.json, latents, store meta) whose mu holds R (9 numbers) and the box size."""
    rng = np.random.default_rng(0)
    store = root / "store"
    for split, n, seed in (("train", n_train, 1), ("val", n_val, 2)):
        R = Rotation.random(n, random_state=seed).as_matrix()
        t = np.stack([rng.uniform(-50, 50, n), rng.uniform(-50, 50, n), rng.uniform(400, 800, n)], 1)
        uvw = t @ K_TOY.T
        centre = uvw[:, :2] / uvw[:, 2:]
        side = 100.0 * 500.0 / t[:, 2]  # a 100 mm object at focal 500
        off = rng.uniform(-0.1, 0.1, (n, 2)) * side[:, None]
        bbox = np.stack([centre[:, 0] + off[:, 0] - side / 2, centre[:, 1] + off[:, 1] - side / 2, side, side], 1)
        meta = empty_meta(n)
        label = rng.integers(0, 2, n).astype(np.int32)
        meta.update(label=label, obj_id=label + 1,
                    bbox=bbox.astype(np.float32), K=np.tile(K_TOY, (n, 1, 1)), R=R, t=t, centre=centre)
        imgs = np.zeros((n, 16, 16, 3), np.uint8)
        write_split(store / split, imgs, imgs, meta, {"objects": [1, 2]})
        mu = np.zeros((n, LATENT), np.float32)
        mu[:, :9] = to_allocentric(R, K_TOY, bbox).reshape(n, 9)  # what a crop shows: R about its view ray
        mu[:, 9:11] = -off / side[:, None] * 5  # the centre offset in box units, scaled
        save_tensors(root / "run" / "latents" / f"{split}.safetensors",
                     {"mu": torch.from_numpy(mu), "logvar": torch.full((n, LATENT), -6.0), "index": torch.arange(n)})
    write_json(root / "run" / "config.json", {"store": str(store), "objects": [1, 2], "crop_size": 16,
                                              "cvae": {"latent_dim": LATENT}})
    return root / "run"


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_heads_learn_rotation_and_save_loadable_heads(tmp_path):
    run = _toy_run(tmp_path)
    assert cli.main(["train", "heads", str(run), "--recipe", "cpu", "--epochs", "60", "--lr", "0.01",
                     "--quiet"]) == 0
    rows = [r for r in _rows(run / "heads" / "metrics.csv") if r["head"] == "rotation"]
    first, best = float(rows[0]["val_deg"]), min(float(r["val_deg"]) for r in rows)
    assert first > 60 and best < first / 4, (first, best)  # rotation error drops from ~chance
    cen = [r for r in _rows(run / "heads" / "metrics.csv") if r["head"] == "centre"]
    assert min(float(r["val_px"]) for r in cen) < float(cen[0]["val_px"])

    cfg = json.loads((run / "heads" / "config.json").read_text())
    assert cfg["heads"]["use_labels"] is True and cfg["coding"]["mode"] == "normalized"
    assert cfg["coding"]["distance_mean"] is not None  # fitted statistics are saved
    heads, coding = Run(run).load_heads(device="cpu")
    assert coding.is_fitted and heads.config.latent_dim == LATENT

    # the loaded heads reproduce the validation rotation error recorded for the best epoch
    from safetensors.torch import load_file

    lat = load_file(str(run / "latents" / "val.safetensors"))
    meta = np.load(tmp_path / "store" / "val" / "meta.npz")
    y = torch.nn.functional.one_hot(torch.from_numpy(meta["label"].astype(np.int64)), 2).float()
    with torch.no_grad():
        R = rot6d_to_rotmat(heads.rotation.r6(heads.rotation(lat["mu"], y)))  # the one rotation it chooses
    R_allo = to_allocentric(meta["R"], meta["K"], meta["bbox"])
    deg = float(rotation_angle_deg(R, torch.from_numpy(R_allo).float()).mean())
    assert abs(deg - cfg["results"]["rotation"]["val_deg"]) < 1e-3


def test_no_labels_variant_in_its_own_folder(tmp_path):
    run = _toy_run(tmp_path, n_train=16, n_val=8)
    rc = cli.main(["train", "heads", str(run), "--recipe", "cpu", "--no-labels", "--epochs", "3", "--heads",
                   "heads-nolabels", "--coding", "paper", "--quiet"])
    assert rc == 0
    heads, coding = Run(run).load_heads("heads-nolabels", device="cpu")
    assert heads.config.use_labels is False and coding.mode == "paper"
    assert not (run / "heads").exists()
    assert cli.main(["train", "heads", str(run), "--recipe", "cpu", "--heads", "../x", "--quiet"]) == 2


def test_symmetric_rotation_l1_is_zero_on_any_symmetric_equivalent():
    from cvampose.models.losses import symmetric_rotation_l1

    R = torch.from_numpy(Rotation.random(5, random_state=3).as_matrix()).float()
    flip = torch.diag(torch.tensor([-1.0, -1.0, 1.0]))  # 180° about z
    syms = [torch.eye(3)[None], torch.stack([torch.eye(3), flip])]
    label = torch.tensor([0, 1, 1, 1, 0])
    pred = R.clone()
    pred[1:4] = R[1:4] @ flip  # the flipped equivalent of the symmetric object's GT
    loss = symmetric_rotation_l1(pred, R, label, syms)
    assert torch.allclose(loss[1:4], torch.zeros(3), atol=1e-6)  # symmetric object: no penalty
    assert torch.allclose(loss[[0, 4]], torch.zeros(2), atol=1e-6)
    from cvampose.models.losses import symmetric_rotation_deg

    deg = symmetric_rotation_deg(pred, R, label, syms)
    assert torch.allclose(deg, torch.zeros(5), atol=0.1)  # every prediction is a symmetric equivalent
    assert torch.allclose(symmetric_rotation_deg(pred, R, torch.zeros(5, dtype=torch.long), syms)[1:4],
                          torch.full((3,), 180.0), atol=0.1)  # as an asymmetric object: the flip is 180°
    plain = (pred - R).abs().mean(dim=(1, 2))
    assert (plain[1:4] > 0.2).all()  # the published plain L1 does penalise the flip
    # an asymmetric object (identity only) gets exactly the plain L1
    other = torch.from_numpy(Rotation.random(5, random_state=4).as_matrix()).float()
    lab0 = torch.zeros(5, dtype=torch.long)
    assert torch.allclose(symmetric_rotation_l1(other, R, lab0, syms), (other - R).abs().mean(dim=(1, 2)))


def _flip_run(root):
    """A toy run of one object with a 180° symmetry about z whose latent holds R only up to the flip."""
    from cvampose.bop.files import write_models_info
    from cvampose.bop.records import ObjectInfo

    run = _toy_run(root, n_train=192, n_val=48)
    for split in ("train", "val"):  # this toy's latent holds the camera-frame R (trained with --rotation-frame camera)
        lat = root / "run" / "latents" / f"{split}.safetensors"
        from safetensors.torch import load_file
        t = load_file(str(lat))
        meta = np.load(root / "store" / split / "meta.npz")
        t["mu"][:, :9] = torch.from_numpy(meta["R"].reshape(-1, 9)).float()
        save_tensors(lat, t)
    flip = np.diag([-1.0, -1.0, 1.0])
    info = ObjectInfo(1, 100.0, np.full(3, -50.0), np.full(3, 100.0),
                      symmetries_discrete=(np.block([[flip, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]),))
    ds = root / "ds"
    write_models_info(ds / "models" / "models_info.json", {1: info, 2: ObjectInfo(2, 100.0, np.full(3, -50.0), np.full(3, 100.0))})
    rng = np.random.default_rng(5)
    for split in ("train", "val"):
        path = root / "store" / split
        meta = dict(np.load(path / "meta.npz"))
        meta["label"] = np.zeros_like(meta["label"])  # every crop is object 1, the symmetric one
        meta["obj_id"] = np.ones_like(meta["obj_id"])
        flipped = rng.random(len(meta["R"])) < 0.5
        meta["R"] = np.where(flipped[:, None, None], meta["R"] @ flip, meta["R"])  # GT is either equivalent
        np.savez(path / "meta.npz", **meta)
        man = json.loads((path / "manifest.json").read_text())
        man["source"] = {"dataset": str(ds), "split": "train_pbr"}
        (path / "manifest.json").write_text(json.dumps(man))
    return run


@pytest.mark.slow
def test_symmetric_rotation_loss_learns_a_symmetric_object_plain_l1_does_not(tmp_path):
    run = _flip_run(tmp_path)
    best = {}
    for loss in ("symmetric", "l1", "grid"):
        # the translation heads do not matter here: narrow ones keep the test short
        head = ["--rotation-head", "grid"] if loss == "grid" else ["--rotation-head", "regress", "--rotation-loss", loss]
        rc = cli.main(["train", "heads", str(run), "--recipe", "cpu", "--epochs", "160", "--lr", "0.005", *head,
                       "--rotation-frame", "camera", "--translation-hidden", "16,8", "--heads", f"h-{loss}", "--quiet"])
        assert rc == 0
        cfg = json.loads((run / f"h-{loss}" / "config.json").read_text())
        best[loss] = cfg["results"]["rotation"]["val_deg"]
    assert "symmetry-aware" in json.loads((run / "h-symmetric" / "config.json").read_text())["rotation_loss"]
    # the symmetric loss finds R up to the flip; plain L1 regresses the mean of the two equivalents
    assert best["symmetric"] < 30 and best["l1"] > 1.5 * best["symmetric"], best  # both angles up to the flip
    assert best["grid"] < 30, best  # the grid head's soft labels peak at both equivalents: it picks one


def test_posterior_sample_draws_from_the_posterior_reproducibly():
    from cvampose.train.heads import posterior_sample

    mu = torch.linspace(-1, 1, 4000).reshape(1000, 4)
    sigma = torch.tensor([0.0, 0.1, 1.0, 2.0]).expand(1000, 4)
    b = {"mu": mu, "sigma": sigma, "y": torch.ones(1000, 1)}
    a, a2, c = posterior_sample(b, 3, 0), posterior_sample(b, 3, 0), posterior_sample(b, 4, 0)
    assert torch.equal(a["mu"], a2["mu"]) and not torch.equal(a["mu"], c["mu"])  # per epoch, reproducible
    assert a["y"] is b["y"] and torch.equal(b["mu"], mu)  # the other entries shared, the input untouched
    d = a["mu"] - mu
    assert torch.equal(d[:, 0], torch.zeros(1000))  # sigma 0: exactly mu
    np.testing.assert_allclose(d.std(0)[1:].numpy(), [0.1, 1.0, 2.0], rtol=0.1)


def test_minibatches_cover_every_row_once_per_epoch_reproducibly():
    from cvampose.train.heads import minibatches

    b = {"mu": torch.arange(10.0)[:, None], "y": torch.arange(10)[:, None] * 10}
    parts = minibatches(b, 4, epoch=1, seed=0)
    assert [len(p["mu"]) for p in parts] == [4, 4, 2]
    rows = torch.cat([p["mu"] for p in parts])[:, 0]
    assert sorted(rows.tolist()) == list(range(10)) and rows.tolist() != list(range(10))  # all rows, shuffled
    assert all(torch.equal(p["y"], p["mu"].long() * 10) for p in parts)  # entries stay paired
    again, other = minibatches(b, 4, 1, 0), minibatches(b, 4, 2, 0)
    assert all(torch.equal(x["mu"], y["mu"]) for x, y in zip(parts, again))
    assert not all(torch.equal(x["mu"], y["mu"]) for x, y in zip(parts, other))  # a new order each epoch
    assert minibatches(b, 0, 1, 0) == [b] and minibatches(b, 10, 1, 0) == [b]  # 0 or >= N: full batch


def test_published_heads_full_batch_and_bad_widths(tmp_path, capsys):
    run = _toy_run(tmp_path, n_train=16, n_val=8)
    rc = cli.main(["train", "heads", str(run), "--recipe", "cpu", "--epochs", "3", "--batch-size", "0", "--rotation-hidden",
                   "128,64,32,16", "--translation-hidden", "128,64,32,16,8,4", "--quiet"])
    assert rc == 0
    cfg = json.loads((run / "heads" / "config.json").read_text())
    assert cfg["heads"]["rotation_hidden"] == [128, 64, 32, 16]
    assert cfg["heads"]["translation_hidden"] == [128, 64, 32, 16, 8, 4]
    heads, _ = Run(run).load_heads(device="cpu")
    assert heads.rotation.layers[0].out_features == 128 and len(heads.distance.layers) == 6
    capsys.readouterr()
    assert cli.main(["train", "heads", str(run), "--recipe", "cpu", "--rotation-hidden", "512,x", "--quiet"]) == 2
    assert "rotation-hidden" in capsys.readouterr().err
    assert cfg["rotation_decoder"] == "head"  # no val score on the toy (no models): the head's own rotation
    assert cli.main(["train", "heads", str(run), "--recipe", "cpu", "--rotation-head", "regress",
                     "--rotation-decoder", "rerank", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--rotation-decoder" in err[0] and "grid" in err[0], err


def test_translation_epochs_cap_the_centre_and_distance_heads_only(tmp_path):
    run = _toy_run(tmp_path, n_train=32, n_val=16)
    assert cli.main(["train", "heads", str(run), "--recipe", "quick", "--epochs", "4", "--translation-epochs", "2",
                     "--quiet"]) == 0
    epochs = {}
    for r in _rows(run / "heads" / "metrics.csv"):
        epochs[r["head"]] = max(epochs.get(r["head"], 0), int(r["epoch"]))
    assert epochs == {"rotation": 4, "centre": 2, "distance": 2}


def test_the_cosine_schedule_ends_at_each_heads_own_cap(tmp_path):
    run = _toy_run(tmp_path, n_train=32, n_val=16)
    assert cli.main(["train", "heads", str(run), "--recipe", "quick", "--epochs", "5", "--translation-epochs", "3",
                     "--lr-schedule", "cosine", "--lr", "0.002", "--quiet"]) == 0
    lrs: dict[str, list[float]] = {}
    for r in _rows(run / "heads" / "metrics.csv"):
        lrs.setdefault(r["head"], []).append(float(r["lr"]))
    assert lrs["rotation"] == pytest.approx([0.002, 0.0017074, 0.0010005, 0.0002936, 1e-6], rel=1e-3)
    for head in ("centre", "distance"):  # half a cosine over 3 epochs: the midpoint at epoch 2
        assert lrs[head] == pytest.approx([0.002, 0.0010005, 1e-6], rel=1e-3)


def test_bf16_heads_train_under_autocast_and_stay_fp32(tmp_path):
    from safetensors.torch import load_file

    losses = {}
    for bf16 in (False, True):
        run = _toy_run(tmp_path / str(bf16), n_train=32, n_val=16)
        flag = "--bf16" if bf16 else "--no-bf16"
        assert cli.main(["train", "heads", str(run), "--recipe", "quick", "--epochs", "3", flag, "--quiet"]) == 0
        config = json.loads((run / "heads" / "config.json").read_text())
        assert config["train"]["bf16"] is bf16
        weights = load_file(str(run / "heads" / "model.safetensors"))
        assert all(t.dtype == torch.float32 for t in weights.values())  # autocast leaves the parameters fp32
        losses[bf16] = [float(r["train_loss"]) for r in _rows(run / "heads" / "metrics.csv")]
    assert losses[True] != losses[False]  # the forward passes ran in bf16: the same steps, other roundings
    assert losses[True] == pytest.approx(losses[False], rel=0.1)


def test_epochs_for_steps_counts_the_minibatches_of_an_epoch():
    from cvampose.train.config import epochs_for_steps

    assert epochs_for_steps(450, 4968, 1024) == 90  # 5 steps an epoch (the last one short)
    assert epochs_for_steps(450, 16001, 1024) == 29  # 16 steps an epoch: the demo's 30 epochs are more
    assert epochs_for_steps(10, 100, 0) == 10 and epochs_for_steps(10, 100, 500) == 10  # one step an epoch
    assert epochs_for_steps(0, 100, 10) == 0


def test_min_steps_raises_the_caps_where_the_rows_are_few(tmp_path):
    """32 rows in minibatches of 8 are 4 steps an epoch: --min-steps 10 makes every cap 3 epochs (12 steps),
    above --epochs 2 and --translation-epochs 1; each head runs to its cap (no early stop that soon)."""
    run = _toy_run(tmp_path, n_train=32, n_val=16)
    assert cli.main(["train", "heads", str(run), "--recipe", "quick", "--epochs", "2", "--translation-epochs", "1",
                     "--batch-size", "8", "--min-steps", "10", "--quiet"]) == 0
    epochs = {}
    for r in _rows(run / "heads" / "metrics.csv"):
        epochs[r["head"]] = max(epochs.get(r["head"], 0), int(r["epoch"]))
    assert epochs == {"rotation": 3, "centre": 3, "distance": 3}
    results = json.loads((run / "heads" / "config.json").read_text())["results"]
    assert {h: r["epoch_cap"] for h, r in results.items()} == {"rotation": 3, "centre": 3, "distance": 3}
