"""What the mocap readers accept: sizes, counts and ranges beyond which an input is refused.

Files and live streams come from other people, so every reader checks these before the numbers
reach kinematics or the estimator; a refusal is a `MocapFormatError` naming the file (or
stream) and line. `MAX_JOINTS` and `MAX_DEPTH` (end sites included; the root alone is depth 1)
are the `Skeleton`'s own, and every skeleton a reader makes passes `Skeleton.check`
(`checked`), so no reader makes a skeleton its consumers refuse. The values leave a wide
margin over the shared data folder (at most 57 joints, depth 11, 4 MB and 110,000 lines per
file, frame times 1/480 to 1/30 s).
"""

from __future__ import annotations

from pathlib import Path

from protocol.messages import MAX_DEPTH, MAX_JOINTS, Skeleton

from .errors import MocapFormatError

__all__ = [
    "MAX_ABS_VALUE", "MAX_DEPTH", "MAX_FILE_BYTES", "MAX_FRAME_JOINTS", "MAX_FRAME_TIME_S",
    "MAX_HEADER_BYTES", "MAX_JOINTS", "MAX_LENGTH_UNIT", "MAX_LINES", "MAX_LINE_BYTES",
    "MAX_RATE_HZ", "MIN_FRAME_TIME_S", "MIN_LENGTH_UNIT", "MIN_RATE_HZ", "checked",
]

MAX_FILE_BYTES = 32 << 20
"""Largest mocap file, in bytes as read; for ``.gz`` files the decompressed size."""

MAX_LINES = 2_000_000
"""Most lines in a mocap file (a real AMC file has about 30 per frame)."""

MAX_FRAME_JOINTS = 4_000_000
"""Most frames times joints in one motion, after resampling too (its rotations take 32 bytes
each; the shared data's largest clip has 0.2 million)."""

MIN_FRAME_TIME_S = 1e-4
"""Shortest BVH ``Frame Time`` (10 kHz)."""

MAX_FRAME_TIME_S = 1.0
"""Longest BVH ``Frame Time`` (1 Hz)."""

MIN_RATE_HZ = 1.0 / MAX_FRAME_TIME_S
"""Lowest frame rate of any clip or stream, Hz (an AMC's rate too)."""

MAX_RATE_HZ = 1.0 / MIN_FRAME_TIME_S
"""Highest frame rate of any clip or stream, Hz."""

MAX_ABS_VALUE = 1e6
"""Largest magnitude of any number in a file: offsets, lengths and positions in file units,
angles in degrees or radians."""

MIN_LENGTH_UNIT = 1e-3
"""Smallest ASF ``:units length`` (metres per unit is ``0.0254 / length``)."""

MAX_LENGTH_UNIT = 1e3
"""Largest ASF ``:units length``."""

MAX_LINE_BYTES = 1 << 20
"""Longest line of a live BVH stream; a longer one is refused and dropped to its end."""

MAX_HEADER_BYTES = 4 << 20
"""Largest HIERARCHY of a live BVH stream, from ``HIERARCHY`` to ``Frame Time``."""


def checked(skeleton: Skeleton, *, path: Path | str) -> Skeleton:
    """``skeleton`` if `Skeleton.check` accepts it, else a `MocapFormatError` naming the file."""
    try:
        skeleton.check()
    except ValueError as error:
        raise MocapFormatError(path, None, str(error)) from error
    return skeleton
