"""The Node base class: parameters, topics, timers, heartbeat, counters, clean shutdown.

A node is a small subclass; its pure core lives elsewhere in its package::

    @dataclass(frozen=True, slots=True, kw_only=True)
    class EchoConfig:
        scale: float = 1.0                 # parameters, with defaults

        def __post_init__(self) -> None:
            if not self.scale > 0:
                raise ValueError(f"`scale` must be > 0, got {self.scale}")

    class EchoNode(Node):
        NAME = "echo"                      # default node name (--name overrides)
        Config = EchoConfig

        def setup(self) -> None:
            self.subscribe("/mocap/pose", self.on_pose, message_type=Pose)
            self.create_timer(0.5, self.on_timer)

        def on_pose(self, pose: Pose, header: Header) -> None:
            self.publish("/features", ...)

    def main(argv: list[str] | None = None) -> int:      # in nodes/<name>/node.py
        return protocol.node.main(EchoNode, argv)

`main` implements the process contract ``torquematch run NODE [--name N] [--namespace NS]
[--param key=value ...] [--remap /from:=/to ...] [--bus PUB,SUB] [--exit-with-parent[=PID]]``:
parameters are YAML scalars converted to the Config field types (`build_config`), an
unknown parameter or a failing ``__post_init__`` exits 2 with one line on stderr,
SIGINT/SIGTERM stop the node (exit 0) within the 2 s the launch engine allows, provided
callbacks return promptly. With ``--exit-with-parent`` (the launch engine passes its own
pid) the node also stops cleanly, exit 0, within `PARENT_CHECK_S` of its parent process
going away: the launch engine starts each node in a session of its own, so nothing else
would stop a node whose launcher was SIGKILLed.

Semantics:

- Topic names: absolute names (``/mocap/pose``) are used as they are, relative ones are
  put under the namespace (``pose`` in namespace ``/a`` is ``/a/pose``); then the remap
  table (keys resolved the same way) applies. ``/status`` goes through it too.
- Callbacks get ``(message, header)``. One that raises `ValueError` (including
  `ProtocolError`) rejects the message: it is counted as malformed and logged with topic
  and sequence number, and the node goes on. Any other exception is a bug and stops the
  node (exit 1).
- Counters (in every `Status` heartbeat on ``/status``, each `HEARTBEAT_S`): ``received``
  messages handed to callbacks, ``sent`` messages published (heartbeats not included),
  ``dropped`` messages missed as seen from gaps in the senders' sequence numbers,
  ``malformed`` messages that did not decode, had an unexpected type or were rejected.
- Timers fire at fixed times ``start + n * period`` on the monotonic clock; if the loop
  falls behind by whole periods, those ticks are skipped (``Timer.missed``), never
  bunched. Waiting happens in poll/sleep calls, never by spinning; timing is accurate to
  about 0.1 ms. Source nodes that pace themselves override `Node.run` and call
  `Node.spin_until` between publications (which keeps subscriptions, timers and the
  heartbeat going and returns False once a stop was requested).
- Messages a node publishes carry its fully qualified name as ``Header.source``.
- `FakeBus` replaces the sockets in unit tests: inject messages or raw garbage, drive
  the loop with `Node.spin_once` / `Node.spin_until` on a fake clock, inspect
  ``bus.published``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import os
import re
import signal
import socket
import sys
import time
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, Protocol

import yaml
import zmq

from protocol.bus import BusEndpoints, BusError, Publisher, Received, Subscriber
from protocol.codec import (
    DEFAULT_LIMITS,
    Frame,
    Header,
    Limits,
    ProtocolError,
    decode,
    decode_header,
    encode,
)
from protocol.messages import Message, Status

__all__ = [
    "HEARTBEAT_S",
    "PARENT_CHECK_S",
    "STATUS_TOPIC",
    "BusPort",
    "ConfigError",
    "Counters",
    "FakeBus",
    "NoConfig",
    "Node",
    "Timer",
    "ZmqPort",
    "build_config",
    "main",
    "parse_param",
    "parse_remap",
    "qualified_name",
]

STATUS_TOPIC = "/status"
HEARTBEAT_S = 1.0
PARENT_CHECK_S = 0.25
"""How often a node watching its parent (`Node.stop_with_parent`) checks it."""
MAX_BATCH = 256
"""Messages handled per `Node.spin_once` before timers get another look."""

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_LOG_EVERY_NS = 1_000_000_000


class ConfigError(ValueError):
    """Parameters that do not make a valid Config (unknown name, wrong type, bad value)."""


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class NoConfig:
    """The Config of a node without parameters."""


# -------------------------------------------------------------------------- parameters


def parse_param(text: str) -> tuple[str, str]:
    """``"name=value"`` -> ``("name", "value")`` (the value stays text until typed)."""
    name, sep, value = text.partition("=")
    name = name.strip()
    if not sep or not _NAME.fullmatch(name):
        raise ConfigError(f"--param {text!r}: expected name=value")
    return name, value


def parse_remap(text: str) -> tuple[str, str]:
    """``"/from:=/to"`` -> ``("/from", "/to")``."""
    source, sep, target = text.partition(":=")
    if not sep or not source.strip() or not target.strip():
        raise ConfigError(f"--remap {text!r}: expected /from:=/to")
    return source.strip(), target.strip()


def _yaml_scalar(text: str) -> object:
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def _convert(value: object, hint: Any, name: str) -> object:
    """``value`` (text from the command line, or a value from a launch file) as ``hint``."""
    origin = typing.get_origin(hint)
    if origin in (types.UnionType, typing.Union):
        options = [arg for arg in typing.get_args(hint) if arg is not type(None)]
        if len(options) != 1:
            raise ConfigError(f"parameter `{name}` has type {hint}, which --param cannot set")
        if value is None or (isinstance(value, str) and _yaml_scalar(value) is None):
            return None
        return _convert(value, options[0], name)
    if origin is tuple:
        args = typing.get_args(hint)
        if len(args) != 2 or args[1] is not Ellipsis:
            raise ConfigError(f"parameter `{name}` has type {hint}; use tuple[X, ...]")
        items = _yaml_scalar(value) if isinstance(value, str) else value
        if items is None:
            return ()
        if not isinstance(items, list | tuple):
            items = [value]
        return tuple(_convert(item, args[0], f"{name}[{i}]") for i, item in enumerate(items))
    parsed = _yaml_scalar(value) if isinstance(value, str) else value
    if hint is str:
        return parsed if isinstance(parsed, str) else (value if isinstance(value, str)
                                                       else str(value))
    if hint is Path:
        text = parsed if isinstance(parsed, str) else value
        if not isinstance(text, str | Path):
            raise ConfigError(f"parameter `{name}` expects a path, got {value!r}")
        return Path(text)
    if hint is bool:
        if type(parsed) is not bool:
            raise ConfigError(f"parameter `{name}` expects a bool (true/false), got {value!r}")
        return parsed
    if hint is int:
        if type(parsed) is not int:
            raise ConfigError(f"parameter `{name}` expects an int, got {value!r}")
        return parsed
    if hint is float:
        if type(parsed) in (int, float):
            return float(parsed)  # type: ignore[arg-type]
        try:
            return float(str(value))
        except ValueError:
            raise ConfigError(f"parameter `{name}` expects a number, got {value!r}") from None
    raise ConfigError(f"parameter `{name}` has type {hint}, which --param cannot set")


def build_config(config_class: type[Any], params: Mapping[str, object], *,
                 node: str = "node") -> Any:
    """One validated Config from parameters (text as on the command line, or values).

    Text values are parsed as YAML scalars and converted to the field's type: ``bool``
    (true/false), ``int``, ``float``, ``str`` (taken verbatim unless YAML-quoted),
    ``Path``, ``X | None`` (``null`` or empty for None) and ``tuple[X, ...]`` (a YAML
    list, or one value).

    Raises
    ------
    ConfigError
        An unknown parameter (the message lists the known ones), a value of the wrong
        type, or the Config's own validation (``__post_init__``) failing.
    """
    fields = {f.name: f for f in dataclasses.fields(config_class) if f.init}
    hints = typing.get_type_hints(config_class)
    kwargs: dict[str, object] = {}
    for name, value in params.items():
        if name not in fields:
            known = ", ".join(sorted(fields)) or "none"
            raise ConfigError(f"unknown parameter {name!r} for {node}; known: {known}")
        kwargs[name] = _convert(value, hints[name], name)
    try:
        return config_class(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{node}: {exc}") from exc


# ------------------------------------------------------------------------------- ports


class BusPort(Protocol):
    """What a `Node` needs from a bus: `ZmqPort` for real, `FakeBus` in tests."""

    def now_ns(self) -> int:
        """The monotonic clock, ns."""

    def attach(self, name: str) -> None:
        """Serve the node ``name`` (fully qualified): the source of what it publishes."""

    def subscribe(self, topic: str) -> None:
        """Deliver ``topic`` (resolved, absolute) from now on."""

    def publish(self, topic: str, msg: Message) -> int:
        """Send ``msg``; returns its sequence number on ``topic``."""

    def receive(self) -> tuple[str, Sequence[Any]] | None:
        """A waiting message on a subscribed topic as ``(topic, frames after the topic)``,
        without waiting; None if there is none."""

    def wait(self, timeout_ns: int) -> None:
        """Return when a message may be waiting, after `wake`, or after ``timeout_ns``."""

    def wake(self) -> None:
        """Make a `wait` in progress return (thread- and signal-safe)."""

    def close(self) -> None:
        """Release the sockets."""


class ZmqPort:
    """A node's connection to the real bus: a `Publisher` and a `Subscriber`, plus a
    wake-up socket pair that `wake` and signal handlers (``signal.set_wakeup_fd``) write to.
    """

    def __init__(self, endpoints: BusEndpoints, *, source: str,
                 limits: Limits = DEFAULT_LIMITS) -> None:
        self._publisher = Publisher(endpoints, source=source, limits=limits)
        self._subscriber = Subscriber(endpoints, limits=limits)
        self._wake_read, self._wake_write = socket.socketpair()
        self._wake_read.setblocking(False)
        self._wake_write.setblocking(False)
        self._poller = zmq.Poller()
        self._poller.register(self._subscriber.socket, zmq.POLLIN)
        self._poller.register(self._wake_read.fileno(), zmq.POLLIN)

    @property
    def wakeup_fd(self) -> int:
        """The fd to pass to ``signal.set_wakeup_fd``."""
        return self._wake_write.fileno()

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def attach(self, name: str) -> None:
        self._publisher.source = name

    def subscribe(self, topic: str) -> None:
        self._subscriber.subscribe(topic)

    def publish(self, topic: str, msg: Message) -> int:
        return self._publisher.publish(topic, msg)

    def receive(self) -> tuple[str, Sequence[Any]] | None:
        return self._subscriber.receive_frames(0.0)

    def wait(self, timeout_ns: int) -> None:
        """Poll the sockets for all but the last millisecond or so (poll timeouts are whole
        milliseconds and overshoot), then sleep the rest precisely (no spinning)."""
        if timeout_ns <= 0:
            return
        end = time.monotonic_ns() + timeout_ns
        whole_ms = timeout_ns // 1_000_000 - 1
        if whole_ms > 0:
            events = self._poller.poll(whole_ms)
            if events:
                self._drain_wake()
                return
        rest = end - time.monotonic_ns()
        if rest > 0:
            time.sleep(rest / 1e9)

    def _drain_wake(self) -> None:
        try:
            while self._wake_read.recv(4096):
                pass
        except BlockingIOError:
            pass

    def wake(self) -> None:
        with contextlib.suppress(OSError):
            self._wake_write.send(b"\0")

    def close(self) -> None:
        self._publisher.close()
        self._subscriber.close()
        self._wake_read.close()
        self._wake_write.close()


class FakeBus:
    """An in-memory `BusPort` for unit tests, with a fake monotonic clock.

    Messages go through the real codec both ways, so a test also proves they encode;
    what the node publishes has the node's name as source. `wait` returns at once when
    something is injected, else advances the clock by the timeout, so timers and
    heartbeats run deterministically without sleeping::

        bus = FakeBus()
        node = MyNode(MyNode.Config(), port=bus)
        node.start()
        bus.inject("/mocap/pose", pose)
        bus.inject_frames("/mocap/pose", [b"garbage"])
        node.spin_once()
        assert bus.messages("/features") ...
    """

    def __init__(self, *, start_ns: int = 1_000_000_000, limits: Limits = DEFAULT_LIMITS) -> None:
        self.clock_ns = start_ns
        self.limits = limits
        self.source = ""
        """The name of the node using this bus, set when the node is made."""
        self.subscriptions: set[str] = set()
        self.published: list[Received] = []
        self.closed = False
        self._queue: list[tuple[str, list[Frame]]] = []
        self._seq: dict[tuple[str, str], int] = {}
        self._out_seq: dict[str, int] = {}

    def now_ns(self) -> int:
        return self.clock_ns

    def advance(self, seconds: float) -> None:
        """Move the fake clock forward."""
        self.clock_ns += int(seconds * 1e9)

    def attach(self, name: str) -> None:
        if self.source and self.source != name:
            raise ValueError(f"this FakeBus already serves {self.source}; give {name} its own")
        self.source = name

    def subscribe(self, topic: str) -> None:
        self.subscriptions.add(topic)

    def publish(self, topic: str, msg: Message) -> int:
        seq = self._out_seq.get(topic, 0)
        self._out_seq[topic] = seq + 1
        frames = encode(msg, seq=seq, stamp_ns=time.time_ns(), source=self.source,
                        limits=self.limits)
        header, decoded = decode([bytes(frame) for frame in frames], limits=self.limits)
        self.published.append(Received(topic, header, decoded))
        return seq

    def inject(self, topic: str, msg: Message, *, source: str = "/fake_sender",
               seq: int | None = None, stamp_ns: int | None = None) -> None:
        """Queue ``msg`` as if ``source`` had published it (seq counts per topic and source
        unless given; give one to simulate a drop)."""
        key = (topic, source)
        number = self._seq.get(key, 0) if seq is None else seq
        self._seq[key] = number + 1
        frames = encode(msg, seq=number, stamp_ns=time.time_ns() if stamp_ns is None
                        else stamp_ns, source=source, limits=self.limits)
        self._queue.append((topic, [bytes(frame) for frame in frames]))

    def inject_frames(self, topic: str, frames: Sequence[bytes]) -> None:
        """Queue raw ``[message, *buffers]`` frames on ``topic`` (garbage welcome)."""
        self._queue.append((topic, list(frames)))

    def messages(self, topic: str) -> list[Message]:
        """Messages the node published on ``topic``, in order."""
        return [item.message for item in self.published if item.topic == topic]

    def receive(self) -> tuple[str, Sequence[Any]] | None:
        while self._queue:
            topic, frames = self._queue.pop(0)
            if topic in self.subscriptions:
                return topic, frames
        return None

    def wait(self, timeout_ns: int) -> None:
        if not self._queue and timeout_ns > 0:
            self.clock_ns += timeout_ns

    def wake(self) -> None:
        """Nothing to interrupt: `wait` never blocks."""

    def close(self) -> None:
        self.closed = True


# -------------------------------------------------------------------------------- node


@dataclasses.dataclass(slots=True)
class Counters:
    """What a node has handled so far (reported in every heartbeat)."""

    received: int = 0
    sent: int = 0
    dropped: int = 0
    malformed: int = 0


class Timer:
    """A periodic callback created by `Node.create_timer`."""

    __slots__ = ("callback", "cancelled", "missed", "next_ns", "period_ns")

    def __init__(self, period_ns: int, callback: Callable[[], None], first_ns: int) -> None:
        self.period_ns = period_ns
        self.callback = callback
        self.next_ns = first_ns
        self.missed = 0
        self.cancelled = False

    @property
    def period_s(self) -> float:
        return self.period_ns / 1e9

    def cancel(self) -> None:
        """Never fire again."""
        self.cancelled = True


@dataclasses.dataclass(slots=True)
class _Subscription:
    topic: str
    callback: Callable[[Any, Header], None]
    message_type: type[Any] | None


class Node:
    """Base class of every torquematch node (see the module docstring for the contract).

    Subclasses set `NAME` and `Config`, implement `setup` (and maybe `teardown`), and
    override `run` only for self-paced loops.
    """

    NAME: ClassVar[str] = "node"
    Config: ClassVar[type[Any]] = NoConfig

    def __init__(self, config: Any = None, *, port: BusPort, name: str | None = None,
                 namespace: str = "", remaps: Mapping[str, str] | None = None,
                 limits: Limits = DEFAULT_LIMITS) -> None:
        self.config = self.Config() if config is None else config
        if not isinstance(self.config, self.Config):
            raise TypeError(f"{type(self).__name__}: config must be a {self.Config.__name__}, "
                            f"got {type(self.config).__name__}")
        self.namespace = _namespace(namespace)
        self.name = qualified_name(self.NAME if name is None else name, namespace)
        self.log = logging.getLogger(f"node{self.name.replace('/', '.')}")
        self.limits = limits
        self.counters = Counters()
        self.detail = ""
        self._port = port
        self._remaps = {self._qualify(a): self._qualify(b) for a, b in (remaps or {}).items()}
        self._subscriptions: dict[str, list[_Subscription]] = {}
        self._timers: list[Timer] = []
        self._last_seq: dict[tuple[str, str], int] = {}
        self._last_warning: dict[str, tuple[int, int]] = {}
        self._stop = False
        self._started_ns = 0
        self._state = "starting"
        self._status_topic = self.resolve(STATUS_TOPIC)
        port.attach(self.name)

    # ---------------------------------------------------------------- for subclasses

    def setup(self) -> None:
        """Subscribe, create timers and publishers' state; called once by `start`."""

    def teardown(self) -> None:
        """Release what `setup` acquired; called once when the node stops."""

    def run(self) -> None:
        """The main loop: handle messages and timers until a stop is requested."""
        while not self._stop:
            self.spin_once()

    def resolve(self, topic: str) -> str:
        """The bus name of ``topic`` after namespacing and remapping."""
        qualified = self._qualify(topic)
        return self._remaps.get(qualified, qualified)

    def subscribe(self, topic: str, callback: Callable[[Any, Header], None], *,
                  message_type: type[Any] | None = None) -> None:
        """Call ``callback(message, header)`` for each message on ``topic``; with
        ``message_type``, messages of other types count as malformed."""
        resolved = self.resolve(topic)
        if resolved not in self._subscriptions:
            self._subscriptions[resolved] = []
            self._port.subscribe(resolved)
        self._subscriptions[resolved].append(_Subscription(resolved, callback, message_type))

    def publish(self, topic: str, msg: Message) -> int:
        """Publish ``msg`` on ``topic`` (resolved); returns its sequence number.

        Raises `ProtocolError` if ``msg`` does not encode (a bug in the caller).
        """
        seq = self._port.publish(self.resolve(topic), msg)
        self.counters.sent += 1
        return seq

    def create_timer(self, period_s: float, callback: Callable[[], None]) -> Timer:
        """Call ``callback()`` every ``period_s`` seconds, first one period from now."""
        if not period_s > 0:
            raise ValueError(f"`period_s` must be > 0, got {period_s}")
        period_ns = max(1, round(period_s * 1e9))
        timer = Timer(period_ns, callback, self._port.now_ns() + period_ns)
        self._timers.append(timer)
        return timer

    def now_ns(self) -> int:
        """The node's monotonic clock (fake under `FakeBus`), ns."""
        return self._port.now_ns()

    @property
    def stopping(self) -> bool:
        """Whether a stop was requested."""
        return self._stop

    def request_stop(self) -> None:
        """Ask the loop to finish (safe from signal handlers and other threads)."""
        self._stop = True
        self._port.wake()

    def stop_with_parent(self, parent_pid: int) -> Timer:
        """Stop, as on SIGTERM, once process ``parent_pid`` is no longer this process's
        parent (it died, even by SIGKILL, and the node was re-parented); checked every
        `PARENT_CHECK_S` by a timer, so while the loop spins.

        ``os.getppid()`` rather than Linux's ``PR_SET_PDEATHSIG``: it works everywhere,
        and the death signal fires when the parent *thread* that forked the child ends,
        which is not the same as the launcher going away.
        """

        def check() -> None:
            if os.getppid() != parent_pid:
                timer.cancel()
                self.request_stop()
                self.log.warning("parent process %d is gone; stopping", parent_pid)

        timer = self.create_timer(PARENT_CHECK_S, check)
        return timer

    # ------------------------------------------------------------------- the loop

    def start(self) -> None:
        """Send a "starting" heartbeat, run `setup`, then heartbeat "running" every
        `HEARTBEAT_S`."""
        self._started_ns = self._port.now_ns()
        self._heartbeat()
        self.setup()
        self._state = "running"
        self.create_timer(HEARTBEAT_S, self._heartbeat)
        self._heartbeat()

    def spin_once(self, timeout_s: float = 0.25) -> None:
        """Wait for a message, the next timer or ``timeout_s`` (whichever is first), then
        fire the due timers and handle up to `MAX_BATCH` waiting messages."""
        now = self._port.now_ns()
        until = now + int(timeout_s * 1e9)
        for timer in self._timers:
            if not timer.cancelled and timer.next_ns < until:
                until = timer.next_ns
        handled = self._handle_messages()
        if not handled and until > now and not self._stop:
            self._port.wait(until - now)
            self._handle_messages()
        self._fire_timers()

    def spin_until(self, deadline_ns: int) -> bool:
        """Keep handling messages and timers until the monotonic clock reaches
        ``deadline_ns`` (see `now_ns`); False if a stop was requested first."""
        while not self._stop:
            remaining = deadline_ns - self._port.now_ns()
            if remaining <= 0:
                return True
            self.spin_once(min(remaining / 1e9, 0.25))
        return False

    def shutdown(self) -> None:
        """Run `teardown`, send the last heartbeat (state "stopping") and close the port."""
        self._state = "stopping"
        try:
            self.teardown()
        finally:
            try:
                self._heartbeat()
            finally:
                self._port.close()

    def spin(self) -> None:
        """`start`, `run` until stopped, `shutdown`: the whole life of a node process."""
        self.start()
        try:
            self.run()
        finally:
            self.shutdown()

    # ------------------------------------------------------------------ internals

    def _qualify(self, topic: str) -> str:
        if not topic or topic.startswith("~"):
            raise ValueError(f"topic {topic!r}: use /absolute or relative names")
        if topic.startswith("/"):
            return topic
        return f"{self.namespace.rstrip('/')}/{topic}"

    def _fire_timers(self) -> None:
        now = self._port.now_ns()
        for timer in list(self._timers):
            if timer.cancelled:
                self._timers.remove(timer)
                continue
            if timer.next_ns > now:
                continue
            late = (now - timer.next_ns) // timer.period_ns
            timer.missed += late
            timer.next_ns += (late + 1) * timer.period_ns
            timer.callback()

    def _handle_messages(self) -> int:
        handled = 0
        while handled < MAX_BATCH and not self._stop:
            got = self._port.receive()
            if got is None:
                break
            handled += 1
            self._dispatch(*got)
        return handled

    def _dispatch(self, topic: str, frames: Sequence[Any]) -> None:
        try:
            if len(frames) > self.limits.max_frames:
                raise ProtocolError(f"more than {self.limits.max_frames} frames")
            header, message = decode(frames, limits=self.limits)
        except ProtocolError as exc:
            self._malformed(topic, _header_or_none(frames, self.limits), str(exc))
            return
        self._count_gap(topic, header)
        for sub in self._subscriptions.get(topic, ()):
            if sub.message_type is not None and type(message) is not sub.message_type:
                self._malformed(topic, header, f"expected {sub.message_type.__name__}, "
                                               f"got {header.type}")
                continue
            try:
                sub.callback(message, header)
            except ValueError as exc:
                self._malformed(topic, header, f"rejected by {_callable_name(sub.callback)}: "
                                               f"{exc}")
                continue
            self.counters.received += 1

    def _count_gap(self, topic: str, header: Header) -> None:
        key = (topic, header.source)
        last = self._last_seq.get(key)
        if last is not None and header.seq > last + 1:
            self.counters.dropped += header.seq - last - 1
        self._last_seq[key] = header.seq

    def _malformed(self, topic: str, header: Header | None, reason: str) -> None:
        self.counters.malformed += 1
        where = topic if header is None else f"{topic} seq {header.seq} from {header.source}"
        self.detail = f"malformed message on {where}: {reason}"[:500]
        now = self._port.now_ns()
        last, suppressed = self._last_warning.get(topic, (now - _LOG_EVERY_NS, 0))
        if now - last >= _LOG_EVERY_NS:
            more = f" ({suppressed} more since the last report)" if suppressed else ""
            self.log.warning("%s%s", self.detail, more)
            self._last_warning[topic] = (now, 0)
        else:
            self._last_warning[topic] = (last, suppressed + 1)

    def _heartbeat(self) -> None:
        c = self.counters
        status = Status(node=self.name, pid=os.getpid(),
                        uptime_s=(self._port.now_ns() - self._started_ns) / 1e9,
                        received=c.received, sent=c.sent, dropped=c.dropped,
                        malformed=c.malformed, state=self._state, detail=self.detail)
        self._port.publish(self._status_topic, status)


