"""``torquematch bag record | play | info``: MCAP bags of bus traffic (see ``protocol.bagfile``).

- ``record -o OUT.mcap [TOPIC ...] [--duration S] [--force]``: every message of the given
  topics (all topics if none), frame for frame, until Ctrl-C/SIGTERM or ``--duration``;
  the bag is finished properly either way.
- ``play FILE [--rate R] [--loop] [--topic T ...] [--delay S]``: republishes the recorded
  frames unchanged, paced by their recorded times (divided by ``R``) on a monotonic
  clock. A bag that is cut short plays what it holds, then says on stderr where it
  stopped, and ``play`` exits with status 1 (0 for a whole bag).
  A damaged message or a time stamp that jumps is skipped or played at once, with where it
  is on stderr, and also gives status 1.
- ``info FILE``: topics, message types, counts, duration; whether the bag is complete
  (every CRC checked) and what its checksums cover. Another MCAP file (such as an export)
  is described from its summary: topics, schemas, counts, duration.
- ``export FILE --foxglove -o OUT.mcap [--db DB] [--data DIR] [--force]``: the viewer's
  Foxglove messages of a bag (``nodes.foxglove_bridge.core``: one scene and transform per
  pose, plots per feature frame and match), in an MCAP file with Foxglove's schemas, every
  message at the log time of the bag message it comes from. Malformed messages are counted
  and skipped; a damaged bag exports what it holds up to the damage, then exits 1.
"""

from __future__ import annotations

import argparse
import datetime
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from protocol.bagfile import BagError, BagMessage, BagReader, BagWriter, summarize
from protocol.bus import Publisher, Subscriber
from protocol.codec import ProtocolError, decode_header
from protocol.endpoints import BusEndpoints
from tools.arguments import (
    add_bus_option,
    bus_endpoints,
    non_negative_float,
    positive_float,
    topic_name,
)
from tools.signals import stop_requested

