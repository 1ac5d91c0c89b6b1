"""msgspec types of the wire form, generated from `protocol.schema` for one `Limits`, and
msgspec's errors translated into `ProtocolError`\\ s that name the message field.

Per message type, one decoder reads a whole message (or bus) frame and checks in C what
msgspec can: the header, structure, Python types, string and sequence lengths, dtypes, fixed
dimensions and the byte size of fixed-shape arrays; the codec checks the rest (symbolic
dimensions, element counts, buffers, cross-field rules). Being typed all the way down, it
refuses a deeply nested frame at the first level that is wrong, so what it says does not
depend on how much Python stack the caller has left.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Annotated, Any, Literal, NamedTuple

import msgpack
import msgspec

from protocol.errors import Limits, ProtocolError, describe, shape_text
from protocol.schema import SCHEMAS, Header, Kind, Schema

__all__ = ["ENVELOPE_TEXT", "Decoders", "decoders_for", "envelope_error", "frame_error",
           "salvage_header", "undecodable", "unknown_type"]

INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
ENVELOPE_TEXT = "[type, version, seq, stamp_ns, source, payload]"
_HEADER_FIELDS = Header._fields
_KNOWN_TYPES = ", ".join(SCHEMAS)


class TypeDecoder(NamedTuple):
    """The decoders of one message type's message frame and bus frame."""

    schema: Schema
    version: int
    message: msgspec.msgpack.Decoder[Any]
    bus: msgspec.msgpack.Decoder[Any]


class Decoders:
    """The msgspec decoders for one `Limits`."""

    def __init__(self, limits: Limits) -> None:
        text: Any = Annotated[str, msgspec.Meta(max_length=limits.max_string_chars)]
        int64: Any = Annotated[int, msgspec.Meta(ge=INT64_MIN, le=INT64_MAX)]
        seq: Any = Annotated[int, msgspec.Meta(ge=0, le=INT64_MAX)]
        dim: Any = Annotated[int, msgspec.Meta(ge=0, le=limits.max_array_elements)]
        strings: Any = Annotated[tuple[text, ...],
                                 msgspec.Meta(max_length=limits.max_sequence_length)]
        self.header: Any = tuple[str, int, seq, int64, text]
        """The five header elements, for `msgspec.convert`."""
        envelope: Any = tuple[str, int, seq, int64, text, msgspec.Raw]
        self.envelope = msgspec.msgpack.Decoder(envelope)
        """A message frame of any type: the header checked, the payload kept as a view."""
        literal: Any = Literal
        fixed_tuple: Any = tuple
        self.types: dict[str, TypeDecoder] = {}
        for name, schema in SCHEMAS.items():
            header = (literal[name], literal[schema.version], seq, int64, text)
            payload = _wire_type(schema, text, int64, strings, dim)
            self.types[name] = TypeDecoder(
                schema, schema.version,
                msgspec.msgpack.Decoder(fixed_tuple[(*header, payload)]),
                msgspec.msgpack.Decoder(fixed_tuple[(text, *header, payload)]))


def _wire_type(schema: Schema, text: Any, int64: Any, strings: Any, dim: Any) -> Any:
    """The fixed-length msgpack array type that a payload must match (typed tuples decode
    faster than msgspec Structs and reject extra elements the same way)."""
    literal: Any = Literal
    fixed_tuple: Any = tuple
    fields: list[Any] = []
    for field in schema.fields:
        if field.kind is Kind.STR:
            fields.append(text)
        elif field.kind is Kind.INT:
            fields.append(int64)
        elif field.kind is Kind.FLOAT:
            fields.append(float)
        elif field.kind is Kind.STRINGS:
            fields.append(strings)
        else:
            shape = fixed_tuple[tuple(literal[d] if isinstance(d, int) else dim
                                      for d in field.dims)]
            size = field.fixed_bytes
            data: Any = (bytes | int if size is None else
                         Annotated[bytes, msgspec.Meta(min_length=size, max_length=size)])
            fields.append(fixed_tuple[literal[field.dtype.str], shape, data])
    return fixed_tuple[tuple(fields)]


_DECODERS: dict[Limits, Decoders] = {}


def decoders_for(limits: Limits) -> Decoders:
    """The decoders of ``limits``, made once per distinct `Limits`."""
    decoders = _DECODERS.get(limits)
    if decoders is None:
        decoders = _DECODERS[limits] = Decoders(limits)
    return decoders


_AT = re.compile(r"^(.*?)(?: - at `\$((?:\[\d+\])*)`)?$", re.DOTALL)


def _split(exc: msgspec.ValidationError) -> tuple[str, list[int]]:
    """msgspec's message without its ``- at `$[i][j]``` suffix, and the path."""
    match = _AT.match(str(exc))
    text, path = (match.group(1), match.group(2) or "") if match else (str(exc), "")
    text = text[:1].lower() + text[1:]
    return text, [int(i) for i in re.findall(r"\d+", path)]


_PEEK_BYTES = 65536
"""Frames up to this size are decoded again to show a rejected value; a bigger one could
hold millions of elements, so its errors give msgspec's text alone."""

_NOT_SHOWN = object()


