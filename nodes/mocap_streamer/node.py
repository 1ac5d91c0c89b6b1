"""The mocap streamer node: publishes a skeleton and its poses from a clip, a bag, a live
BVH broadcast over TCP, or another publisher.

``torquematch run mocap_streamer --param source=file --param clip=PATH [...]``

Publishes ``/mocap/skeleton`` (at start, whenever it changes, and every
``skeleton_period_s`` for late joiners) and ``/mocap/pose``. Sources (``source``):

- ``file``: a BVH or AMC clip (``.gz`` too; ``skeleton`` names an AMC's ASF if it is not
  beside it), frames ``start_frame`` to ``end_frame`` (source frames, end exclusive, -1 for
  the end), resampled by SLERP to ``rate`` Hz (0: the clip's rate), played at ``speed``
  times real time (0: as fast as possible), once or in a ``loop``. ``Pose.frame`` counts
  frames at the published rate from the clip's start and restarts with each loop pass.
- ``bag``: the ``/mocap/skeleton`` and ``/mocap/pose`` messages of an MCAP bag (``bag``,
  recorded by ``torquematch bag record``), republished with their recorded timing divided
  by ``speed`` (0: as fast as possible), poses ``start_frame`` to ``end_frame`` of the bag,
  optionally looping. Poses are republished as recorded (``rate`` does not apply); poses
  before their skeleton are skipped.
- ``tcp-bvh``: a live BVH broadcast. Mocap software (Axis Neuron, Motive, MotionBuilder
  plug-ins) serves the stream as a TCP server, so the node connects as a client to
  ``host``:``port`` and reconnects every ``reconnect_s`` after a refusal or a disconnect.
  Each connection sends the HIERARCHY (with ``MOTION`` and ``Frame Time:``) and then one
  motion line per frame; a new HIERARCHY replaces the skeleton, a bad line is counted
  malformed and skipped. Frames are resampled to ``rate`` when it is set; ``Pose.frame``
  counts from 0 at each HIERARCHY (so at each connection) and the capture time is the frame
  over the stream's rate (its ``Frame Time``, else ``rate``, else 30 Hz).
- ``topic``: skeletons and poses from ``input_skeleton_topic`` / ``input_pose_topic`` (an
  external publisher), each pose checked against its skeleton (`validate_pose`: shapes,
  finite values, unit quaternions, renormalised) before it is republished; rejected ones
  count as malformed.

``units`` (``m``, ``cm``, ``mm``, ``in``, ``cmu`` or metres per unit; empty: inferred) and
``joint_map`` (``lwrist=LeftHand,rwrist=RightHand,...``; for skeletons the built-in rules
do not resolve) apply to files and TCP streams. With ``exit_at_end`` the node stops (exit 0)
once a file or bag has been played; otherwise it keeps publishing the skeleton.

``wait_for`` (node names, comma-separated, e.g. ``/estimator``) holds a file or bag back
until each of those nodes has reported "running" on ``/status`` (subscriptions are made
before that), so a graph started at once does not lose the first seconds of a clip to a
consumer that is still loading; after ``wait_timeout_s`` playback starts anyway, with a
warning naming the nodes that never reported.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol.bagfile import BagReader
from protocol.codec import Header, ProtocolError, decode
from protocol.messages import Pose, Skeleton, Status
from protocol.node import Node, Rejected
from protocol.process import main as node_main

from .errors import MocapFormatError
from .loader import load_clip
from .motion import resample
from .semantic import parse_joint_map
from .streaming import (
    BvhStream,
    ClipPlayer,
    Schedule,
    StreamFrame,
    StreamResampler,
    StreamSkeleton,
    TcpClient,
    validate_pose,
)
from .units import unit_scale

logger = logging.getLogger(__name__)

SOURCES = ("file", "bag", "tcp-bvh", "topic")
SKELETON_TOPIC = "/mocap/skeleton"
POSE_TOPIC = "/mocap/pose"
BURST = 256
"""Poses published between two looks at the bus (heartbeat, stop requests)."""
TCP_POLL_S = 0.005
"""How long the TCP source waits for data before the node's loop turns again."""
_LOG_EVERY_S = 1.0
SUBSCRIPTION_MARGIN_S = 0.2
"""Extra wait after the last awaited node reported running, for its subscriptions to
reach this publisher through the bus."""


