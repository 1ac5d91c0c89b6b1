"""What decoding refuses: `ProtocolError`, the size `Limits` every decoded input is held to,
and the wording that names the offending field and value."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

__all__ = ["DEFAULT_LIMITS", "Limits", "ProtocolError", "describe", "shape_text"]


class ProtocolError(ValueError):
    """A frame or message that does not follow the wire format; the text names the field."""


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class Limits:
    """Size limits that decoding enforces (and encoding too, so a sender fails first)."""

    max_message_bytes: int = 64 * 2**20    # all frames of one message together, bytes
    max_frames: int = 16                   # the message frame and its buffer frames
    max_string_chars: int = 4096           # any one str field, sequence entry or topic
    max_sequence_length: int = 65536       # entries of a tuple[str, ...] field
    max_array_elements: int = 2**24        # elements of any one array field

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if type(value) is not int or value < 1:
                raise ValueError(f"`{field.name}` must be an int >= 1, got {value!r}")


DEFAULT_LIMITS = Limits()


def describe(value: object) -> str:
    """A short description of an unexpected value for an error message: type and repr."""
    text = repr(value)
    if len(text) > 40:
        text = text[:37] + "..."
    return f"{type(value).__name__} {text}"


def shape_text(dims: Sequence[object]) -> str:
    """A shape as Python prints it: ``(3,)``, ``(J, 4)``."""
    inner = ", ".join(str(d) for d in dims)
    return f"({inner},)" if len(dims) == 1 else f"({inner})"
