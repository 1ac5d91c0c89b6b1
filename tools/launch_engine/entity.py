"""The YAML side of a launch file: entities that remember where they are written.

A launch file is composed by a PyYAML safe loader that keeps each node's position, so
every attribute error can say file, line, entity and attribute, and that refuses anchors,
aliases and deep nesting (``limits``) before they can cost memory or time. An ``Entity`` wraps one
mapping (an action such as ``node:``, or an item of a list attribute such as a ``param``);
actions read their attributes through it and then call ``check_unknown`` so that a
misspelt attribute is an error rather than silently ignored.
"""

from __future__ import annotations

from collections.abc import Mapping

import yaml
from yaml.constructor import ConstructorError, SafeConstructor

from tools.launch_engine.errors import LaunchError, Problem
from tools.launch_engine.limits import MAX_YAML_DEPTH
from tools.launch_engine.substitutions import Literal, Text, parse_text

Scalar = str | int | float | bool
"""The YAML scalars an attribute may hold (``null`` is treated as absent)."""

_LABEL_KEYS = ("name", "exec", "file", "from")


def scalar_text(value: Scalar) -> str:
    """A scalar as YAML text that reads back as the same value (``True`` -> ``true``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


_UNREADABLE = (ConstructorError, ValueError, OverflowError)
"""What constructing a scalar may raise: a bad tag, an int beyond Python's digit limit, an
impossible date."""


def _construct_scalar(node: yaml.Node) -> object:
    return SafeConstructor().construct_object(node, deep=True)


class _Refused(yaml.MarkedYAMLError):
    """YAML that is valid but not allowed in a launch file; ``problem`` says why."""


class _LaunchLoader(yaml.SafeLoader):
    """The safe loader, refusing anchors, aliases and nesting deeper than ``MAX_YAML_DEPTH``
    as it composes (so neither recursion nor alias expansion can run away)."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def fetch_flow_collection_start(self, TokenClass: type) -> None:
        # PyYAML's scanner keeps a possible key per open bracket and rechecks them all at
        # each token: refuse deep brackets here, before that turns quadratic
        if self.flow_level >= MAX_YAML_DEPTH:
            raise _Refused(problem=f"nests collections deeper than {MAX_YAML_DEPTH} levels",
                           problem_mark=self.get_mark())
        super().fetch_flow_collection_start(TokenClass)

    def compose_node(self, parent: yaml.Node | None, index: object) -> yaml.Node | None:
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            raise _Refused(problem=f"uses the alias '*{event.anchor}'; anchors and aliases are "
                                   "not allowed in launch files", problem_mark=event.start_mark)
        anchor = getattr(event, "anchor", None)
        if anchor is not None:
            raise _Refused(problem=f"defines the anchor '&{anchor}'; anchors and aliases are "
                                   "not allowed in launch files", problem_mark=event.start_mark)
        if not isinstance(event, yaml.CollectionStartEvent):
            return super().compose_node(parent, index)
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                raise _Refused(problem=f"nests collections deeper than {MAX_YAML_DEPTH} levels",
                               problem_mark=event.start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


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
            except _UNREADABLE:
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
        except (ValueError, OverflowError) as error:
            raise self.error(f"cannot be read: {error}", attribute=name) from error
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

    def check_unknown(self, known: tuple[str, ...], *,
                      hints: Mapping[str, str] | None = None) -> None:
        """Raise, naming each, if the entity has attributes no one read: they are misspelt or
        unsupported. ``hints`` gives a better message for attributes often written by mistake."""
        unknown = [key for key in self._values if key not in self._used]
        if unknown:
            takes = f"is not known; {self.type_name} takes {', '.join(known)}"
            raise LaunchError([
                problem for key in unknown
                for problem in self.error((hints or {}).get(key, takes), attribute=key).problems
            ])


def actions_of(node: yaml.Node, *, file: str, where: str) -> list[Entity]:
    """The action entities of a ``launch:`` (or ``children:``) list of single-key mappings."""
    line = node.start_mark.line + 1
    if not isinstance(node, yaml.SequenceNode):
        raise LaunchError([Problem(
            file=file, line=line, entity=where, attribute="",
            message="must be a list of actions such as '- node: {...}'",
        )])
    entities = []
    problems = []
    for item in node.value:
        item_line = item.start_mark.line + 1
        if not isinstance(item, yaml.MappingNode) or len(item.value) != 1:
            problems.append(Problem(
                file=file, line=item_line, entity=where, attribute="",
                message="each action is a mapping with one key, such as '- node: {...}'",
            ))
            continue
        ((key_node, value_node),) = item.value
        type_name = (key_node.value if isinstance(key_node, yaml.ScalarNode)
                     else f"<{key_node.id}>")
        if not isinstance(value_node, yaml.MappingNode):
            problems.append(Problem(
                file=file, line=item_line, entity=type_name, attribute="",
                message="its attributes must be a mapping",
            ))
            continue
        entities.append(Entity(value_node, type_name=type_name, file=file, line=item_line))
    if problems:
        raise LaunchError(problems)
    return entities


def load_actions(text: str, *, file: str) -> list[Entity]:
    """The top-level actions of a launch file's text (``launch:`` then a list of actions)."""
    loader: _LaunchLoader | None = None
    try:
        loader = _LaunchLoader(text)
        root = loader.get_single_node()
    except _Refused as error:
        line = error.problem_mark.line + 1 if error.problem_mark is not None else 0
        raise LaunchError([Problem(
            file=file, line=line, entity="launch", attribute="", message=str(error.problem),
        )]) from error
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
    finally:
        if loader is not None:
            loader.dispose()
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
