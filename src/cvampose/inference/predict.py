"""The Predictor: an RGB image + 2D detections + K → 6-DoF poses, with a trained run's CVAE and heads.

Per detection: square crop of side max(w, h) around the box (the run's crop size and border mode), the CVAE
encoder's mean code ``mu`` (no sampling), the heads' rotation (6D → R), projected centre (c_x, c_y) px and
distance T_z mm, then ``T_x = (c_x − p_x) T_z / f_x``, ``T_y = (c_y − p_y) T_z / f_y`` (pinhole).
The detections of one image go through the networks in batches of up to :data:`PREDICT_CHUNK` under
``torch.inference_mode()``, so memory stays bounded however many boxes an image has.
``method="lut"`` replaces the heads by the AAE-style lookup table of :mod:`cvampose.baselines.lut`.
``backend="onnx"`` runs encoder + heads as the ONNX graph of :mod:`cvampose.inference.export` under ONNX Runtime
(CPU) instead of PyTorch, with the same cropping and decoding. ``refine=True`` (or the run's recipe) then
verifies candidate poses against the image with the objects' models and refines the best
(:mod:`cvampose.refine`, :mod:`cvampose.inference.refining`).
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import torch
from tqdm import tqdm

from cvampose.baselines.lut import LutBaseline
from cvampose.bop.images import check_image_size, read_rgb
from cvampose.bop.records import PoseEstimate
from cvampose.checks import check_intrinsics, finite_number, integer, is_integer, is_number, numbers_problem
from cvampose.data.crop import CropError, crop_and_resize
from cvampose.devices import resolve_device
from cvampose.errors import CvamInputError
from cvampose.inference.export import OnnxPoseSession, ensure_export
from cvampose.inference.refining import (
    Refinement,
    apply_result,
    dataset_model_paths,
    folder_model_paths,
    require_models,
    run_refine_settings,
    training_models_folder,
)
from cvampose.inference.rerank import rerank_rotations
from cvampose.models.heads import heads_poses
from cvampose.refine.config import RefineSettings
from cvampose.refine.pool import ImageJob, refine_images
from cvampose.run.folder import Run, heads_name

# Detections of one image that go through the networks together: an image with 100,000 boxes is cropped and
# encoded a chunk at a time (~3 MB of 64 px crops), not all at once. Real images have far fewer.
PREDICT_CHUNK = 256

__all__ = ["Predictor", "pinhole_translation"]


def pinhole_translation(centre: np.ndarray, tz: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N,2) projected centres px + (N,) distances mm + K (3,3) or (N,3,3) → t (N,3) mm by back-projection."""
    centre = np.asarray(centre, np.float64).reshape(-1, 2)
    tz = np.asarray(tz, np.float64).reshape(-1)
    K = np.asarray(K, np.float64)
    if K.ndim == 2:
        K = np.broadcast_to(K, (len(tz), 3, 3))
    tx = (centre[:, 0] - K[:, 0, 2]) * tz / K[:, 0, 0]
    ty = (centre[:, 1] - K[:, 1, 2]) * tz / K[:, 1, 1]
    return np.stack([tx, ty, tz], axis=1)


