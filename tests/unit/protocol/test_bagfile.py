"""Bag files: lossless round trip, MCAP layout, and reading a cut or damaged bag."""

from __future__ import annotations

import struct
import time
from pathlib import Path

import msgpack
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from protocol.bagfile import (
    FLUSH_INTERVAL_S,
    MAX_RECORD_BYTES,
    MESSAGE_ENCODING,
    PROFILE,
    BagError,
    BagMessage,
    BagReader,
    BagWriter,
    summarize,
)

T0 = 1_700_000_000_000_000_000


def _messages(count: int) -> list[BagMessage]:
    """Alternating poses and status messages, with frames of varied sizes (one empty)."""
    out = []
    for i in range(count):
        pose = i % 2 == 1
        out.append(BagMessage(
            topic="/mocap/pose" if pose else "/status",
            message_type="Pose" if pose else "Status",
            version=1,
            frames=(msgpack.packb({"seq": i}), bytes(range(256)) * (i % 5), b""),
            log_time_ns=T0 + i * 8_333_333,
            publish_time_ns=T0 + i * 8_333_333 - 1_000,
            sequence=i,
        ))
    return out


def _write(path: Path, messages: list[BagMessage], *, chunk_bytes: int = 2048) -> None:
    """A bag of small chunks, so that a cut or a flipped byte leaves whole chunks before it."""
    with BagWriter(path, chunk_bytes=chunk_bytes) as writer:
        for message in messages:
            writer.write(message)


def _write_unchunked(path: Path, messages: list[BagMessage]) -> None:
    """A bag as torquematch wrote them before chunks and CRCs."""
    with open(path, "wb") as handle:
        writer = Writer(handle, use_chunking=False)
        writer.start(profile=PROFILE)
        schema = writer.register_schema(name="torquematch/Pose", encoding="", data=b"")
        channels: dict[str, int] = {}
        for message in messages:
            if message.topic not in channels:
                channels[message.topic] = writer.register_channel(
                    topic=message.topic, message_encoding=MESSAGE_ENCODING, schema_id=schema,
                    metadata={"message_type": message.message_type,
                              "version": str(message.version)})
            writer.add_message(channel_id=channels[message.topic],
                               log_time=message.log_time_ns,
                               data=msgpack.packb(list(message.frames), use_bin_type=True),
                               publish_time=message.publish_time_ns, sequence=message.sequence)
        writer.finish()


def test_round_trip_is_frame_for_frame(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    messages = _messages(50)
    _write(path, messages)
    with BagReader(path) as reader:
        read = list(reader.messages())
        assert reader.damage is None
    assert read == messages


def test_standard_mcap_reader_sees_topics_encoding_and_schema(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    _write(path, _messages(10))
    with open(path, "rb") as handle:
        reader = make_reader(handle)
        assert reader.get_header().profile == PROFILE
        seen = [(schema.name, channel.topic, channel.message_encoding, message.data)
                for schema, channel, message in reader.iter_messages()]
    assert len(seen) == 10
    name, topic, encoding, data = seen[1]
    assert (name, topic, encoding) == ("torquematch/Pose", "/mocap/pose", MESSAGE_ENCODING)
    assert msgpack.unpackb(data) == list(_messages(10)[1].frames)


def test_summary_of_a_complete_bag(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    _write(path, _messages(21))
    summary = summarize(path)
    assert summary.complete and summary.damage is None
    assert summary.message_count == 21
    assert summary.duration_s == pytest.approx(20 * 8_333_333 / 1e9)
    counts = {(t.topic, t.message_type): t.count for t in summary.topics}
    assert counts == {("/status", "Status"): 11, ("/mocap/pose", "Pose"): 10}


def test_empty_bag(tmp_path: Path) -> None:
    path = tmp_path / "empty.mcap"
    _write(path, [])
    summary = summarize(path)
    assert (summary.message_count, summary.start_ns, summary.duration_s) == (0, None, 0.0)
    with BagReader(path) as reader:
        assert list(reader.messages()) == []


@pytest.mark.parametrize("keep", [0.3, 0.5, 0.9, 0.999])
def test_a_cut_bag_reads_up_to_the_cut_and_says_where(tmp_path: Path, keep: float) -> None:
    whole = tmp_path / "whole.mcap"
    messages = _messages(200)
    _write(whole, messages)
    data = whole.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * keep)])
    with BagReader(cut) as reader:
        read = list(reader.messages())
        damage = reader.damage
    assert damage is not None
    assert 0 < len(read) <= len(messages)
    assert read == messages[: len(read)]
    assert damage.messages == len(read)
    assert damage.size == cut.stat().st_size
    assert damage.offset <= damage.size
    assert f"after message {len(read)}" in str(damage)
    assert "cut short" in str(damage)
    summary = summarize(cut)
    assert not summary.complete
    assert summary.message_count == len(read)


