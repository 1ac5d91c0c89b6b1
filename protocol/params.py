"""Node parameters: ``--param name=value`` and launch-file values typed into a node's
frozen Config, and ``--remap`` pairs."""

from __future__ import annotations

import dataclasses
import re
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

__all__ = ["ConfigError", "NoConfig", "build_config", "parameters_help", "parse_param",
           "parse_remap"]

NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
"""A parameter, node or namespace part name."""

class ConfigError(ValueError):
    """Parameters that do not make a valid Config (unknown name, wrong type, bad value)."""


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class NoConfig:
    """The Config of a node without parameters."""


def parse_param(text: str) -> tuple[str, str]:
    """``"name=value"`` -> ``("name", "value")`` (the value stays text until typed)."""
    name, sep, value = text.partition("=")
    name = name.strip()
    if not sep or not NAME.fullmatch(name):
        raise ConfigError(f"--param {text!r}: expected name=value")
    return name, value


def parse_remap(text: str) -> tuple[str, str]:
    """``"/from:=/to"`` -> ``("/from", "/to")``."""
    source, sep, target = text.partition(":=")
    if not sep or not source.strip() or not target.strip():
        raise ConfigError(f"--remap {text!r}: expected /from:=/to")
    return source.strip(), target.strip()


def _yaml_scalar(text: str) -> object:
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def _convert(value: object, hint: Any, name: str) -> object:
    """``value`` (text from the command line, or a value from a launch file) as ``hint``."""
    origin = typing.get_origin(hint)
    if origin in (types.UnionType, typing.Union):
        options = [arg for arg in typing.get_args(hint) if arg is not type(None)]
        if len(options) != 1:
            raise ConfigError(f"parameter `{name}` has type {hint}, which --param cannot set")
        if value is None or (isinstance(value, str) and _yaml_scalar(value) is None):
            return None
        return _convert(value, options[0], name)
    if origin is tuple:
        args = typing.get_args(hint)
        if len(args) != 2 or args[1] is not Ellipsis:
            raise ConfigError(f"parameter `{name}` has type {hint}; use tuple[X, ...]")
        items = _yaml_scalar(value) if isinstance(value, str) else value
        if items is None:
            return ()
        if not isinstance(items, list | tuple):
            items = [value]
        return tuple(_convert(item, args[0], f"{name}[{i}]") for i, item in enumerate(items))
    parsed = _yaml_scalar(value) if isinstance(value, str) else value
    if hint is str:
        return parsed if isinstance(parsed, str) else (value if isinstance(value, str)
                                                       else str(value))
    if hint is Path:
        text = parsed if isinstance(parsed, str) else value
        if not isinstance(text, str | Path):
            raise ConfigError(f"parameter `{name}` expects a path, got {value!r}")
        return Path(text)
    if hint is bool:
        if type(parsed) is not bool:
            raise ConfigError(f"parameter `{name}` expects a bool (true/false), got {value!r}")
        return parsed
    if hint is int:
        if type(parsed) is not int:
            raise ConfigError(f"parameter `{name}` expects an int, got {value!r}")
        return parsed
    if hint is float:
        if type(parsed) in (int, float):
            return float(parsed)  # type: ignore[arg-type]
        try:
            return float(str(value))
        except ValueError:
            raise ConfigError(f"parameter `{name}` expects a number, got {value!r}") from None
    raise ConfigError(f"parameter `{name}` has type {hint}, which --param cannot set")


def build_config(config_class: type[Any], params: Mapping[str, object], *,
                 node: str = "node") -> Any:
    """One validated Config from parameters (text as on the command line, or values).

    Text values are parsed as YAML scalars and converted to the field's type: ``bool``
    (true/false), ``int``, ``float``, ``str`` (taken verbatim unless YAML-quoted),
    ``Path``, ``X | None`` (``null`` or empty for None) and ``tuple[X, ...]`` (a YAML
    list, or one value).

    Raises
    ------
    ConfigError
        An unknown parameter (the message lists the known ones), a value of the wrong
        type, or the Config's own validation (``__post_init__``) failing.
    """
    fields = {f.name: f for f in dataclasses.fields(config_class) if f.init}
    hints = typing.get_type_hints(config_class)
    kwargs: dict[str, object] = {}
    for name, value in params.items():
        if name not in fields:
            known = ", ".join(sorted(fields)) or "none"
            raise ConfigError(f"unknown parameter {name!r} for {node}; known: {known}")
        kwargs[name] = _convert(value, hints[name], name)
    try:
        return config_class(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{node}: {exc}") from exc


def parameters_help(config_class: type[Any]) -> str:
    """One line per parameter: name, type and default, for ``--help``."""
    hints = typing.get_type_hints(config_class)
    lines = []
    for field in dataclasses.fields(config_class):
        if not field.init:
            continue
        default = (repr(field.default) if field.default is not dataclasses.MISSING
                   else "required")
        hint = hints[field.name]
        name = str(hint) if typing.get_origin(hint) is not None else hint.__name__
        lines.append(f"  {field.name} ({name}, default {default})")
    return "parameters (--param NAME=VALUE):\n" + ("\n".join(lines) or "  none")

