"""The wire codec: typed messages to msgpack frames and back, checking everything decoded.

`encode` gives ``[message, *buffers]`` and `decode` reads it back; on the bus the topic
travels in front, inside the same frame (``encode(..., topic=...)``, `decode_bus`), and
`split_topic` and `join_topic` convert to and from the topic-less frames that bags keep.
The layout is `protocol.schema`'s; anything malformed raises `ProtocolError` naming the
field. Decoded arrays are read-only.

`encode_reference`, `decode_reference` and `decode_bus_reference` are the checked Python
codec. `encode`, `decode` and `decode_bus` are the same functions, except that `Pose`
frames are written and read in C (``protocol/_posecodec.c``) when that optional extension
is built; with the environment variable ``TORQUEMATCH_PURE_PYTHON=1`` at import they are
the reference path. `ACCELERATED` says which is in use.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import msgspec
import numpy as np

from protocol.errors import DEFAULT_LIMITS, Limits, ProtocolError, describe, shape_text
from protocol.messages import Message, Pose
from protocol.schema import SCHEMAS, ZERO_COPY_BYTES, Field, Header, Kind, Schema, schema_of
from protocol.wiretypes import (
    ENVELOPE_TEXT,
    INT64_MAX,
    INT64_MIN,
    Decoders,
    TypeDecoder,
    decoders_for,
    envelope_error,
    frame_error,
    salvage_header,
    undecodable,
    unknown_type,
)

__all__ = [
    "ACCELERATED",
    "DEFAULT_LIMITS",
    "PURE_PYTHON_ENV",
    "ZERO_COPY_BYTES",
    "Frame",
    "Header",
    "Limits",
    "ProtocolError",
    "decode",
    "decode_bus",
    "decode_bus_reference",
    "decode_header",
    "decode_reference",
    "encode",
    "encode_reference",
    "join_topic",
    "split_topic",
    "topic_prefix",
]

Frame = bytes | bytearray | memoryview
"""One frame as `encode` returns it; the decoders take any contiguous bytes-like object
(such as a ``zmq.Frame``) without copying it."""

PURE_PYTHON_ENV = "TORQUEMATCH_PURE_PYTHON"
"""Set to ``1`` before `protocol.codec` is imported to use the reference path everywhere."""

_ENCODE = msgspec.msgpack.Encoder().encode
_KNOWN_TYPES = ", ".join(SCHEMAS)
_BUS_ARRAY, _MESSAGE_ARRAY = b"\x97", b"\x96"
_FIXSTR, _STR8, _STR16, _STR32 = 0xA0, 0xD9, 0xDA, 0xDB
_STR, _INT, _FLOAT, _STRINGS, _ARRAY = Kind.STR, Kind.INT, Kind.FLOAT, Kind.STRINGS, Kind.ARRAY
"""The kinds as module globals: looking an Enum member up for every field is slow."""


def _load_pose_codec() -> Any:
    """The C `Pose` codec set up against the schema, or None when it is not built or
    switched off. A C file written for another `Pose` layout fails the import."""
    if os.environ.get(PURE_PYTHON_ENV, "") not in ("", "0"):
        return None
    try:
        from protocol import _posecodec
    except ImportError:
        return None
    schema = SCHEMAS[Pose.TYPE]
    layout = tuple(field.layout for field in schema.fields)
    faithful = schema.check is None and not hasattr(Pose, "__post_init__")
    if layout != _posecodec.LAYOUT or not faithful:
        raise ImportError(
            f"protocol/_posecodec.c is written for the Pose fields {_posecodec.LAYOUT} and "
            f"no checks; protocol/messages.py declares {layout}: update the C file, or set "
            f"{PURE_PYTHON_ENV}=1")
    _posecodec.setup(Pose, Header, tuple(vars(Pose)[name] for name in schema.names),
                     np.dtype("<f8"), ZERO_COPY_BYTES)
    return _posecodec


_POSE_CODEC = _load_pose_codec()

ACCELERATED: bool = _POSE_CODEC is not None
"""True when `encode`, `decode` and `decode_bus` take `Pose` frames through C."""


def _frame_size(frame: object, index: int) -> int:
    if type(frame) is bytes:
        return len(frame)
    try:
        view = memoryview(frame)  # type: ignore[arg-type]
    except TypeError as exc:
        raise ProtocolError(f"frame {index}: expected a bytes-like object, got "
                            f"{type(frame).__name__}") from exc
    if not view.c_contiguous:
        raise ProtocolError(f"frame {index}: expected a contiguous bytes-like object")
    return view.nbytes


def _check_frames(frames: object, limits: Limits) -> Sequence[Any]:
    """``frames`` as a sequence of at most `Limits.max_frames` bytes-like frames of at most
    `Limits.max_message_bytes` together."""
    if not isinstance(frames, list | tuple):
        raise ProtocolError(f"expected a list of frames, got {type(frames).__name__}")
    count = len(frames)
    if not 1 <= count <= limits.max_frames:
        raise ProtocolError(
            f"message has {count} frame(s), expected a message frame and at most "
            f"{limits.max_frames - 1} buffers"
        )
    total = 0
    for index, frame in enumerate(frames):
        total += _frame_size(frame, index)
    if total > limits.max_message_bytes:
        raise ProtocolError(
            f"message of {total} bytes exceeds the limit of {limits.max_message_bytes}"
        )
    return frames


# ----------------------------------------------------------------------------- encode


def encode(
    msg: Message, *, seq: int, stamp_ns: int, source: str, topic: str | None = None,
    limits: Limits = DEFAULT_LIMITS
) -> list[Frame]:
    """The frames ``[message, *buffers]`` of ``msg``, or with ``topic`` the bus frames
    ``[bus frame, *buffers]``.

    Parameters
    ----------
    msg : Message
        Any message of `protocol.messages`; array fields are converted to the field's
        dtype when that is a safe (same-kind) cast and made C-contiguous.
    seq : int
        Sequence number, >= 0 (per sender and topic).
    stamp_ns : int
        Wall-clock publication time, ns.
    source : str
        The sending node's fully qualified name.
    topic : str, optional
        Put this topic in front, for the bus (`decode_bus` reads it).
    limits : Limits
        Checked here as the decoders will check them.

    Returns
    -------
    list of bytes or memoryview
        ``bytes`` for the message frame; arrays of at least `ZERO_COPY_BYTES` are extra
        frames that are read-only memoryviews of the array's buffer (send them with
        ``copy=False``, or ``bytes()`` them to keep them). Most messages are one frame.

    Raises
    ------
    ProtocolError
        ``msg`` is not a message, or a field has the wrong type, dtype, shape or size.
    """
    if _POSE_CODEC is not None and type(msg) is Pose:
        if topic is not None:
            _check_topic(topic, limits.max_string_chars)
        frame = _POSE_CODEC.pose_frame(topic, seq, stamp_ns, source, msg,
                                       limits.max_string_chars, limits.max_array_elements)
        if frame is not None and len(frame) <= limits.max_message_bytes:
            return [frame]
    return encode_reference(msg, seq=seq, stamp_ns=stamp_ns, source=source, topic=topic,
                            limits=limits)


def encode_reference(
    msg: Message, *, seq: int, stamp_ns: int, source: str, topic: str | None = None,
    limits: Limits = DEFAULT_LIMITS
) -> list[Frame]:
    """`encode` field by field in Python: the checked reference of the C `Pose` writer."""
    schema = schema_of(msg)
    if schema is None:
        raise ProtocolError(f"cannot encode {type(msg).__name__}: not a message type "
                            f"(known: {_KNOWN_TYPES})")
    longest = limits.max_string_chars
    if (type(seq) is not int or type(stamp_ns) is not int or type(source) is not str
            or not 0 <= seq <= INT64_MAX or not INT64_MIN <= stamp_ns <= INT64_MAX
            or len(source) > longest):
        raise _header_error(seq, stamp_ns, source, longest)
    if topic is not None:
        _check_topic(topic, longest)
    buffers: list[Frame] = []
    values = _encode_fields(schema, msg, buffers, limits)
    envelope = (schema.type_name, schema.version, seq, stamp_ns, source, values)
    try:
        message: bytes = _ENCODE(envelope if topic is None else (topic, *envelope))
    except UnicodeEncodeError as exc:   # a lone surrogate, as from os.fsdecode
        raise ProtocolError(f"{schema.type_name}: a str is not valid Unicode, "
                            f"{describe(exc.object)}") from exc
    total = len(message) + sum(memoryview(frame).nbytes for frame in buffers)
    if total > limits.max_message_bytes:
        raise ProtocolError(f"{schema.type_name}: message of {total} bytes exceeds the "
                            f"limit of {limits.max_message_bytes}")
    return [message, *buffers]


def _check_topic(topic: object, longest: int) -> None:
    if type(topic) is not str or not topic.startswith("/") or len(topic) > longest:
        raise ProtocolError(f"topic: expected an absolute name like /mocap/pose of at most "
                            f"{longest} chars, got {describe(topic)}")


def _header_error(seq: object, stamp_ns: object, source: object, longest: int) -> ProtocolError:
    if type(seq) is not int or not 0 <= seq <= INT64_MAX:
        return ProtocolError(f"header.seq: expected an int in [0, 2**63), got {describe(seq)}")
    if type(stamp_ns) is not int or not INT64_MIN <= stamp_ns <= INT64_MAX:
        return ProtocolError(f"header.stamp_ns: expected an int64, got {describe(stamp_ns)}")
    return ProtocolError(f"header.source: expected a str of at most {longest} chars, got "
                         f"{describe(source)}")


def _encode_fields(schema: Schema, msg: Message, buffers: list[Frame],
                   limits: Limits) -> list[object]:
    """The payload values of ``msg``, field by field, appending big arrays to ``buffers``."""
    values: list[object] = []
    converted: list[object] = []
    dims: dict[str, tuple[int, str]] = {}
    for field, value in zip(schema.fields, schema.getter(msg), strict=True):
        kind = field.kind
        if kind is _STR:
            if type(value) is not str:
                raise ProtocolError(f"{field.label}: expected str, got {describe(value)}")
            if len(value) > limits.max_string_chars:
                raise _too_long(field.label, len(value), limits.max_string_chars)
        elif kind is _INT:
            if type(value) is not int and not isinstance(value, np.integer):
                raise ProtocolError(f"{field.label}: expected int, got {describe(value)}")
            value = int(value)
            if not INT64_MIN <= value <= INT64_MAX:
                raise ProtocolError(f"{field.label}: {value} is outside the int64 range")
        elif kind is _FLOAT:
            if type(value) is bool or not isinstance(value, int | float | np.floating):
                raise ProtocolError(f"{field.label}: expected float, got {describe(value)}")
            value = float(value)
        elif kind is _STRINGS:
            value = _check_strings(field, value, dims, limits)
        else:
            array = _as_array(field, value, dims, limits)
            converted.append(array)
            if array.nbytes >= ZERO_COPY_BYTES:
                buffers.append(array.data.cast("B").toreadonly())
                values.append((field.dtype.str, array.shape, len(buffers) - 1))
            else:
                values.append((field.dtype.str, array.shape, array.tobytes()))
            continue
        converted.append(value)
        values.append(value)
    if schema.check is not None:
        schema.check(schema.build(converted))
    return values


def _too_long(label: str, size: int, limit: int) -> ProtocolError:
    return ProtocolError(f"{label}: string of {size} chars exceeds the limit of {limit}")


def _bind(field: Field, symbol: str, size: int, dims: dict[str, tuple[int, str]],
          got: str) -> None:
    """Record that ``symbol`` is ``size`` in this message, or fail if it already differs."""
    bound = dims.setdefault(symbol, (size, field.label))
    if bound[0] != size:
        raise ProtocolError(
            f"{field.label}: expected {field.shape_text if field.kind is _ARRAY else symbol}"
            f" with {symbol}={bound[0]} (from {bound[1]}), got {got}"
        )


def _check_strings(field: Field, value: object, dims: dict[str, tuple[int, str]],
                   limits: Limits) -> tuple[str, ...]:
    if type(value) is not tuple:
        raise ProtocolError(f"{field.label}: expected a tuple of str, got {describe(value)}")
    if len(value) > limits.max_sequence_length:
        raise ProtocolError(
            f"{field.label}: {len(value)} entries exceed the limit of "
            f"{limits.max_sequence_length}"
        )
    for index, item in enumerate(value):
        if type(item) is not str:
            raise ProtocolError(f"{field.label}[{index}]: expected str, got {describe(item)}")
        if len(item) > limits.max_string_chars:
            raise _too_long(f"{field.label}[{index}]", len(item), limits.max_string_chars)
    _bind(field, field.symbol, len(value), dims, f"{len(value)} entries")
    return value


def _check_shape(field: Field, shape: tuple[int, ...], dims: dict[str, tuple[int, str]],
                 limits: Limits) -> int:
    """Check ``shape`` against the field's and return its element count."""
    if len(shape) != len(field.dims):
        raise ProtocolError(f"{field.label}: expected shape {field.shape_text}, got "
                            f"{shape_text(shape)}")
    count = 1
    for size, want in zip(shape, field.dims, strict=True):
        if type(size) is not int or not 0 <= size <= limits.max_array_elements:
            raise ProtocolError(
                f"{field.label}: dimension {describe(size)} of shape "
                f"{shape_text(shape)} is not an int in [0, {limits.max_array_elements}]"
            )
        if isinstance(want, int):
            if size != want:
                raise ProtocolError(f"{field.label}: expected shape {field.shape_text}, got "
                                    f"{shape_text(shape)}")
        else:
            _bind(field, want, size, dims, shape_text(shape))
        count *= size
    if count > limits.max_array_elements:
        raise ProtocolError(
            f"{field.label}: {count} elements exceed the limit of {limits.max_array_elements}"
        )
    return count


