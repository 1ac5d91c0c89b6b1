"""What resolving a launch description needs: the scope of each action and the results.

Parsing turns a file into actions; resolving walks them with a ``Scope`` (the arguments
visible, the namespace, the file) and collects ``NodeSpec`` objects in a
``LaunchContext``. Problems are collected rather than raised one at a time, so a user
sees every mistake of a file at once.
"""

from __future__ import annotations

import re
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from yaml.constructor import SafeConstructor

from tools.launch_engine.errors import LaunchError, LaunchLimitError, Problem
from tools.launch_engine.limits import MAX_INCLUDES, MAX_NODES, MAX_VALUE_CHARS
from tools.launch_engine.substitutions import Text, perform

if TYPE_CHECKING:
    from tools.launch_engine.entity import Entity
    from tools.launch_engine.parser import Parser

NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
"""Node names, namespace segments and argument names."""


@dataclass(frozen=True, slots=True, kw_only=True)
class NodeSpec:
    """One node process of a resolved graph, ready to be started with ``torquematch run``."""

    exec: str                                # package under nodes/
    name: str                                # node name, without namespace
    namespace: str                           # "/" or "/a/b"
    params: tuple[tuple[str, str], ...]      # (name, value as YAML scalar text)
    remaps: tuple[tuple[str, str], ...]      # (from, to) topic names
    respawn: bool
    respawn_delay: float                     # seconds before a respawn, >= 0
    origin: str                              # "file:line" of its node entity

    @property
    def full_name(self) -> str:
        """Namespace and name, e.g. ``/replay/streamer``."""
        return f"{self.namespace.rstrip('/')}/{self.name}"

    def run_arguments(self) -> list[str]:
        """The arguments of ``torquematch run`` that start this node (after ``run``)."""
        argv = [self.exec, "--name", self.name, "--namespace", self.namespace]
        for key, value in self.params:
            argv += ["--param", f"{key}={value}"]
        for source, target in self.remaps:
            argv += ["--remap", f"{source}:={target}"]
        return argv


@dataclass(frozen=True, slots=True, kw_only=True)
class LaunchGraph:
    """A launch file resolved with its arguments: the nodes to start, in file order."""

    file: str
    arguments: tuple[tuple[str, str], ...]   # top-level arguments and their values
    nodes: tuple[NodeSpec, ...]


_BOOL = re.compile(r"yes|Yes|YES|no|No|NO|true|True|TRUE|false|False|FALSE|on|On|ON|off|Off|OFF")
"""YAML 1.1 booleans, as PyYAML's safe loader resolves them."""


def parse_bool(text: str) -> bool | None:
    """``text`` as a YAML boolean (``true``, ``False``...), or ``None`` if it is not one."""
    word = text.strip()
    return SafeConstructor.bool_values[word.lower()] if _BOOL.fullmatch(word) else None


def join_namespace(outer: str, inner: str) -> str:
    """``inner`` inside ``outer``; an absolute ``inner`` (``/x``) stands on its own."""
    joined = inner if inner.startswith("/") else f"{outer.rstrip('/')}/{inner}"
    return "/" + "/".join(segment for segment in joined.split("/") if segment)


def check_namespace(namespace: str) -> str | None:
    """Why ``namespace`` is not a valid namespace, or ``None`` if it is."""
    for segment in namespace.split("/"):
        if segment and not NAME.match(segment):
            return f"namespace segment {segment!r} is not a name (letters, digits, '_')"
    return None


@dataclass(frozen=True, slots=True, kw_only=True)
class Scope:
    """Where an action is resolved: its file, the arguments it sees and its namespace."""

    file: Path
    given: Mapping[str, str]            # argument values from the command line or the include
    variables: Mapping[str, str]        # arguments declared so far, with their values
    namespace: str
    includes: tuple[Path, ...]          # files being included, outermost first (cycle check)

    def with_namespace(self, namespace: str) -> Scope:
        return replace(self, namespace=join_namespace(self.namespace, namespace))


class Action(Protocol):
    """A parsed launch action: resolving it adds nodes to the context or changes the scope."""

    def resolve(self, context: LaunchContext, scope: Scope) -> Scope:
        """Resolve in ``scope``; return the scope for the actions that follow it."""
        ...


@dataclass(slots=True, kw_only=True)
class LaunchContext:
    """The state of one resolution: nodes found so far, problems, and what it resolves against."""

    parser: Parser
    environ: Mapping[str, str]
    packages: Collection[str]           # node packages that exist under nodes/
    nodes: list[NodeSpec] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)
    includes: int = 0                   # include actions resolved so far

    def perform(self, text: Text, scope: Scope, entity: Entity, attribute: str) -> str:
        """Perform ``text`` in ``scope``, as an error of ``entity``'s ``attribute`` if it fails
        or is longer than ``MAX_VALUE_CHARS``."""
        try:
            value = perform(text, variables=scope.variables, environ=self.environ)
        except ValueError as error:
            raise entity.error(str(error), attribute=attribute) from error
        if len(value) > MAX_VALUE_CHARS:
            raise entity.error(f"is {len(value)} characters once substituted; the limit is "
                               f"{MAX_VALUE_CHARS}", attribute=attribute)
        return value

    def add_node(self, node: NodeSpec, entity: Entity) -> None:
        """Add ``node`` to the graph, refusing the node past ``MAX_NODES``."""
        if len(self.nodes) >= MAX_NODES:
            raise LaunchLimitError(entity.error(
                f"is node number {MAX_NODES + 1}; a launch graph has at most {MAX_NODES} nodes"
            ).problems)
        self.nodes.append(node)

    def count_include(self, entity: Entity) -> None:
        """Count one resolved ``include``, refusing the one past ``MAX_INCLUDES``."""
        self.includes += 1
        if self.includes > MAX_INCLUDES:
            raise LaunchLimitError(entity.error(
                f"is include number {self.includes}; a launch description resolves at most "
                f"{MAX_INCLUDES} includes", attribute="file",
            ).problems)

    def resolve_all(self, actions: list[Action], scope: Scope) -> Scope:
        """Resolve ``actions`` in order, collecting problems instead of stopping at the first."""
        for action in actions:
            try:
                scope = action.resolve(self, scope)
            except LaunchLimitError:
                raise
            except LaunchError as error:
                self.problems.extend(error.problems)
        return scope
