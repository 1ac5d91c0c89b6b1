"""Per-frame features from inverse dynamics, and the choice of output frames.

Layout (the paper's feature sets, `protocol.messages.FEATURE_SETS`; ``SEMANTIC_JOINTS`` order
``lwrist rwrist lankle rankle head lelbow relbow lknee rknee chest``):

- ``C3``: centre of mass minus the root position, in the heading frame (x, y, z), metres.
- ``T5``/``T10``: torque magnitudes at the first 5/all 10 semantic joints, N·m/kg.
- ``T15``/``T30``: their 3D torques, joint-major (x, y, z per joint), each in the joint's own
  frame, N·m/kg.
- ``P15``/``P30``: joint positions minus the root position, heading frame, joint-major, m.
- ``J15``/``J30``: the joints' local rotations as rotation vectors, joint-major, radians.

Which torque represents a semantic joint: the torque *at that joint itself*, i.e. of the
joint's own ball joint, the moment the parent segment applies to the joint's subtree about
the joint centre: ``lwrist`` is the wrist (forearm -> hand), ``lankle`` the ankle (shank ->
foot), ``lelbow``/``lknee`` the elbow and knee, ``head`` the joint between neck and head
(ASF ``head``, BVH ``head``/``Head``: neck -> head) and ``chest`` the joint into the chest
(ASF ``thorax``: upper back -> thorax). A semantic joint without a ball joint of its own (an
end site or rigid small bone) takes its nearest moving ancestor's.

**Heading frame**: x forward, y left, z up, with the root's yaw about world Z removed. The
yaw is that of the body frame (forward from the pelvis' left-right axis and the trunk's up
axis, `BodyModel.heading_axes`) projected on the ground, using the forward axis and the
left axis turned by -90° together, so it stays defined lying on the back or the side.

**Output frames** (`output_selection`): output tick ``k`` is at ``k / rate`` seconds of
capture time; input frame ``n`` covers ``[(t[n-1] + t[n]) / 2, (t[n] + t[n+1]) / 2)`` (the
first and last frames extend half an input period) and is emitted, as output frame ``k``
(the first tick it covers), when it covers a tick. So each output frame is the input frame
nearest its tick (no interpolation; the low-pass filter keeps the features band-limited
well below the output Nyquist rate), its ``time_ns`` is that input frame's capture time,
and 120 Hz -> 30 Hz takes every 4th frame. An input rate at or below the output rate emits
every frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from protocol.messages import FEATURE_JOINTS, FEATURE_SETS

from .dynamics import FrameDynamics, heading_yaw
from .model import BodyModel


@dataclass(frozen=True, slots=True, kw_only=True)
class FrameFeatures:
    """Features of ``T`` input frames (see the module docstring for frames and units)."""

    com: np.ndarray             # (T, 3) m, heading frame, root-relative
    torques: np.ndarray         # (T, 10, 3) N·m/kg, joint frames
    torques_heading: np.ndarray  # (T, 10, 3) N·m/kg, the same torques in the heading frame
    positions: np.ndarray       # (T, 10, 3) m, heading frame, root-relative
    rotations: np.ndarray       # (T, 10, 3) rad, rotation vectors of local rotations
    contact_force: np.ndarray   # (T, 3) N/kg, total ground reaction force, heading frame
    residual: np.ndarray        # (T, 6) N/kg and N·m/kg, heading frame
    point_forces: np.ndarray    # (T, C, 3) N/kg, per contact point, heading frame
    weights: np.ndarray         # (T, C) contact weights
    yaw: np.ndarray             # (T,) rad, heading removed


def _unyaw(yaw: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Rotate world vectors ``(T, ..., 3)`` by ``-yaw`` about Z."""
    cos, sin = np.cos(yaw), np.sin(yaw)
    shape = (len(yaw),) + (1,) * (vectors.ndim - 2)
    cos, sin = cos.reshape(shape), sin.reshape(shape)
    out = np.empty_like(vectors)
    out[..., 0] = cos * vectors[..., 0] + sin * vectors[..., 1]
    out[..., 1] = -sin * vectors[..., 0] + cos * vectors[..., 1]
    out[..., 2] = vectors[..., 2]
    return out


