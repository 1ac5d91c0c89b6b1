"""The wire codec: typed messages to msgpack frames and back, checking everything decoded.

A message travels as ``[message, *buffers]`` (on the bus the topic goes inside, below):

- ``message``: **one** msgpack array of six elements,
  ``[type, version, seq, stamp_ns, source, payload]``. The first five are the envelope,
  `Header`: ``type`` the message class name (str, e.g. ``"Pose"``), ``version`` its schema
  version (int), ``seq`` the sender's sequence number on the topic (int in [0, 2**63)),
  ``stamp_ns`` the wall-clock publication time (int64) and ``source`` the sending node's
  name (str). ``payload`` is a msgpack array with one entry per dataclass field of the
  message, in declaration order: ``str`` and ``int`` fields are msgpack str and int
  (int64 range), ``float`` fields msgpack float64 (an int is accepted), ``tuple[str, ...]``
  fields msgpack arrays of str, and numpy array fields ``[dtype, shape, data]`` with
  ``dtype`` a numpy type string (little-endian, e.g. ``"<f8"``), ``shape`` an array of ints
  and ``data`` the C-order bytes as a msgpack bin or, for an array of at least
  `ZERO_COPY_BYTES` (only arrays with a symbolic dimension can be that big), the index
  ``i`` of the buffer frame that carries its bytes.
- ``buffers``: zero or more frames of raw array bytes, sent without a copy, each
  referenced by exactly one field, in field order (the first one referenced is 0).

For example this 31-joint `Pose` is a single frame of 1,093 bytes::

    ["Pose", 1, 12, 1718000000123456789, "/streamer",
     ["0123456789abcdef", "02_01", 12, 400000000,
      ["<f8", [3], <24 bytes>], ["<f8", [31, 4], <992 bytes>]]]

It is plain msgpack: any msgpack tool reads it (``msgpack.unpackb(frame)``).

On the bus the topic travels inside the message frame, as a seventh element in front:
the **bus frame** ``[topic, type, version, seq, stamp_ns, source, payload]`` (`encode`
with ``topic=``, `decode_bus`). A message is then one ZeroMQ frame (plus its buffers), and
since msgpack spells a string's length before its bytes, the frame of every message on a
topic starts with the same bytes, `topic_prefix` (``\\x97`` for the array, then the
topic as msgpack str): ZeroMQ's prefix subscriptions on it match exact topics only.
Bags keep the message frame without the topic (`split_topic`, `join_topic` convert, by
byte slicing). A topic is an absolute name (it starts with ``/``) of at most
`Limits.max_string_chars` characters, and is always spelled as the shortest msgpack str.

Every array field has a fixed dtype and a shape with fixed or symbolic dimensions (``J``
joints, ``N`` queries, ...; see `ARRAY_FIELDS`); a symbol must take the same value in every
field of one message (``Skeleton.joint_names`` has ``J`` entries, ``Skeleton.offsets`` is
``(J, 3)``). `encode` converts arrays to the field's dtype where that is a safe cast and
checks the shapes, so a bad message fails at the sender. `decode` trusts nothing: frame
count and sizes, the envelope, msgpack structure, Python types, string and sequence
lengths, dtypes, shapes, element counts, buffer sizes, extra or missing fields and the few
cross-field rules (indices of a skeleton, the dimension of a kNN query); anything wrong
raises `ProtocolError` naming the message type and field, e.g. ``Pose.rotations:
expected shape (J, 4), got (31, 3)``. There is no pickle anywhere.

How decoding is checked, and fast: the envelope comes first, through a msgspec decoder
that checks the five header elements in C and keeps the payload as a `msgspec.Raw` (a
view of the frame, no copy), so an unknown type or version fails before the payload is
looked at. The type then picks the payload's decoder, a fixed-length typed tuple
generated from the message class (one set per `Limits`), which checks in C the structure,
Python types, string and sequence lengths, dtypes, fixed dimensions and the byte size of
fixed-shape arrays. Python is left with the symbolic dimensions, element counts, byte
sizes of the other arrays and buffers, and wraps the bytes with ``np.ndarray`` (no copy).
The high-rate messages have fast paths: `Pose`, the one that streams at up to 100,000
per second, is written and read whole in C (``protocol/_posecodec.c``, 0.4 and 1 µs
against 2 and 3 µs in Python); `Features` and `Status` have a Python path each way with
their fields unrolled. Anything unusual for them (a list instead of an array, another
dtype, a big array, buffer frames, tiny limits, a non-ASCII string for the C reader)
takes the field-by-field reference path, which converts or raises the precise error.
The unit and fuzz tests hold the paths to the same bytes and results.

Decoded arrays are **read-only**: an array inline in the message frame is a view of the
bytes msgspec copies out of it (one memcpy) or, for a `Pose`, an array of its own; an
array in a buffer frame is a view of that frame itself (``np.array(x)`` gives a writable
copy). Strings are ``str``; ``tuple[str, ...]`` fields are tuples.
"""

