"""``cvampose train cvae``: the label-embedded CVAE on a crop store, paper schedule (DESIGN.md 3, 6).

With the dataclass defaults (the ``paper`` recipe; the command line's default recipe is ``cpu``): lr 1e-4,
batch 128, AdamW, ReduceLROnPlateau (patience 50, factor 0.2, min lr 1e-6), early stop 50; training loss bootstrapped (largest 1/4 of per-pixel squared errors),
validation loss the reconstruction sum; alpha 0.1. Works on CPU, CUDA (bf16 autocast, pinned memory, workers, non-blocking copies) and under
``torchrun`` (DDP; see :mod:`cvampose.train.distributed`). After training, the best model's latents of
every store split are written to ``RUN/latents/``.
"""

from __future__ import annotations

import logging
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from cvampose.checks import integer
from cvampose.data.augment import Augment
from cvampose.data.jitter import BoxJitter
from cvampose.data.loader import CropDataset, collate_batch
from cvampose.data.store import CropStore, manifest_fingerprints
from cvampose.devices import resolve_device
from cvampose.errors import CvamInputError
from cvampose.fileio import holds_run_lock, write_json
from cvampose.models import elbo_loss
from cvampose.models.cvae import Cvae
from cvampose.models.presets import CvaeConfig, preset_config
from cvampose.run.folder import Run
from cvampose.settings import settings_dict
from cvampose.threads import configure_threads
from cvampose.train.common import rotation_symmetries
from cvampose.train.config import CvaeTrainSettings
from cvampose.train.distributed import DistContext, barrier, init_distributed, shutdown, wrap_ddp
from cvampose.train.fit import FitConfig, epoch_generator, fit, seed_everything
from cvampose.train.latents import extract_latents
from cvampose.train.pose_aware import PoseAwareCvae, PoseTargets, pose_heads_record, pose_terms
from cvampose.workers import loader_worker_options

log = logging.getLogger(__name__)


def _training_device(device: str | torch.device | None, ctx: DistContext) -> torch.device:
    """The device of this process: ``device`` (:func:`cvampose.devices.resolve_device`); plain ``cuda`` is
    ``cuda:LOCAL_RANK`` (under torchrun, else ``cuda:0``)."""
    if device.type == "cuda" and device.index is None:
        return torch.device("cuda", ctx.local_rank)
    return device


def open_store(store_root: str | Path):
    """(train CropStore, val CropStore, manifest path) of a store root, with clear errors."""
    root = Path(store_root)
    if not root.is_dir():
        raise CvamInputError(root, None, "no such crop store folder (run `cvampose preprocess` first)")
    for split in ("train", "val"):
        if not (root / split).is_dir():
            raise CvamInputError(root / split, None, "missing split: a training store needs train/ and val/")
    train, val = CropStore(root / "train"), CropStore(root / "val")
    if train.targets is None or val.targets is None:
        raise CvamInputError(root, "targets.npy", "train/val splits need clean targets")
    if list(train.objects) != list(val.objects):
        raise CvamInputError(root / "val" / "manifest.json", "objects",
                             f"{val.objects} differ from train's {train.objects}")
    if len(train) == 0 or len(val) == 0:
        raise CvamInputError(root, None, f"empty split (train {len(train)}, val {len(val)} crops)")
    if (root / "test" / "manifest.json").is_file():  # latents of the test split come after the whole training
        test = CropStore(root / "test")
        if list(test.objects) != list(train.objects) or test.size != train.size:
            raise CvamInputError(root / "test" / "manifest.json", "objects",
                                 f"{test.objects} at {test.size} px differ from train's {train.objects} at "
                                 f"{train.size} px; rerun `cvampose preprocess --split test --overwrite` into this "
                                 "store (it takes the train split's objects)")
    return train, val


