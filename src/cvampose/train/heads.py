"""``cvampose train heads``: the rotation, centre and distance MLPs on a run's latents (DESIGN.md 5, 6).

Inputs are the CVAE codes (``RUN/latents/{train,val}.safetensors``; validated and predicted from ``mu``;
trained on ``mu`` as published, or with ``latent_sampling="posterior"`` on one draw z = mu + sigma·eps per
row and epoch, :func:`posterior_sample`), the one-hot label and the crop boxes coded by
:class:`cvampose.models.coding.HeadCoding` (fitted on the training rows). Each head is trained on its own
with lr 3e-3, ReduceLROnPlateau and an epoch cap, validated on the val latents. The defaults (recipe
``paper``) are the published heads trained full batch (patience 500, early stop 1000); the ``cpu`` recipe
takes 4x wider heads on shuffled minibatches of 1024 (patience 20, early stop 40), which on the demo data
reached a lower validation error in a quarter of the time (README, "Demo diagnosis"). Losses:

- rotation: L1 between ``rot6d_to_rotmat(head(mu, y))`` and the GT rotation matrix (mean over entries),
  as published (``l1``) or to the closest symmetric equivalent of the GT (``symmetric``);
- centre, distance: L1 on the HeadCoding targets.

The rotation target is R_m2c as published (``camera``) or allocentric (relative to the viewing ray through
the crop's box centre), which is what the crop's pixels determine (:mod:`cvampose.models.view_ray`).

Writes ``RUN/<out-name>/model.safetensors`` (the three best heads), ``config.json`` (HeadsConfig +
HeadCoding + settings + per-head results), ``metrics.csv`` (one row per head and epoch, column ``head``)
and per-head folders ``rotation/``, ``centre/``, ``distance/`` with their own checkpoints.
"""

from __future__ import annotations

import logging
import re
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cvampose.errors import CvamInputError
from cvampose.fileio import read_json, write_json
from cvampose.settings import settings_dict
from cvampose.train.checkpoint import check_run_values, file_sha1, save_module
from cvampose.train.config import HeadsTrainSettings
from cvampose.train.fit import FitConfig, fit, seed_everything, write_metrics_csv
from cvampose.train.latents import load_latents

HEAD_NAMES = ("rotation", "centre", "distance")
log = logging.getLogger(__name__)


def rotation_symmetries(store_root: Path, objects: list[int], step_deg: float = 10.0) -> tuple[list[torch.Tensor], str]:
    """Per label the (S_l, 3, 3) symmetry rotations (identity first) from the store's source dataset's
    models_info, and a note. Continuous symmetries are sampled every ``step_deg``. Without models_info
    (e.g. a moved dataset) every object gets the identity only: the published plain L1."""
    from cvampose.bop import layout
    from cvampose.bop.files import read_models_info
    from cvampose.bop.symmetries import symmetry_transforms

    eye = [torch.eye(3)[None] for _ in objects]
    try:
        source = read_json(store_root / "train" / "manifest.json").get("source", {})
        root = Path(source["dataset"])
    except (CvamInputError, KeyError, TypeError):
        return eye, "no source dataset in the store manifest: no symmetries known"
    info_path = layout.find_models_info(root)
    if info_path is None:
        return eye, f"{root}: no models_info.json: no symmetries known"
    infos = read_models_info(info_path)
    per = [torch.from_numpy(symmetry_transforms(infos[o], np.radians(step_deg) / 2)[0]).float()
           if o in infos else torch.eye(3)[None] for o in objects]
    n_sym = sum(len(r) > 1 for r in per)
    return per, f"symmetry-aware rotation loss and angles ({n_sym} symmetric objects, from {info_path})"


def _run_store_root(run: Path, cfg: dict) -> Path:
    store = cfg.get("store")
    if not store:
        raise CvamInputError(run / "config.json", "store", "missing key in run config")
    store = Path(store)
    if not store.is_absolute():
        store = (run / store).resolve()
    return store


def gt_pose_rows(R: np.ndarray, t: np.ndarray, centre: np.ndarray, bbox: np.ndarray, label: np.ndarray) -> np.ndarray:
    """(N,) bool: the store rows the heads (and the pose-aware CVAE) can learn from: a finite GT rotation,
    translation, projected centre and box, and a known object."""
    return (np.isfinite(R).all((1, 2)) & np.isfinite(t).all(1) & np.isfinite(centre).all(1)
            & np.isfinite(bbox).all(1) & (label >= 0))


