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
- messages are written in zstd-compressed chunks, each with the CRC-32 of its
  uncompressed records, in the order received; the data section and the summary carry
  their CRCs too. The chunk in progress is written at least every ``FLUSH_INTERVAL_S``: a
  recorder that dies leaves a bag that reads up to its last whole chunk. ``BagReader``
  reads in file order, checks every CRC and size limit, and where a file stops early or
  is damaged, stops there and says where in ``BagReader.damage`` instead of raising.
  Bags written before chunking (messages outside chunks, no CRC) still read; ``checksums``
  says which kind a bag is.

Why a reader of our own on top of mcap's ``StreamReader``: on a cut file mcap's readers
raise where the cut is (``EndOfFile``, or ``struct.error`` inside a record, since its
stream returns short reads), after yielding what came before; ``make_reader`` picks the
``SeekingReader``, whose ``get_summary`` fails outright on a file without its footer and
checks no CRC; and a chunk's stated uncompressed size is trusted by mcap's decompression.
``BagReader`` decompresses with a bound and turns any of these into ``damage`` with the
offset of the last whole record.

This module knows frames only; decoding them is ``protocol.codec``'s job.
"""

from __future__ import annotations

import dataclasses
import os
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass
from types import TracebackType
from typing import BinaryIO

import lz4.frame
import msgpack
import zstandard
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Chunk, Footer, Header, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

PROFILE = "torquematch"
MESSAGE_ENCODING = "msgpack"
SCHEMA_PREFIX = "torquematch/"
FRAMES_LAYOUT = "msgpack array of bin: message frame, then buffer frames"
FLUSH_INTERVAL_S = 0.1
CHUNK_BYTES = 1024 * 1024
"""A chunk is written once its records pass this size (or at each flush)."""
MAX_FRAMES = 1024
"""More frames than this in one stored message means the bag is damaged."""
MAX_RECORD_BYTES = 80 * 2**20
"""The largest record (and uncompressed chunk) a bag may hold: one message of the codec's
64 MiB limit plus a chunk's worth of others. A larger one is refused on write and is
damage on read, so a flipped length cannot make a reader allocate what it says."""

_READ_ERRORS = (McapError, struct.error, ValueError, EOFError, RuntimeError,
                zstandard.ZstdError)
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
    cut: bool = True            # the file ends early (else a record in it is damaged)

    def __str__(self) -> str:
        after = f"after message {self.messages}"
        if self.first_log_time_ns is not None and self.last_log_time_ns is not None:
            elapsed = (self.last_log_time_ns - self.first_log_time_ns) / 1e9
            after += f" (t = {elapsed:.3f} s)"
        what = "ends early" if self.cut else "is damaged"
        return f"bag {what} at byte {self.offset} of {self.size}, {after}: {self.reason}"


@dataclass(frozen=True, slots=True, kw_only=True)
class Checksums:
    """How much of a bag its CRCs cover, as read."""

    chunks: int                 # chunks read
    unchecked_chunks: int       # of those, chunks written without a CRC
    loose_messages: int         # messages outside chunks (bags written before chunking)

    def __str__(self) -> str:
        if self.loose_messages and not self.chunks:
            return "no CRC (an unchunked bag, written before bags had checksums)"
        if self.loose_messages or self.unchecked_chunks:
            return (f"partial: {self.unchecked_chunks} of {self.chunks} chunks and "
                    f"{self.loose_messages} messages outside chunks have no CRC")
        return f"CRC-32 on every chunk ({self.chunks})" if self.chunks else "no messages"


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
    checksums: Checksums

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
    chunk_bytes : int
        Write a chunk once its records pass this size.
    """

    def __init__(self, path: str | os.PathLike[str], *, overwrite: bool = False,
                 chunk_bytes: int = CHUNK_BYTES) -> None:
        if not 0 < chunk_bytes <= MAX_RECORD_BYTES // 4:
            raise ValueError(f"`chunk_bytes` must be in (0, {MAX_RECORD_BYTES // 4}], got "
                             f"{chunk_bytes}")
        # a chunk holds up to chunk_bytes and then one more message: keep it within the limit
        self._max_message_bytes = MAX_RECORD_BYTES - 2 * chunk_bytes
        self._file: BinaryIO = open(path, "wb" if overwrite else "xb")  # noqa: SIM115
        self._writer = Writer(self._file, chunk_size=chunk_bytes,
                              compression=CompressionType.ZSTD, enable_crcs=True,
                              enable_data_crcs=True)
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
        data = _pack_frames(message.frames)
        if len(data) + len(message.topic) > self._max_message_bytes:
            raise BagError(f"a message of {len(data)} bytes on {message.topic} is larger than "
                           f"a bag stores ({self._max_message_bytes} bytes)")
        channel = self._channel(message.topic, message.message_type, message.version)
        self._writer.add_message(
            channel_id=channel, log_time=message.log_time_ns, data=data,
            publish_time=message.publish_time_ns, sequence=message.sequence % 2**32,
        )
        self.count += 1
        now = time.monotonic()
        if now - self._last_flush >= FLUSH_INTERVAL_S:
            self._writer.flush()  # type: ignore[no-untyped-call]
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


_PIECE_BYTES = 1024 * 1024
"""Decompression reads this much at a time, so a false size allocates nothing ahead."""


