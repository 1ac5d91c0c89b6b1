"""Bags: recorded bus traffic in MCAP files, frame for frame.

A bag holds the wire frames of each message as they travelled, the topic aside (the
message frame and its buffer frames; on the bus the topic is the first element of the
message frame, see `protocol.codec`), so playing it back republishes identical bytes.
The layout, readable by standard MCAP tools:

- profile ``torquematch``; one channel per (topic, message type, schema version), with
  message encoding ``msgpack`` and channel metadata ``message_type``, ``version`` and
  ``frames``; a schema record per message type named ``torquematch/<Type>`` with the empty
  (self-describing) schema encoding.
- each MCAP message's data is a msgpack array of bin: ``[message, *buffers]``; its
  ``log_time`` is when the recorder received it (wall clock, ns), its ``publish_time`` the
  envelope stamp and its ``sequence`` the envelope sequence number (mod 2**32).
- messages are written unchunked, in the order received, and flushed at least every
  ``FLUSH_INTERVAL_S``: a recorder that dies leaves a bag that reads up to its last whole
  record. ``BagReader`` reads in file order and, where a file stops early or is damaged,
  stops there and says where in ``BagReader.damage`` instead of raising.

Why a reader of our own on top of mcap's ``StreamReader``: on a cut file mcap's readers
raise where the cut is (``EndOfFile``, or ``struct.error`` inside a record, since its
stream returns short reads), after yielding what came before; ``make_reader`` picks the
``SeekingReader``, whose ``get_summary`` fails outright on a file without its footer.
``BagReader`` turns any of these into ``damage`` with the offset of the last whole record.

This module knows frames only; decoding them is ``protocol.codec``'s job.
"""

from __future__ import annotations

import os
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass
from types import TracebackType
from typing import BinaryIO

import msgpack
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import make_reader
from mcap.records import Channel, Footer, Header, Message
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

PROFILE = "torquematch"
MESSAGE_ENCODING = "msgpack"
SCHEMA_PREFIX = "torquematch/"
FRAMES_LAYOUT = "msgpack array of bin: message frame, then buffer frames"
FLUSH_INTERVAL_S = 0.1
MAX_FRAMES = 1024
"""More frames than this in one stored message means the bag is damaged."""

_READ_ERRORS = (McapError, struct.error, ValueError, EOFError, RuntimeError)
"""What mcap's stream reader raises on a cut or corrupted file (``ValueError`` covers
msgpack, CRC and text decoding errors; ``RuntimeError`` lz4's)."""


class BagError(ValueError):
    """A file is not a torquematch bag, or a message cannot be stored."""


@dataclass(frozen=True, slots=True, kw_only=True)
class BagMessage:
    """One recorded message: its topic, envelope facts and wire frames."""

    topic: str
    message_type: str           # codec.Header.type, e.g. "Pose"
    version: int                # codec.Header.version (schema version)
    frames: tuple[bytes, ...]   # message frame then buffer frames, as on the wire
    log_time_ns: int            # when it was recorded, wall clock ns
    publish_time_ns: int        # envelope stamp, wall clock ns
    sequence: int               # envelope sequence number


@dataclass(frozen=True, slots=True, kw_only=True)
class BagDamage:
    """Where a bag stops being readable, and how much of it was read before."""

    offset: int                 # byte offset of the end of the last whole record
    size: int                   # file size, bytes
    messages: int               # messages read whole before the damage
    first_log_time_ns: int | None
    last_log_time_ns: int | None
    reason: str

    def __str__(self) -> str:
        after = f"after message {self.messages}"
        if self.first_log_time_ns is not None and self.last_log_time_ns is not None:
            elapsed = (self.last_log_time_ns - self.first_log_time_ns) / 1e9
            after += f" (t = {elapsed:.3f} s)"
        return f"bag ends early at byte {self.offset} of {self.size}, {after}: {self.reason}"


@dataclass(frozen=True, slots=True, kw_only=True)
class TopicSummary:
    """Messages of one channel of a bag."""

    topic: str
    message_type: str
    version: int
    count: int


