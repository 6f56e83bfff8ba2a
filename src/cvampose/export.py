"""ONNX export of a run: the CVAE encoder and the three pose heads as one graph, plus how to decode it.

Graph ``FILE.onnx`` (opset :data:`OPSET`, batch dimension dynamic, float32):

* inputs ``crops`` (B, 3, S, S): RGB crops (the run's square crop of the box, resized to S) as uint8 / 255,
  NCHW; ``labels`` (B, L): one-hot object labels, column i = ``objects[i]``; ``box_features`` (B, 4): the
  heads' standardised box features, :meth:`cvampose.models.coding.HeadCoding.encode_inputs` (the distance
  head reads its last two columns).
* outputs ``rot6d`` (B, 6): the rotation head's 6D code (two columns, Gram-Schmidt, in the coding's
  rotation frame); ``centre`` (B, 2) and ``distance`` (B, 1): standardised centre and distance codes.

The encoder's mean code mu feeds the heads (no sampling); the decoder is not exported. ``FILE.json`` holds
the HeadCoding, the rotation frame, the objects in label order, the crop size, border and normalisation, and
the SHA-256 of the run's weight files the graph was made from (so a stale export is detected).
:class:`OnnxPoseSession` runs a file with ONNX Runtime and decodes it exactly as :class:`Predictor` does.

Exporter: torch's TorchScript-based exporter (``torch.onnx.export(..., dynamo=False)``); torch 2.13's default
dynamo exporter needs the ``onnxscript`` package, which the graph (convs, SiLU, BatchNorm, linear layers,
concatenations) does not need.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cvampose.errors import CvamInputError
from cvampose.fileio import atomic_path, read_json, write_json

__all__ = ["PoseGraph", "export_onnx", "ensure_export", "parity_check", "OnnxPoseSession", "read_description", "sources_of",
           "OPSET", "INPUTS", "OUTPUTS"]

OPSET = 17
INPUTS = ("crops", "labels", "box_features")
OUTPUTS = ("rot6d", "centre", "distance")
FORMAT = "cvampose-onnx-1"


class PoseGraph(torch.nn.Module):
    """The exported module: ``forward(crops, labels, box_features) -> (rot6d, centre, distance)``, the
    encoder's mean code through the three heads (:meth:`cvampose.models.heads.PoseHeads.predict`)."""

    def __init__(self, cvae: torch.nn.Module, heads: torch.nn.Module) -> None:
        super().__init__()
        self.encoder = cvae.encoder
        self.heads = heads

    def forward(self, crops: torch.Tensor, labels: torch.Tensor, box_features: torch.Tensor):
        mu, _ = self.encoder(crops, labels)
        out = self.heads.predict(mu, box_features, labels)
        return out["r6"], out["centre"], out["dist"]


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sources_of(run_dir: str | Path, heads: str = "heads") -> dict[str, str]:
    """SHA-256 of the weight and config files an export of ``run_dir`` is made from."""
    run = Path(run_dir)
    files = {"config.json": run / "config.json", "cvae/model.safetensors": run / "cvae" / "model.safetensors",
             f"{heads}/model.safetensors": run / heads / "model.safetensors",
             f"{heads}/config.json": run / heads / "config.json"}
    for name, p in files.items():
        if not p.is_file():
            raise CvamInputError(p, None, f"missing: the run has no {name}")
    return {name: _sha256(p) for name, p in files.items()}


_FEATURES = {
    "normalized": "f = [(x + w/2 - K[0,2]) / K[0,0], (y + h/2 - K[1,2]) / K[1,1], w / K[0,0], h / K[1,1]] "
                  "for bbox_xywh = [x, y, w, h] px",
    "paper": "f = [x, y, w, h] px (bbox_xywh)",
}
_DECODE = {
    "normalized": "s = max(w, h); (c_x, c_y) = (x + w/2 + c[0] s, y + h/2 + c[1] s) px; "
                  "T_z = d (K[0,0] + K[1,1]) / 2 / s mm",
    "paper": "(c_x, c_y) = c px; T_z = d mm",
}