from __future__ import annotations

import dataclasses
import math
import operator
import re
from collections.abc import Callable, Sequence
from typing import Annotated, Any, Literal, NamedTuple

import msgpack
import msgspec
import numpy as np

from protocol import _posecodec
from protocol.messages import (
    FEATURE_SETS,
    MESSAGE_TYPES,
    SEMANTIC_JOINTS,
    Features,
    KnnRequest,
    Message,
    Pose,
    Skeleton,
    Status,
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
    "decode_bus",
    "decode_header",
    "encode",
    "join_topic",
    "split_topic",
    "topic_prefix",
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
    max_frames: int = 16                   # the message frame and its buffer frames
    max_string_chars: int = 4096           # any one str field or sequence entry
    max_sequence_length: int = 65536       # entries of a tuple[str, ...] field
    max_array_elements: int = 2**24        # elements of any one array field

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if type(value) is not int or value < 1:
                raise ValueError(f"`{field.name}` must be an int >= 1, got {value!r}")


DEFAULT_LIMITS = Limits()


class Header(NamedTuple):
    """The envelope of every message: the first five elements of its message frame.

    ``stamp_ns`` is the sender's wall-clock time (``time.time_ns()``) at publication;
    ``seq`` counts the sender's messages on one topic from 0, so gaps reveal drops;
    ``source`` is the sending node's fully qualified name.
    """

    type: str
    version: int
    seq: int
    stamp_ns: int
    source: str


_HEADER_FIELDS = Header._fields
_ENVELOPE_TEXT = "[type, version, seq, stamp_ns, source, payload]"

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
    ("KnnRequest", "exclude_motions"): ("<i4", ("E",)),  # index service (issue 10)
    ("SegmentReply", "features"): ("<f4", ("N", "D")),  # index service (issue 10)
    ("Match", "scores"): ("<f4", ("M",)),
    ("Match", "spans"): ("<i4", ("M", 2)),
}
"""``(type, field) -> (dtype, shape)`` of every array field; str dimensions are symbols
that must agree across the fields of one message."""

