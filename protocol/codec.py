"""The wire codec: typed messages to msgpack frames and back, checking everything decoded.

A message travels as ``[header, payload, *buffers]`` (the bus adds the topic frame in
front):

- ``header``: a msgpack array ``[type, version, seq, stamp_ns, source]`` (see `Header`).
- ``payload``: a msgpack array with one entry per dataclass field of the message, in
  declaration order. ``str`` and ``int`` fields are msgpack str and int (int64 range),
  ``float`` fields msgpack float64, ``tuple[str, ...]`` fields msgpack arrays of str, and
  numpy array fields ``[dtype, shape, data]``: ``dtype`` a numpy type string
  (little-endian, e.g. ``"<f8"``), ``shape`` an array of ints and ``data`` either the
  C-order bytes (a msgpack bin) or, for arrays of at least `ZERO_COPY_BYTES`, the index
  ``i`` of a separate frame ``buffers[i]`` that carries the bytes without a copy.

Every array field has a fixed dtype and a shape with fixed or symbolic dimensions (``J``
joints, ``N`` queries, ...; see `ARRAY_FIELDS`); a symbol must take the same value in every
field of one message (``Skeleton.joint_names`` has ``J`` entries, ``Skeleton.offsets`` is
``(J, 3)``). `encode` converts arrays to the field's dtype where that is a safe cast and
checks the shapes, so a bad message fails at the sender. `decode` trusts nothing: frame
count and sizes, header, msgpack structure, Python types, string and sequence lengths,
dtypes, shapes, element counts, buffer sizes, extra or missing fields and the few
cross-field rules (indices of a skeleton, the dimension of a kNN query); anything wrong
raises `ProtocolError` naming the message type and field, e.g. ``Pose.rotations:
expected shape (J, 4), got (31, 3)``. There is no pickle anywhere.

Speed: the structure, types, lengths, dtypes and fixed dimensions are checked in C by
msgspec decoders generated from the message classes (fixed-length typed tuples, so extra
or missing elements are errors; one set per `Limits`); Python then checks symbols,
element counts and sizes and wraps the bytes with ``np.ndarray`` (no copy). Float fields
accept msgpack ints. Encoding has a fast path for the common messages and a
field-by-field reference path (conversions, precise errors) that produces the same bytes.

Decoded arrays are **read-only views** of the received buffers (no copy; ``np.array(x)``
gives a writable copy). Strings are ``str``; ``tuple[str, ...]`` fields are tuples.
"""

from __future__ import annotations

import dataclasses
import math
import operator
import re
from collections.abc import Callable, Sequence
from typing import Annotated, Any, Literal, NamedTuple

import msgspec
import numpy as np

from protocol.messages import (
    FEATURE_SETS,
    MESSAGE_TYPES,
    SEMANTIC_JOINTS,
    KnnRequest,
    Message,
    Skeleton,
)

__all__ = [
    "ARRAY_FIELDS",
    "DEFAULT_LIMITS",
    "SEQUENCE_FIELDS",
    "ZERO_COPY_BYTES",
    "Frame",
    "Header",
    "Limits",
    "ProtocolError",
    "decode",
    "decode_header",
    "encode",
]

Frame = bytes | bytearray | memoryview
"""One frame as `encode` returns it and `decode` accepts it (anything with the buffer
protocol, such as a ``zmq.Frame``, is accepted by `decode` too)."""

ZERO_COPY_BYTES = 65536
"""Arrays of at least this many bytes travel in their own frame, as a view of the array."""

_INT64_MIN = -(2**63)
_INT64_MAX = 2**63 - 1


class ProtocolError(ValueError):
    """A frame or message that does not follow the wire format; the text names the field."""


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class Limits:
    """Size limits that `decode` enforces (and `encode` too, so a sender fails first)."""

    max_message_bytes: int = 64 * 2**20    # all frames of one message together, bytes
    max_frames: int = 16                   # header, payload and zero-copy buffers
    max_string_chars: int = 4096           # any one str field or sequence entry
    max_sequence_length: int = 65536       # entries of a tuple[str, ...] field
    max_array_elements: int = 2**24        # elements of any one array field

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if type(value) is not int or value < 1:
                raise ValueError(f"`{field.name}` must be an int >= 1, got {value!r}")
        if self.max_frames < 2:
            raise ValueError(f"`max_frames` must be >= 2, got {self.max_frames}")


