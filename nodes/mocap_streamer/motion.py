"""Motions on a skeleton: the `Motion` container, forward kinematics, SLERP resampling, height.

Glossary (the conventions of ``protocol/messages.py``; the readers convert to them at the file
boundary and nothing downstream converts again):

- ``T`` frames, ``J`` joints; joints are ordered parents first, the root at index 0.
- Quaternions are ``w, x, y, z`` unit quaternions (scipy's ``Rotation`` is used with
  ``scalar_first=True``).
- The world is right-handed and Z-up. Mocap sources are Y-up and face +Z at the start; the
  readers give the root the rest rotation `Y_UP_TO_Z_UP`, which maps source +Z (forward) to
  world +X, source +Y (up) to world +Z and source +X (the performer's left) to world +Y
  (x forward, y left, z up, as ROS REP 103), and express root positions in the world frame.
  No other joint is rotated: offsets stay in the source's (rest) frame.
- ``R_world[j] = R_world[parent[j]] * rest_rotations[j] * rotations[j]`` and
  ``p[j] = p[parent[j]] + R_world[parent[j]] * offsets[j]``; the root sits at the root
  position with ``R_world[0] = rest_rotations[0] * rotations[0]``.
- Lengths are metres, rates hertz, frame ``k`` of a motion is at ``k / rate_hz`` seconds.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from protocol.messages import SEMANTIC_JOINTS, Pose, Skeleton

from .limits import MAX_FRAME_JOINTS

Y_UP_TO_Z_UP = Rotation.from_matrix([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
"""Rotation from a Y-up, +Z-facing mocap frame to the Z-up, +X-facing world (see glossary)."""

_EXACT = 1e-9
"""Sample-time tolerance, in source frames, below which `resample` copies a frame exactly."""


def _readonly(array: np.ndarray) -> np.ndarray:
    array = np.ascontiguousarray(array, dtype=np.float64)
    array.flags.writeable = False
    return array


@dataclass(frozen=True, slots=True, kw_only=True)
class Motion:
    """A clip: a skeleton and its poses at a fixed rate, in the project's conventions.

    The arrays are read-only float64; ``frames >= 1``.
    """

    skeleton: Skeleton
    root_positions: np.ndarray  # (T, 3) float64, metres, world frame (Z-up)
    rotations: np.ndarray       # (T, J, 4) float64, wxyz, local joint rotations
    rate_hz: float              # frames per second
    name: str                   # clip name, e.g. "02_01"
    source: Path                # the file it was read from

    def __post_init__(self) -> None:
        joints = len(self.skeleton.joint_names)
        rotations = np.asarray(self.rotations, dtype=np.float64)
        positions = np.asarray(self.root_positions, dtype=np.float64)
        if rotations.ndim != 3 or rotations.shape[1:] != (joints, 4):
            raise ValueError(
                f"`rotations` must have shape (T, {joints}, 4), got {rotations.shape}"
            )
        if rotations.shape[0] < 1:
            raise ValueError("`rotations` must hold at least one frame, got 0")
        if positions.shape != (rotations.shape[0], 3):
            raise ValueError(
                f"`root_positions` must have shape ({rotations.shape[0]}, 3), got {positions.shape}"
            )
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"`rate_hz` must be > 0, got {self.rate_hz}")
        object.__setattr__(self, "rotations", _readonly(rotations))
        object.__setattr__(self, "root_positions", _readonly(positions))
        object.__setattr__(self, "source", Path(self.source))

    @property
    def frames(self) -> int:
        """Number of frames ``T``."""
        return int(self.rotations.shape[0])

    @property
    def duration_s(self) -> float:
        """Time from the first to the last frame, seconds."""
        return (self.frames - 1) / self.rate_hz

    def time_ns(self, frame: int) -> int:
        """Capture time of ``frame`` since the start of the clip, integer nanoseconds."""
        return round(frame * 1e9 / self.rate_hz)

    def pose(self, frame: int) -> Pose:
        """The `Pose` message of one frame (index into this motion)."""
        if not 0 <= frame < self.frames:
            raise ValueError(f"`frame` must be in [0, {self.frames}), got {frame}")
        return Pose(
            skeleton=self.skeleton.fingerprint(),
            clip=self.name,
            frame=frame,
            time_ns=self.time_ns(frame),
            root_position=self.root_positions[frame].copy(),
            rotations=self.rotations[frame].copy(),
        )

    def slice(self, start: int, stop: int | None = None) -> Motion:
        """Frames ``start`` to ``stop`` (exclusive; ``None`` for the end) as a new motion."""
        stop = self.frames if stop is None else stop
        if not 0 <= start < stop <= self.frames:
            raise ValueError(
                f"frame range [{start}, {stop}) must be non-empty and within [0, {self.frames}]"
            )
        return dataclasses.replace(
            self,
            root_positions=self.root_positions[start:stop],
            rotations=self.rotations[start:stop],
        )


def quaternions_to_rotation(quaternions: np.ndarray) -> Rotation:
    """scipy rotations of the shape ``quaternions.shape[:-1]`` from wxyz quaternions.

    Keeping the frame and joint axes (rather than flattening) lets scipy compose whole arrays
    at once, which is several times faster than composing a flat list.
    """
    return Rotation.from_quat(np.asarray(quaternions, dtype=np.float64), scalar_first=True)


def rotation_to_quaternions(rotation: Rotation) -> np.ndarray:
    """wxyz quaternions ``rotation.shape + (4,)``, float64."""
    return np.asarray(rotation.as_quat(scalar_first=True), dtype=np.float64)


def forward_kinematics(
    skeleton: Skeleton, root_positions: np.ndarray, rotations: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World positions and rotations of every joint, vectorised over frames.

    Parameters
    ----------
    skeleton : Skeleton
        The kinematic tree (offsets in metres, rest rotations wxyz).
    root_positions : (T, 3) array_like
        Root positions, metres, world frame.
    rotations : (T, J, 4) array_like
        Local joint rotations, wxyz.

    Returns
    -------
    positions : (T, J, 3) ndarray
        Joint origins in the world frame, metres.
    world_rotations : (T, J, 4) ndarray
        Joint frames in the world frame, wxyz.

    Raises
    ------
    ValueError
        If the shapes do not match the skeleton.
    """
    root_positions, rotations = skeleton.pose_arrays(root_positions, rotations)
    frames, joints = rotations.shape[:2]
    parents = skeleton.parents
    local = quaternions_to_rotation(skeleton.rest_rotations[None]) * quaternions_to_rotation(
        rotations
    )
    local_q = rotation_to_quaternions(local)
    positions = np.empty((frames, joints, 3))
    world_q = np.empty((frames, joints, 4))
    positions[:, 0] = root_positions
    world_q[:, 0] = local_q[:, 0]
    for level in skeleton.levels()[1:]:
        above = parents[level]
        parent_world = quaternions_to_rotation(world_q[:, above])
        positions[:, level] = positions[:, above] + parent_world.apply(skeleton.offsets[level])
        world_q[:, level] = rotation_to_quaternions(
            parent_world * quaternions_to_rotation(local_q[:, level])
        )
    return positions, world_q


