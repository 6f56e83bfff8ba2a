"""One small training loop for the CVAE and the heads alike (DESIGN.md point 6).

AdamW (β 0.9/0.999, ε 1e-8, weight decay 0.01); ReduceLROnPlateau on the validation loss (factor 0.2,
patience P, min lr 1e-6) or, with ``schedule="cosine"``, a half-cosine decay to the min lr at the epoch cap; early stopping once the lr sits at its minimum and the validation loss has not
improved for N epochs; an epoch cap. Validation every epoch; the best weights are kept in
``OUT/model.safetensors``. A metrics CSV row per epoch; TensorBoard events if ``torch.utils.tensorboard``
imports. ``OUT/state.safetensors`` holds everything ``resume=True`` needs (weights, optimizer, scheduler,
RNG, epoch, best, history; the JSON part in its metadata), written atomically as one file after each
epoch, so a kill loses at most the epoch in progress. Every epoch reseeds torch/numpy/random from
``(seed, epoch, rank)`` and data order comes from per-epoch generators, so a resumed run repeats the
uninterrupted one bit for bit (on the same device and thread count). The files' names:
:class:`cvampose.run.folder.FitFiles`.
"""

from __future__ import annotations

import csv
import io
import json
import math
import random
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from cvampose.checks import check_finite_tensors
from cvampose.errors import CvamInputError, TrainingDiverged
from cvampose.fileio import write_json, write_text
from cvampose.run.checkpoint import load_module_weights, load_tensors, save_module, save_tensors
from cvampose.run.folder import FitFiles
from cvampose.train.distributed import DistContext, all_reduce_sums, barrier, broadcast_buffers

LossFn = Callable[[nn.Module, Any], dict[str, torch.Tensor]]
"""``loss_fn(net, batch) -> {"loss": scalar tensor, other scalar terms...}`` (batch already on device)."""


@dataclass
class FitConfig:
    """Optimiser, schedule and stopping settings of one :func:`fit` call."""

    lr: float = 1e-4
    max_epochs: int = 100
    patience: int = 50  # ReduceLROnPlateau patience (epochs)
    early_stop: int = 50  # stop when lr == min_lr and no val improvement for this many epochs
    min_lr: float = 1e-6
    factor: float = 0.2
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    seed: int = 0
    bf16: bool = False  # bfloat16 autocast for the forward pass
    grad_clip: float | None = None  # clip the global gradient norm to this (None: no clipping, as published)
    schedule: str = "plateau"  # plateau: ReduceLROnPlateau on the val loss (published); cosine: lr → min_lr by max_epochs


SCHEDULES = ("plateau", "cosine")


def cosine_lr(epoch: int, config: FitConfig) -> float:
    """The learning rate of 1-based ``epoch`` under the cosine schedule: ``config.lr`` at epoch 1, falling
    along half a cosine to ``config.min_lr`` at ``config.max_epochs`` (a pure function of the epoch, so a
    resumed run continues on the same curve)."""
    span = max(1, config.max_epochs - 1)
    frac = min(1.0, max(0.0, (epoch - 1) / span))
    return config.min_lr + (config.lr - config.min_lr) * 0.5 * (1.0 + math.cos(math.pi * frac))


@dataclass
class FitResult:
    """What a :func:`fit` call did: epochs run in total, best epoch/val loss, stop reason, per-epoch rows."""

    epochs: int
    best_epoch: int
    best_val: float
    stop_reason: str
    history: list[dict[str, float]] = field(default_factory=list)


def seed_everything(seed: int, epoch: int = 0, rank: int = 0) -> None:
    """Seed torch (CPU and CUDA), numpy and random from (seed, epoch, rank)."""
    s = (int(seed) * 1_000_003 + int(epoch) * 9_973 + int(rank) * 101) % (2**31 - 1)
    torch.random.default_generator.manual_seed(s)
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.manual_seed_all(s)
    np.random.seed(s)
    random.seed(s)


def epoch_generator(seed: int, epoch: int) -> torch.Generator:
    """A torch Generator for the data order of one epoch (the same on every rank)."""
    g = torch.Generator()
    g.manual_seed(int(seed) * 7919 + int(epoch))
    return g