def _as_array(field: Field, value: object, dims: dict[str, tuple[int, str]],
              limits: Limits) -> np.ndarray:
    """``value`` as a C-contiguous array of the field's dtype and a valid shape."""
    dtype = field.dtype
    if type(value) is not np.ndarray or value.dtype != dtype or not value.flags.c_contiguous:
        try:
            array = np.asarray(value)
        except (TypeError, ValueError) as exc:
            raise ProtocolError(f"{field.label}: not an array ({exc})") from exc
        if array.dtype != dtype and not np.can_cast(array.dtype, dtype, "same_kind"):
            raise ProtocolError(
                f"{field.label}: expected dtype {dtype.name}, got {array.dtype.name}"
            )
        value = np.ascontiguousarray(array, dtype=dtype)
    _check_shape(field, value.shape, dims, limits)
    return value


# ----------------------------------------------------------------------------- decode


def decode(frames: Sequence[Frame], *, limits: Limits = DEFAULT_LIMITS) -> tuple[Header, Message]:
    """The header and message of ``frames = [message, *buffers]``.

    Raises
    ------
    ProtocolError
        For anything malformed: frame count or sizes, msgpack syntax, unknown type or
        schema version, a field's type, length, dtype or shape, extra or missing fields,
        unused buffers. The message names the type and field.
    """
    if _POSE_CODEC is not None and type(frames) is list and len(frames) == 1:
        frame = frames[0]
        if _frame_size(frame, 0) <= limits.max_message_bytes:
            pose = _POSE_CODEC.read_pose(frame, False, limits.max_string_chars,
                                         limits.max_array_elements)
            if pose is not None:
                return pose[1], pose[2]
    return decode_reference(frames, limits=limits)


