"""``node``: one node process (``exec``, ``name``, ``namespace``, ``param``, ``remap``,
``respawn``, ``respawn_delay``).

``exec`` names a node package under ``nodes/``; ``param`` is a list of ``{name, value}``
passed as ``--param name=value``; ``remap`` a list of ``{from, to}`` passed as
``--remap from:=to``. With ``respawn: true`` the supervisor restarts the node when it
exits, after ``respawn_delay`` seconds (default 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from tools.launch_engine.context import (
    NAME,
    LaunchContext,
    NodeSpec,
    Scope,
    check_namespace,
    join_namespace,
    parse_bool,
)
from tools.launch_engine.entity import Entity
from tools.launch_engine.substitutions import Text

if TYPE_CHECKING:
    from tools.launch_engine.parser import Parser

_ATTRIBUTES = ("exec", "name", "namespace", "param", "remap", "respawn", "respawn_delay")


@dataclass(frozen=True, slots=True, kw_only=True)
class Parameter:
    """One ``param`` item."""

    entity: Entity
    name: str
    value: Text


@dataclass(frozen=True, slots=True, kw_only=True)
class Remap:
    """One ``remap`` item."""

    entity: Entity
    source: Text
    target: Text


def _parse_parameter(entity: Entity) -> Parameter:
    name = entity.string("name")
    if not NAME.match(name):
        raise entity.error(f"must be a parameter name (letters, digits, '_'), got {name!r}",
                           attribute="name")
    value = entity.text("value")
    entity.check_unknown(("name", "value"))
    return Parameter(entity=entity, name=name, value=value)


def _parse_remap(entity: Entity) -> Remap:
    source = entity.text("from")
    target = entity.text("to")
    entity.check_unknown(("from", "to"))
    return Remap(entity=entity, source=source, target=target)


def _parse_delay(text: str) -> float | None:
    try:
        value = float(text)
    except ValueError:
        return None
    return value if value >= 0 else None


def _check_topic(name: str) -> str | None:
    if not name or any(character.isspace() for character in name) or ":=" in name:
        return f"{name!r} is not a topic name"
    return None


@dataclass(frozen=True, slots=True, kw_only=True)
class NodeAction:
    """A ``node`` entity, parsed; substitutions are performed when it is resolved."""

    entity: Entity
    exec: Text
    name: Text | None
    namespace: Text | None
    params: tuple[Parameter, ...]
    remaps: tuple[Remap, ...]
    respawn: Text | None
    respawn_delay: Text | None

    @classmethod
    def parse(cls, entity: Entity, parser: Parser) -> NodeAction:
        exec_text = entity.text("exec")
        params = tuple(_parse_parameter(item) for item in entity.get_entities("param"))
        seen: dict[str, Parameter] = {}
        for param in params:
            if param.name in seen:
                raise param.entity.error(
                    f"parameter {param.name!r} is set twice (first at line "
                    f"{seen[param.name].entity.line})", attribute="name",
                )
            seen[param.name] = param
        action = cls(
            entity=entity,
            exec=exec_text,
            name=entity.optional_text("name"),
            namespace=entity.optional_text("namespace"),
            params=params,
            remaps=tuple(_parse_remap(item) for item in entity.get_entities("remap")),
            respawn=entity.optional_text("respawn"),
            respawn_delay=entity.optional_text("respawn_delay"),
        )
        entity.check_unknown(_ATTRIBUTES)
        return action

    def resolve(self, context: LaunchContext, scope: Scope) -> Scope:
        entity = self.entity
        exec_name = context.perform(self.exec, scope, entity, "exec")
        if exec_name not in context.packages:
            known = ", ".join(sorted(context.packages)) or "none"
            raise entity.error(f"{exec_name!r} is not a node package under nodes/ (there are: "
                               f"{known})", attribute="exec")
        name = exec_name if self.name is None else context.perform(self.name, scope, entity, "name")
        if not NAME.match(name):
            raise entity.error(f"must be a node name (letters, digits, '_'), got {name!r}",
                               attribute="name")
        namespace = scope.namespace
        if self.namespace is not None:
            inner = context.perform(self.namespace, scope, entity, "namespace")
            if (why := check_namespace(inner)) is not None:
                raise entity.error(why, attribute="namespace")
            namespace = join_namespace(scope.namespace, inner)
        respawn = False
        if self.respawn is not None:
            text = context.perform(self.respawn, scope, entity, "respawn")
            parsed = parse_bool(text)
            if parsed is None:
                raise entity.error(f"must be true or false, got {text!r}", attribute="respawn")
            respawn = parsed
        delay = 0.0
        if self.respawn_delay is not None:
            text = context.perform(self.respawn_delay, scope, entity, "respawn_delay")
            parsed_delay = _parse_delay(text)
            if parsed_delay is None:
                raise entity.error(f"must be a number of seconds >= 0, got {text!r}",
                                   attribute="respawn_delay")
            delay = parsed_delay
        params = tuple(
            (param.name, context.perform(param.value, scope, param.entity, "value"))
            for param in self.params
        )
        remaps = []
        for remap in self.remaps:
            pair = (context.perform(remap.source, scope, remap.entity, "from"),
                    context.perform(remap.target, scope, remap.entity, "to"))
            for attribute, topic in zip(("from", "to"), pair, strict=True):
                if (why := _check_topic(topic)) is not None:
                    raise remap.entity.error(why, attribute=attribute)
            remaps.append(pair)
        context.nodes.append(NodeSpec(
            exec=exec_name, name=name, namespace=namespace, params=params,
            remaps=tuple(remaps), respawn=respawn, respawn_delay=delay,
            origin=f"{entity.file}:{entity.line}",
        ))
        return scope
