"""The Pose frame in C (protocol/_posecodec.c); protocol.codec calls it."""

from typing import Any

import numpy as np

from protocol.messages import Pose
from protocol.schema import Header

LAYOUT: tuple[tuple[Any, ...], ...]

def setup(pose: type[Pose], header: type[Header], descriptors: tuple[Any, ...],
          float64: np.dtype[Any], zero_copy_bytes: int, /) -> None: ...
def pose_frame(topic: str | None, seq: int, stamp_ns: int, source: str, pose: object,
               longest: int, most: int, /) -> bytes | None: ...
def read_pose(frame: object, bus: bool, longest: int,
              most: int, /) -> tuple[Any, Header, Pose] | None: ...
