"""The streaming side of the core: clip playback timing, live BVH over TCP, pose validation.

No ZeroMQ here; the sources of ``sources.py`` drive these from the node's loop.

- `Schedule` says which items of a timed sequence are due after some elapsed time, for
  real-time playback, a rate factor, or as fast as possible, looping or not; `ClipPlayer`
  plays a clip's frames with it (bags are played with it too).
- `BvhStream` parses a live BVH broadcast incrementally: the HIERARCHY (with ``MOTION``,
  optionally ``Frames:`` and ``Frame Time:``), then one motion line per frame, the way mocap
  software (Axis Neuron, Motive, MotionBuilder plug-ins) streams a performance. A new
  HIERARCHY restarts it; a bad line is reported and skipped.
- `TcpClient` connects to such a broadcaster (mocap tools are the TCP *server*; viewers and
  this node connect as clients), non-blocking, and reconnects after a disconnect.
- `StreamResampler` resamples a live stream (SLERP, as `motion.resample`).
- `validate_pose` checks a `Pose` against its skeleton before it is republished.
"""

from __future__ import annotations

import errno
import math
import select
import socket
import time
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum

import numpy as np

from protocol.messages import Pose, Skeleton

from .bvh import BvhDecoder, check_values, make_decoder, parse_hierarchy, parse_motion_header
from .errors import MocapFormatError
from .limits import MAX_ABS_VALUE, MAX_HEADER_BYTES, MAX_LINE_BYTES
from .motion import Motion, interpolate_poses
from .units import rate_from_frame_time


class Schedule:
    """Which items of a timed sequence are due, for a playback clock that starts at 0.

    Item ``i`` of pass ``n`` is due at ``(n * period_s + times_s[i]) / speed`` seconds;
    ``speed == 0`` hands items out as fast as the caller asks. Without ``loop`` there is one
    pass. Indices returned by `take` count across passes (``index % len(times_s)`` is the
    item).
    """

    def __init__(
        self, times_s: np.ndarray, *, period_s: float, speed: float = 1.0, loop: bool = False
    ) -> None:
        if not (math.isfinite(speed) and speed >= 0):
            raise ValueError(f"`speed` must be >= 0 (0 = as fast as possible), got {speed}")
        times = np.asarray(times_s, dtype=np.float64)
        if times.ndim != 1 or len(times) == 0 or (np.diff(times) < 0).any():
            raise ValueError("`times_s` must be a non-empty, non-decreasing 1-D array")
        if loop and not period_s > times[-1] - times[0]:
            raise ValueError(f"`period_s` must exceed the span of `times_s`, got {period_s}")
        self.times = times - times[0]
        self.period_s = period_s
        self.speed = speed
        self.loop = loop
        self.next_index = 0

    @property
    def count(self) -> int:
        """Items per pass."""
        return len(self.times)

    @property
    def finished(self) -> bool:
        """True once every item has been handed out (never when looping)."""
        return not self.loop and self.next_index >= self.count

    def due_s(self, index: int) -> float:
        """Playback time at which overall item ``index`` is due (``speed > 0``)."""
        passes, item = divmod(index, self.count)
        return (passes * self.period_s + float(self.times[item])) / self.speed

    def take(self, elapsed_s: float, *, limit: int) -> range:
        """Overall indices due by ``elapsed_s`` and not taken before, at most ``limit``."""
        stop = self.next_index + limit
        if not self.loop:
            stop = min(stop, self.count)
        if self.speed > 0:
            due = self.next_index
            while due < stop and self.due_s(due) <= elapsed_s + 1e-9:
                due += 1
            stop = due
        taken = range(self.next_index, stop)
        self.next_index = max(self.next_index, stop)
        return taken