def resample(motion: Motion, rate_hz: float) -> Motion:
    """The motion at another frame rate, by rotation interpolation (SLERP), not frame dropping.

    Output frame ``k`` is the pose at time ``k / rate_hz`` for every such time within the clip
    (``0 <= k / rate_hz <= motion.duration_s``): each joint's local rotation is interpolated
    along the shortest arc between the two neighbouring source frames and the root position
    linearly. Times that fall on a source frame (to ``1e-9`` frame) copy it exactly, so
    120 Hz -> 30 Hz returns every 4th frame unchanged.

    Raises
    ------
    ValueError
        If ``rate_hz`` is not a finite positive number, or makes more frames than
        `limits.MAX_FRAME_JOINTS` allows.
    """
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"`rate_hz` must be > 0, got {rate_hz}")
    if rate_hz == motion.rate_hz or motion.frames == 1:
        return dataclasses.replace(motion, rate_hz=float(rate_hz))
    count = math.floor(motion.duration_s * rate_hz + _EXACT) + 1
    joints = len(motion.skeleton.joint_names)
    if count * joints > MAX_FRAME_JOINTS:
        raise ValueError(
            f"`rate_hz` {rate_hz:g} makes {count} frames of {joints} joints, more than "
            f"{MAX_FRAME_JOINTS} frame-joints (the limit)"
        )
    source_frame = np.arange(count) * (motion.rate_hz / rate_hz)
    before = np.minimum(np.floor(source_frame + _EXACT).astype(np.int64), motion.frames - 1)
    fraction = source_frame - before
    fraction[np.abs(fraction) < _EXACT] = 0.0
    after = np.minimum(before + 1, motion.frames - 1)
    positions, rotations = interpolate_poses(
        motion.root_positions[before],
        motion.rotations[before],
        motion.root_positions[after],
        motion.rotations[after],
        fraction,
    )
    return dataclasses.replace(
        motion, root_positions=positions, rotations=rotations, rate_hz=float(rate_hz)
    )