def batch_size_of(batch: Any) -> int:
    """Number of samples in a batch (dict of tensors: first dim of its first tensor)."""
    if isinstance(batch, dict):
        for v in batch.values():
            if torch.is_tensor(v) and v.dim() > 0:
                return int(v.shape[0])
    if torch.is_tensor(batch):
        return int(batch.shape[0])
    if isinstance(batch, (list, tuple)) and batch:
        return batch_size_of(batch[0])
    raise TypeError("cannot tell the batch size")


def to_device(batch: Any, device: torch.device) -> Any:
    """Move every tensor of a (nested) batch to ``device`` (non-blocking from pinned memory)."""
    if torch.is_tensor(batch):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device) for v in batch)
    return batch


# --------------------------------------------------------------------------------------------------
# state (de)serialisation: tensors into safetensors, the rest into JSON metadata


def _optimizer_tensors_and_json(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    state_json: dict[str, dict[str, Any]] = {}
    for pid, st in sd["state"].items():
        state_json[str(pid)] = {}
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"optim.{pid}.{k}"] = v
            else:
                state_json[str(pid)][k] = v
    return tensors, {"state": state_json, "param_groups": sd["param_groups"]}


def _optimizer_state_from(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state: dict[int, dict[str, Any]] = {int(pid): dict(v) for pid, v in meta["state"].items()}
    for key, t in tensors.items():
        if key.startswith("optim."):
            _, pid, name = key.split(".", 2)
            state.setdefault(int(pid), {})[name] = t
    groups = []
    for g in meta["param_groups"]:
        g = dict(g)
        if isinstance(g.get("betas"), list):
            g["betas"] = tuple(g["betas"])
        groups.append(g)
    return {"state": state, "param_groups": groups}


def _rng_tensors() -> tuple[dict[str, torch.Tensor], dict]:
    tensors = {"rng.torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        tensors["rng.cuda"] = torch.cuda.get_rng_state()
    name, keys, pos, has_gauss, cached = np.random.get_state()
    tensors["rng.numpy"] = torch.from_numpy(np.asarray(keys, dtype=np.int64))
    py = random.getstate()
    meta = {"numpy": [name, int(pos), int(has_gauss), float(cached)], "python": [py[0], list(py[1]), py[2]]}
    return tensors, meta


def _restore_rng(tensors: dict[str, torch.Tensor], meta: dict) -> None:
    torch.set_rng_state(tensors["rng.torch"].cpu())
    if "rng.cuda" in tensors and torch.cuda.is_available():
        torch.cuda.set_rng_state(tensors["rng.cuda"].cpu())
    name, pos, has_gauss, cached = meta["numpy"]
    np.random.set_state((name, tensors["rng.numpy"].numpy().astype(np.uint32), pos, has_gauss, cached))
    version, internal, gauss = meta["python"]
    random.setstate((version, tuple(internal), gauss))


# --------------------------------------------------------------------------------------------------


def write_metrics_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """Write metric rows as CSV atomically: columns in order of first appearance, floats as %.8g."""
    cols: list[str] = []
    for row in rows:
        cols.extend(k for k in row if k not in cols)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: (f"{v:.8g}" if isinstance(v, float) else v) for k, v in row.items()})
    write_text(path, buf.getvalue())


class _Logger:
    """Metrics CSV (rewritten atomically each epoch) and optional TensorBoard events; rank 0 only."""

    def __init__(self, files: FitFiles, enabled: bool, tensorboard: bool):
        self.files = files
        self.enabled = enabled
        self.tb = None
        self.tb_rows = 0
        if enabled and tensorboard:
            try:
                # local: TensorBoard is slow to import and optional; it loads only for a run that logs to it
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(log_dir=str(files.tensorboard))
            except Exception:  # tensorboard not installed: skip silently
                self.tb = None

    def write(self, history: list[dict[str, float]]) -> None:
        if not self.enabled or not history:
            return
        write_metrics_csv(self.files.metrics, history)
        if self.tb is not None:
            for row in history[self.tb_rows:]:
                for k, v in row.items():
                    if k != "epoch" and isinstance(v, (int, float)) and math.isfinite(v):
                        self.tb.add_scalar(k, v, int(row["epoch"]))
            self.tb_rows = len(history)
            self.tb.flush()

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def _run_batches(
    net: nn.Module,
    batches: Iterable,
    loss_fn: LossFn,
    device: torch.device,
    *,
    train: bool,
    optimizer: torch.optim.Optimizer | None,
    bf16: bool,
    bar,
    grad_clip: float | None = None,
) -> tuple[dict[str, float], int]:
    """Sum of each loss term × batch size over ``batches``, and the number of samples."""
    sums: dict[str, float] = {}
    count = 0
    autocast = torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=bf16)
    for batch in batches:
        batch = to_device(batch, device)
        n = batch_size_of(batch)
        if train:
            assert optimizer is not None
            optimizer.zero_grad(set_to_none=True)
            with autocast:
                out = loss_fn(net, batch)
            out["loss"].backward()
            if grad_clip is not None:
                torch.nn.utils.clip_grad_norm_([p for g in optimizer.param_groups for p in g["params"]], grad_clip)
            optimizer.step()
        else:
            with torch.no_grad(), autocast:
                out = loss_fn(net, batch)
        for k, v in out.items():
            sums[k] = sums.get(k, 0.0) + float(v.detach().float()) * n
        count += n
        if bar is not None:
            bar.update(n)
            bar.set_postfix(loss=f"{float(out['loss'].detach()):.4g}", refresh=False)
    return sums, count


