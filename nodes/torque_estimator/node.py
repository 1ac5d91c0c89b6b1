"""The torque estimator node: ``/mocap/skeleton`` and ``/mocap/pose`` in, ``/features`` out.

``torquematch run torque_estimator [--param mass_kg=70] [--param body=canonical] ...``
(parameters: `TorqueEstimatorConfig`).

- The contact solver's kernels are compiled in `setup`, before the node reports "running",
  so a streamer that waits for the estimator (``wait_for``) is not outrun by the compiler.
- A skeleton builds the body model (`model.build_body`); the periodic re-sends of the same
  skeleton (same fingerprint) change nothing, a different one flushes the stream and
  rebuilds. A skeleton the model cannot be built for is refused (counted rejected, the
  reason logged at most once per interval) before any MuJoCo work where it can be
  (`Skeleton.check`: at most `MAX_JOINTS` joints and `MAX_DEPTH` levels, finite numbers;
  then the humanoid and bone-length checks of `build_body`), and the node keeps serving the
  previous skeleton; the last refused skeleton is remembered, so its re-sends cost nothing.
- Poses of the current skeleton go through `estimator.StreamEstimator` (causal filter). The
  segment restarts, instead of differencing across the break, at a gap in the poses'
  sequence numbers, a change of clip, a frame number that does not follow, or a time step
  that is not one input period (e.g. a looping clip). Poses of another skeleton are skipped
  (they may arrive before their skeleton) and counted, as are poses with non-finite or huge
  values or zero quaternions (`estimator.valid_frames`); ``/status`` ``detail`` reports the
  counts. A pose whose rotations do not have the skeleton's shape is refused (rejected).
- The input rate is `TorqueEstimatorConfig.input_rate_hz`, or, when that is 0, measured from
  the first two poses of each clip (to 1 mHz); a measured rate outside `MIN_RATE_HZ` to
  `MAX_RATE_HZ` refuses the pose and measures again from the next two.
- Each output frame is published as one `Features` message (frame = the output tick,
  ``time_ns`` = the input frame's capture time). Lag: the features of input frame ``n``
  are published when frame ``n + 1`` arrives (central differences), plus the causal
  filter's group delay in the signal (see `estimator`). Features that are not finite are
  counted and never published.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from protocol.codec import Header
from protocol.messages import Features, Pose, Skeleton
from protocol.node import Node, Rejected
from protocol.process import main as node_main

from .contact import ContactRule, compile_kernels
from .dynamics import EstimatorConfig
from .estimator import StreamEstimator, StreamOutput
from .model import BodyConfig, BodyModel, build_body

SKELETON_TOPIC = "/mocap/skeleton"
POSE_TOPIC = "/mocap/pose"
FEATURES_TOPIC = "/features"

MIN_RATE_HZ = 1.0
"""Lowest input rate measured from the poses' time stamps, Hz."""

MAX_RATE_HZ = 10_000.0
"""Highest input rate measured from the poses' time stamps, Hz."""


@dataclass(frozen=True, slots=True, kw_only=True)
class TorqueEstimatorConfig:
    """Parameters of the torque estimator node."""

    mass_kg: float = 70.0         # total body mass
    sex: str = "male"             # de Leva table
    body: str = "canonical"       # "canonical" or "actor" body
    output_rate_hz: float = 30.0  # rate of /features
    input_rate_hz: float = 0.0    # pose rate; 0 measures it from the poses' time stamps
    cutoff_hz: float = 6.0        # low-pass cut-off of the causal filter
    ground: bool = True           # estimate ground contact

    def __post_init__(self) -> None:
        self.body_config()
        self.estimator_config()
        if not (math.isfinite(self.output_rate_hz) and self.output_rate_hz > 0):
            raise ValueError(f"`output_rate_hz` must be > 0, got {self.output_rate_hz}")
        if not (math.isfinite(self.input_rate_hz) and self.input_rate_hz >= 0):
            raise ValueError(
                f"`input_rate_hz` must be >= 0 (0: measured), got {self.input_rate_hz}"
            )

    def body_config(self) -> BodyConfig:
        return BodyConfig(mass_kg=self.mass_kg, sex=self.sex, body=self.body)

    def estimator_config(self) -> EstimatorConfig:
        return EstimatorConfig(
            cutoff_hz=self.cutoff_hz, causal=True, ground=self.ground, contact=ContactRule()
        )


def to_message(output: StreamOutput, *, skeleton: str, clip: str, pose_stamp_ns: int = 0
               ) -> Features:
    """The `Features` message of one output frame; `pose_stamp_ns` is the publication
    stamp of the pose whose arrival released it."""
    f = output.features
    return Features(
        skeleton=skeleton,
        clip=clip,
        frame=output.frame,
        time_ns=output.time_ns,
        pose_stamp_ns=pose_stamp_ns,
        com=f.com[0].copy(),
        torques=f.torques[0].copy(),
        positions=f.positions[0].copy(),
        rotations=f.rotations[0].copy(),
        contact_force=f.contact_force[0].copy(),
        residual=f.residual[0].copy(),
    )


def is_finite(message: Features) -> bool:
    """Whether every number of a `Features` message is finite."""
    arrays: Sequence[np.ndarray] = (
        message.com, message.torques, message.positions, message.rotations,
        message.contact_force, message.residual,
    )
    return all(bool(np.isfinite(a).all()) for a in arrays)


