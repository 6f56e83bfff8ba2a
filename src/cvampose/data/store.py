"""The packed crop store: one folder per split with memory-mapped uint8 arrays and a metadata table.

Layout (ARCHITECTURE.md, data/): ``inputs.npy`` (N,S,S,3) uint8, ``targets.npy`` (N,S,S,3) uint8
(train/val only), ``meta.npz`` (the columns of :data:`META_COLUMNS`), ``manifest.json`` written **last**:
a folder without a manifest is incomplete and :class:`CropStore` refuses it.

Writing (:class:`StoreWriter`): the arrays are preallocated with ``np.lib.format.open_memmap`` under
temporary names (``.inputs.partial.npy``) so worker processes can fill slots in place; ``finalize``
renames them, saves ``meta.npz`` atomically and writes the manifest. A killed run leaves no manifest and
the next run of the same split restarts it from scratch (no resume).
"""

from __future__ import annotations

import datetime as _dt
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from cvampose.errors import CvamInputError
from cvampose.fileio import atomic_path, read_json, write_json

FORMAT_VERSION = 1

# name -> (dtype, trailing shape, fill value of an empty row)
META_COLUMNS: dict[str, tuple[Any, tuple[int, ...], Any]] = {
    "obj_id": (np.int32, (), -1),
    "label": (np.int32, (), -1),
    "scene_id": (np.int32, (), -1),
    "im_id": (np.int32, (), -1),
    "gt_idx": (np.int32, (), -1),
    "det_idx": (np.int32, (), -1),
    "bbox": (np.float32, (4,), np.nan),
    "score": (np.float32, (), 1.0),
    "K": (np.float64, (3, 3), np.nan),
    "R": (np.float64, (3, 3), np.nan),
    "t": (np.float64, (3,), np.nan),
    "centre": (np.float64, (2,), np.nan),
    "visib_fract": (np.float32, (), np.nan),
    "image_wh": (np.int32, (2,), -1),
}

INPUTS = "inputs.npy"
TARGETS = "targets.npy"
META = "meta.npz"
MANIFEST = "manifest.json"
_PARTIAL = {INPUTS: ".inputs.partial.npy", TARGETS: ".targets.partial.npy"}


def empty_meta(n: int) -> dict[str, np.ndarray]:
    """A meta table of ``n`` rows filled with the "unknown" values (−1 ids, NaN poses, score 1)."""
    return {name: np.full((n,) + shape, fill, dtype=dtype) for name, (dtype, shape, fill) in META_COLUMNS.items()}


def is_complete(split_dir: str | os.PathLike) -> bool:
    """True if ``split_dir`` holds a finished store (its manifest exists)."""
    return (Path(split_dir) / MANIFEST).is_file()


def read_manifest(split_dir: str | os.PathLike) -> dict | None:
    """The manifest of a finished store, or None if there is none (incomplete or absent)."""
    path = Path(split_dir) / MANIFEST
    if not path.is_file():
        return None
    return read_json(path)


