"""The torque estimator's pipeline: poses in, features out, offline (`estimate`) or live
(`StreamEstimator`), with the same numbers for the same filter mode.

Scheme: filtering and finite differences run at the input rate over every input frame;
inverse dynamics, contact and features are evaluated at the *output* frames only (default
30 Hz, chosen as in `features.output_selection`). Every stage after the differences is
memoryless (a frame's features depend on its filtered pose, velocity and acceleration
alone), so this is exactly what evaluating every input frame and keeping the output ones
would give, at a fraction of the cost; ask for the input rate to get every frame.

Input frames with non-finite or huge numbers or zero quaternions (`valid_frames`) are skipped
(counted); the next valid frame restarts the segment (see `dynamics`), as does any other gap.
Output frames whose motion no ground contact can explain (`IMPLAUSIBLE_BW`) are counted
(`FeatureTrack.implausible`): a glitch the segmentation did not catch.

Live lag: a frame's features are computed when the next frame arrives (central
differences), so `StreamEstimator.push` returns the features of the *previous* input frame:
one input frame of processing lag, always. The causal Butterworth filter also delays the
signal itself by its group delay, about ``0.225 / cutoff_hz`` seconds at low frequency for
the default 2nd order (37 ms, 4.5 frames at 120 Hz, at 6 Hz).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from protocol.messages import FEATURE_SETS, SEMANTIC_JOINTS

from .dynamics import (
    EstimatorConfig,
    InverseDynamics,
    Smoother,
    Stopwatch,
    jump_starts,
    quaternion_columns,
    segment_bounds,
    segment_kinematics,
)
from .features import FrameFeatures, feature_matrix, frame_features, output_selection
from .model import GRAVITY, BodyModel, qpos_from_poses

CHUNK = 4096
"""Frames per inverse-dynamics batch (bounds memory on long clips)."""

MAX_ROOT_M = 1e4
"""Largest root coordinate of a valid frame, metres."""

SHARP_EXPLAINED_BW = 0.5
"""Largest residual root force, body weights, at which an impact window keeps the sharp
cut-off: where the sharper band is the impact's own, the ground explains it closely (the
simulated drops' largest residual is 0.25 BW, the hop's 0.48); where it is marker noise,
not (MHAD s02's jumping jacks at 480 Hz: their knee went from 8.0 to 9.9 N·m/kg when the
sharp cut-off was judged by `IMPLAUSIBLE_BW`)."""

IMPLAUSIBLE_BW = 1.0
"""Residual root force, body weights, above which a frame's motion is not physical: the
ground at the body's points cannot supply it (a mocap glitch such as HDM05 dg
lieDownFloor 014's knee flip, which the data README names)."""

QUATERNION_NORMS = (1e-6, 1e6)
"""Exclusive bounds on the norm of a valid frame's quaternions (they are normalised on use)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class FeatureTrack:
    """Features of a clip's output frames."""

    frame: np.ndarray           # (N,) int64, output frame numbers (ticks of the output rate)
    time_ns: np.ndarray         # (N,) int64, capture times of the input frames used
    input_frame: np.ndarray     # (N,) int64, their index in the input
    features: FrameFeatures     # N rows
    input_frames: int           # input frames given
    skipped: int                # input frames skipped as non-finite
    segments: int               # segments the input was split into (1 without glitches)
    implausible: int            # output frames no ground can explain (`IMPLAUSIBLE_BW`)


def implausible_frames(features: FrameFeatures) -> int:
    """Frames whose residual root force exceeds `IMPLAUSIBLE_BW`."""
    residual = np.linalg.norm(features.residual[:, 0:3], axis=1) / GRAVITY
    return int((residual > IMPLAUSIBLE_BW).sum())


