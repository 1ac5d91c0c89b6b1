"""The Pose frame in C (protocol/_posecodec.c) against the codec's reference path.

`pose_frame` must write exactly the bytes of the reference encoder, and `read_pose` must
either decline (None) or give exactly what the reference decoder gives: never accept a
frame the reference path rejects. The reference path is the codec with the C reader
switched off.
"""

from __future__ import annotations

import dataclasses
import gc
import sys
import tracemalloc
from collections.abc import Iterator

import numpy as np
import pytest

from protocol import codec
from protocol.codec import DEFAULT_LIMITS, Header, Limits, ProtocolError, decode, decode_bus, encode
from protocol.messages import Pose
from tests.unit.protocol.test_codec import assert_same, pose

LONGEST, MOST = DEFAULT_LIMITS.max_string_chars, DEFAULT_LIMITS.max_array_elements
SCHEMA = codec._SCHEMAS_BY_CLASS[Pose]
INTS = [0, 1, 31, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**63 - 1,
        -1, -32, -33, -128, -129, -32768, -32769, -(2**31), -(2**31) - 1, -(2**63)]
TEXTS = ["", "a", "x" * 31, "x" * 32, "x" * 255, "x" * 256, "x" * 4096, "gelenk-é", "🦴" * 3]
TOPICS = [None, "/t", "/mocap/pose", "/" + "t" * 40, "/" + "t" * 300]


def reference_frame(msg: Pose, topic: str | None, seq: int, stamp_ns: int, source: str) -> bytes:
    """The frame of the reference encoder (field by field, then msgspec)."""
    values = codec._encode_fields(SCHEMA, msg, [], DEFAULT_LIMITS)
    return codec._pack(topic, SCHEMA, seq, stamp_ns, source, values)


def reference_decode(frame: bytes, bus: bool, limits: Limits = DEFAULT_LIMITS,
                     ) -> tuple[str, object]:
    """What the codec without the C reader gives: ("error", text) or ("decoded", ...)."""
    saved = codec._read_pose
    codec._read_pose = lambda *args: None
    try:
        if bus:
            topic, header, msg = decode_bus([frame], limits=limits)
        else:
            topic, (header, msg) = None, decode([frame], limits=limits)
    except ProtocolError as exc:
        return "error", str(exc)
    finally:
        codec._read_pose = saved
    return "decoded", (topic, header, msg)


def c_read(frame: bytes, bus: bool, limits: Limits = DEFAULT_LIMITS) -> object:
    return codec._read_pose(frame, bus, limits.max_string_chars, limits.max_array_elements)


def same_result(got: object, expected: object) -> None:
    """``got`` (from `read_pose`) is ``expected`` (from `reference_decode`), types too."""
    assert isinstance(got, tuple) and isinstance(expected, tuple)
    topic, header, msg = got
    assert type(topic) is type(expected[0]) and topic == expected[0]
    assert type(header) is Header and header == expected[1]
    assert all(type(a) is type(b) for a, b in zip(header, expected[1], strict=True))
    assert_same(expected[2], msg)


def poses() -> Iterator[tuple[Pose, int, int, str]]:
    """Poses with every int width, string header and joint count, with seq, stamp, source."""
    for joints in (0, 1, 31, 200, 2047):
        yield pose(joints), joints, -joints, "/streamer"
    for number in INTS:
        yield pose(2, frame=number, time_ns=-number - 1), min(abs(number), 2**63 - 1), number, "/s"
    for text in TEXTS:
        yield pose(3, skeleton=text, clip=text[::-1]), 7, 7, text


@pytest.mark.parametrize("topic", TOPICS)
def test_pose_frames_are_the_reference_encoders_bytes(topic: str | None) -> None:
    count = 0
    for msg, seq, stamp_ns, source in poses():
        got = codec._pose_frame(topic, seq, stamp_ns, source, msg, LONGEST, MOST)
        assert got == reference_frame(msg, topic, seq, stamp_ns, source), (msg, seq, stamp_ns)
        assert encode(msg, seq=seq, stamp_ns=stamp_ns, source=source, topic=topic) == [got]
        count += 1
    assert count == 5 + len(INTS) + len(TEXTS)