def _description(predictor: Any, cvae_cfg: Any) -> dict[str, Any]:
    """The JSON that says how to feed and decode the graph."""
    from cvampose.train.checkpoint import coding_to_dict

    coding = predictor.coding
    s, L = predictor.crop_size, len(predictor.objects)
    return {
        "format": FORMAT,
        "opset": OPSET,
        "inputs": {
            "crops": {"shape": ["batch", 3, s, s], "dtype": "float32",
                      "meaning": "RGB crop, uint8 / 255 (range [0, 1]), channels first"},
            "labels": {"shape": ["batch", L], "dtype": "float32", "meaning": "one-hot label, column i = objects[i]"},
            "box_features": {"shape": ["batch", 4], "dtype": "float32",
                             "meaning": "HeadCoding.encode_inputs(bbox_xywh, K)[0]: the raw features of "
                                        "coding.mode, minus coding.feat_mean, divided by coding.feat_std"},
        },
        "outputs": {
            "rot6d": {"shape": ["batch", 6], "meaning": "6D rotation (Zhou et al.: two columns, Gram-Schmidt) "
                                                        "in the rotation_frame"},
            "centre": {"shape": ["batch", 2], "meaning": "standardised centre code: HeadCoding.decode_outputs"},
            "distance": {"shape": ["batch", 1], "meaning": "standardised distance code: HeadCoding.decode_outputs"},
        },
        "objects": list(predictor.objects),
        "input_size": s,
        "crop": {"border": predictor.border, "square": "side max(w, h) around the box centre, resized to "
                 "input_size (cvampose.data.crop.crop_and_resize)"},
        "normalisation": {"scale": 1.0 / 255.0, "mean": [0.0, 0.0, 0.0], "std": [1.0, 1.0, 1.0],
                          "channel_order": "RGB", "layout": "NCHW"},
        "rotation_frame": coding.rotation,
        "coding": coding_to_dict(coding),
        "box_features_formula": _FEATURES[coding.mode] + " then (f - coding.feat_mean) / coding.feat_std",
        "decode": [
            "R_out = rot6d_to_rotmat(rot6d): columns a = normalise(r[0:3]), b = normalise(r[3:6] - (a.r[3:6]) a), "
            "c = a x b (cvampose.models.rotation)",
            "R_m2c = R_out if rotation_frame == 'camera' else view_ray_rotation(K, bbox) @ R_out: the smallest "
            "rotation turning the optical axis onto the ray through the box centre (cvampose.models.view_ray)",
            "c = centre * coding.centre_std + coding.centre_mean; d = distance * coding.distance_std + "
            "coding.distance_mean",
            _DECODE[coding.mode],
            "t_m2c = [(c_x - K[0,2]) T_z / K[0,0], (c_y - K[1,2]) T_z / K[1,1], T_z] mm "
            "(all of it: HeadCoding.from_dict(coding).decode_outputs(bbox_xywh, K, centre, distance))",
        ],
        "latent_dim": int(cvae_cfg.latent_dim),
        "cvae_preset_config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(cvae_cfg).items()},
    }


def _export_graph(graph: torch.nn.Module, args: tuple, path: Path) -> None:
    """torch.onnx.export with the TorchScript exporter; a missing ``onnx`` package is a one-line error."""
    try:
        torch.onnx.export(graph, args, str(path), dynamo=False, input_names=list(INPUTS),
                          output_names=list(OUTPUTS), dynamic_axes={n: {0: "batch"} for n in (*INPUTS, *OUTPUTS)},
                          opset_version=OPSET, do_constant_folding=True)
    except ModuleNotFoundError as exc:
        raise CvamInputError(None, "export", f"needs the {exc.name!r} package: pip install 'cvampose[onnx]'") from None


def export_onnx(run_dir: str | Path, out_path: str | Path, heads: str = "heads") -> dict[str, Any]:
    """Export ``RUN`` (best CVAE encoder + ``RUN/<heads>``) to ``out_path`` (.onnx) and ``out_path`` .json.

    Both files are written atomically (graph first, description last). Returns the description.
    """
    import warnings

    from cvampose import __version__
    from cvampose.predict import Predictor

    out = Path(out_path)
    if out.suffix.lower() != ".onnx":
        raise CvamInputError(out, None, "the output file must end in .onnx")
    sources = sources_of(run_dir, heads)
    pred = Predictor.from_run(run_dir, device="cpu", heads=heads)
    graph = PoseGraph(pred.cvae, pred.heads).eval()
    s, L = pred.crop_size, len(pred.objects)
    args = (torch.rand(2, 3, s, s), torch.eye(L)[torch.arange(2) % L], torch.randn(2, 4))
    with atomic_path(out) as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        _export_graph(graph, args, tmp)
    desc = _description(pred, pred.cvae.config)
    desc.update(sources=sources, run=str(Path(run_dir).resolve()), heads=heads, onnx=out.name,
                onnx_sha256=_sha256(out), tool_version=f"cvampose {__version__}", torch_version=torch.__version__)
    write_json(out.with_suffix(".json"), desc)
    return desc


def _ort():
    try:
        import onnxruntime
    except ImportError:
        raise CvamInputError(None, "--backend", "onnx needs ONNX Runtime: pip install 'cvampose[onnx]'") from None
    return onnxruntime


