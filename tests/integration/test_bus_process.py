"""``torquematch bus`` as its own process: ready line, forwarding between processes,
clean stop, clear failures, CURVE from a generated key directory."""

from __future__ import annotations

import json
import signal
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zmq

from protocol.bus import Publisher, Subscriber
from protocol.codec import topic_prefix
from protocol.endpoints import BusEndpoints, KeyDirectory
from protocol.messages import Pose
from tests.integration.test_node_process import Child


@pytest.fixture
def children() -> Iterator[list[Child]]:
    started: list[Child] = []
    yield started
    for child in started:
        child.close()


def bus_command(children: list[Child], *args: str) -> Child:
    child = Child([sys.executable, "-m", "tools.cli", "bus", *args])
    children.append(child)
    return child


def ready(child: Child) -> BusEndpoints:
    line = json.loads(child.line(20))
    assert line["pid"] == child.process.pid
    return BusEndpoints(line["publish"], line["subscribe"])


def pose(frame: int) -> Pose:
    return Pose(skeleton="s", clip="c", frame=frame, time_ns=0, root_position=np.zeros(3),
                rotations=np.ones((4, 4)))


def relay(endpoints: BusEndpoints, frames: int = 3) -> list[int]:
    """Publish poses through the bus from this process until ``frames`` come back."""
    received: list[int] = []
    with Subscriber(endpoints, ["/mocap/pose"]) as sub, \
            Publisher(endpoints, source="/test") as pub:
        end = time.monotonic() + 10
        frame = 0
        while len(received) < frames and time.monotonic() < end:
            pub.publish("/mocap/pose", pose(frame))
            frame += 1
            got = sub.receive(0.1)
            if got is not None:
                received.append(got.message.frame)  # type: ignore[union-attr]
    return received


def test_bus_forwards_and_stops_cleanly(children: list[Child]) -> None:
    child = bus_command(children, "--bus", "tcp://127.0.0.1:*,tcp://127.0.0.1:*")
    endpoints = ready(child)
    received = relay(endpoints)
    assert len(received) == 3 and received == sorted(received)
    start = time.monotonic()
    child.process.send_signal(signal.SIGTERM)
    assert child.wait(10) == 0
    assert time.monotonic() - start < 2.0


def test_bus_reads_the_environment_variable(children: list[Child], monkeypatch:
                                            pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TORQUEMATCH_BUS", "tcp://127.0.0.1:*,tcp://127.0.0.1:*")
    child = bus_command(children)
    endpoints = ready(child)
    assert endpoints.publish.startswith("tcp://127.0.0.1:")
    child.process.send_signal(signal.SIGINT)
    assert child.wait(10) == 0


def test_port_in_use_exits_1_with_one_line(children: list[Child]) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        child = bus_command(children, "--bus", f"tcp://127.0.0.1:{port},tcp://127.0.0.1:*")
        assert child.wait(20) == 1
    time.sleep(0.1)
    lines = "".join(child.stderr).strip().splitlines()
    assert lines[-1].startswith("torquematch bus: error: bus publish endpoint: cannot bind")


def test_off_host_without_keys_exits_2(children: list[Child]) -> None:
    child = bus_command(children, "--bus", "tcp://*:7511,tcp://*:7512")
    assert child.wait(20) == 2
    time.sleep(0.1)
    lines = "".join(child.stderr).strip().splitlines()
    assert len(lines) == 1 and "requires CURVE keys" in lines[0]


def test_curve_bus_from_generated_keys(children: list[Child], tmp_path: Path) -> None:
    keys_dir = tmp_path / "keys"
    generate = bus_command(children, "--generate-keys", str(keys_dir))
    assert json.loads(generate.line(20)) == {"keys": str(keys_dir)}
    assert generate.wait(10) == 0
    child = bus_command(children, "--bus",
                        f"tcp://127.0.0.1:*,tcp://127.0.0.1:*,curve={keys_dir}")
    bound = ready(child)
    secure = BusEndpoints(bound.publish, bound.subscribe, KeyDirectory(keys_dir))
    assert len(relay(secure)) == 3
    child.process.send_signal(signal.SIGTERM)
    assert child.wait(10) == 0


def memory_mb(pid: int) -> tuple[float, float]:
    """Resident and peak resident memory of ``pid``, MiB (Linux)."""
    with open(f"/proc/{pid}/status") as status:
        fields = dict(line.split(":", 1) for line in status)
    return int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_subscriber_that_never_reads_costs_the_proxy_at_most_its_queue_bytes(
        children: list[Child]) -> None:
    """The flood that took the proxy to 3.1 GB (2 MB frames to a subscriber that never
    reads) is refused, and one of frames under the limit stays within ``--queue-bytes``."""
    queue_mib, frame_bytes = 16, 128 * 1024
    bus = bus_command(children, "--bus", "tcp://127.0.0.1:*,tcp://127.0.0.1:*",
                      "--queue-bytes", str(queue_mib * 2**20),
                      "--max-frame-bytes", str(frame_bytes))
    endpoints = ready(bus)
    _, before = memory_mb(bus.process.pid)
    context = zmq.Context()
    stalled = context.socket(zmq.SUB)                # subscribes to everything, never reads
    stalled.rcvhwm = 1
    stalled.setsockopt(zmq.RCVBUF, 65536)
    stalled.subscribe(b"")
    stalled.connect(endpoints.subscribe)
    flood = context.socket(zmq.PUB)
    flood.sndhwm = 0
    try:
        relay(endpoints, 1)                              # the proxy forwards
        time.sleep(0.5)                                  # the stalled subscription too
        flood.connect(endpoints.publish)
        time.sleep(0.2)
        for _ in range(100):                             # 200 MB, never taken
            flood.send(topic_prefix("/flood") + b"\0" * 2_000_000, copy=False)
        time.sleep(0.5)                                  # reconnected after the refusals
        under = topic_prefix("/flood") + b"\0" * (frame_bytes - 64)
        for _ in range(1000):                            # 125 MiB, 8 x the budget
            flood.send(under, copy=False)
        time.sleep(2.0)
        _, peak = memory_mb(bus.process.pid)
        assert len(relay(endpoints, 3)) == 3             # the proxy still serves
    finally:
        stalled.close(0)
        flood.close(0)
        context.term()
    slack_mib = 24            # kernel socket buffers and ZeroMQ's batching; measured ~10
    assert peak - before < queue_mib + slack_mib, (before, peak)
    bus.process.send_signal(signal.SIGTERM)
    assert bus.wait(10) == 0