def _split_tensors(run: Path, store_root: Path, split: str, coding, num_labels: int, device) -> dict[str, torch.Tensor]:
    """Everything the heads need for one split, as device tensors (rows with a full GT only)."""
    from cvampose.data.store import CropStore

    lat = load_latents(run, split)
    meta = CropStore(store_root / split).meta
    idx = lat["index"].long().numpy()
    if idx.size and (idx.min() < 0 or idx.max() >= len(meta["label"])):
        raise CvamInputError(run / "latents" / f"{split}.safetensors", "index",
                             f"points outside the store split ({len(meta['label'])} rows)")
    bbox, K = meta["bbox"][idx].astype(np.float64), meta["K"][idx].astype(np.float64)
    R, t, centre = meta["R"][idx].astype(np.float64), meta["t"][idx].astype(np.float64), meta["centre"][idx].astype(np.float64)
    label = meta["label"][idx].astype(np.int64)
    ok = gt_pose_rows(R, t, centre, bbox, label)
    if not ok.any():
        raise CvamInputError(store_root / split, "meta.npz", "no crop with a ground-truth pose")
    mu = lat["mu"].float()[torch.from_numpy(ok)]
    logvar = lat["logvar"].float()[torch.from_numpy(ok)] if "logvar" in lat else torch.full_like(mu, -30.0)
    feat, dfeat = coding.encode_inputs(bbox[ok], K[ok])
    ct, dt = coding.encode_targets(bbox[ok], K[ok], centre[ok], t[ok])
    f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32, device=device)  # noqa: E731
    return {
        "mu": mu.to(device),
        "sigma": torch.exp(0.5 * logvar).to(device),
        "y": torch.nn.functional.one_hot(torch.from_numpy(label[ok]), num_labels).float().to(device),
        "feat": f32(feat), "dfeat": f32(dfeat), "centre_t": f32(ct), "dist_t": f32(dt),
        "R": f32(coding.encode_rotation(R[ok], bbox[ok], K[ok])), "bbox": f32(bbox[ok]), "K": f32(K[ok]), "centre_px": f32(centre[ok]), "t": f32(t[ok]),
    }, (bbox[ok], K[ok], centre[ok], t[ok])


def posterior_sample(batch: dict[str, torch.Tensor], epoch: int, seed: int) -> dict[str, torch.Tensor]:
    """The batch with ``mu`` replaced by one draw z = mu + sigma * eps of the CVAE posterior q(z|x) per row
    (eps seeded by seed and epoch, so a rerun draws the same). Training the heads on draws of the code the
    decoder was trained on, and predicting from mu, is augmentation by the CVAE's own uncertainty: on the demo
    data it cut the rotation head's validation error far more than weight decay or width did."""
    g = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(epoch))
    eps = torch.randn(batch["mu"].shape, generator=g).to(batch["mu"].device)
    return {**batch, "mu": batch["mu"] + batch["sigma"] * eps}


def minibatches(batch: dict[str, torch.Tensor], batch_size: int, epoch: int, seed: int) -> list[dict[str, torch.Tensor]]:
    """``batch`` cut into shuffled minibatches of ``batch_size`` rows (the permutation seeded by seed and
    epoch); ``batch_size`` 0, or one at least the row count, gives the whole batch in one step."""
    n = int(batch["mu"].shape[0])
    if batch_size <= 0 or batch_size >= n:
        return [batch]
    g = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(epoch) + 7)
    order = torch.randperm(n, generator=g).to(batch["mu"].device)
    return [{k: v[order[i:i + batch_size]] for k, v in batch.items()} for i in range(0, n, batch_size)]


def parse_widths(text: str, flag: str) -> tuple[int, ...]:
    """'512,256,128' → (512, 256, 128); anything else is a CvamInputError naming the flag."""
    try:
        widths = tuple(int(w) for w in str(text).split(","))
    except ValueError:
        widths = ()
    if not widths or min(widths) < 1:
        raise CvamInputError(None, flag, f"must be comma-separated positive integers, got {text!r}")
    return widths


