"""Random and mutated frames: the decoder raises ProtocolError for every bad one, never
anything else, and never hangs; on the bus the C path and the reference path give the
same answer for every frame (seeded, so a failure reproduces)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator

import msgspec
import numpy as np
import pytest
import zmq

from protocol.codec import (
    Header,
    Limits,
    ProtocolError,
    decode,
    decode_bus,
    decode_bus_reference,
    decode_header,
    encode,
    topic_prefix,
)
from protocol.messages import MESSAGE_TYPES
from tests.unit.protocol.test_codec import EXAMPLES, knn_request, pose

PACK = msgspec.msgpack.Encoder().encode
SEED = 20240611
PER_KIND = 1500
LIMITS = Limits(max_message_bytes=1 << 20)

Frames = list[bytes]


def valid_encodings() -> list[Frames]:
    """Every message type, plus a message with a zero-copy buffer frame."""
    examples = [*EXAMPLES.values(), knn_request(rows=600)]
    return [[bytes(f) for f in encode(msg, seq=i, stamp_ns=i, source="/fuzz")]  # type: ignore[arg-type]
            for i, msg in enumerate(examples)]


def random_bytes(rng: np.random.Generator, most: int = 300) -> bytes:
    return rng.integers(0, 256, size=int(rng.integers(0, most)), dtype=np.uint8).tobytes()


def pick(rng: np.random.Generator, items: list[Frames]) -> Frames:
    return list(items[int(rng.integers(len(items)))])


def pick_frame(rng: np.random.Generator, frames: Frames) -> int:
    return int(rng.integers(len(frames)))


def unpack(frames: Frames) -> tuple[list[object], list[object]]:
    """The five header elements and the payload values of a valid message frame."""
    message = msgspec.msgpack.decode(frames[0])
    return list(message[:5]), list(message[5])


def repack(frames: Frames, header: list[object], values: list[object]) -> Frames:
    return [PACK([*header, values]), *frames[1:]]


# ------------------------------------------------------------- generators of bad input


def garbage(rng: np.random.Generator, valid: list[Frames]) -> Frames:
    return [random_bytes(rng) for _ in range(int(rng.integers(0, 5)))]


def truncated(rng: np.random.Generator, valid: list[Frames]) -> Frames:
    frames = pick(rng, valid)
    index = pick_frame(rng, frames)
    frames[index] = frames[index][: int(rng.integers(len(frames[index])))]
    return frames


def extended(rng: np.random.Generator, valid: list[Frames]) -> Frames:
    """One to 16 random bytes after the end of a frame."""
    frames = pick(rng, valid)
    index = pick_frame(rng, frames)
    frames[index] += bytes([int(rng.integers(256))]) + random_bytes(rng, 16)
    return frames


def dropped_or_extra_frames(rng: np.random.Generator, valid: list[Frames]) -> Frames:
    frames = pick(rng, valid)
    if rng.random() < 0.5 and len(frames) > 1:
        return frames[:1]
    if rng.random() < 0.3:
        return []
    return [*frames, *(random_bytes(rng, 50) for _ in range(int(rng.integers(1, 15))))]


def swapped(rng: np.random.Generator, valid: list[Frames]) -> Frames:
    """The header of one message type with the payload (and buffers) of another."""
    first, second = pick(rng, valid), pick(rng, valid)
    while unpack(first)[0][0] == unpack(second)[0][0]:
        second = pick(rng, valid)
    return repack(second, unpack(first)[0], unpack(second)[1])


BAD_DTYPES: list[object] = ["<f4", ">f8", "|O", "<c16", "", "float64", "<f8\0", 5, None,
                            b"<f8", ["<f8"], {"a": 1}, "<U8", "|V8", "<m8"]
BAD_SHAPES: list[object] = [[-1], [2**40, 4], [2**63, 4], [2**64 - 1], [3.0], ["3"], [[3]],
                            [], [1, 2, 3, 4, 5, 6, 7, 8, 9], None, 3, [True], [None, 4],
                            [0, 0], [1 << 30, 1 << 30]]


def bad_arrays(rng: np.random.Generator, valid: list[Frames]) -> Frames:
    """A wrong dtype, shape or data size in one array field."""
    frames = pick(rng, valid)
    header, values = unpack(frames)
    arrays = [i for i, v in enumerate(values)
              if isinstance(v, list) and len(v) == 3 and isinstance(v[0], str)
              and v[0][:1] in "<|"]
    if not arrays:
        return garbage(rng, valid)
    index = arrays[int(rng.integers(len(arrays)))]
    dtype, shape, data = values[index]
    choice = int(rng.integers(4))
    if choice == 0:
        candidate = BAD_DTYPES[int(rng.integers(len(BAD_DTYPES)))]
        dtype = candidate if candidate != dtype else "|O"
    elif choice == 1:
        candidate = BAD_SHAPES[int(rng.integers(len(BAD_SHAPES)))]
        shape = candidate if candidate != shape else [-1]
    elif choice == 2:
        data = data + b"\0" if isinstance(data, bytes) and rng.random() < 0.5 else (
            data[:-1] if isinstance(data, bytes) and data else b"\0" * 7)
    else:
        data = [-1, 1, 99, "x", None, 1.5][int(rng.integers(6))]
    values[index] = [dtype, shape, data]
    return repack(frames, header, values)


HUGE_PREFIXES = [b"\xdd\xff\xff\xff\xff", b"\xdc\xff\xff", b"\xdb\xff\xff\xff\xff",
                 b"\xc6\xff\xff\xff\xff", b"\xc5\xff\xff", b"\xdf\xff\xff\xff\xff",
                 b"\xc9\xff\xff\xff\xff\x01", b"\xda\xff\xff"]


def huge_sizes(rng: np.random.Generator, valid: list[Frames]) -> Frames:
    """A msgpack array, map, str, bin or ext that declares gigabytes and holds little."""
    frames = pick(rng, valid)
    prefix = HUGE_PREFIXES[int(rng.integers(len(HUGE_PREFIXES)))]
    header, values = unpack(frames)
    choice = rng.random()
    if choice < 0.3:
        frames[0] = prefix + random_bytes(rng, 40)
    elif choice < 0.5:
        packed = [PACK(v) for v in header]
        packed[int(rng.integers(len(packed)))] = prefix + random_bytes(rng, 8)
        frames[0] = b"\x96" + b"".join(packed) + PACK(values)
    else:
        packed = [PACK(v) for v in values]
        packed[int(rng.integers(len(packed)))] = prefix + random_bytes(rng, 8)
        frames[0] = (b"\x96" + b"".join(PACK(v) for v in header)
                     + bytes([0x90 | len(values)]) + b"".join(packed))
    return frames


NESTINGS: list[Callable[[], object]] = [  # values of every msgpack kind
    lambda: {"dtype": "<f8"}, lambda: [[[[[]]]]], lambda: msgspec.msgpack.Ext(1, b"x"),
    lambda: [1, [2, [3, [4]]]], lambda: {"a": {"b": {}}}, lambda: 1.5, lambda: -7,
    lambda: "x" * 10, lambda: b"\0" * 10, lambda: None, lambda: True, lambda: [],
]


def kind(value: object) -> str:
    """The wire kind of a value, ints and floats together (a float field takes an int)."""
    if isinstance(value, bool) or value is None:
        return repr(value)
    if isinstance(value, int | float):
        return "number"
    if isinstance(value, list | tuple):
        return "array"
    return type(value).__name__


def other_kind(rng: np.random.Generator, original: object) -> object:
    while True:
        replacement = NESTINGS[int(rng.integers(len(NESTINGS)))]()
        if kind(replacement) != kind(original):
            return replacement


def wrong_nesting(rng: np.random.Generator, valid: list[Frames]) -> Frames:
    """A field, or an entry inside one, replaced by a value of another kind; or deep
    nesting."""
    frames = pick(rng, valid)
    header, values = unpack(frames)
    if rng.random() < 0.1:
        depth = int(rng.integers(100, 5000))
        nested = b"\x91" * depth + b"\x90"
        return [b"\x96" + b"".join(PACK(v) for v in header) + nested, *frames[1:]]
    position = int(rng.integers(len(values)))
    original = values[position]
    if rng.random() < 0.5 and isinstance(original, list) and original:
        inner = list(original)
        entry = int(rng.integers(len(inner)))
        inner[entry] = other_kind(rng, inner[entry])
        values[position] = inner
    else:
        values[position] = other_kind(rng, original)
    return repack(frames, header, values)


HEADER_BAD: list[list[object]] = [
    [None, "Nope", 99, b"Pose", []],             # type
    [99, -1, None, "1", 1.5],                    # version
    [-1, 2**64 - 1, 1.5, None, "0"],             # seq
    [2**64 - 1, 1.5, "x", None, []],             # stamp_ns
    [None, 5, b"x", [], "x" * 5000],             # source
]


def header_tampering(rng: np.random.Generator, valid: list[Frames]) -> Frames:
    frames = pick(rng, valid)
    header, values = unpack(frames)
    message: list[object] = [*header, values]
    position = int(rng.integers(len(header) + 2))
    if position == len(header):
        message.append(0)
    elif position > len(header):
        message.pop(int(rng.integers(len(message))))
    else:
        options = HEADER_BAD[position]
        message[position] = options[int(rng.integers(len(options)))]
    return [PACK(message), *frames[1:]]


MUST_FAIL: dict[str, Callable[[np.random.Generator, list[Frames]], Frames]] = {
    "garbage": garbage,
    "truncated": truncated,
    "extended": extended,
    "frames": dropped_or_extra_frames,
    "swapped": swapped,
    "arrays": bad_arrays,
    "huge": huge_sizes,
    "nesting": wrong_nesting,
    "header": header_tampering,
}


def bit_flips(rng: np.random.Generator, valid: list[Frames]) -> Frames:
    """1 to 4 flipped bits anywhere: may still be a valid message (a flipped float)."""
    frames = pick(rng, valid)
    for _ in range(int(rng.integers(1, 5))):
        index = pick_frame(rng, frames)
        if not frames[index]:
            continue
        data = bytearray(frames[index])
        data[int(rng.integers(len(data)))] ^= 1 << int(rng.integers(8))
        frames[index] = bytes(data)
    return frames


def cases(kind: Callable[[np.random.Generator, list[Frames]], Frames],
          seed: int) -> Iterator[Frames]:
    rng = np.random.default_rng(seed)
    valid = valid_encodings()
    for _ in range(PER_KIND):
        yield kind(rng, valid)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", sorted(MUST_FAIL))
def test_bad_frames_raise_protocol_error(name: str) -> None:
    seed = SEED + sorted(MUST_FAIL).index(name)
    for number, frames in enumerate(cases(MUST_FAIL[name], seed)):
        try:
            decode(frames, limits=LIMITS)
        except ProtocolError as exc:
            assert str(exc), (name, number)
            continue
        pytest.fail(f"{name} case {number} (seed {seed}) decoded without error: "
                    f"{[f[:40] for f in frames]}")


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", sorted(MUST_FAIL))
def test_decode_header_of_bad_frames_returns_a_header_or_raises_protocol_error(
        name: str) -> None:
    """What tools (``topic hz``, ``bag record``) read: never another exception."""
    seed = SEED + sorted(MUST_FAIL).index(name)
    headers = 0
    for frames in cases(MUST_FAIL[name], seed):
        if not frames:
            continue
        try:
            header = decode_header(frames[0], limits=LIMITS)
        except ProtocolError as exc:
            assert str(exc)
            continue
        assert type(header) is Header and header.type in MESSAGE_TYPES
        headers += 1
    if name in ("garbage", "header"):
        assert headers == 0
    if name in ("extended", "nesting", "swapped"):      # the header part is left whole
        assert headers == PER_KIND


def test_the_corpus_is_big_enough() -> None:
    assert PER_KIND * len(MUST_FAIL) >= 10_000


@pytest.mark.timeout(120)
def test_bit_flips_decode_or_raise_protocol_error() -> None:
    decoded = failed = 0
    for frames in cases(bit_flips, SEED - 1):
        try:
            header, message = decode(frames, limits=LIMITS)
        except ProtocolError:
            failed += 1
            continue
        decoded += 1
        again = encode(message, seq=header.seq, stamp_ns=header.stamp_ns, source=header.source)
        assert type(decode(again)[1]) is type(message)
        assert dataclasses.is_dataclass(message)
    assert decoded + failed == PER_KIND
    assert failed > PER_KIND // 10 and decoded > 0


# ------------------------------------------------------------------ the bus's decoder

TOPIC = "/fuzz/topic"


def on_bus(frames: Frames) -> Frames:
    """The bus frames of message frames: the topic spliced in as the first element (the
    bytes after the topic are exactly what `decode` got when the frame is an array of 6)."""
    if not frames:
        return frames
    body = frames[0][1:] if frames[0][:1] == b"\x96" else frames[0]
    return [topic_prefix(TOPIC) + body, *frames[1:]]


def outcome(call: Callable[[], tuple[object, ...]]) -> tuple[str, object]:
    """What a decoder gave, comparable across decoders: the error text, or the header
    and the message's fields (arrays by dtype, shape and bytes)."""
    try:
        *front, message = call()
    except ProtocolError as exc:
        return "error", str(exc)
    fields = {}
    for field in dataclasses.fields(message):  # type: ignore[arg-type]
        value = getattr(message, field.name)
        fields[field.name] = ((value.dtype.str, value.shape, value.tobytes())
                              if isinstance(value, np.ndarray) else (type(value), value))
    return "decoded", (tuple(front[-1]), type(message), fields)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", sorted(MUST_FAIL))