@dataclass(frozen=True, slots=True, kw_only=True)
class BagSummary:
    """What ``torquematch bag info`` shows."""

    size: int                   # bytes
    complete: bool              # the file ends with its summary and footer
    message_count: int
    start_ns: int | None        # first and last log time, wall clock ns; None if empty
    end_ns: int | None
    topics: tuple[TopicSummary, ...]
    damage: BagDamage | None    # where reading stopped, for an incomplete bag

    @property
    def duration_s(self) -> float:
        """Seconds between the first and the last message (0 for fewer than two)."""
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9


def _pack_frames(frames: tuple[bytes, ...]) -> bytes:
    packed: bytes = msgpack.packb([bytes(frame) for frame in frames], use_bin_type=True)
    return packed


def _unpack_frames(data: bytes) -> tuple[bytes, ...]:
    frames = msgpack.unpackb(data, raw=False, max_array_len=MAX_FRAMES)
    if not isinstance(frames, list) or not frames or not all(
        isinstance(frame, bytes) for frame in frames
    ):
        raise BagError(f"message data is not a msgpack array of bin frames ({FRAMES_LAYOUT})")
    return tuple(frames)


class BagWriter:
    """Writes a bag; use as a context manager so the summary is written even on error.

    Parameters
    ----------
    path : str or PathLike
        The bag to create.
    overwrite : bool
        Replace an existing file instead of raising ``FileExistsError``.
    """

    def __init__(self, path: str | os.PathLike[str], *, overwrite: bool = False) -> None:
        self._file: BinaryIO = open(path, "wb" if overwrite else "xb")  # noqa: SIM115
        self._writer = Writer(self._file, use_chunking=False)
        self._writer.start(profile=PROFILE)
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str, int], int] = {}
        self._last_flush = time.monotonic()
        self._closed = False
        self.count = 0

    def _channel(self, topic: str, message_type: str, version: int) -> int:
        key = (topic, message_type, version)
        if key not in self._channels:
            if message_type not in self._schemas:
                self._schemas[message_type] = self._writer.register_schema(
                    name=SCHEMA_PREFIX + message_type, encoding="", data=b""
                )
            self._channels[key] = self._writer.register_channel(
                topic=topic, message_encoding=MESSAGE_ENCODING,
                schema_id=self._schemas[message_type],
                metadata={"message_type": message_type, "version": str(version),
                          "frames": FRAMES_LAYOUT},
            )
        return self._channels[key]

    def write(self, message: BagMessage) -> None:
        """Append ``message``; raises ``BagError`` for one that cannot be stored."""
        if self._closed:
            raise BagError("the bag is closed")
        if not message.topic or not message.frames:
            raise BagError("a bag message needs a topic and at least one frame")
        if not 0 <= message.log_time_ns < 2**64 or not 0 <= message.publish_time_ns < 2**64:
            raise BagError(f"time stamps must be ns in [0, 2**64), got log_time_ns="
                           f"{message.log_time_ns}, publish_time_ns={message.publish_time_ns}")
        channel = self._channel(message.topic, message.message_type, message.version)
        self._writer.add_message(
            channel_id=channel, log_time=message.log_time_ns,
            data=_pack_frames(message.frames), publish_time=message.publish_time_ns,
            sequence=message.sequence % 2**32,
        )
        self.count += 1
        now = time.monotonic()
        if now - self._last_flush >= FLUSH_INTERVAL_S:
            self._file.flush()
            self._last_flush = now

    def close(self) -> None:
        """Write the summary and footer and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()  # type: ignore[no-untyped-call]
        finally:
            self._file.close()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None,
        trace: TracebackType | None,
    ) -> None:
        self.close()


class BagReader:
    """Reads a bag's messages in file (= recording) order, stopping cleanly at damage.

    After iterating ``messages()``, ``damage`` says where an incomplete or corrupted file
    stopped being readable (``None`` if it was read to its footer).

    Raises
    ------
    BagError
        From ``messages()`` if the file is not an MCAP file or not a torquematch bag.
    OSError
        If the file cannot be opened.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self._path = os.fspath(path)
        self._file: BinaryIO = open(self._path, "rb")  # noqa: SIM115
        self.size = os.fstat(self._file.fileno()).st_size
        self.damage: BagDamage | None = None

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> BagReader:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None,
        trace: TracebackType | None,
    ) -> None:
        self.close()

    def messages(self) -> Iterator[BagMessage]:
        """Every whole message, in file order; sets ``damage`` if the file stops early."""
        self._file.seek(0)
        self.damage = None
        records = StreamReader(self._file, record_size_limit=self.size + 1).records
        channels: dict[int, Channel] = {}
        count = 0
        first: int | None = None
        last: int | None = None
        offset = 0
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except _READ_ERRORS as error:
                reason = (
                    "the file is cut short (it ends before its footer)"
                    if isinstance(error, EndOfFile | struct.error)
                    else f"unreadable record: {error}"
                )
                if offset == 0:
                    raise BagError(f"{self._path} is not an MCAP file: {reason}") from error
                self.damage = BagDamage(offset=offset, size=self.size, messages=count,
                                        first_log_time_ns=first, last_log_time_ns=last,
                                        reason=reason)
                return
            if isinstance(record, Header) and record.profile != PROFILE:
                raise BagError(f"{self._path} is an MCAP file of profile {record.profile!r}, "
                               f"not a torquematch bag (profile {PROFILE!r})")
            if isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                try:
                    if channel is None:
                        raise BagError(f"message on unknown channel {record.channel_id}")
                    frames = _unpack_frames(record.data)
                    message = BagMessage(
                        topic=channel.topic,
                        message_type=channel.metadata.get("message_type", ""),
                        version=int(channel.metadata.get("version", "0")),
                        frames=frames, log_time_ns=record.log_time,
                        publish_time_ns=record.publish_time, sequence=record.sequence,
                    )
                except (BagError, ValueError) as error:
                    self.damage = BagDamage(offset=offset, size=self.size, messages=count,
                                            first_log_time_ns=first, last_log_time_ns=last,
                                            reason=f"message {count + 1} is damaged: {error}")
                    return
                count += 1
                first = record.log_time if first is None else first
                last = record.log_time
                yield message
            elif isinstance(record, Footer):
                offset = self.size
                continue
            offset = self._file.tell()


