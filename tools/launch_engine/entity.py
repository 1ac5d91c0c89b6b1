"""The YAML side of a launch file: entities that remember where they are written.

A launch file is loaded with PyYAML's safe composer, which keeps each node's position, so
every attribute error can say file, line, entity and attribute. An ``Entity`` wraps one
mapping (an action such as ``node:``, or an item of a list attribute such as a ``param``);
actions read their attributes through it and then call ``check_unknown`` so that a
misspelt attribute is an error rather than silently ignored.
"""

from __future__ import annotations

from typing import TextIO

import yaml
from yaml.constructor import ConstructorError, SafeConstructor

from tools.launch_engine.errors import LaunchError, Problem
from tools.launch_engine.substitutions import Literal, Text, parse_text

Scalar = str | int | float | bool
"""The YAML scalars an attribute may hold (``null`` is treated as absent)."""

_LABEL_KEYS = ("name", "exec", "file", "from")


def scalar_text(value: Scalar) -> str:
    """A scalar as YAML text that reads back as the same value (``True`` -> ``true``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def _construct_scalar(node: yaml.Node) -> object:
    return SafeConstructor().construct_object(node, deep=True)


class Entity:
    """One mapping of a launch file, with its attributes' positions.

    Parameters
    ----------
    node : yaml.MappingNode
        The composed mapping.
    type_name : str
        What the mapping is: the action name (``node``, ``arg``...) or the list attribute
        it is an item of (``param``, ``remap``).
    file : str
        The launch file, for messages.
    line : int
        1-based line of the entity (the action's key), for messages.
    """

    def __init__(self, node: yaml.MappingNode, *, type_name: str, file: str, line: int) -> None:
        self.type_name = type_name
        self.file = file
        self.line = line
        self.label = type_name
        self._values: dict[str, yaml.Node] = {}
        self._key_lines: dict[str, int] = {}
        self._used: set[str] = set()
        defects: list[Problem] = []
        for key_node, value_node in node.value:
            key_line = key_node.start_mark.line + 1
            try:
                key = (_construct_scalar(key_node) if isinstance(key_node, yaml.ScalarNode)
                       else None)
            except ConstructorError:
                key = None
            if not isinstance(key, str):
                written = key_node.value if isinstance(key_node, yaml.ScalarNode) else key_node.id
                defects.append(self._problem(
                    f"attribute names must be plain strings, got {written!r}", line=key_line))
            elif key in self._values:
                defects.append(self._problem("is given twice", attribute=key, line=key_line))
            else:
                self._values[key] = value_node
                self._key_lines[key] = key_line
        self.label = self._make_label()
        self.defects = tuple(defects)
        """Problems of the mapping itself (duplicate or non-string keys), raised by the parser
        before the entity is parsed."""

    def _make_label(self) -> str:
        for key in _LABEL_KEYS:
            node = self._values.get(key)
            if isinstance(node, yaml.ScalarNode) and node.value:
                return f"{self.type_name} {node.value!r}"
        return self.type_name

    def _problem(self, message: str, *, attribute: str = "", line: int | None = None) -> Problem:
        return Problem(
            file=self.file, line=self.line if line is None else line,
            entity=self.label, attribute=attribute, message=message,
        )

    def error(self, message: str, *, attribute: str = "") -> LaunchError:
        """A ``LaunchError`` about this entity (or its ``attribute``), for the caller to raise."""
        line = self._key_lines.get(attribute, self.line) if attribute else self.line
        return LaunchError([self._problem(message, attribute=attribute, line=line)])

    def attribute_line(self, name: str) -> int:
        """The line of attribute ``name`` (the entity's line if it is absent)."""
        return self._key_lines.get(name, self.line)

    def has(self, name: str) -> bool:
        """Whether attribute ``name`` is written (with a non-null value)."""
        node = self._values.get(name)
        if isinstance(node, yaml.ScalarNode):
            return not node.tag.endswith(":null")
        return node is not None

    def _scalar(self, name: str, *, optional: bool) -> Scalar | None:
        self._used.add(name)
        if not self.has(name):
            if optional:
                return None
            raise self.error("is required", attribute=name)
        node = self._values[name]
        if not isinstance(node, yaml.ScalarNode):
            raise self.error("must be a single value (a string, number or boolean)", attribute=name)
        try:
            value = _construct_scalar(node)
        except ConstructorError as error:
            raise self.error(f"cannot be read: {error.problem}", attribute=name) from error
        if not isinstance(value, str | int | float | bool):
            raise self.error(
                f"must be a string, number or boolean, got {type(value).__name__}", attribute=name
            )
        return value

    def _string(self, name: str, *, optional: bool) -> str | None:
        value = self._scalar(name, optional=optional)
        if value is not None and not isinstance(value, str):
            raise self.error(f"must be a string, got {value!r}", attribute=name)
        return value

    def _text(self, name: str, *, optional: bool) -> Text | None:
        value = self._scalar(name, optional=optional)
        if value is None:
            return None
        if not isinstance(value, str):
            return (Literal(scalar_text(value)),)
        try:
            return parse_text(value)
        except ValueError as error:
            raise self.error(str(error), attribute=name) from error

    def string(self, name: str) -> str:
        """Required attribute ``name``, written as a string (not a number or boolean)."""
        return self._string(name, optional=False) or ""

    def optional_string(self, name: str) -> str | None:
        """Attribute ``name`` as a string, or ``None`` if absent."""
        return self._string(name, optional=True)

    def text(self, name: str) -> Text:
        """Required attribute ``name`` as text with substitutions (numbers and booleans as
        YAML text)."""
        return self._text(name, optional=False) or ()

    def optional_text(self, name: str) -> Text | None:
        """Attribute ``name`` as text with substitutions, or ``None`` if absent."""
        return self._text(name, optional=True)

    def get_entities(self, name: str) -> list[Entity]:
        """Attribute ``name`` as a list of mappings (e.g. ``param``); empty when absent."""
        self._used.add(name)
        if not self.has(name):
            return []
        node = self._values[name]
        items = node.value if isinstance(node, yaml.SequenceNode) else None
        if items is None or not all(isinstance(item, yaml.MappingNode) for item in items):
            raise self.error("must be a list of mappings", attribute=name)
        entities = [
            Entity(item, type_name=name, file=self.file, line=item.start_mark.line + 1)
            for item in items
        ]
        defects = [problem for entity in entities for problem in entity.defects]
        if defects:
            raise LaunchError(defects)
        return entities

    def get_actions(self, name: str) -> list[Entity]:
        """Attribute ``name`` as a list of actions (``- node: {...}``); empty when absent."""
        self._used.add(name)
        if not self.has(name):
            return []
        where = f"{self.label}: attribute '{name}'"
        return actions_of(self._values[name], file=self.file, where=where)

    def check_unknown(self, known: tuple[str, ...]) -> None:
        """Raise if the entity has attributes no one read: they are misspelt or unsupported."""
        unknown = [key for key in self._values if key not in self._used]
        if unknown:
            key = unknown[0]
            raise self.error(f"is not known; {self.type_name} takes {', '.join(known)}",
                             attribute=key)


def actions_of(node: yaml.Node, *, file: str, where: str) -> list[Entity]:
    """The action entities of a ``launch:`` (or ``children:``) list of single-key mappings."""
    line = node.start_mark.line + 1
    if not isinstance(node, yaml.SequenceNode):
        raise LaunchError([Problem(
            file=file, line=line, entity=where, attribute="",
            message="must be a list of actions such as '- node: {...}'",
        )])
    entities = []
    for item in node.value:
        item_line = item.start_mark.line + 1
        if not isinstance(item, yaml.MappingNode) or len(item.value) != 1:
            raise LaunchError([Problem(
                file=file, line=item_line, entity=where, attribute="",
                message="each action is a mapping with one key, such as '- node: {...}'",
            )])
        ((key_node, value_node),) = item.value
        type_name = key_node.value if isinstance(key_node, yaml.ScalarNode) else repr(key_node)
        if not isinstance(value_node, yaml.MappingNode):
            raise LaunchError([Problem(
                file=file, line=item_line, entity=type_name, attribute="",
                message="its attributes must be a mapping",
            )])
        entities.append(Entity(value_node, type_name=type_name, file=file, line=item_line))
    return entities


def load_actions(stream: TextIO | str, *, file: str) -> list[Entity]:
    """The top-level actions of a launch file's text (``launch:`` then a list of actions)."""
    try:
        root = yaml.compose(stream, Loader=yaml.SafeLoader)
    except yaml.MarkedYAMLError as error:
        mark = error.problem_mark or error.context_mark
        line = mark.line + 1 if mark is not None else 0
        raise LaunchError([Problem(
            file=file, line=line, entity="launch", attribute="",
            message=f"is not valid YAML: {error.problem or error}",
        )]) from error
    except yaml.YAMLError as error:
        raise LaunchError([Problem(
            file=file, line=0, entity="launch", attribute="", message=f"is not valid YAML: {error}",
        )]) from error
    keys = (
        [key.value for key, _ in root.value if isinstance(key, yaml.ScalarNode)]
        if isinstance(root, yaml.MappingNode) else []
    )
    if root is None or keys != ["launch"]:
        line = root.start_mark.line + 1 if root is not None else 0
        raise LaunchError([Problem(
            file=file, line=line, entity="launch", attribute="",
            message="a launch file is a mapping with the single key 'launch:'",
        )])
    return actions_of(root.value[0][1], file=file, where="launch")