def test_bad_bus_frames_fail_as_decode_fails(name: str) -> None:
    """`decode_bus` is never more lenient than `decode`, and its errors are `decode`'s."""
    seed = SEED + sorted(MUST_FAIL).index(name)
    for number, frames in enumerate(cases(MUST_FAIL[name], seed)):
        got = outcome(lambda: decode_bus(on_bus(frames), limits=LIMITS))  # noqa: B023
        assert got[0] == "error", (name, number)
        if frames and frames[0][:1] == b"\x96":
            assert got == outcome(lambda: decode(frames, limits=LIMITS)), (name, number)  # noqa: B023


@pytest.mark.timeout(120)
def test_bit_flipped_bus_frames_decode_as_decode_does() -> None:
    same = 0
    for frames in cases(bit_flips, SEED - 2):
        got = outcome(lambda: decode_bus(on_bus(frames), limits=LIMITS))  # noqa: B023
        if frames[0][:1] == b"\x96":
            assert got == outcome(lambda: decode(frames, limits=LIMITS))  # noqa: B023
            same += 1
    assert same > PER_KIND // 2


@pytest.mark.timeout(120)
def test_bit_flips_in_the_topic_give_another_topic_or_protocol_error() -> None:
    rng = np.random.default_rng(SEED - 3)
    message = bytes(encode(EXAMPLES["Pose"], seq=1, stamp_ns=1, source="/f")[0])  # type: ignore[arg-type]
    frame = on_bus([message])[0]
    original = outcome(lambda: decode([message]))
    topics: set[str] = set()
    for _ in range(PER_KIND):
        data = bytearray(frame)
        data[int(rng.integers(len(topic_prefix(TOPIC))))] ^= 1 << int(rng.integers(8))
        try:
            topic, _, _ = decode_bus([bytes(data)], limits=LIMITS)
        except ProtocolError as exc:
            assert str(exc)
            continue
        assert topic.startswith("/") and topic != TOPIC
        assert outcome(lambda: decode_bus([bytes(data)], limits=LIMITS)[1:]) == original  # noqa: B023
        topics.add(topic)
    assert len(topics) > 10