@dataclass
class _Progress:
    """Where a :func:`fit` run stands: its history, best epoch, first epoch to run and stop reason."""

    history: list[dict[str, float]] = field(default_factory=list)
    best_val: float = math.inf
    best_epoch: int = 0
    start_epoch: int = 1
    stop_reason: str = ""


@dataclass
class _Loop:
    """Everything one epoch of :func:`fit` needs."""

    model: nn.Module
    net: nn.Module
    train_batches: Callable[[int], Iterable]
    val_batches: Callable[[int], Iterable]
    train_loss: LossFn
    val_loss: LossFn
    optimizer: torch.optim.Optimizer
    scheduler: Any
    config: FitConfig
    device: torch.device
    dist: DistContext
    bar: bool
    desc: str
    train_size: int | None


def _optimizer_and_scheduler(model: nn.Module, parameters: Iterable[nn.Parameter] | None, config: FitConfig):
    """AdamW over the trainable parameters and ReduceLROnPlateau on the val loss (DESIGN.md point 6)."""
    if config.schedule not in SCHEDULES:
        raise ValueError(f"schedule: must be one of {', '.join(SCHEDULES)}, got {config.schedule!r}")
    params = [p for p in (parameters if parameters is not None else model.parameters()) if p.requires_grad]
    optimizer = torch.optim.AdamW(
        params, lr=config.lr, betas=tuple(config.betas), eps=config.eps, weight_decay=config.weight_decay
    )
    scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
        optimizer, mode="min", factor=config.factor, patience=config.patience, min_lr=config.min_lr
    )
    return optimizer, scheduler


def _resume_from(state_path: Path, model: nn.Module, optimizer, scheduler, config: FitConfig) -> _Progress:
    """Model, optimiser, scheduler and RNG state of the last finished epoch; where to go on. A corrupt
    state is a CvamInputError."""
    tensors, metadata = load_tensors(state_path, "cpu")
    check_finite_tensors({k: v for k, v in tensors.items() if k.startswith("model.")}, state_path)
    try:
        st = json.loads(metadata["state"])
        model_sd = {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
        model.load_state_dict(model_sd, strict=True)
        optimizer.load_state_dict(_optimizer_state_from(tensors, st["optimizer"]))
        scheduler.load_state_dict(st["scheduler"])
        _restore_rng(tensors, st["rng"])
        progress = _Progress(history=list(st["history"]), best_val=float(st["best_val"]),
                             best_epoch=int(st["best_epoch"]), start_epoch=int(st["epoch"]) + 1,
                             stop_reason=str(st.get("stop_reason", "")))
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError, IndexError, RecursionError) as exc:
        raise CvamInputError(state_path, "state", f"not a readable training state ({type(exc).__name__}: "
                             f"{str(exc).splitlines()[0][:100] if str(exc) else ''}); start afresh without "
                             "--resume") from None
    saved_cap = st.get("fit_config", {}).get("max_epochs") if isinstance(st, dict) else None
    if saved_cap != config.max_epochs and progress.stop_reason == "max_epochs":
        progress.stop_reason = ""  # the cap was raised: carry on
    return progress


