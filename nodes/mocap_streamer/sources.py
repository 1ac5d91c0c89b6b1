"""The streamer's inputs as strategies: a clip file, a bag, a live BVH broadcast, a topic.

Each `Source` is opened once by the node (`open`, given the node as its `Host`), then polled
by the node's loop (`poll`, which publishes what is due and says when to look again) and
closed at teardown. The node knows nothing of any one source; `SOURCES` maps the ``source``
parameter to its class, which also checks the parameters it needs (`check`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np

from protocol.bagfile import BagReader
from protocol.codec import Header, ProtocolError, decode
from protocol.messages import Pose, Skeleton
from protocol.node import Rejected

from .errors import MocapFormatError
from .loader import load_clip
from .motion import resample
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

SKELETON_TOPIC = "/mocap/skeleton"
POSE_TOPIC = "/mocap/pose"
BURST = 256
"""Poses published between two looks at the bus (heartbeat, stop requests)."""
TCP_POLL_S = 0.005
"""How long the TCP source waits for data before the node's loop turns again."""
IDLE_S = 0.25
"""How long the loop waits on the bus when a source has nothing due (finished, or a topic)."""
RECONNECT_WAIT_S = 0.05
"""How long the loop waits on the bus between polls of a TCP source that is not connected."""


class Host(Protocol):
    """What a source may do to the node that runs it."""

    log: logging.Logger
    known: dict[str, Skeleton]

    def set_skeleton(self, skeleton: Skeleton) -> None: ...
    def publish(self, topic: str, msg: Any) -> int: ...
    def problem(self, text: str) -> None: ...
    def resolve(self, topic: str) -> str: ...
    def subscribe(self, message_type: type[Any], topic: str,
                  callback: Callable[[Any, Header], None]) -> None: ...


class Source(Protocol):
    """One kind of input of the streamer."""

    paced: ClassVar[bool]
    """True for recordings played on a clock (file, bag): they honour ``wait_for`` and
    ``exit_at_end``."""

    @staticmethod
    def check(config: Any) -> None:
        """Raise `ValueError` naming a parameter this source needs and lacks."""

    def open(self, host: Host) -> None:
        """Load, connect or subscribe; raises `ValueError` or `OSError` if it cannot start."""

    def poll(self, elapsed_s: float) -> float | None:
        """Publish what is due ``elapsed_s`` seconds into playback; returns the playback time
        to poll again (the loop serves the bus until then), None to poll again at once."""

    @property
    def finished(self) -> bool:
        """True once a recording has been played to its end (never for live sources)."""

    def close(self) -> None:
        """Release what `open` took."""


class FileSource:
    """A BVH or AMC clip, resampled to ``rate`` and played at ``speed`` (see `ClipPlayer`)."""

    paced: ClassVar[bool] = True

    def __init__(self, config: Any) -> None:
        self.config = config

    @staticmethod
    def check(config: Any) -> None:
        if not config.clip:
            raise ValueError("`clip` must name a .bvh or .amc file for source=file")

    def open(self, host: Host) -> None:
        config = self.config
        self.host = host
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
        host.set_skeleton(motion.skeleton)
        host.log.info(
            "playing %s: %d frames at %g Hz, speed %g%s", config.clip, motion.frames, rate,
            config.speed, ", looping" if config.loop else "",
        )

    def poll(self, elapsed_s: float) -> float | None:
        for pose in self.player.take(elapsed_s, limit=BURST):
            self.host.publish(POSE_TOPIC, pose)
        if self.player.finished:
            return elapsed_s + IDLE_S
        return self.player.next_due_s()

    @property
    def finished(self) -> bool:
        return self.player.finished

    def close(self) -> None:
        """Nothing to release: the clip is in memory."""