MAX_GAP_NS = 10 * 10**9
"""A recorded interval longer than this is a jump in time, not waited for (``Pacer``)."""
MAX_BACK_NS = 10**9
"""A time stamp this much earlier than the one before is played at once, not a jump (the
recorder's wall clock may be stepped back a little)."""
SPIN_NS = 600_000
"""The last stretch before a message is due is waited by spinning, not sleeping, so that
playback timing is not at the mercy of the scheduler's wake-up latency."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="bag_verb", metavar="VERB", required=True)
    record = add_bus_option(verbs.add_parser("record", help="record topics into an MCAP bag"))
    record.add_argument("-o", "--output", required=True, metavar="OUT.mcap")
    record.add_argument("topics", type=topic_name, metavar="TOPIC", nargs="*",
                        help="topics (default: all)")
    record.add_argument("--duration", type=non_negative_float, metavar="S",
                        help="stop after S seconds")
    record.add_argument("--force", action="store_true", help="overwrite OUT if it exists")
    play = add_bus_option(verbs.add_parser("play", help="republish a bag with its original timing"))
    play.add_argument("file", metavar="FILE")
    play.add_argument("--rate", type=positive_float, default=1.0, metavar="R",
                      help="speed factor (default 1: original timing)")
    play.add_argument("--loop", action="store_true", help="start again at the end")
    play.add_argument("--topic", type=topic_name, action="append", dest="topics",
                      metavar="T",
                      help="play only this topic (repeatable)")
    play.add_argument("--delay", type=non_negative_float, default=0.5, metavar="S",
                      help="seconds to wait after connecting, before the first message, so "
                           "subscriptions reach the player (default 0.5)")
    info = verbs.add_parser("info", help="what a bag holds")
    info.add_argument("file", metavar="FILE")
    export = verbs.add_parser("export", help="convert a bag for another viewer")
    export.add_argument("file", metavar="FILE")
    export.add_argument("--foxglove", action="store_true", required=True,
                        help="write Foxglove messages (scene, transforms, plots)")
    export.add_argument("-o", "--output", required=True, metavar="OUT.mcap")
    export.add_argument("--db", metavar="DB", help="feature database whose motions the "
                        "match figure shows (default: no match figure)")
    export.add_argument("--data", metavar="DIR", help="the mocap folder the database was "
                        "built from (default: TORQUEMATCH_DATA, else the database's own)")
    export.add_argument("--force", action="store_true", help="overwrite OUT if it exists")



class _StopFlag:
    """Set by SIGINT/SIGTERM while installed, so a loop can finish its file cleanly."""

    def __init__(self) -> None:
        self.set = False
        self._previous: dict[int, object] = {}

    def _handle(self, signum: int, frame: object) -> None:
        self.set = True

    def __enter__(self) -> _StopFlag:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]


def _record(args: argparse.Namespace) -> int:
    try:
        return _record_into(args, bus_endpoints(args))
    except OSError as error:  # the disk filled up, or the file went away
        print(f"bag record: writing {args.output} failed: {error}", file=sys.stderr)
        return 1


def _record_into(args: argparse.Namespace, endpoints: BusEndpoints) -> int:
    malformed = 0
    # the subscriber first: a bus it cannot reach (bad keys) leaves no file behind
    subscriber = Subscriber(endpoints, topics=args.topics, all_topics=not args.topics)
    try:
        bag = BagWriter(args.output, overwrite=args.force)
    except OSError as error:
        subscriber.close()
        print(f"bag record: {args.output} exists; use --force to overwrite it"
              if isinstance(error, FileExistsError)
              else f"bag record: cannot create {args.output}: {error}", file=sys.stderr)
        return 2
    start = time.monotonic()
    deadline = None if args.duration is None else start + args.duration
    with _StopFlag() as stop, bag, subscriber:
        what = ", ".join(args.topics) if args.topics else "all topics"
        print(f"bag record: recording {what} to {args.output}", file=sys.stderr, flush=True)
        while not stop.set and (deadline is None or time.monotonic() < deadline):
            received = subscriber.receive_frames(timeout_s=0.05)
            if received is None:
                continue
            log_time_ns = time.time_ns()
            topic, frames = received
            try:
                header = decode_header(frames[0])
            except ProtocolError as error:
                malformed += 1
                print(f"bag record: skipping a malformed message on {topic}: {error}",
                      file=sys.stderr)
                continue
            try:
                bag.write(BagMessage(
                    topic=topic, message_type=header.type, version=header.version,
                    frames=tuple(frames), log_time_ns=log_time_ns,
                    publish_time_ns=header.stamp_ns, sequence=header.seq,
                ))
            except BagError as error:
                malformed += 1
                print(f"bag record: skipping a message on {topic}: {error}", file=sys.stderr)
    skipped = f", {malformed} malformed skipped" if malformed else ""
    print(f"bag record: {bag.count} messages in {time.monotonic() - start:.1f} s to "
          f"{args.output}{skipped}", file=sys.stderr)
    return 0


def wait_until(due_ns: int) -> None:
    """Return at ``due_ns`` on the monotonic clock: sleep most of the way, spin the rest."""
    while (left := due_ns - time.monotonic_ns()) > 0:
        if left > SPIN_NS:
            time.sleep((left - SPIN_NS) / 1e9)


class Pacer:
    """When each recorded message is due: the recorded intervals, divided by ``rate``.

    A time stamp more than ``MAX_GAP_NS`` after the one before, or more than ``MAX_BACK_NS``
    before it, is a jump (a damaged stamp, or a pause in the recording): its message is due
    at once and ``jump_ns`` says by how much it jumped. If the message after it follows on
    from it, the recording goes on from there; otherwise the jumped stamp was damage and
    the timing goes on from the message before it. So no stamp makes playback wait longer
    than ``MAX_GAP_NS / rate``.
    """

    def __init__(self, *, rate: float, start_ns: int) -> None:
        self.rate = rate
        self.start_ns = start_ns
        self.last_due_ns = start_ns
        self.jump_ns = 0
        self._reference_ns: int | None = None
        self._jumped_ns: int | None = None

    def due(self, log_time_ns: int) -> int:
        """Monotonic ns at which the message recorded at ``log_time_ns`` is due."""
        if self._reference_ns is None:
            self._reference_ns = log_time_ns
        gap = log_time_ns - self._reference_ns
        after_jump = None if self._jumped_ns is None else log_time_ns - self._jumped_ns
        self.jump_ns = 0
        if -MAX_BACK_NS <= gap <= MAX_GAP_NS:
            step = max(gap, 0)
        elif after_jump is not None and 0 <= after_jump <= MAX_GAP_NS:
            step = after_jump
        else:
            self.jump_ns = gap
            self._jumped_ns = log_time_ns
            return self.last_due_ns
        self._jumped_ns = None
        self._reference_ns = max(self._reference_ns, log_time_ns)
        self.last_due_ns += round(step / self.rate)
        return self.last_due_ns


def _messages(path: str, topics: set[str] | None) -> Iterator[BagMessage | BagReader]:
    """The bag's messages, then the reader itself (so the caller sees ``damage``)."""
    with BagReader(path) as reader:
        for message in reader.messages():
            if topics is None or message.topic in topics:
                yield message
        yield reader