def _one_epoch(loop: _Loop, epoch: int) -> dict[str, float]:
    """Train and validate one epoch; its metrics row (train_*, val_*, lr, seconds, crops_per_s)."""
    config, dist = loop.config, loop.dist
    seed_everything(config.seed, epoch, dist.rank)
    if config.schedule == "cosine":
        for group in loop.optimizer.param_groups:
            group["lr"] = cosine_lr(epoch, config)
    t0 = time.perf_counter()
    loop.model.train()
    bar = (tqdm(total=loop.train_size, desc=f"{loop.desc} {epoch}/{config.max_epochs}", unit="crop", leave=False)
           if loop.bar else None)
    try:
        tr_sums, tr_n = _run_batches(loop.net, loop.train_batches(epoch), loop.train_loss, loop.device, train=True,
                                     optimizer=loop.optimizer, bf16=config.bf16, bar=bar, grad_clip=config.grad_clip)
    finally:  # an interrupt's one line then starts on a line of its own, not after the bar
        if bar is not None:
            bar.close()
    train_seconds = time.perf_counter() - t0
    broadcast_buffers(dist, loop.model)
    loop.model.eval()
    va_sums, va_n = _run_batches(loop.model, loop.val_batches(epoch), loop.val_loss, loop.device, train=False,
                                 optimizer=None, bf16=config.bf16, bar=None)
    tr_keys, va_keys = sorted(tr_sums), sorted(va_sums)
    red = all_reduce_sums(dist, [tr_sums[k] for k in tr_keys] + [tr_n] + [va_sums[k] for k in va_keys] + [va_n])
    tr_n_all, va_n_all = red[len(tr_keys)], red[-1]
    if va_n_all <= 0:
        raise CvamInputError(None, "val", "the validation set is empty")
    row: dict[str, float] = {"epoch": epoch}
    row.update({f"train_{k}": red[i] / max(tr_n_all, 1) for i, k in enumerate(tr_keys)})
    row.update({f"val_{k}": red[len(tr_keys) + 1 + i] / va_n_all for i, k in enumerate(va_keys)})
    if not math.isfinite(row["val_loss"]) or not math.isfinite(row.get("train_loss", 0.0)):
        raise TrainingDiverged(epoch, loop.desc)
    if config.schedule != "cosine":
        loop.scheduler.step(row["val_loss"])
    lr = float(loop.optimizer.param_groups[0]["lr"])
    row.update({"lr": lr, "seconds": time.perf_counter() - t0, "crops_per_s": tr_n_all / max(train_seconds, 1e-9)})
    return row


def _stop_rule(row: dict[str, float], progress: _Progress, config: FitConfig) -> str:
    """``early_stop`` once lr is minimal and the val loss has not improved for ``early_stop`` epochs,
    ``max_epochs`` at the cap, else ``""``."""
    epoch = int(row["epoch"])
    if row["lr"] <= config.min_lr * (1 + 1e-6) and epoch - progress.best_epoch >= config.early_stop:
        return "early_stop"
    return "max_epochs" if epoch >= config.max_epochs else ""


def _say_epoch(row: dict[str, float], progress: _Progress, ebar, show_line: bool, desc: str) -> None:
    """The epoch bar's postfix, or one line per epoch."""
    if ebar is not None:
        ebar.update(1)
        ebar.set_postfix(val=f"{row['val_loss']:.4g}", best=f"{progress.best_val:.4g}", lr=f"{row['lr']:.1e}",
                         refresh=False)
    elif show_line:
        terms = " ".join(f"{k}={v:.4g}" for k, v in row.items() if k.endswith("loss"))
        tqdm.write(f"{desc} epoch {int(row['epoch'])}: {terms} lr={row['lr']:.2g} ({row['seconds']:.1f} s)")