def decode_reference(frames: Sequence[Frame], *,
                     limits: Limits = DEFAULT_LIMITS) -> tuple[Header, Message]:
    """`decode` in Python: the checked reference of the C `Pose` reader."""
    frames = _check_frames(frames, limits)
    decoders = decoders_for(limits)
    message = frames[0]
    size = _frame_size(message, 0)
    entry = decoders.types[_peek_type(message, False) or _read_type(message, size, decoders)]
    try:
        values = entry.message.decode(message)
    except msgspec.ValidationError as exc:
        raise frame_error(message, size, decoders, entry.schema, exc) from exc
    except (msgspec.DecodeError, RecursionError) as exc:
        raise undecodable(message, size, decoders, exc) from exc
    return _message(entry, values, frames[1:], limits)


def decode_bus(frames: Sequence[Frame], *,
               limits: Limits = DEFAULT_LIMITS) -> tuple[str, Header, Message]:
    """The topic, header and message of bus frames ``[bus frame, *buffers]``, as a SUB
    socket receives them (``bytes``, ``zmq.Frame``, memoryview or bytearray; none is
    copied). Equal to `split_topic` then `decode`, but the topic is read in the same pass.

    Raises
    ------
    ProtocolError
        As `split_topic` and `decode`.
    """
    if _POSE_CODEC is not None and type(frames) is list and len(frames) == 1:
        frame = frames[0]
        if _frame_size(frame, 0) <= limits.max_message_bytes:
            pose = _POSE_CODEC.read_pose(frame, True, limits.max_string_chars,
                                         limits.max_array_elements)
            if pose is not None:
                return pose  # type: ignore[no-any-return]
    return decode_bus_reference(frames, limits=limits)


