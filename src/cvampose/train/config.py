"""Settings of ``cvampose train cvae`` and ``train heads``: one dataclass each, one definition per setting.

The defaults are the published method (DESIGN.md points 3, 5, 6; the ``paper`` recipe); the flags, the
``--config FILE`` parsing (JSON or YAML) and the ``train`` record of ``RUN/config.json`` are generated from
these fields by :mod:`cvampose.settings`. Recipes (:mod:`cvampose.recipes`) override them per stage.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Mapping

from cvampose.errors import CvamInputError
from cvampose.hardware import native_bf16
from cvampose.settings import check_ranges, setting

# Epoch caps per CVAE preset when --epochs is not given. The paper trains until the early-stop rule
# fires (its cap: 1000 epochs); the cap only bounds the wall time of the smaller presets.
DEFAULT_CVAE_EPOCHS = {"paper": 1000, "compact": 30, "smoke": 3}
CVAE_PRESETS = ("paper", "compact", "smoke")
LR_SCHEDULES = ("plateau", "cosine")
VAL_CRITERIA = ("recon", "elbo")
ROTATION_HEADS = ("regress", "grid", "hypotheses")  # as cvampose.models.heads.ROTATION_HEADS (no torch here)
ROTATION_DECODERS = ("head", "rerank", "auto")  # cvampose.inference.rerank
POSE_ROTATIONS = ("regress", "grid")  # the auxiliary rotation losses of cvampose.train.pose_aware
# Upper bounds of the settings' ranges (cvampose.settings.setting): what is sensible, and what a run can hold.
MAX_EPOCHS = 100_000  # the CVAE: the paper's cap is 1,000 (its stop rule ends training first)
MAX_HEAD_EPOCHS = 1_000_000  # the heads (published cap 100,000), their --min-steps and stop windows
MAX_SEED = 2**32 - 1  # numpy's seed range
MAX_ROTATION_CELLS = 16_384  # the grid's n^2 neighbour table (~20 s at start) and (batch, n) logits
MAX_ROTATION_HYPOTHESES = 64  # a head of 7 K outputs; more hypotheses than a crop has look-alikes
MAX_HIDDEN_WIDTH, MAX_HIDDEN_LAYERS = 8192, 16  # --rotation-hidden / --translation-hidden


def widths_problem(text: Any) -> str | None:
    """Why hidden widths are not 1 to :data:`MAX_HIDDEN_LAYERS` comma-separated integers, each 1 to
    :data:`MAX_HIDDEN_WIDTH` (a width of 10^9 would ask for gigabytes of weights), or None."""
    parts = str(text).split(",")
    if 1 <= len(parts) <= MAX_HIDDEN_LAYERS and all(p.strip().isdigit() and 1 <= int(p) <= MAX_HIDDEN_WIDTH
                                                    for p in parts):
        return None
    return (f"must be 1 to {MAX_HIDDEN_LAYERS} comma-separated widths, each 1 to {MAX_HIDDEN_WIDTH}, "
            f"got {text!r}")


def _cuda_available() -> bool:
    import torch  # local: the settings are read on `--help` and `--print-config`, which need no torch

    return torch.cuda.is_available()


@dataclass
class CvaeTrainSettings:
    """Everything ``cvampose train cvae`` uses."""

    preset: str = setting("paper", "CVAE preset (paper: the published network, 128 px; compact: 64 px)",
                          choices=CVAE_PRESETS)
    epochs: int | None = setting(None, "epoch cap (none: the preset's, paper 1000, compact 30, smoke 3)", low=1,
                                 high=MAX_EPOCHS)
    alpha: float = setting(0.1, "KL weight of the ELBO", low=0, high=1000)
    latent_dim: int | None = setting(None, "latent size n (none: the preset's, 256)", low=1, high=4096)
    label_embedding: str | None = setting(None, "layerwise (published) or input (original CVAE); none: the "
                                          "preset's", choices=("layerwise", "input"))
    batch_size: int = setting(128, "global batch size (split over the processes under torchrun)", low=1, high=8192)
    lr: float = setting(1e-4, "learning rate (AdamW)", low=0, low_open=True, high=1)
    bf16: bool | None = setting(False, "bfloat16 autocast (none: where the device has it natively, AMX or "
                                "AVX512_BF16 CPUs and bf16 GPUs; emulated bf16 is slower than fp32)")
    augment: bool = setting(False, "augment the training inputs (cvampose.data.augment; the published code has none)",
                            lost="val rotation 56.5° vs 56.8° without, test AR 0.227 vs 0.231")
    lr_schedule: str = setting("plateau", "plateau: ReduceLROnPlateau on the val loss (published); cosine: "
                               "half-cosine decay to --min-lr at the --epochs cap", choices=LR_SCHEDULES,
                               lost="cosine: val recon 495 vs 486 with plateau at epoch 20")
    patience: int = setting(50, "ReduceLROnPlateau patience in epochs (factor 0.2)", low=0, high=MAX_EPOCHS)
    early_stop: int = setting(50, "stop after this many epochs without improvement once lr is at --min-lr", low=1,
                              high=MAX_EPOCHS)
    min_lr: float = setting(1e-6, "minimum learning rate", low=0, high=1)
    bootstrap: float = setting(0.25, "training loss keeps this fraction of the largest pixel errors (1.0: plain sum)",
                               low=0, low_open=True, high=1)
    val_criterion: str = setting("recon", "validation loss: recon (reconstruction sum, published) or elbo "
                                 "(recon + alpha * KL)", choices=VAL_CRITERIA)
    grad_clip: float | None = setting(None, "clip the global gradient norm to NORM (none: off, as published)",
                                      metavar="NORM", low=0, low_open=True, high=1e12)
    pose_weight: float = setting(0.0, "train small pose heads on mu with the CVAE and add W x their loss "
                                 "(0: the published two-stage method)", metavar="W", low=0, high=1e6)
    pose_rotation: str = setting("regress", "the rotation loss of --pose-weight's heads: regress (L1 of a 6D "
                                 "regression) or grid (cross-entropy over the 4,096-cell rotation grid, soft "
                                 "labels up to symmetry)", choices=POSE_ROTATIONS)
    jitter_shift: float = setting(0.0, "move each training box's centre by N(0, S x its side) (needs a store made "
                                  "with preprocess --context); match S to the detector's box error", metavar="S",
                                  low=0, high=1)
    jitter_scale: float = setting(0.0, "scale each training box's sides by exp(N(0, S)) (needs --context crops)",
                                  metavar="S", low=0, high=1)
    seed: int = setting(0, "random seed", low=0, high=MAX_SEED)

    def resolved_epochs(self) -> int:
        """The epoch cap: ``epochs``, or the preset's default cap."""
        return int(self.epochs if self.epochs is not None else DEFAULT_CVAE_EPOCHS.get(self.preset, 30))

    def resolved_bf16(self, device_type: str | None = None) -> bool:
        """``bf16``, or for none whether ``device_type`` runs bf16 natively (:func:`resolve_bf16`)."""
        return resolve_bf16(self.bf16, device_type)

    def resolved(self) -> "CvaeTrainSettings":
        """A copy with the derived defaults filled in (epoch cap, bf16 on this machine), as ``--print-config``
        shows it."""
        return dataclasses.replace(self, epochs=self.resolved_epochs(), bf16=self.resolved_bf16())

    def validate(self) -> None:
        """Refuse, before anything is written, a setting outside its range (CvamInputError naming the flag)
        or a choice that is none of the setting's."""
        check_ranges(self)
        _choice(self.preset, "--preset", CVAE_PRESETS)
        _choice(self.lr_schedule, "--lr-schedule", LR_SCHEDULES)
        _choice(self.val_criterion, "--val-criterion", VAL_CRITERIA)
        _choice(self.pose_rotation, "--pose-rotation", POSE_ROTATIONS)
        if self.label_embedding is not None:
            _choice(self.label_embedding, "--label-embedding", ("layerwise", "input"))