class ClipPlayer:
    """Frames of a clip as `Pose` messages, on a `Schedule` at the clip's rate.

    Frame ``k`` is due ``k / (rate_hz * speed)`` seconds after the start, and a loop's next
    pass one frame period after the last frame. `Pose.frame` is ``first_frame + k`` and
    `Pose.time_ns` is ``first_time_s + k / rate_hz`` (the capture time, whatever the speed);
    both restart with each pass of a loop.
    """

    def __init__(
        self,
        motion: Motion,
        *,
        speed: float = 1.0,
        loop: bool = False,
        first_frame: int = 0,
        first_time_s: float = 0.0,
    ) -> None:
        self.motion = motion
        self.schedule = Schedule(
            np.arange(motion.frames) / motion.rate_hz,
            period_s=motion.frames / motion.rate_hz,
            speed=speed,
            loop=loop,
        )
        self.first_frame = first_frame
        self.first_time_s = first_time_s
        self.fingerprint = motion.skeleton.fingerprint()

    @property
    def finished(self) -> bool:
        """True once every frame has been handed out (never when looping)."""
        return self.schedule.finished

    def take(self, elapsed_s: float, *, limit: int) -> list[Pose]:
        """The frames due now that were not taken before, at most ``limit`` of them."""
        return [self.pose(index) for index in self.schedule.take(elapsed_s, limit=limit)]

    def next_due_s(self) -> float | None:
        """When the next frame is due (None when finished or playing as fast as possible)."""
        if self.finished or self.schedule.speed == 0:
            return None
        return self.schedule.due_s(self.schedule.next_index)

    def pose(self, index: int) -> Pose:
        """The `Pose` of overall frame ``index`` (passes of a loop included)."""
        k = index % self.motion.frames
        return Pose(
            skeleton=self.fingerprint,
            clip=self.motion.name,
            frame=self.first_frame + k,
            time_ns=round((self.first_time_s + k / self.motion.rate_hz) * 1e9),
            root_position=self.motion.root_positions[k].copy(),
            rotations=self.motion.rotations[k].copy(),
        )


def validate_pose(pose: Pose, skeleton: Skeleton, *, tolerance: float = 1e-3) -> Pose:
    """A checked copy of ``pose``, its quaternions renormalised.

    Raises
    ------
    ValueError
        Naming the field: another skeleton, wrong shapes, non-finite values, quaternions
        whose norm is off by more than ``tolerance``, a negative frame or time.
    """
    if pose.skeleton != skeleton.fingerprint():
        raise ValueError(
            f"`skeleton` is {pose.skeleton!r}, not the current skeleton "
            f"{skeleton.fingerprint()!r} ({skeleton.name})"
        )
    joints = len(skeleton.joint_names)
    rotations = np.asarray(pose.rotations, dtype=np.float64)
    root = np.asarray(pose.root_position, dtype=np.float64)
    if rotations.shape != (joints, 4):
        raise ValueError(f"`rotations` must have shape ({joints}, 4), got {rotations.shape}")
    if root.shape != (3,):
        raise ValueError(f"`root_position` must have shape (3,), got {root.shape}")
    if not np.isfinite(root).all():
        raise ValueError("`root_position` holds non-finite values")
    if not np.isfinite(rotations).all():
        raise ValueError("`rotations` holds non-finite values")
    norms = np.linalg.norm(rotations, axis=1)
    worst = int(np.argmax(np.abs(norms - 1.0)))
    if abs(norms[worst] - 1.0) > tolerance:
        raise ValueError(
            f"`rotations` of joint {worst} ({skeleton.joint_names[worst]}) has norm "
            f"{norms[worst]:.6f}, not 1"
        )
    if pose.frame < 0 or pose.time_ns < 0:
        raise ValueError(f"`frame` and `time_ns` must be >= 0, got {pose.frame}, {pose.time_ns}")
    return Pose(
        skeleton=pose.skeleton,
        clip=pose.clip,
        frame=pose.frame,
        time_ns=pose.time_ns,
        root_position=root.copy(),
        rotations=rotations / norms[:, None],
    )


