"""Bus helpers on real loopback sockets in this process: endpoints, pub/sub through the
proxy, malformed input, services with deadlines, CURVE."""

from __future__ import annotations

import mmap
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zmq

from protocol import forwarding
from protocol.bus import BusProxy, MalformedMessage, Publisher, Received, Subscriber
from protocol.codec import ProtocolError, encode, join_topic, topic_prefix
from protocol.endpoints import (
    DEFAULT_BUS,
    BusEndpoints,
    BusError,
    KeyDirectory,
    is_local_endpoint,
)
from protocol.forwarding import MemoryGuard
from protocol.messages import KnnReply, KnnRequest, Message, Pose
from protocol.services import (
    ServiceClient,
    ServiceError,
    ServiceRequest,
    ServiceServer,
    ServiceTimeout,
)

PACK = msgspec.msgpack.Encoder().encode
EPHEMERAL = BusEndpoints("tcp://127.0.0.1:*", "tcp://127.0.0.1:*")


def pose(frame: int = 0) -> Pose:
    return Pose(skeleton="s", clip="c", frame=frame, time_ns=0, root_position=np.zeros(3),
                rotations=np.ones((2, 4)))


def request(k: int = 2, rows: int = 3) -> KnnRequest:
    return KnnRequest(request_id=1, feature_set="C3", k=k,
                      queries=np.ones((rows, 3), np.float32), deadline_ns=0)


