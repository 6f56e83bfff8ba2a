"""One definition per setting: a stage's settings are one dataclass, and everything else is generated.

Each field of a settings dataclass is declared with :func:`setting` (default, one line of help, optional
choices). From that one declaration come the ``cvampose`` flags (:mod:`cvampose.settings_cli`, help text with
the default and the recipes' values), the parsing and type checks of ``--config FILE`` (JSON or YAML) and
of recipe files (:func:`coerce_values`), and the saved ``RUN/config.json`` (:func:`settings_dict`). This
module is the field machinery only: flags, ``--print-config`` and the resolution against the recipes are
:mod:`cvampose.settings_cli`. It imports nothing heavy, so ``cvampose --help`` stays instant.

Settings say how the method is trained, never where files go or how a run runs: store, run, output and
heads folders, ``--resume``, ``--quiet``, ``--device``, ``--threads`` and worker counts are plain arguments
of the commands. Settings files are read strictly: an unknown key or section, ``base:`` and nesting deeper
than :data:`MAX_NESTING` are one-line CvamInputErrors.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import numbers
import typing
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

import yaml

from cvampose.errors import CvamInputError

NONE_WORDS = ("none", "null")


class _TypedNone:
    """What a flag typed as ``none`` parses to (argparse's own None means "not typed")."""

    def __repr__(self) -> str:
        return "none"


TYPED_NONE = _TypedNone()


def setting(default: Any, help: str, *, choices: tuple[str, ...] | None = None, metavar: str | None = None,
            flag: bool = True, lost: str | None = None, low: float | None = None, high: float | None = None,
            low_open: bool = False, high_open: bool = False, only_with: tuple[str, tuple] | None = None,
            check: Any = None) -> Any:
    """A dataclass field carrying its help line (and choices); ``flag=False``: no command-line flag.
    ``lost``: an experimental option that lost on validation, with the figure (``--help`` lists it under
    :data:`EXPERIMENTAL_HEADING`). A number's range is ``low`` .. ``high`` (``low_open`` / ``high_open``:
    excluded; a float is always finite), what is sensible and what a machine can hold: checked for flags,
    settings files and recipes alike (:func:`range_problem`), and shown by ``--help``. ``only_with=(name,
    values)``: the setting does something only where setting ``name`` is one of ``values``; typed where it
    does not, it is refused (:func:`cvampose.settings_cli.resolve_settings`). ``check(value) -> problem or
    None``: the range of a string setting's contents (hidden widths), checked where a range is."""
    return field(default=default, metadata={"help": help, "choices": choices, "metavar": metavar, "flag": flag,
                                            "lost": lost, "low": low, "high": high, "low_open": low_open,
                                            "high_open": high_open, "only_with": only_with, "check": check})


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
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    only_with: tuple[str, tuple] | None = None
    check: Any = None

    @property
    def flag_name(self) -> str:
        """The command-line flag, e.g. ``--latent-dim``."""
        return "--" + self.name.replace("_", "-")

    def range_text(self) -> str | None:
        """The range as ``--help`` shows it: ``1..100000`` for an integer, ``(0, 1]`` for a number, ``finite``
        for a number of no bounds (None for a setting that is no number or an unbounded integer)."""
        if self.type not in (int, float) or (self.type is int and self.low is None and self.high is None):
            return None
        if self.low is None and self.high is None:
            return "finite"
        if self.type is int and not (self.low_open or self.high_open):
            return f"{_num(self.low, '-inf')}..{_num(self.high, 'inf')}"
        return (f"{'(' if self.low_open or self.low is None else '['}{_num(self.low, '-inf')}, "
                f"{_num(self.high, 'inf')}{')' if self.high_open or self.high is None else ']'}")


def _num(value: float | None, none: str) -> str:
    return none if value is None else (str(value) if isinstance(value, int) else f"{value:g}")


def range_problem(info: SettingInfo, value: Any) -> str | None:
    """Why ``value`` is not a number of the setting's type (Python or numpy) in the setting's range, or None
    (None passes: whether it may be None is :func:`coerce`'s check)."""
    if value is not None and info.check is not None:
        return info.check(value)
    if value is None or info.type not in (int, float):
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral if info.type is int else numbers.Real):
        return f"must be {'an integer' if info.type is int else 'a number'}, got {value!r}"
    if info.type is float and not math.isfinite(value):
        return f"must be a finite number, got {value!r}"
    low_bad = info.low is not None and (value < info.low or (info.low_open and value == info.low))
    high_bad = info.high is not None and (value > info.high or (info.high_open and value == info.high))
    if low_bad or high_bad:
        text = info.range_text()
        return f"must be {'in ' if text[0] in '[(' else ''}{text}, got {value!r}"
    return None


def check_ranges(settings: Any) -> None:
    """Refuse a settings dataclass holding a value outside its field's range (a CvamInputError naming the
    flag): what the stages' ``validate()`` runs first, whoever built the settings."""
    for info in setting_infos(type(settings)):
        problem = range_problem(info, getattr(settings, info.name))
        if problem:
            raise CvamInputError(None, info.flag_name, problem)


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
                                 meta["metavar"], meta["flag"], meta.get("lost"), meta.get("low"), meta.get("high"),
                                 meta.get("low_open", False), meta.get("high_open", False), meta.get("only_with"),
                                 meta.get("check")))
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
    problem = range_problem(info, value)
    if problem:
        raise CvamInputError(path, key, problem)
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
        from cvampose.fileio import read_json  # local: numpy, not on the path of `--help`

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


def format_value(value: Any) -> str:
    """A value as it is typed on the command line (``none`` for None)."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "on" if value else "off"
    return str(value)


def settings_dict(settings: Any) -> dict[str, Any]:
    """Settings as a JSON-able dict (the form saved in run folders and printed by ``--print-config``)."""
    return dataclasses.asdict(settings)


def dump_settings(values: Mapping[str, Any], header: str = "") -> str:
    """YAML text of a settings mapping (readable back by ``--config``), with an optional comment line."""
    text = yaml.safe_dump(json.loads(json.dumps(values)), sort_keys=False, default_flow_style=False)
    return (f"# {header}\n" if header else "") + text