def decode_bus_reference(frames: Sequence[Frame], *,
                         limits: Limits = DEFAULT_LIMITS) -> tuple[str, Header, Message]:
    """`decode_bus` in Python: the checked reference of the C `Pose` reader."""
    frames = _check_frames(frames, limits)
    message = frames[0]
    type_name = _peek_type(message, True)
    values = None
    if type_name is not None:
        entry = decoders_for(limits).types[type_name]
        try:
            values = entry.bus.decode(message)
        except (msgspec.ValidationError, msgspec.DecodeError, RecursionError):
            values = None
    if values is None or not values[0].startswith("/"):   # name what is wrong, where
        topic, plain = split_topic(message, limits=limits)
        header, msg = decode_reference([plain, *frames[1:]], limits=limits)
        return topic, header, msg
    header, msg = _message(entry, values[1:], frames[1:], limits)
    return values[0], header, msg


def decode_header(frame: Frame, *, limits: Limits = DEFAULT_LIMITS) -> Header:
    """The checked `Header` of a message frame: its first five elements (type and version
    must be known), for tools that route or count messages without decoding them.

    The payload is not decoded: a message whose payload is cut short or not msgpack still
    has its header read (so a malformed message can be reported by seq and source).

    Raises
    ------
    ProtocolError
        The frame is not a message frame, or names an unknown message type or version.
    """
    size = _frame_size(frame, 0)
    if size > limits.max_message_bytes:
        raise ProtocolError(f"message: frame exceeds the limit of {limits.max_message_bytes}")
    decoders = decoders_for(limits)
    try:
        envelope = decoders.envelope.decode(frame)
    except msgspec.ValidationError as exc:
        raise envelope_error(exc) from exc
    except (msgspec.DecodeError, RecursionError):
        return salvage_header(frame, size, decoders)
    entry = decoders.types.get(envelope[0])
    if entry is None or envelope[1] != entry.version:
        raise unknown_type(envelope[0], envelope[1])
    return Header(*envelope[:5])


