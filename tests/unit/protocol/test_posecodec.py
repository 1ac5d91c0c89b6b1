"""The Pose frame in C (protocol/_posecodec.c) against the codec's reference path.

`encode` must write exactly the bytes of `encode_reference` (or fail the same way), and
`decode` and `decode_bus` must give exactly what `decode_reference` and
`decode_bus_reference` give, results and errors, for every frame and every kind of buffer.
"""

from __future__ import annotations

import dataclasses
import gc
import sys
import tracemalloc
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from protocol import codec
from protocol.codec import (
    DEFAULT_LIMITS,
    Header,
    Limits,
    ProtocolError,
    decode,
    decode_bus,
    decode_bus_reference,
    decode_reference,
    encode,
    encode_reference,
)
from protocol.messages import Pose
from tests.unit.protocol.test_codec import assert_same, pose

pytestmark = pytest.mark.skipif(not codec.ACCELERATED,
                                reason="the C Pose codec is not built or is switched off")

INTS = [0, 1, 31, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**63 - 1,
        -1, -32, -33, -128, -129, -32768, -32769, -(2**31), -(2**31) - 1, -(2**63)]
TEXTS = ["", "a", "x" * 31, "x" * 32, "x" * 255, "x" * 256, "x" * 4096, "gelenk-é", "🦴" * 3]
TOPICS = [None, "/t", "/mocap/pose", "/" + "t" * 40, "/" + "t" * 300]


def outcome(call: Callable[[], object]) -> tuple[str, object]:
    """("error", text) or ("value", result) of ``call``."""
    try:
        return "value", call()
    except ProtocolError as exc:
        return "error", str(exc)


def same_result(got: object, expected: object) -> None:
    """Decoded ``(topic?, Header, Pose)`` results are equal, types of every value too."""
    assert isinstance(got, tuple) and isinstance(expected, tuple)
    assert len(got) == len(expected)
    if len(got) == 3:
        assert type(got[0]) is type(expected[0]) and got[0] == expected[0]
    header, msg = got[-2:]
    assert type(header) is Header and header == expected[-2]
    assert all(type(a) is type(b) for a, b in zip(header, expected[-2], strict=True))
    assert_same(expected[-1], msg)


def assert_decoders_agree(frame: bytes, bus: bool, limits: Limits = DEFAULT_LIMITS) -> str:
    """`decode_bus`/`decode` of ``frame``, as every kind of buffer, equals the reference;
    returns "value" or "error"."""
    fast, reference = (decode_bus, decode_bus_reference) if bus else (decode, decode_reference)
    expected = outcome(lambda: reference([frame], limits=limits))
    for given in (frame, bytearray(frame), memoryview(frame)):
        got = outcome(lambda: fast([given], limits=limits))  # noqa: B023
        assert got[0] == expected[0], (frame, got, expected)
        if got[0] == "error":
            assert got == expected
        else:
            same_result(got[1], expected[1])
    return expected[0]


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
        got = encode(msg, seq=seq, stamp_ns=stamp_ns, source=source, topic=topic)
        expected = encode_reference(msg, seq=seq, stamp_ns=stamp_ns, source=source, topic=topic)
        assert got == expected, (msg, seq, stamp_ns)
        assert len(got) == 1 and type(got[0]) is bytes
        count += 1
    assert count == 5 + len(INTS) + len(TEXTS)


@pytest.mark.parametrize("topic", TOPICS)
def test_pose_frames_read_as_the_reference_decoder_reads_them(topic: str | None) -> None:
    for msg, seq, stamp_ns, source in poses():
        frame = bytes(encode_reference(msg, seq=seq, stamp_ns=stamp_ns, source=source,
                                       topic=topic)[0])
        assert assert_decoders_agree(frame, topic is not None) == "value"
        if topic is None:
            assert_same(msg, decode([frame])[1])
        else:
            got_topic, _, decoded = decode_bus([frame])
            assert got_topic == topic
            assert_same(msg, decoded)


def test_decoded_poses_are_read_only_frozen_poses() -> None:
    frame = encode(pose(), seq=0, stamp_ns=0, source="/s", topic="/p")[0]
    for given in (frame, bytearray(frame), memoryview(frame)):
        topic, header, msg = decode_bus([given])
        assert type(msg) is Pose and type(header) is Header and topic == "/p"
        for array in (msg.root_position, msg.rotations):
            assert array.dtype == np.float64 and array.flags.c_contiguous
            assert not array.flags.writeable
            with pytest.raises(ValueError, match="read-only"):
                array[0] = 1.0
        with pytest.raises(dataclasses.FrozenInstanceError):
            msg.frame = 3  # type: ignore[misc]
        assert dataclasses.replace(msg, frame=4).frame == 4
    data = bytearray(frame)
    _, _, msg = decode_bus([data])
    data[-8:] = b"\xff" * 8
    assert msg.rotations[-1, -1] == pose().rotations[-1, -1], "a pose owns its arrays"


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
    (pose(2, rotations=np.ones((2, 3))), "a wrong shape"),
])
def test_unusual_poses_encode_as_the_reference_encodes_them(msg: Pose, why: str) -> None:
    got = outcome(lambda: encode(msg, seq=0, stamp_ns=0, source="/s", topic="/t"))
    expected = outcome(lambda: encode_reference(msg, seq=0, stamp_ns=0, source="/s",
                                                topic="/t"))
    assert got[0] == expected[0], why
    if got[0] == "error":
        assert got == expected and "Pose" in str(got[1]), why
    else:
        assert [bytes(f) for f in got[1]] == [bytes(f) for f in expected[1]], why  # type: ignore[attr-defined]