SEQUENCE_FIELDS: dict[tuple[str, str], str] = {
    ("Skeleton", "joint_names"): "J",
    ("Match", "motions"): "M",
    ("KnnRequest", "exclude_subjects"): "S",  # index service (issue 10)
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

    __slots__ = ("dims", "dtype", "fixed_bytes", "itemsize", "kind", "label", "name",
                 "shape_text", "symbol", "symbol_axes")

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
        fixed = [d for d in self.dims if isinstance(d, int)]
        size = math.prod(fixed) * self.itemsize
        whole = kind == _ARRAY and len(fixed) == len(self.dims)
        self.fixed_bytes: int | None = size if whole and size < ZERO_COPY_BYTES else None
        """Bytes of a fixed-shape array small enough to always travel inline, else None."""

    @property
    def fixed_elements(self) -> int:
        """Elements of a fixed-shape array field (0 for other fields)."""
        return self.fixed_bytes // self.itemsize if self.fixed_bytes is not None else 0


class _Schema:
    """Per message class: its fields in wire order, cross-field check and fast paths."""

    __slots__ = ("check", "cls", "fields", "from_wire", "getter", "largest_fixed", "names",
                 "post", "post_init", "setters", "to_wire", "type_name", "version")

    def __init__(self, cls: type[Message]) -> None:
        self.cls = cls
        self.type_name = cls.TYPE
        self.version = cls.VERSION
        self.fields = tuple(_Field(cls.TYPE, f) for f in dataclasses.fields(cls))
        self.post = tuple((i, f) for i, f in enumerate(self.fields) if f.kind in (_ARRAY, _STRS))
        self.names = tuple(f.name for f in self.fields)
        self.getter = operator.attrgetter(*self.names)
        self.setters = tuple(getattr(cls, name).__set__ for name in self.names)
        self.post_init: Callable[[Any], None] | None = getattr(cls, "__post_init__", None)
        self.check: Callable[[Any], None] | None = _CHECKS.get(cls)
        self.largest_fixed = max((f.fixed_elements for f in self.fields), default=0)
        """The fast paths assume every fixed-shape array is within the element limit."""
        fast = _FAST.get(cls)
        self.to_wire: _ToWire | None = fast[0] if fast else None
        self.from_wire: _FromWire | None = fast[1] if fast else None

    def build(self, values: Sequence[object]) -> Any:
        """A message from checked field values, without the keyword-argument overhead of
        ``cls(**kwargs)`` (``__post_init__`` still runs if the class has one)."""
        msg = object.__new__(self.cls)
        for setter, value in zip(self.setters, values, strict=True):
            setter(msg, value)
        if self.post_init is not None:
            self.post_init(msg)
        return msg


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


# ------------------------------------------------------------------------ fast paths
#
# Pose: in C, below. Features and Status: one function each way, fields unrolled: ``to_wire(msg,
# longest, most)`` returns the payload values (exactly what the reference path
# `_encode_fields` gives) or None when anything is unusual; ``from_wire(values, most)``
# gets the payload tuple that the msgspec decoder has already checked and returns the
# message (what `_decode_fields` gives) or None, when the reference path must look.
# ``longest`` is `Limits.max_string_chars`, ``most`` `Limits.max_array_elements`.

_ToWire = Callable[[Any, int, int], "tuple[Any, ...] | None"]
_FromWire = Callable[["tuple[Any, ...]", int], Any]

_F8 = np.dtype("<f8")
_ndarray = np.ndarray
_new = object.__new__
_MIN = _INT64_MIN
_MAX = _INT64_MAX


def _check_fast_fields(cls: type[Any], *names: str) -> None:
    """Refuse a fast path for ``cls`` unless its fields are exactly ``names`` in order (so
    a changed message class fails at import instead of mis-coding) and it has no
    ``__post_init__`` or cross-field check (which the fast paths skip)."""
    actual = tuple(f.name for f in dataclasses.fields(cls))
    if actual != names:
        raise TypeError(f"the codec's fast path of {cls.__name__} is written for the fields "
                        f"{names}, the class has {actual}")
    if hasattr(cls, "__post_init__") or cls in _CHECKS:
        raise TypeError(f"the codec's fast path of {cls.__name__} would skip its checks; "
                        "drop the fast path")


def _slots_of(cls: type[Any], *names: str) -> type[Any]:
    """A plain class with the slot layout of the frozen dataclass ``cls``, whose fields
    must be exactly ``names`` (`_check_fast_fields`).

    A frozen dataclass's slots can only be filled through descriptor calls (its
    ``__setattr__`` raises), which cost ~100 ns each; an instance of this class takes
    plain attribute stores and then becomes a ``cls`` instance, identical to one made by
    the constructor, by ``__class__`` assignment (allowed between classes of the same
    layout, which is checked here).
    """
    _check_fast_fields(cls, *names)
    names_in_slots = vars(cls).get("__slots__")
    if names_in_slots is None:
        raise TypeError(f"the codec's fast path of {cls.__name__} needs a slots dataclass")
    slots = type(f"_{cls.__name__}Slots", (), {"__slots__": names_in_slots})
    probe: Any = _new(slots)
    try:
        probe.__class__ = cls
    except TypeError as exc:
        raise TypeError(f"{cls.__name__} no longer has a plain slot layout that the "
                        f"codec's fast path can fill ({exc})") from exc
    return slots


_POSE_FIELDS = ("skeleton", "clip", "frame", "time_ns", "root_position", "rotations")
_check_fast_fields(Pose, *_POSE_FIELDS)
_posecodec.setup(Pose, Header, tuple(vars(Pose)[name] for name in _POSE_FIELDS), _F8,
                 ZERO_COPY_BYTES)
_pose_frame = _posecodec.pose_frame
_read_pose = _posecodec.read_pose
"""`Pose` frames in C (protocol/_posecodec.c): the whole message or bus frame each way,
or None for anything unusual, which then takes the reference path."""


_FEATURES_SLOTS = _slots_of(Features, "skeleton", "clip", "frame", "time_ns", "com",
                            "torques", "positions", "rotations", "contact_force", "residual")
_JOINTS3 = (len(SEMANTIC_JOINTS), 3)


def _features_to_wire(msg: Features, longest: int, most: int) -> tuple[Any, ...] | None:
    skeleton, clip, frame, time_ns = msg.skeleton, msg.clip, msg.frame, msg.time_ns
    com, torques, positions, rotations = msg.com, msg.torques, msg.positions, msg.rotations
    contact, residual = msg.contact_force, msg.residual
    if (type(skeleton) is not str or len(skeleton) > longest
            or type(clip) is not str or len(clip) > longest
            or type(frame) is not int or not _MIN <= frame <= _MAX
            or type(time_ns) is not int or not _MIN <= time_ns <= _MAX
            or type(com) is not _ndarray or com.dtype is not _F8 or com.shape != (3,)
            or type(torques) is not _ndarray or torques.dtype is not _F8
            or torques.shape != _JOINTS3
            or type(positions) is not _ndarray or positions.dtype is not _F8
            or positions.shape != _JOINTS3
            or type(rotations) is not _ndarray or rotations.dtype is not _F8
            or rotations.shape != _JOINTS3
            or type(contact) is not _ndarray or contact.dtype is not _F8
            or contact.shape != (3,)
            or type(residual) is not _ndarray or residual.dtype is not _F8
            or residual.shape != (6,)):
        return None
    return (skeleton, clip, frame, time_ns, ("<f8", (3,), com.tobytes()),
            ("<f8", _JOINTS3, torques.tobytes()), ("<f8", _JOINTS3, positions.tobytes()),
            ("<f8", _JOINTS3, rotations.tobytes()), ("<f8", (3,), contact.tobytes()),
            ("<f8", (6,), residual.tobytes()))


def _features_from_wire(values: tuple[Any, ...], most: int) -> Features:
    msg: Any = _new(_FEATURES_SLOTS)
    msg.skeleton, msg.clip, msg.frame, msg.time_ns = values[:4]
    msg.com = _ndarray((3,), _F8, values[4][2])
    msg.torques = _ndarray(_JOINTS3, _F8, values[5][2])
    msg.positions = _ndarray(_JOINTS3, _F8, values[6][2])
    msg.rotations = _ndarray(_JOINTS3, _F8, values[7][2])
    msg.contact_force = _ndarray((3,), _F8, values[8][2])
    msg.residual = _ndarray((6,), _F8, values[9][2])
    msg.__class__ = Features
    return msg  # type: ignore[no-any-return]


_STATUS_SLOTS = _slots_of(Status, "node", "pid", "uptime_s", "received", "sent", "dropped",
                          "malformed", "state", "detail")


def _status_to_wire(msg: Status, longest: int, most: int) -> tuple[Any, ...] | None:
    values = (msg.node, msg.pid, msg.uptime_s, msg.received, msg.sent, msg.dropped,
              msg.malformed, msg.state, msg.detail)
    node, pid, uptime_s, received, sent, dropped, malformed, state, detail = values
    if (type(node) is not str or len(node) > longest
            or type(pid) is not int or not _MIN <= pid <= _MAX
            or type(uptime_s) is not float
            or type(received) is not int or not _MIN <= received <= _MAX
            or type(sent) is not int or not _MIN <= sent <= _MAX
            or type(dropped) is not int or not _MIN <= dropped <= _MAX
            or type(malformed) is not int or not _MIN <= malformed <= _MAX
            or type(state) is not str or len(state) > longest
            or type(detail) is not str or len(detail) > longest):
        return None
    return values


def _status_from_wire(values: tuple[Any, ...], most: int) -> Status:
    msg: Any = _new(_STATUS_SLOTS)
    (msg.node, msg.pid, msg.uptime_s, msg.received, msg.sent, msg.dropped, msg.malformed,
     msg.state, msg.detail) = values
    msg.__class__ = Status
    return msg  # type: ignore[no-any-return]


_FAST: dict[type[Any], tuple[_ToWire, _FromWire]] = {
    Features: (_features_to_wire, _features_from_wire),
    Status: (_status_to_wire, _status_from_wire),
}

_SCHEMAS: dict[str, _Schema] = {name: _Schema(cls) for name, cls in MESSAGE_TYPES.items()}
_SCHEMAS_BY_CLASS: dict[type[Any], _Schema] = {s.cls: s for s in _SCHEMAS.values()}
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
    msg: Message, *, seq: int, stamp_ns: int, source: str, topic: str | None = None,
    limits: Limits = DEFAULT_LIMITS
) -> list[Frame]:
    """The frames ``[message, *buffers]`` of ``msg`` (layout in the module docstring), or
    with ``topic`` the bus frames ``[bus frame, *buffers]``.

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
        Checked here as `decode` will check them.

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
    schema = _SCHEMAS_BY_CLASS.get(type(msg))
    if schema is None:
        raise ProtocolError(f"cannot encode {type(msg).__name__}: not a message type "
                            f"(known: {_KNOWN_TYPES})")
    longest = limits.max_string_chars
    if (type(seq) is not int or type(stamp_ns) is not int or type(source) is not str
            or not 0 <= seq <= _INT64_MAX or not _INT64_MIN <= stamp_ns <= _INT64_MAX
            or len(source) > longest):
        raise _header_error(seq, stamp_ns, source, longest)
    if topic is not None:
        _check_topic(topic, longest)
    to_wire = schema.to_wire
    most = limits.max_array_elements
    message: bytes | None = None
    if type(msg) is Pose:
        message = _pose_frame(topic, seq, stamp_ns, source, msg, longest, most)
    elif to_wire is not None and schema.largest_fixed <= most:
        payload = to_wire(msg, longest, most)
        if payload is not None:
            message = _pack(topic, schema, seq, stamp_ns, source, payload)
    if message is not None:
        if len(message) > limits.max_message_bytes:
            raise _too_big(schema, len(message), limits)
        return [message]
    buffers: list[Frame] = []
    values = _encode_fields(schema, msg, buffers, limits)
    message = _pack(topic, schema, seq, stamp_ns, source, values)
    total = len(message) + sum(memoryview(frame).nbytes for frame in buffers)
    if total > limits.max_message_bytes:
        raise _too_big(schema, total, limits)
    return [message, *buffers]


def _pack(topic: str | None, schema: _Schema, seq: int, stamp_ns: int, source: str,
          payload: object) -> bytes:
    """The message frame, or with ``topic`` the bus frame."""
    try:
        packed: bytes = _ENCODE(
            (schema.type_name, schema.version, seq, stamp_ns, source, payload) if topic is None
            else (topic, schema.type_name, schema.version, seq, stamp_ns, source, payload))
    except UnicodeEncodeError as exc:   # a lone surrogate, as from os.fsdecode
        raise ProtocolError(f"{schema.type_name}: a str is not valid Unicode, "
                            f"{_describe(exc.object)}") from exc
    return packed


def _check_topic(topic: object, longest: int) -> None:
    if type(topic) is not str or not topic.startswith("/") or len(topic) > longest:
        raise ProtocolError(f"topic: expected an absolute name like /mocap/pose of at most "
                            f"{longest} chars, got {_describe(topic)}")


def _header_error(seq: object, stamp_ns: object, source: object, longest: int) -> ProtocolError:
    if type(seq) is not int or not 0 <= seq <= _INT64_MAX:
        return ProtocolError(f"header.seq: expected an int in [0, 2**63), got {_describe(seq)}")
    if type(stamp_ns) is not int or not _INT64_MIN <= stamp_ns <= _INT64_MAX:
        return ProtocolError(f"header.stamp_ns: expected an int64, got {_describe(stamp_ns)}")
    return ProtocolError(f"header.source: expected a str of at most {longest} chars, got "
                         f"{_describe(source)}")


def _too_big(schema: _Schema, size: int, limits: Limits) -> ProtocolError:
    return ProtocolError(f"{schema.type_name}: message of {size} bytes exceeds the limit of "
                         f"{limits.max_message_bytes}")


def _encode_fields(schema: _Schema, msg: Message, buffers: list[Frame],
                   limits: Limits) -> list[object]:
    """The reference path of `encode`: the payload values, field by field, appending
    big arrays to ``buffers``."""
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


class _TypeDecoder(NamedTuple):
    schema: _Schema
    version: int
    payload: msgspec.msgpack.Decoder[Any]
    from_wire: _FromWire | None          # None when the limits are too tight for it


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
        self.header: Any = tuple[str, int, seq, int64, text]
        envelope: Any = tuple[str, int, seq, int64, text, msgspec.Raw]
        self.envelope = msgspec.msgpack.Decoder(envelope)
        most = limits.max_array_elements
        self.types: dict[str, _TypeDecoder] = {}
        self.bus: list[tuple[bytes, msgspec.msgpack.Decoder[Any], _FromWire]] = []
        """``(type_and_version, decoder, from_wire)`` per fast-path type: a bus frame
        whose type and version elements are spelled ``type_and_version`` is decoded by
        one call of ``decoder``, which checks all seven elements as `split_topic` and the
        envelope and payload decoders would check them one after the other."""
        literal: Any = Literal
        fixed_tuple: Any = tuple
        for name, schema in _SCHEMAS.items():
            wire: Any = _wire_type(schema, text, int64, strings, dim)
            from_wire = schema.from_wire if schema.largest_fixed <= most else None
            self.types[name] = _TypeDecoder(schema, schema.version,
                                            msgspec.msgpack.Decoder(wire), from_wire)
            if from_wire is not None:
                whole = fixed_tuple[text, literal[name], literal[schema.version], seq, int64,
                                    text, wire]
                self.bus.append((_ENCODE(name) + _ENCODE(schema.version),
                                 msgspec.msgpack.Decoder(whole), from_wire))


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
            size = field.fixed_bytes
            data: Any = (bytes | int if size is None else
                         Annotated[bytes, msgspec.Meta(min_length=size, max_length=size)])
            fields.append(fixed_tuple[literal[field.dtype.str], shape, data])
    return fixed_tuple[tuple(fields)]


_DECODERS: dict[Limits, _Decoders] = {}


def _decoders(limits: Limits) -> _Decoders:
    decoders = _DECODERS.get(limits)
    if decoders is None:
        decoders = _DECODERS[limits] = _Decoders(limits)
    return decoders


_DEFAULT_DECODERS = _decoders(DEFAULT_LIMITS)
_AT = re.compile(r"^(.*?)(?: - at `\$((?:\[\d+\])*)`)?$", re.DOTALL)
_new_header = tuple.__new__


def _split(exc: msgspec.ValidationError) -> tuple[str, list[int]]:
    """msgspec's message without its ``- at `$[i][j]``` suffix, and the path."""
    match = _AT.match(str(exc))
    text, path = (match.group(1), match.group(2) or "") if match else (str(exc), "")
    text = text[:1].lower() + text[1:]
    return text, [int(i) for i in re.findall(r"\d+", path)]