def valid_frames(body: BodyModel, root_positions: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """``(T,)`` bool: the frame's root coordinates are finite and within `MAX_ROOT_M`, and
    the quaternions of every moving joint finite with norms within `QUATERNION_NORMS`."""
    moving = np.flatnonzero(body.anatomy.moving)
    quats = rotations[:, moving]
    with np.errstate(over="ignore", invalid="ignore"):
        norms = np.linalg.norm(quats, axis=2)
        return np.asarray(
            (np.abs(root_positions) <= MAX_ROOT_M).all(axis=1)
            & np.isfinite(quats).all(axis=(1, 2))
            & ((norms > QUATERNION_NORMS[0]) & (norms < QUATERNION_NORMS[1])).all(axis=1)
        )


def _check_inputs(body: BodyModel, root_positions: np.ndarray, rotations: np.ndarray,
                  rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    root_positions, rotations = body.skeleton.pose_arrays(root_positions, rotations)
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"`rate_hz` must be > 0, got {rate_hz}")
    return root_positions, rotations


def _empty_features(contacts: int) -> FrameFeatures:
    zeros = np.zeros
    return FrameFeatures(
        com=zeros((0, 3)), torques=zeros((0, 10, 3)), torques_heading=zeros((0, 10, 3)),
        positions=zeros((0, 10, 3)), rotations=zeros((0, 10, 3)), contact_force=zeros((0, 3)),
        residual=zeros((0, 6)), point_forces=zeros((0, contacts, 3)),
        weights=zeros((0, contacts)), yaw=zeros(0),
    )


def concatenate(parts: list[FrameFeatures], contacts: int) -> FrameFeatures:
    """Frame features stacked along the frame axis."""
    if not parts:
        return _empty_features(contacts)
    fields = FrameFeatures.__slots__
    return FrameFeatures(**{
        name: np.concatenate([getattr(p, name) for p in parts]) for name in fields
    })


def estimate(
    body: BodyModel, root_positions: np.ndarray, rotations: np.ndarray, rate_hz: float, *,
    config: EstimatorConfig | None = None, output_rate_hz: float = 30.0,
    timer: Stopwatch | None = None,
) -> FeatureTrack:
    """Features of a whole clip (see the module docstring).

    Parameters
    ----------
    body : BodyModel
        The body of the clip's skeleton (`model.build_body`).
    root_positions : (T, 3) array_like
        Metres, world frame.
    rotations : (T, J, 4) array_like
        Local joint rotations, wxyz.
    rate_hz : float
        Input frame rate; frame ``i`` is at ``i / rate_hz`` seconds.
    config : EstimatorConfig, optional
        Zero-phase filtering by default; ``causal=True`` gives the live node's numbers.
    output_rate_hz : float
        Rate of the output frames.
    timer : Stopwatch, optional
        Accumulates the seconds spent per stage.

    Raises
    ------
    ValueError
        If the shapes do not match the skeleton or a rate is not positive.
    """
    config = EstimatorConfig() if config is None else config
    if timer is not None:
        timer.start()
    root_positions, rotations = _check_inputs(body, root_positions, rotations, rate_hz)
    if not (math.isfinite(output_rate_hz) and output_rate_hz > 0):
        raise ValueError(f"`output_rate_hz` must be > 0, got {output_rate_hz}")
    total = len(rotations)
    keep = np.flatnonzero(valid_frames(body, root_positions, rotations))
    qpos = qpos_from_poses(body, root_positions[keep], rotations[keep])
    times = np.round(keep * (1e9 / rate_hz)).astype(np.int64)
    starts = jump_starts(qpos, body, rate_hz, config)
    if len(keep):
        starts[1:] |= np.diff(keep) > 1
    smoother = Smoother(body, rate_hz, config)
    filtered = np.empty_like(qpos)
    qvel = np.empty((len(qpos), body.model.nv))
    qacc = np.empty_like(qvel)
    bounds = segment_bounds(starts)
    if timer is not None:
        timer.lap("qpos_segments")
    dynamics = InverseDynamics(body, config, rate_hz=rate_hz)

    def residual_bw(q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        force = np.linalg.norm(dynamics.run(q, v, a).residual[:, 0:3], axis=1)
        return np.asarray(force / (body.mass_kg * GRAVITY))

    def residual_under(limit_bw: float) -> Callable[[np.ndarray, np.ndarray, np.ndarray],
                                                    np.ndarray]:
        def explained(q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
            return np.asarray(residual_bw(q, v, a) <= limit_bw)
        return explained

    for begin, end in bounds:
        filtered[begin:end], qvel[begin:end], qacc[begin:end] = segment_kinematics(
            smoother, qpos[begin:end], explained=residual_under(IMPLAUSIBLE_BW),
            explained_sharp=residual_under(SHARP_EXPLAINED_BW), residual=residual_bw)
    if timer is not None:
        timer.lap("filter_differences")
    selected, ticks = output_selection(times, output_rate_hz, rate_hz)
    rows = np.flatnonzero(selected)
    parts = []
    for first in range(0, len(rows), CHUNK):
        chunk = rows[first : first + CHUNK]
        dyn = dynamics.run(filtered[chunk], qvel[chunk], qacc[chunk],
                           times_s=None if config.causal else times[chunk] * 1e-9, timer=timer)
        parts.append(frame_features(body, filtered[chunk], dyn))
        if timer is not None:
            timer.lap("features")
    features = concatenate(parts, len(body.contacts))
    return FeatureTrack(
        frame=ticks[rows],
        time_ns=times[rows],
        input_frame=keep[rows],
        features=features,
        input_frames=total,
        skipped=total - len(keep),
        segments=len(bounds),
        implausible=implausible_frames(features),
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class StreamOutput:
    """Features of one output frame of a live stream."""

    frame: int                  # output frame number
    time_ns: int                # capture time of the input frame
    input_index: int            # count of valid input frames before it in the stream
    features: FrameFeatures     # one row


@dataclass(slots=True)
class _Pending:
    filtered: np.ndarray        # (nq,) filtered qpos of the frame
    time_ns: int
    index: int


class StreamEstimator:
    """The pipeline one pose at a time, with the causal filter (module docstring: lag).

    `push` a pose, get the output frames it completes (the previous input frame's, if that
    is an output frame; at a restart also the segment's last). `flush` at the end of a
    stream emits the last frame.
    """

    def __init__(self, body: BodyModel, *, rate_hz: float, config: EstimatorConfig | None = None,
                 output_rate_hz: float = 30.0) -> None:
        config = EstimatorConfig(causal=True) if config is None else config
        if not config.causal:
            raise ValueError("`config.causal` must be True for a live stream")
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"`rate_hz` must be > 0, got {rate_hz}")
        if not (math.isfinite(output_rate_hz) and output_rate_hz > 0):
            raise ValueError(f"`output_rate_hz` must be > 0, got {output_rate_hz}")
        self.body = body
        self.config = config
        self.rate_hz = float(rate_hz)
        self.output_rate_hz = float(output_rate_hz)
        self.smoother = Smoother(body, rate_hz, config)
        self.dynamics = InverseDynamics(body, config, rate_hz=rate_hz)
        self.columns = quaternion_columns(body)
        self.skipped = 0
        self.segments = 0
        self._count = 0
        self._raw: np.ndarray | None = None
        self._state: np.ndarray | None = None
        self._pending: _Pending | None = None
        self._step: np.ndarray | None = None
        self._before_ns: int | None = None
        self._gap = False
        self._step_buffer = np.zeros(body.model.nv)

    def push(self, root_position: np.ndarray, rotations: np.ndarray, time_ns: int, *,
             restart: bool = False) -> list[StreamOutput]:
        """Add one pose; ``restart`` forces a new segment (e.g. a gap in sequence numbers).

        Returns the output frames completed by this pose (zero, one or two).
        """
        root_position = np.asarray(root_position, dtype=np.float64).reshape(1, 3)
        rotations = np.asarray(rotations, dtype=np.float64)[None]
        if not valid_frames(self.body, root_position, rotations)[0]:
            self.skipped += 1
            self._gap = True
            return []
        qpos = qpos_from_poses(self.body, root_position, rotations)[0]
        outputs: list[StreamOutput] = []
        pending = self._pending
        gap = pending is not None and abs(
            (time_ns - pending.time_ns) * 1e-9 * self.rate_hz - 1.0
        ) > 0.5
        jump = self._raw is not None and bool(
            jump_starts(np.stack([self._raw, qpos]), self.body, self.rate_hz, self.config)[1]
        )
        if pending is None or self._raw is None or restart or gap or jump or self._gap:
            outputs += self._finish(next_ns=time_ns)
            filtered, self._state = self.smoother.start(qpos)
            self._raw = qpos
            self.segments += 1
        else:
            filtered, self._raw, self._state = self.smoother.step(qpos, self._raw, self._state)
            mujoco.mj_differentiatePos(
                self.body.model, self._step_buffer, 1.0 / self.rate_hz, pending.filtered, filtered
            )
            step = self._step_buffer.copy()
            if self._step is None:
                qvel, qacc = step, np.zeros_like(step)
            else:
                qvel = 0.5 * (self._step + step)
                qacc = (step - self._step) * self.rate_hz
            outputs += self._emit(pending, qvel, qacc, next_ns=time_ns)
            self._step = step
        self._pending = _Pending(filtered, int(time_ns), self._count)
        self._count += 1
        self._gap = False
        return outputs

    def flush(self) -> list[StreamOutput]:
        """End of stream: the last frame's output (one-sided differences), if it is one."""
        return self._finish(next_ns=None)

    def _finish(self, *, next_ns: int | None) -> list[StreamOutput]:
        pending = self._pending
        if pending is None:
            return []
        nv = self.body.model.nv
        qvel = self._step if self._step is not None else np.zeros(nv)
        outputs = self._emit(pending, qvel, np.zeros(nv), next_ns=next_ns)
        self._pending = None
        self._step = None
        self._raw = None
        return outputs

    def _emit(self, pending: _Pending, qvel: np.ndarray, qacc: np.ndarray, *,
              next_ns: int | None) -> list[StreamOutput]:
        selected, ticks = output_selection(
            np.array([pending.time_ns]), self.output_rate_hz, self.rate_hz,
            previous_ns=self._before_ns, next_ns=next_ns,
        )
        self._before_ns = pending.time_ns
        if not selected[0]:
            return []
        dyn = self.dynamics.run(pending.filtered[None], qvel[None], qacc[None])
        features = frame_features(self.body, pending.filtered[None], dyn)
        return [StreamOutput(
            frame=int(ticks[0]), time_ns=pending.time_ns, input_index=pending.index,
            features=features,
        )]


def track_arrays(track: FeatureTrack, body: BodyModel) -> dict[str, np.ndarray]:
    """A clip's features as named arrays (the ``torquematch features`` npz layout).

    One ``(N, D)`` float64 array per feature set (``C3``, ``T5`` ... ``J30``, layout of
    `features`), ``contact_force (N, 3)`` and ``residual (N, 6)`` (heading frame, per kg),
    ``frame``/``time_ns``/``input_frame (N,)`` int64, ``torques_heading (N, 10, 3)``,
    ``point_forces (N, C, 3)`` (N/kg, heading frame) and ``contact_weights (N, C)`` per
    contact point, ``yaw (N,)``, and the names ``contact_points (C,)`` and
    ``semantic_joints (10,)``.
    """
    f = track.features
    arrays = {name: feature_matrix(f, name) for name in FEATURE_SETS}
    arrays.update(
        contact_force=f.contact_force, residual=f.residual, frame=track.frame,
        time_ns=track.time_ns, input_frame=track.input_frame, torques_heading=f.torques_heading,
        point_forces=f.point_forces, contact_weights=f.weights, yaw=f.yaw,
        contact_points=np.array([c.name for c in body.contacts]),
        semantic_joints=np.array(SEMANTIC_JOINTS),
    )
    return arrays