class StreamResampler:
    """Resamples a live stream of frames at ``source_rate_hz`` to ``rate_hz`` (SLERP).

    `push` takes the stream's frames in order and returns the output frames whose times
    ``k / rate_hz`` fall up to the pushed frame's time, exact copies at shared sample times.
    """

    def __init__(self, source_rate_hz: float, rate_hz: float) -> None:
        for label, value in (("source_rate_hz", source_rate_hz), ("rate_hz", rate_hz)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"`{label}` must be > 0, got {value}")
        self.source_rate_hz = source_rate_hz
        self.rate_hz = rate_hz
        self.next_output = 0
        self.previous: tuple[int, np.ndarray, np.ndarray] | None = None

    def push(
        self, index: int, root_position: np.ndarray, rotations: np.ndarray
    ) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """Output ``(frame, root_position (3,), rotations (J, 4))`` due up to source ``index``."""
        out: list[tuple[int, np.ndarray, np.ndarray]] = []
        position = index * self.rate_hz / self.source_rate_hz
        last = math.floor(position + 1e-9)
        if self.previous is None:
            if index == 0:
                out.append((0, root_position, rotations))
            self.next_output = last + 1
        else:
            before, start_root, start_rotations = self.previous
            wanted = list(range(self.next_output, last + 1))
            if wanted:
                source = np.array(wanted) * self.source_rate_hz / self.rate_hz
                fraction = (source - before) / (index - before)
                fraction[np.abs(fraction) < 1e-9] = 0.0
                roots, rots = interpolate_poses(
                    np.repeat(start_root[None], len(wanted), axis=0),
                    np.repeat(start_rotations[None], len(wanted), axis=0),
                    np.repeat(root_position[None], len(wanted), axis=0),
                    np.repeat(rotations[None], len(wanted), axis=0),
                    fraction,
                )
                out.extend(zip(wanted, roots, rots, strict=True))
            self.next_output = max(self.next_output, last + 1)
        self.previous = (index, root_position, rotations)
        return out


@dataclass(frozen=True, slots=True)
class StreamSkeleton:
    """A live stream sent (or re-sent) its HIERARCHY: the decoder for the lines that follow."""

    decoder: BvhDecoder
    rate_hz: float
    frame_time_given: bool


@dataclass(frozen=True, slots=True)
class StreamFrame:
    """One decoded motion line of a live stream (``index`` counts from the HIERARCHY)."""

    index: int
    root_position: np.ndarray   # (3,) float64, metres, world
    rotations: np.ndarray       # (J, 4) float64, wxyz


StreamEvent = StreamSkeleton | StreamFrame | MocapFormatError


class _State(Enum):
    WAITING = "waiting for HIERARCHY"
    HIERARCHY = "reading HIERARCHY"
    MOTION = "reading the MOTION header"
    FRAMES = "reading frames"


