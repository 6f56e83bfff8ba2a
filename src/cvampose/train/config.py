"""Training settings: defaults < JSON config file (keys are the flag names) < flags given explicitly.

``cvampose train cvae --config FILE.json`` reads a JSON object whose keys are the long flag names
(``"latent-dim"`` or ``"latent_dim"`` both work); a flag typed on the command line wins over the file.
The merged settings are saved as ``RUN/config.json`` (key ``"train"``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Mapping

from cvampose.errors import CvamInputError
from cvampose.fileio import read_json

# Epoch caps per CVAE preset when --epochs is not given. The paper trains until the early-stop rule
# fires; the cap only bounds the wall time (compact: a few minutes on the demo store on 2 CPU cores).
DEFAULT_CVAE_EPOCHS = {"paper": 1000, "compact": 30, "smoke": 3}
DEFAULT_HEADS_EPOCHS = 200  # minibatches of 1024: ~3,200 steps per head on the demo store (16k crops)


@dataclass
class CvaeTrainSettings:
    """Everything ``cvampose train cvae`` uses (DESIGN.md point 6 defaults)."""

    store: str = ""  # crop store root (STORE/train, STORE/val[, STORE/test])
    out: str = ""  # run folder
    preset: str = "compact"  # CVAE preset: compact | paper | smoke
    epochs: int | None = None  # epoch cap (None: DEFAULT_CVAE_EPOCHS[preset])
    alpha: float = 0.1  # KL weight of the ELBO
    latent_dim: int | None = None  # n (None: the preset's)
    label_embedding: str | None = None  # layerwise | input (None: the preset's, layerwise)
    device: str | None = None  # cpu | cuda (None: cuda if available)
    batch_size: int = 128  # global batch (split over processes under torchrun)
    lr: float = 1e-4
    workers: int = 0  # DataLoader worker processes
    bf16: bool = False  # bfloat16 autocast
    augment: bool = True  # augment training inputs (cvampose.data.augment)
    resume: bool = False
    lr_schedule: str = "plateau"  # plateau: ReduceLROnPlateau (published) | cosine: decay to min_lr by the epoch cap
    patience: int = 50  # ReduceLROnPlateau patience
    early_stop: int = 50  # early-stop window once lr is at its minimum
    min_lr: float = 1e-6
    bootstrap: float = 0.25  # training reconstruction keeps the largest fraction of pixel errors
    grad_clip: float | None = None  # global gradient-norm clip (None: off, as published)
    pose_weight: float = 0.0  # weight of the pose heads' loss on mu during CVAE training (0: published two-stage)
    jitter_shift: float = 0.0  # std of the training box's centre shift, fraction of its side (needs --context crops)
    jitter_scale: float = 0.0  # std of the log of the training box's side scale (needs --context crops)
    seed: int = 0
    threads: int | None = None  # torch CPU threads (None: torch's default)
    quiet: bool = False

    def resolved_epochs(self) -> int:
        return int(self.epochs if self.epochs is not None else DEFAULT_CVAE_EPOCHS.get(self.preset, 30))

    def validate(self) -> None:
        """Refuse, before anything is written, a setting outside its range (CvamInputError naming the flag)."""
        from cvampose import checks

        for name, low in (("epochs", 1), ("latent_dim", 1), ("threads", 1)):
            checks.integer(getattr(self, name), _flag(name), low=low, allow_none=True)
        for name, low in (("batch_size", 1), ("workers", 0), ("patience", 0), ("early_stop", 1), ("seed", 0)):
            checks.integer(getattr(self, name), _flag(name), low=low)
        checks.finite_number(self.lr, "--lr", low=0, low_open=True)
        checks.finite_number(self.min_lr, "--min-lr", low=0)
        checks.finite_number(self.alpha, "--alpha", low=0)
        checks.finite_number(self.bootstrap, "--bootstrap", low=0, low_open=True, high=1)
        checks.finite_number(self.grad_clip, "--grad-clip", low=0, low_open=True, allow_none=True)
        checks.finite_number(self.pose_weight, "--pose-weight", low=0)
        checks.finite_number(self.jitter_shift, "--jitter-shift", low=0)
        checks.finite_number(self.jitter_scale, "--jitter-scale", low=0)
        checks.device_name(self.device)
        _choice(self.preset, "--preset", ("compact", "paper", "smoke"))
        _choice(self.lr_schedule, "--lr-schedule", ("plateau", "cosine"))
        if self.label_embedding is not None:
            _choice(self.label_embedding, "--label-embedding", ("layerwise", "input"))


@dataclass
class HeadsTrainSettings:
    """Everything ``cvampose train heads`` uses. The paper trains the published widths full batch with
    lr 3e-3, patience 500, early stop 1000 (``--batch-size 0 --rotation-hidden 128,64,32,16
    --translation-hidden 128,64,32,16,8,4 --epochs 2000``); on the demo's 16k crops and CPU budget,
    minibatches of 1024 and 4x wider heads reach a much lower validation error (README, "Demo diagnosis")."""

    run: str = ""
    no_labels: bool = False
    epochs: int = DEFAULT_HEADS_EPOCHS
    batch_size: int = 1024  # rows per step; 0 = the whole training set in one step (published)
    rotation_hidden: str = "512,256,128,64"  # hidden widths of the rotation head (published: 128,64,32,16)
    translation_hidden: str = "512,256,128,64,32,16"  # centre and distance heads (published: 128,64,32,16,8,4)
    coding: str = "normalized"  # normalized | paper
    rotation_loss: str = "symmetric"  # symmetric | l1 (published)
    rotation_frame: str = "allocentric"  # allocentric | camera (published)
    latent_sampling: str = "posterior"  # posterior (train on z ~ q(z|x)) | mean (published: mu)
    out_name: str = "heads"
    device: str | None = None
    lr: float = 3e-3
    patience: int | None = None  # ReduceLROnPlateau patience, epochs (None: 500 full batch, 20 with minibatches)
    early_stop: int | None = None  # early stop once lr is minimal (None: 1000 full batch, 40 with minibatches)
    min_lr: float = 1e-6
    seed: int = 0
    threads: int | None = None  # torch CPU threads (default: torch's)
    quiet: bool = False

    def validate(self) -> None:
        """Refuse, before anything is written, a setting outside its range (CvamInputError naming the flag)."""
        from cvampose import checks

        checks.integer(self.epochs, "--epochs", low=1)
        checks.integer(self.batch_size, "--batch-size", low=0)
        checks.integer(self.seed, "--seed", low=0)
        for name, low in (("patience", 0), ("early_stop", 1), ("threads", 1)):
            checks.integer(getattr(self, name), _flag(name), low=low, allow_none=True)
        checks.finite_number(self.lr, "--lr", low=0, low_open=True)
        checks.finite_number(self.min_lr, "--min-lr", low=0)
        checks.device_name(self.device)
        _choice(self.coding, "--coding", ("normalized", "paper"))
        _choice(self.rotation_loss, "--rotation-loss", ("symmetric", "l1"))
        _choice(self.rotation_frame, "--rotation-frame", ("allocentric", "camera"))
        _choice(self.latent_sampling, "--latent-sampling", ("posterior", "mean"))


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _choice(value: Any, flag: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise CvamInputError(None, flag, f"must be one of {', '.join(choices)}, got {value!r}")


# Settings a resumed run may change: how it runs, not what it computes.
RESUMABLE_CHANGES = ("out", "epochs", "resume", "quiet", "workers", "threads", "device", "world_size")


def check_resume(saved: Mapping[str, Any], settings: Any, path: Path) -> None:
    """Refuse ``--resume`` with a setting (lr, seed, store, augment, ...) that differs from the saved run's."""
    for f in fields(settings):
        if f.name in RESUMABLE_CHANGES or f.name not in saved:
            continue
        now, before = getattr(settings, f.name), saved[f.name]
        if f.name == "store" and now and before:
            same = Path(now).resolve() == Path(before).resolve()
        else:
            same = now == before
        if not same:
            raise CvamInputError(path, f"train.{f.name}", f"the run was started with {before!r}, --resume asks for "
                                 f"{now!r}; resume with the same settings or start a new run in another --out")


