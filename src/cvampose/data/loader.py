"""Torch datasets over a :class:`~cvampose.data.store.CropStore`: one fancy index into the memmaps per
batch, no per-item file opening.

``CropDataset[i]`` returns one sample; ``CropDataset.__getitems__(indices)`` (which torch's DataLoader
calls with a batch of indices when ``batch_size`` is set) and ``CropDataset[list_of_indices]`` return one
*batched* dict (leading dimension B). Use :func:`make_loader` (a BatchSampler with ``batch_size=None``) or
pass ``collate_fn=collate_batch`` to a DataLoader with ``batch_size``.

Keys: ``image`` float32 (3,S,S) in [0,1] (augmented if an augmentation is given), ``target`` float32
(3,S,S) in [0,1] (train/val stores only, never augmented), ``label`` float32 one-hot (L,),
``label_index`` int64, ``bbox`` float32 (4,) px ``[x, y, w, h]`` (the box the crop was cut from),
``K`` float32 (3,3), ``R`` float32 (3,3), ``t`` float32 (3,) mm, ``centre`` float32 (2,) px, ``index``
int64 (row in the store); extras: ``obj_id`` int64, ``score`` float32, ``visib_fract`` float32,
``image_wh`` float32 (2,). For test crops without a GT, R/t/centre/visib_fract are NaN.
"""

from __future__ import annotations

import os
from typing import Callable, Iterable, Sequence

import numpy as np
import torch

from cvampose.data.jitter import clamp_to_context, cut_windows
from cvampose.data.store import CropStore
from cvampose.errors import CvamInputError
from cvampose.workers import loader_worker_options

Augment = Callable[[torch.Tensor, torch.Generator], torch.Tensor]


