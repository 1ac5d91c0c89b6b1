"""The viewer in a replay graph (streamer, torque estimator, Foxglove bridge as real
processes on a private bus), seen by a plain WebSocket client speaking Foxglove's
subprotocol: the stick figure is the pose's forward kinematics to 1 mm, the match figure
appears once matches flow, the plots carry finite values; and a client that connects and
never reads leaves the stream's rate unchanged and the bridge's memory bounded."""

from __future__ import annotations

import base64
import contextlib
import json
import math
import os
import re
import socket
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from nodes.foxglove_bridge.core import TOPICS
from nodes.foxglove_bridge.testing import SUBPROTOCOL, FoxgloveClient
from nodes.index_server.database import Motion, write_database
from nodes.mocap_streamer import forward_kinematics, load_clip, resample
from protocol.bus import MalformedMessage, Publisher, Subscriber
from protocol.endpoints import BusEndpoints
from protocol.messages import FEATURE_SETS, Match, Pose, Skeleton
from tools.launch_engine.testing import Command, free_bus

ROOT = Path(__file__).resolve().parents[2]
CLIP = "cmu_asfamc/01/01_01.amc"
MOTION = "01_01"


def _graph(tmp_path: Path, *, viewer: dict[str, str]) -> Path:
    """A replay graph with the estimator and the viewer fragment, its arguments given."""
    items = "".join(f"\n    - {{name: {k}, value: \"{v}\"}}" for k, v in viewer.items())
    path = tmp_path / "viewer_graph.launch.yaml"
    path.write_text(textwrap.dedent(f"""\
        launch:
        - arg: {{name: clip}}
        - include:
            file: {ROOT / 'launch' / 'replay.launch.yaml'}
            arg:
            - {{name: clip, value: $(var clip)}}
            - {{name: loop, value: "true"}}
            - {{name: wait_for, value: /estimator}}
        - node: {{exec: torque_estimator, name: estimator}}
        - include:
            file: {ROOT / 'launch' / 'viewer.launch.yaml'}
            arg:""") + items + "\n")
    return path


def _database(path: Path, data_dir: Path) -> Path:
    """A database of one motion, the replayed clip itself (features are not used here)."""
    frames = resample(load_clip(data_dir / CLIP), 30.0).frames
    motion = Motion(name=MOTION, file=CLIP, subject="cmu_01", label="jumping", first_row=0,
                    frames=frames, rate_hz=30.0)
    write_database(path, motions=[motion], parts=[
        {name: np.zeros((frames, dim), np.float32) for name, dim in FEATURE_SETS.items()}],
        manifest={"build": {"rate_hz": 30.0, "filter": "causal", "data_dir": str(data_dir)},
                  "scaling": "standard", "software": {}})
    return path


@pytest.fixture
def bus() -> str:
    return free_bus()


@contextlib.contextmanager
def _started(tmp_path: Path, bus: str, data_dir: Path, **viewer: str) -> Iterator[Command]:
    graph = _graph(tmp_path, viewer={"viewer_port": "0", **viewer})
    with Command("launch", str(graph), f"clip:={data_dir / CLIP}",
                 env={"TORQUEMATCH_BUS": bus, "TORQUEMATCH_DATA": str(data_dir)},
                 cwd=ROOT) as command:
        yield command


def _url(launch: Command) -> str:
    line = launch.wait_for_line(r"Foxglove WebSocket on ws://", timeout=60)
    found = re.search(r"ws://[0-9.]+:\d+", line)
    assert found, line
    return found.group(0)


class MatchFeed:
    """Publishes a `Match` naming the replayed clip's motion every 0.1 s, as the matcher
    would, with latency stamps 5 and 8 ms before publication."""

    def __init__(self, bus: str) -> None:
        self._publisher = Publisher(BusEndpoints.parse(bus), source="/test_matcher")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        frame = 0
        while not self._stop.wait(0.1):
            now = time.time_ns()
            self._publisher.publish("/matches", Match(
                clip=CLIP, frame=frame, time_ns=frame * 33_333_333, pose_stamp_ns=now - 8 * 10**6,
                features_stamp_ns=now - 5 * 10**6, motions=(MOTION, "other"),
                labels=("jumping", "walking"), subjects=("cmu_01", "cmu_02"),
                scores=np.array([0.25, 0.5], np.float32),
                spans=np.array([[0, 10 + frame], [0, 5]], np.int32)), stamp_ns=now)
            frame += 3

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self._publisher.close()


