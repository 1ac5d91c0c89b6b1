"""``torquematch run [--standby] NODE [--name N] [--namespace NS] [--param k=v ...]
[--remap /a:=/b ...] [--bus PUB,SUB]``: run one node in this process.

``NODE`` is a package under ``nodes/`` that has a ``node.py``; its ``main(argv)`` gets
every argument after ``NODE`` (see `protocol.process.main` for the options and exit codes).
With ``--standby`` the node's module is imported and then a line is read from stdin: the
node runs only if it is ``go``, and the command exits 0 at anything else or at the end of
input (the launcher's warm spare, `tools.launch_engine.supervisor`). The process then
ends without the interpreter's teardown (`protocol.process.exit_quickly`).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path
from types import ModuleType

import nodes
from protocol.process import exit_quickly


def available_nodes() -> list[str]:
    """Names of the packages under ``nodes/`` that have a ``node.py``, sorted."""
    root = Path(nodes.__file__).parent
    return sorted(p.parent.name for p in root.glob("*/node.py")
                  if (p.parent / "__init__.py").is_file())


def _load_numba_lowering() -> None:
    """If the node uses numba, have it load what its first compilation (or cache load)
    would: its lowering registries, half a second of imports, paid here by a spare."""
    numba = sys.modules.get("numba")
    if numba is not None:
        numba.njit(lambda x: x + 1)(1)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--standby", action="store_true",
                        help="load the node, then run it only when a line 'go' comes on "
                             "stdin (the launcher's warm spare for a respawn)")
    parser.add_argument("node", metavar="NODE", help="node package under nodes/, e.g. "
                        "mocap_streamer")
    parser.add_argument("node_args", nargs=argparse.REMAINDER, metavar="...",
                        help="--name N --namespace NS --param name=value --remap /a:=/b "
                             "--bus PUB,SUB (NODE --help lists them)")


def main(args: argparse.Namespace) -> int:
    known = available_nodes()
    if args.node not in known:
        print(f"torquematch run: error: unknown node {args.node!r}; available: "
              f"{', '.join(known) or 'none'}", file=sys.stderr)
        return 2
    module = importlib.import_module(f"nodes.{args.node}.node")
    exit_quickly(_run(module, args))


def _run(module: ModuleType, args: argparse.Namespace) -> int:
    """The node's exit code; 0 for a spare that is not told to go."""
    if args.standby:
        _load_numba_lowering()
        try:
            if sys.stdin.readline(16).strip() != "go":
                return 0
        except KeyboardInterrupt:
            return 0
    return int(module.main(list(args.node_args)))
