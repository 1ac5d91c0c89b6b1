"""`FakeBus`: an in-memory bus for unit tests of nodes, with a fake monotonic clock."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

from protocol.bus import Received
from protocol.codec import DEFAULT_LIMITS, Frame, Limits, decode, encode, topic_prefix
from protocol.messages import Message

__all__ = ["FakeBus"]


class FakeBus:
    """A `protocol.node.BusPort` without sockets: inject messages or raw garbage, drive
    the node with `Node.spin_once` / `Node.spin_until`, inspect ``published``.

    Messages go through the real codec both ways, so a test also proves they encode;
    what the node publishes has the node's name as source. Delivery filters on the
    topic prefix of the bus frame, as the subscriber socket does. `wait` returns at once
    when something is injected, else advances the clock by the timeout, so timers and
    heartbeats run deterministically without sleeping::

        bus = FakeBus()
        node = MyNode(MyNode.Config(), port=bus)
        node.start()
        bus.inject("/mocap/pose", pose)
        bus.inject_frames([topic_prefix("/mocap/pose") + b"garbage"])
        node.spin_once()
        assert bus.messages("/features") ...
    """

    def __init__(self, *, start_ns: int = 1_000_000_000, limits: Limits = DEFAULT_LIMITS) -> None:
        self.clock_ns = start_ns
        self.limits = limits
        self.source = ""
        """The name of the node using this bus, set when the node is made."""
        self.subscriptions: dict[str, bytes] = {}
        """Subscribed topics and the bus-frame prefix of each."""
        self.published: list[Received] = []
        self.closed = False
        self._queue: list[list[Frame]] = []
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
        self.subscriptions[topic] = topic_prefix(topic)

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
                        else stamp_ns, source=source, topic=topic, limits=self.limits)
        self._queue.append([bytes(frame) for frame in frames])

    def inject_frames(self, frames: Sequence[bytes]) -> None:
        """Queue raw bus frames ``[bus frame, *buffers]`` (garbage welcome); delivered if
        the first starts with a subscribed topic's prefix (`protocol.codec.topic_prefix`)."""
        self._queue.append(list(frames))

    def messages(self, topic: str) -> list[Message]:
        """Messages the node published on ``topic``, in order."""
        return [item.message for item in self.published if item.topic == topic]

    def receive(self) -> list[Any] | None:
        while self._queue:
            frames = self._queue.pop(0)
            first = bytes(frames[0]) if frames else b""
            if any(first.startswith(prefix) for prefix in self.subscriptions.values()):
                return frames
        return None

    def wait(self, timeout_ns: int) -> None:
        if not self._queue and timeout_ns > 0:
            self.clock_ns += timeout_ns

    def wake(self) -> None:
        """Nothing to interrupt: `wait` never blocks."""

    def close(self) -> None:
        self.closed = True