class BvhStream:
    """Incremental parser of a BVH broadcast; `feed` returns what each chunk completed.

    Errors are returned as `MocapFormatError` events (with the stream's name and the line
    counted since the connection began), never raised: a live stream keeps going.
    """

    def __init__(
        self,
        *,
        name: str,
        units: str | float | None = None,
        joint_map: Mapping[str, str] | None = None,
        fallback_rate_hz: float = 30.0,
    ) -> None:
        self.name = name
        self.units = units
        self.joint_map = joint_map
        self.fallback_rate_hz = fallback_rate_hz
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new connection starts with its own HIERARCHY)."""
        self.state = _State.WAITING
        self.buffer = bytearray()       # the line begun and not yet ended
        self.line_number = 0
        self.header: list[str] = []
        self.header_bytes = 0
        self.header_start = 0
        self.discarding = False
        self.decoder: BvhDecoder | None = None
        self.frame_index = 0
        self.skipped = 0

    def feed(self, data: bytes) -> list[StreamEvent]:
        """Parse the complete lines of ``data`` (the rest waits for the next chunk).

        Only ``data`` is searched for line ends, so a line trickled in byte by byte costs
        linear time.
        """
        events: list[StreamEvent] = []
        *lines, rest = data.split(b"\n")
        if lines:
            lines[0] = bytes(self.buffer) + lines[0]
            self.buffer.clear()
        for raw in lines:
            self.line_number += 1
            if self.discarding:
                self.discarding = False
            elif len(raw) > MAX_LINE_BYTES:
                events.append(self._too_long())
            else:
                self._line(raw.decode("latin-1").rstrip("\r"), events)
        if not self.discarding:
            self.buffer += rest
            if len(self.buffer) > MAX_LINE_BYTES:
                events.append(self._too_long(self.line_number + 1))
                self.discarding = True
                self.buffer.clear()
        return events

    def _too_long(self, line: int | None = None) -> MocapFormatError:
        """A line beyond `MAX_LINE_BYTES`: refused, and a HIERARCHY being read is dropped."""
        if self.state in (_State.HIERARCHY, _State.MOTION):
            self.state = _State.WAITING
        return self._error(f"expected a line of at most {MAX_LINE_BYTES} bytes (the limit)", line)

    def _error(self, reason: str, line: int | None = None) -> MocapFormatError:
        return MocapFormatError(self.name, self.line_number if line is None else line, reason)

    def _line(self, line: str, events: list[StreamEvent]) -> None:
        stripped = line.strip()
        if stripped.upper() == "HIERARCHY":
            if self.state is _State.WAITING and self.skipped:
                events.append(
                    self._error(f"skipped {self.skipped} lines before the HIERARCHY")
                )
            self.state, self.header, self.header_start = _State.HIERARCHY, [line], self.line_number
            self.header_bytes = len(line)
            self.skipped = 0
            return
        if self.state is _State.WAITING:
            self.skipped += 1 if stripped else 0
        elif self.state is _State.HIERARCHY:
            self._hierarchy_line(line, stripped, events)
        elif self.state is _State.MOTION:
            self._motion_header_line(line, stripped, events)
        elif stripped:
            self._frame(stripped, events)

    def _hierarchy_line(self, line: str, stripped: str, events: list[StreamEvent]) -> None:
        if self._header_full(line, events):
            return
        self.header.append(line)
        if stripped.upper() == "MOTION":
            self.state = _State.MOTION

    def _header_full(self, line: str, events: list[StreamEvent]) -> bool:
        """True (and the HIERARCHY dropped) when ``line`` takes it past `MAX_HEADER_BYTES`."""
        self.header_bytes += len(line) + 1
        if self.header_bytes <= MAX_HEADER_BYTES:
            return False
        events.append(
            self._error(f"expected a HIERARCHY of at most {MAX_HEADER_BYTES} bytes (the limit)")
        )
        self.state, self.header = _State.WAITING, []
        return True

    def _motion_header_line(self, line: str, stripped: str, events: list[StreamEvent]) -> None:
        words = stripped.split()
        if not words:
            return
        if words[0].lower() in ("frames:", "frame"):
            if self._header_full(line, events):
                return
            self.header.append(line)
            if words[0].lower() == "frame":
                self._start(events, frame_time_given=True)
            return
        self._start(events, frame_time_given=False)
        if self.state is _State.FRAMES:
            self._frame(stripped, events)

    def _start(self, events: list[StreamEvent], *, frame_time_given: bool) -> None:
        try:
            hierarchy, after = parse_hierarchy(
                self.header, path=self.name, first_line=self.header_start
            )
            rate = self.fallback_rate_hz
            if frame_time_given:
                header = parse_motion_header(
                    self.header, after, path=self.name, require_count=False
                )
                rate = rate_from_frame_time(header.frame_time)
            decoder = make_decoder(
                hierarchy, path=self.name, units=self.units, joint_map=self.joint_map
            )
        except (MocapFormatError, ValueError) as error:
            events.append(
                error if isinstance(error, MocapFormatError) else self._error(str(error))
            )
            self.state = _State.WAITING
            return
        self.decoder, self.frame_index, self.state = decoder, 0, _State.FRAMES
        events.append(StreamSkeleton(decoder, rate, frame_time_given))

    def _frame(self, stripped: str, events: list[StreamEvent]) -> None:
        decoder = self.decoder
        if decoder is None:
            return
        words = stripped.split()
        if len(words) != decoder.channel_count:
            events.append(
                self._error(
                    f"expected {decoder.channel_count} values (the channels of the "
                    f"HIERARCHY), got {len(words)}"
                )
            )
            return
        try:
            values = np.array(words, dtype=np.float64)
        except ValueError:
            events.append(self._error("expected numbers only on a motion line"))
            return
        if check_values(values[None]) is not None:
            events.append(
                self._error(
                    f"expected finite numbers of magnitude at most {MAX_ABS_VALUE:g} "
                    "on a motion line"
                )
            )
            return
        root, rotations = decoder.decode(values[None])
        events.append(StreamFrame(self.frame_index, root[0], rotations[0]))
        self.frame_index += 1


class _Link(Enum):
    IDLE = "idle"
    CONNECTING = "connecting"
    CONNECTED = "connected"


class TcpClient:
    """A non-blocking TCP client that reconnects: `poll` returns received bytes and events.

    Events are ``"connected"``, ``"disconnected"`` (the peer closed or the link failed) and
    ``"failed"`` (a connection attempt did not succeed); after either of the last two the
    next attempt is made ``reconnect_s`` later.
    """

    def __init__(
        self, host: str, port: int, *, reconnect_s: float = 1.0, connect_timeout_s: float = 2.0
    ) -> None:
        if not 0 < port < 65536:
            raise ValueError(f"`port` must be in 1..65535, got {port}")
        self.address = (host, port)
        self.reconnect_s = reconnect_s
        self.connect_timeout_s = connect_timeout_s
        self.state = _Link.IDLE
        self.sock: socket.socket | None = None
        self.next_attempt = 0.0
        self.deadline = 0.0

    @property
    def connected(self) -> bool:
        """True while a connection is up."""
        return self.state is _Link.CONNECTED

    def close(self) -> None:
        """Drop the connection (no reconnect until the next `poll`)."""
        if self.sock is not None:
            self.sock.close()
        self.sock = None
        self.state = _Link.IDLE

    def _drop(self, now: float) -> None:
        self.close()
        self.next_attempt = now + self.reconnect_s

    def poll(self, timeout_s: float = 0.0) -> tuple[bytes, list[str]]:
        """Advance the link; wait up to ``timeout_s`` for data when connected."""
        now = time.monotonic()
        events: list[str] = []
        if self.state is _Link.IDLE and now >= self.next_attempt:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self.sock.setblocking(False)
            code = self.sock.connect_ex(self.address)
            if code in (0, errno.EINPROGRESS, errno.EWOULDBLOCK):
                self.state, self.deadline = _Link.CONNECTING, now + self.connect_timeout_s
            else:
                self._drop(now)
                events.append("failed")
        if self.state is _Link.CONNECTING and self.sock is not None:
            _, writable, _ = select.select([], [self.sock], [], 0)
            if writable:
                if self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR) == 0:
                    self.state = _Link.CONNECTED
                    events.append("connected")
                else:
                    self._drop(now)
                    events.append("failed")
            elif now > self.deadline:
                self._drop(now)
                events.append("failed")
        if self.state is not _Link.CONNECTED or self.sock is None:
            return b"", events
        readable, _, _ = select.select([self.sock], [], [], timeout_s)
        if not readable:
            return b"", events
        try:
            data = self.sock.recv(1 << 16)
        except (BlockingIOError, InterruptedError):
            return b"", events
        except OSError:
            data = b""
        if not data:
            self._drop(now)
            events.append("disconnected")
        return data, events