def test_the_viewer_shows_the_performer_its_match_and_the_plots(
        tmp_path: Path, bus: str, data_dir: Path, node_errors) -> None:
    db = _database(tmp_path / "db", data_dir)
    node_errors(bus)
    with _started(tmp_path, bus, data_dir, db=str(db)) as launch:
        url = _url(launch)
        poses: dict[int, Pose] = {}
        skeletons: list[Skeleton] = []
        feed = None
        with Subscriber(BusEndpoints.parse(bus), ["/mocap/pose", "/mocap/skeleton"]) as graph, \
                FoxgloveClient(url) as client:
            ids = client.wait_for_topics(set(TOPICS), timeout_s=30)
            client.subscribe(list(ids.values()))
            feed = MatchFeed(bus)
            try:
                seen: dict[str, list] = {}
                checked_scenes = 0
                deadline = time.monotonic() + 60
                while time.monotonic() < deadline and not (
                        checked_scenes >= 20 and all(len(seen.get(t, ())) >= 3 for t in TOPICS)
                        and any(_entity(u, "match") for u in seen["/viewer/scene"])):
                    while (got := _receive_quietly(graph)) is not None:
                        if isinstance(got.message, Pose):
                            poses[got.header.stamp_ns] = got.message
                        elif isinstance(got.message, Skeleton) and not skeletons:
                            skeletons.append(got.message)
                    item = client.receive(1.0)
                    if item is None:
                        continue
                    seen.setdefault(item.topic, []).append(item.message)
                    if item.topic == "/viewer/scene" and skeletons:
                        checked_scenes += _check_performer(item.message, poses, skeletons[0])
            finally:
                feed.close()
        assert checked_scenes >= 20, (checked_scenes, {t: len(v) for t, v in seen.items()},
                                      launch.stderr[-3000:])
        assert all(len(seen.get(t, ())) >= 3 for t in TOPICS), {t: len(v) for t, v in
                                                                seen.items()}
        match = next(_entity(u, "match") for u in seen["/viewer/scene"] if _entity(u, "match"))
        assert len(match.spheres) == len(skeletons[0].joint_names)
        label = match.texts[0].text
        assert "jumping" in label and "cmu_01" in label and "01_01 #" in label
        for topic in ("/viewer/grf", "/viewer/torques", "/viewer/match", "/viewer/latency"):
            for message in seen[topic]:
                numbers = _numbers(message)
                assert numbers and all(math.isfinite(x) for x in numbers), (topic, message)
        assert seen["/viewer/latency"][-1]["match_ms"] > 0
        assert 0.5 < max(m["vertical_bw"] for m in seen["/viewer/grf"]) < 5.0


def _receive_quietly(subscriber: Subscriber):
    try:
        return subscriber.receive(0.0)
    except MalformedMessage:
        return None


def _entity(update, entity_id: str):
    return next((e for e in update.entities if e.id == entity_id), None)


def _check_performer(update, poses: dict[int, Pose], skeleton: Skeleton) -> int:
    """1 if the update's performer is the forward kinematics of its pose to 1 mm (the pose
    found by its publication stamp), 0 if that pose was not seen."""
    performer = _entity(update, "performer")
    stamp = performer.timestamp.seconds * 10**9 + performer.timestamp.nanos
    pose = poses.get(stamp)
    if pose is None or pose.skeleton != skeleton.fingerprint():
        return 0
    expected, _ = forward_kinematics(skeleton, pose.root_position[None], pose.rotations[None])
    got = np.array([[s.pose.position.x, s.pose.position.y, s.pose.position.z]
                    for s in performer.spheres])
    np.testing.assert_allclose(got, expected[0], atol=1e-3)
    return 1