_TYPE_NAMES = {name.encode(): name for name in SCHEMAS}


def _str_span(frame: Any, at: int) -> tuple[int, int] | None:
    """Where the bytes of the msgpack str at ``frame[at]`` are, ``(start, end)``; None if
    there is no whole str header there (its bytes may still be cut short)."""
    lead = frame[at] if len(frame) > at else -1
    if _FIXSTR <= lead < _FIXSTR + 32:
        start, size = at + 1, lead - _FIXSTR
    elif lead == _STR8 and len(frame) > at + 1:
        start, size = at + 2, frame[at + 1]
    elif lead == _STR16 and len(frame) > at + 2:
        start, size = at + 3, int.from_bytes(frame[at + 1:at + 3], "big")
    elif lead == _STR32 and len(frame) > at + 4:
        start, size = at + 5, int.from_bytes(frame[at + 1:at + 5], "big")
    else:
        return None
    return start, start + size


def _peek_type(frame: Any, bus: bool) -> str | None:
    """The known type name of a message (or bus) frame whose array header is the usual
    one byte, read from its first bytes; None otherwise (the decoders then tell)."""
    data = frame if type(frame) is bytes else memoryview(frame).cast("B")
    if data[:1] != (_BUS_ARRAY if bus else _MESSAGE_ARRAY):
        return None
    at = 1
    if bus:
        topic = _str_span(data, 1)
        if topic is None:
            return None
        at = topic[1]
    span = _str_span(data, at)
    return None if span is None else _TYPE_NAMES.get(bytes(data[span[0]:span[1]]))


def _read_type(message: Any, size: int, decoders: Decoders) -> str:
    """The type of a message frame whose type `_peek_type` could not read, or the error
    naming what is wrong with its header."""
    try:
        envelope = decoders.envelope.decode(message)
    except msgspec.ValidationError as exc:
        raise envelope_error(exc) from exc
    except (msgspec.DecodeError, RecursionError):
        return salvage_header(message, size, decoders).type   # or what is wrong with it
    entry = decoders.types.get(envelope[0])
    if entry is None or envelope[1] != entry.version:
        raise unknown_type(envelope[0], envelope[1])
    type_name: str = envelope[0]
    return type_name


def _message(entry: TypeDecoder, values: Sequence[Any], buffers: Sequence[Frame],
             limits: Limits) -> tuple[Header, Message]:
    """The header and message of a frame's checked values ``(type, version, seq,
    stamp_ns, source, payload)``."""
    header = Header(*values[:5])
    return header, _decode_fields(entry.schema, values[5], buffers, limits)