def fit(
    model: nn.Module,
    train_batches: Callable[[int], Iterable],
    val_batches: Callable[[int], Iterable],
    train_loss: LossFn,
    val_loss: LossFn,
    config: FitConfig,
    out_dir: str | Path,
    *,
    device: str | torch.device = "cpu",
    parameters: Iterable[nn.Parameter] | None = None,
    net: nn.Module | None = None,
    dist: DistContext | None = None,
    resume: bool = False,
    progress: bool = True,
    desc: str = "train",
    train_size: int | None = None,
    tensorboard: bool = True,
    save_every: int = 1,
    epoch_bar: bool = False,
) -> FitResult:
    """Train ``model`` until the early-stop rule or ``config.max_epochs``; returns a :class:`FitResult`.

    ``train_batches(epoch)`` / ``val_batches(epoch)`` give the batches of one epoch (dicts of tensors, moved
    to ``device`` here); ``train_loss(net, batch)`` runs on ``net`` (``model`` or its DDP wrapper),
    ``val_loss(model, batch)`` on ``model`` in eval mode. ``parameters`` restricts what is optimised
    (default: all trainable). Writes ``OUT/{model,last,state}.safetensors``, ``state.json``,
    ``metrics.csv``. On return ``model`` holds the **best** weights. A non-finite loss raises
    :class:`~cvampose.errors.TrainingDiverged`.

    ``save_every`` > 1 writes checkpoints/CSV only every that many epochs (and at the end) — for the
    full-batch heads, whose epochs take milliseconds. ``epoch_bar`` shows one bar over epochs instead of
    a bar per epoch plus a line per epoch.
    """
    dist = dist or DistContext()
    files, main = FitFiles(Path(out_dir)), dist.is_main
    optimizer, scheduler = _optimizer_and_scheduler(model, parameters, config)
    loop = _Loop(model, net if net is not None else model, train_batches, val_batches, train_loss, val_loss,
                 optimizer, scheduler, config, torch.device(device), dist, progress and main and not epoch_bar,
                 desc, train_size)
    if resume and files.state.is_file():
        st = _resume_from(files.state, model, optimizer, scheduler, config)
    else:
        st = _Progress()
        if main:
            files.folder.mkdir(parents=True, exist_ok=True)
    logger = _Logger(files, main, tensorboard)
    logger.tb_rows = len(st.history)
    epochs = range(st.start_epoch, config.max_epochs + 1) if not st.stop_reason else range(0)
    best_sd: dict[str, torch.Tensor] | None = None  # best weights not yet written
    ebar = (tqdm(total=config.max_epochs, initial=st.start_epoch - 1, desc=desc, unit="epoch", leave=False)
            if epoch_bar and progress and main else None)
    try:
        for epoch in epochs:
            row = _one_epoch(loop, epoch)
            st.history.append(row)
            if row["val_loss"] < st.best_val:
                st.best_val, st.best_epoch = row["val_loss"], epoch
                if main:
                    best_sd = {k: v.detach().clone() for k, v in model.state_dict().items()}
            st.stop_reason = _stop_rule(row, st, config)
            if main and (st.stop_reason or epoch % max(1, save_every) == 0):
                if best_sd is not None:
                    save_tensors(files.best, best_sd,
                                 {"epoch": str(st.best_epoch), "val_loss": repr(st.best_val)})
                    best_sd = None
                _save_state(files, model, optimizer, scheduler, st.history, epoch, st.best_val, st.best_epoch,
                            st.stop_reason, config)
                logger.write(st.history)
            _say_epoch(row, st, ebar, progress and main, desc)
            if st.stop_reason == "early_stop":
                break
    finally:
        logger.close()
        if ebar is not None:
            ebar.close()
    return _finish(model, files, dist, st)


def _finish(model: nn.Module, files: FitFiles, dist: DistContext, st: _Progress) -> FitResult:
    """Load the best weights into ``model`` (every rank reads the file rank 0 wrote) and sum up."""
    if dist.enabled:
        barrier(dist)
    if files.best.is_file():
        load_module_weights(files.best, model)
    return FitResult(epochs=len(st.history), best_epoch=st.best_epoch, best_val=st.best_val,
                     stop_reason=st.stop_reason or "max_epochs", history=st.history)


def _save_state(files: FitFiles, model, optimizer, scheduler, history, epoch, best_val, best_epoch, stop_reason, config) -> None:
    """``last.safetensors`` (weights), then ``state.safetensors`` (the resume commit point), ``state.json``."""
    save_module(files.last, model, {"epoch": str(epoch)})
    opt_t, opt_meta = _optimizer_tensors_and_json(optimizer)
    rng_t, rng_meta = _rng_tensors()
    tensors = {f"model.{k}": v for k, v in getattr(model, "module", model).state_dict().items()}
    tensors.update(opt_t)
    tensors.update(rng_t)
    state = {
        "epoch": epoch,
        "best_val": best_val,
        "best_epoch": best_epoch,
        "stop_reason": stop_reason,
        "lr": float(optimizer.param_groups[0]["lr"]),
        "fit_config": asdict(config),
        "optimizer": opt_meta,
        "scheduler": scheduler.state_dict(),
        "rng": rng_meta,
        "history": history,
    }
    save_tensors(files.state, tensors, {"state": json.dumps(state)})
    mirror = {k: v for k, v in state.items() if k not in ("optimizer", "rng")}
    write_json(files.state_json, mirror)