def _losses(coding, syms: list[torch.Tensor], symmetric_loss: bool):
    """Per-head loss functions ``fn(head_module, batch) -> dict(loss, metric)``. ``syms[l]`` (S_l, 3, 3): the
    rotation angle metric (and, with ``symmetric_loss``, the loss) takes the closest symmetric equivalent of
    the GT, so the plain-L1 and symmetric variants report comparable angles."""
    from cvampose.models.losses import symmetric_rotation_deg, symmetric_rotation_l1
    from cvampose.models.rotation import rot6d_to_rotmat

    def rotation(m, b):
        R = rot6d_to_rotmat(m(b["mu"], b["y"]).float())
        label = b["y"].argmax(dim=1)
        with torch.no_grad():
            deg = symmetric_rotation_deg(R, b["R"], label, syms)
        loss = symmetric_rotation_l1(R, b["R"], label, syms).mean() if symmetric_loss else (R - b["R"]).abs().mean()
        return {"loss": loss, "deg": deg.mean()}

    def centre(m, b):
        out = m(b["mu"], b["feat"], b["y"]).float()
        loss = (out - b["centre_t"]).abs().mean()
        c_px, _ = coding.decode_outputs(b["bbox"], b["K"], out.detach(), b["dist_t"])
        return {"loss": loss, "px": (c_px - b["centre_px"]).norm(dim=-1).mean()}

    def distance(m, b):
        out = m(b["mu"], b["dfeat"], b["y"]).float()
        loss = (out - b["dist_t"]).abs().mean()
        _, t = coding.decode_outputs(b["bbox"], b["K"], b["centre_t"], out.detach())
        return {"loss": loss, "mm": (t[:, 2] - b["t"][:, 2]).abs().mean()}

    return {"rotation": rotation, "centre": centre, "distance": distance}


def check_settings(settings: HeadsTrainSettings) -> None:
    """CvamInputError for settings no heads training can use (before any file is read)."""
    from cvampose.models.coding import ROTATION_FRAMES

    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", settings.out_name) or settings.out_name in ("cvae", "latents"):
        raise CvamInputError(None, "out-name", f"must be a plain folder name other than cvae/latents, got {settings.out_name!r}")
    if settings.latent_sampling not in ("posterior", "mean"):
        raise CvamInputError(None, "latent-sampling", f"must be posterior or mean, got {settings.latent_sampling!r}")
    if settings.rotation_loss not in ("symmetric", "l1"):
        raise CvamInputError(None, "rotation-loss", f"must be symmetric or l1, got {settings.rotation_loss!r}")
    if settings.rotation_frame not in ROTATION_FRAMES:
        raise CvamInputError(None, "rotation-frame", f"must be one of {', '.join(ROTATION_FRAMES)}, got {settings.rotation_frame!r}")
    if settings.epochs < 1 or settings.lr <= 0:
        raise CvamInputError(None, "epochs/lr", "must be positive")
    if settings.batch_size < 0:
        raise CvamInputError(None, "batch-size", f"must be >= 0 (0 = full batch), got {settings.batch_size}")
    if settings.threads is not None and settings.threads < 1:
        raise CvamInputError(None, "threads", f"must be >= 1, got {settings.threads}")


def _read_run(run: Path) -> tuple[dict, list[int], int]:
    """(run config, objects, latent size) of a CVAE run folder."""
    if not run.is_dir():
        raise CvamInputError(run, None, "no such run folder (train the CVAE first)")
    cfg_path = run / "config.json"
    cfg = read_json(cfg_path)
    for key in ("objects", "cvae"):
        if key not in cfg:
            raise CvamInputError(cfg_path, key, "missing key in run config")
    objects, _, _ = check_run_values(cfg["objects"], cfg.get("crop_size", 1), cfg.get("border", "pad"), cfg_path)
    try:
        latent_dim = int(cfg["cvae"]["latent_dim"])
    except (KeyError, TypeError, ValueError):
        raise CvamInputError(cfg_path, "cvae.latent_dim", "missing or not an integer") from None
    return cfg, list(objects), latent_dim


