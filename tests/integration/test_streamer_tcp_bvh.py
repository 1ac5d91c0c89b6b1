"""The streamer as a real process on a real bus, fed by an in-test BVH broadcaster over TCP.

The broadcaster plays the part of mocap software: a TCP server that sends the HIERARCHY
and then one motion line per frame to each client. The tests check that the poses arrive
on ``/mocap/pose`` and match the file read directly, that after the broadcaster drops the
connection the node reconnects and follows a new skeleton, and that hostile broadcasts (a
1,200-joint chain, an absurd frame time, an endless line) are refused, counted and survived.
"""

from __future__ import annotations

import json
import os
import selectors
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from nodes.mocap_streamer import load_clip
from protocol.bus import Subscriber
from protocol.endpoints import BusEndpoints
from protocol.messages import Pose, Skeleton, Status

TORQUEMATCH = [sys.executable, "-m", "tools.cli"]
REPO = Path(__file__).resolve().parents[2]
CLIPS = ("bandai_bvh/dataset-1/dataset-1_walk_normal_002.bvh",
         "accad_bvh/Male2/Male2_C19_RunToJumpToWalk.bvh")


def _stop(process: subprocess.Popen[bytes]) -> None:
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=5)


def _read_line(process: subprocess.Popen[bytes], timeout_s: float) -> str:
    assert process.stdout is not None
    selector = selectors.DefaultSelector()
    selector.register(process.stdout, selectors.EVENT_READ)
    try:
        if not selector.select(timeout_s):
            raise AssertionError(f"no line from {process.args} within {timeout_s} s")
        return process.stdout.readline().decode()
    finally:
        selector.close()