class CropStore:
    """A finished crop store split, opened read-only: ``.inputs`` / ``.targets`` are memmaps of
    (N,S,S,3) uint8 (``targets`` is None for test), ``.meta`` a dict of in-memory arrays of length N,
    ``.manifest`` the JSON dict, ``.objects`` the obj ids in label order, ``.size`` the network's crop side.

    A training split made with ``preprocess --context F`` stores context crops (``.context`` F > 1,
    ``.input_size`` round(F·size) px; :mod:`cvampose.data.jitter`) and, for ``crop`` targets, targets over the
    same squares (``.target_size``); :class:`~cvampose.data.loader.CropDataset` cuts the network's input."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_dir():
            raise CvamInputError(self.path, None, "no such crop store folder")
        manifest = read_manifest(self.path)
        if manifest is None:
            if (self.path / "train" / MANIFEST).is_file() or (self.path / "test" / MANIFEST).is_file():
                problem = "this is a store root: open one of its splits (e.g. STORE/train)"
            else:
                problem = "missing: the store is incomplete (interrupted `cvampose preprocess`?); rerun it"
            raise CvamInputError(self.path, MANIFEST, problem)
        self.manifest: dict = manifest
        for key in ("objects", "size", "count"):
            if key not in manifest:
                raise CvamInputError(self.path / MANIFEST, key, "missing key")
        self.objects: list[int] = [int(o) for o in manifest["objects"]]
        self.size: int = int(manifest["size"])
        self.context: float = float(manifest.get("context", 1.0))
        self.input_size: int = int(manifest.get("input_size", self.size))
        self.target_size: int = int(manifest.get("target_size", self.size))
        n = int(manifest["count"])
        self.inputs = self._open(INPUTS, n, self.input_size)
        self.targets = self._open(TARGETS, n, self.target_size) if (self.path / TARGETS).is_file() else None
        meta_path = self.path / META
        if not meta_path.is_file():
            raise CvamInputError(meta_path, None, "missing file of a finished store")
        with np.load(meta_path, allow_pickle=False) as z:
            self.meta: dict[str, np.ndarray] = {k: z[k] for k in z.files}
        for name in META_COLUMNS:
            if name not in self.meta:
                raise CvamInputError(meta_path, name, "missing column")
            if len(self.meta[name]) != n:
                raise CvamInputError(meta_path, name, f"has {len(self.meta[name])} rows, manifest count is {n}")

    def _open(self, name: str, n: int, side: int) -> np.ndarray:
        path = self.path / name
        if not path.is_file():
            raise CvamInputError(path, None, "missing file of a finished store")
        try:
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except ValueError as exc:
            raise CvamInputError(path, None, f"not a readable .npy array ({exc})") from None
        expected = (n, side, side, 3)
        if arr.shape != expected or arr.dtype != np.uint8:
            raise CvamInputError(path, None, f"shape {arr.shape} {arr.dtype}, expected {expected} uint8")
        return arr

    @property
    def has_targets(self) -> bool:
        """True for train/val stores (clean reconstruction targets present)."""
        return self.targets is not None

    def __len__(self) -> int:
        return int(self.inputs.shape[0])

    def __repr__(self) -> str:
        return f"CropStore({str(self.path)!r}, n={len(self)}, size={self.size}, objects={self.objects})"


def open_split(store_root: str | os.PathLike, split: str) -> CropStore:
    """``CropStore(store_root / split)`` (split is ``train``, ``val`` or ``test``)."""
    return CropStore(Path(store_root) / split)


class StoreWriter:
    """Preallocates a store split of ``n`` crops of ``size`` px and finalises it (manifest last).

    Creating a writer first deletes any manifest in ``path`` (so an interrupted rewrite never looks
    complete), then removes the old arrays. Workers fill slots through :func:`open_slots`.
    """

    def __init__(self, path: str | os.PathLike, n: int, size: int, with_targets: bool,
                 input_size: int | None = None, target_size: int | None = None):
        self.path = Path(path)
        self.n, self.size, self.with_targets = int(n), int(size), bool(with_targets)
        self.sides = {INPUTS: int(input_size or size), TARGETS: int(target_size or size)}
        clear_split(self.path)
        self.path.mkdir(parents=True, exist_ok=True)
        names = [INPUTS, TARGETS] if with_targets else [INPUTS]
        for name in names:
            shape = (self.n, self.sides[name], self.sides[name], 3)
            mm = np.lib.format.open_memmap(self.path / _PARTIAL[name], mode="w+", dtype=np.uint8, shape=shape)
            del mm  # zero-filled file on disk; workers reopen it

    def partial_paths(self) -> tuple[Path, Path | None]:
        """Paths of the preallocated (inputs, targets) files that workers write into."""
        t = self.path / _PARTIAL[TARGETS] if self.with_targets else None
        return self.path / _PARTIAL[INPUTS], t

    def finalize(self, meta: dict[str, np.ndarray], manifest: dict, keep: np.ndarray | None = None) -> None:
        """Drop the rows where ``keep`` is False (slots that failed), publish the arrays, save
        ``meta.npz`` and then ``manifest.json`` (adding ``count``, ``format_version``, ``created``)."""
        if keep is None:
            keep = np.ones(self.n, dtype=bool)
        keep = np.asarray(keep, dtype=bool)
        n_out = int(keep.sum())
        for name in [INPUTS, TARGETS] if self.with_targets else [INPUTS]:
            src = self.path / _PARTIAL[name]
            if n_out == self.n:
                os.replace(src, self.path / name)
            else:  # compact: copy kept rows in chunks into a fresh file
                arr = np.load(src, mmap_mode="r")
                with atomic_path(self.path / name) as tmp:
                    out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=(n_out,) + arr.shape[1:])
                    rows = np.flatnonzero(keep)
                    for s in range(0, n_out, 4096):
                        out[s : s + 4096] = arr[rows[s : s + 4096]]
                    out.flush()
                    del out
                del arr
                src.unlink()
        cols = empty_meta(n_out)
        for name, (dtype, shape, _fill) in META_COLUMNS.items():
            if name in meta:
                col = np.asarray(meta[name])
                if col.shape != (self.n,) + shape:
                    raise ValueError(f"meta column {name}: shape {col.shape}, expected {(self.n,) + shape}")
                cols[name] = col[keep].astype(dtype, copy=False)
        with atomic_path(self.path / META) as tmp:
            np.savez(tmp, **cols)
        manifest = dict(manifest)
        manifest["count"] = n_out
        manifest["size"] = self.size
        if self.sides[INPUTS] != self.size:
            manifest["input_size"] = self.sides[INPUTS]
        if self.with_targets and self.sides[TARGETS] != self.size:
            manifest["target_size"] = self.sides[TARGETS]
        manifest["has_targets"] = self.with_targets
        manifest.setdefault("format_version", FORMAT_VERSION)
        manifest.setdefault("created", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
        write_json(self.path / MANIFEST, manifest)


def open_slots(inputs_path: Path, targets_path: Path | None) -> tuple[np.ndarray, np.ndarray | None]:
    """Open a writer's preallocated files read-write (memmaps), for filling slots from a worker."""
    inputs = np.load(inputs_path, mmap_mode="r+")
    targets = np.load(targets_path, mmap_mode="r+") if targets_path is not None else None
    return inputs, targets