# ------------------------------------------------- the C path against the reference path


def pose_bus_frames() -> list[bytes]:
    """Bus frames of poses the C reader takes: joint counts, int widths, topics, strings."""
    frames = []
    for number, (joints, topic, text) in enumerate([
            (0, "/t", "/s"), (1, "/mocap/pose", "/streamer"), (31, "/" + "p" * 40, "x" * 40),
            (2, "/" + "q" * 300, "é"), (5, "/t", "")]):
        msg = pose(joints, frame=number * 1_000_003, time_ns=-(number * 2**40), clip=text)
        frames.append(bytes(encode(msg, seq=number * 2**33, stamp_ns=-number, source=text,
                                   topic=topic)[0]))
    return frames


def mutated(rng: np.random.Generator, frame: bytes) -> bytes:
    """1 to 3 bit flips, byte changes, cuts or insertions."""
    data = bytearray(frame)
    for _ in range(int(rng.integers(1, 4))):
        position = int(rng.integers(max(1, len(data))))
        choice = int(rng.integers(4))
        if choice == 0 and data:
            data[position] ^= 1 << int(rng.integers(8))
        elif choice == 1 and data:
            data[position] = int(rng.integers(256))
        elif choice == 2:
            del data[position:position + int(rng.integers(1, 40))]
        else:
            data[position:position] = random_bytes(rng, 9)
    return bytes(data)