DEFAULT_LIMITS = Limits()


class Header(NamedTuple):
    """The envelope of every message (the first frame after the topic).

    ``stamp_ns`` is the sender's wall-clock time (``time.time_ns()``) at publication;
    ``seq`` counts the sender's messages on one topic from 0, so gaps reveal drops;
    ``source`` is the sending node's fully qualified name.
    """

    type: str
    version: int
    seq: int
    stamp_ns: int
    source: str


ARRAY_FIELDS: dict[tuple[str, str], tuple[str, tuple[int | str, ...]]] = {
    ("Skeleton", "parents"): ("<i4", ("J",)),
    ("Skeleton", "offsets"): ("<f8", ("J", 3)),
    ("Skeleton", "rest_rotations"): ("<f8", ("J", 4)),
    ("Skeleton", "semantic"): ("<i4", (len(SEMANTIC_JOINTS),)),
    ("Pose", "root_position"): ("<f8", (3,)),
    ("Pose", "rotations"): ("<f8", ("J", 4)),
    ("Features", "com"): ("<f8", (3,)),
    ("Features", "torques"): ("<f8", (len(SEMANTIC_JOINTS), 3)),
    ("Features", "positions"): ("<f8", (len(SEMANTIC_JOINTS), 3)),
    ("Features", "rotations"): ("<f8", (len(SEMANTIC_JOINTS), 3)),
    ("Features", "contact_force"): ("<f8", (3,)),
    ("Features", "residual"): ("<f8", (6,)),
    ("KnnRequest", "queries"): ("<f4", ("N", "D")),
    ("KnnReply", "distances"): ("<f4", ("N", "k")),
    ("KnnReply", "rows"): ("<i8", ("N", "k")),
    ("Match", "scores"): ("<f4", ("M",)),
    ("Match", "spans"): ("<i4", ("M", 2)),
}
"""``(type, field) -> (dtype, shape)`` of every array field; str dimensions are symbols
that must agree across the fields of one message."""

SEQUENCE_FIELDS: dict[tuple[str, str], str] = {
    ("Skeleton", "joint_names"): "J",
    ("Match", "motions"): "M",
    ("Match", "labels"): "M",
}
"""``(type, field) -> symbol`` of the length of every ``tuple[str, ...]`` field."""

def _shape_text(dims: Sequence[object]) -> str:
    inner = ", ".join(str(d) for d in dims)
    return f"({inner},)" if len(dims) == 1 else f"({inner})"


def _describe(value: object) -> str:
    """A short description of an unexpected value for an error message."""
    text = repr(value)
    if len(text) > 40:
        text = text[:37] + "..."
    return f"{type(value).__name__} {text}"


_ENCODE = msgspec.msgpack.Encoder().encode

_STR, _INT, _FLOAT, _STRS, _ARRAY = range(5)
_KINDS = {"str": _STR, "int": _INT, "float": _FLOAT, "tuple[str, ...]": _STRS, "np.ndarray": _ARRAY}


class _Field:
    """What the codec knows about one field of one message type."""

    __slots__ = ("dims", "dtype", "itemsize", "kind", "label", "name", "shape_text", "shared",
                 "symbol", "symbol_axes")

    def __init__(self, type_name: str, field: dataclasses.Field[Any]) -> None:
        self.name = field.name
        self.label = f"{type_name}.{field.name}"
        annotation = field.type if isinstance(field.type, str) else field.type.__name__
        kind = _KINDS.get(annotation)
        if kind is None:
            raise TypeError(f"{self.label}: the codec has no wire form for {annotation!r}")
        self.kind = kind
        self.symbol = SEQUENCE_FIELDS.get((type_name, field.name), "")
        if kind == _STRS and not self.symbol:
            raise TypeError(f"{self.label}: no length symbol in SEQUENCE_FIELDS")
        self.dims: tuple[int | str, ...] = ()
        self.dtype = np.dtype("<u1")
        if kind == _ARRAY:
            spec = ARRAY_FIELDS.get((type_name, field.name))
            if spec is None:
                raise TypeError(f"{self.label}: no dtype and shape in ARRAY_FIELDS")
            self.dtype, self.dims = np.dtype(spec[0]), spec[1]
        self.itemsize = self.dtype.itemsize
        self.shape_text = _shape_text(self.dims)
        self.symbol_axes = tuple((axis, d) for axis, d in enumerate(self.dims)
                                 if isinstance(d, str))
        self.shared = False     # set by _Schema: a symbol of this field is in another field

    def symbols(self) -> set[str]:
        """The dimension symbols this field binds."""
        return {self.symbol} if self.symbol else {d for _, d in self.symbol_axes}


