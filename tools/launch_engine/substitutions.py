"""Substitutions in launch file strings: ``$(var NAME)`` and ``$(env NAME [DEFAULT])``.

A string is parsed once into parts (literal text and substitutions) when the file is read,
so a malformed substitution is reported with the attribute it is in; the parts are
performed later, against the launch arguments in scope and the environment.

- ``$(var NAME)``: the value of launch argument ``NAME``, which must be declared (``arg``)
  before it is used.
- ``$(env NAME)``: environment variable ``NAME``, which must be set;
  ``$(env NAME DEFAULT)`` falls back to ``DEFAULT`` (the rest of the text, spaces
  included; write ``''`` for an empty default).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


@dataclass(frozen=True, slots=True)
class Literal:
    """Plain text."""

    text: str


@dataclass(frozen=True, slots=True)
class Var:
    """``$(var name)``: a launch argument."""

    name: str


@dataclass(frozen=True, slots=True)
class Env:
    """``$(env name [default])``: an environment variable; ``default`` is ``None`` if not given."""

    name: str
    default: str | None


Part = Literal | Var | Env
Text = tuple[Part, ...]


def _unquote(text: str) -> str:
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"":
        return text[1:-1]
    return text


def _parse_one(body: str) -> Part:
    kind, _, rest = body.strip().partition(" ")
    rest = rest.strip()
    if kind == "var":
        if not _NAME.match(rest):
            raise ValueError(f"'$({body})' must name one argument, as in '$(var clip)'")
        return Var(rest)
    if kind == "env":
        name, _, default = rest.partition(" ")
        if not _NAME.match(name):
            raise ValueError(f"'$({body})' must name a variable, as in '$(env HOME)'")
        default = default.strip()
        return Env(name, _unquote(default) if default else None)
    raise ValueError(f"unknown substitution '$({body})'; known: $(var NAME), $(env NAME [DEFAULT])")


def parse_text(value: str) -> Text:
    """Split ``value`` into literal text and substitutions.

    Raises
    ------
    ValueError
        For an unknown substitution, a ``$(`` without its ``)``, a nested substitution, or
        a substitution without its name.
    """
    parts: list[Part] = []
    position = 0
    while (start := value.find("$(", position)) >= 0:
        end = value.find(")", start)
        if end < 0:
            raise ValueError(f"'$(' at character {start + 1} of {value!r} is never closed")
        body = value[start + 2:end]
        if "$(" in body:
            raise ValueError(f"substitutions cannot be nested: {value!r}")
        if start > position:
            parts.append(Literal(value[position:start]))
        parts.append(_parse_one(body))
        position = end + 1
    if position < len(value) or not parts:
        parts.append(Literal(value[position:]))
    return tuple(parts)


def perform(text: Text, *, variables: Mapping[str, str], environ: Mapping[str, str]) -> str:
    """The string ``text`` stands for, given the arguments in scope and the environment.

    Raises
    ------
    ValueError
        For ``$(var x)`` of an argument not declared in scope, or ``$(env X)`` of an unset
        variable without a default.
    """
    pieces = []
    for part in text:
        if isinstance(part, Literal):
            pieces.append(part.text)
        elif isinstance(part, Var):
            if part.name not in variables:
                declared = ", ".join(sorted(variables)) or "none"
                raise ValueError(
                    f"uses $(var {part.name}) but no argument {part.name!r} is declared before "
                    f"it (declared: {declared})"
                )
            pieces.append(variables[part.name])
        elif part.name in environ:
            pieces.append(environ[part.name])
        elif part.default is not None:
            pieces.append(part.default)
        else:
            raise ValueError(
                f"uses $(env {part.name}) but {part.name} is not set; give a default as in "
                f"$(env {part.name} DEFAULT)"
            )
    return "".join(pieces)