def _coerce(name: str, value: Any, example: Any, path: Any) -> Any:
    """Check/convert a config-file value to the type of the setting (bool/int/float/str)."""
    if value is None:
        return None
    t = type(example)
    if example is None:
        return value
    if t is bool:
        if isinstance(value, bool):
            return value
        raise CvamInputError(path, name, f"must be true or false, got {value!r}")
    if t is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise CvamInputError(path, name, f"must be an integer, got {value!r}")
        return value
    if t is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise CvamInputError(path, name, f"must be a number, got {value!r}")
        return float(value)
    if t is str and not isinstance(value, str):
        raise CvamInputError(path, name, f"must be a string, got {value!r}")
    return value


_TYPE_EXAMPLES = {"epochs": 1, "latent_dim": 1, "label_embedding": "", "device": "", "threads": 1, "patience": 1,
                  "early_stop": 1}


def read_config_file(path: str | Path, cls: type) -> dict[str, Any]:
    """Settings from a JSON file whose keys are flag names; unknown keys and bad types are CvamInputErrors."""
    path = Path(path)
    obj = read_json(path)
    known = {f.name: f for f in fields(cls)}
    out: dict[str, Any] = {}
    for key, value in obj.items():
        name = str(key).lstrip("-").replace("-", "_")
        if name not in known or name in ("resume", "config"):
            raise CvamInputError(path, key, f"unknown setting (known: {', '.join(sorted(known))})")
        default = known[name].default
        example = _TYPE_EXAMPLES.get(name, default)
        out[name] = _coerce(key, value, example, path)
    return out


def merge_settings(cls: type, explicit: Mapping[str, Any], config_file: str | Path | None = None,
                   base: Mapping[str, Any] | None = None):
    """``cls`` filled from defaults < ``base`` (e.g. a resumed run's settings) < config file < explicit flags.

    ``explicit`` holds only the flags the user typed (argparse defaults of None are dropped).
    """
    values: dict[str, Any] = {}
    known = {f.name for f in fields(cls)}
    if base:
        values.update({k: v for k, v in base.items() if k in known})
    if config_file is not None:
        values.update(read_config_file(config_file, cls))
    values.update({k: v for k, v in explicit.items() if v is not None and k in known})
    return cls(**values)


def settings_dict(settings: Any) -> dict[str, Any]:
    """Settings as a JSON-able dict."""
    return dataclasses.asdict(settings)