@dataclass(frozen=True, slots=True, kw_only=True)
class StreamerConfig:
    """Parameters of the mocap streamer (see the module docstring)."""

    source: str = "file"
    clip: str = ""                  # file source: a .bvh/.amc clip, optionally .gz
    skeleton: str = ""              # file source: the ASF of an AMC clip (default: beside it)
    bag: str = ""                   # bag source: an MCAP bag
    rate: float = 0.0               # target rate, Hz; 0 = the source's
    speed: float = 1.0              # rate factor; 0 = as fast as possible
    loop: bool = False
    start_frame: int = 0            # first source frame (file) or pose (bag)
    end_frame: int = -1             # one past the last, -1 = to the end
    units: str = ""                 # "m", "cm", "mm", "in", "cmu" or metres per unit; "" = infer
    joint_map: str = ""             # "lwrist=LeftHand,rwrist=RightHand,..."
    host: str = "127.0.0.1"         # tcp-bvh: the broadcaster
    port: int = 7001                # tcp-bvh: its port (Axis Neuron's default BVH port)
    reconnect_s: float = 1.0        # tcp-bvh: wait before reconnecting
    clip_name: str = ""             # Pose.clip for live sources; default tcp://host:port
    input_pose_topic: str = "/mocap/input/pose"
    input_skeleton_topic: str = "/mocap/input/skeleton"
    skeleton_period_s: float = 1.0
    exit_at_end: bool = False
    wait_for: str = ""              # file/bag: "/a,/b", nodes to see running before playing
    wait_timeout_s: float = 30.0    # start anyway after this long

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"`source` must be one of {', '.join(SOURCES)}, got {self.source!r}")
        if self.source == "file" and not self.clip:
            raise ValueError("`clip` must name a .bvh or .amc file for source=file")
        if self.source == "bag" and not self.bag:
            raise ValueError("`bag` must name an MCAP bag for source=bag")
        for name in ("rate", "speed"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"`{name}` must be >= 0 (0 = {_ZERO[name]}), got {value}")
        if self.start_frame < 0:
            raise ValueError(f"`start_frame` must be >= 0, got {self.start_frame}")
        if self.end_frame != -1 and self.end_frame <= self.start_frame:
            raise ValueError(
                f"`end_frame` must be -1 or > start_frame ({self.start_frame}), "
                f"got {self.end_frame}"
            )
        if self.units:
            unit_scale(self.units)
        if not 0 < self.port < 65536:
            raise ValueError(f"`port` must be in 1..65535, got {self.port}")
        for name in ("reconnect_s", "skeleton_period_s", "wait_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"`{name}` must be > 0, got {value}")
        parse_joint_map(self.joint_map)

    @property
    def joint_overrides(self) -> dict[str, str]:
        """``joint_map`` as semantic joint -> joint name."""
        return parse_joint_map(self.joint_map)

    @property
    def awaited_nodes(self) -> frozenset[str]:
        """``wait_for`` as fully qualified node names."""
        names = (name.strip() for name in self.wait_for.split(","))
        return frozenset("/" + name.lstrip("/") for name in names if name)

    @property
    def units_option(self) -> str | None:
        """``units`` for the readers (None to infer)."""
        return self.units or None


_ZERO = {"rate": "the source's rate", "speed": "as fast as possible"}


class MocapStreamerNode(Node):
    """Publishes ``/mocap/skeleton`` and ``/mocap/pose`` from the configured source."""

    NAME = "mocap_streamer"
    Config = StreamerConfig

    def setup(self) -> None:
        config: StreamerConfig = self.config
        self.skeleton: Skeleton | None = None
        self.known: dict[str, Skeleton] = {}
        self.finished = False
        self._last_log_ns = 0
        self.create_timer(config.skeleton_period_s, self._republish_skeleton)
        self.waiting = set(config.awaited_nodes) if config.source in ("file", "bag") else set()
        if self.waiting:
            self.subscribe(Status, "/status", self._on_status)
        if config.source == "file":
            self._setup_file(config)
        elif config.source == "bag":
            self._setup_bag(config)
        elif config.source == "tcp-bvh":
            self._setup_tcp(config)
        else:
            self._setup_topic(config)
        self.started_ns = self.now_ns()

    def teardown(self) -> None:
        if self.config.source == "tcp-bvh":
            self.client.close()

    def run(self) -> None:
        """Self-paced sources publish between `Node.spin_until` calls."""
        config: StreamerConfig = self.config
        if config.source == "topic":
            super().run()
            return
        if self.waiting and not self._wait_for_nodes(config):
            return
        while not self.stopping:
            if config.source == "tcp-bvh":
                connected = self.client.connected
                self.step_tcp(TCP_POLL_S if connected else 0.0)
                self.spin_once(0.0 if connected else 0.05)
                continue
            wake_s = self.step()
            if self.finished and config.exit_at_end:
                return
            if wake_s is None:
                self.spin_once(0.0 if not self.finished else 0.25)
            elif not self.spin_until(self.started_ns + round(wake_s * 1e9)):
                return

    def _wait_for_nodes(self, config: StreamerConfig) -> bool:
        """Spin until every node of ``wait_for`` reported running (or the timeout); then
        restart the playback clock. False if a stop was requested meanwhile."""
        self.log.info("waiting for %s before playing", ", ".join(sorted(self.waiting)))
        deadline = self.now_ns() + round(config.wait_timeout_s * 1e9)
        while self.waiting and self.now_ns() < deadline:
            if not self.spin_until(min(deadline, self.now_ns() + 50_000_000)):
                return False
        if self.waiting:
            self.log.warning("%s did not report running within %g s; playing anyway",
                             ", ".join(sorted(self.waiting)), config.wait_timeout_s)
        margin = self.now_ns() + round(SUBSCRIPTION_MARGIN_S * 1e9)
        if not self.spin_until(margin):
            return False
        self._republish_skeleton()
        self.started_ns = self.now_ns()
        return True

    def _on_status(self, status: Status, header: Header) -> None:
        if status.state == "running":
            self.waiting.discard(status.node)

    # ---------------------------------------------------------------- skeletons

    def set_skeleton(self, skeleton: Skeleton) -> None:
        """Make ``skeleton`` current and publish it if it changed."""
        fingerprint = skeleton.fingerprint()
        self.known[fingerprint] = skeleton
        if self.skeleton is None or self.skeleton.fingerprint() != fingerprint:
            self.skeleton = skeleton
            self.publish(SKELETON_TOPIC, skeleton)

    def _republish_skeleton(self) -> None:
        if self.skeleton is not None:
            self.publish(SKELETON_TOPIC, self.skeleton)

    def _problem(self, text: str) -> None:
        """Count a bad input item, keep the text for the heartbeat, log at most once a second."""
        self.counters.malformed += 1
        self.detail = text[:500]
        now = self.now_ns()
        if now - self._last_log_ns >= _LOG_EVERY_S * 1e9:
            self._last_log_ns = now
            self.log.warning("%s", text)

    # ---------------------------------------------------------------- file and bag

    def _setup_file(self, config: StreamerConfig) -> None:
        motion = load_clip(
            Path(config.clip),
            units=config.units_option,
            joint_map=config.joint_overrides or None,
            skeleton=Path(config.skeleton) if config.skeleton else None,
        )
        end = motion.frames if config.end_frame == -1 else min(config.end_frame, motion.frames)
        if config.start_frame >= end:
            raise ValueError(
                f"`start_frame` {config.start_frame} is past the end of {config.clip} "
                f"({motion.frames} frames)"
            )
        native = motion.rate_hz
        motion = motion.slice(config.start_frame, end)
        rate = config.rate or native
        if rate != native:
            motion = resample(motion, rate)
        start_s = config.start_frame / native
        self.player = ClipPlayer(
            motion,
            speed=config.speed,
            loop=config.loop,
            first_frame=round(start_s * rate),
            first_time_s=start_s,
        )
        self.set_skeleton(motion.skeleton)
        self.log.info(
            "playing %s: %d frames at %g Hz, speed %g%s", config.clip, motion.frames, rate,
            config.speed, ", looping" if config.loop else "",
        )

    def _setup_bag(self, config: StreamerConfig) -> None:
        items: list[tuple[int, Skeleton | Pose]] = []
        poses = 0
        with BagReader(config.bag) as reader:
            for record in reader.messages():
                if record.topic not in (SKELETON_TOPIC, POSE_TOPIC):
                    continue
                try:
                    _, message = decode(record.frames)
                except ProtocolError as error:
                    self._problem(f"{config.bag}: message on {record.topic}: {error}")
                    continue
                if isinstance(message, Pose):
                    if poses < config.start_frame or (
                        config.end_frame != -1 and poses >= config.end_frame
                    ):
                        poses += 1
                        continue
                    poses += 1
                elif not isinstance(message, Skeleton):
                    continue
                items.append((record.log_time_ns, message))
            if reader.damage is not None:
                self.log.warning("%s: %s; playing what it holds", config.bag, reader.damage)
        if not any(isinstance(message, Pose) for _, message in items):
            raise ValueError(f"{config.bag} holds no poses on {POSE_TOPIC} in the chosen range")
        times = (np.array([t for t, _ in items], dtype=np.float64) - items[0][0]) / 1e9
        step = float(np.median(np.diff(times))) if len(times) > 1 else 0.0
        self.bag_items = [message for _, message in items]
        self.schedule = Schedule(
            times, period_s=times[-1] + max(step, 1e-3), speed=config.speed, loop=config.loop
        )
        self.log.info("playing %s: %d messages", config.bag, len(items))

    def step(self) -> float | None:
        """Publish what is due (file or bag); returns when to look again (playback seconds),
        None to look again at once (or, once finished, only for the heartbeat)."""
        elapsed_s = (self.now_ns() - self.started_ns) / 1e9
        if self.config.source == "file":
            for pose in self.player.take(elapsed_s, limit=BURST):
                self.publish(POSE_TOPIC, pose)
            self.finished = self.player.finished
            return self.player.next_due_s()
        for index in self.schedule.take(elapsed_s, limit=BURST):
            message = self.bag_items[index % self.schedule.count]
            if isinstance(message, Skeleton):
                self.set_skeleton(message)
            elif message.skeleton in self.known:
                self.publish(POSE_TOPIC, message)
            else:
                self._problem(f"{self.config.bag}: pose {message.frame} before its skeleton")
        self.finished = self.schedule.finished
        if self.finished or self.schedule.speed == 0:
            return None
        return self.schedule.due_s(self.schedule.next_index)

    # ---------------------------------------------------------------- tcp-bvh

    def _setup_tcp(self, config: StreamerConfig) -> None:
        self.stream_name = f"tcp://{config.host}:{config.port}"
        self.client = TcpClient(config.host, config.port, reconnect_s=config.reconnect_s)
        self.stream = BvhStream(
            name=self.stream_name,
            units=config.units_option,
            joint_map=config.joint_overrides or None,
            fallback_rate_hz=config.rate or 30.0,
        )
        self.stream_rate = config.rate or 30.0
        self.resampler: StreamResampler | None = None
        self.log.info("connecting to the BVH broadcast at %s", self.stream_name)

    def step_tcp(self, timeout_s: float) -> None:
        """Read what the broadcaster sent (waiting up to ``timeout_s``) and publish it."""
        data, events = self.client.poll(timeout_s)
        for event in events:
            if event == "connected":
                self.log.info("connected to %s", self.stream_name)
                self.stream.reset()
            elif event == "disconnected":
                self.log.warning(
                    "%s closed the connection; reconnecting every %g s",
                    self.stream_name, self.config.reconnect_s,
                )
                self.stream.reset()
        if data:
            for item in self.stream.feed(data):
                self._stream_event(item)

    def _stream_event(self, item: StreamSkeleton | StreamFrame | MocapFormatError) -> None:
        config: StreamerConfig = self.config
        if isinstance(item, MocapFormatError):
            self._problem(str(item))
        elif isinstance(item, StreamSkeleton):
            self.stream_rate = item.rate_hz
            self.resampler = (
                StreamResampler(item.rate_hz, config.rate)
                if config.rate and config.rate != item.rate_hz
                else None
            )
            self.set_skeleton(item.decoder.skeleton)
        elif self.skeleton is not None:
            if self.resampler is None:
                frames = [(item.index, item.root_position, item.rotations)]
                rate = self.stream_rate
            else:
                frames = self.resampler.push(item.index, item.root_position, item.rotations)
                rate = config.rate
            for frame, root, rotations in frames:
                self.publish(POSE_TOPIC, Pose(
                    skeleton=self.skeleton.fingerprint(),
                    clip=config.clip_name or self.stream_name,
                    frame=frame,
                    time_ns=round(frame * 1e9 / rate),
                    root_position=np.asarray(root, dtype=np.float64),
                    rotations=np.asarray(rotations, dtype=np.float64),
                ))

    # ---------------------------------------------------------------- topic

    def _setup_topic(self, config: StreamerConfig) -> None:
        for topic in (config.input_pose_topic, config.input_skeleton_topic):
            if self.resolve(topic) in (self.resolve(POSE_TOPIC), self.resolve(SKELETON_TOPIC)):
                raise ValueError(
                    f"input topic {topic} is also an output topic; remap one of them"
                )
        self.subscribe(Skeleton, config.input_skeleton_topic, self.on_skeleton)
        self.subscribe(Pose, config.input_pose_topic, self.on_pose)

    def on_skeleton(self, skeleton: Skeleton, header: Header) -> None:
        """A skeleton from the external publisher: becomes current and is republished."""
        self.set_skeleton(skeleton)

    def on_pose(self, pose: Pose, header: Header) -> None:
        """A pose from the external publisher: checked, then republished.

        Raises
        ------
        Rejected
            For a pose of an unknown skeleton or one `validate_pose` refuses (the node base
            counts it as rejected and logs it).
        """
        skeleton = self.known.get(pose.skeleton)
        if skeleton is None:
            raise Rejected(f"pose of skeleton {pose.skeleton!r}, which has not been published")
        try:
            valid = validate_pose(pose, skeleton)
        except ValueError as exc:
            raise Rejected(str(exc)) from exc
        self.publish(POSE_TOPIC, valid)


def main(argv: Sequence[str] | None = None) -> int:
    """``torquematch run mocap_streamer ...`` (see `protocol.process.main`)."""
    return node_main(MocapStreamerNode, argv)