class _Schema:
    """Per message class: its fields in wire order and its cross-field check."""

    __slots__ = ("check", "cls", "fast", "fields", "getter", "names", "post", "post_init",
                 "setters")

    def __init__(self, cls: type[Message]) -> None:
        self.cls = cls
        self.fields = tuple(_Field(cls.TYPE, f) for f in dataclasses.fields(cls))
        for field in self.fields:
            others = set().union(*(f.symbols() for f in self.fields if f is not field))
            field.shared = bool(field.symbols() & others)
        self.post = tuple((i, f) for i, f in enumerate(self.fields) if f.kind in (_ARRAY, _STRS))
        self.names = tuple(f.name for f in self.fields)
        self.getter = operator.attrgetter(*self.names)
        self.setters = tuple(getattr(cls, name).__set__ for name in self.names)
        self.post_init: Callable[[Any], None] | None = getattr(cls, "__post_init__", None)
        self.check: Callable[[Any], None] | None = _CHECKS.get(cls)
        self.fast = _FastPlan.of(self)

    def build(self, values: Sequence[object]) -> Any:
        """A message from checked field values, without the keyword-argument overhead of
        ``cls(**kwargs)`` (``__post_init__`` still runs if the class has one)."""
        msg = object.__new__(self.cls)
        for setter, value in zip(self.setters, values, strict=True):
            setter(msg, value)
        if self.post_init is not None:
            self.post_init(msg)
        return msg


_PYTHON_TYPES: dict[int, type[Any]] = {_STR: str, _INT: int, _FLOAT: float, _STRS: tuple,
                                       _ARRAY: np.ndarray}


class _FastArray(NamedTuple):
    position: int                      # of the field in the payload
    code: str
    dtype: np.dtype[Any]
    fixed: tuple[int, ...] | None     # the whole shape, when every dimension is fixed
    trailing: tuple[int, ...]          # otherwise the fixed dimensions after the symbol
    rank: int
    elements: int                      # of the whole array if fixed, else of one row


class _FastPlan:
    """`encode`'s checks folded into a few C-level comparisons, for the common, simple
    messages (Pose, Features, Status): no str sequences, no cross-field check, arrays
    either fixed or with one leading dimension that no other field shares.

    `_FastPlan.encode` returns None for anything unusual (a list instead of an array,
    another dtype, a big array); `encode` then runs the field-by-field reference path,
    which converts or raises the precise error. The unit tests hold the two paths to the
    same bytes.
    """

    __slots__ = ("arrays", "int_index", "python_types", "str_index")

    def __init__(self, schema: _Schema) -> None:
        fields = schema.fields
        self.python_types = tuple(_PYTHON_TYPES[f.kind] for f in fields)
        self.str_index = tuple(i for i, f in enumerate(fields) if f.kind == _STR)
        self.int_index = tuple(i for i, f in enumerate(fields) if f.kind == _INT)
        arrays = []
        for index, field in enumerate(fields):
            if field.kind != _ARRAY:
                continue
            dims = field.dims
            fixed = tuple(d for d in dims if isinstance(d, int))
            whole = len(fixed) == len(dims)
            elements = int(np.prod(fixed)) if fixed else 1
            arrays.append(_FastArray(
                index, field.dtype.str, field.dtype, fixed if whole else None,
                () if whole else fixed, len(dims), elements))
        self.arrays = tuple(arrays)

    @classmethod
    def of(cls, schema: _Schema) -> _FastPlan | None:
        """The plan for ``schema``, or None when it needs the reference path."""
        if schema.check is not None or schema.post_init is not None:
            return None
        symbols: list[str] = []
        for field in schema.fields:
            if field.kind == _STRS:
                return None
            if field.kind == _ARRAY:
                names = [d for d in field.dims if isinstance(d, str)]
                if len(names) > 1 or (names and field.dims[0] != names[0]):
                    return None
                symbols += names
        if len(symbols) != len(set(symbols)):
            return None
        return cls(schema)

    def encode(self, values: tuple[Any, ...], limits: Limits) -> list[Any] | None:
        """The payload values of a message's field ``values``, or None (see the class)."""
        if tuple(map(type, values)) != self.python_types:
            return None
        longest = limits.max_string_chars
        for i in self.str_index:
            if len(values[i]) > longest:
                return None
        for i in self.int_index:
            if not _INT64_MIN <= values[i] <= _INT64_MAX:
                return None
        out = list(values)
        most = limits.max_array_elements
        for index, code, dtype, fixed, trailing, rank, elements in self.arrays:
            array = values[index]
            shape = array.shape
            if array.dtype != dtype or array.nbytes >= ZERO_COPY_BYTES:
                return None
            if fixed is not None:
                if shape != fixed or elements > most:
                    return None
            elif len(shape) != rank or shape[1:] != trailing or shape[0] * elements > most:
                return None
            out[index] = (code, shape, array.tobytes())
        return out


