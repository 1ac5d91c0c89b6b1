"""Entry point of the ``torquematch`` command.

Each verb lives in its own module exposing ``add_arguments(parser)`` and
``main(args) -> int``. Only the module of the verb being run is imported, so that
``torquematch topic hz`` does not pay for loading MuJoCo. SIGINT and SIGTERM stop every
verb, even in a process started with SIGINT ignored (``tools.signals``).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from protocol.logs import configure_logging
from tools.errors import CommandError
from tools.signals import interrupted_by_signals

VERBS: dict[str, tuple[str, str]] = {
    "demo": ("tools.demo", "the main job, one command"),
    "launch": ("tools.launch_cmd", "start a graph from a launch file"),
    "run": ("tools.run", "run one node"),
    "bus": ("tools.bus_cmd", "run the message bus on its own"),
    "topic": ("tools.topic", "list, echo or measure topics"),
    "bag": ("tools.bag", "record, play, inspect or export MCAP bags"),
    "features": ("tools.features", "physics-based features of a clip"),
    "data": ("tools.data", "download mocap data (the CMU subset)"),
    "db": ("tools.db", "build or inspect a feature database"),
    "query": ("tools.query", "rank database motions by similarity to a clip"),
    "eval": ("tools.eval", "measure retrieval quality over a database"),
    "bench": ("tools.bench", "benchmarks that print JSON figures"),
}


def build_parser(verb: str | None) -> argparse.ArgumentParser:
    """The argument parser, with the full options of ``verb`` only (if given)."""
    parser = argparse.ArgumentParser(
        prog="torquematch", description="Live, physics-based similarity search over mocap."
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    for name, (module_name, summary) in VERBS.items():
        sub = verbs.add_parser(name, help=summary, description=summary)
        if name == verb:
            importlib.import_module(module_name).add_arguments(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    verb = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(verb if verb in VERBS else None).parse_args(argv)
    configure_logging(logging.DEBUG if args.verbose else logging.INFO)
    module = importlib.import_module(VERBS[args.verb][0])
    try:
        with interrupted_by_signals():
            return int(module.main(args))
    except CommandError as error:
        print(f"torquematch {args.verb}: error: {error}", file=sys.stderr)
        return 2
    except RuntimeError as error:
        from protocol.endpoints import BusError  # imported here: it loads zmq

        if not isinstance(error, BusError):
            raise
        print(f"torquematch {args.verb}: error: {error}", file=sys.stderr)  # keys, binds
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # stdout went away (e.g. `| head`): not an error of ours; silence the final flush
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