@pytest.mark.parametrize("limits", [Limits(max_array_elements=2), Limits(max_array_elements=7),
                                    Limits(max_string_chars=5), Limits(max_message_bytes=100)])
def test_tight_limits_hold_on_both_paths(limits: Limits) -> None:
    frame = encode(pose(2), seq=0, stamp_ns=0, source="/source", topic="/t")[0]
    assert assert_decoders_agree(frame, True, limits) == "error"
    plain = encode(pose(2), seq=0, stamp_ns=0, source="/source")[0]
    assert assert_decoders_agree(plain, False, limits) == "error"
    for call in (encode, encode_reference):
        with pytest.raises(ProtocolError):
            call(pose(2), seq=0, stamp_ns=0, source="/source", topic="/t", limits=limits)


@pytest.mark.parametrize(("seq", "stamp_ns", "topic", "source"), [
    (-1, 0, "/t", "/s"), (2**63, 0, "/t", "/s"), (0, 2**63, "/t", "/s"),
    (0, -(2**63) - 1, "/t", "/s"), (0, 0, b"/t", "/s"), (0, 0, "t", "/s"), (0, 0, "/t", None),
    (0, 0, "/t", "x" * (DEFAULT_LIMITS.max_string_chars + 1)), (True, 0, "/t", "/s"),
])
def test_header_values_are_checked_on_both_paths(seq: object, stamp_ns: object, topic: object,
                                                 source: object) -> None:
    errors = []
    for call in (encode, encode_reference):
        with pytest.raises(ProtocolError, match=r"^(header|topic)") as caught:
            call(pose(2), seq=seq, stamp_ns=stamp_ns, source=source, topic=topic)  # type: ignore[arg-type]
        errors.append(str(caught.value))
    assert errors[0] == errors[1]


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
    (lambda f: f.replace(b"\xa2/t", b"\xdb\x00\x00\x00\x02/t", 1), "a str32 topic"),
    (lambda f: f.replace(b"\xa2/s", b"\xd9\x02/s", 1), "a str8 source"),
    (lambda f: b"\xdc\x00\x07" + f[1:], "an array16 bus frame"),
])
def test_odd_frames_read_as_the_reference_reads_them(change: Callable[[bytes], bytes],
                                                     why: str) -> None:
    original = encode(pose(2), seq=0, stamp_ns=0, source="/s", topic="/t")[0]
    frame = change(original)
    assert frame != original, why
    assert_decoders_agree(frame, True)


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
def test_mutated_pose_frames_read_as_the_reference_path_reads_them() -> None:
    results = [assert_decoders_agree(frame, bus) for frame, bus in mutations(20261213, 2000)]
    assert results.count("value") > 100 and results.count("error") > 1000


def test_no_references_or_memory_are_leaked() -> None:
    frame = encode(pose(31), seq=1, stamp_ns=2, source="/s", topic="/t")[0]
    plain = encode(pose(31), seq=1, stamp_ns=2, source="/s")[0]
    view = memoryview(frame)
    bad = frame[:-1]
    msg = pose(31)
    odd = pose(2, clip="\udc80")

    def work(times: int) -> None:
        for _ in range(times):
            decode_bus([frame])
            decode_bus([view])
            decode([plain])
            with pytest.raises(ProtocolError):
                decode_bus([bad])
            encode(msg, seq=1, stamp_ns=2, source="/s", topic="/t")
            with pytest.raises(ProtocolError):
                encode(odd, seq=1, stamp_ns=2, source="/s", topic="/t")

    work(100)
    gc.collect()
    watched = (Pose, Header, frame, view, msg, msg.rotations)
    counts = [sys.getrefcount(obj) for obj in watched]
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    work(5_000)
    gc.collect()
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert [sys.getrefcount(obj) for obj in watched] == counts
    assert grown < 100_000, f"{grown} bytes kept after 5,000 rounds"


def test_the_c_path_reads_common_pose_frames() -> None:
    """The C reader's arrays own their memory; the reference path's are views of bytes
    msgspec copied out (so this fails if `decode_bus` quietly never takes the C path)."""
    frame = encode(pose(31), seq=1, stamp_ns=2, source="/s", topic="/t")[0]
    for given in (frame, bytearray(frame), memoryview(frame)):
        assert decode_bus([given])[2].rotations.flags.owndata
    assert not decode_bus_reference([frame])[2].rotations.flags.owndata
