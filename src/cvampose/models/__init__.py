"""The networks: the label-embedded CVAE (presets), the pose heads, 6D rotations, the ELBO loss and the
heads' input/target coding. Import torch-heavy names from their modules (``cvampose.models.cvae``...);
this package re-exports them lazily so ``import cvampose.models`` stays cheap."""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "CvaeConfig": "presets", "PRESETS": "presets", "build_cvae": "cvae", "preset_config": "presets",
    "Cvae": "cvae", "count_parameters": "cvae",
    "HeadsConfig": "heads", "PoseHeads": "heads",
    "rot6d_to_rotmat": "rotation", "rotmat_to_rot6d": "rotation",
    "elbo_loss": "losses",
    "HeadCoding": "coding",
    "count_flops": "flops",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"cvampose.models.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'cvampose.models' has no attribute {name!r}")
