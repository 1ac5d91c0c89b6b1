"""``arg``: declare a launch argument (``name``, ``default``, ``description``).

The value comes from the command line (``name:=value``) or the including file's ``arg``
list, else from ``default``; an argument without either is reported as missing. Once
declared, ``$(var name)`` refers to it in the actions that follow.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import partial
from typing import TYPE_CHECKING

from tools.launch_engine.context import NAME, LaunchContext, Scope
from tools.launch_engine.entity import Entity
from tools.launch_engine.errors import Collector
from tools.launch_engine.substitutions import Text

if TYPE_CHECKING:
    from tools.launch_engine.parser import Parser

_ATTRIBUTES = ("name", "default", "description")


@dataclass(frozen=True, slots=True, kw_only=True)
class DeclareArgument:
    """A declared launch argument."""

    entity: Entity
    name: str
    default: Text | None
    description: str

    @classmethod
    def parse(cls, entity: Entity, parser: Parser) -> DeclareArgument:
        problems = Collector()
        name = problems.attempt(partial(entity.string, "name"))
        if name is not None and not NAME.match(name):
            problems.add(entity.error(f"must be a name (letters, digits, '_'), got {name!r}",
                                      attribute="name"))
        default = problems.attempt(partial(entity.optional_text, "default"))
        description = problems.attempt(partial(entity.optional_string, "description"))
        problems.attempt(partial(entity.check_unknown, _ATTRIBUTES))
        problems.raise_if_any()
        return cls(entity=entity, name=name or "", default=default,
                   description=description or "")

    def resolve(self, context: LaunchContext, scope: Scope) -> Scope:
        if self.name in scope.variables:
            raise self.entity.error(f"argument {self.name!r} is declared twice")
        if self.name in scope.given:
            value = scope.given[self.name]
        elif self.default is not None:
            value = context.perform(self.default, scope, self.entity, "default")
        else:
            raise self.entity.error("is required and has no default")
        return replace(scope, variables={**scope.variables, self.name: value})
