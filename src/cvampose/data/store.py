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

import contextlib
import datetime as _dt
import errno
import hashlib
import os
import shutil
import zipfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from cvampose.checks import ROTATION_TOL
from cvampose.errors import CvamInputError
from cvampose.fileio import atomic_path, read_json, write_error, write_json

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


def manifest_fingerprints(store_root: str | os.PathLike) -> dict[str, str]:
    """``{split: SHA-1 of its manifest.json}`` of each finished split of a store. A rebuilt split (other
    crops, even with the same counts) has another one: its manifest records when and from what it was made."""
    out = {}
    for split in ("train", "val", "test"):
        path = Path(store_root) / split / MANIFEST
        with contextlib.suppress(OSError):
            out[split] = hashlib.sha1(path.read_bytes()).hexdigest()
    return out


def read_manifest(split_dir: str | os.PathLike) -> dict | None:
    """The manifest of a finished store, or None if there is none (incomplete or absent)."""

    path = Path(split_dir) / MANIFEST
    if not path.is_file():
        return None
    return read_json(path)


def _check_manifest(manifest: dict, path: Path) -> tuple[list[int], int, int]:
    """(objects, size, count) of a manifest, each checked: a list of distinct positive ints, ints >= 1 / >= 0."""
    for key in ("objects", "size", "count"):
        if key not in manifest:
            raise CvamInputError(path, key, "missing key")
    objects, size, count = manifest["objects"], manifest["size"], manifest["count"]
    if (not isinstance(objects, list) or not objects
            or not all(isinstance(o, int) and not isinstance(o, bool) and o >= 0 for o in objects)
            or len(set(objects)) != len(objects)):
        raise CvamInputError(path, "objects", f"expected a non-empty list of distinct obj ids, got {objects!r:.60}")
    for key, value, low in (("size", size, 1), ("count", count, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low or value > 10**9:
            raise CvamInputError(path, key, f"expected an integer >= {low}, got {value!r:.40}")
    if size > 4096:
        raise CvamInputError(path, "size", f"crops of {size} px are beyond this format (at most 4096)")
    return objects, size, count


def _check_context(manifest: dict, size: int, path: Path) -> tuple[float, int, int]:
    """(context, input_size, target_size) of a manifest (defaults 1.0, size, size), each checked."""
    context = manifest.get("context", 1.0)
    if isinstance(context, bool) or not isinstance(context, (int, float)) or not 1.0 <= context <= 3.0:
        raise CvamInputError(path, "context", f"expected a number in 1..3, got {context!r:.40}")
    sides = []
    for key in ("input_size", "target_size"):
        value = manifest.get(key, size)
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 4096:
            raise CvamInputError(path, key, f"expected an integer in 1..4096, got {value!r:.40}")
        sides.append(value)
    return float(context), sides[0], sides[1]


def load_meta(meta_path: Path, n: int | None = None, columns: Any = None) -> dict[str, np.ndarray]:
    """``meta.npz`` as a dict of arrays, every column of :data:`META_COLUMNS` (or ``columns``) present with
    its dtype kind and trailing shape (and ``n`` rows if given); anything else is a CvamInputError."""
    if not meta_path.is_file():
        raise CvamInputError(meta_path, None, "missing file of a finished store")
    names = list(columns if columns is not None else META_COLUMNS)
    try:
        with np.load(meta_path, allow_pickle=False) as z:
            missing = [k for k in names if k not in z.files]
            if missing:
                raise CvamInputError(meta_path, missing[0], "missing column")
            meta = {k: z[k] for k in names}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, AttributeError, KeyError) as exc:
        raise CvamInputError(meta_path, None, f"not a readable .npz table ({str(exc)[:100]})") from None
    for name, col in meta.items():
        dtype, shape, _fill = META_COLUMNS[name]
        if col.shape[1:] != shape or col.dtype.kind != np.dtype(dtype).kind:
            raise CvamInputError(meta_path, name, f"expected {np.dtype(dtype).name} rows of shape {shape}, "
                                 f"got {col.dtype} {col.shape}")
        if n is not None and len(col) != n:
            raise CvamInputError(meta_path, name, f"has {len(col)} rows, manifest count is {n}")
    return meta


def check_meta_geometry(meta: dict[str, np.ndarray], meta_path: Path) -> None:
    """Rows with a GT instance (``gt_idx >= 0``) have a finite t in front of the camera and an R that is a
    rotation (the targets the heads and the LUT learn from)."""
    def refuse(column: str, rows: np.ndarray, problem: str) -> None:
        if len(rows):
            raise CvamInputError(meta_path, column, f"row {int(rows[0])}: {problem}")

    gt = np.flatnonzero(meta["gt_idx"] >= 0)
    R, t = meta["R"][gt], meta["t"][gt]
    with np.errstate(invalid="ignore"):
        ortho = np.linalg.norm(np.swapaxes(R, 1, 2) @ R - np.eye(3), axis=(1, 2))
        det = np.linalg.det(R) if len(R) else np.zeros(0)
    refuse("R", gt[~(np.isfinite(ortho) & (ortho <= ROTATION_TOL) & (np.abs(det - 1) <= ROTATION_TOL))],
           "not a rotation")
    refuse("t", gt[~(np.all(np.isfinite(t), 1) & (t[:, 2] > 0))], "not a finite translation in front of the camera")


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
        objects, self.size, n = _check_manifest(manifest, self.path / MANIFEST)
        self.objects: list[int] = [int(o) for o in objects]
        self.context, self.input_size, self.target_size = _check_context(manifest, self.size, self.path / MANIFEST)
        self.inputs = self._open(INPUTS, n, self.input_size)
        self.targets = self._open(TARGETS, n, self.target_size) if (self.path / TARGETS).is_file() else None
        meta_path = self.path / META
        self.meta: dict[str, np.ndarray] = load_meta(meta_path, n)
        self._check_labels(meta_path)
        check_meta_geometry(self.meta, meta_path)

    def _check_labels(self, meta_path: Path) -> None:
        """Every label indexes ``objects`` and names the row's obj_id where one is recorded (a label outside
        is a CvamInputError)."""
        label, obj_id = self.meta["label"], self.meta["obj_id"]
        if len(label) == 0:
            return
        bad = np.flatnonzero((label < 0) | (label >= len(self.objects)))
        if len(bad):
            raise CvamInputError(meta_path, "label", f"row {int(bad[0])}: label {int(label[bad[0]])} is outside "
                                 f"the manifest's {len(self.objects)} objects")
        wrong = np.flatnonzero((obj_id >= 0) & (np.asarray(self.objects)[label] != obj_id))  # -1: not recorded
        if len(wrong):
            r = int(wrong[0])
            raise CvamInputError(meta_path, "obj_id", f"row {r}: obj_id {int(obj_id[r])} but label {int(label[r])} "
                                 f"is object {self.objects[label[r]]}")

    def _open(self, name: str, n: int, side: int) -> np.ndarray:
        path = self.path / name
        if not path.is_file():
            raise CvamInputError(path, None, "missing file of a finished store")
        try:
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise CvamInputError(path, None, f"not a readable .npy array ({exc})") from None
        expected = (n, side, side, 3)
        if arr.shape != expected or arr.dtype != np.uint8:
            raise CvamInputError(path, None, f"shape {arr.shape} {arr.dtype}, expected {expected} uint8")
        return arr

    def __getstate__(self) -> dict:
        """Pickled as its folder (a DataLoader worker started by forkserver gets it so): the worker opens its
        own memmaps instead of receiving a copy of every crop."""
        return {"path": str(self.path)}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["path"])

    @property
    def has_targets(self) -> bool:
        """True for train/val stores (clean reconstruction targets present)."""
        return self.targets is not None

    def __len__(self) -> int:
        return int(self.inputs.shape[0])

    def __repr__(self) -> str:
        return f"CropStore({str(self.path)!r}, n={len(self)}, size={self.size}, objects={self.objects})"


