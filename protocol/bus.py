"""The ZeroMQ side: the XSUB/XPUB bus, publisher/subscriber and service helpers, security.

Topology. One proxy process (``torquematch bus``) binds two endpoints: publishers connect
a PUB socket to ``BusEndpoints.publish`` (the proxy's XSUB) and subscribers a SUB socket
to ``BusEndpoints.subscribe`` (its XPUB); libzmq's proxy forwards messages one way and
subscriptions the other, in C. A message on the bus is ``[bus frame, *buffers]``, the
frames of `protocol.codec` with the topic inside the first (``[topic, type, version, seq,
stamp_ns, source, payload]``), so most messages are one frame: every frame costs a send
and a receive call in each process on the way, and one msgspec call decodes the topic,
the envelope and the payload together. Receiving checks ZeroMQ's "more" flag on every
frame, so a message with a missing or an extra frame is reported as malformed instead of
being mis-parsed or desynchronising the stream. Topics are exact: a SUB socket subscribes
to `protocol.codec.topic_prefix`, which spells the topic's length before its bytes, so a
subscriber to ``/mocap/pose`` never sees ``/mocap/pose2``, and the proxy does not even
send it.

Services (``/index/knn``) do not go through the proxy: a `ServiceServer` binds a ROUTER
socket at its own endpoint and `ServiceClient` connects a DEALER. A request is
``[envelope, message, *buffers]`` with ``envelope = msgpack [request_id, deadline_ns]``
(deadline on the wall clock, ``time.time_ns()``); a reply is ``[envelope, message,
*buffers]`` with ``envelope = [request_id, error]`` and no message frames when ``error``
is not empty. The client never blocks past its timeout and discards late
replies by request id; the server drops requests whose deadline has passed.

Endpoints and security. ``BusEndpoints.parse("PUB,SUB")`` or ``"PUB,SUB,curve=DIR"``;
the default is loopback TCP (`DEFAULT_BUS`) and ``BusEndpoints.from_environment()``
reads ``TORQUEMATCH_BUS`` (the only place it is read). ``ipc://``, ``inproc://`` and tcp
on 127.0.0.0/8, ``::1`` or ``localhost`` are local; any other tcp endpoint (another
host, ``*``, an interface name) is refused unless CURVE keys are configured: every
socket then encrypts, servers (the proxy, a ROUTER) prove their identity with the
server key that clients pin, and servers accept only the client keys listed in the key
directory. The key directory (`KeyDirectory`, made by ``torquematch bus --generate-keys
DIR``) holds::

    server.key              the server's public key (every client pins it)
    server.key_secret       the server's key pair (only where a server runs)
    client.key_secret       this host's client key pair
    authorized_clients/     public keys (*.key) of the clients that servers accept

Every receiving socket sets ``zmq.MAXMSGSIZE`` from the codec limits, and every decode is
checked (see `protocol.codec`).
"""

from __future__ import annotations

import dataclasses
import ipaddress
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, NamedTuple

import msgspec
import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

from protocol.codec import (
    DEFAULT_LIMITS,
    Frame,
    Header,
    Limits,
    ProtocolError,
    decode,
    decode_bus,
    decode_header,
    encode,
    join_topic,
    split_topic,
    topic_prefix,
)
from protocol.messages import Message

__all__ = [
    "DEFAULT_BUS",
    "DEFAULT_HWM",
    "ENVIRONMENT_VARIABLE",
    "BusEndpoints",
    "BusError",
    "BusProxy",
    "KeyDirectory",
    "MalformedMessage",
    "Publisher",
    "Received",
    "ServiceClient",
    "ServiceError",
    "ServiceRequest",
    "ServiceServer",
    "ServiceTimeout",
    "Subscriber",
    "is_local_endpoint",
    "run_bus",
]

log = logging.getLogger(__name__)

ENVIRONMENT_VARIABLE = "TORQUEMATCH_BUS"
DEFAULT_BUS = "tcp://127.0.0.1:7511,tcp://127.0.0.1:7512"
"""Publishers connect to the first endpoint, subscribers to the second."""

DEFAULT_HWM = 10000
"""Messages queued per socket before ZeroMQ drops (PUB, XPUB) or stops reading."""

PUBLISHER_LINGER_MS = 500
"""How long a closing publisher keeps trying to deliver queued messages."""

_CONTROL_FRAME_BYTES = 65536
"""Largest subscription or control message the proxy's XPUB accepts from subscribers."""


class BusError(RuntimeError):
    """The bus cannot be set up or used (bad endpoint, missing keys, bind failure)."""


