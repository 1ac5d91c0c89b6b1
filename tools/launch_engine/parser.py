"""Parse launch files into actions and resolve them into a graph of nodes, checking all of it.

The core knows actions only by name: each action module parses its own entity
(``parse(entity, parser)``) and resolves itself against a scope. Every problem of a file
is collected and raised together as one ``LaunchError`` before anything is started.
"""

from __future__ import annotations

import importlib.util
import os
import stat
from collections.abc import Collection, Iterator, Mapping
from pathlib import Path
from typing import Protocol

from tools.launch_engine.actions.arg import DeclareArgument
from tools.launch_engine.actions.group import GroupAction
from tools.launch_engine.actions.include import IncludeAction
from tools.launch_engine.actions.node import NodeAction
from tools.launch_engine.context import Action, LaunchContext, LaunchGraph, NodeSpec, Scope
from tools.launch_engine.entity import Entity, load_actions
from tools.launch_engine.errors import LaunchError, LaunchLimitError, Problem
from tools.launch_engine.limits import MAX_FILE_BYTES


class _ActionType(Protocol):
    def parse(self, entity: Entity, parser: Parser) -> Action: ...


ACTIONS: dict[str, _ActionType] = {
    "arg": DeclareArgument,
    "node": NodeAction,
    "include": IncludeAction,
    "group": GroupAction,
}
"""Action name in a launch file -> its class."""


def node_packages() -> frozenset[str]:
    """The node packages a launch file may ``exec``: folders of ``nodes/`` with a ``node.py``."""
    spec = importlib.util.find_spec("nodes")
    folders = spec.submodule_search_locations if spec is not None else None
    return frozenset(
        child.name
        for folder in folders or ()
        for child in Path(folder).iterdir()
        if (child / "node.py").is_file()
    )


def declared_arguments(actions: Collection[Action]) -> Iterator[DeclareArgument]:
    """The ``arg`` actions of a file, including those inside groups (not inside includes)."""
    for action in actions:
        if isinstance(action, DeclareArgument):
            yield action
        elif isinstance(action, GroupAction):
            yield from declared_arguments(action.children)


def read_launch_file(path: Path) -> str:
    """The text of the launch file at ``path``: a regular file of at most ``MAX_FILE_BYTES``
    bytes of UTF-8 (a FIFO or device such as ``/dev/zero`` is refused, never read).

    Raises
    ------
    OSError
        If it cannot be opened or read.
    ValueError
        If it is not a regular file, is too large or is not UTF-8.
    """
    descriptor = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    if not stat.S_ISREG(os.fstat(descriptor).st_mode):
        os.close(descriptor)
        raise ValueError("not a regular file")
    with os.fdopen(descriptor, "rb") as file:
        data = file.read(MAX_FILE_BYTES + 1)
    if len(data) > MAX_FILE_BYTES:
        raise ValueError(f"larger than {MAX_FILE_BYTES} bytes, the limit of a launch file")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise ValueError(f"not UTF-8 text ({error.reason} at byte {error.start})") from error