def first_message(sub: Subscriber, send: Callable[[], object], timeout_s: float = 5.0) -> Received:
    """Send until ``sub`` gets something (subscriptions take a moment to propagate)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        send()
        got = sub.receive(0.05)
        if got is not None:
            return got
    pytest.fail("no message arrived")


@pytest.fixture
def proxy() -> Iterator[BusProxy]:
    with BusProxy(EPHEMERAL) as running:
        yield running


# ---------------------------------------------------------------------- endpoints


@pytest.mark.parametrize(("endpoint", "local"), [
    ("tcp://127.0.0.1:7511", True), ("tcp://127.3.2.1:1", True), ("tcp://localhost:1", True),
    ("tcp://[::1]:1", True), ("ipc:///tmp/bus", True), ("inproc://bus", True),
    ("tcp://10.0.0.2:7511", False), ("tcp://*:7511", False), ("tcp://0.0.0.0:1", False),
    ("tcp://eth0:7511", False), ("tcp://example.org:1", False),
    ("tcp://127.0.0.1:5;10.0.0.2:7511", False), ("pgm://eth0;239.1.1.1:5555", False),
])
def test_is_local_endpoint(endpoint: str, local: bool) -> None:
    assert is_local_endpoint(endpoint) is local


def test_parse_and_format() -> None:
    endpoints = BusEndpoints.parse("tcp://127.0.0.1:1, tcp://127.0.0.1:2")
    assert (endpoints.publish, endpoints.subscribe, endpoints.keys) == (
        "tcp://127.0.0.1:1", "tcp://127.0.0.1:2", None)
    assert str(endpoints) == "tcp://127.0.0.1:1,tcp://127.0.0.1:2"
    curve = BusEndpoints.parse("tcp://10.0.0.2:1,tcp://10.0.0.2:2,curve=/etc/keys")
    assert curve.keys == KeyDirectory(Path("/etc/keys"))
    assert BusEndpoints.parse(str(curve)) == curve


@pytest.mark.parametrize(("text", "expected"), [
    ("tcp://127.0.0.1:1", "expected 'PUB,SUB'"),
    ("a,b,c,d", "expected 'PUB,SUB'"),
    ("tcp://127.0.0.1:1,tcp://127.0.0.1:2,keys=/x", "third part must be curve=DIR"),
    ("udp://127.0.0.1:1,tcp://127.0.0.1:2", "unsupported transport 'udp'"),
    ("127.0.0.1:1,tcp://127.0.0.1:2", "expected an endpoint like"),
    ("tcp://127.0.0.1:1,tcp://127.0.0.1:1", "endpoints must differ"),
    ("tcp://192.168.1.5:1,tcp://192.168.1.5:2", "crossing hosts requires CURVE keys"),
    ("tcp://*:1,tcp://127.0.0.1:2", "tcp://\\*:1 is not a loopback or ipc endpoint"),
])
def test_parse_errors(text: str, expected: str) -> None:
    with pytest.raises(ValueError, match=expected):
        BusEndpoints.parse(text)


def test_from_environment() -> None:
    assert str(BusEndpoints.from_environment({})) == DEFAULT_BUS
    assert str(BusEndpoints.from_environment({"TORQUEMATCH_BUS": " "})) == DEFAULT_BUS
    custom = BusEndpoints.from_environment({"TORQUEMATCH_BUS": "ipc:///tmp/a,ipc:///tmp/b"})
    assert custom.publish == "ipc:///tmp/a"
    with pytest.raises(ValueError, match="TORQUEMATCH_BUS: bus spec 'x'"):
        BusEndpoints.from_environment({"TORQUEMATCH_BUS": "x"})


def test_services_refuse_off_host_endpoints_without_keys() -> None:
    with pytest.raises(ValueError, match="requires CURVE keys"):
        ServiceServer("tcp://*:5555", source="/s")
    with pytest.raises(ValueError, match="requires CURVE keys"):
        ServiceClient("tcp://10.1.1.1:5555", source="/c")


# ------------------------------------------------------------------------- pub/sub


def test_publish_subscribe_through_the_proxy(proxy: BusProxy) -> None:
    with Subscriber(proxy.endpoints, ["/mocap/pose"]) as sub, \
            Publisher(proxy.endpoints, source="/pub") as pub:
        got = first_message(sub, lambda: pub.publish("/mocap/pose", pose(3)))
        assert got.topic == "/mocap/pose" and got.header.source == "/pub"
        assert isinstance(got.message, Pose) and got.message.frame == 3
        assert pub.publish("/mocap/pose", pose(4)) == got.header.seq + 1
        assert pub.publish("/features", pose(5)) == 0


def test_topics_match_exactly(proxy: BusProxy) -> None:
    with Subscriber(proxy.endpoints, ["/a"]) as sub, \
            Publisher(proxy.endpoints, source="/pub") as pub:
        first_message(sub, lambda: pub.publish("/a", pose()))
        pub.publish("/ab", pose(1))
        pub.publish("/a", pose(2))
        got = sub.receive(2.0)
        assert got is not None and got.topic == "/a" and got.message.frame == 2  # type: ignore[union-attr]
        assert sub.topics == ("/a",)


def test_receive_times_out(proxy: BusProxy) -> None:
    with Subscriber(proxy.endpoints, ["/quiet"]) as sub:
        start = time.monotonic()
        assert sub.receive(0.2) is None
        assert 0.15 < time.monotonic() - start < 2.0
        assert sub.receive(0) is None


def test_malformed_messages_raise_and_do_not_desynchronise() -> None:
    """Straight from a publisher: the proxy would refuse the message of 31 frames."""
    raw = zmq.Context.instance().socket(zmq.PUB)
    raw.linger = 0
    raw.bind("tcp://127.0.0.1:*")
    straight = raw.last_endpoint.decode()
    good = [bytes(f) for f in encode(pose(9), seq=12, stamp_ns=0, source="/raw", topic="/t")]
    try:
        with Subscriber(BusEndpoints("tcp://127.0.0.1:*", straight), ["/t"]) as sub:
            first_message(sub, lambda: raw.send_multipart(good))
            raw.send_multipart([topic_prefix("/t")])
            raw.send_multipart([good[0][:-1]])
            raw.send_multipart([good[0], b"extra"])
            raw.send_multipart([good[0], *([b"x"] * 30)])
            raw.send_multipart(good)
            errors = []
            for _ in range(4):
                with pytest.raises(MalformedMessage) as info:
                    sub.receive(2.0)
                errors.append(info.value)
            assert all(e.topic == "/t" for e in errors)
            assert errors[0].header is None
            assert "message: not valid msgpack" in str(errors[0])    # the topic, no more
            assert errors[1].header is not None and errors[1].header.seq == 12
            assert "seq 12 from '/raw': Pose payload: not valid msgpack" in str(errors[1])
            assert "1 buffer frame(s) but 0 referenced" in str(errors[2])
            assert "message has 17 frame(s)" in str(errors[3])
            got = sub.receive(2.0)
            assert got is not None and got.message.frame == 9  # type: ignore[union-attr]
    finally:
        raw.close()


def test_raw_mode_and_all_topics(proxy: BusProxy) -> None:
    with Subscriber(proxy.endpoints, all_topics=True) as sub, \
            Publisher(proxy.endpoints, source="/pub") as pub:
        first_message(sub, lambda: pub.publish("/x", pose()))
        frames = encode(pose(5), seq=99, stamp_ns=1, source="/bag")
        pub.publish_frames("/y", frames)
        assert sub.receive_frames(2.0) == ("/y", [bytes(f) for f in frames])
        big = encode(request(rows=6000), seq=1, stamp_ns=1, source="/bag")
        assert len(big) == 2
        pub.publish_frames("/y", big)
        assert sub.receive_frames(2.0) == ("/y", [bytes(f) for f in big])
        pub.publish_frames("/y", big)
        got = sub.receive(2.0)
        assert got is not None and got.topic == "/y" and got.header.source == "/bag"
        assert isinstance(got.message, KnnRequest) and got.message.queries.shape == (6000, 3)
        with pytest.raises(ProtocolError, match="expected a message frame"):
            pub.publish_frames("/y", [])
        with pytest.raises(ProtocolError, match="topic: expected an absolute name"):
            pub.publish("relative", pose())


def test_the_proxy_takes_no_frame_over_its_limit_and_goes_on() -> None:
    with BusProxy(EPHEMERAL, max_message_bytes=8192, queue_bytes=8192 * 100) as small:
        assert small.hwm == 100
        raw = zmq.Context.instance().socket(zmq.PUB)
        raw.linger = 0
        raw.connect(small.endpoints.publish)
        good = [bytes(f) for f in encode(pose(3), seq=1, stamp_ns=0, source="/raw",
                                         topic="/t")]
        too_big = [good[0] + b"x" * 9000]
        try:
            with Subscriber(small.endpoints, ["/t"]) as sub:
                first_message(sub, lambda: raw.send_multipart(good))
                raw.send_multipart(too_big)         # ZeroMQ drops this connection
                got = first_message(sub, lambda: raw.send_multipart(good))  # reconnected
                assert got.message.frame == 3  # type: ignore[union-attr]
                while (late := sub.receive(0.2)) is not None:
                    assert late.message.frame == 3  # type: ignore[union-attr]
        finally:
            raw.close()
    with pytest.raises(ValueError, match="need 8192 <= max_message_bytes <= queue_bytes"):
        BusProxy(EPHEMERAL, max_message_bytes=10_000, queue_bytes=9000)
    with pytest.raises(ValueError, match="need 8192 <= max_message_bytes"):
        BusProxy(EPHEMERAL, max_message_bytes=8191)


def test_proxy_bind_conflict_is_a_bus_error(proxy: BusProxy) -> None:
    taken = BusEndpoints(proxy.endpoints.publish, "tcp://127.0.0.1:*")
    with pytest.raises(BusError, match="cannot bind"):
        BusProxy(taken).start()


# ------------------------------------------------------------------------- services


class EchoService:
    """A tiny kNN stand-in on a thread: replies with zeros; k=99 answers late, k=98 errors,
    k=97 is a bug (KeyError), k=96 answers with something that is not a message."""

    def __init__(self, keys: KeyDirectory | None = None) -> None:
        self.server = ServiceServer("tcp://127.0.0.1:*", source="/echo", keys=keys)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def handle(self, req: ServiceRequest) -> Message:
        msg = req.message
        assert isinstance(msg, KnnRequest)
        if msg.k == 99:
            time.sleep(0.3)
        if msg.k == 98:
            raise ValueError("k = 98 is not served")
        if msg.k == 97:
            return {}["k"]  # type: ignore[no-any-return]
        if msg.k == 96:
            return "zeros"  # type: ignore[return-value]
        rows = len(msg.queries)
        return KnnReply(request_id=req.request_id, distances=np.zeros((rows, msg.k), np.float32),
                        rows=np.arange(rows * msg.k, dtype=np.int64).reshape(rows, msg.k),
                        error="")

    def _run(self) -> None:
        while not self._stop.is_set():
            self.server.serve(self.handle, timeout_s=0.05)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.server.close()


@pytest.fixture
def echo() -> Iterator[EchoService]:
    service = EchoService()
    yield service
    service.close()


def test_service_call(echo: EchoService) -> None:
    with ServiceClient(echo.server.endpoint, source="/client") as client:
        header, reply = client.call(request(k=4, rows=2), timeout_s=5)
        assert header.type == "KnnReply" and header.source == "/echo"
        assert isinstance(reply, KnnReply) and reply.rows.shape == (2, 4)


def test_service_timeout_then_late_reply_is_discarded(echo: EchoService) -> None:
    with ServiceClient(echo.server.endpoint, source="/client") as client:
        client.call(request(), timeout_s=5)
        start = time.monotonic()
        with pytest.raises(ServiceTimeout, match=r"no reply to request 2 within 0\.1 s"):
            client.call(request(k=99), timeout_s=0.1)
        assert time.monotonic() - start < 1.0
        _, reply = client.call(request(k=3), timeout_s=5)
        assert isinstance(reply, KnnReply) and reply.rows.shape == (3, 3)


def test_service_error_reply(echo: EchoService) -> None:
    with ServiceClient(echo.server.endpoint, source="/client") as client, \
            pytest.raises(ServiceError, match="k = 98 is not served"):
        client.call(request(k=98), timeout_s=5)


def test_a_bug_in_the_handler_gets_an_error_reply_and_the_server_goes_on(
        echo: EchoService, caplog: pytest.LogCaptureFixture) -> None:
    with ServiceClient(echo.server.endpoint, source="/client") as client:
        with pytest.raises(ServiceError, match=r"internal error \(KeyError\) in the service"):
            client.call(request(k=97), timeout_s=5)
        with pytest.raises(ServiceError, match="cannot encode str: not a message type"):
            client.call(request(k=96), timeout_s=5)
        _, reply = client.call(request(k=2), timeout_s=5)
    assert isinstance(reply, KnnReply) and reply.rows.shape == (3, 2)
    assert echo.server.errors == 1
    assert "handler failed on request 1 from /client" in caplog.text
    assert 'return {}["k"]' in caplog.text                      # with its traceback


def test_service_receive_needs_a_timeout() -> None:
    with ServiceServer("tcp://127.0.0.1:*", source="/s") as server:
        for bad in (-1.0, float("nan")):
            with pytest.raises(ValueError, match="`timeout_s` must be >= 0"):
                server.receive(bad)


def test_malformed_requests_get_an_error_and_are_counted(echo: EchoService) -> None:
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.linger = 0
    sock.connect(echo.server.endpoint)
    try:
        deadline = time.time_ns() + 5 * 10**9
        sock.send_multipart([msgspec.msgpack.encode((7, deadline)), b"\xc1"])
        assert sock.poll(5000)
        reply = sock.recv_multipart()
        assert "malformed request" in reply[0].decode(errors="replace")
        sock.send_multipart([b"not an envelope"])
        end = time.monotonic() + 5
        while echo.server.malformed < 2 and time.monotonic() < end:
            time.sleep(0.01)
        assert echo.server.malformed == 2
    finally:
        sock.close()


def test_no_server_times_out_without_wedging() -> None:
    with ServiceClient("tcp://127.0.0.1:9", source="/client") as client:
        start = time.monotonic()
        with pytest.raises(ServiceTimeout, match=r"no service connected within 0\.2 s"):
            client.call(request(), timeout_s=0.2)
        assert time.monotonic() - start < 1.5


# ---------------------------------------------------------------------------- CURVE


@pytest.fixture
def keys(tmp_path: Path) -> KeyDirectory:
    return KeyDirectory.generate(tmp_path / "keys")


def test_generate_keys_layout(keys: KeyDirectory) -> None:
    for name in ("server.key", "server.key_secret", "client.key", "client.key_secret",
                 "authorized_clients/client.key"):
        assert (keys.path / name).is_file(), name
    assert (keys.path / "server.key_secret").stat().st_mode & 0o077 == 0
    with pytest.raises(BusError, match="not overwriting keys"):
        KeyDirectory.generate(keys.path)


def test_unreadable_or_absent_client_keys_stop_the_server_naming_the_file(
        keys: KeyDirectory) -> None:
    """pyzmq would log an unreadable key and then refuse every client, silently."""
    secure = BusEndpoints("tcp://127.0.0.1:*", "tcp://127.0.0.1:*", keys)
    (keys.path / "authorized_clients" / "laptop.key").write_text("not a key\n")
    with pytest.raises(BusError, match=r"authorized_clients/laptop\.key: cannot read CURVE"):
        BusProxy(secure).start()
    for key in (keys.path / "authorized_clients").iterdir():
        key.unlink()
    with pytest.raises(BusError, match=r"authorized_clients: no \*\.key file"):
        BusProxy(secure).start()


def test_curve_bus_accepts_authorised_clients_only(keys: KeyDirectory, tmp_path: Path) -> None:
    secure = BusEndpoints("tcp://127.0.0.1:*", "tcp://127.0.0.1:*", keys)
    with BusProxy(secure) as proxy, Subscriber(proxy.endpoints, ["/secret"]) as sub, \
                Publisher(proxy.endpoints, source="/pub") as pub:
        got = first_message(sub, lambda: pub.publish("/secret", pose(1)))
        assert got.message.frame == 1  # type: ignore[union-attr]
        stranger_dir = tmp_path / "stranger"
        stranger = KeyDirectory.generate(stranger_dir)
        shutil.copy(keys.path / "server.key", stranger_dir / "server.key")
        intruder = BusEndpoints(proxy.endpoints.publish, proxy.endpoints.subscribe, stranger)
        with Subscriber(intruder, ["/secret"]) as eavesdropper:
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                pub.publish("/secret", pose(2))
                assert eavesdropper.receive(0.05) is None
            assert sub.receive(1.0) is not None


@pytest.mark.skipif(not MemoryGuard.available(), reason="no /proc/self/statm")
@pytest.mark.parametrize("loop", ["c", "python"])
@pytest.mark.parametrize("transport", ["tcp", "ipc"])
def test_a_guard_reset_keeps_curve_and_the_subscriptions(
        keys: KeyDirectory, loop: str, transport: str, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Memory past the guard's budget (here this process's own) resets the publish side;
    the publisher reconnects through CURVE and its subscriber hears it again, without
    subscribing anew."""
    if loop == "python":
        monkeypatch.setattr(forwarding, "_LOOP", None)
    elif not forwarding.ACCELERATED:
        pytest.skip(f"the C loop is not in use: {forwarding.LOOP_DETAIL}")
    budget = 8 * 2**20
    secure = (BusEndpoints("tcp://127.0.0.1:*", "tcp://127.0.0.1:*", keys) if transport == "tcp"
              else BusEndpoints(f"ipc://{tmp_path}/pub", f"ipc://{tmp_path}/sub", keys))
    with BusProxy(secure, guard_bytes=budget) as proxy, \
            Subscriber(proxy.endpoints, ["/secret"]) as sub, \
            Publisher(proxy.endpoints, source="/pub") as pub:
        assert proxy.guard is not None and proxy.guard.endpoint == proxy.endpoints.publish
        first_message(sub, lambda: pub.publish("/secret", pose(1)))
        monitor = pub._socket.get_monitor_socket(zmq.EVENT_DISCONNECTED)
        block = mmap.mmap(-1, 3 * budget // 2)
        np.frombuffer(block, np.uint8)[:] = 1                 # resident, fresh
        end = time.monotonic() + 5
        while proxy.statistics().resets == 0 and time.monotonic() < end:
            time.sleep(0.01)
        block.close()
        counts = proxy.statistics()
        assert counts.resets == 1 and counts.reset_bytes > budget, counts
        try:
            assert monitor.poll(2000), "the publisher was not disconnected"
        finally:
            pub._socket.disable_monitor()
            monitor.close(0)
        while sub.receive(0.2) is not None:                   # from before the reset
            pass
        got = first_message(sub, lambda: pub.publish("/secret", pose(2)))
        assert got.message.frame == 2  # type: ignore[union-attr]
    with pytest.raises(ValueError, match="`guard_bytes` must be > 0, got 0"):
        BusProxy(EPHEMERAL, guard_bytes=0)


def test_curve_service(keys: KeyDirectory) -> None:
    service = EchoService(keys=keys)
    try:
        with ServiceClient(service.server.endpoint, source="/c", keys=keys) as client:
            _, reply = client.call(request(k=2), timeout_s=5)
            assert isinstance(reply, KnnReply)
        with ServiceClient(service.server.endpoint, source="/c") as plain, \
                pytest.raises(ServiceTimeout):
            plain.call(request(), timeout_s=0.5)
    finally:
        service.close()


def test_missing_key_files_are_named(tmp_path: Path) -> None:
    empty = KeyDirectory(tmp_path)
    with pytest.raises(BusError, match=r"server\.key: cannot read CURVE certificate"):
        Publisher(BusEndpoints("tcp://127.0.0.1:1", "tcp://127.0.0.1:2", empty), source="/p")


def test_all_topics_drops_names_that_cannot_be_topics(proxy: BusProxy) -> None:
    raw = zmq.Context.instance().socket(zmq.PUB)
    raw.linger = 0
    raw.connect(proxy.endpoints.publish)
    message = bytes(encode(pose(4), seq=0, stamp_ns=0, source="/raw")[0])
    try:
        with Subscriber(proxy.endpoints, all_topics=True) as sub:
            first_message(sub, lambda: raw.send(join_topic("/warm", message)))
            after_topic = message[1:]
            for spelled in (b"\xa2\xff\xfe", PACK("no-slash"), PACK("/" + "x" * 5000),
                            b"\xa9/cut"):
                raw.send(b"\x97" + spelled + after_topic)
            raw.send(b"not a bus frame")
            raw.send(message)                 # a message frame without its topic
            raw.send(join_topic("/fine", message))
            got = sub.receive_frames(2.0)
            while got is not None and got[0] == "/warm":
                got = sub.receive_frames(2.0)
            assert got == ("/fine", [message])
            raw.send(b"\x97" + PACK("no-slash") + after_topic)
            raw.send(join_topic("/fine", message))
            while (received := sub.receive(2.0)) is not None and received.topic == "/warm":
                pass
            assert received is not None and received.topic == "/fine"
    finally:
        raw.close()