class Predictor:
    """Poses from crops: a run's CVAE (encoder) + pose heads (or the LUT baseline) on one device.

    ``objects`` are obj ids in label order; ``crop_size`` / ``border`` must be those the run was trained on.
    """

    def __init__(
        self,
        cvae: torch.nn.Module,
        heads: torch.nn.Module | None,
        coding: Any,
        objects: Sequence[int],
        crop_size: int,
        border: str = "pad",
        device: str | torch.device | None = None,
        lut: Any = None,
        method: str = "cvam",
        onnx_session: Any = None,
        rerank_lut: Any = None,
        refinement: Refinement | None = None,
    ) -> None:
        if method not in ("cvam", "lut"):
            raise ValueError(f"method must be 'cvam' or 'lut', not {method!r}")
        if onnx_session is not None and method != "cvam":
            raise ValueError("an ONNX session replaces the encoder and the heads: method must be 'cvam'")
        self.device = resolve_device(device)
        self.cvae = cvae.to(self.device).eval()
        self.heads = heads.to(self.device).eval() if heads is not None else None
        self.coding = coding
        self.objects = [int(o) for o in objects]
        self.label_of = {o: i for i, o in enumerate(self.objects)}
        self.crop_size = int(crop_size)
        self.border = border
        self.lut = lut
        self.method = method
        if onnx_session is not None and (onnx_session.objects != self.objects
                                         or int(onnx_session.meta["input_size"]) != self.crop_size):
            raise ValueError(f"the ONNX graph {onnx_session.path} is for objects {onnx_session.objects} at "
                             f"{onnx_session.meta['input_size']} px, not {self.objects} at {self.crop_size} px")
        self.onnx = onnx_session
        """An :class:`cvampose.inference.export.OnnxPoseSession` that ``predict`` uses instead of torch, or None."""
        self.backend = "torch" if onnx_session is None else "onnx"
        if rerank_lut is not None and (onnx_session is not None or method != "cvam"):
            raise ValueError("rerank_lut re-ranks the torch heads' grid rotations: method 'cvam', torch backend")
        self.rerank_lut = rerank_lut
        """A :class:`cvampose.baselines.lut.LutBaseline` whose candidates the grid head re-ranks
        (:mod:`cvampose.inference.rerank`, the heads' ``rotation_decoder: rerank``), or None: the head's own rotation."""
        self.refinement = refinement if refinement is not None else Refinement(RefineSettings())
        """:class:`cvampose.inference.refining.Refinement`: the settings (``refine`` on or off by default), the
        objects' model files and the codebook the refinement uses; :meth:`attach_models` sets the files."""
        self.last_refined = False
        """Whether the last :meth:`predict_many` refined its poses."""
        # heads / lut may be None for an encoder-only Predictor (encode_crops, reconstruct); predict() checks.

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_run(
        cls,
        run_dir: Run | str | Path,
        device: str | torch.device | None = None,
        heads: str = "heads",
        method: str = "cvam",
        backend: str = "torch",
        onnx_path: str | Path | None = None,
        models: str | Path | None = None,
        refine: RefineSettings | None = None,
    ) -> "Predictor":
        """Load ``RUN/config.json``, the best CVAE and ``RUN/<heads>/`` (or, for ``method="lut"``, the LUT) of the
        run folder ``run_dir`` (or a :class:`cvampose.run.folder.Run`).

        Refinement (:meth:`predict`'s ``refine``): ``refine`` settings (default: the ``refine`` section of the
        recipe the run was trained with: on for ``cpu``, off for ``paper``) and the objects' models from
        ``models`` (a BOP ``models/`` folder or PLY/OBJ meshes in mm), else from the ``models/`` of the dataset
        the run was trained on, where it still exists.

        ``device``: ``cpu``, ``cuda``, ``cuda:N`` or None (cuda if available), as the CLI's ``--device``
        (:func:`cvampose.devices.resolve_device`: another value, or CUDA that is not there, is a
        CvamInputError).

        ``backend="onnx"`` (CPU, ``method="cvam"`` only) runs :func:`cvampose.inference.export.ensure_export`'s graph:
        ``onnx_path`` if given (it must have been exported from this run's current weights), else
        ``RUN/export/<heads>.onnx``, exported there when missing or made from other weights.
        """
        dev = resolve_device(device)  # cpu, cuda, cuda:N or None; anything else: one CvamInputError line
        run = Run.open(run_dir)
        objects, crop_size, border = run.config.crop_values()
        decoder = "head"
        if method == "cvam":
            heads_name(heads)
            decoder = run.rotation_decoder(heads)
            if decoder == "rerank" and backend == "onnx":
                raise CvamInputError(run.heads_config_path(heads), "rotation_decoder",
                                     "'rerank' (the LUT's training poses re-ranked by the grid head) needs the "
                                     "torch backend, the ONNX graph ends at the head's own rotation: use "
                                     "--backend torch, or train heads with --rotation-decoder head (--heads NAME)")
        session = _onnx_session(run, heads, method, dev, backend, onnx_path)
        cvae = run.load_cvae(device=dev)
        head_module, coding, lut, rerank_lut = None, None, None, None
        if method == "cvam":
            head_module, coding = run.load_heads(heads, dev)
            if decoder == "rerank":
                if head_module.rotation.kind != "grid":
                    raise CvamInputError(run.heads_config_path(heads), "rotation_decoder", "'rerank' needs a grid "
                                         f"rotation head, this one is {head_module.rotation.kind!r}")
                rerank_lut = LutBaseline.from_run(run, device=dev)
        elif method == "lut":
            lut = LutBaseline.from_run(run, device=dev)
        else:
            raise CvamInputError(None, "method", f"must be 'cvam' or 'lut', not {method!r}")
        settings = refine if refine is not None else run_refine_settings(run)
        folder = Path(models) if models is not None else training_models_folder(run)
        paths = folder_model_paths(folder, objects) if folder is not None else {}
        codebook = (lambda: LutBaseline.from_run(run, device=dev)) if method == "cvam" else None  # noqa: E731
        return cls(cvae, head_module, coding, objects, crop_size, border, dev, lut=lut, method=method,
                   onnx_session=session, rerank_lut=rerank_lut, refinement=Refinement(settings, paths, codebook))

    def attach_models(self, models: str | Path | dict) -> None:
        """Refine with these models: a folder (a BOP ``models/``, or PLY/OBJ meshes in mm) or {obj_id: mesh file}."""
        paths = folder_model_paths(models, self.objects) if isinstance(models, (str, Path)) else models
        self.refinement = self.refinement.with_models(paths)

    # ------------------------------------------------------------------ networks
    def _labels_onehot(self, labels: np.ndarray) -> torch.Tensor:
        labels = torch.as_tensor(np.asarray(labels, np.int64), device=self.device)
        return torch.nn.functional.one_hot(labels, num_classes=len(self.objects)).float()

    def _to_input(self, images_uint8: np.ndarray) -> torch.Tensor:
        x = torch.as_tensor(np.ascontiguousarray(images_uint8), device=self.device)
        return x.permute(0, 3, 1, 2).float().div_(255.0)

    def encode_crops(self, images_uint8: np.ndarray, labels: np.ndarray, batch_size: int = 256) -> np.ndarray:
        """Mean latent codes (N, n) float32 of crops (N, S, S, 3) uint8 RGB with label indices (N,)."""
        images_uint8 = np.asarray(images_uint8)
        labels = np.asarray(labels, np.int64).reshape(-1)
        out = []
        with torch.inference_mode():
            for s in range(0, len(images_uint8), batch_size):
                mu, _ = self.cvae.encode(self._to_input(images_uint8[s : s + batch_size]),
                                         self._labels_onehot(labels[s : s + batch_size]))
                out.append(mu.float().cpu().numpy())
        if not out:
            return np.zeros((0, 0), np.float32)
        return np.concatenate(out)

    def reconstruct(self, images_uint8: np.ndarray, labels: np.ndarray, batch_size: int = 64) -> np.ndarray:
        """Decoder output at z = mu for crops (N, S, S, 3) uint8 with label indices (N,) → (N, S, S, 3) uint8."""
        images_uint8 = np.asarray(images_uint8)
        labels = np.asarray(labels, np.int64).reshape(-1)
        out = []
        with torch.inference_mode():
            for s in range(0, len(images_uint8), batch_size):
                y = self._labels_onehot(labels[s : s + batch_size])
                mu, _ = self.cvae.encode(self._to_input(images_uint8[s : s + batch_size]), y)
                rec = self.cvae.decode(mu, y).float().clamp(0, 1)
                out.append((rec.permute(0, 2, 3, 1).cpu().numpy() * 255.0 + 0.5).astype(np.uint8))
        if not out:
            return np.zeros((0, self.crop_size, self.crop_size, 3), np.uint8)
        return np.concatenate(out)

    def _poses_from_codes(
        self, mu: torch.Tensor, labels: np.ndarray, obj_ids: np.ndarray, bbox: np.ndarray, K: np.ndarray,
        image_wh: tuple[int, int],
    ) -> tuple[np.ndarray, np.ndarray]:
        """Heads (or LUT) on a batch of codes → R (B,3,3), t (B,3) mm (NaN rows where no pose)."""
        if self.method == "lut":
            if self.lut is None:
                raise ValueError("this Predictor has no LUT codebook (build it with method='lut')")
            R, t, _ = self.lut.estimate(mu, obj_ids, bbox, K)
            return R, t
        if self.heads is None:
            raise ValueError("this Predictor has no heads (an encoder-only Predictor cannot predict poses)")
        y = self._labels_onehot(labels)
        R, _, t = heads_poses(self.heads, self.coding, mu, y, bbox, K)
        if self.rerank_lut is not None:
            dtype = next(self.heads.parameters()).dtype
            logits = self.heads.rotation(mu.to(dtype), y.to(dtype))
            R = rerank_rotations(logits, self.heads.rotation.grid_quats, self.rerank_lut, self.coding, mu, obj_ids,
                                 bbox, K)
        return R, t

    # ------------------------------------------------------------------ prediction
    def predict(self, rgb: np.ndarray, detections: Iterable[dict], K: np.ndarray, hypotheses: int = 0,
                refine: bool | None = None) -> list[dict]:
        """Poses for one image: rgb H×W×3 uint8, detections [{obj_id, bbox [x,y,w,h], score}], K 3×3.

        Returns [{obj_id, score, R (3,3), t (3,) mm, bbox (4,)}] in input order; unknown objects and boxes
        that cannot be cropped (empty, non-finite, tiny, huge, outside) are skipped, each with one
        ``warnings.warn``. A detection of the wrong type (not a dict, a non-integer obj_id, a bbox that is not
        4 numbers, a score that is not a finite number), a bad K or a non-finite network output is a
        :class:`CvamInputError` naming ``detections[i].field``.

        ``hypotheses=K`` (1 to :meth:`max_hypotheses`, a Python or numpy integer; the cvam method on the torch
        backend) adds to every pose ``"hypotheses"``: the first K of one ranking of the rotation head's
        distinct rotations, as ``[{R, t, probability}]`` (t is the one translation of the centre and distance
        heads), so K = 3 is the first 3 of K = 10 and the first is the pose's own R. A grid head ranks its
        modes by their peak cell's probability and gives each its mass (which need not decrease along the
        ranking), a hypotheses head its hypotheses by confidence, a regression head its one rotation at
        probability 1. Heads whose rotation decoder is ``rerank`` give the grid head's modes too, so their
        first hypothesis is the grid head's own rotation, not the re-ranked LUT pose ``R``.

        ``refine`` (default: the refinement settings' ``refine``, see :meth:`from_run`; True needs the objects'
        models, :meth:`attach_models`) verifies candidate poses (:mod:`cvampose.inference.candidates`)
        against the image with the object's model and refines the best (:mod:`cvampose.refine`): ``R`` and
        ``t`` are then the refined pose, ``unrefined`` holds the heads' (or the LUT's) ``{R, t}`` and
        ``refine`` says what was done (``score``, the candidate ``source`` it started from, ``skipped``: why a
        pose was left as it came, ``renders``, ``seconds``). Hypotheses stay the rotation head's.
        """
        refine = self._refine_wanted(refine)
        poses = self._image_poses(rgb, detections, K, hypotheses, refine)
        if refine and poses:
            results = self.refinement.refine_here(rgb, K, [p["bbox"] for p in poses], [p["obj_id"] for p in poses],
                                                  [p.pop("candidates") for p in poses])
            poses = [apply_result(p, r) for p, r in zip(poses, results)]
        return poses

    def _image_poses(self, rgb: np.ndarray, detections: Iterable[dict], K: np.ndarray, hypotheses: int,
                     candidates: bool) -> list[dict]:
        """:meth:`predict` without refinement, each pose with its refinement ``candidates`` where asked."""
        hypotheses = self.check_hypotheses(hypotheses)
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise CvamInputError(None, "rgb", f"expected an H×W×3 uint8 image, got {rgb.dtype} {rgb.shape}")
        K = check_intrinsics(K, None, "K")
        if isinstance(detections, (str, bytes, dict)) or not isinstance(detections, Iterable):
            raise CvamInputError(None, "detections", f"expected a list of dicts, got {type(detections).__name__}")
        parsed = [_parse_detection(i, det) for i, det in enumerate(detections)]  # every detection checked first
        out: list[dict] = []
        for c0 in range(0, len(parsed), PREDICT_CHUNK):  # memory bounded by the chunk, not the detections
            out.extend(self._predict_chunk(rgb, parsed[c0:c0 + PREDICT_CHUNK], c0, K, hypotheses, candidates))
        return out

    def _refine_wanted(self, refine: Any) -> bool:
        """Whether :meth:`predict` refines: ``refine`` (a bool), or None for the settings' choice, which is off
        (with a logged note) where no model is known; True on the ONNX backend or without models is a
        CvamInputError."""
        if refine is None:
            want = bool(self.refinement.settings.refine) and self.onnx is None
            if want and not self.refinement.model_paths:
                if not getattr(self, "_noted_no_models", False):
                    self._noted_no_models = True
                    logging.getLogger(__name__).warning(
                        "the refinement settings refine, but no object models are known: poses are not refined "
                        "(Predictor.from_run(run, models=FOLDER) or predictor.attach_models(FOLDER))")
                return False
            return want
        if not isinstance(refine, (bool, np.bool_)):
            raise CvamInputError(None, "refine", f"expected True, False or None, got {refine!r:.40}")
        if refine and self.onnx is not None:
            raise CvamInputError(None, "refine", "the refinement's candidates come from the torch heads: use the "
                                 "torch backend, or refine=False")
        if refine and not self.refinement.model_paths:
            raise CvamInputError(None, "refine", "needs the objects' models: Predictor.from_run(run, models=FOLDER) "
                                 "or predictor.attach_models(FOLDER)")
        return bool(refine)

    def _predict_chunk(self, rgb: np.ndarray, parsed: list[tuple[int, np.ndarray, float]], first: int,
                       K: np.ndarray, hypotheses: int, candidates: bool = False) -> list[dict]:
        """:meth:`predict` on detections ``first, first + 1, ...`` (parsed): crops, codes and poses (and with
        ``candidates`` each pose's refinement candidates)."""
        kept: list[dict] = []
        crops, labels = [], []
        for i, (obj, box, score) in enumerate(parsed, start=first):
            if obj not in self.label_of:
                warnings.warn(f"detection {i}: obj_id {obj} is not one of the run's objects {self.objects}; skipped")
                continue
            try:
                crop = crop_and_resize(rgb, box, self.crop_size, border=self.border)
            except CropError as exc:
                warnings.warn(f"detection {i} (obj {obj}): {exc}; skipped")
                continue
            crops.append(crop)
            labels.append(self.label_of[obj])
            kept.append({"obj_id": obj, "score": score, "bbox": box, "index": i})
        if not kept:
            return []
        labels_a = np.asarray(labels, np.int64)
        obj_ids = np.asarray([d["obj_id"] for d in kept], np.int64)
        boxes = np.stack([d["bbox"] for d in kept])
        hyps, cands = None, None
        if self.onnx is not None:
            R, _, t = self.onnx.poses(np.stack(crops), labels_a, boxes, K)
        else:
            with torch.inference_mode():
                x = self._to_input(np.stack(crops))
                mu, _ = self.cvae.encode(x, self._labels_onehot(labels_a))
                R, t = self._poses_from_codes(mu.float(), labels_a, obj_ids, boxes, K, (rgb.shape[1], rgb.shape[0]))
                hyps = self._hypotheses_from_codes(mu.float(), labels_a, boxes, K, t, hypotheses) if hypotheses else None
                cands = (self.refinement.candidates(self, mu.float(), labels_a, obj_ids, boxes, K, R, t)
                         if candidates else None)
        out = []
        for j, d in enumerate(kept):
            i = d.pop("index")
            if not (np.all(np.isfinite(R[j])) and np.all(np.isfinite(t[j]))):
                raise CvamInputError(None, f"detections[{i}]", f"the networks gave a non-finite pose for obj "
                                     f"{d['obj_id']} at box {d['bbox'].tolist()}: the run's weights or head coding "
                                     "are broken")
            out.append({**d, "R": np.asarray(R[j], np.float64), "t": np.asarray(t[j], np.float64)})
            if hyps is not None:
                out[-1]["hypotheses"] = hyps[j]
            if cands is not None:
                out[-1]["candidates"] = cands[j]
        return out

    def check_hypotheses(self, hypotheses: Any, flag: str = "hypotheses") -> int:
        """``hypotheses`` as an int from 0 to :meth:`max_hypotheses`, else a CvamInputError naming ``flag``
        (before any work): a Python or numpy integer, on the cvam method and the torch backend."""
        k = integer(hypotheses, flag, low=0)
        if k and (self.method != "cvam" or self.onnx is not None):
            raise CvamInputError(None, flag, "pose hypotheses come from the rotation head: use the cvam "
                                 "method on the torch backend")
        if k and self.heads is None:
            raise ValueError("this Predictor has no heads (an encoder-only Predictor cannot predict poses)")
        if k:
            head = self.heads.rotation
            grid = f" of {len(head.grid_quats):,} cells" if head.kind == "grid" else ""
            integer(k, flag, high=head.max_hypotheses,
                    why_high=f"the distinct rotations this run's {head.kind} rotation head{grid} gives")
        return k

    def max_hypotheses(self) -> int:
        """The most hypotheses :meth:`predict` gives per pose (0 where it gives none: the LUT, ONNX)."""
        if self.method != "cvam" or self.onnx is not None or self.heads is None:
            return 0
        return self.heads.rotation.max_hypotheses

    def _hypotheses_from_codes(self, mu: torch.Tensor, labels: np.ndarray, bbox: np.ndarray, K: np.ndarray,
                               t: np.ndarray, k: int) -> list[list[dict]]:
        """Per row the first ``k`` rotations of the rotation head's ranking, decoded to R_m2c like the chosen one."""
        p = next(self.heads.parameters())
        raw = self.heads.rotation(mu.to(p.dtype), self._labels_onehot(labels).to(p.dtype))
        R_k, prob = self.heads.rotation.hypotheses(raw, k)
        R_k, prob = R_k.double().cpu().numpy(), prob.double().cpu().numpy()
        n = len(labels)
        bbox_k = np.repeat(np.asarray(bbox, np.float64).reshape(n, 1, 4), k, axis=1).reshape(-1, 4)
        K_k = np.broadcast_to(np.asarray(K, np.float64), (n, 3, 3)) if np.ndim(K) == 2 else np.asarray(K)
        K_k = np.repeat(K_k[:, None], k, axis=1).reshape(-1, 3, 3)
        R_cam = np.asarray(self.coding.decode_rotation(R_k.reshape(-1, 3, 3), bbox_k, K_k)).reshape(n, k, 3, 3)
        return [[{"R": R_cam[i, j], "t": np.asarray(t[i], np.float64), "probability": float(prob[i, j])}
                 for j in range(k)] for i in range(n)]

    def predict_many(
        self,
        dataset: Any,
        detections: Sequence[Any],
        progress: bool = True,
        score_min: float | None = None,
        hypotheses: int = 0,
        hypotheses_out: list | None = None,
        refine: bool | None = None,
        workers: int = 1,
        unrefined_out: list | None = None,
    ) -> list:
        """Poses for a whole split: ``dataset`` a BopDataset, ``detections`` a list of Detection records.

        Per image: every detection whose obj_id is one of the run's objects (and score ≥ ``score_min``),
        sorted by decreasing score. Returns PoseEstimate records; ``time`` = seconds spent on that image
        (reading it, cropping, the networks, decoding, and the refinement's seconds of its detections; not the
        detector's time), the same for all rows. With ``hypotheses=K``, ``hypotheses_out`` (a list) receives
        per estimate, in the same order, its K hypotheses as :meth:`predict` gives them.

        ``refine`` (as :meth:`predict`'s) refines with the dataset's own ``models/`` over ``workers`` processes;
        ``unrefined_out`` (a list) then receives the unrefined estimates in the same order.
        """
        hypotheses = self.check_hypotheses(hypotheses)
        finite_number(score_min, "score_min", allow_none=True)  # a numpy number yes, a string no
        if hypotheses and hypotheses_out is None:
            raise ValueError("hypotheses: pass a list as hypotheses_out to receive them")
        per_image: dict[tuple[int, int], list] = {}
        for det in detections:
            if int(det.obj_id) not in self.label_of:
                continue
            if score_min is not None and float(det.score) < score_min:
                continue
            per_image.setdefault((int(det.scene_id), int(det.im_id)), []).append(det)
        refinement = self.refinement
        if refine is None or refine:  # the dataset's models are the ones its images show
            refinement = refinement.with_models(dataset_model_paths(dataset, self.objects))
            if refine:
                require_models(refinement, sorted({int(d.obj_id) for dets in per_image.values() for d in dets}),
                               str(dataset.root / "models"))
        saved, self.refinement = self.refinement, refinement
        try:
            refine = self._refine_wanted(refine)
            self.last_refined = refine
            images = self._split_poses(dataset, per_image, hypotheses, refine, progress)
        finally:
            self.refinement = saved
        if refine:
            jobs = [ImageJob(str(path), K, [(p["bbox"], p["obj_id"], p.pop("candidates")) for p in poses])
                    for _, path, K, poses, _ in images]
            results = refine_images(jobs, refinement.model_paths, refinement.settings, workers)
            bar = tqdm(total=sum(len(j.detections) for j in jobs), desc=f"refine ({self.method})", unit="det",
                       disable=not progress)
            refined = []
            for (key, path, K, poses, seconds), res in zip(images, results):
                bar.update(len(res))
                refined.append((key, path, K, [apply_result(p, r) for p, r in zip(poses, res)],
                                seconds + sum(r.seconds for r in res)))
            bar.close()
            images = refined
        estimates: list = []
        for key, _, _, poses, seconds in images:
            for p in poses:
                estimates.append(PoseEstimate(scene_id=key[0], im_id=key[1], obj_id=p["obj_id"], score=p["score"],
                                              R_m2c=p["R"], t_m2c=p["t"], time=seconds))
                if unrefined_out is not None:
                    plain = p.get("unrefined", p)
                    unrefined_out.append(PoseEstimate(scene_id=key[0], im_id=key[1], obj_id=p["obj_id"],
                                                      score=p["score"], R_m2c=plain["R"], t_m2c=plain["t"],
                                                      time=seconds))
                if hypotheses:
                    hypotheses_out.append(p["hypotheses"])
        return estimates

    def _split_poses(self, dataset: Any, per_image: dict, hypotheses: int, candidates: bool,
                     progress: bool) -> list[tuple]:
        """Per image (sorted by key): (key, image path, K, unrefined poses (with candidates where asked),
        seconds spent on it)."""
        known = set(dataset.images())
        out = []
        for key in tqdm(sorted(per_image), desc=f"predict ({self.method})", unit="img", disable=not progress):
            if key not in known:
                raise CvamInputError(None, "detections", f"scene {key[0]} image {key[1]} is not in the "
                                     f"{dataset.split} split of {dataset.root}")
            dets = sorted(per_image[key], key=lambda d: -float(d.score))
            t0 = time.perf_counter()
            rgb_path = dataset.rgb_path(*key)
            rgb = read_rgb(rgb_path)
            check_image_size(rgb, dataset.camera.width, dataset.camera.height, rgb_path)
            K = dataset.annotations(*key).camera.K
            poses = self._image_poses(rgb, [{"obj_id": d.obj_id, "bbox": d.bbox_xywh, "score": d.score} for d in dets],
                                      K, hypotheses, candidates)
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            out.append((key, rgb_path, K, poses, time.perf_counter() - t0))
        return out


