"""A trained run folder: ``RUN/config.json`` read and checked once, and the paths it names.

``train cvae`` writes ``RUN/config.json`` (objects in label order, crop size, border mode, the crop store,
the CVAE config, the training settings). :func:`read_run` reads it once; :class:`RunConfig` checks each value
where it is used (a missing key or a bad value is a CvamInputError naming the file and the key) and resolves
the crop store: a relative store path is relative to the run folder, for the heads, the LUT, the latents and
the report alike. Used by :mod:`cvampose.inference.predict`, :mod:`cvampose.baselines.lut`, :mod:`cvampose.inference.export`,
:mod:`cvampose.eval.report`, :mod:`cvampose.run.checkpoint` and the trainers. No torch here.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

from cvampose.errors import CvamInputError
from cvampose.fileio import read_json

__all__ = ["BORDERS", "RunConfig", "read_run", "run_config_value", "check_run_values", "store_path"]

BORDERS = ("pad", "clip")


def run_config_value(cfg: dict, key: str, path: Any = None, default: Any = ...) -> Any:
    """``cfg[key]`` of a run config (``RUN/config.json``, as ``train cvae`` writes it); else ``default``,
    or a CvamInputError where none is given."""
    if key not in cfg:
        if default is not ...:
            return default
        raise CvamInputError(path, key, "missing key in run config")
    return cfg[key]


def _check_objects(objects: Any, path: Path) -> list[int]:
    if (not isinstance(objects, list) or not objects or len(set(map(repr, objects))) != len(objects)
            or not all(isinstance(o, int) and not isinstance(o, bool) and o >= 0 for o in objects)):
        raise CvamInputError(path, "objects", f"expected a non-empty list of distinct obj ids, got {objects!r:.60}")
    return list(objects)


def _check_crop_size(crop_size: Any, path: Path) -> int:
    if isinstance(crop_size, bool) or not isinstance(crop_size, int) or not 1 <= crop_size <= 4096:
        raise CvamInputError(path, "crop_size", f"expected an integer in 1..4096, got {crop_size!r:.40}")
    return int(crop_size)


def _check_border(border: Any, path: Path) -> str:
    if border not in BORDERS:
        raise CvamInputError(path, "border", f"must be one of {', '.join(BORDERS)}, got {border!r:.40}")
    return str(border)


def check_run_values(objects: Any, crop_size: Any, border: Any, path: Path) -> tuple[list[int], int, str]:
    """A run config's object ids (distinct ints), crop size (int 1..4096) and border (pad | clip), checked."""
    return _check_objects(objects, path), _check_crop_size(crop_size, path), _check_border(border, path)


def store_path(run_dir: str | Path, store: str | Path) -> Path:
    """The crop store a run config names: an absolute path as it is, a relative one under the run folder."""
    store = Path(store)
    return store if store.is_absolute() else (Path(run_dir) / store).resolve()


class RunConfig:
    """``RUN/config.json`` of one run folder; each value is checked when it is first asked for."""

    def __init__(self, folder: str | Path, values: dict) -> None:
        self.folder = Path(folder)
        self.values = values
        """The file's JSON object as read."""

    @property
    def path(self) -> Path:
        return self.folder / "config.json"

    def value(self, key: str, default: Any = ...) -> Any:
        """``config.json[key]``; else ``default``, or a CvamInputError ("missing key in run config")."""
        return run_config_value(self.values, key, self.path, default)

    @functools.cached_property
    def objects(self) -> list[int]:
        """The obj ids in label order (a non-empty list of distinct ints)."""
        return _check_objects(self.value("objects"), self.path)

    @functools.cached_property
    def crop_size(self) -> int:
        """The side of the square crops the CVAE was trained on (px, 1..4096)."""
        return _check_crop_size(self.value("crop_size"), self.path)

    @functools.cached_property
    def border(self) -> str:
        """How crops past the image edge were filled (``pad`` | ``clip``; ``pad`` where not recorded)."""
        return _check_border(self.value("border", default="pad"), self.path)

    def crop_values(self) -> tuple[list[int], int, str]:
        """(objects, crop_size, border), every one checked: what a Predictor or an export needs."""
        objects, crop_size = self.value("objects"), self.value("crop_size")
        border = self.value("border", default="pad")
        return check_run_values(objects, crop_size, border, self.path)

    def check_recorded(self) -> None:
        """Check the objects and, where recorded, the crop size and the border (what the heads need)."""
        self.objects  # noqa: B018 - checks
        if "crop_size" in self.values:
            self.crop_size  # noqa: B018 - checks
        self.border  # noqa: B018 - checks

    @functools.cached_property
    def latent_dim(self) -> int:
        """The CVAE's latent size (``cvae.latent_dim``)."""
        try:
            return int(self.value("cvae")["latent_dim"])
        except (KeyError, TypeError, ValueError):
            raise CvamInputError(self.path, "cvae.latent_dim", "missing or not an integer") from None

    def store_root(self) -> Path:
        """The crop store the run was trained on (``store``), a relative path resolved under the run folder."""
        store = self.value("store")
        if not isinstance(store, str) or not store:
            raise CvamInputError(self.path, "store", f"expected the store folder as a string, got {store!r:.40}")
        return store_path(self.folder, store)


def read_run(run_dir: str | Path) -> RunConfig:
    """The :class:`RunConfig` of ``run_dir``; no folder or no ``config.json`` is a CvamInputError."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise CvamInputError(run_dir, None, "no such run folder (train the CVAE first)")
    cfg_path = run_dir / "config.json"
    if not cfg_path.is_file():
        raise CvamInputError(cfg_path, None, "missing: not a run folder (train the CVAE first)")
    return RunConfig(run_dir, read_json(cfg_path))
