"""The torque estimator node as a real process on a private bus: the features of a clip
published pose by pose are the offline pipeline's (causal filter) and it stops within 2 s
of SIGINT; and the streamer -> estimator graph runs end to end."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from nodes.mocap_streamer import load_clip
from nodes.torque_estimator import BodyConfig, EstimatorConfig, build_body, estimate
from protocol.bus import Publisher, Subscriber
from protocol.endpoints import BusEndpoints
from protocol.messages import Features, Status
from tests.integration.conftest import StatusWatch
from tools.launch_engine.testing import Command, free_bus

CLIP = "cmu_asfamc/02/02_01.amc"
SUBSCRIBED_S = 0.5
"""Time for a new subscription to travel through the proxy."""
FIELDS = ("com", "torques", "positions", "rotations", "contact_force", "residual")


@pytest.fixture(scope="module")
def bus() -> Iterator[str]:
    endpoints = free_bus()
    with Command("bus", "--bus", endpoints) as proxy:
        proxy.wait_for_line(r'"publish"', timeout=20)
        yield endpoints


def wait_running(sub: Subscriber, node: str, timeout_s: float) -> Status:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        got = sub.receive(0.2)
        if got is not None and isinstance(got.message, Status) and got.message.node == node \
                and got.message.state == "running":
            return got.message
    pytest.fail(f"{node} did not report running within {timeout_s} s")


def collect(sub: Subscriber, into: list[Features], until: int, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while len(into) < until and time.monotonic() < end:
        got = sub.receive(0.1)
        if got is not None and isinstance(got.message, Features):
            into.append(got.message)


def test_published_poses_give_the_offline_features(
        bus: str, data_dir: Path, node_errors: Callable[[str], StatusWatch]) -> None:
    node_errors(bus)
    motion = load_clip(data_dir / CLIP)
    track = estimate(build_body(motion.skeleton, BodyConfig()), motion.root_positions,
                     motion.rotations, motion.rate_hz, config=EstimatorConfig(causal=True))
    endpoints = BusEndpoints.parse(bus)
    received: list[Features] = []
    with Command("run", "torque_estimator", "--bus", bus) as node, \
            Subscriber(endpoints, ["/features", "/status"]) as sub, \
            Publisher(endpoints, source="/test_feeder") as pub:
        wait_running(sub, "/torque_estimator", 30)
        time.sleep(SUBSCRIBED_S)
        end = time.monotonic() + 20
        while not any("body of" in line for line in node.lines("err")):
            assert time.monotonic() < end, node.stderr
            pub.publish("/mocap/skeleton", motion.skeleton)
            time.sleep(0.2)
        for k in range(motion.frames):
            pub.publish("/mocap/pose", motion.pose(k))
            if k % 32 == 31:
                time.sleep(0.01)
        collect(sub, received, len(track.frame), 20)
        start = time.monotonic()
        node.interrupt()
        assert node.wait(10) == 0, node.stderr
        assert time.monotonic() - start < 2.0
    assert [m.frame for m in received] == track.frame.tolist()
    for i, message in enumerate(received):
        assert message.time_ns == track.time_ns[i]
        for name in FIELDS:
            offline = getattr(track.features, name)
            np.testing.assert_allclose(getattr(message, name), offline[i], rtol=0,
                                       atol=1e-6 * np.abs(offline).max(), err_msg=name)


def test_streamer_to_estimator_graph(bus: str, data_dir: Path,
                                     node_errors: Callable[[str], StatusWatch]) -> None:
    node_errors(bus)
    motion = load_clip(data_dir / CLIP)
    endpoints = BusEndpoints.parse(bus)
    received: list[Features] = []
    with Command("run", "torque_estimator", "--bus", bus, "--name", "estimator") as node, \
            Subscriber(endpoints, ["/features", "/status"]) as sub:
        wait_running(sub, "/estimator", 30)
        time.sleep(SUBSCRIBED_S)
        with Command("run", "mocap_streamer", "--bus", bus, "--param", "source=file",
                     "--param", f"clip={data_dir / CLIP}", "--param", "speed=2",
                     "--param", "exit_at_end=true") as streamer:
            collect(sub, received, motion.frames // 4, 30)
            assert streamer.wait(30) == 0, streamer.stderr
        node.interrupt()
        assert node.wait(10) == 0, node.stderr
    frames = [m.frame for m in received]
    assert len(frames) >= 0.9 * (motion.frames // 4)
    assert frames == sorted(set(frames))
    assert {m.skeleton for m in received} == {motion.skeleton.fingerprint()}
    for message in received:
        for name in FIELDS:
            assert np.isfinite(getattr(message, name)).all()
    vertical = np.array([m.contact_force[2] for m in received]) / 9.81
    assert 0.8 < np.median(vertical) < 1.2          # walking: about body weight on average
