"""The command-line half of the settings: a stage's flags, ``--recipe`` / ``--config`` / ``--print-config``,
and the resolution of a stage's settings against the recipes.

The field machinery (:func:`cvampose.settings.setting`, type checks, settings files) is
:mod:`cvampose.settings`; the recipes are :mod:`cvampose.recipes`. Precedence, lowest first: the dataclass
defaults < the recipe (``--recipe``) < a resumed run's saved settings < ``--config FILE`` < the flags typed
on the command line (:func:`resolve_settings`). This module imports nothing heavy, so ``cvampose --help``
stays instant.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Callable, Mapping

from cvampose.errors import CvamInputError
from cvampose.recipes import DEFAULT_RECIPE, SECTIONS, load_recipe, recipe_help_values, recipe_names, stage_classes
from cvampose.settings import (
    CONFIG_HEADER_KEYS,
    EXPERIMENTAL_HEADING,
    NONE_WORDS,
    TYPED_NONE,
    SettingInfo,
    coerce,
    coerce_values,
    dump_settings,
    format_value,
    read_settings_file,
    setting_infos,
    settings_dict,
)


def config_file_values(path: str | Path, cls: type, section: str) -> dict[str, Any]:
    """The settings of ``cls`` in a ``--config`` file: its top level, or its ``section`` (``train_cvae``...)
    when it is laid out like a recipe (so ``cvampose recipes show NAME > FILE`` gives a valid config).

    Strict: an unknown key, an unknown section (``train_cvea:``) or an unknown key in another stage's section
    is a CvamInputError listing the known ones, and so is ``base:`` (only shipped recipes have a base: pass
    it as ``--recipe NAME``, the file's values go over it)."""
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
    shown = recipe_help_values(section)
    experimental = None
    for info in setting_infos(cls):
        if not info.flag or info.name in skip:
            continue
        text = info.help + _range_text(info) + _defaults_text(info, shown)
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


def _range_text(info: SettingInfo) -> str:
    """`` [range 1..100000; only with --rotation-head grid]``: what a value may be, and when it applies."""
    parts = [f"range {info.range_text()}"] if info.range_text() else []
    if info.only_with:
        name, values = info.only_with
        parts.append(f"only with --{name.replace('_', '-')} {' or '.join(format_value(v) for v in values)}")
    return " [" + "; ".join(parts) + "]" if parts else ""


def _defaults_text(info: SettingInfo, shown: Mapping[str, Mapping[str, Any]]) -> str:
    """`` (default: X; recipe cpu: Y)``: the default recipe's value and every recipe that differs."""
    default = shown.get(DEFAULT_RECIPE, {}).get(info.name, info.default)
    parts = [f"default: {format_value(default)}"] if default != "" else []
    for name, values in shown.items():  # a recipe that does not name a setting keeps the field's default
        value = values.get(info.name, info.default)
        if name != DEFAULT_RECIPE and value != default:
            parts.append(f"recipe {name}: {format_value(value)}")
    return " (" + "; ".join(parts) + ")" if parts else ""


def _flag_parser(info: SettingInfo) -> Callable[[str], Any]:
    """argparse ``type=`` for one setting: its type, ``none`` where None is allowed, choices checked."""

    def parse(text: str) -> Any:
        if info.optional and text.strip().lower() in NONE_WORDS:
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
    """``cls`` from its defaults < recipe ``section`` < ``base`` (a resumed run) < config file < ``explicit``,
    checked once, whatever prints or runs it (``--print-config`` too): every value in its range (a flag's
    error names the flag, a file's the file and key), a flag typed where it does not apply (``only_with``)
    refused, then the stage's own ``validate()`` (the settings that must go together)."""
    infos = {i.name: i for i in setting_infos(cls)}
    values: dict[str, Any] = dict(load_recipe(recipe).section(section))
    if base:
        values.update({k: v for k, v in base.items() if k in infos})
    if config_file is not None:
        values.update(config_file_values(config_file, cls, section))
    values.update({k: coerce(infos[k], v, None, infos[k].flag_name) for k, v in explicit.items()})
    settings = cls(**values)
    for name in explicit:  # the recipes' values of settings that do not apply are no user's mistake
        if infos[name].only_with:
            other, allowed = infos[name].only_with
            if getattr(settings, other) not in allowed:
                raise CvamInputError(None, infos[name].flag_name, f"applies only with --{other.replace('_', '-')} "
                                     f"{' or '.join(format_value(v) for v in allowed)}, not "
                                     f"{format_value(getattr(settings, other))}: drop it")
    if hasattr(settings, "validate"):
        settings.validate()
    return settings


def add_stage_arguments(parser: argparse.ArgumentParser, cls: type, section: str,
                        skip: tuple[str, ...] = ()) -> None:
    """``--recipe``, ``--config``, ``--print-config`` and one flag per setting of ``cls``."""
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
    r = load_recipe(recipe)
    print(dump_settings(settings_dict(settings.resolved()), f"cvampose {command}: recipe {r.name} "
                        f"(version {r.version}), then --config and typed flags"), end="")