def _parse_detection(i: int, det: Any) -> tuple[int, np.ndarray, float]:
    """(obj_id, bbox (4,) float64, score) of detection ``i``; a wrong type is a CvamInputError naming
    ``detections[i].field`` (an empty or non-finite box is left to the crop, which skips it with a warning)."""
    if not isinstance(det, dict):
        raise CvamInputError(None, f"detections[{i}]", f"expected a dict with obj_id, bbox, score, got "
                             f"{type(det).__name__}")
    obj = det.get("obj_id")
    if not is_integer(obj) and not (isinstance(obj, (float, np.floating)) and float(obj).is_integer()):
        raise CvamInputError(None, f"detections[{i}].obj_id", f"expected an integer, got {obj!r:.40}")
    raw = det.get("bbox")
    problem = numbers_problem(raw)  # numpy numbers yes, strings no: the package's one rule (cvampose.checks)
    if problem is not None:
        raise CvamInputError(None, f"detections[{i}].bbox", f"expected 4 numbers [x, y, w, h], got {raw!r:.40}")
    box = np.asarray(raw, dtype=np.float64).reshape(-1)
    if box.shape != (4,):
        raise CvamInputError(None, f"detections[{i}].bbox", f"expected 4 numbers [x, y, w, h], got {box.size}")
    score = det.get("score", 1.0)
    if not is_number(score) or not math.isfinite(float(score)):
        raise CvamInputError(None, f"detections[{i}].score", f"expected a finite number, got {score!r:.40}")
    return int(obj), box, float(score)


def _onnx_session(run: Run, heads: str, method: str, device: torch.device, backend: str,
                  onnx_path: str | Path | None):
    """The OnnxPoseSession of ``backend="onnx"`` (None for torch); wrong combinations are CvamInputErrors."""
    if backend == "torch":
        if onnx_path is not None:
            raise CvamInputError(None, "--onnx", "needs --backend onnx")
        return None
    if backend != "onnx":
        raise CvamInputError(None, "--backend", f"must be 'torch' or 'onnx', not {backend!r}")
    if method != "cvam":
        raise CvamInputError(None, "--backend", "onnx runs the regression heads: use it with --method cvam")
    if device.type != "cpu":
        raise CvamInputError(None, "--backend", f"onnx runs on the CPU (ONNX Runtime), not on {device}")
    return OnnxPoseSession(ensure_export(run, heads, onnx_path))
