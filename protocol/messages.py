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
meaning or layout. Array fields state shape, dtype and unit beside them.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

SEMANTIC_JOINTS: tuple[str, ...] = (
    "lwrist", "rwrist", "lankle", "rankle", "head",
    "lelbow", "relbow", "lknee", "rknee", "chest",
)
"""The joints the features use, in feature order: 4 end-effectors and the head, then
elbows, knees and chest."""

END_EFFECTORS = 5
"""``SEMANTIC_JOINTS[:END_EFFECTORS]`` are the end-effectors and the head (the 5-joint sets)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Skeleton:
    """A kinematic tree with a rest pose and the semantic joint map the features need."""

    TYPE: ClassVar[str] = "Skeleton"
    VERSION: ClassVar[int] = 1

    name: str                   # where it came from, e.g. "cmu_asfamc/02/02.asf"
    joint_names: tuple[str, ...]  # J names; parents come before their children
    parents: np.ndarray         # (J,) int32, parent index, -1 for the root at index 0
    offsets: np.ndarray         # (J, 3) float64, metres, joint origin in the parent's frame
    rest_rotations: np.ndarray  # (J, 4) float64, wxyz, joint frame in the parent's frame at rest
    semantic: np.ndarray        # (10,) int32, joint index for each of SEMANTIC_JOINTS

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
    root_position: np.ndarray   # (3,) float64, metres, world frame
    rotations: np.ndarray       # (J, 4) float64, wxyz, local joint rotations


FEATURE_SETS: dict[str, int] = {
    "C3": 3, "T5": 5, "T10": 10, "T15": 15, "T30": 30,
    "P15": 15, "P30": 30, "J15": 15, "J30": 30,
}
"""Feature set name -> dimension, as the paper names them (see ``feature_vector``)."""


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
    com: np.ndarray             # (3,) float64, metres, centre of mass (C3)
    torques: np.ndarray         # (10, 3) float64, N·m/kg, at SEMANTIC_JOINTS
    positions: np.ndarray       # (10, 3) float64, metres, at SEMANTIC_JOINTS
    rotations: np.ndarray       # (10, 3) float64, radians, rotation vectors of local rotations
    contact_force: np.ndarray   # (3,) float64, N/kg, total ground reaction force, heading frame
    residual: np.ndarray        # (6,) float64, root force (N/kg) and moment (N·m/kg) unexplained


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
    if name in ("T5", "T10"):
        return np.asarray(np.linalg.norm(features.torques[:size], axis=1), dtype=np.float64)
    source = {"T": features.torques, "P": features.positions, "J": features.rotations}[kind]
    return np.asarray(source[: size // 3], dtype=np.float64).reshape(size)


# ---- index service (/index/knn, /index/segment): requests and replies -----------------

def _no_motions() -> np.ndarray:
    return np.zeros(0, dtype=np.int32)


@dataclass(frozen=True, slots=True, kw_only=True)
class KnnRequest:
    """Batch k-nearest-neighbour query against the index (service ``/index/knn``).

    Queries are raw features (the server applies the database's scaling). Exclusions leave
    motions or subjects out of the answer (leave-one-subject-out); ``filter`` names the
    filter the query features were made with and is refused when it differs from the
    database's ("" skips the check).
    """

    TYPE: ClassVar[str] = "KnnRequest"
    VERSION: ClassVar[int] = 2

    request_id: int
    feature_set: str            # a key of FEATURE_SETS
    k: int                      # neighbours per query, >= 1
    queries: np.ndarray         # (N, D) float32, D = FEATURE_SETS[feature_set]
    deadline_ns: int            # wall-clock time after which the answer is useless
    exclude_motions: np.ndarray = field(default_factory=_no_motions)  # (E,) int32, motion ids
    exclude_subjects: tuple[str, ...] = ()  # subject names
    filter: str = ""            # "zero-phase", "causal" or "" (unchecked)


@dataclass(frozen=True, slots=True, kw_only=True)
class KnnReply:
    """Answer to a KnnRequest; ``error`` is empty on success. Rows are global database rows
    (``motions.csv`` maps them to motion and frame, see the index server's client)."""

    TYPE: ClassVar[str] = "KnnReply"
    VERSION: ClassVar[int] = 1

    request_id: int
    distances: np.ndarray       # (N, k) float32, inf where fewer than k poses exist
    rows: np.ndarray            # (N, k) int64, database pose rows, -1 where missing
    error: str


@dataclass(frozen=True, slots=True, kw_only=True)
class SegmentRequest:
    """The raw features of frames ``start .. stop - 1`` of one motion (``/index/segment``)."""

    TYPE: ClassVar[str] = "SegmentRequest"
    VERSION: ClassVar[int] = 1

    request_id: int
    feature_set: str            # a key of FEATURE_SETS
    motion: int                 # motion index (row of motions.csv)
    start: int                  # first frame, >= 0
    stop: int                   # one past the last frame, <= the motion's frames


@dataclass(frozen=True, slots=True, kw_only=True)
class SegmentReply:
    """Answer to a SegmentRequest; ``error`` is empty on success."""

    TYPE: ClassVar[str] = "SegmentReply"
    VERSION: ClassVar[int] = 1

    request_id: int
    motion: int
    start: int
    features: np.ndarray        # (N, D) float32, raw features, N = stop - start
    error: str


# ---- end of the index service block --------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class Match:
    """The best database motions for the recent window of a stream."""

    TYPE: ClassVar[str] = "Match"
    VERSION: ClassVar[int] = 1

    clip: str                   # the query stream
    frame: int                  # last query frame of the window
    time_ns: int
    motions: tuple[str, ...]    # M database motion names, best first
    labels: tuple[str, ...]     # M class labels ("" when unknown)
    scores: np.ndarray          # (M,) float32, distance S, lower is closer
    spans: np.ndarray           # (M, 2) int32, first and last aligned database frame


@dataclass(frozen=True, slots=True, kw_only=True)
class Status:
    """A node's heartbeat on ``/status``."""

    TYPE: ClassVar[str] = "Status"
    VERSION: ClassVar[int] = 1

    node: str                   # fully qualified node name
    pid: int
    uptime_s: float
    received: int
    sent: int
    dropped: int
    malformed: int
    state: str                  # "starting", "running", "stopping"
    detail: str                 # free text, e.g. the last error


Message = (Skeleton | Pose | Features | KnnRequest | KnnReply | SegmentRequest | SegmentReply
           | Match | Status)

MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.TYPE: cls for cls in (Skeleton, Pose, Features, KnnRequest, KnnReply, SegmentRequest,
                              SegmentReply, Match, Status)
}
