"""``torquematch topic list | echo TOPIC | hz TOPIC``: look at the bus like ``ros2 topic``.

- ``list [--duration S]``: the bus does not know which topics exist, so this listens to
  everything for a while and prints each topic seen with its message type, count and rate.
- ``echo TOPIC [--once] [--field a.b] [--timeout S] [--csv] [--full]``: decoded messages,
  YAML-like and separated by ``---`` (arrays summarised unless ``--full``), or one CSV
  line each. Malformed messages are counted and reported on stderr, never fatal; so are
  messages without ``--field`` once one had it (another type on the topic, a shorter
  array), while a field the first message lacks is a mistake (exit 2).
- ``hz TOPIC [--window N] [--duration S]``: arrival rate over the last N messages, with the
  minimum, maximum and standard deviation of the intervals, printed every second.

Data goes to stdout, diagnostics to stderr. Exit status 0, or 1 when ``--timeout`` /
``--duration`` passed without a message, 2 for a bad ``--field``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import sys
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from protocol.bus import MalformedMessage, Subscriber
from protocol.codec import ProtocolError, decode_header
from tools.arguments import (
    add_bus_option,
    bus_endpoints,
    positive_float,
    positive_int,
    topic_name,
)
from tools.signals import stop_requested

SUMMARY_ITEMS = 6
"""Arrays and tuples longer than this are summarised by ``echo`` unless ``--full``."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="topic_verb", metavar="VERB", required=True)
    listing = add_bus_option(verbs.add_parser("list", help="topics seen on the bus, types, counts"))
    listing.add_argument("--duration", type=positive_float, default=1.5, metavar="S",
                         help="seconds to listen (default 1.5)")
    echo = add_bus_option(verbs.add_parser("echo", help="print the decoded messages of a topic"))
    echo.add_argument("topic", type=topic_name, metavar="TOPIC")
    echo.add_argument("--once", action="store_true", help="print one message and exit")
    echo.add_argument("--field", metavar="a.b",
                      help="print only this field (attribute names, integer indices)")
    echo.add_argument("--timeout", type=positive_float, metavar="S",
                      help="give up after S seconds without a message (exit 1)")
    echo.add_argument("--csv", action="store_true", help="one comma-separated line per message")
    echo.add_argument("--full", action="store_true", help="print arrays in full")
    hz = add_bus_option(verbs.add_parser("hz", help="the rate of a topic"))
    hz.add_argument("topic", type=topic_name, metavar="TOPIC")
    hz.add_argument("--window", type=positive_int, default=10000, metavar="N",
                    help="messages the statistics are over (default 10000)")
    hz.add_argument("--duration", type=positive_float, metavar="S",
                    help="stop after S seconds (default: until Ctrl-C)")


# --- echo: fields and rendering -----------------------------------------------------------


class FieldError(ValueError):
    """``--field`` names something the message does not have."""


def select_field(message: object, path: str) -> object:
    """The part of ``message`` at ``path``: dot-separated attribute names or integer indices
    (``rotations.0``)."""
    value = message
    for step in path.split("."):
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            names = [f.name for f in dataclasses.fields(value)]
            if step not in names:
                raise FieldError(f"{type(value).__name__} has no field {step!r}; it has: "
                                 f"{', '.join(names)}")
            value = getattr(value, step)
        elif isinstance(value, np.ndarray | tuple | list):
            try:
                value = value[int(step)]
            except (ValueError, IndexError) as error:
                raise FieldError(f"{step!r} is not an index of a sequence of length "
                                 f"{len(value)} (in --field {path})") from error
        else:
            raise FieldError(f"{step!r} cannot be taken from a {type(value).__name__} "
                             f"(in --field {path})")
    return value


def _scalar(value: object) -> str:
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return value if value and value.strip() == value and ":" not in value else repr(value)
    return str(value)


