"""The bus proxy's bounded loop (`protocol.forwarding`), C and Python, on inproc sockets:
what passes, what is refused and counted, subscriptions upstream, steering, errors; the
two loops against each other on the same random messages; and the memory guard, on a TCP
publish side."""

from __future__ import annotations

import json
import mmap
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zmq

from protocol import forwarding
from protocol.forwarding import (
    FRAME_FLOOR_BYTES,
    STATISTICS,
    TERMINATE,
    MemoryGuard,
    MessageBound,
    Statistics,
    forward,
    request_statistics,
)
from tests.integration.test_bus_process import zmtp_publisher

BOUND = MessageBound(max_frames=16, max_message_bytes=128 * 1024)
LOOPS = ["c", "python"]


class Loop:
    """`forward` on a thread between an XSUB and an XPUB (inproc), with a raw publisher,
    a subscriber of everything and the other end of the control PAIR. With
    ``guard_bytes``, the XSUB is on loopback TCP (``frontend_address``) with a
    `MemoryGuard` of that budget."""

    def __init__(self, name: str, bound: MessageBound = BOUND,
                 guard_bytes: int | None = None) -> None:
        self.context = zmq.Context()
        prefix = f"inproc://forwarding-{id(self)}"
        self.backend_address = f"{prefix}-back"
        self.frontend = self._socket(zmq.XSUB, f"{prefix}-front" if guard_bytes is None
                                     else "tcp://127.0.0.1:*", bind=True)
        self.frontend_address = self.frontend.last_endpoint.decode()
        guard = None if guard_bytes is None else MemoryGuard(
            endpoint=self.frontend_address, budget_bytes=guard_bytes)
        self.backend = self._socket(zmq.XPUB, f"{prefix}-back", bind=True)
        steer = self._socket(zmq.PAIR, f"{prefix}-control", bind=True)
        self.control = self._socket(zmq.PAIR, f"{prefix}-control", bind=False)
        self.publisher = self._socket(zmq.PUB, self.frontend_address, bind=False)
        self.subscriber = self._socket(zmq.SUB, f"{prefix}-back", bind=False)
        self.subscriber.subscribe(b"")
        self.result: Statistics | BaseException | None = None
        self.thread = threading.Thread(target=self._run, args=(steer, bound, guard),
                                       daemon=True)
        self.thread.start()
        self._wait_for_the_subscription()
        self.probes = self.statistics().forwarded
        """Messages forwarded before the test's own: probes until the subscription was up."""

    def _socket(self, kind: int, address: str, *, bind: bool) -> zmq.Socket[Any]:
        sock: zmq.Socket[Any] = self.context.socket(kind)
        sock.linger = 0
        sock.sndhwm = sock.rcvhwm = 100_000
        if bind:
            sock.bind(address)
        else:
            sock.connect(address)
        return sock

    def _run(self, steer: zmq.Socket[Any], bound: MessageBound,
             guard: MemoryGuard | None) -> None:
        try:
            self.result = forward(self.frontend, self.backend, steer, bound, guard)
        except BaseException as exc:                  # handed to the test thread
            self.result = exc
        finally:
            steer.close(0)

    def _wait_for_the_subscription(self) -> None:
        for _ in range(500):
            self.publisher.send(b"probe")
            if self.subscriber.poll(10):
                while self.subscriber.poll(50):
                    self.subscriber.recv_multipart()
                return
        pytest.fail("the subscription never reached the publisher")

    def received(self, timeout_ms: int = 500) -> list[list[bytes]]:
        """Every message that arrives until none comes for ``timeout_ms``."""
        messages = []
        while self.subscriber.poll(timeout_ms):
            messages.append(self.subscriber.recv_multipart())
        return messages

    def statistics(self) -> Statistics:
        return request_statistics(self.control, 2.0)

    def counts(self, final: Statistics | None = None) -> Statistics:
        """The statistics (or ``final``), less the probes."""
        now = self.statistics() if final is None else final
        return now._replace(forwarded=now.forwarded - self.probes)

    def stop(self) -> Statistics:
        self.control.send(TERMINATE)
        self.thread.join(5)
        assert not self.thread.is_alive(), "the loop did not stop"
        assert isinstance(self.result, Statistics), self.result
        return self.counts(self.result)

    def close(self) -> None:
        if self.thread.is_alive():
            self.control.send(TERMINATE)
            self.thread.join(5)
        for sock in (self.frontend, self.backend, self.control, self.publisher,
                     self.subscriber):
            sock.close(0)
        self.context.term()