class BagSource:
    """The skeletons and poses of an MCAP bag, on their recorded timing over ``speed``."""

    paced: ClassVar[bool] = True

    def __init__(self, config: Any) -> None:
        self.config = config

    @staticmethod
    def check(config: Any) -> None:
        if not config.bag:
            raise ValueError("`bag` must name an MCAP bag for source=bag")

    def open(self, host: Host) -> None:
        config = self.config
        self.host = host
        items: list[tuple[int, Skeleton | Pose]] = []
        poses = 0
        with BagReader(config.bag) as reader:
            for record in reader.messages():
                if record.topic not in (SKELETON_TOPIC, POSE_TOPIC):
                    continue
                try:
                    _, message = decode(record.frames)
                except ProtocolError as error:
                    host.problem(f"{config.bag}: message on {record.topic}: {error}")
                    continue
                if isinstance(message, Pose):
                    in_range = poses >= config.start_frame and (
                        config.end_frame == -1 or poses < config.end_frame
                    )
                    poses += 1
                    if not in_range:
                        continue
                elif not isinstance(message, Skeleton):
                    continue
                items.append((record.log_time_ns, message))
            if reader.damage is not None:
                host.log.warning("%s: %s; playing what it holds", config.bag, reader.damage)
        if not any(isinstance(message, Pose) for _, message in items):
            raise ValueError(f"{config.bag} holds no poses on {POSE_TOPIC} in the chosen range")
        times = (np.array([t for t, _ in items], dtype=np.float64) - items[0][0]) / 1e9
        step = float(np.median(np.diff(times))) if len(times) > 1 else 0.0
        self.items = [message for _, message in items]
        self.schedule = Schedule(
            times, period_s=times[-1] + max(step, 1e-3), speed=config.speed, loop=config.loop
        )
        host.log.info("playing %s: %d messages", config.bag, len(items))

    def poll(self, elapsed_s: float) -> float | None:
        for index in self.schedule.take(elapsed_s, limit=BURST):
            message = self.items[index % self.schedule.count]
            if isinstance(message, Skeleton):
                self.host.set_skeleton(message)
            elif message.skeleton in self.host.known:
                self.host.publish(POSE_TOPIC, message)
            else:
                self.host.problem(f"{self.config.bag}: pose {message.frame} before its skeleton")
        if self.schedule.finished:
            return elapsed_s + IDLE_S
        if self.schedule.speed == 0:
            return None
        return self.schedule.due_s(self.schedule.next_index)

    @property
    def finished(self) -> bool:
        return self.schedule.finished

    def close(self) -> None:
        """Nothing to release: the bag was read whole by `open`."""


class TcpBvhSource:
    """A live BVH broadcast: connects to ``host``:``port`` as a client and reconnects."""

    paced: ClassVar[bool] = False

    def __init__(self, config: Any) -> None:
        self.config = config
        self.name = f"tcp://{config.host}:{config.port}"
        self.client = TcpClient(config.host, config.port, reconnect_s=config.reconnect_s)

    @staticmethod
    def check(config: Any) -> None:
        """Every parameter it uses has a usable default."""

    def open(self, host: Host) -> None:
        """Connecting is left to `poll`, which retries every ``reconnect_s``."""
        config = self.config
        self.host = host
        self.stream = BvhStream(
            name=self.name,
            units=config.units_option,
            joint_map=config.joint_overrides or None,
            fallback_rate_hz=config.rate or 30.0,
        )
        self.rate = config.rate or 30.0
        self.resampler: StreamResampler | None = None
        self.skeleton: Skeleton | None = None
        host.log.info("connecting to the BVH broadcast at %s", self.name)

    def poll(self, elapsed_s: float) -> float | None:
        connected = self.client.connected
        data, events = self.client.poll(TCP_POLL_S if connected else 0.0)
        for event in events:
            if event == "connected":
                self.host.log.info("connected to %s", self.name)
                self.stream.reset()
            elif event == "disconnected":
                self.host.log.warning(
                    "%s closed the connection; reconnecting every %g s",
                    self.name, self.config.reconnect_s,
                )
                self.stream.reset()
        if data:
            for item in self.stream.feed(data):
                self._event(item)
        return None if self.client.connected else elapsed_s + RECONNECT_WAIT_S

    def _event(self, item: StreamSkeleton | StreamFrame | MocapFormatError) -> None:
        config = self.config
        if isinstance(item, MocapFormatError):
            self.host.problem(str(item))
        elif isinstance(item, StreamSkeleton):
            self.rate = item.rate_hz
            self.resampler = (
                StreamResampler(item.rate_hz, config.rate)
                if config.rate and config.rate != item.rate_hz
                else None
            )
            self.skeleton = item.decoder.skeleton
            self.host.set_skeleton(self.skeleton)
        elif self.skeleton is not None:
            if self.resampler is None:
                frames = [(item.index, item.root_position, item.rotations)]
                rate = self.rate
            else:
                frames = self.resampler.push(item.index, item.root_position, item.rotations)
                rate = config.rate
            fingerprint = self.skeleton.fingerprint()
            for frame, root, rotations in frames:
                self.host.publish(POSE_TOPIC, Pose(
                    skeleton=fingerprint,
                    clip=config.clip_name or self.name,
                    frame=frame,
                    time_ns=round(frame * 1e9 / rate),
                    root_position=np.asarray(root, dtype=np.float64),
                    rotations=np.asarray(rotations, dtype=np.float64),
                ))

    @property
    def finished(self) -> bool:
        return False

    def close(self) -> None:
        self.client.close()