def _peek(payload: Any, path: Sequence[int]) -> object:
    """The raw value at ``path`` in a payload, for an error message (None if unreachable)."""
    try:
        value: Any = msgspec.msgpack.decode(payload)
        for index in path:
            value = value[index]
    except (msgspec.DecodeError, RecursionError, IndexError, KeyError, TypeError):
        return None
    return value


def _envelope_error(exc: msgspec.ValidationError) -> ProtocolError:
    text, path = _split(exc)
    if path and path[0] < len(_HEADER_FIELDS):
        return ProtocolError(f"header.{_HEADER_FIELDS[path[0]]}: {text}")
    return ProtocolError(f"message (expected {_ENVELOPE_TEXT}): {text}")


def _unknown(type_name: str, version: int, decoders: _Decoders) -> ProtocolError:
    known = decoders.types.get(type_name)
    if known is None:
        return ProtocolError(f"header.type: unknown message type {type_name!r} "
                             f"(known: {_KNOWN_TYPES})")
    return ProtocolError(f"header.version: unknown schema version {version} of "
                         f"{type_name} (this build speaks version {known.version})")


def _salvage_header(frame: Any, decoders: _Decoders) -> Header:
    """The checked header of a message frame whose payload is not (whole) msgpack: its
    first five elements, read one by one."""
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=max(1, _frame_size(frame, 0)))
    try:
        unpacker.feed(frame)
        length = unpacker.read_array_header()
        values = [unpacker.unpack() for _ in range(min(length, len(_HEADER_FIELDS)))]
    except (msgpack.UnpackException, ValueError, TypeError) as exc:
        raise ProtocolError(f"message: not valid msgpack ({type(exc).__name__})") from exc
    if length != len(_HEADER_FIELDS) + 1:
        raise ProtocolError(f"message (expected {_ENVELOPE_TEXT}): expected `array` of "
                            f"length {len(_HEADER_FIELDS) + 1}, got {length}")
    try:
        header = msgspec.convert(values, decoders.header)
    except msgspec.ValidationError as exc:
        raise _envelope_error(exc) from exc
    entry = decoders.types.get(header[0])
    if entry is None or header[1] != entry[1]:
        raise _unknown(header[0], header[1], decoders)
    result: Header = _new_header(Header, header)
    return result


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
    if _frame_size(frame, 0) > limits.max_message_bytes:
        raise ProtocolError(f"message: frame exceeds the limit of {limits.max_message_bytes}")
    decoders = _DEFAULT_DECODERS if limits is DEFAULT_LIMITS else _decoders(limits)
    try:
        envelope = decoders.envelope.decode(frame)
    except msgspec.ValidationError as exc:
        raise _envelope_error(exc) from exc
    except (msgspec.DecodeError, RecursionError):
        return _salvage_header(frame, decoders)
    entry = decoders.types.get(envelope[0])
    if entry is None or envelope[1] != entry[1]:
        raise _unknown(envelope[0], envelope[1], decoders)
    header: Header = _new_header(Header, envelope[:5])
    return header


