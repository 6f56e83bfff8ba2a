"""The training loop: loss goes down, plateau + early stop, best checkpoint, exact resume after a kill."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file
from torch import nn

from cvampose.train import fit as fitmod
from cvampose.train.config import CvaeTrainSettings
from cvampose.train.cvae import train_cvae
from cvampose.train.fit import FitConfig, fit
from test_train_store import make_store

pytestmark = pytest.mark.usefixtures("one_thread")  # conftest.py

SRC = Path(__file__).resolve().parents[1] / "src" / "cvampose" / "train"


def _train(store, out, resume: bool = False, **kw) -> dict:
    """train_cvae on a smoke configuration (``kw``: settings overrides), quietly."""
    base = dict(preset="smoke", epochs=4, batch_size=8, lr=2e-3, augment=False)
    base.update(kw)
    return train_cvae(CvaeTrainSettings(**base), store, out, resume=resume, progress=False)


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_cvae_loss_decreases_and_metrics_csv(tmp_path):
    store = make_store(tmp_path / "store")
    summary = _train(store, tmp_path / "run", epochs=5)
    rows = _rows(tmp_path / "run" / "cvae" / "metrics.csv")
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3, 4, 5]
    for col in ("train_loss", "train_recon", "train_kl", "val_loss", "val_recon", "val_kl", "lr", "seconds",
                "crops_per_s"):
        assert col in rows[0]
    assert float(rows[-1]["train_loss"]) < float(rows[0]["train_loss"])
    assert float(rows[-1]["val_loss"]) < float(rows[0]["val_loss"])
    # validation uses the plain sum, training the bootstrapped quarter: plain sum is the larger one
    assert float(rows[0]["val_recon"]) > 0 and summary["stop_reason"] == "max_epochs"


@pytest.mark.parametrize("schedule", ["plateau", "cosine"])
def test_resume_after_kill_repeats_the_uninterrupted_run(tmp_path, monkeypatch, schedule):
    """Augmentation on: its generator is derived from (seed, epoch), so the resumed run is bit-identical."""
    store = make_store(tmp_path / "store")
    _train(store, tmp_path / "full", augment=True, lr_schedule=schedule)

    real = fitmod._run_batches
    calls = {"n": 0}

    def killing(*args, **kwargs):  # two calls per epoch (train, val): die inside epoch 3's training
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(fitmod, "_run_batches", killing)
    with pytest.raises(KeyboardInterrupt):
        _train(store, tmp_path / "killed", augment=True, lr_schedule=schedule)
    state = json.loads((tmp_path / "killed" / "cvae" / "state.json").read_text())
    assert state["epoch"] == 2  # lost only the epoch in progress
    monkeypatch.setattr(fitmod, "_run_batches", real)
    _train(store, tmp_path / "killed", augment=True, resume=True, lr_schedule=schedule)

    full = _rows(tmp_path / "full" / "cvae" / "metrics.csv")
    resumed = _rows(tmp_path / "killed" / "cvae" / "metrics.csv")
    drop = ("seconds", "crops_per_s")
    assert [{k: v for k, v in r.items() if k not in drop} for r in resumed] == \
           [{k: v for k, v in r.items() if k not in drop} for r in full]
    for name in ("model.safetensors", "last.safetensors"):
        a = load_file(str(tmp_path / "full" / "cvae" / name))
        b = load_file(str(tmp_path / "killed" / "cvae" / name))
        assert a.keys() == b.keys()
        assert all(torch.equal(a[k], b[k]) for k in a)
    la = load_file(str(tmp_path / "full" / "latents" / "val.safetensors"))
    lb = load_file(str(tmp_path / "killed" / "latents" / "val.safetensors"))
    assert torch.equal(la["mu"], lb["mu"])


class _Toy(nn.Module):
    def __init__(self):
        super().__init__()
        self.w = nn.Parameter(torch.tensor([3.0]))


def test_best_checkpoint_plateau_and_early_stop(tmp_path):
    """Scripted validation losses: best is epoch 2; lr drops by 0.2 per plateau to the minimum; then the
    loop stops `early_stop` epochs after the best once lr is minimal."""
    torch.manual_seed(0)
    model = _Toy()
    val_seq = [5.0, 3.0, 4.0, 4.0, 4.0, 4.0, 4.0, 4.0, 4.0, 4.0, 4.0, 4.0]
    weights_at = {}

    def train_loss(m, batch):
        return {"loss": (m.w - 1.0).square().sum()}

    def val_loss(m, batch):
        epoch = len(weights_at) + 1
        weights_at[epoch] = float(m.w)
        return {"loss": torch.tensor(val_seq[epoch - 1])}

    batch = {"x": torch.zeros(4, 1)}
    cfg = FitConfig(lr=1e-2, max_epochs=12, patience=1, early_stop=3, min_lr=4e-4, factor=0.2)
    res = fit(model, lambda e: [batch], lambda e: [batch], train_loss, val_loss, cfg, tmp_path / "toy",
              progress=False)
    lrs = [r["lr"] for r in res.history]
    assert res.best_epoch == 2 and res.best_val == 3.0
    assert lrs[0] == pytest.approx(1e-2) and lrs[-1] == pytest.approx(4e-4)
    assert all(a >= b for a, b in zip(lrs, lrs[1:]))
    assert res.stop_reason == "early_stop" and res.epochs < 12
    assert res.epochs - res.best_epoch >= 3
    with safe_open(str(tmp_path / "toy" / "model.safetensors"), "pt") as f:
        assert f.metadata()["epoch"] == "2"
    # the best checkpoint holds the weights validated at epoch 2, and fit hands them back
    assert float(model.w.detach()) == pytest.approx(weights_at[2])
    assert float(load_file(str(tmp_path / "toy" / "last.safetensors"))["w"]) == pytest.approx(weights_at[res.epochs])


def test_no_pickle_loading_in_training_code():
    for path in SRC.glob("*.py"):
        text = path.read_text()
        assert "torch.load(" not in text and "import pickle" not in text, path


def test_bf16_autocast_trains_on_cpu(tmp_path):
    store = make_store(tmp_path / "store", counts=(("train", 8), ("val", 4)))
    summary = _train(store, tmp_path / "run", epochs=1, bf16=True)
    assert summary["epochs"] == 1 and summary["best_val_loss"] < float("inf")
    assert summary["latents"] == {"train": 8, "val": 4}


def test_grad_clip_bounds_the_global_gradient_norm():
    """FitConfig.grad_clip: the optimizer only ever sees gradients of norm <= the clip."""
    from cvampose.train.fit import _run_batches

    torch.manual_seed(0)
    net = torch.nn.Linear(4, 1)
    seen = []

    class Spy(torch.optim.SGD):
        def step(self, closure=None):
            seen.append(float(torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in net.parameters()]))))
            return super().step(closure)

    batches = [{"x": torch.randn(8, 4) * 100, "y": torch.randn(8, 1)} for _ in range(3)]
    loss = lambda m, b: {"loss": ((m(b["x"]) - b["y"]) ** 2).mean()}  # noqa: E731
    for clip in (None, 1.0):
        seen.clear()
        _run_batches(net, batches, loss, torch.device("cpu"), train=True, optimizer=Spy(net.parameters(), lr=0.0),
                     bf16=False, bar=None, grad_clip=clip)
        if clip is None:
            assert max(seen) > 10.0  # these gradients are large
        else:
            assert max(seen) <= 1.0 + 1e-5


def test_cosine_schedule_runs_lr_from_start_to_min_and_ignores_plateaus(tmp_path):
    """Cosine: epoch 1 at lr, the middle epoch at the mean of lr and min lr, the cap at min lr, falling
    monotonically whatever the validation loss does (a constant one would trigger every plateau)."""
    from cvampose.train.fit import cosine_lr

    cfg = FitConfig(lr=1e-2, max_epochs=5, patience=1, early_stop=100, min_lr=1e-4, schedule="cosine")
    assert cosine_lr(1, cfg) == pytest.approx(1e-2) and cosine_lr(5, cfg) == pytest.approx(1e-4)
    assert cosine_lr(3, cfg) == pytest.approx((1e-2 + 1e-4) / 2)
    model = _Toy()
    batch = {"x": torch.zeros(4, 1)}
    res = fit(model, lambda e: [batch], lambda e: [batch], lambda m, b: {"loss": (m.w - 1.0).square().sum()},
              lambda m, b: {"loss": torch.tensor(1.0)}, cfg, tmp_path / "cos", progress=False)
    lrs = [r["lr"] for r in res.history]
    assert lrs == pytest.approx([cosine_lr(e, cfg) for e in range(1, 6)])
    assert res.epochs == 5 and res.stop_reason == "max_epochs"
    with pytest.raises(ValueError, match="schedule"):
        fit(model, lambda e: [batch], lambda e: [batch], lambda m, b: {"loss": m.w.sum()},
            lambda m, b: {"loss": m.w.sum()}, FitConfig(schedule="step"), tmp_path / "bad", progress=False)


@pytest.mark.parametrize("criterion", ["recon", "elbo"])
def test_validation_criterion_is_the_published_recon_sum_or_the_elbo(tmp_path, criterion):
    store = make_store(tmp_path / "store")
    _train(store, tmp_path / "run", epochs=1, val_criterion=criterion)
    row = _rows(tmp_path / "run" / "cvae" / "metrics.csv")[0]
    val, recon, kl = float(row["val_loss"]), float(row["val_recon"]), float(row["val_kl"])
    assert kl > 0
    expected = recon if criterion == "recon" else recon + 0.1 * kl
    assert val == pytest.approx(expected, rel=1e-6)
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["train"]["val_criterion"] == criterion


def test_a_non_finite_loss_is_training_diverged(tmp_path, capsys, monkeypatch):
    from cvampose import cli
    from cvampose.errors import TrainingDiverged

    model = nn.Linear(2, 1)
    batches = lambda e: [{"x": torch.ones(4, 2)}]  # noqa: E731

    def loss(m, b):
        out = m(b["x"]).mean()
        return {"loss": out * float("nan")}

    with pytest.raises(TrainingDiverged, match="epoch 1"):
        fit(model, batches, batches, loss, loss, FitConfig(max_epochs=3), tmp_path / "fit", progress=False,
            tensorboard=False)

    def diverge(*args, **kwargs):
        raise TrainingDiverged(7, "cvae")

    monkeypatch.setattr("cvampose.train.cvae.train_cvae", diverge)
    store = make_store(tmp_path / "store")
    assert cli.main(["train", "cvae", str(store), "--out", str(tmp_path / "r"), "--threads", "1"]) == 3
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "diverged" in err and "epoch 7" in err