@pytest.fixture
def bus() -> Iterator[BusEndpoints]:
    process = subprocess.Popen(
        [*TORQUEMATCH, "bus", "--bus", "tcp://127.0.0.1:*,tcp://127.0.0.1:*"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )
    try:
        ready = json.loads(_read_line(process, 20.0))
        yield BusEndpoints(ready["publish"], ready["subscribe"])
    finally:
        _stop(process)


class Broadcaster:
    """A one-client-at-a-time BVH server: connection ``n`` gets ``texts[n]`` once
    ``release`` is set, then the connection is closed."""

    def __init__(self, texts: list[str]) -> None:
        self.texts = texts
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.server.bind(("127.0.0.1", 0))
        self.server.listen(1)
        self.server.settimeout(0.2)
        self.port = self.server.getsockname()[1]
        self.connected = threading.Event()
        self.release = threading.Event()
        self.done = threading.Event()
        self.closing = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        for text in self.texts:
            peer = None
            while peer is None and not self.closing.is_set():
                try:
                    peer, _ = self.server.accept()
                except TimeoutError:
                    continue
            if peer is None:
                return
            with peer:
                self.connected.set()
                if not self.release.wait(20.0):
                    return
                for line in text.splitlines(keepends=True):
                    peer.sendall(line.encode("latin-1"))
        self.done.set()

    def close(self) -> None:
        self.closing.set()
        self.release.set()
        self.thread.join(timeout=5)
        self.server.close()


def _receive_until(subscriber: Subscriber, wanted, timeout_s: float) -> list:
    messages: list = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = subscriber.receive(0.1)
        if got is not None:
            messages.append(got)
            if wanted(messages):
                return messages
    raise AssertionError(f"timed out after {timeout_s} s with {len(messages)} messages")


def test_tcp_bvh_poses_match_the_file_and_survive_a_reconnect(bus, data_dir):
    paths = [data_dir / clip for clip in CLIPS]
    clips = [load_clip(path) for path in paths]
    broadcaster = Broadcaster([path.read_text(encoding="latin-1") for path in paths])
    subscriber = Subscriber(bus, ["/mocap/pose", "/mocap/skeleton", "/status"])
    env = {**os.environ, "TORQUEMATCH_BUS": str(bus)}
    node = subprocess.Popen(
        [*TORQUEMATCH, "run", "mocap_streamer", "--param", "source=tcp-bvh",
         "--param", f"port={broadcaster.port}", "--param", "reconnect_s=0.1"],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    try:
        assert broadcaster.connected.wait(20.0), "the node never connected"
        _receive_until(subscriber, lambda got: isinstance(got[-1].message, Status), 20.0)
        broadcaster.release.set()
        total = clips[0].frames + clips[1].frames

        def complete(got: list) -> bool:
            return sum(isinstance(item.message, Pose) for item in got) >= total

        received = _receive_until(subscriber, complete, 30.0)
        assert node.poll() is None, "the node died"
    finally:
        broadcaster.close()
        subscriber.close()
        _stop(node)
    stderr = node.stderr.read().decode() if node.stderr is not None else ""
    assert node.returncode == 0, stderr

    skeletons = [item.message for item in received if isinstance(item.message, Skeleton)]
    fingerprints = list(dict.fromkeys(s.fingerprint() for s in skeletons))
    assert fingerprints == [clip.skeleton.fingerprint() for clip in clips]
    poses = [item.message for item in received if isinstance(item.message, Pose)]
    for clip in clips:
        mine = [p for p in poses if p.skeleton == clip.skeleton.fingerprint()]
        assert [p.frame for p in mine] == list(range(clip.frames))
        np.testing.assert_allclose(np.array([p.rotations for p in mine]), clip.rotations,
                                   atol=1e-12)
        np.testing.assert_allclose(np.array([p.root_position for p in mine]),
                                   clip.root_positions, atol=1e-12)
        assert mine[1].time_ns == round(1e9 / clip.rate_hz)
        assert mine[0].clip == f"tcp://127.0.0.1:{broadcaster.port}"
    assert "closed the connection; reconnecting" in stderr


def _deep_chain(joints: int) -> str:
    lines = ["HIERARCHY", "ROOT j0", "{", "OFFSET 0 0 0", "CHANNELS 2 Xposition Yposition"]
    for k in range(1, joints - 1):
        lines += [f"JOINT j{k}", "{", "OFFSET 0 1 0", "CHANNELS 1 Xrotation"]
    lines += ["End Site", "{", "OFFSET 0 1 0", "}", *["}"] * (joints - 1)]
    values = " ".join(["0"] * joints)
    return "\n".join([*lines, "MOTION", "Frame Time: 0.01", values, values]) + "\n"


def test_hostile_broadcasts_are_refused_and_the_node_keeps_streaming(bus, data_dir):
    path = data_dir / CLIPS[0]
    clip = load_clip(path)
    good = path.read_text(encoding="latin-1")
    hostile = [
        _deep_chain(1200),                                           # was a RecursionError
        good.replace("Frame Time:\t0.0333333", "Frame Time: 1e-300"),
        good.replace("MOTION\n", "MOTION\n" + "7" * (2 << 20) + "\n", 1),
    ]
    assert all(text != good for text in hostile)
    broadcaster = Broadcaster([*hostile, good])
    subscriber = Subscriber(bus, ["/mocap/pose", "/status"])
    env = {**os.environ, "TORQUEMATCH_BUS": str(bus)}
    node = subprocess.Popen(
        [*TORQUEMATCH, "run", "mocap_streamer", "--param", "source=tcp-bvh",
         "--param", f"port={broadcaster.port}", "--param", "reconnect_s=0.1"],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    try:
        assert broadcaster.connected.wait(20.0), "the node never connected"
        broadcaster.release.set()

        def complete(got: list) -> bool:
            return sum(isinstance(item.message, Pose) for item in got) >= clip.frames

        received = _receive_until(subscriber, complete, 40.0)
        assert node.poll() is None, "the node died"
        statuses = _receive_until(
            subscriber, lambda got: isinstance(got[-1].message, Status)
            and got[-1].message.node == "/mocap_streamer", 5.0,
        )
    finally:
        broadcaster.close()
        subscriber.close()
        _stop(node)
    stderr = node.stderr.read().decode() if node.stderr is not None else ""
    assert node.returncode == 0, stderr
    assert "Traceback" not in stderr
    poses = [item.message for item in received if isinstance(item.message, Pose)]
    assert [p.frame for p in poses] == list(range(clip.frames))
    assert all(p.skeleton == clip.skeleton.fingerprint() for p in poses)
    assert statuses[-1].message.malformed >= len(hostile), stderr
    assert "nested deeper than 64 joints" in stderr