def _header_or_none(frames: Sequence[Any], limits: Limits) -> Header | None:
    try:
        return decode_header(frames[0], limits=limits)
    except (ProtocolError, IndexError):
        return None


def _callable_name(callback: Callable[..., Any]) -> str:
    return getattr(callback, "__qualname__", None) or repr(callback)


def qualified_name(name: str, namespace: str = "") -> str:
    """The fully qualified node name, e.g. ``("streamer", "a/b")`` -> ``/a/b/streamer``."""
    if not _NAME.fullmatch(name):
        raise ValueError(f"node name {name!r}: use letters, digits and _")
    return f"{_namespace(namespace).rstrip('/')}/{name}"


def _namespace(text: str) -> str:
    parts = [part for part in text.strip().split("/") if part]
    for part in parts:
        if not _NAME.fullmatch(part):
            raise ValueError(f"namespace {text!r}: use letters, digits and _ between slashes")
    return "/" + "/".join(parts)


# -------------------------------------------------------------------------------- main


def _package_name(node_class: type[Node]) -> str:
    parts = node_class.__module__.split(".")
    return parts[1] if len(parts) >= 3 and parts[0] == "nodes" else node_class.NAME


def _parameters_help(config_class: type[Any]) -> str:
    """One line per parameter: name, type and default, for ``--help``."""
    hints = typing.get_type_hints(config_class)
    lines = []
    for field in dataclasses.fields(config_class):
        if not field.init:
            continue
        default = (repr(field.default) if field.default is not dataclasses.MISSING
                   else "required")
        hint = hints[field.name]
        name = str(hint) if typing.get_origin(hint) is not None else hint.__name__
        lines.append(f"  {field.name} ({name}, default {default})")
    return "parameters (--param NAME=VALUE):\n" + ("\n".join(lines) or "  none")