def _check_skeleton(msg: Skeleton) -> None:
    count = len(msg.joint_names)
    if count == 0:
        raise ProtocolError("Skeleton.joint_names: a skeleton needs at least one joint")
    parents = msg.parents
    if parents[0] != -1:
        raise ProtocolError(f"Skeleton.parents: the root's parent must be -1, got {parents[0]}")
    bad = np.flatnonzero((parents[1:] < 0) | (parents[1:] >= np.arange(1, count)))
    if bad.size:
        joint = int(bad[0]) + 1
        raise ProtocolError(
            f"Skeleton.parents: joint {joint} has parent {parents[joint]}, "
            f"expected an index in [0, {joint})"
        )
    bad = np.flatnonzero((msg.semantic < 0) | (msg.semantic >= count))
    if bad.size:
        raise ProtocolError(
            f"Skeleton.semantic: {SEMANTIC_JOINTS[int(bad[0])]} -> {msg.semantic[bad[0]]}, "
            f"expected a joint index in [0, {count})"
        )


def _check_knn_request(msg: KnnRequest) -> None:
    size = FEATURE_SETS.get(msg.feature_set)
    if size is None:
        raise ProtocolError(
            f"KnnRequest.feature_set: unknown feature set {msg.feature_set!r}; "
            f"known: {', '.join(FEATURE_SETS)}"
        )
    if msg.queries.shape[1] != size:
        raise ProtocolError(
            f"KnnRequest.queries: expected shape (N, {size}) for {msg.feature_set}, "
            f"got {msg.queries.shape}"
        )
    if msg.k < 1:
        raise ProtocolError(f"KnnRequest.k: must be >= 1, got {msg.k}")


_CHECKS: dict[type[Any], Callable[[Any], None]] = {
    Skeleton: _check_skeleton,
    KnnRequest: _check_knn_request,
}
_SCHEMAS: dict[str, _Schema] = {name: _Schema(cls) for name, cls in MESSAGE_TYPES.items()}
_SCHEMAS_BY_CLASS: dict[type[Any], _Schema] = {s.cls: s for s in _SCHEMAS.values()}
_SCHEMAS_BY_KEY: dict[tuple[object, ...], _Schema] = {
    (s.cls.TYPE, s.cls.VERSION): s for s in _SCHEMAS.values()
}
_KNOWN_TYPES = ", ".join(_SCHEMAS)


def _frame_size(frame: object, index: int) -> int:
    if type(frame) is bytes:
        return len(frame)
    try:
        return memoryview(frame).nbytes  # type: ignore[arg-type]
    except TypeError as exc:
        raise ProtocolError(f"frame {index}: expected a bytes-like object, got "
                            f"{type(frame).__name__}") from exc


# ----------------------------------------------------------------------------- encode