@dataclass
class HeadsTrainSettings:
    """Everything ``cvampose train heads`` uses (the published heads trained full batch by default)."""

    labels: bool = setting(True, "the one-hot label at the input of every head layer (--no-labels: the ablation)")
    epochs: int = setting(100000, "epoch cap per head (published: 100000, the stop rule ends training)", low=1,
                          high=MAX_HEAD_EPOCHS)
    translation_epochs: int | None = setting(None, "epoch cap of the centre and distance heads (none: --epochs)",
                                             low=1, high=MAX_HEAD_EPOCHS)
    min_steps: int = setting(0, "optimizer steps each head takes at least: where the training rows are few, "
                             "the epoch caps rise to reach them (0: the caps as they are, published)", low=0,
                             high=MAX_HEAD_EPOCHS)
    batch_size: int = setting(0, "rows per step; 0 = the whole training set in one step (published)", low=0,
                              high=10**7)
    rotation_hidden: str = setting("128,64,32,16", "hidden widths of the rotation head (published 128,64,32,16)",
                                   metavar="W,W,...", check=widths_problem)
    translation_hidden: str = setting("128,64,32,16,8,4", "hidden widths of the centre and distance heads "
                                      "(published 128,64,32,16,8,4)", metavar="W,W,...", check=widths_problem)
    coding: str = setting("paper", "box/target coding: paper (raw pixels and mm, published) or normalized",
                          choices=("paper", "normalized"))
    rotation_loss: str = setting("l1", "l1: plain L1 between matrices (published); symmetric: L1 to the closest "
                                 "symmetric equivalent of the GT", choices=("l1", "symmetric"))
    rotation_frame: str = setting("camera", "camera: the head predicts R_m2c (published); allocentric: R relative "
                                  "to the viewing ray through the box centre", choices=("camera", "allocentric"))
    latent_sampling: str = setting("mean", "mean: train on mu (published); posterior: one draw z = mu + "
                                   "sigma*eps per crop and epoch", choices=("mean", "posterior"))
    rotation_head: str = setting("regress", "regress: L1 6D regression (published); grid: classification over a "
                                 "grid of rotations (soft labels, arg-max refined); hypotheses: K 6D hypotheses "
                                 "with confidences (relaxed winner-takes-all)", choices=ROTATION_HEADS)
    rotation_cells: int = setting(4096, "cells of the rotation grid (super-Fibonacci spiral; the grid's neighbour "
                                  "table takes n^2 work at start: 16,384 cells ~20 s on 2 cores)", low=2,
                                  high=MAX_ROTATION_CELLS, only_with=("rotation_head", ("grid",)))
    grid_sigma: float = setting(20.0, "width in degrees of the grid head's soft labels (on val: 6 and 10 worse, 15 "
                                "to 25 best)", metavar="DEG", low=0, low_open=True, high=180,
                                only_with=("rotation_head", ("grid",)))
    rotation_hypotheses: int = setting(6, "K of --rotation-head hypotheses", metavar="K", low=1,
                                       high=MAX_ROTATION_HYPOTHESES, only_with=("rotation_head", ("hypotheses",)))
    rotation_decoder: str = setting("head", "head: the rotation head's own pose (published); rerank: the LUT's "
                                    "3 nearest training poses re-ranked by the grid head; auto: whichever of the "
                                    "two scores higher on val (--rotation-head grid)", choices=ROTATION_DECODERS)
    lr: float = setting(3e-3, "learning rate (AdamW)", low=0, low_open=True, high=1)
    lr_schedule: str = setting("plateau", "plateau: ReduceLROnPlateau on the val loss (published); cosine: "
                               "half-cosine decay to --min-lr at each head's epoch cap", choices=LR_SCHEDULES)
    patience: int | None = setting(None, "ReduceLROnPlateau patience in epochs (none: 500 full batch, "
                                   "20 with minibatches)", low=0, high=MAX_HEAD_EPOCHS)
    early_stop: int | None = setting(None, "early-stop window once lr is minimal (none: 1000 full batch, "
                                     "40 with minibatches)", low=1, high=MAX_HEAD_EPOCHS)
    min_lr: float = setting(1e-6, "minimum learning rate", low=0, high=1)
    bf16: bool | None = setting(False, "bfloat16 autocast of the heads' forward passes while training (none: where "
                                "the device has it natively, as train cvae's --bf16); the losses and the "
                                "predictions stay fp32")
    seed: int = setting(0, "random seed", low=0, high=MAX_SEED)

    def resolved_bf16(self, device_type: str | None = None) -> bool:
        """``bf16``, or for none whether ``device_type`` runs bf16 natively (:func:`resolve_bf16`)."""
        return resolve_bf16(self.bf16, device_type)

    def epoch_cap(self, head: str, rows: int) -> int:
        """The epoch cap of one head (rotation, centre, distance) over ``rows`` training rows: ``--epochs`` for
        the rotation head, ``--translation-epochs`` where set for the others, raised to reach ``--min-steps``."""
        cap = self.translation_epochs if head != "rotation" and self.translation_epochs is not None else self.epochs
        return max(int(cap), epochs_for_steps(self.min_steps, rows, self.batch_size))

    def resolved_patience(self) -> int:
        """Patience: the setting, or 500 full batch (published) / 20 with minibatches."""
        return self.patience if self.patience is not None else (500 if self.batch_size == 0 else 20)

    def resolved_early_stop(self) -> int:
        """Early-stop window: the setting, or 1000 full batch (published) / 40 with minibatches."""
        return self.early_stop if self.early_stop is not None else (1000 if self.batch_size == 0 else 40)

    def resolved(self) -> "HeadsTrainSettings":
        """A copy with the derived defaults filled in, as ``--print-config`` shows it."""
        return dataclasses.replace(self, patience=self.resolved_patience(), early_stop=self.resolved_early_stop(),
                                   bf16=self.resolved_bf16())

    def validate(self) -> None:
        """Refuse, before anything is written, a setting outside its range (CvamInputError naming the flag),
        a choice that is none of the setting's, or settings that do not go together."""
        check_ranges(self)
        _choice(self.coding, "--coding", ("normalized", "paper"))
        _choice(self.rotation_loss, "--rotation-loss", ("symmetric", "l1"))
        _choice(self.rotation_frame, "--rotation-frame", ("allocentric", "camera"))
        _choice(self.latent_sampling, "--latent-sampling", ("posterior", "mean"))
        _choice(self.rotation_head, "--rotation-head", ROTATION_HEADS)
        _choice(self.rotation_decoder, "--rotation-decoder", ROTATION_DECODERS)
        if self.rotation_decoder == "rerank" and self.rotation_head != "grid":
            raise CvamInputError(None, "--rotation-decoder", "rerank re-ranks by the grid head's probabilities: it "
                                 f"needs --rotation-head grid, not {self.rotation_head}")
        _choice(self.lr_schedule, "--lr-schedule", LR_SCHEDULES)


