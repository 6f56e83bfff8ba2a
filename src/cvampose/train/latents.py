"""Latent codes of a trained CVAE, extracted once per store split into ``RUN/latents/<split>.safetensors``.

Each file holds ``mu`` (N, n) float32, ``logvar`` (N, n) float32 and ``index`` (N,) int64 (the row in the
store split), computed in eval mode (BatchNorm running statistics, no sampling) without augmentation.
The heads and the LUT baseline read them instead of re-running the encoder.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from tqdm.auto import tqdm

from cvampose.checks import check_finite_tensors
from cvampose.data.loader import CropDataset
from cvampose.data.store import CropStore, is_complete, manifest_fingerprints
from cvampose.errors import CvamInputError
from cvampose.fileio import read_json
from cvampose.run.checkpoint import check_made_from, file_sha1, load_tensors, save_tensors
from cvampose.run.folder import store_path

SPLITS = ("train", "val", "test")


@torch.no_grad()
def encode_split(model, dataset, device: torch.device | str, batch_size: int = 256, progress: bool = True,
                 desc: str = "latents") -> dict[str, torch.Tensor]:
    """``{"mu", "logvar", "index"}`` for every crop of a CropDataset, in store order (eval mode)."""
    device = torch.device(device)
    was_training = model.training
    model.eval()
    mus, logvars, idxs = [], [], []
    n = len(dataset)
    with tqdm(total=n, desc=desc, unit="crop", disable=not progress, leave=False) as bar:
        for start in range(0, n, batch_size):
            batch = dataset.__getitems__(list(range(start, min(n, start + batch_size))))
            mu, logvar = model.encode(batch["image"].to(device, non_blocking=True),
                                      batch["label"].to(device, non_blocking=True))
            mus.append(mu.float().cpu())
            logvars.append(logvar.float().cpu())
            idxs.append(batch["index"].long())
            bar.update(len(batch["index"]))
    model.train(was_training)
    latent_dim = int(getattr(getattr(model, "config", None), "latent_dim", 0))
    if not mus:
        empty = torch.zeros(0, latent_dim)
        return {"mu": empty, "logvar": empty.clone(), "index": torch.zeros(0, dtype=torch.int64)}
    return {"mu": torch.cat(mus), "logvar": torch.cat(logvars), "index": torch.cat(idxs)}


def extract_latents(model, store_root: str | os.PathLike, run_dir: str | os.PathLike,
                    device: torch.device | str = "cpu", splits: tuple[str, ...] = SPLITS,
                    batch_size: int = 256, progress: bool = True) -> dict[str, int]:
    """Encode every finished split of ``store_root`` present among ``splits``; returns {split: count}."""
    store_root, run_dir = Path(store_root), Path(run_dir)
    counts: dict[str, int] = {}
    for split in splits:
        if not is_complete(store_root / split):
            continue
        ds = CropDataset(CropStore(store_root / split), augment=None)
        lat = encode_split(model, ds, device, batch_size, progress, desc=f"latents {split}")
        made_from = file_sha1(Path(run_dir) / "cvae" / "model.safetensors") or ""
        save_tensors(run_dir / "latents" / f"{split}.safetensors", lat,
                     {"split": split, "count": str(len(ds)), "store": str(store_root / split), "cvae_sha1": made_from})
        counts[split] = len(ds)
    return counts


def check_store_unchanged(run_dir: str | os.PathLike, split: str) -> None:
    """Refuse a run whose crop store split was rebuilt since the CVAE was trained on it: ``RUN/config.json``
    records the SHA-1 of each split's manifest (``store_manifests``); the latents of a rebuilt split describe
    other crops (even with the same counts). Runs without the record, or whose store cannot be found, pass
    (their readers report what is missing)."""
    run_dir = Path(run_dir)
    try:
        cfg = read_json(run_dir / "config.json")
    except CvamInputError:
        return
    recorded, store = cfg.get("store_manifests"), cfg.get("store")
    if not isinstance(recorded, dict) or split not in recorded or not isinstance(store, str) or not store:
        return
    store = store_path(run_dir, store)
    now = manifest_fingerprints(store).get(split)
    if now is not None and now != recorded[split]:
        raise CvamInputError(store / split / "manifest.json", None,
                             f"the store was rebuilt since the run {run_dir} was trained on it (config.json "
                             f"store_manifests.{split} differs): the run's latents describe other crops; train "
                             "the CVAE again on this store, or use the store it was trained on")


def load_latents(run_dir: str | os.PathLike, split: str) -> dict[str, torch.Tensor]:
    """``RUN/latents/<split>.safetensors`` as a dict (mu, logvar, index); missing file → CvamInputError."""
    path = Path(run_dir) / "latents" / f"{split}.safetensors"
    if not path.is_file():
        raise CvamInputError(path, None, "missing: train the CVAE first (`cvampose train cvae`), which extracts latents")
    tensors, metadata = load_tensors(path)
    check_made_from(metadata.get("cvae_sha1"), Path(run_dir) / "cvae" / "model.safetensors", path, "cvae_sha1",
                    f"rerun `cvampose train cvae --out {run_dir} --resume` to extract them again")
    check_store_unchanged(run_dir, split)
    for key in ("mu", "logvar", "index"):
        if key not in tensors:
            raise CvamInputError(path, key, "missing tensor")
    check_finite_tensors(tensors, path)
    mu, logvar, index = tensors["mu"], tensors["logvar"], tensors["index"]
    if mu.ndim != 2 or logvar.shape != mu.shape:
        raise CvamInputError(path, "mu", f"expected (N, n) mu and logvar, got {tuple(mu.shape)} and {tuple(logvar.shape)}")
    if index.ndim != 1 or len(index) != len(mu) or index.is_floating_point() or (len(index) and int(index.min()) < 0):
        raise CvamInputError(path, "index", f"expected {len(mu)} non-negative integer row numbers")
    return tensors