def encode(
    msg: Message, *, seq: int, stamp_ns: int, source: str, limits: Limits = DEFAULT_LIMITS
) -> list[Frame]:
    """The frames ``[header, payload, *buffers]`` of ``msg``.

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
    limits : Limits
        Checked here as `decode` will check them.

    Returns
    -------
    list of bytes or memoryview
        ``bytes`` for the header and payload; arrays of at least `ZERO_COPY_BYTES` are
        extra frames that are read-only memoryviews of the array's buffer (send them with
        ``copy=False``, or ``bytes()`` them to keep them).

    Raises
    ------
    ProtocolError
        ``msg`` is not a message, or a field has the wrong type, dtype, shape or size.
    """
    schema = _SCHEMAS_BY_CLASS.get(type(msg))
    if schema is None:
        raise ProtocolError(f"cannot encode {type(msg).__name__}: not a message type "
                            f"(known: {_KNOWN_TYPES})")
    cls = schema.cls
    if type(seq) is not int or not 0 <= seq <= _INT64_MAX:
        raise ProtocolError(f"header.seq: expected an int in [0, 2**63), got {_describe(seq)}")
    if type(stamp_ns) is not int or not _INT64_MIN <= stamp_ns <= _INT64_MAX:
        raise ProtocolError(f"header.stamp_ns: expected an int64, got {_describe(stamp_ns)}")
    if type(source) is not str or len(source) > limits.max_string_chars:
        raise ProtocolError(
            f"header.source: expected a str of at most {limits.max_string_chars} chars, "
            f"got {_describe(source)}"
        )
    header: bytes = _ENCODE((cls.TYPE, cls.VERSION, seq, stamp_ns, source))
    fast = schema.fast
    wire = None if fast is None else fast.encode(schema.getter(msg), limits)
    frames: list[Frame] = []
    if wire is None:
        wire = _encode_fields(schema, msg, frames, limits)
    payload: bytes = _ENCODE(wire)
    total = len(header) + len(payload)
    for frame in frames:
        total += memoryview(frame).nbytes
    if total > limits.max_message_bytes:
        raise ProtocolError(
            f"{cls.TYPE}: message of {total} bytes exceeds the limit of "
            f"{limits.max_message_bytes}"
        )
    return [header, payload, *frames]


def _encode_fields(schema: _Schema, msg: Message, frames: list[Frame],
                   limits: Limits) -> list[object]:
    """The reference path of `encode`: the payload values, field by field, appending
    big arrays to ``frames``."""
    values: list[object] = []
    converted: list[object] = []
    dims: dict[str, tuple[int, str]] = {}
    for field, value in zip(schema.fields, schema.getter(msg), strict=True):
        kind = field.kind
        if kind == _STR:
            if type(value) is not str:
                raise ProtocolError(f"{field.label}: expected str, got {_describe(value)}")
            if len(value) > limits.max_string_chars:
                raise _too_long(field.label, len(value), limits.max_string_chars)
        elif kind == _INT:
            if type(value) is not int and not isinstance(value, np.integer):
                raise ProtocolError(f"{field.label}: expected int, got {_describe(value)}")
            value = int(value)
            if not _INT64_MIN <= value <= _INT64_MAX:
                raise ProtocolError(f"{field.label}: {value} is outside the int64 range")
        elif kind == _FLOAT:
            if type(value) is bool or not isinstance(value, int | float | np.floating):
                raise ProtocolError(f"{field.label}: expected float, got {_describe(value)}")
            value = float(value)
        elif kind == _STRS:
            value = _check_strings(field, value, dims, limits)
        else:
            array = _as_array(field, value, dims, limits)
            converted.append(array)
            if array.nbytes >= ZERO_COPY_BYTES:
                frames.append(array.data.cast("B").toreadonly())
                values.append((field.dtype.str, array.shape, len(frames) - 1))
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


def _bind(field: _Field, symbol: str, size: int, dims: dict[str, tuple[int, str]],
          got: str) -> None:
    """Record that ``symbol`` is ``size`` in this message, or fail if it already differs."""
    bound = dims.setdefault(symbol, (size, field.label))
    if bound[0] != size:
        raise ProtocolError(
            f"{field.label}: expected {field.shape_text if field.kind == _ARRAY else symbol}"
            f" with {symbol}={bound[0]} (from {bound[1]}), got {got}"
        )


