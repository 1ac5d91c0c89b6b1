"""``torquematch run NODE [--name N] [--namespace NS] [--param k=v ...] [--remap /a:=/b ...]
[--bus PUB,SUB]``: run one node in this process.

``NODE`` is a package under ``nodes/`` that has a ``node.py``; its ``main(argv)`` gets
every argument after ``NODE`` (see `protocol.process.main` for the options and exit codes).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

import nodes


def available_nodes() -> list[str]:
    """Names of the packages under ``nodes/`` that have a ``node.py``, sorted."""
    root = Path(nodes.__file__).parent
    return sorted(p.parent.name for p in root.glob("*/node.py")
                  if (p.parent / "__init__.py").is_file())


def add_arguments(parser: argparse.ArgumentParser) -> None:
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
    return int(module.main(list(args.node_args)))