def clear_split(path: str | os.PathLike) -> None:
    """Remove a store split's files, manifest first (never leaves a manifest over partial arrays)."""
    path = Path(path)
    if not path.exists():
        return
    (path / MANIFEST).unlink(missing_ok=True)
    for name in (INPUTS, TARGETS, META, "misses.json", *_PARTIAL.values()):
        (path / name).unlink(missing_ok=True)
    for stale in path.glob(".*.tmp*"):
        if stale.is_file():
            stale.unlink()
        elif stale.is_dir():
            shutil.rmtree(stale)


def write_split(
    path: str | os.PathLike,
    inputs: np.ndarray,
    targets: np.ndarray | None,
    meta: dict[str, np.ndarray],
    manifest: dict,
) -> CropStore:
    """Write a whole split from in-memory arrays (small stores, tests, tools) and open it."""
    inputs = np.asarray(inputs, dtype=np.uint8)
    if inputs.ndim != 4 or inputs.shape[1] != inputs.shape[2] or inputs.shape[3] != 3:
        raise ValueError(f"inputs must be (N,S,S,3), got {inputs.shape}")
    writer = StoreWriter(path, inputs.shape[0], inputs.shape[1], targets is not None)
    ip, tp = writer.partial_paths()
    mi, mt = open_slots(ip, tp)
    mi[:] = inputs
    mi.flush()
    if mt is not None:
        mt[:] = np.asarray(targets, dtype=np.uint8)
        mt.flush()
    del mi, mt
    writer.finalize(meta, manifest)
    return CropStore(path)