def use_loop(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    if name == "python":
        monkeypatch.setattr(forwarding, "_LOOP", None)
    elif not forwarding.ACCELERATED:
        pytest.skip(f"the C loop is not in use: {forwarding.LOOP_DETAIL}")


@pytest.fixture(params=LOOPS)
def loop(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> Iterator[Loop]:
    use_loop(request.param, monkeypatch)
    running = Loop(request.param)
    try:
        yield running
    finally:
        running.close()


def small(count: int, size: int = 100) -> list[bytes]:
    return [bytes([index % 251]) * size for index in range(count)]


def test_messages_within_the_bound_pass_byte_for_byte(loop: Loop) -> None:
    messages = [
        [b"/t one frame"],
        small(16, FRAME_FLOOR_BYTES),                      # 16 x the floor: exactly the bound
        [b"/t header", b"a" * 100_000],                    # a big array in a frame of its own
        [b"/t header", b"b" * (BOUND.max_message_bytes - FRAME_FLOOR_BYTES)],   # exactly
    ]
    for message in messages:
        loop.publisher.send_multipart(message)
    assert loop.received() == messages
    assert loop.counts() == Statistics(len(messages), 0, 0, 0)


def test_messages_past_the_bound_are_refused_counted_and_the_stream_goes_on(
        loop: Loop) -> None:
    sent: list[tuple[list[bytes], bool]] = [
        (small(17), False),                               # one frame too many
        ([b"/t"] * 17, False),
        (small(5000, 10), False),                         # many frames of a few bytes
        ([b"/t header", b"b" * (BOUND.max_message_bytes - FRAME_FLOOR_BYTES + 1)], False),
        (small(3, 60_000), False),                        # bytes, three frames
        ([b"/t after"], True),
        (small(16), True),
    ]
    for message, _ in sent:
        loop.publisher.send_multipart(message)
    assert loop.received() == [message for message, passes in sent if passes]
    assert loop.counts() == Statistics(2, 3, 2, 0)
    assert loop.stop() == Statistics(2, 3, 2, 0)


def test_only_subscriptions_go_upstream(loop: Loop) -> None:
    """(That subscriptions do go up, every test's first message shows.)"""
    sub = loop._socket(zmq.XSUB, loop.backend_address, bind=False)   # sends anything up
    try:
        sub.send(b"hello")                       # data
        sub.send(b"")                            # empty
        sub.send(b"\x02/t")                      # neither subscribe (1) nor cancel (0)
        for _ in range(200):
            if loop.statistics().refused_upstream >= 3:
                break
            sub.poll(10)
        assert loop.counts() == Statistics(0, 0, 0, 3)
    finally:
        sub.close(0)


def test_unknown_control_commands_are_ignored(loop: Loop) -> None:
    loop.control.send(b"PAUSE")
    loop.control.send_multipart([STATISTICS, b"more"])
    assert loop.control.poll(2000)
    assert loop.control.recv() == forwarding.STATISTICS_FORMAT.pack(loop.probes, 0, 0, 0, 0, 0)
    loop.publisher.send(b"/t still forwarding")
    assert loop.received() == [[b"/t still forwarding"]]


@pytest.mark.parametrize("name", LOOPS)
def test_a_terminated_context_ends_the_loop(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    use_loop(name, monkeypatch)
    running = Loop(name)
    for sock in (running.control, running.publisher, running.subscriber):
        sock.close(0)
    term = threading.Thread(target=running.context.term, daemon=True)
    term.start()
    running.thread.join(5)
    assert not running.thread.is_alive()
    assert isinstance(running.result, zmq.ContextTerminated)
    running.frontend.close(0)
    running.backend.close(0)
    term.join(5)
    assert not term.is_alive()


def test_the_c_loop_refuses_bad_arguments_with_an_error() -> None:
    if not forwarding.ACCELERATED:
        pytest.skip(f"the C loop is not in use: {forwarding.LOOP_DETAIL}")
    from protocol import _busproxy
    with pytest.raises(OSError, match="is not loaded"):
        _busproxy.load("/nonexistent/libzmq.so.5")
    with pytest.raises(OSError, match="has no zmq_msg_init"):
        _busproxy.load(_busproxy.__file__)            # loaded, but not libzmq
    running = Loop("c")                               # the loop still has its libzmq
    try:
        running.publisher.send(b"/t after the failed loads")
        assert running.received() == [[b"/t after the failed loads"]]
    finally:
        running.close()
    context = zmq.Context()
    closed = context.socket(zmq.PAIR)
    closed.close(0)
    live = context.socket(zmq.PAIR)
    try:
        with pytest.raises(ValueError, match="a socket address is 0"):
            _busproxy.forward(closed.underlying, live.underlying, live.underlying, 16, 1, 1,
                              None, 0, 0, 0, 0)
        with pytest.raises(ValueError, match="max_frames must be 1 to 4096, got 0"):
            _busproxy.forward(live.underlying, live.underlying, live.underlying, 0, 1, 1,
                              None, 0, 0, 0, 0)
        with pytest.raises(ValueError, match="a guard needs a budget and an interval"):
            _busproxy.forward(live.underlying, live.underlying, live.underlying, 16, 1, 1,
                              "tcp://127.0.0.1:1", 0, 1000, 1, 1)
    finally:
        live.close(0)
        context.term()


@pytest.mark.parametrize("name", LOOPS)
def test_a_socket_error_ends_the_loop_with_that_error(name: str,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """A REQ socket as the backend takes one message, then refuses the next (EFSM)."""
    use_loop(name, monkeypatch)
    context = zmq.Context()
    sockets = []

    def socket(kind: int, address: str, bind: bool) -> zmq.Socket[Any]:
        sock: zmq.Socket[Any] = context.socket(kind)
        sock.linger = 0
        sockets.append(sock)
        (sock.bind if bind else sock.connect)(address)
        return sock

    front = socket(zmq.XSUB, "inproc://error-front", True)
    front.send(b"\x01")                                 # subscribe to everything
    publisher = socket(zmq.PUB, "inproc://error-front", False)
    socket(zmq.REP, "inproc://error-rep", True)
    backend = socket(zmq.REQ, "inproc://error-rep", False)
    steer = socket(zmq.PAIR, "inproc://error-control", True)
    socket(zmq.PAIR, "inproc://error-control", False)
    outcome: list[BaseException] = []

    def run() -> None:
        try:
            forward(front, backend, steer, BOUND)
        except zmq.ZMQError as exc:
            outcome.append(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        for _ in range(200):
            publisher.send(b"/t")
            thread.join(0.01)
            if not thread.is_alive():
                break
        assert not thread.is_alive() and len(outcome) == 1
        assert outcome[0].errno == zmq.EFSM
    finally:
        for sock in sockets:
            sock.close(0)
        context.term()


def test_the_bound_checks_itself() -> None:
    with pytest.raises(ValueError, match="`max_frames` must be 1 to 4096, got 0"):
        MessageBound(max_frames=0, max_message_bytes=10_000)
    with pytest.raises(ValueError, match=r"at least `frame_floor_bytes` \(8192\), got 100"):
        MessageBound(max_frames=4, max_message_bytes=100)


def test_the_c_and_python_loops_agree_on_random_messages(
        monkeypatch: pytest.MonkeyPatch) -> None:
    if not forwarding.ACCELERATED:
        pytest.skip(f"the C loop is not in use: {forwarding.LOOP_DETAIL}")
    rng = np.random.default_rng(11)
    messages = []
    for index in range(400):
        frames = int(rng.choice([1, 1, 2, 3, 15, 16, 17, 40]))
        sizes = rng.choice([0, 1, 100, 8191, 8192, 8193, 9000, 40_000, 199_000], size=frames,
                           p=[.2, .2, .2, .1, .1, .05, .05, .05, .05])
        messages.append([index.to_bytes(4, "little") + b"x" * int(size) for size in sizes])
    bound = MessageBound(max_frames=16, max_message_bytes=200_000)
    outcomes = {}
    for name in LOOPS:
        with monkeypatch.context() as patch:
            use_loop(name, patch)
            running = Loop(name, bound)
            try:
                for message in messages:
                    running.publisher.send_multipart(message)
                outcomes[name] = (running.received(), running.stop())
            finally:
                running.close()
    assert outcomes["c"] == outcomes["python"]
    forwarded, counts = outcomes["python"]
    assert isinstance(counts, Statistics)
    assert counts.forwarded == len(forwarded) and counts.refused_frames and counts.refused_bytes
    assert counts.forwarded + counts.refused_frames + counts.refused_bytes == len(messages)


def test_the_loop_stops_promptly_under_a_flood(loop: Loop) -> None:
    """Refused many-frame messages keep coming; TERMINATE is still heard within 2 s."""
    flooding = threading.Event()
    done = threading.Event()

    def flood() -> None:
        message = small(1024, 10)
        while not done.is_set():
            loop.publisher.send_multipart(message)
            flooding.set()

    thread = threading.Thread(target=flood, daemon=True)
    thread.start()
    try:
        assert flooding.wait(5)
        time.sleep(0.3)
        start = time.monotonic()
        counts = loop.stop()
        assert time.monotonic() - start < 2.0
        assert counts.refused_frames > 0 and counts.forwarded == 0
    finally:
        done.set()
        thread.join(5)


GUARD_BYTES = 8 * 2**20
ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture(params=LOOPS)
def guarded(request: pytest.FixtureRequest) -> str:
    """The name of a loop to run a guard scenario on (`in_own_process`)."""
    if not MemoryGuard.available():
        pytest.skip("no /proc/self/statm")
    if request.param == "c" and not forwarding.ACCELERATED:
        pytest.skip(f"the C loop is not in use: {forwarding.LOOP_DETAIL}")
    return str(request.param)


def in_own_process(scenario: str, loop_name: str) -> Any:
    """What ``scenario`` (in `SCENARIOS`) reports on a `Loop` with a memory guard of
    `GUARD_BYTES`, run in a fresh Python process. The guard watches the whole process's
    resident memory, which in a test run's process other tests' threads and heap move too:
    once in a full run a second reset came from memory no scenario held."""
    script = ("import json, sys\n"
              "from tests.unit.protocol.test_bus_forwarding import run_guarded\n"
              "print(json.dumps(run_guarded(sys.argv[1], sys.argv[2])))")
    done = subprocess.run([sys.executable, "-c", script, scenario, loop_name], cwd=ROOT,
                          capture_output=True, text=True, timeout=60, check=False)
    assert done.returncode == 0, done.stderr[-4000:]
    return json.loads(done.stdout.splitlines()[-1])


def run_guarded(scenario: str, loop_name: str) -> Any:
    """Run ``scenario`` on a guarded `Loop` of ``loop_name`` in this process."""
    if loop_name == "python":
        forwarding._LOOP = None
    running = Loop(loop_name, guard_bytes=GUARD_BYTES)
    try:
        return SCENARIOS[scenario](running)
    finally:
        running.close()


def wait_for_resets(loop: Loop, resets: int, timeout_s: float = 5.0) -> Statistics:
    end = time.monotonic() + timeout_s
    while (counts := loop.statistics()).resets < resets and time.monotonic() < end:
        time.sleep(0.01)
    return counts


def never_ending_message(loop: Loop) -> dict[str, Any]:
    """Up to 200 MB of frames flagged MORE from a raw ZMTP peer, then the publisher that was
    connected before: whether the peer was cut off, the resets and the bytes they counted,
    what the publisher got through and the resets after it."""
    peer = zmtp_publisher(loop.frontend_address)
    frame = bytes([0x03]) + (1_000_000).to_bytes(8, "big") + bytes(1_000_000)
    cut_off = False
    try:
        try:
            for _ in range(200):
                peer.sendall(frame)
        except (BrokenPipeError, ConnectionResetError):
            cut_off = True
        counts = wait_for_resets(loop, 1)
    finally:
        peer.close()
    for _ in range(500):
        loop.publisher.send(b"/t after the reset")
        if loop.subscriber.poll(10):
            break
    received = loop.subscriber.recv().decode() if loop.subscriber.poll(1000) else None
    return {"cut_off": cut_off, "resets": counts.resets, "reset_bytes": counts.reset_bytes,
            "received": received, "resets_after": loop.counts().resets}


def test_a_message_that_never_ends_is_dropped_with_its_publishers(guarded: str) -> None:
    """One reset, counted with what the process held; the peer is cut off; the publisher
    connected before reconnects and gets the subscription again."""
    seen = in_own_process("never_ending_message", guarded)
    assert seen["cut_off"], seen
    assert seen["resets"] == 1 and seen["reset_bytes"] > GUARD_BYTES, seen
    assert seen["received"] == "/t after the reset", seen
    assert seen["resets_after"] == 1, seen


def resident_block(size: int) -> mmap.mmap:
    """``size`` bytes of fresh memory, touched so that they are resident (never a reuse
    of freed heap, which would not grow the process)."""
    block = mmap.mmap(-1, size)
    np.frombuffer(block, np.uint8)[:] = 1
    return block


def memory_held_elsewhere(loop: Loop) -> list[int]:
    """The resets after each step: 1.5 budgets held by the process, a while later, 1.5
    more, and 1.5 again once the first three are released."""
    seen = []
    first = resident_block(3 * GUARD_BYTES // 2)
    seen.append(wait_for_resets(loop, 1).resets)
    time.sleep(0.3)                                          # many looks
    seen.append(loop.statistics().resets)
    second = resident_block(3 * GUARD_BYTES // 2)
    seen.append(wait_for_resets(loop, 2).resets)
    first.close()
    second.close()
    time.sleep(0.3)                                          # the ceiling falls back
    third = resident_block(3 * GUARD_BYTES // 2)
    seen.append(wait_for_resets(loop, 3).resets)
    third.close()
    return seen


SCENARIOS = {"never_ending_message": never_ending_message,
             "memory_held_elsewhere": memory_held_elsewhere}


def test_memory_held_elsewhere_costs_one_reset_per_budget(guarded: str) -> None:
    """Memory the loop cannot free (the process's own) trips the guard once, moves its
    ceiling to that memory plus the budget (no reset over many looks), and trips it again
    only past that; released, the ceiling falls back."""
    assert in_own_process("memory_held_elsewhere", guarded) == [1, 1, 2, 3]


def test_the_guard_checks_itself() -> None:
    with pytest.raises(ValueError, match="bound tcp:// or ipc:// address, got 'inproc://x'"):
        MemoryGuard(endpoint="inproc://x", budget_bytes=1)
    with pytest.raises(ValueError, match="`budget_bytes` must be > 0, got 0"):
        MemoryGuard(endpoint="tcp://127.0.0.1:1", budget_bytes=0)
    with pytest.raises(ValueError, match=r"`interval_s` must be in \(0, 1\], got 0"):
        MemoryGuard(endpoint="tcp://127.0.0.1:1", budget_bytes=1, interval_s=0)