class TorqueEstimatorNode(Node):
    """Features of the live pose stream (see the module docstring)."""

    NAME = "torque_estimator"
    Config = TorqueEstimatorConfig

    def setup(self) -> None:
        if self.config.ground:
            compile_kernels()  # before the node reports "running" (`wait_for` waits on it)
        self.body: BodyModel | None = None
        self.fingerprint = ""
        self.stream: StreamEstimator | None = None
        self.clip = ""
        self.waiting: Pose | None = None
        self.last: tuple[str, int, int] | None = None  # (source, seq, frame) of the last pose
        self.pose_stamp_ns = 0  # Header.stamp_ns of the last pose, copied into /features
        self.skipped_unknown = 0
        self.skipped_invalid = 0
        self.not_finite = 0
        self.restarts = 0
        self.refused: tuple[str, str] = ("", "")  # fingerprint and reason of the last refusal
        self.subscribe(Skeleton, SKELETON_TOPIC, self.on_skeleton)
        self.subscribe(Pose, POSE_TOPIC, self.on_pose)

    def teardown(self) -> None:
        self._flush()

    def on_skeleton(self, skeleton: Skeleton, header: Header) -> None:
        """A new skeleton becomes the body; raises `Rejected` for one the body model refuses
        (checked before any MuJoCo work; a refused skeleton sent again is refused at once)."""
        try:
            skeleton.check()
        except ValueError as exc:
            raise Rejected(f"skeleton {skeleton.name!r}: {exc}") from exc
        fingerprint = skeleton.fingerprint()
        if fingerprint == self.fingerprint:
            return
        if fingerprint == self.refused[0]:
            raise Rejected(self.refused[1])
        try:
            body = build_body(skeleton, self.config.body_config())
        except ValueError as exc:
            self.refused = (fingerprint, f"skeleton {skeleton.name!r}: {exc}")
            raise Rejected(self.refused[1]) from exc
        self._flush()
        self.body = body
        self.fingerprint = fingerprint
        self.stream = None
        self.waiting = None
        self.last = None
        self.log.info("body of %s: %d bodies, %d DOFs", skeleton.name, body.model.nbody - 1,
                      body.model.nv)

    def on_pose(self, pose: Pose, header: Header) -> None:
        body = self.body
        if body is None or pose.skeleton != self.fingerprint:
            self.skipped_unknown += 1
            self._report()
            return
        joints = len(body.skeleton.joint_names)
        if pose.rotations.shape != (joints, 4):
            raise Rejected(
                f"pose rotations have shape {pose.rotations.shape}, "
                f"the skeleton has {joints} joints"
            )
        restart = self._breaks(pose, header)
        self.pose_stamp_ns = header.stamp_ns
        if pose.clip != self.clip:
            self._flush()
            self.clip = pose.clip
            self.stream = None
            self.waiting = None
        if self.stream is None:
            self.stream = self._start_stream(body, pose)
        else:
            self._push(self.stream, pose, restart=restart)

    def _breaks(self, pose: Pose, header: Header) -> bool:
        last = self.last
        self.last = (header.source, header.seq, pose.frame)
        if last is None:
            return False
        source, seq, frame = last
        broken = source != header.source or header.seq != seq + 1 or pose.frame != frame + 1
        if broken:
            self.restarts += 1
        return broken

    def _start_stream(self, body: BodyModel, pose: Pose) -> StreamEstimator | None:
        """The stream, once the input rate is known (None while it is not)."""
        rate = self.config.input_rate_hz
        first = pose
        if rate <= 0:
            waiting = self.waiting
            if waiting is None or pose.time_ns <= waiting.time_ns or pose.frame <= waiting.frame:
                self.waiting = pose
                return None
            rate = round((pose.frame - waiting.frame) * 1e9 / (pose.time_ns - waiting.time_ns), 3)
            first = waiting
            self.waiting = None
            if not MIN_RATE_HZ <= rate <= MAX_RATE_HZ:
                raise Rejected(
                    f"input rate {rate:g} Hz measured from frames {waiting.frame} and "
                    f"{pose.frame} of {pose.clip!r}, must be {MIN_RATE_HZ:g} to {MAX_RATE_HZ:g} Hz"
                )
        stream = StreamEstimator(
            body, rate_hz=rate, config=self.config.estimator_config(),
            output_rate_hz=self.config.output_rate_hz,
        )
        self._push(stream, first, restart=False)
        if first is not pose:
            self._push(stream, pose, restart=pose.frame != first.frame + 1)
        return stream

    def _push(self, stream: StreamEstimator, pose: Pose, *, restart: bool) -> None:
        before = stream.skipped
        outputs = stream.push(pose.root_position, pose.rotations, pose.time_ns, restart=restart)
        if stream.skipped != before:
            self.skipped_invalid += 1
            self._report()
        self._publish(outputs)

    def _flush(self) -> None:
        if self.stream is not None:
            self._publish(self.stream.flush())

    def _publish(self, outputs: list[StreamOutput]) -> None:
        for output in outputs:
            message = to_message(output, skeleton=self.fingerprint, clip=self.clip,
                                 pose_stamp_ns=self.pose_stamp_ns)
            if not is_finite(message):
                self.not_finite += 1
                self._report()
                continue
            self.publish(FEATURES_TOPIC, message)

    def _report(self) -> None:
        self.detail = (
            f"skipped {self.skipped_unknown} poses of an unknown skeleton, "
            f"{self.skipped_invalid} non-finite poses; {self.not_finite} non-finite features "
            f"withheld; {self.restarts} restarts"
        )


def main(argv: list[str] | None = None) -> int:
    """``torquematch run torque_estimator``."""
    return node_main(TorqueEstimatorNode, argv)