def cvae_config_for(settings: CvaeTrainSettings, num_labels: int):
    """The CvaeConfig of the settings' preset with the latent size / label embedding overrides."""
    overrides = {k: v for k, v in (("latent_dim", settings.latent_dim), ("label_embedding", settings.label_embedding))
                 if v is not None}
    try:
        return preset_config(settings.preset, num_labels, **overrides)
    except ValueError as exc:
        field, _, problem = str(exc).partition(": ")
        raise CvamInputError(None, field.replace("_", "-"), problem or str(exc)) from None


def make_augment(enabled: bool, target_view: str | None = None):
    """The data package's default training augmentation (:class:`cvampose.data.augment.Augment`), or None.

    With pixel-aligned (``crop``) targets the box shift is off: it moves the input but not the target."""
    if not enabled:
        return None

    return Augment(p_shift=0.0) if target_view == "crop" else Augment()


def _crop_loader(dataset, indices_sampler, batch_size: int, workers: int, pin: bool):
    batches = torch.utils.data.BatchSampler(indices_sampler, batch_size=batch_size, drop_last=False)
    return torch.utils.data.DataLoader(dataset, sampler=batches, batch_size=None, collate_fn=collate_batch,
                                       pin_memory=pin, **loader_worker_options(workers))


def pose_setup(settings: CvaeTrainSettings, store: Path, train_store, cvae, num_labels: int) -> dict[str, Any]:
    """The pose-aware training's parts (:mod:`cvampose.train.pose_aware`): the wrapped model, the batch
    target coder, the symmetries and the record for ``RUN/config.json``."""
    targets = PoseTargets.fitted_on(train_store.meta)
    syms, _ = rotation_symmetries(store, list(train_store.objects))
    model = PoseAwareCvae(cvae, num_labels, rotation=settings.pose_rotation)
    return {"model": model, "targets": targets, "syms": syms,
            "record": pose_heads_record(model, settings.pose_weight, targets.coding)}


def _box_jitter(settings: CvaeTrainSettings):
    """The training box jitter of the settings (:class:`cvampose.data.jitter.BoxJitter`), or None when off."""
    for name in ("jitter_shift", "jitter_scale"):
        v = getattr(settings, name)
        if not (isinstance(v, (int, float)) and 0 <= v <= 1):
            raise CvamInputError(None, name.replace("_", "-"), f"must be a number in 0..1, got {v!r}")
    jitter = BoxJitter(float(settings.jitter_shift), float(settings.jitter_scale))
    return jitter if jitter.enabled else None


def with_pose_targets(batches, pose: dict[str, Any] | None):
    """The loader's batches, with the pose heads' inputs and targets added when pose-aware."""
    if pose is None:
        return batches
    return (pose["targets"](b) for b in batches)


def cvae_loss(alpha: float, bootstrap: float | None, pose: dict[str, Any] | None, weight: float):
    """The loss ``fn(net, batch)``: the ELBO (``bootstrap`` None = the plain sum), plus ``weight`` × the
    pose heads' terms when pose-aware (:func:`cvampose.train.pose_aware.pose_terms`; then also reporting deg,
    px and mm)."""
    if pose is None:
        def loss(m, batch):
            recon, mu, logvar = m(batch["image"], batch["label"])
            return elbo_loss(recon, batch["target"], mu, logvar, alpha=alpha, bootstrap=bootstrap)
        return loss

    coding, syms, rotation_head = pose["targets"].coding, pose["syms"], pose["model"].pose.rotation

    def pose_loss(m, batch):
        recon, mu, logvar, out = m(batch["image"], batch["label"], batch["feat"])
        terms = elbo_loss(recon, batch["target"], mu, logvar, alpha=alpha, bootstrap=bootstrap)
        extra = pose_terms(out, batch, coding, syms, rotation_head)
        return {**terms, **extra, "loss": terms["loss"] + weight * extra["pose"]}
    return pose_loss


