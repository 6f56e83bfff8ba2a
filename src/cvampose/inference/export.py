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
import logging
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cvampose import interrupts
from cvampose.checks import check_output_file
from cvampose.devices import resolve_device
from cvampose.errors import CvamInputError
from cvampose.fileio import atomic_path, read_json, write_json
from cvampose.models.coding import HeadCoding
from cvampose.models.rotation import rot6d_to_rotmat
from cvampose.run.checkpoint import coding_to_dict
from cvampose.run.folder import Run, heads_name
from cvampose.version import __version__

__all__ = ["PoseGraph", "export_onnx", "ensure_export", "parity_check", "OnnxPoseSession", "read_description", "sources_of",
           "OPSET", "INPUTS", "OUTPUTS"]

OPSET = 17
INPUTS = ("crops", "labels", "box_features")
OUTPUTS = ("rot6d", "centre", "distance")
FORMAT = "cvampose-onnx-1"
log = logging.getLogger(__name__)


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


def sources_of(run_dir: Run | str | Path, heads: str = "heads") -> dict[str, str]:
    """SHA-256 of the weight and config files an export of ``run_dir`` is made from
    (:meth:`cvampose.run.folder.Run.export_sources`), by their path inside the run folder."""
    files = Run.at(run_dir).export_sources(heads)
    for name, p in files.items():
        if not p.is_file():
            raise CvamInputError(p, None, f"missing: the run has no {name}")
    return {name: _sha256(p) for name, p in files.items()}


def _is_own_description(path: Path) -> bool:
    try:
        return read_json(path).get("format") == FORMAT
    except CvamInputError:
        return False


def check_export_output(run_dir: Run | str | Path, out: Path, flag: str = "--out") -> None:
    """Refuse, before any work, an export that would replace an input or a file it did not write: ``out`` or
    its ``.json`` equal to (or inside) the run's own files, its store or the dataset the store was cut from
    (:meth:`cvampose.run.folder.Run.inputs`), and an existing ``.json`` / ``.onnx`` pair that is not an earlier
    export (``--out DATA/models/models_info.onnx`` would replace the dataset's models_info.json)."""
    run = Run.at(run_dir)
    companion = out.with_suffix(".json")
    check_output_file(out, flag, inputs=run.inputs(with_export=False), companions=(companion,))
    if out.parent.resolve() == run.export_dir.resolve():
        return  # the run's own export folder: a damaged earlier export there is replaced (ensure_export)
    if companion.exists() and not _is_own_description(companion):
        raise CvamInputError(out, flag, f"writes {companion.name} beside it, which exists and is not an export "
                             "description (cvampose export would replace it); choose another --out name")
    if out.exists() and not _is_own_description(companion):
        raise CvamInputError(out, flag, "exists and was not written by cvampose export (no description "
                             f"{companion.name} beside it); choose another --out name")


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


@dataclass(frozen=True)
class RunNetworks:
    """A run's best CVAE and trained heads on one device, with what the graph is made for."""

    cvae: torch.nn.Module
    heads: torch.nn.Module
    coding: Any
    objects: list[int]
    crop_size: int
    border: str
    device: torch.device


def load_run_networks(run_dir: Run | str | Path, heads: str = "heads",
                      device: str | torch.device | None = "cpu") -> RunNetworks:
    """``RUN/config.json`` (checked as :meth:`cvampose.inference.predict.Predictor.from_run` checks it), the best CVAE
    and ``RUN/<heads>/`` on ``device`` (cpu, cuda, cuda:N), eval mode."""
    dev = resolve_device(device)
    run = Run.open(run_dir)
    objects, crop_size, border = run.config.crop_values()
    heads_name(heads)
    cvae = run.load_cvae(device=dev)
    head_module, coding = run.load_heads(heads, dev)
    return RunNetworks(cvae.to(dev).eval(), head_module.to(dev).eval(), coding, objects, crop_size, border, dev)


def _description(predictor: Any, cvae_cfg: Any) -> dict[str, Any]:
    """The JSON that says how to feed and decode the graph."""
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
        with interrupts.deferred():  # the exporter runs the module's Python from C++: an interrupt there aborts
            torch.onnx.export(graph, args, str(path), dynamo=False, input_names=list(INPUTS),
                              output_names=list(OUTPUTS), dynamic_axes={n: {0: "batch"} for n in (*INPUTS, *OUTPUTS)},
                              opset_version=OPSET, do_constant_folding=True)
    except ModuleNotFoundError as exc:
        raise CvamInputError(None, "export", f"needs the {exc.name!r} package: pip install 'cvampose[onnx]'") from None


