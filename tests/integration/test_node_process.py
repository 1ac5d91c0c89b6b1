"""A node as a real process on a real bus: garbage on its topic is counted in its /status
heartbeat and it keeps working; a bug in a callback is logged with its traceback, counted
as an error, and the node keeps serving; SIGINT/SIGTERM stop it within 2 s, its last
heartbeat sent; it stops by itself when its launcher is SIGKILLed; bad start-ups exit with
one line. The node class is defined here, in a script in the test's tmp dir."""

from __future__ import annotations

import contextlib
import json
import os
import queue
import shlex
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zmq

import nodes
from protocol.bus import Publisher, Subscriber
from protocol.codec import topic_prefix
from protocol.endpoints import BusEndpoints
from protocol.messages import Pose, Status
from tests.integration.conftest import StatusWatch
from tools.launch_engine.testing import Command, alive, free_bus, wait_until_gone

NODE_SCRIPT = textwrap.dedent('''
    import dataclasses
    import sys

    from protocol.messages import Pose
    from protocol.node import Node, Rejected
    from protocol.process import exit_quickly, main


    @dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
    class EchoConfig:
        offset: int = 0
        farewell: int = 0   # poses published in teardown, as a node flushes what it holds

        def __post_init__(self) -> None:
            if self.offset < 0:
                raise ValueError(f"`offset` must be >= 0, got {self.offset}")


    class EchoNode(Node):
        NAME = "echo"
        Config = EchoConfig

        def setup(self) -> None:
            self.subscribe(Pose, "/mocap/pose", self.on_pose)
            self.names = {}

        def on_pose(self, pose, header) -> None:
            if pose.frame < 0:
                raise Rejected("negative frame")
            if pose.frame == 13:
                self.names[pose.clip]       # a bug: KeyError
            self.publish("/echo", dataclasses.replace(pose, frame=pose.frame + self.config.offset))
            self.last_pose = pose

        def teardown(self) -> None:
            for frame in range(self.config.farewell):
                self.publish("/echo", dataclasses.replace(self.last_pose, clip="farewell",
                                                          frame=frame))


    if __name__ == "__main__":
        exit_quickly(main(EchoNode, sys.argv[1:]))     # as `torquematch run` ends a node
''')


class Child:
    """A child process whose output lines are collected by threads; killed at close."""

    def __init__(self, args: list[str]) -> None:
        self.process = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                        text=True)
        self.stdout: queue.Queue[str] = queue.Queue()
        self.stderr: list[str] = []
        threading.Thread(target=self._pump, args=(self.process.stdout, self.stdout.put),
                         daemon=True).start()
        threading.Thread(target=self._pump, args=(self.process.stderr, self.stderr.append),
                         daemon=True).start()

    @staticmethod
    def _pump(stream: object, sink: object) -> None:
        for line in stream:  # type: ignore[attr-defined]
            sink(line)  # type: ignore[operator]

    def line(self, timeout_s: float) -> str:
        try:
            return self.stdout.get(timeout=timeout_s)
        except queue.Empty:
            pytest.fail(f"no output within {timeout_s} s; stderr: {''.join(self.stderr)}")

    def wait(self, timeout_s: float) -> int:
        return self.process.wait(timeout_s)

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait(5)


@pytest.fixture
def children() -> Iterator[list[Child]]:
    started: list[Child] = []
    yield started
    for child in started:
        child.close()


@pytest.fixture
def bus(children: list[Child]) -> str:
    child = Child([sys.executable, "-m", "tools.cli", "bus", "--bus",
                   "tcp://127.0.0.1:*,tcp://127.0.0.1:*"])
    children.append(child)
    ready = json.loads(child.line(20))
    return f"{ready['publish']},{ready['subscribe']}"


@pytest.fixture
def script(tmp_path: Path) -> Path:
    path = tmp_path / "echo_node.py"
    path.write_text(NODE_SCRIPT)
    return path


def start_node(children: list[Child], script: Path, *args: str) -> Child:
    child = Child([sys.executable, str(script), *args])
    children.append(child)
    return child