def _check_crop_size(settings: CvaeTrainSettings, store: Path, train_store, cfg) -> None:
    if train_store.size != cfg.input_size:
        raise CvamInputError(
            store / "train" / "manifest.json", "size",
            f"crops are {train_store.size} px but preset {settings.preset!r} takes {cfg.input_size} px; "
            f"rerun `cvampose preprocess --size {cfg.input_size}` or choose another --preset")


def _prepare_run_folder(resume: bool, run: Run, cfg, is_main: bool) -> None:
    """On --resume, check the saved network is the requested one; else clear an earlier training."""
    if resume and run.config_path.is_file():
        saved = run.config.values
        try:
            saved_cfg = CvaeConfig.from_dict(saved["cvae"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CvamInputError(run.config_path, "cvae", f"not a readable CVAE config ({exc})") from None
        if saved_cfg != cfg:
            raise CvamInputError(run.config_path, "cvae",
                                 "the saved network differs from the requested one; resume with the same preset/flags")
    elif is_main and run.cvae_files.state.is_file() and not resume:
        log.warning("%s holds an earlier training; starting afresh (use --resume to continue)",
                    run.folder)
        for path in run.cvae_files.restart_order():
            path.unlink(missing_ok=True)


def _run_config(settings: CvaeTrainSettings, store: Path, train_store, cfg, recipe: dict | None,
                run_time: dict[str, Any]) -> dict:
    """What ``RUN/config.json`` records: the store, the network, every training setting and, beside them
    under ``train``, what the run ran with (``run_time``: world size, threads, device, loader workers)."""
    return {
        "store": str(store.resolve()),
        "objects": list(train_store.objects),
        "crop_size": int(train_store.size),
        "border": train_store.manifest.get("border", "pad"),
        "store_manifests": manifest_fingerprints(store),  # a store rebuilt since is refused by Run.load_latents
        "cvae": cfg.to_dict(),
        "recipe": recipe,
        "train": settings_dict(settings) | {"epochs": settings.resolved_epochs(),
                                            "bf16": settings.resolved_bf16(run_time["device"])} | run_time,
    }


def _batch_fns(settings: CvaeTrainSettings, train_store, val_store, augment, pose, ctx: DistContext, pin: bool,
               loader_workers: int):
    """(train_batches(epoch), val_batches(epoch)) for :func:`cvampose.train.fit.fit`."""
    per_rank_batch = max(1, settings.batch_size // ctx.world_size)
    val_ds = CropDataset(val_store, augment=None)
    val_idx = list(range(ctx.rank, len(val_ds), ctx.world_size))
    jitter = _box_jitter(settings)

    def train_batches(epoch: int):
        ds = CropDataset(train_store, augment=augment, seed=settings.seed * 100_003 + epoch, jitter=jitter)
        if ctx.enabled:
            sampler = torch.utils.data.DistributedSampler(ds, num_replicas=ctx.world_size, rank=ctx.rank,
                                                          shuffle=True, seed=settings.seed, drop_last=False)
            sampler.set_epoch(epoch)
        else:
            sampler = torch.utils.data.RandomSampler(ds, generator=epoch_generator(settings.seed, epoch))
        return with_pose_targets(_crop_loader(ds, sampler, per_rank_batch, loader_workers, pin), pose)

    def val_batches(epoch: int):
        return with_pose_targets(_crop_loader(val_ds, val_idx, max(per_rank_batch, 64), loader_workers, pin), pose)

    return train_batches, val_batches


def _fit_config(settings: CvaeTrainSettings, device_type: str) -> FitConfig:
    return FitConfig(lr=settings.lr, max_epochs=settings.resolved_epochs(), patience=settings.patience,
                     early_stop=settings.early_stop, min_lr=settings.min_lr, seed=settings.seed,
                     bf16=settings.resolved_bf16(device_type), grad_clip=settings.grad_clip,
                     schedule=settings.lr_schedule)


@holds_run_lock("train cvae", "out", store_arg="store")  # one writer per run; the store is not rebuilt meanwhile
def train_cvae(settings: CvaeTrainSettings, store: str | Path, out: str | Path, *, resume: bool = False,
               device: str | torch.device | None = None, threads: int | None = None, loader_workers: int = 0,
               progress: bool = True, recipe: dict | None = None) -> dict[str, Any]:
    """Train (or, with ``resume``, continue) a CVAE on the crop store ``store`` into the run folder ``out``
    as ``settings`` say; returns a summary dict (also ``RUN/cvae/summary.json``).

    ``device``: cpu, cuda, cuda:N or None (cuda if available; :func:`cvampose.devices.resolve_device`);
    ``threads``: torch CPU threads (None: as they are); ``loader_workers``: DataLoader worker processes.
    Under torchrun every rank calls this; only rank 0 writes files. The trained (best) model is returned
    under ``"model"`` (not JSON-saved). ``recipe`` (``{"name", "version"}`` of the recipe the settings were
    resolved under; None for a library call that built them itself) is recorded in ``RUN/config.json``.
    The validation loss is the reconstruction sum (``val_criterion="recon"``, published) or the ELBO.
    """
    settings.validate()
    integer(loader_workers, "--loader-workers", low=0)
    requested = resolve_device(device)
    device_type = requested.type
    if threads is not None:
        configure_threads(threads, opencv=False)
    ctx = init_distributed(device_type)
    try:
        device = _training_device(requested, ctx)
        run, store = Run(out), Path(store)
        train_store, val_store = open_store(store)
        cfg = cvae_config_for(settings, len(train_store.objects))
        _check_crop_size(settings, store, train_store, cfg)
        _prepare_run_folder(resume, run, cfg, ctx.is_main)
        run_time = {"world_size": ctx.world_size, "threads": torch.get_num_threads(), "device": device_type,
                    "loader_workers": int(loader_workers)}
        run_config = _run_config(settings, store, train_store, cfg, recipe, run_time)
        augment = make_augment(settings.augment, train_store.manifest.get("target_view"))
        if augment is not None:
            run_config["augment"] = asdict(augment.config)

        seed_everything(settings.seed)
        model = Cvae(cfg).to(device)
        pose = pose_setup(settings, store, train_store, model, len(train_store.objects)) if settings.pose_weight > 0 else None
        if pose is not None:
            model = pose["model"].to(device)
            run_config["pose_heads"] = pose["record"]
        if ctx.is_main:
            run.write_config(run_config)
        net = wrap_ddp(model, ctx)
        train_batches, val_batches = _batch_fns(settings, train_store, val_store, augment, pose, ctx,
                                                pin=device.type == "cuda", loader_workers=int(loader_workers))
        alpha = float(settings.alpha)
        train_loss = cvae_loss(alpha, float(settings.bootstrap), pose, settings.pose_weight)
        val_alpha = alpha if settings.val_criterion == "elbo" else 0.0
        val_loss = cvae_loss(val_alpha, None, pose, settings.pose_weight)
        fit_cfg = _fit_config(settings, device_type)
        show = progress
        result = fit(model, train_batches, val_batches, train_loss, val_loss, fit_cfg, run.cvae_dir,
                     device=device, net=net, dist=ctx, resume=resume, progress=show, desc="cvae",
                     train_size=len(train_store) // ctx.world_size)
        counts: dict[str, int] = {}
        if ctx.is_main:
            counts = extract_latents(model, store, run, device=device, progress=show)
        barrier(ctx)
        summary = {
            "epochs": result.epochs, "best_epoch": result.best_epoch, "best_val_loss": result.best_val,
            "stop_reason": result.stop_reason, "latents": counts, "world_size": ctx.world_size,
            "train_crops": len(train_store), "val_crops": len(val_store),
            "last": result.history[-1] if result.history else None,
        }
        if ctx.is_main:
            write_json(run.cvae_summary_path, summary)
        summary["model"] = model.cvae if pose is not None else model
        summary["fit_config"] = asdict(fit_cfg)
        return summary
    finally:
        shutdown(ctx)