def decode(frames: Sequence[Frame], *, limits: Limits = DEFAULT_LIMITS) -> tuple[Header, Message]:
    """The header and message of ``frames = [message, *buffers]``.

    Arrays in the message are read-only (see the module docstring).

    Raises
    ------
    ProtocolError
        For anything malformed: frame count or sizes, msgpack syntax, unknown type or
        schema version, a field's type, length, dtype or shape, extra or missing fields,
        unused buffers. The message names the type and field.
    """
    if type(frames) is not list and not isinstance(frames, list | tuple):
        raise ProtocolError(f"expected a list of frames, got {type(frames).__name__}")
    count = len(frames)
    if not 1 <= count <= limits.max_frames:
        raise ProtocolError(
            f"message has {count} frame(s), expected a message frame and at most "
            f"{limits.max_frames - 1} buffers"
        )
    message = frames[0]
    total = len(message) if type(message) is bytes else _frame_size(message, 0)
    if count > 1:
        for index in range(1, count):
            total += _frame_size(frames[index], index)
    if total > limits.max_message_bytes:
        raise ProtocolError(
            f"message of {total} bytes exceeds the limit of {limits.max_message_bytes}"
        )
    if count == 1 and type(message) is bytes:
        pose = _read_pose(message, False, limits.max_string_chars, limits.max_array_elements)
        if pose is not None:
            return pose[1], pose[2]
    decoders = _DEFAULT_DECODERS if limits is DEFAULT_LIMITS else _decoders(limits)
    try:
        envelope = decoders.envelope.decode(message)
    except msgspec.ValidationError as exc:
        raise _envelope_error(exc) from exc
    except (msgspec.DecodeError, RecursionError) as exc:
        raise _undecodable(message, decoders, exc) from exc
    type_name, version, seq, stamp_ns, source, raw = envelope
    entry = decoders.types.get(type_name)
    if entry is None or version != entry[1]:
        raise _unknown(type_name, version, decoders)
    schema, _, payload, from_wire = entry
    try:
        values = payload.decode(raw)
    except msgspec.ValidationError as exc:
        raise _payload_error(schema, raw, exc) from exc
    except (msgspec.DecodeError, RecursionError) as exc:
        raise ProtocolError(f"{type_name} payload: not valid msgpack ({exc})") from exc
    header: Header = _new_header(Header, (type_name, version, seq, stamp_ns, source))
    if count == 1 and from_wire is not None:
        msg = from_wire(values, limits.max_array_elements)
        if msg is not None:
            return header, msg
    return header, _decode_fields(schema, values, frames[1:], limits)