def as_received(rng: np.random.Generator, frames: Frames) -> list[object]:
    """The frames as a socket or a caller may hand them over."""
    kinds = (bytes, bytearray, memoryview, zmq.Frame)
    return [kinds[int(rng.integers(len(kinds)))](frame) for frame in frames]


def bus_cases(seed: int, count: int) -> Iterator[list[object]]:
    """Bus frames: half mutated Pose frames (what the C reader sees most), half every kind
    of bad input above with the topic spliced in, some with the topic's spelling widened."""
    rng = np.random.default_rng(seed)
    valid = valid_encodings()
    poses = pose_bus_frames()
    kinds = [*MUST_FAIL.values(), bit_flips]
    for _ in range(count):
        if rng.integers(2):
            frames = [mutated(rng, poses[int(rng.integers(len(poses)))])]
        else:
            frames = on_bus(kinds[int(rng.integers(len(kinds)))](rng, valid))
        lead = frames[0][1] if frames and len(frames[0]) > 1 else 0
        if 0xA0 <= lead < 0xC0 and rng.integers(4) == 0:   # a fixstr topic, spelled wider
            size = lead - 0xA0
            spelling = (b"\xd9", b"\xda\x00", b"\xdb\x00\x00\x00")[int(rng.integers(3))]
            frames[0] = frames[0][:1] + spelling + bytes([size]) + frames[0][2:]
        yield as_received(rng, frames)


