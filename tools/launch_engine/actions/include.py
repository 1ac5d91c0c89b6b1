"""``include``: the actions of another launch file (``file``, ``arg`` list of ``{name, value}``).

``file`` is relative to the including file. The included file sees only the arguments the
``arg`` list gives it (and its own defaults), not the includer's, so what it depends on is
written where it is included; it inherits the current namespace.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from tools.launch_engine.context import NAME, LaunchContext, Scope
from tools.launch_engine.entity import Entity
from tools.launch_engine.substitutions import Text

if TYPE_CHECKING:
    from tools.launch_engine.parser import Parser


@dataclass(frozen=True, slots=True, kw_only=True)
class IncludeArgument:
    """One item of an include's ``arg`` list."""

    entity: Entity
    name: str
    value: Text


@dataclass(frozen=True, slots=True, kw_only=True)
class IncludeAction:
    """An ``include`` entity; the file is read when it is resolved (its name may hold
    substitutions)."""

    entity: Entity
    file: Text
    arguments: tuple[IncludeArgument, ...]

    @classmethod
    def parse(cls, entity: Entity, parser: Parser) -> IncludeAction:
        file = entity.text("file")
        arguments = []
        for item in entity.get_entities("arg"):
            name = item.string("name")
            if not NAME.match(name):
                raise item.error(f"must be an argument name, got {name!r}", attribute="name")
            arguments.append(IncludeArgument(entity=item, name=name, value=item.text("value")))
            item.check_unknown(("name", "value"))
        entity.check_unknown(("file", "arg"))
        return cls(entity=entity, file=file, arguments=tuple(arguments))

    def resolve(self, context: LaunchContext, scope: Scope) -> Scope:
        name = context.perform(self.file, scope, self.entity, "file")
        path = (scope.file.parent / name).resolve()
        if path in scope.includes or path == scope.file:
            chain = " -> ".join(str(p) for p in (*scope.includes, scope.file, path))
            raise self.entity.error(f"includes itself: {chain}", attribute="file")
        given: dict[str, str] = {}
        for argument in self.arguments:
            if argument.name in given:
                raise argument.entity.error(f"argument {argument.name!r} is given twice",
                                            attribute="name")
            given[argument.name] = context.perform(argument.value, scope, argument.entity, "value")
        actions = context.parser.parse_file(path, entity=self.entity)
        context.parser.check_arguments(actions, given, file=str(path), where=self.entity)
        inner = replace(
            scope, file=path, given=given, variables={}, includes=(*scope.includes, scope.file)
        )
        context.resolve_all(actions, inner)
        return scope
