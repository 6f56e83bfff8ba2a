"""Recipes: named, versioned settings files for every stage, shipped with the package (one YAML per recipe).

A recipe names the values that differ from the settings dataclasses' defaults, per stage section
(``preprocess``, ``train_cvae``, ``train_heads``, ``refine``: the render-and-compare after the heads); ``base: OTHER`` starts from another recipe. The default
recipe of the command line is :data:`DEFAULT_RECIPE` (``cpu``: settings chosen for a CPU budget and little
data, which is what users run); ``paper`` is the published method, which is what the dataclass defaults are,
so its file overrides nothing. ``--recipe NAME`` selects one on ``preprocess`` and ``train``;
``cvampose recipes`` lists them and ``cvampose recipes show NAME`` prints every stage's resolved settings.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cvampose.data.config import PreprocessConfig
from cvampose.errors import CvamInputError
from cvampose.refine.config import RefineSettings
from cvampose.settings import coerce_values, dump_settings, read_settings_file, settings_dict
from cvampose.train.config import CvaeTrainSettings, HeadsTrainSettings

RECIPE_DIR = Path(__file__).resolve().parent
DEFAULT_RECIPE = "cpu"
SECTIONS = ("preprocess", "train_cvae", "train_heads", "refine")
_HEADER_KEYS = ("name", "version", "description", "base")


def stage_classes() -> dict[str, type]:
    """The settings dataclass of every recipe section."""
    return {"preprocess": PreprocessConfig, "train_cvae": CvaeTrainSettings, "train_heads": HeadsTrainSettings,
            "refine": RefineSettings}


@dataclass(frozen=True)
class Recipe:
    """One recipe file: its name, version, one-paragraph description and per-section overrides."""

    name: str
    version: int
    description: str
    path: Path
    sections: dict[str, dict[str, Any]] = field(default_factory=dict)

    def section(self, name: str) -> dict[str, Any]:
        """The overrides of one stage section (empty where the recipe keeps the defaults)."""
        return dict(self.sections.get(name, {}))

    def resolved(self, name: str) -> Any:
        """The full settings dataclass of section ``name`` under this recipe."""
        return stage_classes()[name](**self.section(name))

    def identity(self) -> dict[str, Any]:
        """What a run folder records about the recipe it was made with."""
        return {"name": self.name, "version": self.version}


def recipe_names() -> list[str]:
    """The names of the shipped recipes, sorted."""
    return sorted(p.stem for p in RECIPE_DIR.glob("*.yaml"))


@functools.lru_cache(maxsize=None)
def load_recipe(name: str | None = None) -> Recipe:
    """Recipe ``name`` (None: the default one), checked against the settings dataclasses."""
    name = DEFAULT_RECIPE if name is None else name
    if name not in recipe_names():
        raise CvamInputError(None, "--recipe", f"unknown recipe {name!r} (known: {', '.join(recipe_names())})")
    path = RECIPE_DIR / f"{name}.yaml"
    raw = read_settings_file(path)
    for key in raw:
        if key not in _HEADER_KEYS and key not in SECTIONS:
            raise CvamInputError(path, str(key), f"unknown key (known: {', '.join(_HEADER_KEYS + SECTIONS)})")
    if raw.get("name") != name:
        raise CvamInputError(path, "name", f"must be the file's name {name!r}, got {raw.get('name')!r}")
    version = raw.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise CvamInputError(path, "version", f"must be a positive integer, got {version!r}")
    sections: dict[str, dict[str, Any]] = {}
    if raw.get("base") is not None:
        if raw["base"] == name:
            raise CvamInputError(path, "base", "a recipe cannot be its own base")
        sections = {k: dict(v) for k, v in load_recipe(str(raw["base"])).sections.items()}
    classes = stage_classes()
    for section in SECTIONS:
        values = raw.get(section) or {}
        if not isinstance(values, dict):
            raise CvamInputError(path, section, "expected a mapping of settings")
        sections.setdefault(section, {}).update(coerce_values(classes[section], values, path))
    return Recipe(name=name, version=version, description=" ".join(str(raw.get("description", "")).split()),
                  path=path, sections=sections)


def recipe_help_values(section: str) -> dict[str, dict[str, Any]]:
    """Per recipe, the values of one section that differ from the defaults (for the flags' help)."""
    return {name: load_recipe(name).section(section) for name in recipe_names()}


def show_recipe(name: str) -> str:
    """``cvampose recipes show NAME``: the recipe's header and every stage's resolved settings, as YAML
    that ``--config`` reads back."""
    recipe = load_recipe(name)
    body = {section: settings_dict(recipe.resolved(section)) for section in SECTIONS}
    header = f"recipe {recipe.name} (version {recipe.version}): {recipe.description}"
    return dump_settings({"name": recipe.name, "version": recipe.version, **body}, header)