class Parser:
    """Reads launch files into actions (each file once) and checks their arguments."""

    def __init__(self) -> None:
        self._files: dict[Path, list[Action]] = {}

    def parse_actions(self, entities: list[Entity]) -> list[Action]:
        """Parse each entity with its action's ``parse``; raise every problem found together."""
        actions: list[Action] = []
        problems: list[Problem] = []
        for entity in entities:
            action_type = ACTIONS.get(entity.type_name)
            try:
                if entity.defects:
                    raise LaunchError(entity.defects)
                if action_type is None:
                    raise entity.error(
                        f"is not an action; known actions: {', '.join(ACTIONS)}"
                    )
                actions.append(action_type.parse(entity, self))
            except LaunchError as error:
                problems.extend(error.problems)
        if problems:
            raise LaunchError(problems)
        return actions

    def parse_text(self, text: str, *, file: str) -> list[Action]:
        """The actions of a launch file's text; ``file`` names it in messages."""
        size = len(text.encode("utf-8", "surrogatepass"))
        if size > MAX_FILE_BYTES:
            raise LaunchError([Problem(
                file=file, line=0, entity="launch", attribute="",
                message=f"is {size} bytes; a launch file has at most {MAX_FILE_BYTES}",
            )])
        return self.parse_actions(load_actions(text, file=file))

    def parse_file(self, path: Path, *, entity: Entity | None = None) -> list[Action]:
        """The actions of the file at ``path``; a read error is reported against ``entity``
        (the include that names it) if given."""
        if path not in self._files:
            try:
                text = read_launch_file(path)
            except (OSError, ValueError) as error:
                message = f"cannot read {path}: {error}"
                if entity is not None:
                    raise entity.error(message, attribute="file") from error
                raise LaunchError([Problem(
                    file=str(path), line=0, entity="launch", attribute="", message=message,
                )]) from error
            self._files[path] = self.parse_text(text, file=str(path))
        return self._files[path]

    def check_arguments(
        self, actions: list[Action], given: Mapping[str, str], *, file: str,
        where: Entity | None,
    ) -> None:
        """Check ``given`` against the arguments the file declares: no unknown names, and a
        value for every argument without a default. ``where`` is the include giving them
        (``None``: the command line)."""
        declared = list(declared_arguments(actions))
        names = [argument.name for argument in declared]
        problems = []
        for name in given:
            if name not in names:
                message = (f"{name!r} is not an argument of {file}; it declares: "
                           f"{', '.join(names) or 'none'}")
                if where is None:
                    problems.append(Problem(file=file, line=0, entity="command line",
                                            attribute="", message=message))
                else:
                    problems.extend(where.error(message, attribute="arg").problems)
        missing = [argument for argument in declared
                   if argument.default is None and argument.name not in given]
        for argument in missing:
            how = (f"give {argument.name}:=VALUE on the command line" if where is None
                   else f"give it in the arg list of the include at {where.file}:{where.line}")
            about = f"; it is {argument.description}" if argument.description else ""
            problems.extend(argument.entity.error(
                f"is required and has no default; {how}{about}"
            ).problems)
        if problems:
            raise LaunchError(problems)


def _check_unique(nodes: list[NodeSpec]) -> list[Problem]:
    first: dict[str, NodeSpec] = {}
    problems = []
    for node in nodes:
        if node.full_name in first:
            file, _, line = node.origin.rpartition(":")
            problems.append(Problem(
                file=file, line=int(line), entity=f"node {node.name!r}", attribute="name",
                message=f"{node.full_name} is already the name of the node at "
                        f"{first[node.full_name].origin}; give one of them another name",
            ))
        else:
            first[node.full_name] = node
    return problems


def _resolve(
    parser: Parser, actions: list[Action], *, file: str, arguments: Mapping[str, str],
    environ: Mapping[str, str] | None, packages: Collection[str] | None,
) -> LaunchGraph:
    parser.check_arguments(actions, arguments, file=file, where=None)
    context = LaunchContext(
        parser=parser,
        environ=os.environ if environ is None else environ,
        packages=node_packages() if packages is None else packages,
    )
    scope = Scope(file=Path(file).resolve(), given=dict(arguments), variables={}, namespace="/",
                  includes=())
    try:
        final = context.resolve_all(actions, scope)
    except LaunchLimitError as error:
        raise LaunchLimitError([*context.problems, *error.problems]) from error
    problems = context.problems + _check_unique(context.nodes)
    if problems:
        raise LaunchError(problems)
    return LaunchGraph(
        file=file,
        arguments=tuple((name, final.variables[name]) for name in final.variables),
        nodes=tuple(context.nodes),
    )


def load(
    path: str | Path, *, arguments: Mapping[str, str] | None = None,
    environ: Mapping[str, str] | None = None, packages: Collection[str] | None = None,
) -> LaunchGraph:
    """Read, check and resolve the launch file at ``path``.

    Parameters
    ----------
    path : str or Path
        The launch file.
    arguments : mapping, optional
        Values of its arguments (``name:=value`` on the command line).
    environ : mapping, optional
        The environment for ``$(env ...)``; ``os.environ`` by default.
    packages : collection of str, optional
        The node packages ``exec`` may name; those under ``nodes/`` by default.

    Raises
    ------
    LaunchError
        Listing every problem: unreadable or invalid file, unknown action or attribute,
        bad value, missing or unknown argument, undeclared ``$(var)``, unset ``$(env)``,
        unknown node package, duplicate node name, include cycle.
    """
    parser = Parser()
    actions = parser.parse_file(Path(path))
    return _resolve(parser, actions, file=str(path), arguments=arguments or {},
                    environ=environ, packages=packages)


def loads(
    text: str, *, file: str = "<string>", arguments: Mapping[str, str] | None = None,
    environ: Mapping[str, str] | None = None, packages: Collection[str] | None = None,
) -> LaunchGraph:
    """Like ``load``, for launch file text; ``file`` names it and anchors relative includes."""
    parser = Parser()
    actions = parser.parse_text(text, file=file)
    return _resolve(parser, actions, file=file, arguments=arguments or {},
                    environ=environ, packages=packages)
