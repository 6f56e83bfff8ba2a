"""One definition per setting: a stage's settings are one dataclass, and everything else is generated.

Each field of a settings dataclass is declared with :func:`setting` (default, one line of help, optional
choices). From that one declaration come the ``cvampose`` flags (:func:`add_setting_flags`, help text with
the default and the recipes' values), the parsing and type checks of ``--config FILE`` (JSON or YAML) and
of recipe files (:func:`coerce_values`), and the saved ``RUN/config.json`` (:func:`settings_dict`).

Precedence, lowest first: the dataclass defaults < the recipe (``--recipe``, :mod:`cvampose.recipes`) <
a resumed run's saved settings < ``--config FILE`` < the flags typed on the command line
(:func:`resolve_settings`). This module imports nothing heavy, so ``cvampose --help`` stays instant.

Settings say how the method is trained, never where files go or how a run runs: store, run, output and
heads folders, ``--resume``, ``--quiet``, ``--device``, ``--threads`` and worker counts are plain arguments
of the commands. Settings files are read strictly: an unknown key or section, ``base:`` and nesting deeper
than :data:`MAX_NESTING` are one-line CvamInputErrors.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import typing
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Mapping

from cvampose.errors import CvamInputError

_NONE_WORDS = ("none", "null")


class _TypedNone:
    """What a flag typed as ``none`` parses to (argparse's own None means "not typed")."""

    def __repr__(self) -> str:
        return "none"


TYPED_NONE = _TypedNone()


def setting(default: Any, help: str, *, choices: tuple[str, ...] | None = None, metavar: str | None = None,
            flag: bool = True, lost: str | None = None) -> Any:
    """A dataclass field carrying its help line (and choices); ``flag=False``: no command-line flag.
    ``lost``: an experimental option that lost on validation, with the figure (``--help`` lists it under
    :data:`EXPERIMENTAL_HEADING`)."""
    return field(default=default, metadata={"help": help, "choices": choices, "metavar": metavar, "flag": flag,
                                            "lost": lost})


EXPERIMENTAL_HEADING = "experimental (lost on validation)"
MAX_NESTING = 3
"""Deepest nesting of collections a settings file may have: the top mapping, a recipe section, a value."""
CONFIG_HEADER_KEYS = ("name", "version", "description")
"""Keys of a recipe-like ``--config`` file besides its sections (what ``cvampose recipes show`` prints)."""


@dataclass(frozen=True)
class SettingInfo:
    """What a settings field says about itself: name, base type, whether None is allowed, help, choices."""

    name: str
    type: type
    optional: bool
    default: Any
    help: str
    choices: tuple[str, ...] | None
    metavar: str | None
    flag: bool
    lost: str | None = None

    @property
    def flag_name(self) -> str:
        """The command-line flag, e.g. ``--latent-dim``."""
        return "--" + self.name.replace("_", "-")


@functools.lru_cache(maxsize=None)
def setting_infos(cls: type) -> tuple[SettingInfo, ...]:
    """The :class:`SettingInfo` of every field of the settings dataclass ``cls``, in declaration order."""
    hints = typing.get_type_hints(cls)
    infos = []
    for f in fields(cls):
        base, optional = _base_type(hints[f.name])
        meta = f.metadata
        if base is bool and f.name.startswith("no_"):
            raise TypeError(f"{cls.__name__}.{f.name}: name the positive form; --no-X is generated where it "
                            "changes the default")
        if "help" not in meta:
            raise TypeError(f"{cls.__name__}.{f.name} is not declared with cvampose.settings.setting()")
        infos.append(SettingInfo(f.name, base, optional, f.default, meta["help"], meta["choices"],
                                 meta["metavar"], meta["flag"], meta.get("lost")))
    return tuple(infos)


def _base_type(hint: Any) -> tuple[type, bool]:
    """(bool | int | float | str, optional) of a field's annotation such as ``int | None``."""
    args = typing.get_args(hint)
    optional = type(None) in args
    candidates = [a for a in args if a is not type(None)] if args else [hint]
    if len(candidates) != 1 or candidates[0] not in (bool, int, float, str):
        raise TypeError(f"unsupported settings type {hint!r}")
    return candidates[0], optional


def coerce(info: SettingInfo, value: Any, path: str | Path | None, key: str) -> Any:
    """``value`` (from a JSON/YAML file) checked against the setting's type and choices; else CvamInputError."""
    if value is None:
        if info.optional:
            return None
        raise CvamInputError(path, key, "must not be null")
    t = info.type
    if t is bool and not isinstance(value, bool):
        raise CvamInputError(path, key, f"must be true or false, got {value!r}")
    if t is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise CvamInputError(path, key, f"must be an integer, got {value!r}")
    if t is float:
        value = _float_value(value, path, key)
    if t is str and not isinstance(value, str):
        raise CvamInputError(path, key, f"must be a string, got {value!r}")
    if info.choices is not None and value not in info.choices:
        raise CvamInputError(path, key, f"must be one of {', '.join(info.choices)}, got {value!r}")
    return value


def _float_value(value: Any, path: str | Path | None, key: str) -> float:
    """A number (YAML reads ``1e-4`` as a string, so numeric strings are numbers too)."""
    if isinstance(value, bool):
        raise CvamInputError(path, key, f"must be a number, got {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise CvamInputError(path, key, f"must be a number, got {value!r}") from None


def coerce_values(cls: type, values: Mapping[str, Any], path: str | Path | None,
                  section: str | None = None) -> dict[str, Any]:
    """``values`` keyed by setting name or flag name (``latent-dim``), each checked; unknown keys are errors
    (named ``section.key`` when the values are a section of a file)."""
    known = {i.name: i for i in setting_infos(cls)}
    out: dict[str, Any] = {}
    for key, value in values.items():
        name = str(key).lstrip("-").replace("-", "_")
        where = f"{section}.{key}" if section else str(key)
        if name not in known:
            raise CvamInputError(path, where, f"unknown setting (known: {', '.join(sorted(known))})")
        out[name] = coerce(known[name], value, path, where)
    return out


def read_settings_file(path: str | Path) -> dict[str, Any]:
    """The top-level mapping of a JSON file, or of a YAML file (suffix ``.yaml``/``.yml``)."""
    path = Path(path)
    if path.suffix.lower() not in (".yaml", ".yml"):
        from cvampose.fileio import read_json  # (numpy: not on the path of `--help`)

        obj = read_json(path, kind=None)
        _check_nesting(obj, path)
    else:
        obj = _read_yaml(path)
    if not isinstance(obj, dict):
        raise CvamInputError(path, None, f"expected a mapping of settings at the top level, got {type(obj).__name__}")
    return obj


def _too_deep(path: Path) -> CvamInputError:
    return CvamInputError(path, None, f"nested deeper than a settings file needs (at most {MAX_NESTING} levels: "
                          "the top mapping, a stage section, a value)")


def _check_nesting(obj: Any, path: Path) -> None:
    """Refuse collections nested deeper than :data:`MAX_NESTING` (walked without recursion)."""
    stack = [(obj, 1)]
    while stack:
        item, depth = stack.pop()
        children = item.values() if isinstance(item, dict) else item if isinstance(item, list) else None
        if children is None:
            continue
        if depth > MAX_NESTING:
            raise _too_deep(path)
        stack.extend((child, depth + 1) for child in children)


def _read_yaml(path: Path) -> Any:
    import yaml

    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CvamInputError(path, None, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CvamInputError(path, None, f"cannot read ({exc})") from None
    try:
        _check_yaml_events(text, path)  # before safe_load, whose recursion a deep file would exhaust
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise CvamInputError(path, None, f"not valid YAML{where}") from None


def _check_yaml_events(text: str, path: Path) -> None:
    """Walk the YAML event stream (PyYAML's parser is not recursive): refuse nesting deeper than
    :data:`MAX_NESTING` and anchors/aliases (a settings file needs neither), before anything is built."""
    import yaml

    depth = 0
    for event in yaml.parse(text, Loader=yaml.SafeLoader):
        if isinstance(event, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
            depth += 1
            if depth > MAX_NESTING:
                raise _too_deep(path)
        elif isinstance(event, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
            depth -= 1
        if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
            raise CvamInputError(path, None, "YAML anchors and aliases are not read in settings files")


def config_file_values(path: str | Path, cls: type, section: str) -> dict[str, Any]:
    """The settings of ``cls`` in a ``--config`` file: its top level, or its ``section`` (``train_cvae``...)
    when it is laid out like a recipe (so ``cvampose recipes show NAME > FILE`` gives a valid config).

    Strict: an unknown key, an unknown section (``train_cvea:``) or an unknown key in another stage's section
    is a CvamInputError listing the known ones, and so is ``base:`` (only shipped recipes have a base: pass
    it as ``--recipe NAME``, the file's values go over it)."""
    from cvampose.recipes import SECTIONS, stage_classes

    obj = read_settings_file(path)
    if "base" in obj:
        raise CvamInputError(path, "base", "a --config file has no base recipe: pass it as --recipe NAME "
                             "(the file's values go over the recipe's)")
    if not any(k in SECTIONS for k in obj):
        return coerce_values(cls, obj, path)
    known = CONFIG_HEADER_KEYS + SECTIONS
    for key in obj:
        if key not in known:
            raise CvamInputError(path, str(key), f"unknown section (known: {', '.join(known)})")
    classes = {**stage_classes(), section: cls}
    values: dict[str, Any] = {}
    for name in SECTIONS:
        part = obj.get(name) or {}
        if not isinstance(part, dict):
            raise CvamInputError(path, name, "expected a mapping of settings")
        checked = coerce_values(classes[name], part, path, section=name)  # every section: no typo ignored
        if name == section:
            values = checked
    return values


def add_setting_flags(parser: argparse.ArgumentParser, cls: type, section: str,
                      skip: tuple[str, ...] = ()) -> None:
    """One flag per setting of ``cls`` (default None, so typed flags are told apart), help from the field.

    A bool gets only the switch that changes its default: ``--X`` where every recipe has it off,
    ``--no-X`` where every recipe has it on, both where the recipes disagree. Settings declared with
    ``lost=`` go under their own heading, :data:`EXPERIMENTAL_HEADING`, with the figure."""
    from cvampose.recipes import recipe_help_values

    shown = recipe_help_values(section)
    experimental = None
    for info in setting_infos(cls):
        if not info.flag or info.name in skip:
            continue
        text = info.help + _defaults_text(info, shown)
        target = parser
        if info.lost:
            if experimental is None:
                experimental = parser.add_argument_group(EXPERIMENTAL_HEADING)
            target, text = experimental, f"{text}; lost on validation: {info.lost}"
        if info.type is bool:
            _add_switch(target, info, {values.get(info.name, info.default) for values in shown.values()}, text)
            continue
        metavar = info.metavar or ("{" + ",".join(info.choices) + "}" if info.choices else None)
        target.add_argument(info.flag_name, type=_flag_parser(info), default=None, metavar=metavar, help=text)


def _add_switch(parser: Any, info: SettingInfo, defaults: set[Any], text: str) -> None:
    """The switch(es) of a bool setting whose recipes give it ``defaults`` (see :func:`add_setting_flags`)."""
    negative = "--no-" + info.flag_name[2:]
    if defaults == {False}:
        parser.add_argument(info.flag_name, action="store_const", const=True, default=None, dest=info.name,
                            help=text)
    elif defaults == {True}:
        parser.add_argument(negative, action="store_const", const=False, default=None, dest=info.name, help=text)
    else:
        parser.add_argument(info.flag_name, action=argparse.BooleanOptionalAction, default=None, help=text)


def _defaults_text(info: SettingInfo, shown: Mapping[str, Mapping[str, Any]]) -> str:
    """`` (default: X; recipe cpu: Y)``: the default recipe's value and every recipe that differs."""
    from cvampose.recipes import DEFAULT_RECIPE

    default = shown.get(DEFAULT_RECIPE, {}).get(info.name, info.default)
    parts = [f"default: {format_value(default)}"] if default != "" else []
    for name, values in shown.items():  # a recipe that does not name a setting keeps the field's default
        value = values.get(info.name, info.default)
        if name != DEFAULT_RECIPE and value != default:
            parts.append(f"recipe {name}: {format_value(value)}")
    return " (" + "; ".join(parts) + ")" if parts else ""


def format_value(value: Any) -> str:
    """A value as it is typed on the command line (``none`` for None)."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "on" if value else "off"
    return str(value)


def _flag_parser(info: SettingInfo) -> Callable[[str], Any]:
    """argparse ``type=`` for one setting: its type, ``none`` where None is allowed, choices checked."""

    def parse(text: str) -> Any:
        if info.optional and text.strip().lower() in _NONE_WORDS:
            return TYPED_NONE
        try:
            value = info.type(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {info.type.__name__}, got {text!r}") from None
        if info.choices is not None and value not in info.choices:
            raise argparse.ArgumentTypeError(f"expected one of {', '.join(info.choices)}, got {text!r}")
        return value

    parse.__name__ = info.type.__name__
    return parse


def explicit_values(args: argparse.Namespace, cls: type) -> dict[str, Any]:
    """The settings of ``cls`` that were typed on the command line (argparse leaves the others at None);
    a flag typed as ``none`` (``--grad-clip none``) parsed to :data:`TYPED_NONE` and gives None."""
    names = {i.name for i in setting_infos(cls)}
    return {k: (None if v is TYPED_NONE else v) for k, v in vars(args).items() if k in names and v is not None}


def resolve_settings(cls: type, section: str, recipe: str | None, explicit: Mapping[str, Any],
                     config_file: str | Path | None = None, base: Mapping[str, Any] | None = None) -> Any:
    """``cls`` from its defaults < recipe ``section`` < ``base`` (a resumed run) < config file < ``explicit``."""
    from cvampose.recipes import load_recipe

    values: dict[str, Any] = dict(load_recipe(recipe).section(section))
    if base:
        known = {i.name for i in setting_infos(cls)}
        values.update({k: v for k, v in base.items() if k in known})
    if config_file is not None:
        values.update(config_file_values(config_file, cls, section))
    values.update(explicit)
    return cls(**values)


def settings_dict(settings: Any) -> dict[str, Any]:
    """Settings as a JSON-able dict (the form saved in run folders and printed by ``--print-config``)."""
    return dataclasses.asdict(settings)


def dump_settings(values: Mapping[str, Any], header: str = "") -> str:
    """YAML text of a settings mapping (readable back by ``--config``), with an optional comment line."""
    import yaml

    text = yaml.safe_dump(json.loads(json.dumps(values)), sort_keys=False, default_flow_style=False)
    return (f"# {header}\n" if header else "") + text


def add_stage_arguments(parser: argparse.ArgumentParser, cls: type, section: str,
                        skip: tuple[str, ...] = ()) -> None:
    """``--recipe``, ``--config``, ``--print-config`` and one flag per setting of ``cls``."""
    from cvampose.recipes import DEFAULT_RECIPE, recipe_names

    parser.add_argument("--recipe", metavar="NAME",
                        help=f"named settings for every stage ({', '.join(recipe_names())}; default "
                        f"{DEFAULT_RECIPE}; `cvampose recipes show NAME`); --config and typed flags win over it")
    parser.add_argument("--config", metavar="FILE",
                        help="JSON or YAML file of settings (keys: setting or flag names, or sections laid out like "
                        "a recipe; an unknown key or section is an error); typed flags win over it")
    parser.add_argument("--print-config", action="store_true",
                        help="print the resolved settings (YAML, readable by --config) and exit")
    add_setting_flags(parser, cls, section, skip)


def stage_settings(args: argparse.Namespace, cls: type, section: str,
                   base: Mapping[str, Any] | None = None) -> Any:
    """The settings a stage command runs with: recipe < ``base`` < ``--config`` < typed flags."""
    return resolve_settings(cls, section, args.recipe, explicit_values(args, cls), args.config, base)


def print_config(settings: Any, command: str, recipe: str | None) -> None:
    """``--print-config``: the resolved settings (derived defaults filled in) as YAML on stdout."""
    from cvampose.recipes import load_recipe

    r = load_recipe(recipe)
    print(dump_settings(settings_dict(settings.resolved()), f"cvampose {command}: recipe {r.name} "
                        f"(version {r.version}), then --config and typed flags"), end="")