class TopicSource:
    """Skeletons and poses of an external publisher, each pose checked before republishing."""

    paced: ClassVar[bool] = False

    def __init__(self, config: Any) -> None:
        self.config = config

    @staticmethod
    def check(config: Any) -> None:
        """Every parameter it uses has a usable default."""

    def open(self, host: Host) -> None:
        config = self.config
        self.host = host
        for topic in (config.input_pose_topic, config.input_skeleton_topic):
            if host.resolve(topic) in (host.resolve(POSE_TOPIC), host.resolve(SKELETON_TOPIC)):
                raise ValueError(
                    f"input topic {topic} is also an output topic; remap one of them"
                )
        host.subscribe(Skeleton, config.input_skeleton_topic, self.on_skeleton)
        host.subscribe(Pose, config.input_pose_topic, self.on_pose)

    def on_skeleton(self, skeleton: Skeleton, header: Header) -> None:
        """A skeleton from the external publisher: becomes current and is republished.

        Raises
        ------
        Rejected
            For a skeleton `Skeleton.check` refuses (beyond `MAX_JOINTS` or `MAX_DEPTH`,
            non-finite offsets, ...): counted as rejected.
        """
        try:
            skeleton.check()
        except ValueError as exc:
            raise Rejected(str(exc)) from exc
        self.host.set_skeleton(skeleton)

    def on_pose(self, pose: Pose, header: Header) -> None:
        """A pose from the external publisher: checked, then republished.

        Raises
        ------
        Rejected
            For a pose of an unknown skeleton or one `validate_pose` refuses (the node base
            counts it as rejected and logs it).
        """
        skeleton = self.host.known.get(pose.skeleton)
        if skeleton is None:
            raise Rejected(f"pose of skeleton {pose.skeleton!r}, which has not been published")
        try:
            valid = validate_pose(pose, skeleton)
        except ValueError as exc:
            raise Rejected(str(exc)) from exc
        self.host.publish(POSE_TOPIC, valid)

    def poll(self, elapsed_s: float) -> float | None:
        return elapsed_s + IDLE_S

    @property
    def finished(self) -> bool:
        return False

    def close(self) -> None:
        """Nothing to release: the node's subscriptions end with it."""


SOURCES: dict[str, type[FileSource | BagSource | TcpBvhSource | TopicSource]] = {
    "file": FileSource,
    "bag": BagSource,
    "tcp-bvh": TcpBvhSource,
    "topic": TopicSource,
}
"""The ``source`` parameter's values and their classes."""