def _numbers(message: object) -> list[float]:
    stack, found = [message], []
    while stack:
        item = stack.pop()
        if isinstance(item, dict):
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)
        elif isinstance(item, (int, float)) and not isinstance(item, bool):
            found.append(float(item))
    return found


def _hz(bus: str, seconds: float) -> float:
    with Command("topic", "hz", "/mocap/pose", "--duration", str(seconds), "--bus", bus) as hz:
        assert hz.wait(seconds + 30) == 0, hz.stderr
    measured = [float(x) for x in re.findall(r"average rate: ([0-9.]+)", hz.stdout)]
    assert measured, hz.stdout
    return measured[-1]


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for {pid}")


def _bridge_pid(launch: Command) -> int:
    for pid in launch.descendants():
        try:
            if b"foxglove_bridge" in Path(f"/proc/{pid}/cmdline").read_bytes():
                return pid
        except OSError:
            continue
    raise AssertionError(f"no bridge process:\n{launch.stderr}")


class IdleClient:
    """Connects with the subprotocol, subscribes to every channel, then never reads
    (a tiny receive buffer, so the server's send side backs up at once)."""

    def __init__(self, url: str) -> None:
        host, port = url.removeprefix("ws://").rsplit(":", 1)
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        self.sock.settimeout(10)
        self.sock.connect((host, int(port)))
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            f"GET / HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
            f"Sec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n".encode())
        received = b""
        deadline = time.monotonic() + 10
        while b'"op":"advertise"' not in received or not received.rstrip().endswith(b"}"):
            assert time.monotonic() < deadline, received[:500]
            received += self.sock.recv(65536)
        ids = [int(x) for x in re.findall(rb'"id":(\d+),"topic"', received)]
        assert len(ids) >= len(TOPICS), received[:500]
        subscribe = json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i + 1, "channelId": c} for i, c in enumerate(ids)]}).encode()
        self.sock.sendall(_masked_text_frame(subscribe))

    def close(self) -> None:
        self.sock.close()


def _masked_text_frame(payload: bytes) -> bytes:
    mask = os.urandom(4)
    size = len(payload)
    header = bytes([0x81]) + (bytes([0x80 | size]) if size < 126 else
                              bytes([0x80 | 126]) + size.to_bytes(2, "big"))
    return header + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


def test_a_client_that_never_reads_changes_no_rate_and_the_bridge_stays_bounded(
        tmp_path: Path, bus: str, data_dir: Path) -> None:
    with _started(tmp_path, bus, data_dir, viewer_rate_hz="0") as launch:
        url = _url(launch)
        with Subscriber(BusEndpoints.parse(bus), ["/mocap/pose"]) as poses:
            assert poses.receive(timeout_s=60) is not None, launch.stderr
        alone = _hz(bus, 4)
        bridge = _bridge_pid(launch)
        idle = IdleClient(url)
        try:
            time.sleep(2)
            before_kb = _rss_kb(bridge)
            with_idle = _hz(bus, 4)
            after_kb = _rss_kb(bridge)
            time.sleep(4)
            final_kb = _rss_kb(bridge)
        finally:
            idle.close()
        assert with_idle == pytest.approx(alone, rel=0.05), (alone, with_idle)
        # at one ~12 kB scene per pose (120/s), 10 s unread is 14 MB: the client's queue of
        # `backlog` messages and the socket buffers hold at most a few MB of it
        assert final_kb - before_kb < 12_000, (before_kb, after_kb, final_kb)
        with Subscriber(BusEndpoints.parse(bus), ["/status"]) as status:
            deadline = time.monotonic() + 10
            detail = ""
            while time.monotonic() < deadline:
                got = status.receive(timeout_s=0.5)
                if got is not None and got.message.node == "/viewer":
                    detail = got.message.detail
                    break
        assert re.search(r"full-outbox reports [1-9]", detail), detail