def interpolate_poses(
    start_positions: np.ndarray,
    start_rotations: np.ndarray,
    end_positions: np.ndarray,
    end_rotations: np.ndarray,
    fraction: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Poses between pairs of poses: SLERP (shortest arc) for rotations, linear for positions.

    Parameters
    ----------
    start_positions, end_positions : (N, 3) array_like
        Root positions, metres.
    start_rotations, end_rotations : (N, J, 4) array_like
        Local rotations, wxyz.
    fraction : (N,) array_like
        0 gives the start pose (copied exactly), 1 the end pose.

    Returns
    -------
    positions : (N, 3) ndarray
    rotations : (N, J, 4) ndarray
    """
    start_rotations = np.asarray(start_rotations, dtype=np.float64)
    start_positions = np.asarray(start_positions, dtype=np.float64)
    fraction = np.asarray(fraction, dtype=np.float64)
    start = quaternions_to_rotation(start_rotations)
    end = quaternions_to_rotation(end_rotations)
    arc = (start.inv() * end).as_rotvec() * fraction[:, None, None]
    rotations = rotation_to_quaternions(start * Rotation.from_rotvec(arc))
    exact = fraction == 0.0
    rotations[exact] = start_rotations[exact]
    weight = fraction[:, None]
    positions = (1.0 - weight) * start_positions + weight * np.asarray(end_positions)
    positions[exact] = start_positions[exact]
    return positions, rotations


def standing_height(skeleton: Skeleton) -> float:
    """Standing height from bone lengths, in the offsets' units (metres for a `Motion`).

    Defined as the mean over the two ankles of the bone-length path from the ankle up to the
    head joint, plus the longest chain of bones below the head (the top of the skull, an end
    site in every source). Measured along bones it depends neither on the rest pose (Bandai's
    bones lie along its local X axis) nor on the motion (lying-down clips); it leaves out the
    ankle's height above the sole and includes the pelvis' lateral hip offsets, which roughly
    cancel.
    """
    index = dict(zip(SEMANTIC_JOINTS, np.asarray(skeleton.semantic).tolist(), strict=True))
    distance = skeleton.root_distances()
    head = index["head"]
    skull = max((distance[j] - distance[head] for j in skeleton.descendants(head)), default=0.0)
    legs = [
        distance[ankle] + distance[head] - 2.0 * distance[skeleton.common_ancestor(ankle, head)]
        for ankle in (index["lankle"], index["rankle"])
    ]
    return float(np.mean(legs) + skull)
