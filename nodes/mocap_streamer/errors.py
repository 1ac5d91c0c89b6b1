"""The errors of the mocap readers, in one place."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path


class MocapFormatError(ValueError):
    """A mocap file (or stream) that cannot be read: names the file, the line and what was expected.

    ``path`` is the file (or a stream's description, e.g. ``tcp://host:port``), ``line`` the
    1-based line number (``None`` when the problem is not on one line) and ``reason`` the
    message without the location prefix.
    """

    def __init__(self, path: Path | str, line: int | None, reason: str) -> None:
        self.path = Path(path) if not isinstance(path, Path) else path
        self.line = line
        self.reason = reason
        location = f"{path}:{line}" if line is not None else f"{path}"
        super().__init__(f"{location}: {reason}")


class JointMapError(MocapFormatError):
    """The semantic joint map could not be resolved; ``missing`` names the semantic joints."""

    def __init__(self, path: Path | str, missing: Sequence[str], reason: str) -> None:
        self.missing = tuple(missing)
        super().__init__(path, None, reason)