def heartbeat(sub: Subscriber, node: str, timeout_s: float,
              until: object = lambda status: True) -> Status:
    """The first /status of ``node`` that satisfies ``until``."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        got = sub.receive(0.2)
        if got is not None and isinstance(got.message, Status) and got.message.node == node \
                and until(got.message):  # type: ignore[operator]
            return got.message
    pytest.fail(f"no matching heartbeat from {node} within {timeout_s} s")


def pose(frame: int) -> Pose:
    return Pose(skeleton="s", clip="c", frame=frame, time_ns=0, root_position=np.zeros(3),
                rotations=np.ones((31, 4)))


def test_garbage_on_its_topic_is_counted_and_the_node_keeps_working(
        bus: str, script: Path, children: list[Child],
        node_errors: Callable[[str], StatusWatch]) -> None:
    node_errors(bus)
    node = start_node(children, script, "--bus", bus, "--param", "offset=100",
                      "--name", "echo1")
    endpoints = BusEndpoints.parse(bus)
    raw = zmq.Context.instance().socket(zmq.PUB)
    raw.linger = 0
    raw.connect(endpoints.publish)
    try:
        with Subscriber(endpoints, ["/status", "/echo"]) as sub, \
                Publisher(endpoints, source="/feeder") as pub:
            heartbeat(sub, "/echo1", 20, lambda s: s.state == "running")
            topic = topic_prefix("/mocap/pose")
            garbage = [[topic + b"\xc1\xc1"], [topic],
                       [topic + b"\xa4Pose\x01\x00\x00\xa1x", b"\x96"],
                       [topic, *([b"z"] * 10)]]      # (the bus refuses over 16 frames)
            for frames in garbage * 5:
                raw.send_multipart(frames)
            echoed = None
            end = time.monotonic() + 10
            while echoed is None and time.monotonic() < end:
                pub.publish("/mocap/pose", pose(7))
                got = sub.receive(0.2)
                if got is not None and got.topic == "/echo":
                    echoed = got.message
            assert isinstance(echoed, Pose) and echoed.frame == 107
            status = heartbeat(sub, "/echo1", 10, lambda s: s.malformed >= 20)
            assert status.malformed == 20 and status.received >= 1 and status.state == "running"
            assert node.process.poll() is None
    finally:
        raw.close()
    node.process.send_signal(signal.SIGTERM)
    assert node.wait(10) == 0
    log = "".join(node.stderr)
    assert "malformed message on /mocap/pose" in log


def echo_of(sub: Subscriber, pub: Publisher, frame: int, timeout_s: float) -> Pose:
    """Publish ``pose(frame)`` until the node echoes a pose."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        pub.publish("/mocap/pose", pose(frame))
        got = sub.receive(0.2)
        if got is not None and got.topic == "/echo" and isinstance(got.message, Pose):
            return got.message
    pytest.fail(f"no echo of frame {frame} within {timeout_s} s")


def test_a_bug_in_a_callback_is_logged_counted_and_the_node_keeps_serving(
        bus: str, script: Path, children: list[Child]) -> None:
    watch = StatusWatch(bus)
    node = start_node(children, script, "--bus", bus, "--name", "buggy")
    endpoints = BusEndpoints.parse(bus)
    try:
        with Subscriber(endpoints, ["/status", "/echo"]) as sub, \
                Publisher(endpoints, source="/feeder") as pub:
            heartbeat(sub, "/buggy", 20, lambda s: s.state == "running")
            assert echo_of(sub, pub, 1, 10).frame == 1          # subscribed
            for frame in (13, 13, -1):
                pub.publish("/mocap/pose", pose(frame))
            status = heartbeat(sub, "/buggy", 10, lambda s: s.errors >= 2 and s.rejected >= 1)
            assert (status.errors, status.rejected, status.malformed) == (2, 1, 0)
            assert status.detail.endswith("EchoNode.on_pose: negative frame")
            assert echo_of(sub, pub, 2, 10).frame == 2          # still serving
            assert node.process.poll() is None
            heartbeat(sub, "/buggy", 5, lambda s: s.received >= 2)
        assert watch.failures() == [
            f"/buggy: 2 error(s) in callbacks; last: {watch.last['/buggy'].detail}"]
    finally:
        watch.close()
    node.process.send_signal(signal.SIGTERM)
    assert node.wait(10) == 0
    log = "".join(node.stderr)
    assert "error in a callback for the message on /mocap/pose seq" in log
    assert "EchoNode.on_pose raised KeyError: 'c'" in log
    assert "Traceback (most recent call last)" in log and "self.names[pose.clip]" in log
    assert "rejected message on /mocap/pose" in log and "negative frame" in log


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signals_stop_the_node_within_two_seconds(
        bus: str, script: Path, children: list[Child], signum: signal.Signals) -> None:
    """What the node publishes in its teardown, and then its last heartbeat, all get out
    before the process ends (which it does without the interpreter's teardown)."""
    farewell = 2000
    node = start_node(children, script, "--bus", bus, "--param", f"farewell={farewell}")
    endpoints = BusEndpoints.parse(bus)
    with Subscriber(endpoints, ["/status", "/echo"]) as sub, \
            Publisher(endpoints, source="/feeder") as pub:
        heartbeat(sub, "/echo", 20, lambda s: s.state == "running")
        echo_of(sub, pub, 1, 10)
        start = time.monotonic()
        node.process.send_signal(signum)
        code = node.wait(10)
        elapsed = time.monotonic() - start
        flushed, last = 0, None
        end = time.monotonic() + 5
        while last is None and time.monotonic() < end:
            got = sub.receive(0.2)
            if got is not None and isinstance(got.message, Pose):
                flushed += got.message.clip == "farewell"
            elif got is not None and isinstance(got.message, Status) \
                    and got.message.state == "stopping":
                last = got.message
    assert code == 0
    assert elapsed < 2.0, f"stopping took {elapsed:.2f} s"
    assert flushed == farewell
    assert last is not None and last.received >= 1 and last.sent >= farewell + 1