def _decompress(chunk: Chunk) -> Chunk:
    """``chunk`` with its records uncompressed, never more than ``MAX_RECORD_BYTES``."""
    if chunk.uncompressed_size > MAX_RECORD_BYTES:
        raise BagError(f"it claims {chunk.uncompressed_size} bytes uncompressed, more than "
                       f"{MAX_RECORD_BYTES}")
    if chunk.compression == "zstd":
        pieces = []
        with zstandard.ZstdDecompressor().stream_reader(chunk.data) as stream:
            left = chunk.uncompressed_size + 1
            while left > 0 and (piece := stream.read(min(left, _PIECE_BYTES))):
                pieces.append(piece)
                left -= len(piece)
        data = b"".join(pieces)
    elif chunk.compression == "lz4":
        data = lz4.frame.LZ4FrameDecompressor().decompress(
            chunk.data, max_length=chunk.uncompressed_size + 1)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise BagError(f"unknown compression {chunk.compression!r}")
    if len(data) != chunk.uncompressed_size:
        raise BagError(f"it holds {len(data)} bytes uncompressed, not the "
                       f"{chunk.uncompressed_size} it claims")
    return dataclasses.replace(chunk, compression="", data=data)


class _CappedReads:
    """A file whose ``read(n)`` never asks for more than is left in it, nor more than
    ``MAX_RECORD_BYTES``: mcap reads a length written inside a record as it stands, and a
    damaged one must not become an allocation of that size."""

    def __init__(self, file: BinaryIO, size: int) -> None:
        self._file = file
        self._size = size

    def read(self, length: int = -1) -> bytes:
        left = max(self._size - self._file.tell(), 0)
        return self._file.read(left if length < 0 else min(length, left, MAX_RECORD_BYTES))


class BagReader:
    """Reads a bag's messages in file (= recording) order, stopping cleanly at damage.

    After iterating ``messages()``, ``damage`` says where an incomplete or corrupted file
    stopped being readable (``None`` if it was read to its footer), and ``checksums`` how
    much of it CRCs covered.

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
        self.checksums = Checksums(chunks=0, unchecked_chunks=0, loose_messages=0)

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
        """Every whole message, in file order; sets ``damage`` if the file stops early or a
        record is damaged (a CRC, size or layout that does not hold)."""
        self._file.seek(0)
        self.damage = None
        chunks = unchecked = loose = 0
        records = StreamReader(_CappedReads(self._file, self.size),  # type: ignore[arg-type]
                               emit_chunks=True, validate_crcs=True,
                               record_size_limit=MAX_RECORD_BYTES).records
        channels: dict[int, Channel] = {}
        count = 0
        first: int | None = None
        last: int | None = None
        offset = 0

        def damaged(reason: str, *, cut: bool = False) -> BagDamage:
            return BagDamage(offset=offset, size=self.size, messages=count,
                             first_log_time_ns=first, last_log_time_ns=last, reason=reason,
                             cut=cut)

        try:
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    return
                except _READ_ERRORS as error:
                    cut = isinstance(error, EndOfFile | struct.error)
                    reason = ("the file is cut short (it ends before its footer)" if cut
                              else f"unreadable record: {error}")
                    if offset == 0:
                        raise BagError(f"{self._path} is not an MCAP file: {reason}") from error
                    self.damage = damaged(reason, cut=cut)
                    return
                if isinstance(record, Header) and record.profile != PROFILE:
                    raise BagError(f"{self._path} is an MCAP file of profile "
                                   f"{record.profile!r}, not a torquematch bag (profile "
                                   f"{PROFILE!r})")
                inner: list[object] = [record]
                if isinstance(record, Chunk):
                    chunks += 1
                    unchecked += record.uncompressed_crc == 0
                    try:
                        inner = list(breakup_chunk(_decompress(record), validate_crc=True))
                    except (*_READ_ERRORS, BagError) as error:
                        self.damage = damaged(f"the chunk at byte {offset} is damaged: {error}")
                        return
                elif isinstance(record, Message):
                    loose += 1
                for item in inner:
                    if isinstance(item, Channel):
                        channels[item.id] = item
                    elif isinstance(item, Message):
                        channel = channels.get(item.channel_id)
                        try:
                            if channel is None:
                                raise BagError(f"message on unknown channel {item.channel_id}")
                            message = BagMessage(
                                topic=channel.topic,
                                message_type=channel.metadata.get("message_type", ""),
                                version=int(channel.metadata.get("version", "0")),
                                frames=_unpack_frames(item.data), log_time_ns=item.log_time,
                                publish_time_ns=item.publish_time, sequence=item.sequence,
                            )
                        except (BagError, ValueError) as error:
                            where = f" on {channel.topic}" if channel is not None else ""
                            self.damage = damaged(f"message {count + 1}{where} is damaged: "
                                                  f"{error or type(error).__name__}")
                            return
                        count += 1
                        first = item.log_time if first is None else first
                        last = item.log_time
                        yield message
                    elif not isinstance(item, Schema | Header | Footer):
                        continue
                if isinstance(record, Footer):
                    offset = self.size
                    continue
                offset = self._file.tell()
        finally:
            self.checksums = Checksums(chunks=chunks, unchecked_chunks=unchecked,
                                       loose_messages=loose)


def summarize(path: str | os.PathLike[str]) -> BagSummary:
    """Topics, counts and times of a bag, by reading it through and checking every CRC (a
    summary section could say "complete" of a bag whose data is damaged)."""
    counts: dict[tuple[str, str, int], int] = {}
    start: int | None = None
    end: int | None = None
    total = 0
    with BagReader(path) as reader:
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
            damage=reader.damage, checksums=reader.checksums,
        )
