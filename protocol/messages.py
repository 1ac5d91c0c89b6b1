"""Typed messages: everything that travels between torquematch processes.

Conventions (the whole project follows them; conversions happen at the input boundary):

- Units are SI: metres, kilograms, seconds, newtons, newton-metres. Torques and forces in
  features are divided by body mass (N·m/kg, N/kg).
- Time stamps are integer nanoseconds. ``time_ns`` fields are capture times measured from the
  start of a clip or stream; envelope stamps (``codec.Header.stamp_ns``) are wall-clock.
- Quaternions are ``w, x, y, z`` (MuJoCo's order), unit norm.
- The world frame is right-handed and Z-up (gravity along -Z), as in MuJoCo. Readers of
  Y-up mocap rotate into it by giving the root a rest rotation.
- A joint's world rotation is ``R_world[j] = R_world[parent[j]] * rest_rotations[j] * rotations[j]``
  and its world position ``p[j] = p[parent[j]] + R_world[parent[j]] * offsets[j]``; the root
  (index 0, parent -1) sits at ``Pose.root_position`` with ``R_world[0] = rest_rotations[0] *
  rotations[0]``. Joints without children are end sites: their rotation is always identity.

Every message class carries ``TYPE`` and ``VERSION``; bump ``VERSION`` when a field changes
meaning or layout. Array fields declare their wire dtype and shape with `Array` (the codec
derives its tables from these declarations, `protocol.schema`), and state the unit beside
them; ``tuple[str, ...]`` fields declare their length with `Strings`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Annotated, ClassVar

import numpy as np

SEMANTIC_JOINTS: tuple[str, ...] = (
    "lwrist", "rwrist", "lankle", "rankle", "head",
    "lelbow", "relbow", "lknee", "rknee", "chest",
)
"""The joints the features use, in feature order: 4 end-effectors and the head, then
elbows, knees and chest."""

END_EFFECTORS = 5
"""``SEMANTIC_JOINTS[:END_EFFECTORS]`` are the end-effectors and the head (the 5-joint sets)."""

_SEMANTIC = len(SEMANTIC_JOINTS)


@dataclass(frozen=True, slots=True)
class Array:
    """The wire form of an array field: a little-endian numpy dtype string (``"<f8"``) and
    a shape whose str dimensions are symbols (``"J"`` joints) that must take one value
    across the fields of a message."""

    dtype: str
    shape: tuple[int | str, ...]


@dataclass(frozen=True, slots=True)
class Strings:
    """The wire form of a ``tuple[str, ...]`` field: its length is the symbol ``length``."""

    length: str


@dataclass(frozen=True, slots=True, kw_only=True)
class Skeleton:
    """A kinematic tree with a rest pose and the semantic joint map the features need."""

    TYPE: ClassVar[str] = "Skeleton"
    VERSION: ClassVar[int] = 1

    name: str                   # where it came from, e.g. "cmu_asfamc/02/02.asf"
    joint_names: Annotated[tuple[str, ...], Strings("J")]  # parents come before children
    parents: Annotated[np.ndarray, Array("<i4", ("J",))]  # parent index, -1 for the root (0)
    offsets: Annotated[np.ndarray, Array("<f8", ("J", 3))]  # metres, origin in parent's frame
    rest_rotations: Annotated[np.ndarray, Array("<f8", ("J", 4))]  # wxyz, in parent's frame
    semantic: Annotated[np.ndarray, Array("<i4", (_SEMANTIC,))]  # index of SEMANTIC_JOINTS[i]

    def fingerprint(self) -> str:
        """A short content hash; poses and features name their skeleton by it."""
        digest = hashlib.blake2b(digest_size=8)
        digest.update("\0".join(self.joint_names).encode())
        for array in (self.parents, self.offsets, self.rest_rotations, self.semantic):
            digest.update(np.ascontiguousarray(array).tobytes())
        return digest.hexdigest()

    def pose_arrays(self, root_positions: np.ndarray,
                    rotations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A pose sequence of this skeleton, ``root_positions`` (T, 3) metres and
        ``rotations`` (T, J, 4) wxyz, as C-contiguous float64 arrays; ``ValueError``
        naming the argument and its shape if either does not fit."""
        joints = len(self.joint_names)
        rotations = np.ascontiguousarray(rotations, dtype=np.float64)
        root_positions = np.ascontiguousarray(root_positions, dtype=np.float64)
        if rotations.ndim != 3 or rotations.shape[1:] != (joints, 4):
            raise ValueError(
                f"`rotations` must have shape (T, {joints}, 4) for skeleton {self.name!r}, "
                f"got {rotations.shape}"
            )
        if root_positions.shape != (rotations.shape[0], 3):
            raise ValueError(
                f"`root_positions` must have shape ({rotations.shape[0]}, 3), "
                f"got {root_positions.shape}"
            )
        return root_positions, rotations


@dataclass(frozen=True, slots=True, kw_only=True)
class Pose:
    """One instant of a motion on a skeleton."""

    TYPE: ClassVar[str] = "Pose"
    VERSION: ClassVar[int] = 1

    skeleton: str               # Skeleton.fingerprint() of the skeleton it moves
    clip: str                   # name of the clip or live source
    frame: int                  # frame index within the clip, at the published rate
    time_ns: int                # capture time since the start of the clip, ns
    root_position: Annotated[np.ndarray, Array("<f8", (3,))]  # metres, world frame
    rotations: Annotated[np.ndarray, Array("<f8", ("J", 4))]  # wxyz, local joint rotations