# ------------------------------------------------------------------------ bus frames

_BUS_ARRAY = 0x97
_MESSAGE_ARRAY = b"\x96"
_FIXSTR, _STR8, _STR16 = 0xA0, 0xD9, 0xDA


def topic_prefix(topic: str) -> bytes:
    """The bytes every bus frame on ``topic`` starts with (what a SUB socket subscribes
    to, for exactly this topic). Raises `ProtocolError` if ``topic`` is not one."""
    _check_topic(topic, DEFAULT_LIMITS.max_string_chars)
    result: bytes = b"\x97" + _ENCODE(topic)
    return result


def join_topic(topic: str, message: Frame) -> bytes:
    """The bus frame of a message frame (from `encode` without topic, or a bag)."""
    view = memoryview(message)
    if view[:1] != _MESSAGE_ARRAY:
        raise ProtocolError(f"message (expected {_ENVELOPE_TEXT}): not a msgpack array of "
                            f"{len(_HEADER_FIELDS) + 1} elements")
    return b"".join((topic_prefix(topic), view[1:]))


def _topic_span(frame: bytes) -> tuple[int, int]:
    """Where the topic's UTF-8 bytes are in a bus frame: ``(start, end)``."""
    lead = frame[1] if len(frame) > 1 and frame[0] == _BUS_ARRAY else -1
    if _FIXSTR <= lead < _FIXSTR + 32:
        start, size = 2, lead - _FIXSTR
    elif lead == _STR8 and len(frame) > 2:
        start, size = 3, frame[2]
    elif lead == _STR16 and len(frame) > 3:
        start, size = 4, int.from_bytes(frame[2:4], "big")
    else:
        raise ProtocolError(f"bus frame (expected [topic, {_ENVELOPE_TEXT[1:]}): does not "
                            f"start with an array of 7 and a topic str")
    if start + size > len(frame):
        raise ProtocolError("bus frame: cut short inside the topic")
    return start, start + size