def _coded_splits(run: Path, store_root: Path, settings: HeadsTrainSettings, num_labels: int, latent_dim: int,
                  device) -> tuple[Any, dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """(coding fitted on the training rows, train batch, val batch), both coded with it."""
    from cvampose.models.coding import HeadCoding

    coding = HeadCoding(mode=settings.coding, rotation=settings.rotation_frame)
    _, (bb, KK, cc, tt) = _split_tensors(run, store_root, "train", HeadCoding(mode=settings.coding), num_labels, "cpu")
    coding.fit(bb, KK, cc, tt)
    train_b, _ = _split_tensors(run, store_root, "train", coding, num_labels, device)
    val_b, _ = _split_tensors(run, store_root, "val", coding, num_labels, device)
    if train_b["mu"].shape[1] != latent_dim:
        raise CvamInputError(run / "latents" / "train.safetensors", "mu",
                             f"latent size {train_b['mu'].shape[1]} differs from the CVAE's {latent_dim}")
    return coding, train_b, val_b


def _fit_heads(heads, settings: HeadsTrainSettings, train_b, val_b, losses, out: Path, device,
               show: bool) -> tuple[dict[str, dict[str, Any]], list[dict[str, Any]]]:
    """Fit each head in turn; (per-head results, metrics rows)."""
    fit_cfg = FitConfig(lr=settings.lr, max_epochs=settings.epochs, patience=settings.resolved_patience(),
                        early_stop=settings.resolved_early_stop(), min_lr=settings.min_lr, seed=settings.seed)
    results: dict[str, dict[str, Any]] = {}
    rows: list[dict[str, Any]] = []
    # Flushing denormals keeps Adam's sqrt of near-zero second moments from crawling. On an idle 2-core CPU
    # two threads run a full-batch step 1.85x faster than one; on a crowded one, --threads 1 is faster.
    threads, denormal = torch.get_num_threads(), torch.set_flush_denormal(True)
    if device.type == "cpu" and settings.threads:
        torch.set_num_threads(settings.threads)

    def train_batches(epoch: int) -> list[dict[str, torch.Tensor]]:
        """One epoch of training batches, the same for every head: a posterior draw (or mu), shuffled."""
        drawn = posterior_sample(train_b, epoch, settings.seed) if settings.latent_sampling == "posterior" else train_b
        return minibatches(drawn, settings.batch_size, epoch, settings.seed)

    try:
        for name in HEAD_NAMES:
            t0 = time.perf_counter()
            res = fit(getattr(heads, name), train_batches, lambda e: [val_b], losses[name], losses[name], fit_cfg,
                      out / name, device=device, progress=show, desc=f"heads {name}",
                      save_every=250 if settings.batch_size == 0 else 10, epoch_bar=True, tensorboard=False)
            best_row = next(r for r in res.history if r["epoch"] == res.best_epoch)
            results[name] = {"epochs": res.epochs, "best_epoch": res.best_epoch, "best_val": res.best_val,
                             "stop_reason": res.stop_reason, "seconds": time.perf_counter() - t0,
                             **{k: v for k, v in best_row.items() if k.startswith("val_") and k != "val_loss"}}
            rows.extend({"head": name, **r} for r in res.history)
    finally:
        torch.set_num_threads(threads)
        if denormal:
            torch.set_flush_denormal(False)
    return results, rows


def train_heads(settings: HeadsTrainSettings, progress: bool = True) -> dict[str, Any]:
    """Train the three heads of a run as ``settings`` say; returns a summary (also in ``config.json``)."""
    from cvampose.models.heads import HeadsConfig, PoseHeads
    from cvampose.train.cvae import resolve_device

    t_start = time.perf_counter()
    check_settings(settings)
    rotation_hidden = parse_widths(settings.rotation_hidden, "rotation-hidden")
    translation_hidden = parse_widths(settings.translation_hidden, "translation-hidden")
    run = Path(settings.run)
    cfg, objects, latent_dim = _read_run(run)
    store_root = _run_store_root(run, cfg)
    device = resolve_device(settings.device)
    coding, train_b, val_b = _coded_splits(run, store_root, settings, len(objects), latent_dim, device)

    seed_everything(settings.seed)
    hcfg = HeadsConfig(latent_dim=latent_dim, num_labels=len(objects), use_labels=settings.labels,
                       rotation_hidden=rotation_hidden, translation_hidden=translation_hidden)
    heads = PoseHeads(hcfg).to(device)
    out = run / settings.out_name
    show = progress and not settings.quiet
    syms, sym_note = rotation_symmetries(store_root, objects)
    symmetric = settings.rotation_loss == "symmetric"
    if not symmetric:
        sym_note = "plain L1 rotation loss (as published); angles up to symmetry: " + sym_note
    if show:
        log.info("heads: %s", sym_note)
    results, rows = _fit_heads(heads, settings, train_b, val_b, _losses(coding, syms, symmetric), out, device, show)
    save_module(out / "model.safetensors", heads)
    write_metrics_csv(out / "metrics.csv", rows)
    seconds = time.perf_counter() - t_start
    write_json(out / "config.json", {
        "heads": hcfg.to_dict(), "coding": coding.to_dict(), "objects": objects,
        "cvae_sha1": file_sha1(run / "cvae" / "model.safetensors"),
        "train": settings_dict(settings), "results": results, "seconds": seconds,
        "rotation_loss": sym_note, "train_crops": int(train_b["mu"].shape[0]), "val_crops": int(val_b["mu"].shape[0]),
    })
    return {"heads": results, "seconds": seconds, "out": str(out), "model": heads, "coding": coding}