def test_a_bag_cut_after_its_data_keeps_every_message(tmp_path: Path) -> None:
    """A recorder killed while writing the summary loses no message."""
    whole = tmp_path / "whole.mcap"
    messages = _messages(30)
    _write(whole, messages)
    data = whole.read_bytes()
    footer = len(data) - 8 - 29  # magic, then the footer record: opcode, length, 3 fields
    (summary_start,) = struct.unpack_from("<Q", data, footer + 9)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:summary_start])
    with BagReader(cut) as reader:
        assert list(reader.messages()) == messages
        assert reader.damage is not None
        assert reader.damage.offset == summary_start


def test_corrupted_message_data_stops_reading_there(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    messages = _messages(5)
    _write_unchunked(path, messages)
    data = bytearray(path.read_bytes())
    marker = msgpack.packb([bytes(f) for f in messages[3].frames], use_bin_type=True)
    at = bytes(data).index(marker)
    data[at] = 0xC1  # never used by msgpack
    path.write_bytes(bytes(data))
    with BagReader(path) as reader:
        read = list(reader.messages())
        damage = reader.damage
    assert read == messages[:3]
    assert damage is not None and "message 4 on /mocap/pose is damaged: " in damage.reason
    assert str(damage).startswith("bag is damaged at byte ")


def _write_uncompressed_chunks(path: Path, messages: list[BagMessage]) -> None:
    """A chunked bag with CRCs but no compression (as other MCAP tools may write it), so that
    its time stamps can be found in the file."""
    with open(path, "wb") as handle:
        writer = Writer(handle, compression=CompressionType.NONE, enable_crcs=True)
        writer.start(profile=PROFILE)
        schema = writer.register_schema(name="torquematch/Pose", encoding="", data=b"")
        channel = writer.register_channel(topic="/mocap/pose", message_encoding=MESSAGE_ENCODING,
                                          schema_id=schema, metadata={"message_type": "Pose"})
        for message in messages:
            writer.add_message(channel_id=channel, log_time=message.log_time_ns,
                               data=msgpack.packb(list(message.frames), use_bin_type=True),
                               publish_time=message.publish_time_ns, sequence=message.sequence)
        writer.finish()


def test_a_flipped_bit_in_a_time_stamp_fails_the_chunk_crc(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    messages = _messages(40)
    _write_uncompressed_chunks(path, messages)
    data = bytearray(path.read_bytes())
    at = bytes(data).index(struct.pack("<Q", messages[20].log_time_ns))
    data[at + 5] ^= 0x01  # bit 40 of log_time: 18 minutes later
    path.write_bytes(bytes(data))
    with BagReader(path) as reader:
        assert list(reader.messages()) == []
        damage = reader.damage
    assert damage is not None and not damage.cut
    assert damage.reason.startswith("the chunk at byte ")
    assert "crc validation failed in Chunk" in damage.reason
    summary = summarize(path)
    assert not summary.complete and summary.message_count == 0


def test_a_flipped_byte_in_compressed_data_is_damage(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    messages = _messages(200)
    _write(path, messages)
    with BagReader(path) as reader:
        assert list(reader.messages()) == messages
        chunks = reader.checksums.chunks
    assert chunks > 4
    assert str(summarize(path).checksums) == f"CRC-32 on every chunk ({chunks})"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))
    with BagReader(path) as reader:
        read = list(reader.messages())
        damage = reader.damage
    assert damage is not None and read == messages[: len(read)] and len(read) < len(messages)


def test_a_chunk_claiming_a_huge_size_is_refused_before_decompressing(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    _write(path, _messages(3))
    data = bytearray(path.read_bytes())
    # a chunk record: opcode 0x06, length, start time, end time, uncompressed size
    at = bytes(data).index(b"\x06")
    struct.pack_into("<Q", data, at + 1 + 8 + 16, 2**62)
    path.write_bytes(bytes(data))
    with BagReader(path) as reader:
        assert list(reader.messages()) == []
        damage = reader.damage
    assert damage is not None
    assert f"claims {2**62} bytes uncompressed, more than {MAX_RECORD_BYTES}" in damage.reason


def test_an_unchunked_bag_of_before_still_reads_and_says_it_has_no_crc(tmp_path: Path) -> None:
    path = tmp_path / "old.mcap"
    messages = _messages(10)
    _write_unchunked(path, messages)
    with BagReader(path) as reader:
        assert list(reader.messages()) == messages
    summary = summarize(path)
    assert summary.complete and summary.message_count == 10
    assert str(summary.checksums).startswith("no CRC")


def test_a_record_longer_than_the_limit_is_damage(tmp_path: Path) -> None:
    path = tmp_path / "old.mcap"
    messages = _messages(4)
    _write_unchunked(path, messages)
    data = bytearray(path.read_bytes())
    marker = msgpack.packb([bytes(f) for f in messages[2].frames], use_bin_type=True)
    # a message record: opcode 0x05, then its length, then channel, sequence, times, data
    at = bytes(data).index(marker) - 22 - 8 - 1
    assert data[at] == 0x05
    struct.pack_into("<Q", data, at + 1, MAX_RECORD_BYTES + 1)
    path.write_bytes(bytes(data))
    with BagReader(path) as reader:
        assert list(reader.messages()) == messages[:2]
        assert reader.damage is not None and "exceeds" in reader.damage.reason


def test_not_a_bag(tmp_path: Path) -> None:
    path = tmp_path / "notes.mcap"
    path.write_bytes(b"hello, this is not MCAP at all" * 10)
    with BagReader(path) as reader, pytest.raises(BagError, match="not an MCAP file"):
        list(reader.messages())


def test_writer_refuses_to_overwrite_unless_asked(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    _write(path, _messages(2))
    with pytest.raises(FileExistsError):
        BagWriter(path)
    with BagWriter(path, overwrite=True) as writer:
        writer.write(_messages(1)[0])
    assert summarize(path).message_count == 1


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"topic": ""}, "needs a topic"),
        ({"frames": ()}, "at least one frame"),
        ({"log_time_ns": -1}, "log_time_ns=-1"),
    ],
)
def test_writer_rejects_messages_it_cannot_store(
    tmp_path: Path, change: dict[str, object], match: str
) -> None:
    base = _messages(1)[0]
    fields = {name: getattr(base, name) for name in base.__dataclass_fields__}
    bad = BagMessage(**{**fields, **change})  # type: ignore[arg-type]
    with BagWriter(tmp_path / "a.mcap") as writer, pytest.raises(BagError, match=match):
        writer.write(bad)