def _summary_section(path: str) -> BagSummary | None:
    with open(path, "rb") as handle:
        size = os.fstat(handle.fileno()).st_size
        try:
            summary = make_reader(handle).get_summary()
        except _READ_ERRORS:
            return None
    if summary is None or summary.statistics is None:
        return None
    statistics = summary.statistics
    topics = []
    for channel_id, channel in sorted(summary.channels.items()):
        topics.append(TopicSummary(
            topic=channel.topic, message_type=channel.metadata.get("message_type", ""),
            version=int(channel.metadata.get("version", "0")),
            count=statistics.channel_message_counts.get(channel_id, 0),
        ))
    empty = statistics.message_count == 0
    return BagSummary(
        size=size, complete=True, message_count=statistics.message_count,
        start_ns=None if empty else statistics.message_start_time,
        end_ns=None if empty else statistics.message_end_time,
        topics=tuple(topics), damage=None,
    )


def summarize(path: str | os.PathLike[str]) -> BagSummary:
    """Topics, counts and times of a bag: from its summary section when it has one, else by
    reading it through (an incomplete bag, whose ``damage`` says where it stops)."""
    name = os.fspath(path)
    found = _summary_section(name)
    if found is not None:
        return found
    counts: dict[tuple[str, str, int], int] = {}
    start: int | None = None
    end: int | None = None
    total = 0
    with BagReader(name) as reader:
        for message in reader.messages():
            key = (message.topic, message.message_type, message.version)
            counts[key] = counts.get(key, 0) + 1
            start = message.log_time_ns if start is None else min(start, message.log_time_ns)
            end = message.log_time_ns if end is None else max(end, message.log_time_ns)
            total += 1
        return BagSummary(
            size=reader.size, complete=reader.damage is None, message_count=total,
            start_ns=start, end_ns=end,
            topics=tuple(TopicSummary(topic=t, message_type=m, version=v, count=c)
                         for (t, m, v), c in counts.items()),
            damage=reader.damage,
        )