@contextlib.contextmanager
def store_lock(store_root: str | os.PathLike) -> Iterator[None]:
    """Hold an exclusive lock on ``STORE/.lock`` while writing a store: a second writer of the same store
    gets a CvamInputError at once instead of racing on the same temporary files."""
    import fcntl  # local: POSIX only; the store stays readable where fcntl is missing

    root = Path(store_root)
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".lock", "a+") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise CvamInputError(root, None, "another `cvampose preprocess` is writing this store, or a training "
                                 "is reading it; wait for it to finish or choose another --out") from None
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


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
        names = [INPUTS, TARGETS] if with_targets else [INPUTS]
        for name in names:
            shape = (self.n, self.sides[name], self.sides[name], 3)
            preallocate_npy(self.path / _PARTIAL[name], shape, final=self.path / name)  # workers reopen it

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
                    preallocate_npy(tmp, (n_out,) + arr.shape[1:], final=self.path / name)
                    out = np.load(tmp, mmap_mode="r+")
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


def preallocate_npy(path: Path, shape: tuple[int, ...], final: Path | None = None) -> None:
    """A zero-filled uint8 ``.npy`` of ``shape`` at ``path`` whose disk blocks are allocated now.

    A memmap over a sparse file gets its blocks only when a page is first written; on a full disk that write
    kills the process with SIGBUS (no message, no cleanup). Allocating up front (``posix_fallocate``, or a
    free-space check where the file system cannot) turns a shortage into one CvamInputError naming ``final``
    (the file being made), before any work, and removes the partial file."""
    final = final or path
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        mm = np.lib.format.open_memmap(path, mode="w+", dtype=np.uint8, shape=tuple(int(d) for d in shape))
        del mm
        size = path.stat().st_size
        try:
            fd = os.open(path, os.O_RDWR)
            try:
                os.posix_fallocate(fd, 0, size)
            finally:
                os.close(fd)
        except (AttributeError, OSError) as exc:  # no posix_fallocate here (macOS), or the file system refuses it
            code = getattr(exc, "errno", None)
            if code is not None and code not in (errno.EOPNOTSUPP, errno.EINVAL, getattr(errno, "ENOTSUP", -1),
                                                 errno.ENOSYS):
                raise
            if shutil.disk_usage(path.parent).free < size:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)) from None
    except OSError as exc:
        with contextlib.suppress(OSError):
            path.unlink()
        raise write_error(final, exc) from None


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