def export_onnx(run_dir: Run | str | Path, out_path: str | Path, heads: str = "heads",
                device: str | torch.device | None = "cpu") -> dict[str, Any]:
    """Export ``RUN`` (best CVAE encoder + ``RUN/<heads>``) to ``out_path`` (.onnx) and ``out_path`` .json,
    traced on ``device`` (``--device``: cpu, cuda, cuda:N; :func:`cvampose.devices.resolve_device`).

    Both files are written atomically (graph first, description last). Returns the description.
    """
    run = Run.at(run_dir)
    out = Path(out_path)
    if out.suffix.lower() != ".onnx":
        raise CvamInputError(out, None, "the output file must end in .onnx")
    check_export_output(run, out)
    sources = sources_of(run, heads)
    pred = load_run_networks(run, heads, device)
    graph = PoseGraph(pred.cvae, pred.heads).eval()
    s, L = pred.crop_size, len(pred.objects)
    args = tuple(a.to(pred.device) for a in (torch.rand(2, 3, s, s), torch.eye(L)[torch.arange(2) % L], torch.randn(2, 4)))
    with atomic_path(out) as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        _export_graph(graph, args, tmp)
        check_exported_shapes(tmp, s, L, shown=out)  # before anything is written: a graph of other shapes is no export
    desc = _description(pred, pred.cvae.config)
    desc.update(sources=sources, run=str(run.folder.resolve()), heads=heads, onnx=out.name,
                onnx_sha256=_sha256(out), tool_version=f"cvampose {__version__}", torch_version=torch.__version__)
    write_json(out.with_suffix(".json"), desc)
    if run.rotation_decoder(heads) == "rerank":
        log.warning("%s chose the re-ranked LUT poses on val (rotation_decoder: rerank), which need the run's "
                    "training codes: the graph gives the rotation head's own pose", run.heads_dir(heads))
    return desc


def _ort():
    try:
        import onnxruntime  # local: optional (cvampose[onnx]), loaded only for the ONNX backend
    except ImportError:
        raise CvamInputError(None, "--backend", "onnx needs ONNX Runtime: pip install 'cvampose[onnx]'") from None
    return onnxruntime


class OnnxPoseSession:
    """An exported graph under ONNX Runtime (CPU), fed and decoded as its JSON says."""

    def __init__(self, onnx_path: str | Path, threads: int | None = None) -> None:
        ort = _ort()
        self.path = Path(onnx_path)
        self.meta = read_description(self.path)
        check_graph_file(self.path, self.meta)
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = int(threads)
        try:
            self.session = ort.InferenceSession(str(self.path), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # noqa: BLE001 - onnxruntime's own exception types differ between releases
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[-1][:200]
            raise CvamInputError(self.path, None, f"not a readable ONNX graph ({first})") from None
        check_graph_signature(self.path, self.session, self.meta)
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
        t_m2c (B,3) mm, float64, decoded as :func:`cvampose.models.heads.heads_poses` decodes the torch heads."""
        x = np.asarray(crops_uint8, np.float32).transpose(0, 3, 1, 2) / np.float32(255.0)
        y = np.eye(len(self.objects), dtype=np.float32)[np.asarray(labels, np.int64)]
        bbox = np.asarray(bbox_xywh, np.float64).reshape(-1, 4)
        feat, _ = self.coding.encode_inputs(bbox, np.asarray(K, np.float64))
        r6, centre, dist = self.run_codes(x, y, feat)
        R = self.coding.decode_rotation(rot6d_to_rotmat(torch.as_tensor(r6).double()).numpy(), bbox, K)
        c, t = self.coding.decode_outputs(bbox, K, centre.astype(np.float64), dist.astype(np.float64))
        return R, np.asarray(c, np.float64), np.asarray(t, np.float64)


def check_graph_file(onnx_path: Path, meta: dict[str, Any]) -> None:
    """Refuse a graph file that is not the one its description was written for: its SHA-256 against the
    description's ``onnx_sha256`` (a truncated file, random bytes, another run's graph or an older export put
    under this ``.json``), before ONNX Runtime reads a byte of it."""
    want = meta.get("onnx_sha256")
    if not isinstance(want, str):
        raise CvamInputError(onnx_path.with_suffix(".json"), "onnx_sha256", "missing: export the run again")
    if _sha256(onnx_path) != want:
        raise CvamInputError(onnx_path, None, f"is not the graph {onnx_path.with_suffix('.json').name} describes "
                             "(its SHA-256 differs: damaged, replaced or from another export); export it again")


def check_graph_signature(onnx_path: Path, session: Any, meta: dict[str, Any]) -> None:
    """Refuse a graph whose inputs and outputs are not the exported ones for its description: names
    (crops, labels, box_features -> rot6d, centre, distance) and shapes (crop size, object count)."""
    s, L = int(meta["input_size"]), len(meta["objects"])
    want_in = {"crops": [3, s, s], "labels": [L], "box_features": [4]}
    want_out = {"rot6d": [6], "centre": [2], "distance": [1]}
    for kind, got, want in (("inputs", session.get_inputs(), want_in), ("outputs", session.get_outputs(), want_out)):
        names = [a.name for a in got]
        if names != list(want):
            raise CvamInputError(onnx_path, kind, f"{names}, expected {list(want)} (not a cvampose export)")
        for a in got:
            tail = list(a.shape[1:])
            if len(a.shape) != len(want[a.name]) + 1 or tail != want[a.name]:
                raise CvamInputError(onnx_path, f"{kind}.{a.name}", f"shape {list(a.shape)}, but its description "
                                     f"says [batch, {', '.join(map(str, want[a.name]))}] ({s} px crops, {L} objects)")


def check_exported_shapes(onnx_path: Path, size: int, labels: int, shown: Path | None = None) -> None:
    """Refuse a freshly exported graph whose inputs and outputs are not [batch, ...] as the description says
    (a head whose forward pass traces to fixed or other shapes): one line naming the output, nothing kept."""
    import onnx  # local: the exporter's own dependency (cvampose[onnx]), loaded only when exporting

    graph = onnx.load(str(onnx_path), load_external_data=False).graph
    want = {"crops": [3, size, size], "labels": [labels], "box_features": [4], "rot6d": [6], "centre": [2],
            "distance": [1]}
    for kind, values in (("inputs", graph.input), ("outputs", graph.output)):
        for v in values:
            dims = [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
            if v.name in want and (len(dims) != len(want[v.name]) + 1 or not isinstance(dims[0], str)
                                   or dims[1:] != want[v.name]):
                raise CvamInputError(shown or onnx_path, f"{kind}.{v.name}", f"the exported graph has shape {dims}, "
                                     f"not [batch, {', '.join(map(str, want[v.name]))}]: these heads do not export")


def check_description_matches_run(run_dir: Run | str | Path, json_path: Path, meta: dict[str, Any]) -> None:
    """Refuse a description made for other objects or another crop size than the run's ``config.json``."""
    run = Run.at(run_dir)
    try:
        cfg = run.config.values
    except CvamInputError:
        return  # the run's own reader reports it
    for key, run_key in (("objects", "objects"), ("input_size", "crop_size")):
        if run_key in cfg and meta.get(key) != cfg[run_key]:
            raise CvamInputError(json_path, key, f"{meta.get(key)!r}, but the run {run.folder} has {run_key} "
                                 f"{cfg[run_key]!r}: a graph of another run; export this run")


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
    objects, size = meta["objects"], meta["input_size"]
    if not isinstance(objects, list) or not objects or not all(type(o) is int for o in objects):
        raise CvamInputError(jpath, "objects", f"expected a non-empty list of object ids, got {objects!r:.80}")
    if type(size) is not int or size < 1:
        raise CvamInputError(jpath, "input_size", f"expected a positive integer, got {size!r:.80}")
    if not isinstance(meta["coding"], dict) or not isinstance(meta["sources"], dict):
        raise CvamInputError(jpath, "coding" if not isinstance(meta["coding"], dict) else "sources",
                             "expected a JSON object")
    return meta


