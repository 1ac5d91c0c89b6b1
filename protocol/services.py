"""Request/reply services (``/index/knn``) on ROUTER/DEALER sockets, beside the bus.

A request is ``[envelope, message, *buffers]`` with ``envelope = msgpack [request_id,
deadline_ns]`` (wall clock); a reply is ``[envelope, message, *buffers]`` with
``envelope = [request_id, error]`` and no message frames when ``error`` is not empty.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Sequence
from typing import Annotated, Any

import msgspec
import zmq
from zmq.auth.thread import ThreadAuthenticator

from protocol.bus import DEFAULT_HWM
from protocol.codec import DEFAULT_LIMITS, Frame, Header, Limits, ProtocolError, decode, encode
from protocol.endpoints import BusError, KeyDirectory, check_endpoint, require_keys_off_host
from protocol.messages import Message
from protocol.sockets import bind, connect, make_socket, receive_frames, wait_readable

__all__ = ["ServiceClient", "ServiceError", "ServiceRequest", "ServiceServer", "ServiceTimeout"]

log = logging.getLogger(__name__)


class ServiceTimeout(BusError):
    """A service call got no reply before its deadline."""


class ServiceError(BusError):
    """The service answered a request with an error."""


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
        check_endpoint(endpoint, "service endpoint")
        require_keys_off_host(endpoint, keys, "service endpoint")
        self.source = source
        self.limits = limits
        self.malformed = 0
        self.expired = 0
        self.errors = 0
        self._auth: ThreadAuthenticator | None = None
        self._own_context = keys is not None and context is None
        self._context = zmq.Context() if self._own_context else (
            context or zmq.Context.instance())
        self._socket = make_socket(self._context, zmq.ROUTER, limits=limits, hwm=hwm,
                               receiving=True)
        try:
            if keys is not None:
                self._auth = keys.authenticator(self._context)
                keys.secure_server(self._socket)
            self.endpoint = bind(self._socket, endpoint, "service")
        except BaseException:
            self.close()
            raise
        self._seq = 0

    @property
    def socket(self) -> zmq.Socket[Any]:
        """The ROUTER socket, to register in a ``zmq.Poller`` for ``POLLIN``."""
        return self._socket

    def receive(self, timeout_s: float = 0.0) -> ServiceRequest | None:
        """The next live, well-formed request, or None after ``timeout_s`` (>= 0; a
        server loop that waits forever could not be stopped)."""
        if not timeout_s >= 0:
            raise ValueError(f"`timeout_s` must be >= 0, got {timeout_s}")
        deadline = time.monotonic() + timeout_s
        limit = self.limits.max_frames + 2
        while True:
            frames = receive_frames(self._socket, limit)
            if frames is None:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                wait_readable(self._socket, remaining)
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
            text = f"malformed request: {exc}"[:self.limits.max_string_chars]
            self._send(client, request_id, text, [])
            return None
        if deadline_ns < time.time_ns():
            self.expired += 1
            log.debug("service %s: request %d expired before it arrived", self.endpoint,
                      request_id)
            return None
        return ServiceRequest(request_id, deadline_ns, header, message, client)

    def reply(self, request: ServiceRequest, msg: Message) -> None:
        """Send ``msg`` as the answer to ``request``; `ProtocolError` if it does not
        encode (nothing is sent then)."""
        self._send(request.client, request.request_id, "", self._encode(msg))

    def reply_error(self, request: ServiceRequest, error: str) -> None:
        """Answer ``request`` with an error (the client raises `ServiceError`)."""
        text = (error or "error")[:self.limits.max_string_chars]
        self._send(request.client, request.request_id, text, [])

    def _encode(self, msg: Message) -> list[Frame]:
        frames = encode(msg, seq=self._seq, stamp_ns=time.time_ns(), source=self.source,
                        limits=self.limits)
        self._seq += 1
        return frames

    def _send(self, client: bytes, request_id: int, error: str,
              message: Sequence[Frame]) -> None:
        frames: list[Frame] = [client, _encode_envelope((request_id, error)), *message]
        try:
            self._socket.send_multipart(frames, zmq.NOBLOCK, copy=False)
        except zmq.Again:
            log.warning("service %s: reply %d dropped, client queue full", self.endpoint,
                        request_id)

    def serve(self, handler: Callable[[ServiceRequest], Message], *,
              timeout_s: float = 0.0) -> bool:
        """Receive one request, answer it with ``handler(request)``; False if none came.

        A `ValueError` (incl. `ProtocolError`) from the handler, or an answer that does
        not encode, becomes an error reply. Any other exception is a bug in the handler:
        logged with its traceback, counted in ``errors``, answered with an error reply
        naming only its type, and the server goes on.
        """
        request = self.receive(timeout_s)
        if request is None:
            return False
        try:
            answer = handler(request)
            frames = self._encode(answer)
        except ValueError as exc:
            self.reply_error(request, str(exc))
        except Exception as exc:
            self.errors += 1
            log.error("service %s: handler failed on request %d from %s", self.endpoint,
                      request.request_id, request.header.source, exc_info=exc)
            self.reply_error(request, f"internal error ({type(exc).__name__}) in the service")
        else:
            self._send(request.client, request.request_id, "", frames)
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
        check_endpoint(endpoint, "service endpoint")
        require_keys_off_host(endpoint, keys, "service endpoint")
        self.endpoint = endpoint
        self.source = source
        self.limits = limits
        self._context = context or zmq.Context.instance()
        self._socket = make_socket(self._context, zmq.DEALER, limits=limits, hwm=DEFAULT_HWM,
                               receiving=True)
        self._socket.setsockopt(zmq.IMMEDIATE, 1)
        if keys is not None:
            keys.secure_client(self._socket)
        connect(self._socket, endpoint, "service client")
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
            reply = receive_frames(self._socket, limit)
            if reply is None:
                remaining = end - time.monotonic()
                if remaining <= 0 or not wait_readable(self._socket, remaining):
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
