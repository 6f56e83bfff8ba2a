"""Latent codes of a trained CVAE, extracted once per store split into ``RUN/latents/<split>.safetensors``.

Each file holds ``mu`` (N, n) float32, ``logvar`` (N, n) float32 and ``index`` (N,) int64 (the row in the
store split), computed in eval mode (BatchNorm running statistics, no sampling) without augmentation.
The heads and the LUT baseline read them (:meth:`cvampose.run.folder.Run.load_latents`) instead of re-running
the encoder.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from tqdm.auto import tqdm

from cvampose.data.loader import CropDataset
from cvampose.data.store import CropStore, is_complete
from cvampose.run.checkpoint import save_tensors
from cvampose.run.folder import Run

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


def extract_latents(model, store_root: str | os.PathLike, run: Run | str | os.PathLike,
                    device: torch.device | str = "cpu", splits: tuple[str, ...] = SPLITS,
                    batch_size: int = 256, progress: bool = True) -> dict[str, int]:
    """Encode every finished split of ``store_root`` present among ``splits`` into the run folder ``run``;
    returns {split: count}."""
    store_root, run = Path(store_root), Run.at(run)
    counts: dict[str, int] = {}
    for split in splits:
        if not is_complete(store_root / split):
            continue
        ds = CropDataset(CropStore(store_root / split), augment=None)
        lat = encode_split(model, ds, device, batch_size, progress, desc=f"latents {split}")
        made_from = run.cvae_sha1() or ""
        save_tensors(run.latents_path(split), lat,
                     {"split": split, "count": str(len(ds)), "store": str(store_root / split), "cvae_sha1": made_from})
        counts[split] = len(ds)
    return counts
