"""``arg``: declare a launch argument (``name``, ``default``, ``description``).

The value comes from the command line (``name:=value``) or the including file's ``arg``
list, else from ``default``; an argument without either is reported as missing. Once
declared, ``$(var name)`` refers to it in the actions that follow.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from tools.launch_engine.context import NAME, LaunchContext, Scope
from tools.launch_engine.entity import Entity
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
        name = entity.string("name")
        if not NAME.match(name):
            raise entity.error(f"must be a name (letters, digits, '_'), got {name!r}",
                               attribute="name")
        default = entity.optional_text("default")
        description = entity.optional_string("description") or ""
        entity.check_unknown(_ATTRIBUTES)
        return cls(entity=entity, name=name, default=default, description=description)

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