def _parser(prog: str, config_class: type[Any]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description="Run one torquematch node.",
                                     epilog=_parameters_help(config_class),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--name", help="node name (default: the node's own)")
    parser.add_argument("--namespace", default="", help="namespace for relative topics")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="set a parameter (YAML scalar); repeatable")
    parser.add_argument("--remap", action="append", default=[], metavar="/FROM:=/TO",
                        help="rename a topic; repeatable")
    parser.add_argument("--bus", metavar="PUB,SUB[,curve=DIR]",
                        help="bus endpoints (default: $TORQUEMATCH_BUS or loopback)")
    parser.add_argument("--exit-with-parent", nargs="?", type=_pid, const=0, metavar="PID",
                        help="stop when the parent process goes away (with PID: when PID, "
                             "which should be the parent, is no longer the parent); the "
                             "launch engine passes its pid")
    return parser


def _pid(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a process id, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a process id >= 1, got {value}")
    return value


def _fail(prog: str, code: int, text: str) -> int:
    print(f"{prog}: error: {text}", file=sys.stderr)
    return code


def main(node_class: type[Node], argv: Sequence[str] | None = None) -> int:
    """Run ``node_class`` as a process under the process contract; returns the exit code.

    0 after a stop by SIGINT/SIGTERM (or the node finishing `run`), 2 for bad options or
    parameters, 1 when the node cannot start (its `setup` raising `ValueError` or
    `OSError`, the bus failing) or dies of an unexpected exception (logged).
    """
    prog = f"torquematch run {_package_name(node_class)}"
    parser = _parser(prog, node_class.Config)
    args = parser.parse_args(sys.argv[1:] if argv is None else list(argv))
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                            format="%(levelname)s %(name)s: %(message)s")
    try:
        params = dict(parse_param(text) for text in args.param)
        remaps = dict(parse_remap(text) for text in args.remap)
        config = build_config(node_class.Config, params, node=prog.removeprefix(
            "torquematch run "))
        endpoints = (BusEndpoints.parse(args.bus) if args.bus is not None
                     else BusEndpoints.from_environment())
    except ValueError as exc:
        return _fail(prog, 2, str(exc))
    name = args.name or node_class.NAME
    try:
        port = ZmqPort(endpoints, source=qualified_name(name, args.namespace))
    except (ValueError, BusError) as exc:
        return _fail(prog, 2 if isinstance(exc, ValueError) else 1, str(exc))
    try:
        node = node_class(config, port=port, name=name, namespace=args.namespace,
                          remaps=remaps)
    except (ValueError, TypeError) as exc:
        port.close()
        return _fail(prog, 2, str(exc))
    if args.exit_with_parent is not None:
        node.stop_with_parent(args.exit_with_parent or os.getppid())
    return _run_process(node, port, prog)


def _run_process(node: Node, port: ZmqPort, prog: str) -> int:
    signals = (signal.SIGINT, signal.SIGTERM)
    previous = {sig: signal.getsignal(sig) for sig in signals}
    old_fd = signal.set_wakeup_fd(port.wakeup_fd, warn_on_full_buffer=False)

    def on_signal(signum: int, frame: types.FrameType | None) -> None:
        if node.stopping:
            raise KeyboardInterrupt
        node.log.info("stopping on %s", signal.Signals(signum).name)
        node.request_stop()

    for sig in signals:
        signal.signal(sig, on_signal)
    try:
        try:
            node.start()
        except (ValueError, OSError, BusError) as exc:
            port.close()
            return _fail(prog, 1, str(exc))
        try:
            node.run()
        finally:
            node.shutdown()
    except KeyboardInterrupt:
        return 130
    except Exception:
        node.log.exception("node died")
        return 1
    finally:
        signal.set_wakeup_fd(old_fd)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0