def _inline(values: list[object] | np.ndarray, *, full: bool) -> str:
    if isinstance(values, np.ndarray):
        if values.ndim == 0:
            return _scalar(values)
        if not full and values.size > SUMMARY_ITEMS:
            flat = values.reshape(-1)
            head = ", ".join(_scalar(v) for v in flat[:3])
            stats = ""
            if np.issubdtype(values.dtype, np.number) and values.size:
                stats = f", min {_scalar(values.min())}, max {_scalar(values.max())}"
            return f"<array {values.shape} {values.dtype}: {head}, ...{stats}>"
        return "[" + ", ".join(_inline(row, full=full) if isinstance(row, np.ndarray)
                               else _scalar(row) for row in values) + "]"
    if not full and len(values) > SUMMARY_ITEMS:
        head = ", ".join(_scalar(v) for v in values[:3])
        return f"[{head}, ... ({len(values)} items)]"
    return "[" + ", ".join(_scalar(v) for v in values) + "]"


def render(value: object, *, full: bool, indent: str = "") -> str:
    """``value`` as YAML-like text: one ``field: value`` line per dataclass field."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        lines = []
        for f in dataclasses.fields(value):
            item = getattr(value, f.name)
            if dataclasses.is_dataclass(item):
                lines.append(f"{indent}{f.name}:")
                lines.append(render(item, full=full, indent=indent + "  "))
            else:
                lines.append(f"{indent}{f.name}: {render(item, full=full)}")
        return "\n".join(lines)
    if isinstance(value, np.ndarray | tuple | list):
        return _inline(value if isinstance(value, np.ndarray) else list(value), full=full)
    return _scalar(value)


def _flat(value: object) -> Iterator[object]:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            yield from _flat(getattr(value, f.name))
    elif isinstance(value, np.ndarray):
        yield from (v.item() for v in value.reshape(-1))
    elif isinstance(value, tuple | list):
        for item in value:
            yield from _flat(item)
    else:
        yield value


def csv_line(value: object) -> str:
    """``value`` flattened (fields in order, arrays row-major) as one CSV line."""
    out = io.StringIO()
    csv.writer(out, lineterminator="").writerow(
        repr(v) if isinstance(v, float) else v for v in _flat(value)
    )
    return out.getvalue()


# --- hz: interval statistics --------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class RateStats:
    """Arrival statistics over a window of messages."""

    rate_hz: float              # messages per second: 1 / mean interval
    min_s: float                # shortest interval, seconds
    max_s: float
    std_s: float                # standard deviation of the intervals, seconds
    window: int                 # number of intervals

    def __str__(self) -> str:
        return (f"average rate: {self.rate_hz:.3f}\n"
                f"\tmin: {self.min_s:.6f}s max: {self.max_s:.6f}s std dev: {self.std_s:.6f}s "
                f"window: {self.window}")


class RateMeter:
    """Arrival times of the last ``window`` intervals, and their statistics."""

    def __init__(self, window: int) -> None:
        if window < 1:
            raise ValueError(f"`window` must be >= 1, got {window}")
        self._times: deque[float] = deque(maxlen=window + 1)

    def add(self, t_s: float) -> None:
        """Record an arrival at ``t_s`` (monotonic seconds)."""
        self._times.append(t_s)

    def stats(self) -> RateStats | None:
        """The statistics, or ``None`` before two arrivals (or if they share one instant)."""
        if len(self._times) < 2:
            return None
        intervals = np.diff(np.fromiter(self._times, dtype=np.float64))
        mean = float(intervals.mean())
        if mean <= 0:
            return None
        return RateStats(rate_hz=1.0 / mean, min_s=float(intervals.min()),
                         max_s=float(intervals.max()), std_s=float(intervals.std()),
                         window=len(intervals))


# --- the verbs ----------------------------------------------------------------------------




def _list(args: argparse.Namespace) -> int:
    seen: dict[str, tuple[str, int]] = {}
    malformed = 0
    with Subscriber(bus_endpoints(args), all_topics=True) as subscriber:
        deadline = time.monotonic() + args.duration
        while (left := deadline - time.monotonic()) > 0 and not stop_requested():
            received = subscriber.receive_frames(timeout_s=left)
            if received is None:
                continue
            topic, frames = received
            try:
                header = decode_header(frames[0])
            except (ProtocolError, IndexError):
                malformed += 1
                continue
            _, count = seen.get(topic, ("", 0))
            seen[topic] = (header.type, count + 1)
    if malformed:
        print(f"topic list: {malformed} malformed message(s) ignored", file=sys.stderr)
    if not seen:
        print(f"topic list: no messages within {args.duration:g} s", file=sys.stderr)
        return 0
    width = max(len(topic) for topic in seen)
    for topic in sorted(seen):
        kind, count = seen[topic]
        print(f"{topic:<{width}}  [{kind}]  {count} messages, {count / args.duration:.1f}/s")
    return 0


def _echo(args: argparse.Namespace) -> int:
    malformed = skipped = printed = 0
    with Subscriber(bus_endpoints(args), topics=[args.topic]) as subscriber:
        last = time.monotonic()
        while not stop_requested():
            wait = 0.5 if args.timeout is None else args.timeout - (time.monotonic() - last)
            if wait <= 0:
                print(f"topic echo: no message on {args.topic} within {args.timeout:g} s",
                      file=sys.stderr)
                return 1
            try:
                received = subscriber.receive(timeout_s=wait)
            except MalformedMessage as error:
                malformed += 1
                last = time.monotonic()
                print(f"topic echo: {error} ({malformed} malformed so far)", file=sys.stderr)
                continue
            if received is None:
                continue
            last = time.monotonic()
            value: object = received.message
            if args.field:
                try:
                    value = select_field(received.message, args.field)
                except FieldError as error:
                    if not printed:
                        print(f"topic echo: {error}", file=sys.stderr)
                        return 2
                    skipped += 1
                    print(f"topic echo: skipped a message from {received.header.source}: "
                          f"{error} ({skipped} skipped so far)", file=sys.stderr)
                    continue
            printed += 1
            if args.csv:
                print(csv_line(value), flush=True)
            else:
                print(render(value, full=args.full), "---", sep="\n", flush=True)
            if args.once:
                return 0
    return 0


def _hz(args: argparse.Namespace) -> int:
    meter = RateMeter(args.window)
    stats: RateStats | None = None
    start = time.monotonic()
    deadline = None if args.duration is None else start + args.duration
    next_report = start + 1.0
    malformed = 0
    with Subscriber(bus_endpoints(args), topics=[args.topic]) as subscriber:
        while (deadline is None or time.monotonic() < deadline) and not stop_requested():
            now = time.monotonic()
            until = next_report if deadline is None else min(next_report, deadline)
            received = subscriber.receive_frames(timeout_s=max(until - now, 0.001))
            if received is not None:
                arrival = time.monotonic()
                try:
                    decode_header(received[1][0])
                except (ProtocolError, IndexError):
                    malformed += 1
                else:
                    meter.add(arrival)
            if time.monotonic() >= next_report:
                next_report += 1.0
                stats = meter.stats()
                if stats is not None:
                    print(stats, flush=True)
    if malformed:
        print(f"topic hz: {malformed} malformed message(s) not counted", file=sys.stderr)
    stats = meter.stats()
    if stats is None and stop_requested():
        return 0
    if stats is None:
        print(f"topic hz: fewer than two messages on {args.topic}", file=sys.stderr)
        return 1
    print(stats, flush=True)
    return 0


def main(args: argparse.Namespace) -> int:
    verb = {"list": _list, "echo": _echo, "hz": _hz}[args.topic_verb]
    try:
        return verb(args)
    except KeyboardInterrupt:
        return 0