def frame_features(body: BodyModel, qpos: np.ndarray, dyn: FrameDynamics) -> FrameFeatures:
    """Features of frames from their filtered ``qpos (T, nq)`` and inverse dynamics."""
    frames = len(qpos)
    mass = body.mass_kg
    yaw = heading_yaw(dyn.root_rotation, body.heading_axes)
    root = dyn.root_position
    semantic_ball = body.semantic_ball
    has = semantic_ball >= 0
    torques = np.zeros((frames, len(semantic_ball), 3))
    torques[:, has] = dyn.torques[:, semantic_ball[has]] / mass
    world = np.zeros_like(torques)
    world[:, has] = (dyn.ball_rotation[:, semantic_ball[has]] @ torques[:, has, :, None])[..., 0]
    rotations = np.zeros((frames, len(semantic_ball), 3))
    joints = body.skeleton.semantic
    own = has & body.anatomy.moving[joints] & (np.asarray(body.skeleton.parents)[joints] >= 0)
    if frames and own.any():
        columns = body.ball_qpos[semantic_ball[own]][:, None] + np.arange(4)
        quats = qpos[:, columns].reshape(-1, 4)
        rotations[:, own] = Rotation.from_quat(quats, scalar_first=True).as_rotvec().reshape(
            frames, -1, 3
        )
    residual = np.concatenate(
        [_unyaw(yaw, dyn.residual[:, 0:3]), _unyaw(yaw, dyn.residual[:, 3:6])], axis=1
    )
    return FrameFeatures(
        com=_unyaw(yaw, dyn.com - root),
        torques=torques,
        torques_heading=_unyaw(yaw, world),
        positions=_unyaw(yaw, dyn.semantic_position - root[:, None, :]),
        rotations=rotations,
        contact_force=_unyaw(yaw, dyn.forces.sum(axis=1)) / mass,
        residual=residual / mass,
        point_forces=_unyaw(yaw, dyn.forces) / mass,
        weights=dyn.weights,
        yaw=yaw,
    )


def output_selection(times_ns: np.ndarray, rate_hz: float, input_rate_hz: float,
                     *, previous_ns: int | None = None, next_ns: int | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Which input frames are output frames, and their output frame numbers.

    Parameters
    ----------
    times_ns : (T,) array_like of int
        Capture times of consecutive input frames.
    rate_hz : float
        Output rate.
    input_rate_hz : float
        Nominal input rate, for the half periods before the first and after the last frame.
    previous_ns, next_ns : int, optional
        Capture times of the frames just before and after ``times_ns`` (the live node knows
        them); absent means the stream starts or ends there.

    Returns
    -------
    selected : (T,) ndarray of bool
    ticks : (T,) ndarray of int64
        The output frame number of each frame (meaningful where selected).
    """
    times = np.asarray(times_ns, dtype=np.float64)
    half = 0.5e9 / input_rate_hz
    before = np.empty_like(times)
    after = np.empty_like(times)
    if len(times):
        before[0] = times[0] - half if previous_ns is None else 0.5 * (previous_ns + times[0])
        after[-1] = times[-1] + half if next_ns is None else 0.5 * (times[-1] + next_ns)
        before[1:] = 0.5 * (times[:-1] + times[1:])
        after[:-1] = before[1:]
    period = 1e9 / rate_hz
    ticks = np.ceil(before / period)
    return ticks * period < after, ticks.astype(np.int64)


def feature_matrix(features: FrameFeatures, name: str) -> np.ndarray:
    """The named feature set of every frame, ``(T, FEATURE_SETS[name])`` (module layout)."""
    size = FEATURE_SETS.get(name)
    if size is None:
        raise ValueError(f"unknown feature set {name!r}; known: {', '.join(FEATURE_SETS)}")
    frames = len(features.com)
    if name == "C3":
        return features.com.copy()
    if name in ("T5", "T10"):
        return np.asarray(np.linalg.norm(features.torques[:, :size], axis=2))
    source = {"T": features.torques, "P": features.positions, "J": features.rotations}[name[0]]
    joints = FEATURE_JOINTS[name]
    return source[:, :joints].reshape(frames, size).copy()