def resolve_bf16(bf16: bool | None, device_type: str | None = None) -> bool:
    """A ``bf16`` setting: as set, or for none whether ``device_type`` (default: cuda if available, else cpu)
    runs bf16 natively (:func:`cvampose.hardware.native_bf16`)."""
    if bf16 is not None:
        return bool(bf16)
    if device_type is None:
        device_type = "cuda" if _cuda_available() else "cpu"
    return native_bf16(device_type)


def epochs_for_steps(steps: int, rows: int, batch_size: int) -> int:
    """The epochs that take at least ``steps`` optimizer steps over ``rows`` training rows in minibatches of
    ``batch_size`` (0: the whole set per step, as the heads' minibatches cut them); 0 for no steps."""
    if steps <= 0:
        return 0
    per_epoch = 1 if batch_size <= 0 or batch_size >= rows else math.ceil(rows / batch_size)
    return math.ceil(steps / per_epoch)


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _choice(value: Any, flag: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise CvamInputError(None, flag, f"must be one of {', '.join(choices)}, got {value!r}")


# Settings a resumed run may change (the run-time options, device, threads, loader workers, are no settings).
RESUMABLE_CHANGES = ("epochs",)


def check_resume(run_config: Mapping[str, Any], settings: Any, store: str | Path, path: Path) -> None:
    """Refuse ``--resume`` on another crop store than the run's (``RUN/config.json`` key ``store``) or with a
    setting (lr, seed, augment, ...) that differs from the saved run's (key ``train``)."""
    before_store = run_config.get("store")
    if before_store and Path(store).resolve() != Path(str(before_store)).resolve():
        raise CvamInputError(path, "store", f"the run was started on {before_store}, --resume asks for {store}; "
                             "resume on the same store or start a new run in another --out")
    saved = run_config.get("train")
    if not isinstance(saved, Mapping):
        raise CvamInputError(path, "train", "expected a JSON object")
    for f in fields(settings):
        if f.name in RESUMABLE_CHANGES or f.name not in saved:
            continue
        now, before = getattr(settings, f.name), saved[f.name]
        if now != before:
            raise CvamInputError(path, f"train.{f.name}", f"the run was started with {before!r}, --resume asks for "
                                 f"{now!r}; resume with the same settings or start a new run in another --out")
