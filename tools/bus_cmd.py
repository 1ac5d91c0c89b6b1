"""``torquematch bus``: run the message bus (the XSUB/XPUB proxy) until SIGINT/SIGTERM.

The launch engine starts it as its own process::

    torquematch bus --bus tcp://127.0.0.1:7511,tcp://127.0.0.1:7512

(``--bus`` defaults to ``$TORQUEMATCH_BUS``, else `protocol.endpoints.DEFAULT_BUS`; add
``,curve=DIR`` for CURVE). Once both endpoints are bound it prints one JSON line on
stdout, ``{"publish": ..., "subscribe": ..., "pid": ...}`` with the bound addresses (so
``tcp://127.0.0.1:*`` works), and runs until a signal, then exits 0 (without the
interpreter's teardown, `protocol.process.exit_quickly`). A port in use or a
bad spec exits 1 or 2 with one line on stderr. With ``--exit-with-parent[=PID]`` (the
launch engine passes its pid) it also stops, exit 0, when its parent process goes away,
like a node (`protocol.node.PARENT_CHECK_S`).

``torquematch bus --generate-keys DIR`` writes a new CURVE key directory and exits.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import types
from pathlib import Path

from protocol.bus import BUS_MESSAGE_BYTES, GUARD_SLACK_BYTES, QUEUE_BYTES, run_bus
from protocol.endpoints import BusEndpoints, BusError, KeyDirectory
from protocol.node import PARENT_CHECK_S
from protocol.process import exit_quickly
from tools.arguments import positive_int

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bus", metavar="PUB,SUB[,curve=DIR]",
                        help="endpoints to bind (default: $TORQUEMATCH_BUS or loopback)")
    parser.add_argument("--generate-keys", type=Path, metavar="DIR",
                        help="write a CURVE key directory (server and client keys) and exit")
    parser.add_argument("--exit-with-parent", nargs="?", type=positive_int, const=0,
                        metavar="PID", help="stop when the parent process (PID) goes away")
    parser.add_argument("--max-message-bytes", type=positive_int, default=BUS_MESSAGE_BYTES,
                        metavar="BYTES", help="largest message forwarded, all its frames "
                        f"together, each counted at least 8 KiB (default {BUS_MESSAGE_BYTES})")
    parser.add_argument("--queue-bytes", type=positive_int, default=QUEUE_BYTES,
                        metavar="BYTES", help="most queued for one subscriber that stops "
                        f"reading (default {QUEUE_BYTES})")
    parser.add_argument("--guard-bytes", type=positive_int, metavar="BYTES",
                        help="resident memory the proxy may grow by before it resets the "
                        "publish side, dropping every publisher's connection (default: "
                        f"queue bytes + {GUARD_SLACK_BYTES})")


def _watch_parent(parent: int, stop: threading.Event) -> None:
    """Set ``stop`` once ``parent`` is no longer our parent (the log line may not reach
    anyone: the stderr pipe usually died with the parent)."""
    while not stop.wait(PARENT_CHECK_S):
        if os.getppid() != parent:
            stop.set()
            logger.warning("parent process %d is gone; stopping", parent)


def main(args: argparse.Namespace) -> int:
    if args.generate_keys is not None:
        try:
            keys = KeyDirectory.generate(args.generate_keys)
        except (BusError, OSError) as exc:
            print(f"torquematch bus: error: {exc}", file=sys.stderr)
            return 1
        print(json.dumps({"keys": str(keys.path)}))
        return 0
    try:
        endpoints = (BusEndpoints.parse(args.bus) if args.bus is not None
                     else BusEndpoints.from_environment())
    except ValueError as exc:
        print(f"torquematch bus: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, frame: types.FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    if args.exit_with_parent is not None:
        threading.Thread(target=_watch_parent, args=(args.exit_with_parent or os.getppid(),
                                                     stop), name="parent-watch",
                         daemon=True).start()

    def ready(bound: BusEndpoints) -> None:
        print(json.dumps({"publish": bound.publish, "subscribe": bound.subscribe,
                          "pid": os.getpid()}), flush=True)

    try:
        run_bus(endpoints, stop=stop, ready=ready, max_message_bytes=args.max_message_bytes,
                queue_bytes=args.queue_bytes, guard_bytes=args.guard_bytes)
    except ValueError as exc:
        print(f"torquematch bus: error: {exc}", file=sys.stderr)
        return 2
    except BusError as exc:
        print(f"torquematch bus: error: {exc}", file=sys.stderr)
        return 1
    exit_quickly(0)  # the proxy is closed: nothing is left for the interpreter's teardown
