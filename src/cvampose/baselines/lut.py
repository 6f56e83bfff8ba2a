"""AAE-style lookup-table (LUT) baseline over a run's training latents.

The codebook is the CVAE mean code ``mu`` of every training crop (``RUN/latents/train.safetensors``) with
the training store's meta (obj_id, R, t, bbox, K). For a test code, the nearest training code **of the same
object** by cosine similarity gives the rotation and the distance; the detection box centre gives the
projected centre:

* ``R_test = R_ray,test R_ray,train^T R_train``: the neighbour's rotation carried from its viewing ray to
  the test box's (:mod:`cvampose.models.view_ray`): the code describes how the object looks in the crop,
  i.e. its allocentric rotation, the same correction CVAM-Pose's rotation head gets (``allocentric=False``
  gives AAE's plain codebook rotation ``R_test = R_train``);
* ``t_z,test = t_z,train * (s_train / s_test) * (f_test / f_train)`` with ``s = max(w, h)`` of the box in
  pixels (the crop's side: the box the crop was cut from) and ``f = (f_x + f_y) / 2`` of each image's K
  (AAE scales by the box-size ratio and the focal ratio in the same way; it uses the box diagonal, we use the
  crop side, which is what the CVAE sees);
* ``(c_x, c_y) = (x + w/2, y + h/2)`` of the test box (continuous pixel coordinates, pixel u covers
  [u, u+1)), then ``T_x = (c_x - p_x) T_z / f_x``, ``T_y = (c_y - p_y) T_z / f_y``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cvampose.data.store import load_meta
from cvampose.devices import resolve_device
from cvampose.errors import CvamInputError
from cvampose.models.view_ray import to_allocentric, to_camera
from cvampose.run.folder import Run

__all__ = ["LutBaseline", "nearest_same_object", "top_same_object", "lut_translation"]


def top_same_object(
    codebook: torch.Tensor,
    codebook_obj: torch.Tensor,
    queries: torch.Tensor,
    query_obj: torch.Tensor,
    k: int,
    max_entries: int = 1 << 24,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` most cosine-similar codes with the same object id per query, most similar first.

    codebook (M, n), codebook_obj (M,) int, queries (N, n), query_obj (N,) int → (index (N, k) int64 into
    ``codebook``, cosine similarity (N, k) float32); −1 / −inf where the codebook has fewer than k codes of
    that object. Batched matrix products per object, chunked so that no similarity block exceeds
    ``max_entries``.
    """
    device = codebook.device
    cb = torch.nn.functional.normalize(codebook.float(), dim=1)
    q = torch.nn.functional.normalize(queries.to(device).float(), dim=1)
    codebook_obj = codebook_obj.to(device)
    query_obj = query_obj.to(device)
    k = max(1, int(k))
    best_idx = torch.full((q.shape[0], k), -1, dtype=torch.int64, device=device)
    best_sim = torch.full((q.shape[0], k), float("-inf"), dtype=torch.float32, device=device)
    for obj in torch.unique(query_obj).tolist():
        qi = torch.nonzero(query_obj == obj, as_tuple=True)[0]
        ci = torch.nonzero(codebook_obj == obj, as_tuple=True)[0]
        if len(ci) == 0:
            continue
        cb_o = cb[ci]
        kk = min(k, len(ci))
        chunk = max(1, max_entries // len(ci))
        for s in range(0, len(qi), chunk):
            rows = qi[s : s + chunk]
            sims = q[rows] @ cb_o.T  # (chunk, M_obj)
            if kk == 1:  # the nearest code (max, as the LUT has always taken it)
                val, arg = sims.max(dim=1, keepdim=True)
            else:
                val, arg = sims.topk(kk, dim=1)
            best_idx[rows, :kk] = ci[arg]
            best_sim[rows, :kk] = val
    return best_idx, best_sim


def nearest_same_object(
    codebook: torch.Tensor,
    codebook_obj: torch.Tensor,
    queries: torch.Tensor,
    query_obj: torch.Tensor,
    max_entries: int = 1 << 24,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Index (into ``codebook``) of the most cosine-similar code with the same object id, per query:
    :func:`top_same_object` with k = 1 → (index (N,) int64, cosine similarity (N,) float32), −1 / −inf where
    the codebook has no code of that object."""
    idx, sim = top_same_object(codebook, codebook_obj, queries, query_obj, 1, max_entries)
    return idx[:, 0], sim[:, 0]


def lut_translation(
    t_train: np.ndarray,
    bbox_train: np.ndarray,
    K_train: np.ndarray,
    bbox_test: np.ndarray,
    K_test: np.ndarray,
) -> np.ndarray:
    """Translation (N, 3) mm of the test instances from their neighbours (see the module docstring).

    t_train (N,3) mm, bbox_* (N,4) xywh px, K_* (N,3,3). Distance scaled by s_train/s_test · f_test/f_train
    (s = max(w, h)); projected centre = test box centre; T_x, T_y by back-projection through K_test.
    """
    t_train = np.asarray(t_train, np.float64).reshape(-1, 3)
    bbox_train = np.asarray(bbox_train, np.float64).reshape(-1, 4)
    bbox_test = np.asarray(bbox_test, np.float64).reshape(-1, 4)
    K_train = np.asarray(K_train, np.float64).reshape(-1, 3, 3)
    K_test = np.asarray(K_test, np.float64).reshape(-1, 3, 3)
    s_train = np.maximum(bbox_train[:, 2], bbox_train[:, 3])
    s_test = np.maximum(bbox_test[:, 2], bbox_test[:, 3])
    f_train = 0.5 * (K_train[:, 0, 0] + K_train[:, 1, 1])
    f_test = 0.5 * (K_test[:, 0, 0] + K_test[:, 1, 1])
    tz = t_train[:, 2] * (s_train / s_test) * (f_test / f_train)
    cx = bbox_test[:, 0] + 0.5 * bbox_test[:, 2]
    cy = bbox_test[:, 1] + 0.5 * bbox_test[:, 3]
    tx = (cx - K_test[:, 0, 2]) * tz / K_test[:, 0, 0]
    ty = (cy - K_test[:, 1, 2]) * tz / K_test[:, 1, 1]
    return np.stack([tx, ty, tz], axis=1)


@dataclass
class LutBaseline:
    """A codebook of training codes with their poses; :meth:`estimate` maps test codes to poses."""

    codes: torch.Tensor  # (M, n) float32, on the compute device
    obj_ids: np.ndarray  # (M,) int64
    R: np.ndarray  # (M, 3, 3) float64
    t: np.ndarray  # (M, 3) float64 mm
    bbox: np.ndarray  # (M, 4) float64 px (the box each training crop was cut from)
    K: np.ndarray  # (M, 3, 3) float64
    allocentric: bool = True  # carry the neighbour's rotation along the viewing rays (module docstring)

    def __post_init__(self) -> None:
        self._obj_t = torch.as_tensor(np.asarray(self.obj_ids, np.int64), device=self.codes.device)

    @classmethod
    def from_run(cls, run: Run | str | Path, device: str | torch.device | None = None) -> "LutBaseline":
        """Codebook from ``RUN/latents/train.safetensors`` (mu, index) + the run's training store meta; ``run``:
        a :class:`cvampose.run.folder.Run` or its folder."""
        run = Run.at(run)
        lat_path = run.latents_path("train")
        if not lat_path.is_file():
            raise CvamInputError(lat_path, None, "missing: the LUT baseline needs the run's training latents")
        lat = run.load_latents("train")
        mu = lat["mu"].float()
        index = lat["index"].long().numpy()
        store = run.store_root()
        store_dir = store / "train" if (store / "train").is_dir() else store
        meta_path = store_dir / "meta.npz"
        if not meta_path.is_file():
            raise CvamInputError(meta_path, None, "missing: the LUT baseline needs the training store's meta")
        meta = load_meta(meta_path, columns=("obj_id", "R", "t", "bbox", "K"))
        if index.max(initial=-1) >= len(meta["obj_id"]):
            raise CvamInputError(lat_path, "index", f"points past the training store ({len(meta['obj_id'])} rows)")
        dev = resolve_device(device) if device is not None else torch.device("cpu")
        return cls(
            codes=mu.to(dev),
            obj_ids=meta["obj_id"][index].astype(np.int64),
            R=meta["R"][index].astype(np.float64),
            t=meta["t"][index].astype(np.float64),
            bbox=meta["bbox"][index].astype(np.float64),
            K=meta["K"][index].astype(np.float64),
        )

    def lookup(self, mu: torch.Tensor | np.ndarray, obj_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest same-object training code per query → (index (N,) int64, cosine similarity (N,))."""
        q = torch.as_tensor(np.asarray(mu) if not isinstance(mu, torch.Tensor) else mu)
        o = torch.as_tensor(np.asarray(obj_ids, np.int64))
        idx, sim = nearest_same_object(self.codes, self._obj_t, q, o)
        return idx.cpu().numpy(), sim.cpu().numpy()

    def estimate(
        self, mu: torch.Tensor | np.ndarray, obj_ids: np.ndarray, bbox: np.ndarray, K: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Poses of N test crops → (R (N,3,3), t (N,3) mm, valid (N,) bool; False = no code of that object).

        bbox (N,4) xywh px of the test boxes, K (3,3) or (N,3,3) of the test images.
        """
        obj_ids = np.asarray(obj_ids, np.int64).reshape(-1)
        n = len(obj_ids)
        K = np.asarray(K, np.float64)
        if K.ndim == 2:
            K = np.broadcast_to(K, (n, 3, 3))
        idx, _ = self.lookup(mu, obj_ids)
        valid = idx >= 0
        R = np.full((n, 3, 3), np.nan)
        t = np.full((n, 3), np.nan)
        if valid.any():
            j = idx[valid]
            R[valid] = self.R[j]
            if self.allocentric:
                R[valid] = to_camera(to_allocentric(self.R[j], self.K[j], self.bbox[j]), K[valid], np.asarray(bbox)[valid])
            t[valid] = lut_translation(self.t[j], self.bbox[j], self.K[j], np.asarray(bbox)[valid], K[valid])
        return R, t, valid

    def neighbours(
        self, mu: torch.Tensor | np.ndarray, obj_ids: np.ndarray, bbox: np.ndarray, K: np.ndarray, k: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The poses of the ``k`` nearest same-object training codes of N test crops, nearest first, as
        :meth:`estimate` gives the first: (R (N,k,3,3), t (N,k,3) mm, valid (N,k) bool; False where the
        codebook has fewer than k codes of that object). The refinement's candidates (:mod:`cvampose.refine`)."""
        obj_ids = np.asarray(obj_ids, np.int64).reshape(-1)
        n, k = len(obj_ids), max(1, int(k))
        K = np.broadcast_to(np.asarray(K, np.float64), (n, 3, 3)) if np.ndim(K) == 2 else np.asarray(K, np.float64)
        bbox = np.asarray(bbox, np.float64).reshape(n, 4)
        q = torch.as_tensor(np.asarray(mu) if not isinstance(mu, torch.Tensor) else mu)
        idx, _ = top_same_object(self.codes, self._obj_t, q, torch.as_tensor(obj_ids), k)
        idx = idx.cpu().numpy()
        valid = idx >= 0
        R = np.full((n, k, 3, 3), np.nan)
        t = np.full((n, k, 3), np.nan)
        rows, cols = np.nonzero(valid)
        if len(rows):
            j = idx[rows, cols]
            R_j = self.R[j]
            if self.allocentric:
                R_j = to_camera(to_allocentric(R_j, self.K[j], self.bbox[j]), K[rows], bbox[rows])
            R[rows, cols] = R_j
            t[rows, cols] = lut_translation(self.t[j], self.bbox[j], self.K[j], bbox[rows], K[rows])
        return R, t, valid