@pytest.mark.parametrize("topic", TOPICS)
def test_read_pose_gives_what_the_reference_decoder_gives(topic: str | None) -> None:
    read = declined = 0
    for msg, seq, stamp_ns, source in poses():
        frame = reference_frame(msg, topic, seq, stamp_ns, source)
        outcome, expected = reference_decode(frame, topic is not None)
        assert outcome == "decoded"
        got = c_read(frame, topic is not None)
        if not all(text.isascii() for text in (msg.skeleton, msg.clip, source)):
            assert got is None            # non-ASCII strings are left to msgspec
            declined += 1
            continue
        same_result(got, expected)
        read += 1
    assert read > 30 and declined == 2


def test_decoded_poses_are_read_only_frozen_poses() -> None:
    got = c_read(encode(pose(), seq=0, stamp_ns=0, source="/s", topic="/p")[0], True)
    assert isinstance(got, tuple)
    msg = got[2]
    assert type(msg) is Pose and type(got[1]) is Header
    for array in (msg.root_position, msg.rotations):
        assert array.dtype == np.float64 and array.flags.c_contiguous
        assert not array.flags.writeable
        with pytest.raises(ValueError, match="read-only"):
            array[0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        msg.frame = 3  # type: ignore[misc]
    assert dataclasses.replace(msg, frame=4).frame == 4
    writable = np.array(msg.rotations)
    writable[0, 0] = 5.0
    assert msg.rotations[0, 0] != 5.0


@pytest.mark.parametrize(("msg", "why"), [
    (pose(2, rotations=[[1, 0, 0, 0], [1, 0, 0, 0]]), "a list"),
    (pose(2, rotations=np.ones((2, 4), dtype=np.float32)), "float32"),
    (pose(2, root_position=np.ones(3, dtype=">f8")), "big-endian"),
    (pose(2, rotations=np.ones((4, 2, 4))[::2, 0]), "not contiguous"),
    (pose(2, rotations=np.ones((4, 8))[:, ::2]), "strided"),
    (pose(2, rotations=np.ones((2, 4)).view(np.matrix)), "an ndarray subclass"),
    (pose(2, frame=np.int64(3)), "numpy int"),
    (pose(2, frame=True), "a bool"),
    (pose(2, time_ns=2**63), "beyond int64"),
    (pose(3000), "a zero-copy buffer"),
    (pose(2, clip="\udc80"), "a lone surrogate"),
])
def test_unusual_poses_take_the_reference_path(msg: Pose, why: str) -> None:
    assert codec._pose_frame("/t", 0, 0, "/s", msg, LONGEST, MOST) is None, why
    try:
        expected = reference_frame(msg, "/t", 0, 0, "/s")
    except ProtocolError as exc:
        with pytest.raises(ProtocolError, match="Pose"):
            encode(msg, seq=0, stamp_ns=0, source="/s", topic="/t")
        assert str(exc)
        return
    assert encode(msg, seq=0, stamp_ns=0, source="/s", topic="/t")[0] == expected


def test_tight_limits_are_left_to_the_reference_path() -> None:
    frame = encode(pose(2), seq=0, stamp_ns=0, source="/source", topic="/t")[0]
    for limits in (Limits(max_array_elements=2), Limits(max_array_elements=7),
                   Limits(max_string_chars=5)):
        assert codec._pose_frame("/t", 0, 0, "/source", pose(2), limits.max_string_chars,
                                 limits.max_array_elements) is None
        assert c_read(frame, True, limits) is None
        assert reference_decode(frame, True, limits)[0] == "error"
        with pytest.raises(ProtocolError):
            decode_bus([frame], limits=limits)


def test_header_values_are_checked_too() -> None:
    msg = pose(2)
    for seq, stamp_ns in ((-1, 0), (2**63, 0), (0, 2**63), (0, -(2**63) - 1)):
        assert codec._pose_frame(None, seq, stamp_ns, "/s", msg, LONGEST, MOST) is None
    for topic, source in ((b"/t", "/s"), ("/t", None), ("/t", "x" * (LONGEST + 1))):
        assert codec._pose_frame(topic, 0, 0, source, msg, LONGEST, MOST) is None
    assert codec._pose_frame("/t", 0, 0, "/s", "not a pose", LONGEST, MOST) is None


@pytest.mark.parametrize(("change", "why"), [
    (lambda f: f + b"\x00", "trailing bytes"),
    (lambda f: f[:-1], "cut short"),
    (lambda f: f.replace(b"\xa4Pose", b"\xa4Posf", 1), "another type"),
    (lambda f: f.replace(b"\xa4Pose\x01", b"\xa4Pose\x02", 1), "another version"),
    (lambda f: f.replace(b"\x92\x02\x04", b"\x92\x03\x04", 1), "joints and bytes disagree"),
    (lambda f: f.replace(b"\x91\x03", b"\x91\x04", 1), "a root of 4"),
    (lambda f: f.replace(b"\x92\x02\x04", b"\xdc\x00\x02\x02\x04", 1), "an array16 header"),
    (lambda f: f.replace(b"\xa3<f8", b"\xa3<f4", 1), "another dtype"),
    (lambda f: f.replace(b"\xa2/t", b"\xa2xt", 1), "a relative topic"),
    (lambda f: f.replace(b"\xa2/t", b"\xa2/\xff", 1), "not UTF-8"),
])
def test_read_pose_declines_frames_it_does_not_read(change: object, why: str) -> None:
    frame = change(encode(pose(2), seq=0, stamp_ns=0, source="/s", topic="/t")[0])  # type: ignore[operator]
    assert frame != encode(pose(2), seq=0, stamp_ns=0, source="/s", topic="/t")[0], why
    assert c_read(frame, True) is None, why
    outcome = reference_decode(frame, True)
    got = decode_bus([frame]) if outcome[0] == "decoded" else None
    if got is not None:                   # e.g. an array16 header: valid, msgspec reads it
        same_result(got, outcome[1])


def mutations(seed: int, count: int) -> Iterator[tuple[bytes, bool]]:
    """Pose frames (bus or not) with bit flips, byte changes, cuts and insertions."""
    rng = np.random.default_rng(seed)
    bases = [(encode(msg, seq=s, stamp_ns=t, source=src, topic=topic)[0], topic is not None)
             for (msg, s, t, src), topic in zip(poses(), TOPICS * 20, strict=False)
             if len(msg.rotations) < 300]
    for _ in range(count):
        frame, bus = bases[int(rng.integers(len(bases)))]
        data = bytearray(frame)
        for _ in range(int(rng.integers(1, 4))):
            position = int(rng.integers(len(data)))
            choice = int(rng.integers(4))
            if choice == 0:
                data[position] ^= 1 << int(rng.integers(8))
            elif choice == 1:
                data[position] = int(rng.integers(256))
            elif choice == 2:
                del data[position:position + int(rng.integers(1, 40))]
            else:
                data[position:position] = bytes(rng.integers(0, 256, int(rng.integers(1, 9)),
                                                             dtype=np.uint8))
        yield bytes(data), bus


@pytest.mark.timeout(120)
def test_mutated_frames_read_as_the_reference_path_reads_them() -> None:
    read = rejected = 0
    for number, (frame, bus) in enumerate(mutations(20261213, 6000)):
        got = c_read(frame, bus)
        outcome, expected = reference_decode(frame, bus)
        if got is None:
            rejected += outcome == "error"
            continue
        assert outcome == "decoded", (number, frame, expected)
        same_result(got, expected)
        read += 1
    assert read > 300 and rejected > 3000


def test_no_references_or_memory_are_leaked() -> None:
    frame = encode(pose(31), seq=1, stamp_ns=2, source="/s", topic="/t")[0]
    bad = frame[:-1]
    msg = pose(31)

    def work(times: int) -> None:
        for _ in range(times):
            c_read(frame, True)
            c_read(frame, False)
            c_read(bad, True)
            codec._pose_frame("/t", 1, 2, "/s", msg, LONGEST, MOST)
            codec._pose_frame("/t", 1, 2, "/s", pose(2, clip="\udc80"), LONGEST, MOST)

    work(100)
    gc.collect()
    counts = [sys.getrefcount(obj) for obj in (Pose, Header, frame, msg, msg.rotations)]
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    work(20_000)
    gc.collect()
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert [sys.getrefcount(obj) for obj in (Pose, Header, frame, msg, msg.rotations)] == counts
    assert grown < 100_000, f"{grown} bytes kept after 20,000 rounds"