def _check_strings(field: _Field, value: object, dims: dict[str, tuple[int, str]],
                   limits: Limits) -> tuple[str, ...]:
    if type(value) is not tuple:
        raise ProtocolError(f"{field.label}: expected a tuple of str, got {_describe(value)}")
    if len(value) > limits.max_sequence_length:
        raise ProtocolError(
            f"{field.label}: {len(value)} entries exceed the limit of "
            f"{limits.max_sequence_length}"
        )
    for index, item in enumerate(value):
        if type(item) is not str:
            raise ProtocolError(f"{field.label}[{index}]: expected str, got {_describe(item)}")
        if len(item) > limits.max_string_chars:
            raise _too_long(f"{field.label}[{index}]", len(item), limits.max_string_chars)
    _bind(field, field.symbol, len(value), dims, f"{len(value)} entries")
    return value


def _check_shape(field: _Field, shape: tuple[int, ...], dims: dict[str, tuple[int, str]],
                 limits: Limits) -> int:
    """Check ``shape`` against the field's and return its element count."""
    if len(shape) != len(field.dims):
        raise ProtocolError(f"{field.label}: expected shape {field.shape_text}, got "
                            f"{_shape_text(shape)}")
    count = 1
    for size, want in zip(shape, field.dims, strict=True):
        if type(size) is not int or not 0 <= size <= limits.max_array_elements:
            raise ProtocolError(
                f"{field.label}: dimension {_describe(size)} of shape "
                f"{_shape_text(shape)} is not an int in [0, {limits.max_array_elements}]"
            )
        if isinstance(want, int):
            if size != want:
                raise ProtocolError(f"{field.label}: expected shape {field.shape_text}, got "
                                    f"{_shape_text(shape)}")
        else:
            _bind(field, want, size, dims, _shape_text(shape))
        count *= size
    if count > limits.max_array_elements:
        raise ProtocolError(
            f"{field.label}: {count} elements exceed the limit of {limits.max_array_elements}"
        )
    return count