def _decode_fields(schema: Schema, wire: Sequence[Any], buffers: Sequence[Frame],
                   limits: Limits) -> Any:
    """The message from its msgspec-checked payload values, field by field, taking big
    arrays from ``buffers``."""
    values = list(wire)
    used = 0
    dims: dict[str, tuple[int, str]] = {}
    for position, field in schema.sized_fields:
        value = values[position]
        if field.kind is _STRINGS:
            _bind(field, field.symbol, len(value), dims, f"{len(value)} entries")
        else:
            values[position], taken = _array(field, value[1], value[2], dims, buffers, used,
                                             limits)
            used += taken
    if used != len(buffers):
        raise ProtocolError(
            f"{schema.type_name}: {len(buffers)} buffer frame(s) but {used} referenced by "
            f"fields"
        )
    msg = schema.build(values)
    if schema.check is not None:
        schema.check(msg)
    return msg


def _array(field: Field, shape: tuple[int, ...], data: bytes | int,
           dims: dict[str, tuple[int, str]], buffers: Sequence[Frame], used: int,
           limits: Limits) -> tuple[np.ndarray, int]:
    """The read-only array of one decoded field and how many buffer frames it took (0 or
    1); buffers are referenced in order, ``used`` is the index the next one must have."""
    for axis, symbol in field.symbol_axes:
        _bind(field, symbol, shape[axis], dims, shape_text(shape))
    count = math.prod(shape)
    if count > limits.max_array_elements:
        raise ProtocolError(
            f"{field.label}: {count} elements exceed the limit of {limits.max_array_elements}"
        )
    itemsize = field.dtype.itemsize
    if isinstance(data, bytes):
        if len(data) != count * itemsize:
            raise ProtocolError(
                f"{field.label}: shape {shape_text(shape)} of {field.dtype.name} needs "
                f"{count * itemsize} bytes, got {len(data)}"
            )
        return np.ndarray(shape, field.dtype, data), 0
    if data != used or data >= len(buffers):
        raise ProtocolError(
            f"{field.label}: buffer frame {data} is not the next unused one "
            f"({used} of {len(buffers)} sent)"
        )
    buffer = buffers[data]
    size = _frame_size(buffer, 1 + data)
    if size != count * itemsize:
        raise ProtocolError(
            f"{field.label}: shape {shape_text(shape)} of {field.dtype.name} needs "
            f"{count * itemsize} bytes, got {size}"
        )
    array: np.ndarray = np.ndarray(shape, field.dtype, buffer)
    array.flags.writeable = False
    return array, 1


# ------------------------------------------------------------------------ bus frames


def topic_prefix(topic: str) -> bytes:
    """The bytes every bus frame on ``topic`` starts with (what a SUB socket subscribes
    to, for exactly this topic). Raises `ProtocolError` if ``topic`` is not one."""
    _check_topic(topic, DEFAULT_LIMITS.max_string_chars)
    result: bytes = _BUS_ARRAY + _ENCODE(topic)
    return result


def join_topic(topic: str, message: Frame) -> bytes:
    """The bus frame of a message frame (from `encode` without topic, or a bag)."""
    view = memoryview(message)
    if view[:1] != _MESSAGE_ARRAY:
        raise ProtocolError(f"message (expected {ENVELOPE_TEXT}): not a msgpack array of "
                            f"6 elements")
    return b"".join((topic_prefix(topic), view[1:]))


def _topic_span(frame: bytes) -> tuple[int, int]:
    """Where the topic's UTF-8 bytes are in a bus frame, ``(start, end)``; any msgpack
    str spelling is read (fixstr, str8, str16, str32), as msgpack readers do."""
    span = _str_span(frame, 1) if frame[:1] == _BUS_ARRAY else None
    if span is None:
        raise ProtocolError(f"bus frame (expected [topic, {ENVELOPE_TEXT[1:]}): does not "
                            f"start with an array of 7 and a topic str")
    if span[1] > len(frame):
        raise ProtocolError("bus frame: cut short inside the topic")
    return span


def split_topic(frame: Frame, *, limits: Limits = DEFAULT_LIMITS) -> tuple[str, bytes]:
    """The topic of a bus frame and the message frame it carries (a copy).

    Raises
    ------
    ProtocolError
        The frame is over the size limit, does not start with ``[topic, ...`` or the
        topic is not an absolute name within the string limit (nothing after the topic
        is looked at).
    """
    if _frame_size(frame, 0) > limits.max_message_bytes:
        raise ProtocolError(f"bus frame: exceeds the limit of {limits.max_message_bytes}")
    data = frame if type(frame) is bytes else bytes(frame)
    start, end = _topic_span(data)
    try:
        topic = data[start:end].decode()
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"topic: not UTF-8 ({exc.reason})") from exc
    _check_topic(topic, limits.max_string_chars)
    return topic, _MESSAGE_ARRAY + data[end:]