class ServiceTimeout(BusError):
    """A service call got no reply before its deadline."""


class ServiceError(BusError):
    """The service answered a request with an error."""


class MalformedMessage(ProtocolError):
    """A received message that does not decode; names its topic and, if known, seq."""

    def __init__(self, topic: str, header: Header | None, reason: str) -> None:
        self.topic = topic
        self.header = header
        where = f"{topic}" if header is None else (
            f"{topic} seq {header.seq} from {header.source!r}"
        )
        super().__init__(f"malformed message on {where}: {reason}")


# ----------------------------------------------------------------------- endpoints, keys


def is_local_endpoint(endpoint: str) -> bool:
    """Whether ``endpoint`` stays on this host (ipc, inproc, or tcp on a loopback address).

    ``tcp://*:port``, interface names and host names other than ``localhost`` count as
    crossing hosts.
    """
    scheme, _, rest = endpoint.partition("://")
    if scheme in ("ipc", "inproc"):
        return True
    if scheme != "tcp":
        return False
    address = rest.rpartition(";")[2]
    host = address.rpartition(":")[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _check_endpoint(endpoint: str, what: str) -> None:
    if not isinstance(endpoint, str) or "://" not in endpoint:
        raise ValueError(f"{what}: expected an endpoint like tcp://127.0.0.1:7511, "
                         f"got {endpoint!r}")
    scheme = endpoint.partition("://")[0]
    if scheme not in ("tcp", "ipc", "inproc"):
        raise ValueError(f"{what}: unsupported transport {scheme!r} in {endpoint!r} "
                         "(use tcp, ipc or inproc)")


def _require_keys_off_host(endpoint: str, keys: KeyDirectory | None, what: str) -> None:
    if keys is None and not is_local_endpoint(endpoint):
        raise ValueError(
            f"{what}: {endpoint} is not a loopback or ipc endpoint, and crossing hosts "
            "requires CURVE keys: add ',curve=DIR' to the bus spec (or pass keys to the "
            "service), with DIR made by `torquematch bus --generate-keys DIR`"
        )


@dataclasses.dataclass(frozen=True, slots=True)
class KeyDirectory:
    """A folder of ZeroMQ CURVE certificates (layout in the module docstring)."""

    path: Path

    SERVER_PUBLIC = "server.key"
    SERVER_SECRET = "server.key_secret"
    CLIENT_SECRET = "client.key_secret"
    AUTHORIZED = "authorized_clients"

    @classmethod
    def generate(cls, path: Path) -> KeyDirectory:
        """Create ``path`` with a new server and client key pair, the client authorised.

        Copy the directory to every host; remove ``server.key_secret`` from hosts that run
        no server. More clients: add their ``*.key`` files to ``authorized_clients/``.
        """
        authorized = path / cls.AUTHORIZED
        authorized.mkdir(parents=True, exist_ok=True)
        for name in ("server", "client"):
            secret = path / f"{name}.key_secret"
            if secret.exists():
                raise BusError(f"{secret} exists; not overwriting keys")
            zmq.auth.create_certificates(path, name)
            os.chmod(secret, 0o600)
        (authorized / "client.key").write_bytes((path / "client.key").read_bytes())
        return cls(path)

    def _load(self, name: str, *, secret: bool) -> tuple[bytes, bytes | None]:
        file = self.path / name
        try:
            public, secret_key = zmq.auth.load_certificate(file)
        except (OSError, ValueError) as exc:
            raise BusError(f"{file}: cannot read CURVE certificate ({exc})") from exc
        if secret and secret_key is None:
            raise BusError(f"{file}: holds no secret key")
        return public, secret_key

    def secure_client(self, socket: zmq.Socket[Any]) -> None:
        """Make ``socket`` a CURVE client that pins the server key."""
        server_public, _ = self._load(self.SERVER_PUBLIC, secret=False)
        public, secret = self._load(self.CLIENT_SECRET, secret=True)
        socket.curve_secretkey = secret
        socket.curve_publickey = public
        socket.curve_serverkey = server_public

    def secure_server(self, socket: zmq.Socket[Any]) -> None:
        """Make ``socket`` a CURVE server (clients are checked by `authenticator`)."""
        public, secret = self._load(self.SERVER_SECRET, secret=True)
        socket.curve_secretkey = secret
        socket.curve_publickey = public
        socket.curve_server = True

    def authenticator(self, context: zmq.Context[Any]) -> ThreadAuthenticator:
        """A started ZAP handler on ``context`` accepting only the authorised client keys."""
        authorized = self.path / self.AUTHORIZED
        if not authorized.is_dir():
            raise BusError(f"{authorized}: missing (the public keys of allowed clients)")
        auth = ThreadAuthenticator(context)
        auth.start()
        auth.configure_curve(domain="*", location=str(authorized))
        return auth


@dataclasses.dataclass(frozen=True, slots=True)
class BusEndpoints:
    """Where the bus proxy listens: publishers connect to ``publish`` (its XSUB),
    subscribers to ``subscribe`` (its XPUB); ``keys`` enables CURVE."""

    publish: str
    subscribe: str
    keys: KeyDirectory | None = None

    def __post_init__(self) -> None:
        _check_endpoint(self.publish, "bus publish endpoint")
        _check_endpoint(self.subscribe, "bus subscribe endpoint")
        if self.publish == self.subscribe and not self.publish.endswith((":*", ":0")):
            raise ValueError(f"bus endpoints must differ, got {self.publish!r} twice")
        _require_keys_off_host(self.publish, self.keys, "bus publish endpoint")
        _require_keys_off_host(self.subscribe, self.keys, "bus subscribe endpoint")

    @classmethod
    def parse(cls, text: str) -> BusEndpoints:
        """``"PUB,SUB"`` or ``"PUB,SUB,curve=DIR"`` (the ``--bus`` and env var syntax)."""
        parts = [part.strip() for part in text.split(",")]
        if len(parts) not in (2, 3) or not all(parts):
            raise ValueError(f"bus spec {text!r}: expected 'PUB,SUB' or 'PUB,SUB,curve=DIR'")
        keys = None
        if len(parts) == 3:
            option, _, value = parts[2].partition("=")
            if option != "curve" or not value:
                raise ValueError(f"bus spec {text!r}: third part must be curve=DIR, "
                                 f"got {parts[2]!r}")
            keys = KeyDirectory(Path(value))
        return cls(parts[0], parts[1], keys)

    @classmethod
    def from_environment(cls, environ: Mapping[str, str] | None = None) -> BusEndpoints:
        """The bus named by ``TORQUEMATCH_BUS``, or `DEFAULT_BUS` when it is unset or empty."""
        env = os.environ if environ is None else environ
        text = env.get(ENVIRONMENT_VARIABLE, "").strip()
        try:
            return cls.parse(text or DEFAULT_BUS)
        except ValueError as exc:
            raise ValueError(f"{ENVIRONMENT_VARIABLE}: {exc}") from exc

    def __str__(self) -> str:
        keys = "" if self.keys is None else f",curve={self.keys.path}"
        return f"{self.publish},{self.subscribe}{keys}"


def _socket(context: zmq.Context[Any], kind: int, *, limits: Limits, hwm: int,
            receiving: bool) -> zmq.Socket[Any]:
    sock: zmq.Socket[Any] = context.socket(kind)
    sock.linger = 0
    sock.sndhwm = hwm
    sock.rcvhwm = hwm
    if receiving:
        sock.setsockopt(zmq.MAXMSGSIZE, limits.max_message_bytes)
    return sock


def _connect(sock: zmq.Socket[Any], endpoint: str, what: str) -> None:
    try:
        sock.connect(endpoint)
    except zmq.ZMQError as exc:
        sock.close(0)
        raise BusError(f"{what}: cannot connect to {endpoint} ({exc})") from exc


def _bind(sock: zmq.Socket[Any], endpoint: str, what: str) -> str:
    try:
        sock.bind(endpoint)
    except zmq.ZMQError as exc:
        raise BusError(f"{what}: cannot bind {endpoint} ({exc})") from exc
    bound = sock.last_endpoint
    return bound.decode() if isinstance(bound, bytes) else str(bound)


def _wait_readable(sock: zmq.Socket[Any], timeout_s: float | None) -> bool:
    timeout_ms = None if timeout_s is None else max(0, math.ceil(timeout_s * 1000))
    return bool(sock.poll(timeout_ms, zmq.POLLIN))


_NOBLOCK = int(zmq.NOBLOCK)
_MORE = int(zmq.SNDMORE | zmq.NOBLOCK)
_BASE_SEND = zmq.backend.Socket.send
_BASE_RECV = zmq.backend.Socket.recv
"""pyzmq's Cython send/recv without the Python ``zmq.Socket`` wrapper (which only adds
draft routing_id/group options): half the cost of a send, a fifth less for a recv."""


def _receive_frames(sock: zmq.Socket[Any], limit: int) -> list[zmq.Frame] | None:
    """One whole multipart message, or None if nothing is waiting.

    Reads frame by frame, checking ``Frame.more`` (ZeroMQ's RCVMORE of that frame, much
    cheaper in pyzmq than the socket option), so every frame of the message and nothing
    of the next is read; a message with too many frames is drained and comes back as
    ``limit + 1`` frames. Messages of one or two frames are read without a loop.
    """
    try:
        first = _BASE_RECV(sock, _NOBLOCK, False)
    except zmq.Again:
        return None
    if not first.more:
        return [first]
    frame = _BASE_RECV(sock, 0, False)
    frames = [first, frame]
    while frame.more:
        frame = _BASE_RECV(sock, 0, False)
        if len(frames) <= limit:
            frames.append(frame)
    return frames


# --------------------------------------------------------------------------- pub / sub


class Received(NamedTuple):
    """A decoded message from the bus."""

    topic: str
    header: Header
    message: Message


_new_received = tuple.__new__


class Publisher:
    """Publishes messages on the bus (a PUB socket connected to the proxy's XSUB).

    Sequence numbers count per topic from 0. Sending never blocks: when a subscriber's
    queue is full ZeroMQ drops the message, which the subscriber sees as a seq gap.
    """

    def __init__(self, endpoints: BusEndpoints, *, source: str,
                 context: zmq.Context[Any] | None = None, hwm: int = DEFAULT_HWM,
                 limits: Limits = DEFAULT_LIMITS) -> None:
        self.endpoints = endpoints
        self.source = source
        self.limits = limits
        self._context = context or zmq.Context.instance()
        self._socket = _socket(self._context, zmq.PUB, limits=limits, hwm=hwm, receiving=False)
        if endpoints.keys is not None:
            endpoints.keys.secure_client(self._socket)
        _connect(self._socket, endpoints.publish, "publisher")
        self._socket.linger = PUBLISHER_LINGER_MS
        self._seq: dict[str, int] = {}

    def publish(self, topic: str, msg: Message, *, stamp_ns: int | None = None) -> int:
        """Encode and send ``msg`` on ``topic``; returns its sequence number.

        ``stamp_ns`` defaults to ``time.time_ns()``. Raises `ProtocolError` if the message
        does not encode or ``topic`` is not an absolute name (nothing is sent then).
        """
        seq = self._seq.get(topic, 0)
        frames = encode(msg, seq=seq, stamp_ns=time.time_ns() if stamp_ns is None else stamp_ns,
                        source=self.source, topic=topic, limits=self.limits)
        self._seq[topic] = seq + 1
        if len(frames) == 1:
            _BASE_SEND(self._socket, frames[0], _NOBLOCK)
        else:
            self._send(frames)
        return seq

    def publish_frames(self, topic: str, frames: Sequence[Frame]) -> None:
        """Send already encoded ``[message, *buffers]`` (frames of `encode` without a
        topic, as bags keep them) on ``topic`` (bag replay)."""
        if not frames:
            raise ProtocolError("publish_frames: expected a message frame (and its buffers), "
                                "got no frames")
        self._send([join_topic(topic, frames[0]), *frames[1:]])

    def _send(self, frames: Sequence[Frame]) -> None:
        sock = self._socket
        last = len(frames) - 1
        for index, frame in enumerate(frames):
            flags = _NOBLOCK if index == last else _MORE
            if type(frame) is bytes:
                _BASE_SEND(sock, frame, flags)
            else:
                _BASE_SEND(sock, frame, flags, False)

    def close(self) -> None:
        """Close the socket, delivering queued messages for up to `PUBLISHER_LINGER_MS`."""
        self._socket.close()

    def __enter__(self) -> Publisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Subscriber:
    """Receives messages from the bus (a SUB socket connected to the proxy's XPUB).

    Subscribe to exact topics, or pass ``all_topics=True`` (``topic echo``, ``bag
    record``). `receive` decodes; `receive_frames` returns the frames undecoded.
    """

    def __init__(self, endpoints: BusEndpoints, topics: Iterable[str] = (), *,
                 all_topics: bool = False, context: zmq.Context[Any] | None = None,
                 hwm: int = DEFAULT_HWM, limits: Limits = DEFAULT_LIMITS) -> None:
        self.endpoints = endpoints
        self.limits = limits
        self._context = context or zmq.Context.instance()
        self._socket = _socket(self._context, zmq.SUB, limits=limits, hwm=hwm, receiving=True)
        if endpoints.keys is not None:
            endpoints.keys.secure_client(self._socket)
        _connect(self._socket, endpoints.subscribe, "subscriber")
        self._all = all_topics
        self._topics: dict[str, bytes] = {}
        """The exact topics asked for, and the prefix subscribed to for each."""
        if all_topics:
            self._socket.subscribe(b"")
        for topic in topics:
            self.subscribe(topic)

    @property
    def socket(self) -> zmq.Socket[Any]:
        """The SUB socket, to register in a ``zmq.Poller`` (poll for ``POLLIN`` only)."""
        return self._socket

    @property
    def topics(self) -> tuple[str, ...]:
        """The exact topics subscribed to."""
        return tuple(self._topics)

    def subscribe(self, topic: str) -> None:
        """Receive ``topic`` (an absolute name, else `ProtocolError`) from now on."""
        if topic not in self._topics:
            prefix = self._topics[topic] = topic_prefix(topic)
            if not self._all:
                self._socket.subscribe(prefix)

    def unsubscribe(self, topic: str) -> None:
        """Stop receiving ``topic``."""
        prefix = self._topics.pop(topic, None)
        if prefix is not None and not self._all:
            self._socket.unsubscribe(prefix)

    def receive_frames(self, timeout_s: float | None = 0.0) -> tuple[str, list[bytes]] | None:
        """The next message on a subscribed topic as ``(topic, [message, *buffers])``,
        undecoded (the frames of `protocol.codec.encode` without topic, as bags keep
        them), or None after ``timeout_s`` (None waits forever, 0 does not wait).

        A message with more frames than a message may have comes back with
        ``max_frames + 1`` frames, for `decode` to reject. Frames that do not start with
        a topic cannot be told apart from noise and are dropped (logged at debug level).
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            frames = self._next(deadline)
            if frames is None:
                return None
            try:
                topic, message = split_topic(frames[0], limits=self.limits)
            except ProtocolError as exc:
                log.debug("dropped a message without a topic: %s", exc)
                continue
            if topic in self._topics or self._all:
                return topic, [message, *(bytes(frame) for frame in frames[1:])]

    def receive(self, timeout_s: float | None = 0.0) -> Received | None:
        """The next decoded message, or None after ``timeout_s`` (None waits forever,
        0 does not wait).

        Raises
        ------
        MalformedMessage
            The next message does not decode (it is consumed; the next call goes on with
            the message after it).
        """
        deadline = None
        while True:
            frames = self._take()           # the clock is read only when nothing waits
            if frames is None:
                if timeout_s == 0.0:
                    return None
                if deadline is None and timeout_s is not None:
                    deadline = time.monotonic() + timeout_s
                frames = self._next(deadline)
                if frames is None:
                    return None
            try:
                topic, header, message = decode_bus(frames, limits=self.limits)
            except ProtocolError as exc:
                malformed = self._malformed(frames, exc)
                if malformed is None:
                    continue
                raise malformed from exc
            if topic in self._topics or self._all:
                return _new_received(Received, (topic, header, message))

    def _malformed(self, frames: list[Any], exc: ProtocolError) -> MalformedMessage | None:
        """The error for ``frames`` that did not decode, naming their topic and header if
        those read; None for frames without a topic of ours (dropped)."""
        try:
            topic, message = split_topic(frames[0], limits=self.limits)
        except ProtocolError:
            log.debug("dropped a message without a topic: %s", exc)
            return None
        if topic not in self._topics and not self._all:
            return None
        try:
            header = decode_header(message, limits=self.limits)
        except ProtocolError:
            return MalformedMessage(topic, None, str(exc))
        return MalformedMessage(topic, header, str(exc))

    def _next(self, deadline: float | None) -> list[Any] | None:
        """`_take` once a message comes, or None after ``deadline`` (monotonic s)."""
        while True:
            got = self._take()
            if got is not None:
                return got
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                return None
            _wait_readable(self._socket, remaining)

    def _take(self) -> list[Any] | None:
        """The frames of the next waiting message (`_receive_frames`), without waiting
        (None when nothing is waiting): the bus frame as bytes, then any buffer frames
        as ``zmq.Frame``."""
        frames: list[Any] | None = _receive_frames(self._socket, self.limits.max_frames)
        if frames is not None:
            frames[0] = frames[0].bytes
        return frames

    def close(self) -> None:
        self._socket.close(0)

    def __enter__(self) -> Subscriber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------------------ proxy


class BusProxy:
    """The XSUB/XPUB proxy (``zmq.proxy_steerable``, in C) on a background thread.

    `start` binds in the calling thread, so a taken port raises `BusError` right there;
    `endpoints` then holds the bound addresses (useful with ``tcp://127.0.0.1:*``).
    """

    def __init__(self, endpoints: BusEndpoints, *, hwm: int = DEFAULT_HWM,
                 limits: Limits = DEFAULT_LIMITS) -> None:
        self.requested = endpoints
        self.endpoints = endpoints
        self._hwm = hwm
        self._limits = limits
        self._context: zmq.Context[Any] | None = None
        self._thread: threading.Thread | None = None
        self._control: zmq.Socket[Any] | None = None
        self._auth: ThreadAuthenticator | None = None
        self._error: BaseException | None = None

    def start(self) -> BusProxy:
        """Bind both endpoints and start forwarding."""
        context = self._context = zmq.Context()
        keys = self.requested.keys
        sockets: list[zmq.Socket[Any]] = []
        try:
            if keys is not None:
                self._auth = keys.authenticator(context)
            xsub = _socket(context, zmq.XSUB, limits=self._limits, hwm=self._hwm,
                           receiving=True)
            sockets.append(xsub)
            xpub = _socket(context, zmq.XPUB, limits=self._limits, hwm=self._hwm,
                           receiving=True)
            sockets.append(xpub)
            xpub.setsockopt(zmq.MAXMSGSIZE, _CONTROL_FRAME_BYTES)
            if keys is not None:
                keys.secure_server(xsub)
                keys.secure_server(xpub)
            publish = _bind(xsub, self.requested.publish, "bus publish endpoint")
            subscribe = _bind(xpub, self.requested.subscribe, "bus subscribe endpoint")
        except BaseException:
            for sock in sockets:
                sock.close(0)
            self._shutdown()
            raise
        self.endpoints = BusEndpoints(publish, subscribe, keys)
        address = f"inproc://torquematch-bus-control-{id(self)}"
        steer = context.socket(zmq.PAIR)
        steer.bind(address)
        self._control = context.socket(zmq.PAIR)
        self._control.linger = 0
        self._control.connect(address)
        self._thread = threading.Thread(target=self._run, args=(xsub, xpub, steer),
                                        name="bus-proxy", daemon=True)
        self._thread.start()
        log.info("bus: publishers -> %s, subscribers <- %s%s", publish, subscribe,
                 " (CURVE)" if keys is not None else "")
        return self

    def _run(self, xsub: zmq.Socket[Any], xpub: zmq.Socket[Any],
             steer: zmq.Socket[Any]) -> None:
        try:
            zmq.proxy_steerable(xsub, xpub, None, steer)
        except zmq.ContextTerminated:
            pass
        except BaseException as exc:
            self._error = exc
            log.error("bus proxy stopped: %s", exc)
        finally:
            for sock in (xsub, xpub, steer):
                sock.close(0)

    @property
    def running(self) -> bool:
        """Whether the proxy thread is forwarding."""
        return self._thread is not None and self._thread.is_alive()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop forwarding and close everything (idempotent)."""
        if self._control is not None and self._thread is not None:
            self._control.send(b"TERMINATE")
            self._thread.join(timeout_s)
        self._shutdown()
        if self._error is not None:
            raise BusError(f"bus proxy failed: {self._error}") from self._error

    def _shutdown(self) -> None:
        if self._control is not None:
            self._control.close(0)
            self._control = None
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
        if self._context is not None and (self._thread is None or not self._thread.is_alive()):
            self._context.term()
            self._context = None

    def __enter__(self) -> BusProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def run_bus(endpoints: BusEndpoints, *, stop: threading.Event,
            ready: Callable[[BusEndpoints], None] | None = None, hwm: int = DEFAULT_HWM,
            limits: Limits = DEFAULT_LIMITS) -> None:
    """Run the bus proxy until ``stop`` is set (``torquematch bus`` sets it on
    SIGINT/SIGTERM); ``ready`` is called with the bound endpoints once listening."""
    proxy = BusProxy(endpoints, hwm=hwm, limits=limits).start()
    try:
        if ready is not None:
            ready(proxy.endpoints)
        while not stop.wait(0.1):
            if not proxy.running:
                raise BusError("bus proxy thread ended unexpectedly")
    finally:
        proxy.stop()


# ---------------------------------------------------------------------------- services


_ENVELOPE_TEXT = Annotated[str, msgspec.Meta(max_length=DEFAULT_LIMITS.max_string_chars)]
_REQUEST_ENVELOPE = msgspec.msgpack.Decoder(tuple[int, int])
_REPLY_ENVELOPE = msgspec.msgpack.Decoder(tuple[int, _ENVELOPE_TEXT])
_encode_envelope = msgspec.msgpack.Encoder().encode


def _unpack_envelope(frame: zmq.Frame, decoder: msgspec.msgpack.Decoder[Any],
                     what: str) -> tuple[int, Any]:
    try:
        value: tuple[int, Any] = decoder.decode(frame.buffer)
    except msgspec.DecodeError as exc:
        raise ProtocolError(f"service envelope: expected {what} ({exc})") from exc
    return value


@dataclasses.dataclass(frozen=True, slots=True)
class ServiceRequest:
    """A decoded request as a `ServiceServer` hands it to its handler."""

    request_id: int
    deadline_ns: int            # wall clock, ns
    header: Header
    message: Message
    client: bytes               # ROUTER identity of the client

    def remaining_s(self) -> float:
        """Seconds left before the client gives up (negative when past)."""
        return (self.deadline_ns - time.time_ns()) / 1e9


class ServiceServer:
    """Answers requests on a ROUTER socket bound at ``endpoint``.

    Malformed requests get an error reply (when their envelope is readable) and are
    counted in ``malformed``; requests already past their deadline are dropped and
    counted in ``expired``.
    """

    def __init__(self, endpoint: str, *, source: str, keys: KeyDirectory | None = None,
                 context: zmq.Context[Any] | None = None, hwm: int = DEFAULT_HWM,
                 limits: Limits = DEFAULT_LIMITS) -> None:
        _check_endpoint(endpoint, "service endpoint")
        _require_keys_off_host(endpoint, keys, "service endpoint")
        self.source = source
        self.limits = limits
        self.malformed = 0
        self.expired = 0
        self._auth: ThreadAuthenticator | None = None
        self._own_context = keys is not None and context is None
        self._context = zmq.Context() if self._own_context else (
            context or zmq.Context.instance())
        self._socket = _socket(self._context, zmq.ROUTER, limits=limits, hwm=hwm,
                               receiving=True)
        try:
            if keys is not None:
                self._auth = keys.authenticator(self._context)
                keys.secure_server(self._socket)
            self.endpoint = _bind(self._socket, endpoint, "service")
        except BaseException:
            self.close()
            raise
        self._seq = 0

    @property
    def socket(self) -> zmq.Socket[Any]:
        """The ROUTER socket, to register in a ``zmq.Poller`` for ``POLLIN``."""
        return self._socket

    def receive(self, timeout_s: float | None = 0.0) -> ServiceRequest | None:
        """The next live, well-formed request, or None after ``timeout_s``."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        limit = self.limits.max_frames + 2
        while True:
            frames = _receive_frames(self._socket, limit)
            if frames is None:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                _wait_readable(self._socket, remaining)
                continue
            request = self._decode(frames)
            if request is not None:
                return request

    def _decode(self, frames: list[zmq.Frame]) -> ServiceRequest | None:
        client = frames[0].bytes
        if len(frames) < 2:
            self.malformed += 1
            log.warning("service %s: empty request from %r", self.endpoint, client)
            return None
        try:
            request_id, deadline_ns = _unpack_envelope(frames[1], _REQUEST_ENVELOPE,
                                                       "[request_id, deadline_ns]")
        except ProtocolError as exc:
            self.malformed += 1
            log.warning("service %s: %s", self.endpoint, exc)
            return None
        try:
            if len(frames) > self.limits.max_frames + 2:
                raise ProtocolError(f"more than {self.limits.max_frames} frames")
            header, message = decode(frames[2:], limits=self.limits)  # type: ignore[arg-type]
        except ProtocolError as exc:
            self.malformed += 1
            log.warning("service %s: malformed request %d: %s", self.endpoint, request_id, exc)
            self._send(client, request_id, f"malformed request: {exc}", None)
            return None
        if deadline_ns < time.time_ns():
            self.expired += 1
            log.debug("service %s: request %d expired before it arrived", self.endpoint,
                      request_id)
            return None
        return ServiceRequest(request_id, deadline_ns, header, message, client)

    def reply(self, request: ServiceRequest, msg: Message) -> None:
        """Send ``msg`` as the answer to ``request``."""
        self._send(request.client, request.request_id, "", msg)

    def reply_error(self, request: ServiceRequest, error: str) -> None:
        """Answer ``request`` with an error (the client raises `ServiceError`)."""
        self._send(request.client, request.request_id, error or "error", None)

    def _send(self, client: bytes, request_id: int, error: str, msg: Message | None) -> None:
        frames: list[Frame] = [client, _encode_envelope((request_id, error))]
        if msg is not None:
            frames += encode(msg, seq=self._seq, stamp_ns=time.time_ns(), source=self.source,
                             limits=self.limits)
            self._seq += 1
        try:
            self._socket.send_multipart(frames, zmq.NOBLOCK, copy=False)
        except zmq.Again:
            log.warning("service %s: reply %d dropped, client queue full", self.endpoint,
                        request_id)

    def serve(self, handler: Callable[[ServiceRequest], Message], *,
              timeout_s: float | None = 0.0) -> bool:
        """Receive one request, answer it with ``handler(request)``; False if none came.

        A `ValueError` (incl. `ProtocolError`) from the handler becomes an error reply.
        """
        request = self.receive(timeout_s)
        if request is None:
            return False
        try:
            answer = handler(request)
        except ValueError as exc:
            self.reply_error(request, str(exc))
        else:
            self.reply(request, answer)
        return True

    def close(self) -> None:
        self._socket.close(0)
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
        if self._own_context:
            self._context.term()

    def __enter__(self) -> ServiceServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ServiceClient:
    """Calls a `ServiceServer` over a DEALER socket, never blocking past the timeout.

    One call at a time; a reply that arrives after its call timed out is discarded by
    request id.
    """

    def __init__(self, endpoint: str, *, source: str, keys: KeyDirectory | None = None,
                 context: zmq.Context[Any] | None = None, limits: Limits = DEFAULT_LIMITS) -> None:
        _check_endpoint(endpoint, "service endpoint")
        _require_keys_off_host(endpoint, keys, "service endpoint")
        self.endpoint = endpoint
        self.source = source
        self.limits = limits
        self._context = context or zmq.Context.instance()
        self._socket = _socket(self._context, zmq.DEALER, limits=limits, hwm=DEFAULT_HWM,
                               receiving=True)
        self._socket.setsockopt(zmq.IMMEDIATE, 1)
        if keys is not None:
            keys.secure_client(self._socket)
        _connect(self._socket, endpoint, "service client")
        self._next_id = 1

    def call(self, request: Message, *, timeout_s: float) -> tuple[Header, Message]:
        """Send ``request`` and wait at most ``timeout_s`` for its reply.

        Raises
        ------
        ServiceTimeout
            No server took the request or no reply came in time.
        ServiceError
            The server answered with an error.
        ProtocolError
            The reply does not decode.
        """
        if not timeout_s > 0:
            raise ValueError(f"`timeout_s` must be > 0, got {timeout_s}")
        request_id = self._next_id
        self._next_id += 1
        end = time.monotonic() + timeout_s
        deadline_ns = time.time_ns() + int(timeout_s * 1e9)
        frames = [_encode_envelope((request_id, deadline_ns)),
                  *encode(request, seq=request_id, stamp_ns=time.time_ns(),
                          source=self.source, limits=self.limits)]
        while True:
            try:
                self._socket.send_multipart(frames, zmq.NOBLOCK, copy=False)
                break
            except zmq.Again:
                remaining = end - time.monotonic()
                if remaining <= 0 or not self._socket.poll(math.ceil(remaining * 1000),
                                                           zmq.POLLOUT):
                    raise ServiceTimeout(
                        f"{self.endpoint}: no service connected within {timeout_s} s"
                    ) from None
        limit = self.limits.max_frames + 1
        while True:
            reply = _receive_frames(self._socket, limit)
            if reply is None:
                remaining = end - time.monotonic()
                if remaining <= 0 or not _wait_readable(self._socket, remaining):
                    raise ServiceTimeout(
                        f"{self.endpoint}: no reply to request {request_id} within "
                        f"{timeout_s} s"
                    )
                continue
            reply_id, error = _unpack_envelope(reply[0], _REPLY_ENVELOPE,
                                                "[request_id, error]")
            if reply_id != request_id:
                log.debug("%s: discarded late reply %d", self.endpoint, reply_id)
                continue
            if error:
                raise ServiceError(f"{self.endpoint}: {error}")
            if len(reply) > limit:
                raise ProtocolError(f"{self.endpoint}: reply has more than "
                                    f"{self.limits.max_frames} frames")
            return decode(reply[1:], limits=self.limits)  # type: ignore[arg-type]

    def close(self) -> None:
        self._socket.close(0)

    def __enter__(self) -> ServiceClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
