"""``group``: actions under a namespace (``namespace``, ``scoped``, ``forwarding``, ``keep``,
``children``), as ``GroupAction`` of ROS 2's YAML dialect.

With ``scoped: true`` (the default) the arguments declared among the children are not
visible after the group. With ``forwarding: false`` (scoped groups only) the children do not
see the arguments declared before the group, only those the ``keep`` list (``{name, value}``)
sets. ``namespace`` (ROS 2 writes ``push_ros_namespace`` among the children) applies to the
children only.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import partial
from typing import TYPE_CHECKING

from tools.launch_engine.actions.include import ArgumentItem, parse_argument_item
from tools.launch_engine.context import (
    Action,
    LaunchContext,
    Scope,
    check_namespace,
    parse_bool,
)
from tools.launch_engine.entity import Entity
from tools.launch_engine.errors import Collector
from tools.launch_engine.substitutions import Text

if TYPE_CHECKING:
    from tools.launch_engine.parser import Parser

_ATTRIBUTES = ("namespace", "scoped", "forwarding", "keep", "children")
_HINTS = {"launch": "a group's actions go under 'children:' (ROS 2's YAML dialect), not "
                    "'launch:'"}


@dataclass(frozen=True, slots=True, kw_only=True)
class GroupAction:
    """A ``group`` entity and its parsed children."""

    entity: Entity
    namespace: Text | None
    scoped: Text | None
    forwarding: Text | None
    keep: tuple[ArgumentItem, ...]
    children: tuple[Action, ...]

    @classmethod
    def parse(cls, entity: Entity, parser: Parser) -> GroupAction:
        problems = Collector()
        namespace = problems.attempt(partial(entity.optional_text, "namespace"))
        scoped = problems.attempt(partial(entity.optional_text, "scoped"))
        forwarding = problems.attempt(partial(entity.optional_text, "forwarding"))
        keep = [item for entry in problems.attempt(partial(entity.get_entities, "keep")) or ()
                if (item := problems.attempt(partial(parse_argument_item, entry))) is not None]
        children = problems.attempt(
            lambda: parser.parse_actions(entity.get_actions("children")))
        problems.attempt(partial(entity.check_unknown, _ATTRIBUTES, hints=_HINTS))
        problems.raise_if_any()
        return cls(entity=entity, namespace=namespace, scoped=scoped, forwarding=forwarding,
                   keep=tuple(keep), children=tuple(children or ()))

    def _flag(self, context: LaunchContext, scope: Scope, text: Text | None,
              attribute: str) -> bool:
        if text is None:
            return True
        performed = context.perform(text, scope, self.entity, attribute)
        value = parse_bool(performed)
        if value is None:
            raise self.entity.error(f"must be true or false, got {performed!r}",
                                    attribute=attribute)
        return value

    def _inner_namespace(self, context: LaunchContext, scope: Scope) -> str:
        if self.namespace is None:
            return scope.namespace
        namespace = context.perform(self.namespace, scope, self.entity, "namespace")
        if (why := check_namespace(namespace)) is not None:
            raise self.entity.error(why, attribute="namespace")
        return scope.with_namespace(namespace).namespace

    def resolve(self, context: LaunchContext, scope: Scope) -> Scope:
        problems = Collector()
        scoped = problems.attempt(partial(self._flag, context, scope, self.scoped, "scoped"))
        forwarding = problems.attempt(
            partial(self._flag, context, scope, self.forwarding, "forwarding"))
        if scoped is False and self.forwarding is not None:
            problems.add(self.entity.error("applies to scoped groups only; remove it or set "
                                           "scoped: true", attribute="forwarding"))
        namespace = problems.attempt(partial(self._inner_namespace, context, scope))
        kept = {
            item.name: value for item in self.keep
            if (value := problems.attempt(
                partial(context.perform, item.value, scope, item.entity, "value"))) is not None
        }
        problems.raise_if_any()
        visible = scope.variables if forwarding else {}
        inner = replace(scope, namespace=namespace or scope.namespace,
                        variables={**visible, **kept})
        after = context.resolve_all(list(self.children), inner)
        if scoped:
            return scope
        return replace(scope, variables=after.variables)