def test_a_node_started_with_sigint_ignored_still_stops_on_sigint(
        bus: str, script: Path, children: list[Child]) -> None:
    """As a background job of a script (or under nohup) inherits SIGINT ignored."""
    ignoring = f"trap '' INT; exec {shlex.quote(sys.executable)}"
    probe = subprocess.run(["/bin/sh", "-c", f"{ignoring} -c 'import signal; "
                            "print(signal.getsignal(signal.SIGINT) == signal.SIG_IGN)'"],
                           capture_output=True, text=True, timeout=20, check=True)
    assert probe.stdout.strip() == "True"                   # what the node inherits
    node = Child(["/bin/sh", "-c", f"{ignoring} {shlex.quote(str(script))} "
                  f"--bus {shlex.quote(bus)} --name ignoring"])
    children.append(node)
    with Subscriber(BusEndpoints.parse(bus), ["/status"]) as sub:
        heartbeat(sub, "/ignoring", 20, lambda s: s.state == "running")
        start = time.monotonic()
        node.process.send_signal(signal.SIGINT)
        code = node.wait(10)
        elapsed = time.monotonic() - start
    assert code == 0, "".join(node.stderr)
    assert elapsed < 2.0, f"stopping took {elapsed:.2f} s"
    assert "stopping on SIGINT" in "".join(node.stderr)


LAUNCHER_SCRIPT = textwrap.dedent('''
    import os
    import subprocess
    import sys
    import time

    child = subprocess.Popen([sys.executable, *sys.argv[1:], f"--exit-with-parent={os.getpid()}"],
                             start_new_session=True)
    print(child.pid, flush=True)
    time.sleep(60)
''')


def test_a_node_stops_when_its_launcher_is_killed(
        bus: str, script: Path, children: list[Child], tmp_path: Path) -> None:
    """Like the launch engine, the parent starts the node in a session of its own, so
    nothing but the node's own watch can stop it once the parent is SIGKILLed."""
    launcher_script = tmp_path / "launcher.py"
    launcher_script.write_text(LAUNCHER_SCRIPT)
    launcher = Child([sys.executable, str(launcher_script), str(script), "--bus", bus,
                      "--name", "orphan"])
    children.append(launcher)
    pid = int(launcher.line(20))
    try:
        with Subscriber(BusEndpoints.parse(bus), ["/status"]) as sub:
            heartbeat(sub, "/orphan", 20, lambda s: s.state == "running")
            launcher.process.kill()
            start = time.monotonic()
            last = heartbeat(sub, "/orphan", 5, lambda s: s.state == "stopping")
            assert wait_until_gone([pid], 5) == []
            elapsed = time.monotonic() - start
        assert last.pid == pid
        assert elapsed < 2.0, f"the node took {elapsed:.2f} s to stop"
    finally:
        if alive(pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def test_launched_bus_and_nodes_stop_when_the_launcher_is_killed(tmp_path: Path) -> None:
    launch_file = tmp_path / "one.launch.yaml"
    launch_file.write_text(textwrap.dedent("""\
        launch:
        - node: {exec: torque_estimator, name: estimator}
        """))
    bus = free_bus()
    with Command("launch", str(launch_file), "--bus", bus) as launch:
        launch.wait_for_line(r"launched 1 node\(s\)", timeout=20)
        with Subscriber(BusEndpoints.parse(bus), ["/status"]) as sub:
            heartbeat(sub, "/estimator", 30, lambda s: s.state == "running")
        children = launch.descendants()
        assert len(children) == 2
        os.kill(launch.pid, signal.SIGKILL)
        start = time.monotonic()
        left = wait_until_gone(children, 5)
        elapsed = time.monotonic() - start
    assert left == []
    assert elapsed < 2.0, f"the children took {elapsed:.2f} s to stop"


def test_bad_parameters_exit_2_with_one_line(script: Path, children: list[Child]) -> None:
    for args, expected in [(["--param", "offset=-1"], "`offset` must be >= 0, got -1"),
                           (["--param", "offest=1"], "unknown parameter 'offest'")]:
        node = start_node(children, script, *args)
        assert node.wait(20) == 2
        time.sleep(0.1)
        lines = "".join(node.stderr).strip().splitlines()
        assert len(lines) == 1 and expected in lines[0], lines


def test_run_names_the_available_nodes(children: list[Child]) -> None:
    run = Child([sys.executable, "-m", "tools.cli", "run", "no_such_node"])
    children.append(run)
    assert run.wait(20) == 2
    time.sleep(0.1)
    line = "".join(run.stderr).strip()
    assert line.startswith("torquematch run: error: unknown node 'no_such_node'; available: ")
    available = line.rpartition("available: ")[2].split(", ")
    root = Path(nodes.__file__).parent
    assert all((root / name / "node.py").is_file() for name in available)