def ensure_export(run_dir: Run | str | Path, heads: str = "heads", onnx_path: str | Path | None = None) -> Path:
    """An ONNX file of the run's current weights: ``onnx_path`` (checked, never overwritten: exported from
    other weights → CvamInputError) or ``RUN/export/<heads>.onnx`` (exported when missing or stale)."""
    run = Run.at(run_dir)
    sources = sources_of(run, heads)
    if onnx_path is not None:
        meta = read_description(onnx_path)
        check_description_matches_run(run, Path(onnx_path).with_suffix(".json"), meta)
        if meta.get("sources") != sources:
            raise CvamInputError(Path(onnx_path).with_suffix(".json"), "sources",
                                 f"exported from other weights than {run.heads_dir(heads)}: export it again")
        return Path(onnx_path)
    path = run.export_path(heads)
    try:
        meta = read_description(path)
        check_graph_file(path, meta)  # the run's own export, damaged or replaced: exported again
        fresh = meta.get("sources") == sources
    except CvamInputError:
        fresh = False
    if not fresh:
        export_onnx(run, path, heads)
    return path


def parity_check(run_dir: Run | str | Path, onnx_path: str | Path, heads: str = "heads", n: int = 4,
                 seed: int = 0, device: str | torch.device | None = "cpu") -> float | None:
    """Largest absolute difference between the ONNX graph (ONNX Runtime) and PyTorch on ``device`` on ``n``
    random crops, labels and box features, over all three outputs; None when ONNX Runtime is not installed."""
    try:
        # local: ONNX Runtime is optional (cvampose[onnx]); without it there is nothing to check against
        import onnxruntime  # noqa: F401
    except ImportError:
        return None
    pred = load_run_networks(run_dir, heads, device)
    g = torch.Generator().manual_seed(seed)
    s, L = pred.crop_size, len(pred.objects)
    x = torch.rand(n, 3, s, s, generator=g)
    y = torch.eye(L)[torch.randint(0, L, (n,), generator=g)]
    f = torch.randn(n, 4, generator=g)
    with torch.inference_mode():
        ref = PoseGraph(pred.cvae, pred.heads).eval()(*(a.to(pred.device) for a in (x, y, f)))
    got = OnnxPoseSession(onnx_path).run_codes(x.numpy(), y.numpy(), f.numpy())
    return float(max(np.abs(a.cpu().numpy() - b).max() for a, b in zip(ref, got)))