def split_topic(frame: Frame, *, limits: Limits = DEFAULT_LIMITS) -> tuple[str, bytes]:
    """The topic of a bus frame and the message frame it carries (a copy).

    Raises
    ------
    ProtocolError
        The frame does not start with ``[topic, ...`` or the topic is not an absolute
        name within the string limit (nothing after the topic is looked at).
    """
    data = frame if type(frame) is bytes else bytes(frame)
    start, end = _topic_span(data)
    try:
        topic = data[start:end].decode()
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"topic: not UTF-8 ({exc.reason})") from exc
    _check_topic(topic, limits.max_string_chars)
    return topic, _MESSAGE_ARRAY + data[end:]


def decode_bus(frames: Sequence[Frame], *,
               limits: Limits = DEFAULT_LIMITS) -> tuple[str, Header, Message]:
    """The topic, header and message of bus frames ``[bus frame, *buffers]``.

    A lone ``bytes`` frame of a `Pose` is read in C, one of a `Features` or `Status` in
    one msgspec call; anything else, or anything that fails there, goes through
    `split_topic` and `decode`, which name the error.

    Raises
    ------
    ProtocolError
        As `split_topic` and `decode`.
    """
    if type(frames) is list and len(frames) == 1:
        data = frames[0]
        if type(data) is bytes and len(data) <= limits.max_message_bytes:
            pose = _read_pose(data, True, limits.max_string_chars, limits.max_array_elements)
            if pose is not None:
                return pose
            if data[:1] == b"\x97" and _FIXSTR <= data[1] < _FIXSTR + 32:
                decoders = _DEFAULT_DECODERS if limits is DEFAULT_LIMITS else _decoders(limits)
                after_topic = data[1] - _FIXSTR + 2
                for spelled, decoder, from_wire in decoders.bus:
                    if data.startswith(spelled, after_topic):
                        try:
                            values = decoder.decode(data)
                        except (msgspec.ValidationError, msgspec.DecodeError, RecursionError):
                            break
                        topic = values[0]
                        msg = from_wire(values[6], limits.max_array_elements)
                        if msg is None or not topic.startswith("/"):
                            break
                        header: Header = _new_header(Header, values[1:6])
                        return topic, header, msg
    if not frames:
        raise ProtocolError("bus message has no frames")
    topic, message = split_topic(frames[0], limits=limits)
    header, msg = decode([message, *frames[1:]], limits=limits)
    return topic, header, msg