class OnnxPoseSession:
    """An exported graph under ONNX Runtime (CPU), fed and decoded as its JSON says."""

    def __init__(self, onnx_path: str | Path, threads: int | None = None) -> None:
        from cvampose.models.coding import HeadCoding

        ort = _ort()
        self.path = Path(onnx_path)
        self.meta = read_description(self.path)
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = int(threads)
        self.session = ort.InferenceSession(str(self.path), opts, providers=["CPUExecutionProvider"])
        self.coding = HeadCoding.from_dict(self.meta["coding"])
        self.objects = [int(o) for o in self.meta["objects"]]

    def run_codes(self, crops: np.ndarray, labels_onehot: np.ndarray, box_features: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Raw graph outputs (rot6d (B,6), centre (B,2), distance (B,1)) for float32 inputs."""
        feed = {"crops": np.ascontiguousarray(crops, np.float32),
                "labels": np.ascontiguousarray(labels_onehot, np.float32),
                "box_features": np.ascontiguousarray(box_features, np.float32)}
        r6, centre, dist = self.session.run(list(OUTPUTS), feed)
        return r6, centre, dist

    def poses(self, crops_uint8: np.ndarray, labels: np.ndarray, bbox_xywh: np.ndarray, K: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Crops (B,S,S,3) uint8 RGB, label indices (B,), boxes (B,4) px, K → R_m2c (B,3,3), centre (B,2) px,
        t_m2c (B,3) mm, float64, decoded as :func:`cvampose.predict._run_heads` decodes the torch heads."""
        from cvampose.models.rotation import rot6d_to_rotmat

        x = np.asarray(crops_uint8, np.float32).transpose(0, 3, 1, 2) / np.float32(255.0)
        y = np.eye(len(self.objects), dtype=np.float32)[np.asarray(labels, np.int64)]
        bbox = np.asarray(bbox_xywh, np.float64).reshape(-1, 4)
        feat, _ = self.coding.encode_inputs(bbox, np.asarray(K, np.float64))
        r6, centre, dist = self.run_codes(x, y, feat)
        R = self.coding.decode_rotation(rot6d_to_rotmat(torch.as_tensor(r6).double()).numpy(), bbox, K)
        c, t = self.coding.decode_outputs(bbox, K, centre.astype(np.float64), dist.astype(np.float64))
        return R, np.asarray(c, np.float64), np.asarray(t, np.float64)


def read_description(onnx_path: str | Path) -> dict[str, Any]:
    """``FILE.json`` of an exported ``FILE.onnx``; a missing or foreign file is a CvamInputError."""
    onnx_path = Path(onnx_path)
    if not onnx_path.is_file():
        raise CvamInputError(onnx_path, None, "ONNX file not found (cvampose export RUN --out FILE.onnx)")
    jpath = onnx_path.with_suffix(".json")
    if not jpath.is_file():
        raise CvamInputError(jpath, None, "missing: the description written next to the .onnx by cvampose export")
    meta = read_json(jpath)
    if meta.get("format") != FORMAT:
        raise CvamInputError(jpath, "format", f"expected {FORMAT!r} (a file written by cvampose export)")
    for key in ("coding", "objects", "input_size", "sources"):
        if key not in meta:
            raise CvamInputError(jpath, key, "missing")
    return meta


def ensure_export(run_dir: str | Path, heads: str = "heads", onnx_path: str | Path | None = None) -> Path:
    """An ONNX file of the run's current weights: ``onnx_path`` (checked, never overwritten: exported from
    other weights → CvamInputError) or ``RUN/export/<heads>.onnx`` (exported when missing or stale)."""
    sources = sources_of(run_dir, heads)
    if onnx_path is not None:
        meta = read_description(onnx_path)
        if meta.get("sources") != sources:
            raise CvamInputError(Path(onnx_path).with_suffix(".json"), "sources",
                                 f"exported from other weights than {run_dir}/{heads}: export it again")
        return Path(onnx_path)
    path = Path(run_dir) / "export" / f"{heads}.onnx"
    try:
        fresh = read_description(path).get("sources") == sources
    except CvamInputError:
        fresh = False
    if not fresh:
        export_onnx(run_dir, path, heads)
    return path


def parity_check(run_dir: str | Path, onnx_path: str | Path, heads: str = "heads", n: int = 4,
                 seed: int = 0) -> float | None:
    """Largest absolute difference between the ONNX graph (ONNX Runtime) and PyTorch on ``n`` random crops,
    labels and box features, over all three outputs; None when ONNX Runtime is not installed."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return None
    from cvampose.predict import Predictor

    pred = Predictor.from_run(run_dir, device="cpu", heads=heads)
    g = torch.Generator().manual_seed(seed)
    s, L = pred.crop_size, len(pred.objects)
    x = torch.rand(n, 3, s, s, generator=g)
    y = torch.eye(L)[torch.randint(0, L, (n,), generator=g)]
    f = torch.randn(n, 4, generator=g)
    with torch.inference_mode():
        ref = PoseGraph(pred.cvae, pred.heads).eval()(x, y, f)
    got = OnnxPoseSession(onnx_path).run_codes(x.numpy(), y.numpy(), f.numpy())
    return float(max(np.abs(a.numpy() - b).max() for a, b in zip(ref, got)))
