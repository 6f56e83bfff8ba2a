"""Checkpoints as safetensors + JSON only (loading never executes code; no pickle anywhere).

Run folder: ``RUN/config.json``, ``RUN/cvae/model.safetensors`` (best by validation loss),
``RUN/cvae/last.safetensors``, ``RUN/cvae/state.safetensors`` (+ ``state.json`` mirror) for ``--resume``,
``RUN/<heads name>/model.safetensors`` and ``RUN/<heads name>/config.json``.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from cvampose.errors import CvamInputError
from cvampose.fileio import atomic_path, read_json


def _cpu_tensors(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}


def save_tensors(path: str | os.PathLike, tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> None:
    """Write a dict of tensors as safetensors, atomically (tmp file + rename)."""
    with atomic_path(path) as tmp:
        save_file(_cpu_tensors(tensors), str(tmp), metadata=metadata)


def load_tensors(path: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Read a safetensors file: (tensors, metadata). A missing or corrupt file is a CvamInputError."""
    path = Path(path)
    if not path.is_file():
        raise CvamInputError(path, None, "checkpoint file not found")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = dict(f.metadata() or {})
        tensors = load_file(str(path), device=str(device))
    except Exception as exc:  # safetensors raises its own error types for truncated files
        raise CvamInputError(path, None, f"not a readable safetensors file ({exc})") from exc
    return tensors, metadata


def save_module(path: str | os.PathLike, module: nn.Module, metadata: dict[str, str] | None = None) -> None:
    """Save ``module.state_dict()`` (parameters and buffers) to ``path`` as safetensors, atomically."""
    module = getattr(module, "module", module)  # unwrap DistributedDataParallel
    save_tensors(path, module.state_dict(), metadata)


def load_module_weights(path: str | os.PathLike, module: nn.Module, prefix: str = "") -> dict[str, str]:
    """Load weights saved by :func:`save_module` into ``module`` (strict); returns the file's metadata.

    With ``prefix`` only the file's tensors named ``prefix + key`` are loaded (as ``key``): the CVAE part of a
    pose-aware run's weights (``cvae.*``, beside the auxiliary heads' ``pose.*``)."""
    param = next(iter(module.state_dict().values()), None)
    device = param.device if param is not None else "cpu"
    tensors, metadata = load_tensors(path, device)
    if prefix:
        tensors = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
    try:
        module.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        raise CvamInputError(path, None, f"weights do not match the model: {str(exc).splitlines()[0]}") from exc
    return metadata


def _dataclass_from_dict(cls: type, d: dict[str, Any], path: Path, field: str):
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise CvamInputError(path, field, f"unknown keys {sorted(unknown)}")
    # JSON turns tuples into lists: give tuple-typed defaults their tuple back.
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in d:
            v = d[f.name]
            default = f.default if f.default is not dataclasses.MISSING else None
            if isinstance(v, list) and isinstance(default, tuple):
                v = tuple(v)
            kwargs[f.name] = v
    return cls(**kwargs)


def _device(device: str | torch.device | None) -> torch.device:
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def load_cvae(run_dir: str | os.PathLike, device: str | torch.device | None = None):
    """The best CVAE of a run (``RUN/cvae/model.safetensors``), rebuilt from ``RUN/config.json``; eval mode."""
    from cvampose.models import Cvae, CvaeConfig

    run_dir = Path(run_dir)
    cfg_path = run_dir / "config.json"
    cfg = read_json(cfg_path)
    if "cvae" not in cfg:
        raise CvamInputError(cfg_path, "cvae", "missing: not a cvampose run folder")
    model = Cvae(_dataclass_from_dict(CvaeConfig, cfg["cvae"], cfg_path, "cvae"))
    model.to(_device(device))
    load_module_weights(run_dir / "cvae" / "model.safetensors", model, prefix="cvae." if "pose_heads" in cfg else "")
    return model.eval()


def heads_config_dict(heads_config: Any, coding: Any) -> dict[str, Any]:
    """What ``RUN/<name>/config.json`` holds: the HeadsConfig and the HeadCoding (mode + statistics)."""
    return {"heads": dataclasses.asdict(heads_config), "coding": coding_to_dict(coding)}


def coding_to_dict(coding: Any) -> dict[str, Any]:
    """A HeadCoding as a JSON-able dict (its ``to_dict()`` if it has one, else its dataclass fields)."""
    if hasattr(coding, "to_dict"):
        return coding.to_dict()
    return dataclasses.asdict(coding)


def coding_from_dict(d: dict[str, Any]):
    """Rebuild a HeadCoding saved by :func:`coding_to_dict`."""
    from cvampose.models import HeadCoding

    return HeadCoding.from_dict(d)


def load_heads(run_dir: str | os.PathLike, device: str | torch.device | None = None, name: str = "heads"):
    """``(PoseHeads, HeadCoding)`` of ``RUN/<name>/``, eval mode, rebuilt from JSON + safetensors."""
    from cvampose.models import HeadsConfig, PoseHeads

    run_dir = Path(run_dir)
    cfg_path = run_dir / name / "config.json"
    cfg = read_json(cfg_path)
    for key in ("heads", "coding"):
        if key not in cfg:
            raise CvamInputError(cfg_path, key, "missing: not a heads config written by `cvampose train heads`")
    heads = PoseHeads(_dataclass_from_dict(HeadsConfig, cfg["heads"], cfg_path, "heads"))
    heads.to(_device(device))
    load_module_weights(run_dir / name / "model.safetensors", heads)
    try:
        coding = coding_from_dict(cfg["coding"])
    except (TypeError, ValueError, KeyError) as exc:
        raise CvamInputError(cfg_path, "coding", f"cannot rebuild the head coding ({exc})") from exc
    return heads.eval(), coding