def bus_outcome(call: Callable[[], tuple[object, ...]]) -> tuple[str, object]:
    """`outcome` with the topic too."""
    topic: list[object] = []

    def decoded() -> tuple[object, ...]:
        result = call()
        topic.append((type(result[0]), result[0]))
        return result

    got = outcome(decoded)
    return got[0], (topic, got[1])


def assert_bus_paths_agree(seed: int, count: int) -> tuple[int, int]:
    """Every case decodes the same or fails with the same text on both paths; returns
    the counts of decoded and failed cases."""
    decoded = failed = 0
    for number, frames in enumerate(bus_cases(seed, count)):
        got = bus_outcome(lambda: decode_bus(frames, limits=LIMITS))  # type: ignore[arg-type]  # noqa: B023
        expected = bus_outcome(lambda: decode_bus_reference(frames, limits=LIMITS))  # type: ignore[arg-type]  # noqa: B023
        assert got == expected, (number, [bytes(f) for f in frames])  # type: ignore[call-overload]
        decoded += got[0] == "decoded"
        failed += got[0] == "error"
    return decoded, failed


def test_bus_frames_decode_the_same_on_the_c_and_the_reference_path() -> None:
    decoded, failed = assert_bus_paths_agree(SEED + 100, 400)
    assert decoded > 20 and failed > 200


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_ten_thousand_bus_frames_decode_the_same_on_both_paths() -> None:
    decoded, failed = assert_bus_paths_agree(SEED + 101, 10_000)
    assert decoded > 500 and failed > 5_000