class CropDataset(torch.utils.data.Dataset):
    """A map-style dataset over a crop store split (a :class:`CropStore` or its folder).

    ``augment(images (B,3,S,S) float32 [0,1], generator) -> images`` is applied to inputs only, per batch;
    its generator is seeded with ``seed`` (+ the DataLoader worker id), so runs are reproducible.
    """

    def __init__(self, store: CropStore | str | os.PathLike, augment: Augment | None = None, seed: int = 0,
                 jitter=None):
        self.store = store if isinstance(store, CropStore) else CropStore(store)
        self.augment = augment
        self.jitter = jitter if jitter is not None and jitter.enabled else None
        if self.jitter is not None and self.store.context <= 1.0:
            raise CvamInputError(self.store.path / "manifest.json", "context",
                                 "box jitter needs context crops: preprocess the training split with --context 1.5")
        self.seed = int(seed)
        self._generator: torch.Generator | None = None
        self._generator_worker: int | None = None
        meta = self.store.meta
        self.num_labels = len(self.store.objects)
        # Small per-row tables, converted once to torch.
        self._label_index = torch.from_numpy(meta["label"].astype(np.int64))
        self._eye = torch.eye(max(self.num_labels, 1), dtype=torch.float32)[:, : self.num_labels]
        self._cols = {
            "bbox": torch.from_numpy(meta["bbox"].astype(np.float32)),
            "K": torch.from_numpy(meta["K"].astype(np.float32)),
            "R": torch.from_numpy(meta["R"].astype(np.float32)),
            "t": torch.from_numpy(meta["t"].astype(np.float32)),
            "centre": torch.from_numpy(meta["centre"].astype(np.float32)),
            "obj_id": torch.from_numpy(meta["obj_id"].astype(np.int64)),
            "score": torch.from_numpy(meta["score"].astype(np.float32)),
            "visib_fract": torch.from_numpy(meta["visib_fract"].astype(np.float32)),
            "image_wh": torch.from_numpy(meta["image_wh"].astype(np.float32)),
        }

    def __len__(self) -> int:
        return len(self.store)

    @property
    def objects(self) -> list[int]:
        """Obj ids in label order (label index i is ``objects[i]``)."""
        return self.store.objects

    def __getitem__(self, index):
        """An int gives one sample dict; a list/array/slice of ints gives one batched dict."""
        if isinstance(index, (int, np.integer)) or (torch.is_tensor(index) and index.ndim == 0):
            i = int(index)
            n = len(self)
            if not -n <= i < n:
                raise IndexError(f"index {i} out of range for a store of {n} crops")
            batch = self.__getitems__([i % n])
            return {k: v[0] for k, v in batch.items()}
        if isinstance(index, slice):
            index = range(*index.indices(len(self)))
        return self.__getitems__(index)

    def __getitems__(self, indices: Sequence[int] | np.ndarray | torch.Tensor) -> dict[str, torch.Tensor]:
        """One batched dict for ``indices`` (B,): a single sorted fancy index into each memmap."""
        idx = np.asarray(indices.cpu() if torch.is_tensor(indices) else indices, dtype=np.int64).reshape(-1)
        n = len(self)
        if idx.size and (idx.min() < -n or idx.max() >= n):
            raise IndexError(f"indices out of range for a store of {n} crops")
        idx = idx % n if n else idx
        # Sorted reads are sequential on disk; undo the permutation afterwards.
        order = np.argsort(idx, kind="stable")
        sorted_idx = idx[order]
        inverse = np.empty_like(order)
        inverse[order] = np.arange(order.size)
        out: dict[str, torch.Tensor] = {}
        t_idx = torch.from_numpy(idx)
        for key, col in self._cols.items():
            out[key] = col[t_idx]
        image = _to_chw_float(self.store.inputs[sorted_idx], inverse)
        target = _to_chw_float(self.store.targets[sorted_idx], inverse) if self.store.targets is not None else None
        if self.store.input_size != self.store.size:
            image, target, out["bbox"] = self._cut(image, target, out["bbox"])
        if self.augment is not None and image.shape[0]:
            image = self.augment(image, self._get_generator())
        out["image"] = image
        if target is not None:
            out["target"] = target
        labels = self._label_index[t_idx]
        out["label"] = self._eye[labels.clamp(min=0)] if self.num_labels else torch.zeros(len(idx), 0)
        out["label_index"] = labels
        out["index"] = t_idx.clone()
        return out

    def _cut(self, image: torch.Tensor, target: torch.Tensor | None, bbox: torch.Tensor):
        """The network's input (and a context-sized target) cut from context crops: the store box's own
        square, or with a jitter a randomly moved and scaled one; returns (image, target, window boxes)."""
        st = self.store
        store_box = bbox.double().numpy()
        if self.jitter is None:
            window, snap = store_box, True
        else:
            window = clamp_to_context(self.jitter(bbox.double(), self._get_generator()).numpy(), store_box, st.context)
            snap = False
        image = cut_windows(image, store_box, window, st.context, st.size, snap)
        if target is not None and st.target_size != st.size:
            target = cut_windows(target, store_box, window, st.context, st.size, snap)
        return image, target, torch.from_numpy(window).to(bbox.dtype)

    def _get_generator(self) -> torch.Generator:
        info = torch.utils.data.get_worker_info()
        worker = info.id if info is not None else -1
        if self._generator is None or self._generator_worker != worker:
            self._generator = torch.Generator().manual_seed(self.seed * 1_000_003 + worker + 1)
            self._generator_worker = worker
        return self._generator


def _to_chw_float(arr: np.ndarray, inverse: np.ndarray) -> torch.Tensor:
    """(B,S,S,3) uint8 rows in sorted order -> (B,3,S,S) float32 [0,1] in the requested order."""
    t = torch.from_numpy(np.ascontiguousarray(arr))[torch.from_numpy(inverse)]
    return t.permute(0, 3, 1, 2).float().div_(255.0).contiguous()


def collate_batch(batch):
    """``collate_fn`` for a DataLoader with ``batch_size`` over a :class:`CropDataset`: the dataset's
    ``__getitems__`` already returns a batched dict, so pass it through."""
    return batch


def make_loader(
    dataset: CropDataset,
    batch_size: int,
    shuffle: bool = False,
    drop_last: bool = False,
    seed: int = 0,
    num_workers: int = 0,
    pin_memory: bool = False,
) -> torch.utils.data.DataLoader:
    """A DataLoader yielding batched dicts, one ``__getitems__`` call per batch (seeded shuffling)."""
    if shuffle:
        sampler: Iterable = torch.utils.data.RandomSampler(dataset, generator=torch.Generator().manual_seed(seed))
    else:
        sampler = torch.utils.data.SequentialSampler(dataset)
    batches = torch.utils.data.BatchSampler(sampler, batch_size=batch_size, drop_last=drop_last)
    return torch.utils.data.DataLoader(
        dataset,
        sampler=batches,
        batch_size=None,
        collate_fn=collate_batch,
        pin_memory=pin_memory,
        persistent_workers=num_workers > 0,
        **loader_worker_options(num_workers),
    )
