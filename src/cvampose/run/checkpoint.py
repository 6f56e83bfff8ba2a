"""Checkpoints as safetensors + JSON only (loading never executes code; no pickle anywhere): tensors and
modules written atomically and read with their checks, a dataclass rebuilt from its JSON, the heads' coding as
JSON. Where a run keeps them, and loading a run's CVAE and heads: :class:`cvampose.run.folder.Run`.
"""

from __future__ import annotations

import dataclasses
import errno
import math
import os
import re
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from cvampose.checks import check_finite_tensors
from cvampose.errors import CvamInputError
from cvampose.fileio import atomic_path
from cvampose.models.coding import HeadCoding


def _cpu_tensors(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}


def save_tensors(path: str | os.PathLike, tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> None:
    """Write a dict of tensors as safetensors, atomically (tmp file + rename); a failed write (a full disk)
    is one CvamInputError naming ``path`` and leaves no file (:func:`cvampose.fileio.atomic_path`)."""
    with atomic_path(path) as tmp:
        try:
            save_file(_cpu_tensors(tensors), str(tmp), metadata=metadata)
        except SafetensorError as exc:  # the Rust writer's I/O error, "... (os error 28) ...": an OSError here
            m = re.search(r"os error (\d+)", str(exc))
            code = int(m.group(1)) if m else errno.EIO
            raise OSError(code, os.strerror(code)) from None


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
    check_finite_tensors(tensors, path)  # before the prefix goes: the error names the tensor as the file does
    if prefix:
        tensors = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
    try:
        module.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        raise CvamInputError(path, None, f"weights do not match the model: {str(exc).splitlines()[0]}") from exc
    return metadata


def _json_type_problem(value: Any, default: Any) -> str | None:
    """Why a JSON value cannot stand for a dataclass field whose default is ``default`` (None if it can)."""
    if default is None:
        return None
    if isinstance(default, bool):
        return None if isinstance(value, bool) else "must be true or false"
    if isinstance(default, int):
        return None if isinstance(value, int) and not isinstance(value, bool) else "must be an integer"
    if isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        return None if ok else "must be a finite number"
    if isinstance(default, str):
        return None if isinstance(value, str) else "must be a string"
    if isinstance(default, tuple):
        ok = isinstance(value, list) and all(isinstance(v, int) and not isinstance(v, bool) for v in value)
        return None if ok else "must be a list of integers"
    return None


def dataclass_from_dict(cls: type, d: Any, path: Path, field: str):
    """``cls(**d)`` from a JSON object, every value type-checked against the field's default; any problem
    (unknown key, wrong type, a value the class refuses) is a CvamInputError naming ``field.key``."""
    if not isinstance(d, dict):
        raise CvamInputError(path, field, f"expected a JSON object, got {type(d).__name__}")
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
            problem = _json_type_problem(v, default)
            if problem:
                raise CvamInputError(path, f"{field}.{f.name}", f"{problem}, got {v!r:.40}")
            if isinstance(v, list) and isinstance(default, tuple):
                v = tuple(v)
            kwargs[f.name] = v
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        name, _, problem = str(exc).partition(": ")
        where = f"{field}.{name}" if problem and name.isidentifier() else field
        raise CvamInputError(path, where, problem if problem and name.isidentifier() else str(exc)) from None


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
    return HeadCoding.from_dict(d)
