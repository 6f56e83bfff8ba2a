"""``cvampose train heads``: the rotation, centre and distance MLPs on a run's latents (DESIGN.md 5, 6).

Inputs are the CVAE codes (``RUN/latents/{train,val}.safetensors``; validated and predicted from ``mu``;
trained on ``mu`` as published, or with ``latent_sampling="posterior"`` on one draw z = mu + sigma·eps per
row and epoch, :func:`posterior_sample`), the one-hot label and the crop boxes coded by
:class:`cvampose.models.coding.HeadCoding` (fitted on the training rows). Each head is trained on its own
with lr 3e-3, ReduceLROnPlateau (or half a cosine to the min lr at the head's cap) and an epoch cap
(:meth:`HeadsTrainSettings.epoch_cap`), validated on the val latents. The defaults (recipe ``paper``) are the
published heads trained full batch (patience 500, early stop 1000); the ``cpu`` recipe takes 4x wider heads
on shuffled minibatches of 1024 on the cosine schedule (docs/experiments/2026-12-18-heads-cosine.md). Losses:

- rotation: L1 between ``rot6d_to_rotmat(head(mu, y))`` and the GT rotation matrix (mean over entries),
  as published (``l1``) or to the closest symmetric equivalent of the GT (``symmetric``);
- centre, distance: L1 on the HeadCoding targets.

The rotation target is R_m2c as published (``camera``) or allocentric (relative to the viewing ray through
the crop's box centre), which is what the crop's pixels determine (:mod:`cvampose.models.view_ray`).

Writes ``RUN/<heads>/model.safetensors`` (``--heads NAME``, default ``heads``) (the three best heads), ``config.json`` (HeadsConfig +
HeadCoding + settings + per-head results + the val score + the rotation decoder chosen on it, :mod:`cvampose.inference.rerank`), ``metrics.csv`` (one row per head and epoch, column ``head``)
and per-head folders ``rotation/``, ``centre/``, ``distance/`` with their own checkpoints.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cvampose.baselines.lut import LutBaseline
from cvampose.data.store import CropStore
from cvampose.devices import resolve_device
from cvampose.errors import CvamInputError
from cvampose.eval.val_score import load_geometry, pose_ar
from cvampose.fileio import holds_run_lock, read_json
from cvampose.inference.rerank import RERANK_CANDIDATES, RERANK_SIMILARITY_WEIGHT, rerank_rotations
from cvampose.models.coding import HeadCoding
from cvampose.models.heads import HeadsConfig, PoseHeads, heads_poses
from cvampose.models.losses import symmetric_rotation_deg, symmetric_rotation_l1
from cvampose.models.rotation import rot6d_to_rotmat
from cvampose.models.rotation_grid import soft_label_cross_entropy, sparse_soft_labels
from cvampose.run.checkpoint import save_module
from cvampose.run.folder import Run, RunConfig, heads_name
from cvampose.settings import settings_dict
from cvampose.train.common import gt_pose_rows, rotation_symmetries
from cvampose.train.config import HeadsTrainSettings
from cvampose.train.fit import FitConfig, fit, seed_everything, write_metrics_csv

HEAD_NAMES = ("rotation", "centre", "distance")
log = logging.getLogger(__name__)


def _split_rows(run: Run, store_root: Path, split: str) -> tuple[dict[str, torch.Tensor], tuple]:
    """One split's codes (``mu``, ``logvar``) of the rows with a full GT, and those rows' raw
    (bbox, K, centre, t, R_m2c, label) arrays from the store, each read once."""
    lat = run.load_latents(split)
    meta = CropStore(store_root / split).meta
    idx = lat["index"].long().numpy()
    if idx.size and (idx.min() < 0 or idx.max() >= len(meta["label"])):
        raise CvamInputError(run.latents_path(split), "index",
                             f"points outside the store split ({len(meta['label'])} rows)")
    bbox, K = meta["bbox"][idx].astype(np.float64), meta["K"][idx].astype(np.float64)
    R, t, centre = meta["R"][idx].astype(np.float64), meta["t"][idx].astype(np.float64), meta["centre"][idx].astype(np.float64)
    label = meta["label"][idx].astype(np.int64)
    ok = gt_pose_rows(R, t, centre, bbox, label)
    if not ok.any():
        raise CvamInputError(store_root / split, "meta.npz", "no crop with a ground-truth pose")
    mu = lat["mu"].float()[torch.from_numpy(ok)]
    logvar = lat["logvar"].float()[torch.from_numpy(ok)] if "logvar" in lat else torch.full_like(mu, -30.0)
    return {"mu": mu, "logvar": logvar}, (bbox[ok], K[ok], centre[ok], t[ok], R[ok], label[ok])


def _coded_batch(codes: dict[str, torch.Tensor], raw: tuple, coding, num_labels: int, device) -> dict[str, torch.Tensor]:
    """Everything the heads need for one split's rows (:func:`_split_rows`), coded by ``coding``, as device
    tensors."""
    bbox, K, centre, t, R, label = raw
    feat, dfeat = coding.encode_inputs(bbox, K)
    ct, dt = coding.encode_targets(bbox, K, centre, t)
    f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32, device=device)  # noqa: E731
    return {
        "mu": codes["mu"].to(device),
        "sigma": torch.exp(0.5 * codes["logvar"]).to(device),
        "y": torch.nn.functional.one_hot(torch.from_numpy(label), num_labels).float().to(device),
        "feat": f32(feat), "dfeat": f32(dfeat), "centre_t": f32(ct), "dist_t": f32(dt),
        "R": f32(coding.encode_rotation(R, bbox, K)), "bbox": f32(bbox), "K": f32(K), "centre_px": f32(centre), "t": f32(t),
    }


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


def grid_targets(head, R: torch.Tensor, label: torch.Tensor, syms: list[torch.Tensor], sigma_deg: float,
                 chunk: int = 1024) -> tuple[torch.Tensor, torch.Tensor]:
    """The grid head's sparse soft labels (cells (N, k), p (N, k)) of N rows, in chunks (the (chunk, cells)
    angle blocks are the costly part; computed once per row instead of once per step)."""
    cells, probs = [], []
    with torch.no_grad():
        for s in range(0, len(R), chunk):
            c, p = sparse_soft_labels(head.grid_quats, R[s:s + chunk], label[s:s + chunk], syms, math.radians(sigma_deg))
            cells.append(c)
            probs.append(p.float())
    return torch.cat(cells), torch.cat(probs)


def add_grid_targets(batch: dict[str, torch.Tensor], head, syms: list[torch.Tensor], sigma_deg: float) -> None:
    """Put the grid head's soft labels into ``batch`` (``grid_cells``, ``grid_p``), row by row, so that
    shuffled minibatches and posterior draws carry them along."""
    batch["grid_cells"], batch["grid_p"] = grid_targets(head, batch["R"], batch["y"].argmax(dim=1), syms, sigma_deg)


WTA_EPSILON = 0.05  # share of the hypotheses loss spread over the hypotheses that are not the closest
CONFIDENCE_WEIGHT = 0.1  # weight of the confidence head's cross-entropy in the hypotheses loss


def rotation_loss_fn(head, syms: list[torch.Tensor], symmetric_loss: bool, grid_sigma_deg: float = 20.0):
    """The rotation head's ``fn(module, batch) -> dict(loss, deg)`` for its kind (``head.kind``; None: regress).

    - regress: L1 between matrices, to the GT (published) or its closest symmetric equivalent;
    - grid: cross-entropy against soft labels exp(−θ²/2σ²) over the grid cells, θ up to symmetry;
    - hypotheses: relaxed winner-takes-all: the hypothesis closest to the GT (symmetric L1) gets 1 − ε of
      the loss, the others share ε, and a confidence logit per hypothesis learns by cross-entropy which one
      is closest.
    ``deg`` is the angle of the one rotation the head chooses (``head.r6``) to the closest equivalent.
    """

    kind = getattr(head, "kind", "regress")

    def angle(raw, b, label):
        with torch.no_grad():
            return symmetric_rotation_deg(rot6d_to_rotmat(head.r6(raw.detach()).float()), b["R"], label, syms)

    def regress(m, b):
        R = rot6d_to_rotmat(m(b["mu"], b["y"]).float())
        label = b["y"].argmax(dim=1)
        with torch.no_grad():
            deg = symmetric_rotation_deg(R, b["R"], label, syms)
        loss = symmetric_rotation_l1(R, b["R"], label, syms).mean() if symmetric_loss else (R - b["R"]).abs().mean()
        return {"loss": loss, "deg": deg.mean()}

    def grid(m, b):
        raw = m(b["mu"], b["y"]).float()
        label = b["y"].argmax(dim=1)
        if "grid_cells" in b:  # precomputed once per row (grid_targets): the targets do not change
            cells, p = b["grid_cells"], b["grid_p"]
        else:
            cells, p = grid_targets(head, b["R"], label, syms, grid_sigma_deg)
        loss = soft_label_cross_entropy(raw, cells, p).mean()
        if torch.is_grad_enabled():  # a training step: the arg-max refinement is only for validation
            return {"loss": loss}
        deg = angle(raw, b, label)
        return {"loss": loss, "deg": deg.mean(), "recall": rotation_recall(deg)}

    def hypotheses(m, b):
        raw = m(b["mu"], b["y"]).float()
        label = b["y"].argmax(dim=1)
        hyps, conf = head.split_hypotheses(raw)
        k = hyps.shape[1]
        Rk = rot6d_to_rotmat(hyps)  # (B, K, 3, 3)
        per = torch.stack([symmetric_rotation_l1(Rk[:, j], b["R"], label, syms) for j in range(k)], dim=1)
        best = per.detach().argmin(dim=1)
        w = torch.full_like(per, WTA_EPSILON / max(1, k - 1) if k > 1 else 0.0)
        w.scatter_(1, best[:, None], 1.0 - WTA_EPSILON if k > 1 else 1.0)
        loss = (w * per).sum(dim=1).mean() + CONFIDENCE_WEIGHT * torch.nn.functional.cross_entropy(conf, best)
        deg = angle(raw, b, label)
        return {"loss": loss, "deg": deg.mean(), "recall": rotation_recall(deg)}

    return {"regress": regress, "grid": grid, "hypotheses": hypotheses}[kind]


def _losses(coding, syms: list[torch.Tensor], symmetric_loss: bool, rotation_head=None, grid_sigma_deg: float = 20.0):
    """Per-head loss functions ``fn(head_module, batch) -> dict(loss, metric)``. ``syms[l]`` (S_l, 3, 3): the
    rotation angle metric (and, with ``symmetric_loss``, the loss) takes the closest symmetric equivalent of
    the GT, so the plain-L1 and symmetric variants report comparable angles. ``rotation_head`` (the module,
    not a DDP wrapper) says which rotation loss: L1 for a regression, soft-label cross-entropy for a grid,
    relaxed winner-takes-all for hypotheses (:func:`rotation_loss_fn`)."""

    rotation = rotation_loss_fn(rotation_head, syms, symmetric_loss, grid_sigma_deg)
    picks = getattr(rotation_head, "kind", "regress") != "regress"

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

    losses = {"rotation": rotation, "centre": centre, "distance": distance}
    if picks:  # a head that picks a pose is validated on what the test scores, not on its training loss
        losses["rotation_val"] = lambda m, b: rotation_recall_loss(rotation, m, b)
    return losses


def rotation_recall(deg: torch.Tensor) -> torch.Tensor:
    """The rotation part of AR_MSSD as one number in [0, 1]: the mean over the BOP MSSD thresholds
    τ = 0.05..0.5 (× diameter) of the share of angles θ < 2 asin(τ): a rotation by θ moves a vertex at the
    object's radius d/2 by d sin(θ/2), so that is where its MSSD alone stays under τ d. Where ``deg`` are angles to
    the closest symmetric equivalent, it rewards picking the right look-alike and punishes an average that
    is none of them, as MSSD does, which a mean angle cannot see."""
    limits = torch.tensor([2.0 * math.degrees(math.asin(0.05 * i)) for i in range(1, 11)], device=deg.device)
    return (deg.reshape(-1, 1) < limits).float().mean()


def rotation_recall_loss(rotation, m, b) -> dict[str, torch.Tensor]:
    """Validation of a picking rotation head: loss = 1 − :func:`rotation_recall` of its chosen rotations
    (the plateau schedule and the best epoch follow it), beside its training loss and mean angle."""
    out = rotation(m, b)
    return {"loss": 1.0 - out["recall"], "deg": out["deg"], "train_loss": out["loss"].detach()}


def _read_run(run: Run) -> tuple[RunConfig, list[int], int]:
    """(run config, objects, latent size) of a CVAE run folder."""
    cfg = run.config
    for key in ("objects", "cvae"):
        cfg.value(key)
    cfg.check_recorded()
    return cfg, cfg.objects, cfg.latent_dim


def _coded_splits(run: Run, store_root: Path, settings: HeadsTrainSettings, num_labels: int, latent_dim: int,
                  device) -> tuple[Any, dict[str, torch.Tensor], dict[str, torch.Tensor], tuple]:
    """(coding fitted on the training rows, train batch, val batch, both coded with it, and the val rows' raw
    (bbox, K, centre, t, R_m2c, label) arrays for the val score)."""
    train_codes, train_raw = _split_rows(run, store_root, "train")
    val_codes, val_raw = _split_rows(run, store_root, "val")
    coding = HeadCoding(mode=settings.coding, rotation=settings.rotation_frame)
    coding.fit(*train_raw[:4])  # bbox, K, centre, t
    train_b = _coded_batch(train_codes, train_raw, coding, num_labels, device)
    val_b = _coded_batch(val_codes, val_raw, coding, num_labels, device)
    if train_b["mu"].shape[1] != latent_dim:
        raise CvamInputError(run.latents_path("train"), "mu",
                             f"latent size {train_b['mu'].shape[1]} differs from the CVAE's {latent_dim}")
    return coding, train_b, val_b, val_raw


def _fit_heads(heads, settings: HeadsTrainSettings, train_b, val_b, losses, run: Run, name: str, device,
               show: bool, threads: int | None = None) -> tuple[dict[str, dict[str, Any]], list[dict[str, Any]]]:
    """Fit each head in turn, each into its folder of the heads ``name``; (per-head results, metrics rows)."""
    fit_cfg = FitConfig(lr=settings.lr, max_epochs=settings.epochs, patience=settings.resolved_patience(),
                        early_stop=settings.resolved_early_stop(), min_lr=settings.min_lr, seed=settings.seed,
                        schedule=settings.lr_schedule, bf16=settings.resolved_bf16(device.type))
    results: dict[str, dict[str, Any]] = {}
    rows: list[dict[str, Any]] = []
    # Flushing denormals keeps Adam's sqrt of near-zero second moments from crawling. On an idle 2-core CPU
    # two threads run a full-batch step 1.85x faster than one; on a crowded one, --threads 1 is faster.
    before, denormal = torch.get_num_threads(), torch.set_flush_denormal(True)
    if device.type == "cpu" and threads:
        torch.set_num_threads(threads)

    def train_batches(epoch: int) -> list[dict[str, torch.Tensor]]:
        """One epoch of training batches, the same for every head: a posterior draw (or mu), shuffled."""
        drawn = posterior_sample(train_b, epoch, settings.seed) if settings.latent_sampling == "posterior" else train_b
        return minibatches(drawn, settings.batch_size, epoch, settings.seed)

    train_rows = int(train_b["mu"].shape[0])
    try:
        for head in HEAD_NAMES:
            t0 = time.perf_counter()
            cap = settings.epoch_cap(head, train_rows)
            val_loss = losses.get(f"{head}_val", losses[head])
            res = fit(getattr(heads, head), train_batches, lambda e: [val_b], losses[head], val_loss,
                      dataclasses.replace(fit_cfg, max_epochs=cap),
                      run.head_dir(name, head), device=device, progress=show, desc=f"heads {head}",
                      save_every=250 if settings.batch_size == 0 else 10, epoch_bar=True, tensorboard=False)
            best_row = next(r for r in res.history if r["epoch"] == res.best_epoch)
            results[head] = {"epoch_cap": cap, "epochs": res.epochs, "best_epoch": res.best_epoch,
                             "best_val": res.best_val, "stop_reason": res.stop_reason, "seconds": time.perf_counter() - t0,
                             **{k: v for k, v in best_row.items() if k.startswith("val_") and k != "val_loss"}}
            rows.extend({"head": head, **r} for r in res.history)
    finally:
        torch.set_num_threads(before)
        if denormal:
            torch.set_flush_denormal(False)
    return results, rows


@holds_run_lock("train heads", "run")  # one writer per run folder (issue 22)
def train_heads(settings: HeadsTrainSettings, run: str | Path, name: str = "heads", *,
                device: str | torch.device | None = None, threads: int | None = None,
                progress: bool = True) -> dict[str, Any]:
    """Train the three heads of the run folder ``run`` as ``settings`` say into ``RUN/<name>/`` (``--heads``);
    ``device``: cpu, cuda, cuda:N or None (:func:`cvampose.devices.resolve_device`); ``threads``: torch CPU
    threads while training (None: as they are). Returns a summary (also in ``config.json``)."""
    t_start = time.perf_counter()
    settings.validate()
    heads_name(name)
    rotation_hidden = parse_widths(settings.rotation_hidden, "rotation-hidden")
    translation_hidden = parse_widths(settings.translation_hidden, "translation-hidden")
    run = Run(run)
    cfg, objects, latent_dim = _read_run(run)
    store_root = cfg.store_root()
    device = resolve_device(device)
    coding, train_b, val_b, val_raw = _coded_splits(run, store_root, settings, len(objects), latent_dim, device)

    seed_everything(settings.seed)
    hcfg = HeadsConfig(latent_dim=latent_dim, num_labels=len(objects), use_labels=settings.labels,
                       rotation_hidden=rotation_hidden, translation_hidden=translation_hidden,
                       rotation_head=settings.rotation_head, rotation_cells=settings.rotation_cells,
                       rotation_hypotheses=settings.rotation_hypotheses)
    heads = PoseHeads(hcfg).to(device)
    show = progress
    syms, sym_note = rotation_symmetries(store_root, objects)
    symmetric = settings.rotation_loss == "symmetric"
    if not symmetric:
        sym_note = "plain L1 rotation loss (as published); angles up to symmetry: " + sym_note
    if show:
        log.info("heads: %s", sym_note)
    if settings.rotation_head == "grid":
        for batch in (train_b, val_b):
            add_grid_targets(batch, heads.rotation, syms, settings.grid_sigma)
    losses = _losses(coding, syms, symmetric, heads.rotation, settings.grid_sigma)
    results, rows = _fit_heads(heads, settings, train_b, val_b, losses, run, name, device, show, threads)
    save_module(run.heads_weights_path(name), heads)
    val_score = score_on_val(run, store_root, objects, heads, coding, val_b, val_raw, settings.rotation_decoder)
    decoder = val_score.get("rotation_decoder", "rerank" if settings.rotation_decoder == "rerank" else "head")
    if show:
        log.info("heads: %s", format_val_score(val_score))
    write_metrics_csv(run.heads_metrics_path(name), rows)
    seconds = time.perf_counter() - t_start
    run.write_heads_config(name, {
        "heads": hcfg.to_dict(), "coding": coding.to_dict(), "objects": objects,
        "cvae_sha1": run.cvae_sha1(),
        "train": settings_dict(settings) | {"threads": threads if device.type == "cpu" and threads else
                                            torch.get_num_threads(), "device": device.type,
                                            "bf16": settings.resolved_bf16(device.type)},
        "results": results, "seconds": seconds,
        "rotation_loss": sym_note, "train_crops": int(train_b["mu"].shape[0]), "val_crops": int(val_b["mu"].shape[0]),
        "val_score": val_score, "rotation_decoder": decoder,
    })
    return {"heads": results, "seconds": seconds, "out": str(run.heads_dir(name)), "model": heads, "coding": coding,
            "val_score": val_score, "rotation_decoder": decoder}


def score_on_val(run: Run, store_root: Path, objects: list[int], heads, coding, val_b: dict[str, torch.Tensor],
                 val_raw: tuple, rotation_decoder: str = "head") -> dict[str, Any]:
    """AR_MSSD and AR_MSPD (BOP thresholds, :mod:`cvampose.eval.val_score`) on the val crops of CVAM-Pose's
    heads and of the LUT baseline over the same run's training codes, each crop with its own box and K.

    A grid head with ``rotation_decoder`` rerank or auto is also scored with the :mod:`cvampose.inference.rerank`
    rotations (``decoders``: both scores); ``rotation_decoder`` in the result is the one CVAM-Pose uses (auto:
    the higher AR_MSSD_MSPD, the head's own pose on a tie) and ``cvam`` is its score. Empty (with a note) where
    the store's source dataset or its ``models_eval/`` cannot be read."""
    bbox, K, _, t_gt, R_gt, label = val_raw
    obj_ids = np.asarray(objects, np.int64)[label]
    try:
        source = read_json(store_root / "train" / "manifest.json").get("source", {})
        geometry, width = load_geometry(Path(source["dataset"]), sorted(set(obj_ids.tolist())))
    except (CvamInputError, KeyError, TypeError, OSError) as exc:
        return {"note": f"no val score: the store's source dataset cannot be read ({exc})"}
    rerank = rotation_decoder != "head" and heads.rotation.kind == "grid"
    with torch.inference_mode():
        R_c, _, t_c = heads_poses(heads.eval(), coding, val_b["mu"], val_b["y"], bbox, K)
        lut = LutBaseline.from_run(run, device=val_b["mu"].device)
        R_l, t_l, _ = lut.estimate(val_b["mu"], obj_ids, bbox, K)
        if rerank:
            R_r = rerank_rotations(heads.rotation(val_b["mu"], val_b["y"]), heads.rotation.grid_quats, lut, coding,
                                   val_b["mu"], obj_ids, bbox, K)
    heads.train()
    score = {"cvam": pose_ar(R_c, t_c, R_gt, t_gt, K, obj_ids, geometry, width),
             "lut": pose_ar(R_l, t_l, R_gt, t_gt, K, obj_ids, geometry, width),
             "thresholds": "BOP19: MSSD 0.05..0.5 x diameter, MSPD 5..50 px x width/640; one estimate per val crop",
             "rotation_decoder": "head"}
    if rerank:
        decoders = {"head": score["cvam"], "rerank": pose_ar(R_r, t_c, R_gt, t_gt, K, obj_ids, geometry, width),
                    "rerank_candidates": RERANK_CANDIDATES, "rerank_similarity_weight": RERANK_SIMILARITY_WEIGHT}
        better = decoders["rerank"]["AR_MSSD_MSPD"] > decoders["head"]["AR_MSSD_MSPD"]
        chosen = "rerank" if rotation_decoder == "rerank" or better else "head"
        score |= {"decoders": decoders, "rotation_decoder": chosen, "cvam": decoders[chosen]}
    return score


def format_val_score(score: dict[str, Any]) -> str:
    """One line: the val AR_MSSD / AR_MSPD of the heads and of the LUT."""
    if "cvam" not in score:
        return score.get("note", "no val score")
    part = lambda k: f"AR_MSSD {score[k]['AR_MSSD']:.3f}, AR_MSPD {score[k]['AR_MSPD']:.3f}"  # noqa: E731
    decoder = score.get("rotation_decoder", "head")
    which = "heads" if decoder == "head" else f"heads ({decoder} rotation)"
    return f"val ({score['cvam']['crops']} crops): {which} {part('cvam')}; LUT {part('lut')}"