def _peek(frame: Any, size: int, path: Sequence[int]) -> object:
    """The raw value at ``path`` in a frame of ``size`` bytes, for an error message (None
    if unreachable, `_NOT_SHOWN` if the frame is too big to decode again)."""
    if size > _PEEK_BYTES:
        return _NOT_SHOWN
    try:
        value: Any = msgspec.msgpack.decode(frame)
        for index in path:
            value = value[index]
    except (msgspec.DecodeError, RecursionError, IndexError, KeyError, TypeError):
        return None
    return value


def envelope_error(exc: msgspec.ValidationError) -> ProtocolError:
    """The error for a message frame whose header elements msgspec rejected."""
    text, path = _split(exc)
    if path and path[0] < len(_HEADER_FIELDS):
        return ProtocolError(f"header.{_HEADER_FIELDS[path[0]]}: {text}")
    return ProtocolError(f"message (expected {ENVELOPE_TEXT}): {text}")


def unknown_type(type_name: str, version: int) -> ProtocolError:
    """The error for a type name or schema version this build does not speak."""
    known = SCHEMAS.get(type_name)
    if known is None:
        return ProtocolError(f"header.type: unknown message type {type_name!r} "
                             f"(known: {_KNOWN_TYPES})")
    return ProtocolError(f"header.version: unknown schema version {version} of "
                         f"{type_name} (this build speaks version {known.version})")


def salvage_header(frame: Any, size: int, decoders: Decoders) -> Header:
    """The checked header of a message frame of ``size`` bytes whose payload is not (whole)
    msgpack: its first five elements, read one by one."""
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=max(1, size))
    try:
        unpacker.feed(frame)
        length = unpacker.read_array_header()
        values = [unpacker.unpack() for _ in range(min(length, len(_HEADER_FIELDS)))]
    except (msgpack.UnpackException, ValueError, TypeError) as exc:
        raise ProtocolError(f"message: not valid msgpack ({type(exc).__name__})") from exc
    if length != len(_HEADER_FIELDS) + 1:
        raise ProtocolError(f"message (expected {ENVELOPE_TEXT}): expected `array` of "
                            f"length {len(_HEADER_FIELDS) + 1}, got {length}")
    try:
        header = msgspec.convert(values, decoders.header)
    except msgspec.ValidationError as exc:
        raise envelope_error(exc) from exc
    entry = decoders.types.get(header[0])
    if entry is None or header[1] != entry.version:
        raise unknown_type(header[0], header[1])
    return Header(*header)


def undecodable(frame: Any, size: int, decoders: Decoders, exc: Exception) -> ProtocolError:
    """The error for a message frame that is not msgpack (or nests deeper than msgspec
    recurses), naming its type if the header part is whole."""
    reason = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)
    try:
        header = salvage_header(frame, size, decoders)
    except ProtocolError:
        return ProtocolError(f"message: not valid msgpack ({reason})")
    return ProtocolError(f"{header.type} payload: not valid msgpack ({reason})")


def frame_error(frame: Any, size: int, decoders: Decoders, schema: Schema,
                exc: msgspec.ValidationError) -> ProtocolError:
    """The error for a message frame of ``size`` bytes whose `TypeDecoder.message`
    rejected it: the header element or the payload field, with the offending value."""
    text, path = _split(exc)
    if path and path[0] < len(_HEADER_FIELDS):
        salvage_header(frame, size, decoders)       # raises what is wrong with the header
    if not path or path[0] < len(_HEADER_FIELDS):
        return envelope_error(exc)
    return _payload_error(schema, frame, size, text, path[1:])


def _payload_error(schema: Schema, frame: Any, size: int, text: str,
                   path: list[int]) -> ProtocolError:
    """A ProtocolError naming the field at ``path`` in the payload that msgspec rejected."""
    type_name = schema.type_name
    if not path:
        return ProtocolError(f"{type_name}: expected an array of {len(schema.fields)} fields "
                             f"({', '.join(schema.names)}): {text}")
    field = schema.fields[path[0]]
    rest = path[1:]
    if field.kind is Kind.ARRAY and rest:
        part = ("dtype", "shape", "data")[rest[0]] if rest[0] < 3 else ""
        got = _peek(frame, size, [len(_HEADER_FIELDS), *path[:2]])
        if got is _NOT_SHOWN:
            return ProtocolError(f"{field.label}: {part or 'entry'}: {text}")
        if part == "dtype":
            return ProtocolError(f"{field.label}: expected dtype {field.dtype.str!r} "
                                 f"({field.dtype.name}), got {describe(got)}")
        if part == "shape":
            shown = shape_text(got) if isinstance(got, list) else describe(got)
            return ProtocolError(f"{field.label}: expected shape {field.shape_text}, got "
                                 f"{shown} ({text})")
        if part == "data" and field.fixed_bytes is not None:
            if isinstance(got, bytes):
                return ProtocolError(
                    f"{field.label}: shape {field.shape_text} of {field.dtype.name} needs "
                    f"{field.fixed_bytes} bytes, got {len(got)}")
            return ProtocolError(f"{field.label}: data must be bin of {field.fixed_bytes} "
                                 f"bytes (a fixed-shape array travels inline), got "
                                 f"{describe(got)}")
        if part == "data":
            return ProtocolError(f"{field.label}: data must be bin or a buffer index ({text})")
    if field.kind is Kind.STRINGS and rest:
        return ProtocolError(f"{field.label}[{rest[0]}]: {text}")
    return ProtocolError(f"{field.label}: {text}")
