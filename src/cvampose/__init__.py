"""CVAM-Pose: multi-object monocular 6-DoF pose estimation with one label-embedded conditional VAE."""

from __future__ import annotations

from cvampose.version import __version__

__all__ = ["__version__", "Predictor"]


def __getattr__(name: str):
    if name == "Predictor":
        # lazy, so that `import cvampose` (and `cvampose --help`) does not pay for torch
        from cvampose.inference.predict import Predictor

        return Predictor
    raise AttributeError(name)