FEATURE_JOINTS: dict[str, int] = {
    "C3": 0, "T5": END_EFFECTORS, "T10": _SEMANTIC, "T15": END_EFFECTORS, "T30": _SEMANTIC,
    "P15": END_EFFECTORS, "P30": _SEMANTIC, "J15": END_EFFECTORS, "J30": _SEMANTIC,
}
"""Feature set name (as the paper names them) -> how many of ``SEMANTIC_JOINTS`` it covers,
the first ones (0 for ``C3``, the centre of mass)."""

FEATURE_SETS: dict[str, int] = {
    name: 3 if joints == 0 else joints if name in ("T5", "T10") else 3 * joints
    for name, joints in FEATURE_JOINTS.items()
}
"""Feature set name -> dimension: ``C3`` is x, y, z; ``T5``/``T10`` one torque magnitude
per joint; the others x, y, z per joint, joint-major (see ``feature_vector``)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Features:
    """Per-pose features from inverse dynamics and kinematics (the paper's feature sets).

    Positions and the centre of mass are root-relative and heading-normalised (the root's
    yaw removed). Torques are the 3D joint torques at ``SEMANTIC_JOINTS`` in each joint's own
    frame, divided by body mass.
    """

    TYPE: ClassVar[str] = "Features"
    VERSION: ClassVar[int] = 1

    skeleton: str               # Skeleton.fingerprint()
    clip: str
    frame: int                  # output frame index
    time_ns: int                # capture time of this frame, ns
    com: Annotated[np.ndarray, Array("<f8", (3,))]  # metres, centre of mass (C3)
    torques: Annotated[np.ndarray, Array("<f8", (_SEMANTIC, 3))]  # N·m/kg, SEMANTIC_JOINTS
    positions: Annotated[np.ndarray, Array("<f8", (_SEMANTIC, 3))]  # metres, SEMANTIC_JOINTS
    rotations: Annotated[np.ndarray, Array("<f8", (_SEMANTIC, 3))]  # radians, rotation vectors
    contact_force: Annotated[np.ndarray, Array("<f8", (3,))]  # N/kg, ground force, heading frame
    residual: Annotated[np.ndarray, Array("<f8", (6,))]  # root force N/kg, moment N·m/kg


def feature_vector(features: Features, name: str) -> np.ndarray:
    """The named feature set of one pose as a flat float64 vector of ``FEATURE_SETS[name]``.

    Layout: ``C3`` is x, y, z; ``T5``/``T10`` are torque magnitudes in ``SEMANTIC_JOINTS``
    order; ``T15``/``P15``/``J15`` are the first 5 joints' x, y, z triples and the ``*30``
    sets all 10, joint-major.
    """
    if name == "C3":
        return np.asarray(features.com, dtype=np.float64).reshape(3)
    kind, size = name[:1], FEATURE_SETS.get(name)
    if size is None:
        raise ValueError(f"unknown feature set {name!r}; known: {', '.join(FEATURE_SETS)}")
    joints = FEATURE_JOINTS[name]
    if name in ("T5", "T10"):
        return np.asarray(np.linalg.norm(features.torques[:joints], axis=1), dtype=np.float64)
    source = {"T": features.torques, "P": features.positions, "J": features.rotations}[kind]
    return np.asarray(source[:joints], dtype=np.float64).reshape(size)


@dataclass(frozen=True, slots=True, kw_only=True)
class KnnRequest:
    """Batch k-nearest-neighbour query against the index (service ``/index/knn``)."""

    TYPE: ClassVar[str] = "KnnRequest"
    VERSION: ClassVar[int] = 1

    request_id: int
    feature_set: str            # a key of FEATURE_SETS
    k: int                      # neighbours per query, >= 1
    queries: Annotated[np.ndarray, Array("<f4", ("N", "D"))]  # D = FEATURE_SETS[feature_set]
    deadline_ns: int            # wall-clock time after which the answer is useless


@dataclass(frozen=True, slots=True, kw_only=True)
class KnnReply:
    """Answer to a KnnRequest; ``error`` is empty on success."""

    TYPE: ClassVar[str] = "KnnReply"
    VERSION: ClassVar[int] = 1

    request_id: int
    distances: Annotated[np.ndarray, Array("<f4", ("N", "k"))]  # inf where fewer than k exist
    rows: Annotated[np.ndarray, Array("<i8", ("N", "k"))]  # database pose rows, -1 if missing
    error: str


@dataclass(frozen=True, slots=True, kw_only=True)
class Match:
    """The best database motions for the recent window of a stream."""

    TYPE: ClassVar[str] = "Match"
    VERSION: ClassVar[int] = 1

    clip: str                   # the query stream
    frame: int                  # last query frame of the window
    time_ns: int
    motions: Annotated[tuple[str, ...], Strings("M")]  # database motion names, best first
    labels: Annotated[tuple[str, ...], Strings("M")]  # class labels ("" when unknown)
    scores: Annotated[np.ndarray, Array("<f4", ("M",))]  # distance S, lower is closer
    spans: Annotated[np.ndarray, Array("<i4", ("M", 2))]  # first, last aligned database frame


@dataclass(frozen=True, slots=True, kw_only=True)
class Status:
    """A node's heartbeat on ``/status``."""

    TYPE: ClassVar[str] = "Status"
    VERSION: ClassVar[int] = 2

    node: str                   # fully qualified node name
    pid: int
    uptime_s: float
    received: int
    sent: int
    dropped: int
    malformed: int
    rejected: int = 0           # refused by a callback (`protocol.node.Rejected`)
    errors: int = 0             # exceptions raised by callbacks: bugs
    state: str                  # "starting", "running", "stopping"
    detail: str                 # free text, e.g. the last error


Message = Skeleton | Pose | Features | KnnRequest | KnnReply | Match | Status

MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.TYPE: cls for cls in (Skeleton, Pose, Features, KnnRequest, KnnReply, Match, Status)
}