def test_sequence_wraps_in_mcap_but_frames_keep_it(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    base = _messages(1)[0]
    fields = {name: getattr(base, name) for name in base.__dataclass_fields__}
    big = BagMessage(**{**fields, "sequence": 2**32 + 7})
    _write(path, [big])
    with BagReader(path) as reader:
        (read,) = list(reader.messages())
    assert read.sequence == 7
    assert read.frames == big.frames


def test_a_recorder_that_dies_leaves_the_chunks_written_before_the_last_flush(
    tmp_path: Path,
) -> None:
    path = tmp_path / "a.mcap"
    messages = _messages(6)
    writer = BagWriter(path)
    try:
        for message in messages[:3]:
            writer.write(message)
        time.sleep(FLUSH_INTERVAL_S * 1.5)
        writer.write(messages[3])  # due for a flush: the chunk of all four is written
        writer.write(messages[4])
        with BagReader(path) as reader:  # as a recorder killed now would leave it
            assert list(reader.messages()) == messages[:4]
            assert reader.damage is not None and reader.damage.cut
    finally:
        writer.close()


def test_a_false_length_inside_a_record_allocates_nothing_of_its_size(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    _write(path, _messages(3))
    data = bytearray(path.read_bytes())
    # a chunk record: opcode, length, 3 times and a size, crc, compression "zstd", data length
    at = bytes(data).index(b"\x06")
    field = at + 1 + 8 + 24 + 4 + 4 + len("zstd")
    struct.pack_into("<Q", data, field, 1_392_745_881_345_735_534)
    path.write_bytes(bytes(data))
    with BagReader(path) as reader:
        assert list(reader.messages()) == []
        assert reader.damage is not None