def _as_array(field: _Field, value: object, dims: dict[str, tuple[int, str]],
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


# ----------------------------------------------------------------------------- decode


class _Decoders:
    """msgspec decoders for one `Limits`: they check the wire types, lengths and ranges
    in C; `decode` checks the rest (symbols, element counts, sizes, buffers) itself."""

    def __init__(self, limits: Limits) -> None:
        text: Any = Annotated[str, msgspec.Meta(max_length=limits.max_string_chars)]
        int64: Any = Annotated[int, msgspec.Meta(ge=_INT64_MIN, le=_INT64_MAX)]
        seq: Any = Annotated[int, msgspec.Meta(ge=0, le=_INT64_MAX)]
        dim: Any = Annotated[int, msgspec.Meta(ge=0, le=limits.max_array_elements)]
        strings: Any = Annotated[tuple[text, ...],
                                 msgspec.Meta(max_length=limits.max_sequence_length)]
        header: Any = tuple[str, int, seq, int64, text]
        self.header = msgspec.msgpack.Decoder(header)
        self.payloads = {
            name: msgspec.msgpack.Decoder(_wire_type(schema, text, int64, strings, dim))
            for name, schema in _SCHEMAS.items()
        }


def _wire_type(schema: _Schema, text: Any, int64: Any, strings: Any, dim: Any) -> Any:
    """The fixed-length msgpack array type that a payload must match (typed tuples decode
    faster than msgspec Structs and reject extra elements the same way)."""
    literal: Any = Literal
    fixed_tuple: Any = tuple
    fields: list[Any] = []
    for field in schema.fields:
        if field.kind == _STR:
            fields.append(text)
        elif field.kind == _INT:
            fields.append(int64)
        elif field.kind == _FLOAT:
            fields.append(float)
        elif field.kind == _STRS:
            fields.append(strings)
        else:
            shape = fixed_tuple[tuple(literal[d] if isinstance(d, int) else dim
                                      for d in field.dims)]
            fields.append(fixed_tuple[literal[field.dtype.str], shape, bytes | int])
    return fixed_tuple[tuple(fields)]


_DECODERS: dict[Limits, _Decoders] = {}


def _decoders(limits: Limits) -> _Decoders:
    decoders = _DECODERS.get(limits)
    if decoders is None:
        decoders = _DECODERS[limits] = _Decoders(limits)
    return decoders


_DEFAULT_DECODERS = _decoders(DEFAULT_LIMITS)
_prod = math.prod
_ndarray = np.ndarray
_AT = re.compile(r"^(.*?)(?: - at `\$((?:\[\d+\])*)`)?$", re.DOTALL)


def _split(exc: msgspec.ValidationError) -> tuple[str, list[int]]:
    """msgspec's message without its ``- at `$[i][j]``` suffix, and the path."""
    match = _AT.match(str(exc))
    text, path = (match.group(1), match.group(2) or "") if match else (str(exc), "")
    text = text[:1].lower() + text[1:]
    return text, [int(i) for i in re.findall(r"\d+", path)]


def _peek(frame: Frame, path: Sequence[int]) -> object:
    """The raw value at ``path`` in a payload, for an error message (None if unreachable)."""
    try:
        value: Any = msgspec.msgpack.decode(frame)
        for index in path:
            value = value[index]
    except (msgspec.DecodeError, IndexError, KeyError, TypeError):
        return None
    return value


_HEADER_FIELDS = Header._fields


def _decode_header(frame: Frame, decoders: _Decoders) -> Header:
    try:
        value = decoders.header.decode(frame)
    except msgspec.ValidationError as exc:
        text, path = _split(exc)
        where = f"header.{_HEADER_FIELDS[path[0]]}" if path else (
            "header (expected [type, version, seq, stamp_ns, source])")
        raise ProtocolError(f"{where}: {text}") from exc
    except msgspec.DecodeError as exc:
        raise ProtocolError(f"header: not valid msgpack ({exc})") from exc
    schema = _SCHEMAS_BY_KEY.get(value[:2])
    if schema is None:
        type_name, version = value[0], value[1]
        known = _SCHEMAS.get(type_name)
        if known is None:
            raise ProtocolError(f"header.type: unknown message type {type_name!r} "
                                f"(known: {_KNOWN_TYPES})")
        raise ProtocolError(f"header.version: unknown schema version {version} of "
                            f"{type_name} (this build speaks version {known.cls.VERSION})")
    return _new_header(Header, value)


_new_header = tuple.__new__


def decode_header(frame: Frame, *, limits: Limits = DEFAULT_LIMITS) -> Header:
    """The checked `Header` of a header frame (type and version must be known).

    Raises
    ------
    ProtocolError
        The frame is not a header, or names an unknown message type or schema version.
    """
    if _frame_size(frame, 0) > limits.max_message_bytes:
        raise ProtocolError(f"header: frame exceeds the limit of {limits.max_message_bytes}")
    return _decode_header(frame, _decoders(limits))


def decode(frames: Sequence[Frame], *, limits: Limits = DEFAULT_LIMITS) -> tuple[Header, Message]:
    """The header and message of ``frames = [header, payload, *buffers]``.

    Arrays in the message are read-only views of the frames (see the module docstring).

    Raises
    ------
    ProtocolError
        For anything malformed: frame count or sizes, msgpack syntax, unknown type or
        schema version, a field's type, length, dtype or shape, extra or missing fields,
        unused buffers. The message names the type and field.
    """
    if not isinstance(frames, list | tuple):
        raise ProtocolError(f"expected a list of frames, got {type(frames).__name__}")
    count = len(frames)
    if not 2 <= count <= limits.max_frames:
        raise ProtocolError(
            f"message has {count} frame(s), expected a header, a payload and at most "
            f"{limits.max_frames - 2} buffers"
        )
    total = 0
    for index, frame in enumerate(frames):
        total += len(frame) if type(frame) is bytes else _frame_size(frame, index)
    if total > limits.max_message_bytes:
        raise ProtocolError(
            f"message of {total} bytes exceeds the limit of {limits.max_message_bytes}"
        )
    decoders = _DEFAULT_DECODERS if limits is DEFAULT_LIMITS else _decoders(limits)
    header = _decode_header(frames[0], decoders)
    type_name = header[0]
    schema = _SCHEMAS[type_name]
    try:
        wire = decoders.payloads[type_name].decode(frames[1])
    except msgspec.ValidationError as exc:
        raise _payload_error(schema, frames[1], exc) from exc
    except msgspec.DecodeError as exc:
        raise ProtocolError(f"{type_name} payload: not valid msgpack ({exc})") from exc
    values = list(wire)
    buffers = frames[2:]
    used = 0
    dims: dict[str, tuple[int, str]] = {}
    most = limits.max_array_elements
    for position, field in schema.post:
        value = values[position]
        if field.kind == _STRS:
            if field.shared:
                _bind(field, field.symbol, len(value), dims, f"{len(value)} entries")
            continue
        shape, data = value[1], value[2]
        if not field.shared and type(data) is bytes:
            count = _prod(shape)
            if count <= most and len(data) == count * field.itemsize:
                values[position] = _ndarray(shape, field.dtype, data)
                continue
        values[position], taken = _array(field, shape, data, dims, buffers, used, limits)
        used += taken
    if used != len(buffers):
        raise ProtocolError(
            f"{type_name}: {len(buffers)} buffer frame(s) but {used} referenced by fields"
        )
    msg = schema.build(values)
    if schema.check is not None:
        schema.check(msg)
    return header, msg


def _array(field: _Field, shape: tuple[int, ...], data: bytes | int,
           dims: dict[str, tuple[int, str]], buffers: Sequence[Frame], used: int,
           limits: Limits) -> tuple[np.ndarray, int]:
    """The array of one decoded field and how many buffer frames it took (0 or 1);
    buffers are referenced in order, ``used`` is the index the next one must have."""
    if field.shared:
        for axis, symbol in field.symbol_axes:
            _bind(field, symbol, shape[axis], dims, _shape_text(shape))
    count = math.prod(shape)
    if (type(data) is bytes and count <= limits.max_array_elements
            and len(data) == count * field.itemsize):
        return np.ndarray(shape, field.dtype, data), 0
    if count > limits.max_array_elements:
        raise ProtocolError(
            f"{field.label}: {count} elements exceed the limit of {limits.max_array_elements}"
        )
    if isinstance(data, bytes):
        raise ProtocolError(
            f"{field.label}: shape {_shape_text(shape)} of {field.dtype.name} needs "
            f"{count * field.itemsize} bytes, got {len(data)}"
        )
    if data != used or data >= len(buffers):
        raise ProtocolError(
            f"{field.label}: buffer frame {data} is not the next unused one "
            f"({used} of {len(buffers)} sent)"
        )
    buffer = buffers[data]
    size = _frame_size(buffer, 2 + data)
    if size != count * field.itemsize:
        raise ProtocolError(
            f"{field.label}: shape {_shape_text(shape)} of {field.dtype.name} needs "
            f"{count * field.itemsize} bytes, got {size}"
        )
    array: np.ndarray = np.ndarray(shape, field.dtype, buffer)
    array.flags.writeable = False
    return array, 1


def _payload_error(schema: _Schema, payload: Frame, exc: msgspec.ValidationError) -> ProtocolError:
    """A ProtocolError naming the field that msgspec rejected, with the offending value."""
    text, path = _split(exc)
    type_name = schema.cls.TYPE
    if not path:
        return ProtocolError(f"{type_name}: expected an array of {len(schema.fields)} fields "
                             f"({', '.join(schema.names)}): {text}")
    field = schema.fields[path[0]]
    rest = path[1:]
    if field.kind == _ARRAY and rest:
        part = ("dtype", "shape", "data")[rest[0]] if rest[0] < 3 else ""
        got = _peek(payload, path[:2])
        if part == "dtype":
            return ProtocolError(f"{field.label}: expected dtype {field.dtype.str!r} "
                                 f"({field.dtype.name}), got {_describe(got)}")
        if part == "shape":
            shown = _shape_text(got) if isinstance(got, list) else _describe(got)
            return ProtocolError(f"{field.label}: expected shape {field.shape_text}, got "
                                 f"{shown} ({text})")
        if part == "data":
            return ProtocolError(f"{field.label}: data must be bin or a buffer index ({text})")
    if field.kind == _STRS and rest:
        return ProtocolError(f"{field.label}[{rest[0]}]: {text}")
    return ProtocolError(f"{field.label}: {text}")
