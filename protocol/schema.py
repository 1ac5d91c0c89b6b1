"""The wire schema of every message, derived from the declarations in `protocol.messages`.

A message frame is one msgpack array ``[type, version, seq, stamp_ns, source, payload]``:
the `Header`, then ``payload``, one entry per dataclass field in declaration order. Each
field has one wire form (`Field.kind`): str, int (int64), float (float64), an array of str
of length `Strings.length`, or an array field ``[dtype, shape, data]`` as its `Array`
declares, ``data`` being the C-order bytes as msgpack bin or, for arrays of at least
`ZERO_COPY_BYTES`, the index of the buffer frame after the message frame that carries them.
A symbol (``J``) takes one value in all fields of a message; the few rules that span fields
(a skeleton's parent indices, a kNN query's width) are `Schema.check`. On the bus the topic
is a seventh element in front: ``[topic, type, version, seq, stamp_ns, source, payload]``.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import operator
import typing
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from protocol.errors import ProtocolError, shape_text
from protocol.messages import (
    FEATURE_SETS,
    MESSAGE_TYPES,
    SEMANTIC_JOINTS,
    Array,
    KnnRequest,
    Message,
    Skeleton,
    Strings,
)

__all__ = ["ARRAY_FIELDS", "SCHEMAS", "SEQUENCE_FIELDS", "ZERO_COPY_BYTES", "Field", "Header",
           "Kind", "Schema", "schema_of"]

ZERO_COPY_BYTES = 65536
"""Arrays of at least this many bytes travel in a buffer frame of their own, not inline."""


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


class Kind(enum.Enum):
    """The wire form of a field."""

    STR = "str"
    INT = "int"
    FLOAT = "float"
    STRINGS = "tuple[str, ...]"
    ARRAY = "array"


_PLAIN_KINDS = {str: Kind.STR, int: Kind.INT, float: Kind.FLOAT}


class Field:
    """One field of one message type as it travels: kind, and for arrays dtype and shape."""

    __slots__ = ("dims", "dtype", "fixed_bytes", "kind", "label", "name", "shape_text",
                 "symbol", "symbol_axes")

    def __init__(self, type_name: str, name: str, annotation: object) -> None:
        self.name = name
        self.label = f"{type_name}.{name}"
        self.symbol = ""
        """The length symbol of a `Kind.STRINGS` field."""
        self.dims: tuple[int | str, ...] = ()
        self.dtype = np.dtype("<u1")
        declared = [m for m in getattr(annotation, "__metadata__", ())
                    if isinstance(m, Array | Strings)]
        annotated = typing.get_origin(annotation) is typing.Annotated
        base = typing.get_args(annotation)[0] if annotated else annotation
        if len(declared) > 1:
            raise TypeError(f"{self.label}: more than one wire declaration")
        wire = declared[0] if declared else None
        if isinstance(wire, Array):
            if base is not np.ndarray:
                raise TypeError(f"{self.label}: Array(...) declares an np.ndarray field")
            self.kind = Kind.ARRAY
            self.dtype, self.dims = np.dtype(wire.dtype), wire.shape
            if self.dtype.str != wire.dtype:
                raise TypeError(f"{self.label}: dtype {wire.dtype!r} must be a "
                                f"little-endian numpy type string such as '<f8'")
        elif isinstance(wire, Strings):
            if base != tuple[str, ...]:
                raise TypeError(f"{self.label}: Strings(...) declares a tuple[str, ...] field")
            self.kind, self.symbol = Kind.STRINGS, wire.length
        elif annotation in _PLAIN_KINDS:
            self.kind = _PLAIN_KINDS[annotation]
        else:
            raise TypeError(f"{self.label}: no wire form for {annotation!r}; arrays and "
                            f"tuples of str need Array(...) or Strings(...)")
        self.shape_text = shape_text(self.dims)
        self.symbol_axes = tuple((axis, d) for axis, d in enumerate(self.dims)
                                 if isinstance(d, str))
        fixed = [d for d in self.dims if isinstance(d, int)]
        size = math.prod(fixed) * self.dtype.itemsize
        whole = self.kind is Kind.ARRAY and len(fixed) == len(self.dims)
        self.fixed_bytes: int | None = size if whole and size < ZERO_COPY_BYTES else None
        """Bytes of a fixed-shape array small enough to always travel inline, else None."""

    @property
    def layout(self) -> tuple[object, ...]:
        """``(name, kind)``, or for arrays ``(name, dtype, shape)``: what a hand-written
        codec must agree with (``protocol/_posecodec.c`` is checked against it)."""
        if self.kind is Kind.ARRAY:
            return (self.name, self.dtype.str, self.dims)
        return (self.name, self.kind.value)


class Schema:
    """Per message class: its fields in wire order and its cross-field check."""

    __slots__ = ("check", "cls", "fields", "getter", "names", "post_init", "setters",
                 "sized_fields", "type_name", "version")

    def __init__(self, cls: type[Message]) -> None:
        self.cls = cls
        self.type_name = cls.TYPE
        self.version = cls.VERSION
        hints = typing.get_type_hints(cls, include_extras=True)
        self.fields = tuple(Field(cls.TYPE, f.name, hints[f.name])
                            for f in dataclasses.fields(cls))
        self.names = tuple(f.name for f in self.fields)
        self.sized_fields = tuple((i, f) for i, f in enumerate(self.fields)
                                  if f.kind in (Kind.ARRAY, Kind.STRINGS))
        """``(position, field)`` of the array and tuple-of-str fields, whose sizes bind
        symbols."""
        self.post_init: Callable[[Any], None] | None = getattr(cls, "__post_init__", None)
        self.getter = operator.attrgetter(*self.names)
        self.setters = tuple(getattr(cls, name).__set__ for name in self.names)
        self.check: Callable[[Any], None] | None = _CHECKS.get(cls)

    def build(self, values: Sequence[object]) -> Any:
        """A message from checked field values in wire order (``__post_init__`` runs if
        the class has one), without the keyword-argument overhead of ``cls(**kwargs)``."""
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

SCHEMAS: dict[str, Schema] = {name: Schema(cls) for name, cls in MESSAGE_TYPES.items()}
"""Type name -> `Schema`, for every message type."""

_BY_CLASS: dict[type[Any], Schema] = {s.cls: s for s in SCHEMAS.values()}

ARRAY_FIELDS: dict[tuple[str, str], tuple[str, tuple[int | str, ...]]] = {
    (s.type_name, f.name): (f.dtype.str, f.dims)
    for s in SCHEMAS.values() for f in s.fields if f.kind is Kind.ARRAY
}
"""``(type, field) -> (dtype, shape)`` of every array field (derived, for tools and docs)."""

SEQUENCE_FIELDS: dict[tuple[str, str], str] = {
    (s.type_name, f.name): f.symbol
    for s in SCHEMAS.values() for f in s.fields if f.kind is Kind.STRINGS
}
"""``(type, field) -> symbol`` of the length of every ``tuple[str, ...]`` field."""


def schema_of(msg: object) -> Schema | None:
    """The schema of a message instance (exact class), or None if it is not a message."""
    return _BY_CLASS.get(type(msg))
