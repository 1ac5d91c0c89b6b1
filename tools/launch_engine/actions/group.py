"""``group``: actions under a namespace (``namespace``, ``scoped``, ``children``).

With ``scoped: true`` (the default) the arguments declared among the children are not
visible after the group; the namespace applies to the children only either way.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from tools.launch_engine.context import Action, LaunchContext, Scope, check_namespace, parse_bool
from tools.launch_engine.entity import Entity
from tools.launch_engine.substitutions import Text

if TYPE_CHECKING:
    from tools.launch_engine.parser import Parser


@dataclass(frozen=True, slots=True, kw_only=True)
class GroupAction:
    """A ``group`` entity and its parsed children."""

    entity: Entity
    namespace: Text | None
    scoped: Text | None
    children: tuple[Action, ...]

    @classmethod
    def parse(cls, entity: Entity, parser: Parser) -> GroupAction:
        namespace = entity.optional_text("namespace")
        scoped = entity.optional_text("scoped")
        children = parser.parse_actions(entity.get_actions("children"))
        entity.check_unknown(("namespace", "scoped", "children"))
        return cls(entity=entity, namespace=namespace, scoped=scoped, children=tuple(children))

    def resolve(self, context: LaunchContext, scope: Scope) -> Scope:
        scoped = True
        if self.scoped is not None:
            text = context.perform(self.scoped, scope, self.entity, "scoped")
            value = parse_bool(text)
            if value is None:
                raise self.entity.error(f"must be true or false, got {text!r}", attribute="scoped")
            scoped = value
        inner = scope
        if self.namespace is not None:
            namespace = context.perform(self.namespace, scope, self.entity, "namespace")
            if (why := check_namespace(namespace)) is not None:
                raise self.entity.error(why, attribute="namespace")
            inner = scope.with_namespace(namespace)
        after = context.resolve_all(list(self.children), inner)
        if scoped:
            return scope
        return replace(scope, variables=after.variables)