def _play(args: argparse.Namespace) -> int:
    topics = set(args.topics) if args.topics else None
    if not Path(args.file).is_file():
        print(f"bag play: {args.file} does not exist", file=sys.stderr)
        return 2
    damaged = False
    published = 0
    with Publisher(bus_endpoints(args), source="/bag_play") as publisher:
        time.sleep(args.delay)
        start_ns = time.monotonic_ns()
        passes = 0
        while True:
            pacer = Pacer(rate=args.rate, start_ns=start_ns)
            count = index = 0
            try:
                for item in _messages(args.file, topics):
                    if isinstance(item, BagReader):
                        if item.damage is not None and passes == 0:
                            damaged = True
                            print(f"bag play: {args.file}: {item.damage}; played the "
                                  f"{count} messages before it", file=sys.stderr)
                        continue
                    if stop_requested():  # a Ctrl-C that a destructor swallowed
                        raise KeyboardInterrupt
                    index += 1
                    due = pacer.due(item.log_time_ns)
                    if pacer.jump_ns and passes == 0:
                        damaged = True
                        print(f"bag play: {args.file}: message {index} on {item.topic}: its "
                              f"time stamp jumps {pacer.jump_ns / 1e9:+.3f} s from the one "
                              "before; played without waiting (a damaged stamp, or a pause "
                              "in the recording)", file=sys.stderr)
                    wait_until(due)
                    try:
                        publisher.publish_frames(item.topic, item.frames)
                    except ProtocolError as error:
                        damaged = True
                        if passes == 0:
                            print(f"bag play: {args.file}: message {index} on {item.topic} is "
                                  f"damaged, skipped: {error}", file=sys.stderr)
                        continue
                    count += 1
            except BagError as error:
                print(f"bag play: {error}", file=sys.stderr)
                return 2
            published += count
            passes += 1
            if not args.loop or count == 0:
                break
            gap = (pacer.last_due_ns - start_ns) / max(count - 1, 1)
            start_ns = pacer.last_due_ns + round(gap)
    print(f"bag play: published {published} messages", file=sys.stderr)
    return 1 if damaged else 0


def _stamp(ns: int | None) -> str:
    if ns is None:
        return "-"
    moment = datetime.datetime.fromtimestamp(ns / 1e9, tz=datetime.UTC)
    return f"{moment.isoformat(timespec='milliseconds')} ({ns} ns)"


