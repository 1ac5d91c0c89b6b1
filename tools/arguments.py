"""argparse value types and options shared by the ``torquematch`` verbs."""

from __future__ import annotations

import argparse
import math

from protocol.codec import topic_prefix
from protocol.endpoints import BusEndpoints
from protocol.errors import ProtocolError
from tools.errors import CommandError


def _number(text: str, kind: type[float] | type[int]) -> float:
    try:
        value = kind(text)
    except ValueError:
        noun = "an integer" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"expected {noun}, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0."""
    value = _number(text, float)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def non_negative_float(text: str) -> float:
    """A finite number >= 0 (e.g. seconds)."""
    value = _number(text, float)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1."""
    value = int(_number(text, int))
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return value


def topic_name(text: str) -> str:
    """A topic name the bus carries: absolute, like ``/mocap/pose``."""
    try:
        topic_prefix(text)
    except ProtocolError as error:
        raise argparse.ArgumentTypeError(str(error).removeprefix("topic: ")) from None
    return text


def add_bus_option(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``--bus PUB,SUB``: the bus endpoints (default: ``$TORQUEMATCH_BUS``, else loopback)."""
    parser.add_argument("--bus", metavar="PUB,SUB",
                        help="bus endpoints (default: $TORQUEMATCH_BUS, else loopback)")
    return parser


def bus_endpoints(args: argparse.Namespace) -> BusEndpoints:
    """The endpoints of ``--bus``, else ``$TORQUEMATCH_BUS``, else loopback.

    Raises
    ------
    CommandError
        For a malformed spec, or one that leaves the host without CURVE keys.
    """
    try:
        return BusEndpoints.parse(args.bus) if args.bus else BusEndpoints.from_environment()
    except ValueError as error:
        raise CommandError(f"--bus: {error}" if args.bus else str(error)) from error