def _undecodable(message: Any, decoders: _Decoders, exc: Exception) -> ProtocolError:
    """The error for a message frame that is not msgpack (or nests deeper than msgspec
    recurses), naming its type if the header part is whole."""
    reason = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)
    try:
        header = _salvage_header(message, decoders)
    except ProtocolError:
        return ProtocolError(f"message: not valid msgpack ({reason})")
    return ProtocolError(f"{header.type} payload: not valid msgpack ({reason})")


def _decode_fields(schema: _Schema, wire: Sequence[Any], buffers: Sequence[Frame],
                   limits: Limits) -> Any:
    """The reference path of `decode`: the message from its checked payload values,
    field by field, taking big arrays from ``buffers``."""
    values = list(wire)
    used = 0
    dims: dict[str, tuple[int, str]] = {}
    for position, field in schema.post:
        value = values[position]
        if field.kind == _STRS:
            _bind(field, field.symbol, len(value), dims, f"{len(value)} entries")
            continue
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


def _array(field: _Field, shape: tuple[int, ...], data: bytes | int,
           dims: dict[str, tuple[int, str]], buffers: Sequence[Frame], used: int,
           limits: Limits) -> tuple[np.ndarray, int]:
    """The array of one decoded field and how many buffer frames it took (0 or 1);
    buffers are referenced in order, ``used`` is the index the next one must have."""
    for axis, symbol in field.symbol_axes:
        _bind(field, symbol, shape[axis], dims, _shape_text(shape))
    count = math.prod(shape)
    if count > limits.max_array_elements:
        raise ProtocolError(
            f"{field.label}: {count} elements exceed the limit of {limits.max_array_elements}"
        )
    if isinstance(data, bytes):
        if len(data) != count * field.itemsize:
            raise ProtocolError(
                f"{field.label}: shape {_shape_text(shape)} of {field.dtype.name} needs "
                f"{count * field.itemsize} bytes, got {len(data)}"
            )
        return np.ndarray(shape, field.dtype, data), 0
    if data != used or data >= len(buffers):
        raise ProtocolError(
            f"{field.label}: buffer frame {data} is not the next unused one "
            f"({used} of {len(buffers)} sent)"
        )
    buffer = buffers[data]
    size = _frame_size(buffer, 1 + data)
    if size != count * field.itemsize:
        raise ProtocolError(
            f"{field.label}: shape {_shape_text(shape)} of {field.dtype.name} needs "
            f"{count * field.itemsize} bytes, got {size}"
        )
    array: np.ndarray = np.ndarray(shape, field.dtype, buffer)
    array.flags.writeable = False
    return array, 1


def _payload_error(schema: _Schema, payload: Any, exc: msgspec.ValidationError) -> ProtocolError:
    """A ProtocolError naming the field that msgspec rejected, with the offending value."""
    text, path = _split(exc)
    type_name = schema.type_name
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
        if part == "data" and field.fixed_bytes is not None:
            if isinstance(got, bytes):
                return ProtocolError(
                    f"{field.label}: shape {field.shape_text} of {field.dtype.name} needs "
                    f"{field.fixed_bytes} bytes, got {len(got)}")
            return ProtocolError(f"{field.label}: data must be bin of {field.fixed_bytes} "
                                 f"bytes (a fixed-shape array travels inline), got "
                                 f"{_describe(got)}")
        if part == "data":
            return ProtocolError(f"{field.label}: data must be bin or a buffer index ({text})")
    if field.kind == _STRS and rest:
        return ProtocolError(f"{field.label}[{rest[0]}]: {text}")
    return ProtocolError(f"{field.label}: {text}")