def _info(args: argparse.Namespace) -> int:
    try:
        summary = summarize(args.file)
    except BagError as error:
        if "not a torquematch bag" in str(error):
            return _info_mcap(args.file)
        print(f"bag info: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"bag info: {error}", file=sys.stderr)
        return 2
    complete = "yes" if summary.complete else f"no: {summary.damage}"
    lines = [
        f"path:      {args.file}",
        f"size:      {summary.size} bytes",
        f"complete:  {complete}",
        f"checksums: {summary.checksums}",
        f"duration:  {summary.duration_s:.3f} s",
        f"start:     {_stamp(summary.start_ns)}",
        f"end:       {_stamp(summary.end_ns)}",
        f"messages:  {summary.message_count}",
        "topics:",
    ]
    width = max((len(t.topic) for t in summary.topics), default=0)
    for topic in summary.topics:
        rate = (f", {(topic.count - 1) / summary.duration_s:.2f}/s"
                if summary.duration_s > 0 and topic.count > 1 else "")
        lines.append(f"  {topic.topic:<{width}}  {topic.count:>7} msgs  "
                     f"[{topic.message_type} v{topic.version}]{rate}")
    print("\n".join(lines))
    return 0


def _info_mcap(path: str) -> int:
    """``bag info`` of an MCAP file that is not a torquematch bag, from its summary."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as handle:
            header = make_reader(handle).get_header()
            handle.seek(0)
            summary = make_reader(handle).get_summary()
    except (McapError, OSError, ValueError, EOFError) as error:
        print(f"bag info: {path}: unreadable MCAP summary: {error}", file=sys.stderr)
        return 2
    if summary is None or summary.statistics is None:
        print(f"bag info: {path}: an MCAP file without a summary (statistics)", file=sys.stderr)
        return 2
    stats = summary.statistics
    duration_s = (stats.message_end_time - stats.message_start_time) / 1e9
    lines = [
        f"path:      {path}",
        f"size:      {Path(path).stat().st_size} bytes",
        f"profile:   {header.profile or '(none)'} (not a torquematch bag: no replay)",
        f"duration:  {duration_s:.3f} s",
        f"start:     {_stamp(stats.message_start_time)}",
        f"end:       {_stamp(stats.message_end_time)}",
        f"messages:  {stats.message_count}",
        "topics:",
    ]
    channels = sorted(summary.channels.values(), key=lambda c: c.topic)
    width = max((len(c.topic) for c in channels), default=0)
    for channel in channels:
        count = stats.channel_message_counts.get(channel.id, 0)
        schema = summary.schemas.get(channel.schema_id)
        kind = f"{schema.name} {channel.message_encoding}" if schema else \
            channel.message_encoding
        rate = f", {(count - 1) / duration_s:.2f}/s" if duration_s > 0 and count > 1 else ""
        lines.append(f"  {channel.topic:<{width}}  {count:>7} msgs  [{kind}]{rate}")
    print("\n".join(lines))
    return 0


def _export(args: argparse.Namespace) -> int:
    from nodes.foxglove_bridge.export import export_foxglove

    if not Path(args.file).is_file():
        print(f"bag export: {args.file} does not exist", file=sys.stderr)
        return 2
    if Path(args.output).exists() and not args.force:
        print(f"bag export: {args.output} exists; use --force to overwrite it", file=sys.stderr)
        return 2
    try:
        report = export_foxglove(args.file, args.output, db=args.db, data_dir=args.data)
    except BagError as error:
        print(f"bag export: {error}", file=sys.stderr)
        return 2
    except ValueError as error:  # an unreadable database
        print(f"bag export: --db {args.db}: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"bag export: writing {args.output} failed: {error}", file=sys.stderr)
        return 1
    for problem in report.problems:
        print(f"bag export: {args.file}: {problem}", file=sys.stderr)
    counts = ", ".join(f"{topic} {count}" for topic, count in report.written.items())
    print(f"bag export: {report.read} messages read, {sum(report.written.values())} written "
          f"to {args.output} ({counts})", file=sys.stderr)
    return 1 if report.damage else 0


def main(args: argparse.Namespace) -> int:
    verb = {"record": _record, "play": _play, "info": _info,
            "export": _export}[args.bag_verb]
    try:
        return verb(args)
    except KeyboardInterrupt:
        return 0
