"""ZeroMQ socket plumbing shared by pub/sub and services: options from the codec limits,
connect and bind with errors naming the endpoint, and reading one whole message."""

from __future__ import annotations

import math
from typing import Any

import zmq

from protocol.codec import Limits
from protocol.endpoints import BusError

__all__ = ["NOBLOCK", "SEND", "bind", "connect", "make_socket", "receive_frames",
           "wait_readable"]

NOBLOCK = int(zmq.NOBLOCK)
SEND = zmq.backend.Socket.send
_RECV = zmq.backend.Socket.recv
"""pyzmq's Cython send/recv without the Python ``zmq.Socket`` wrapper (which only adds
draft routing_id/group options)."""


def make_socket(context: zmq.Context[Any], kind: int, *, limits: Limits, hwm: int,
                receiving: bool) -> zmq.Socket[Any]:
    """A socket of ``kind`` with linger 0, both high-water marks ``hwm`` and, when
    ``receiving``, ZeroMQ's own refusal of messages over ``limits.max_message_bytes``."""
    sock: zmq.Socket[Any] = context.socket(kind)
    sock.linger = 0
    sock.sndhwm = hwm
    sock.rcvhwm = hwm
    if receiving:
        sock.setsockopt(zmq.MAXMSGSIZE, limits.max_message_bytes)
    return sock


def connect(sock: zmq.Socket[Any], endpoint: str, what: str) -> None:
    """Connect ``sock`` (closed on failure); `BusError` naming ``what`` and the endpoint."""
    try:
        sock.connect(endpoint)
    except zmq.ZMQError as exc:
        sock.close(0)
        raise BusError(f"{what}: cannot connect to {endpoint} ({exc})") from exc


def bind(sock: zmq.Socket[Any], endpoint: str, what: str) -> str:
    """Bind ``sock``; returns the bound endpoint (the port chosen for ``:*``)."""
    try:
        sock.bind(endpoint)
    except zmq.ZMQError as exc:
        raise BusError(f"{what}: cannot bind {endpoint} ({exc})") from exc
    bound = sock.last_endpoint
    return bound.decode() if isinstance(bound, bytes) else str(bound)


def wait_readable(sock: zmq.Socket[Any], timeout_s: float | None) -> bool:
    """Whether a message came within ``timeout_s`` (None: wait forever)."""
    timeout_ms = None if timeout_s is None else max(0, math.ceil(timeout_s * 1000))
    return bool(sock.poll(timeout_ms, zmq.POLLIN))


def receive_frames(sock: zmq.Socket[Any], limit: int) -> list[zmq.Frame] | None:
    """One whole multipart message, or None if nothing is waiting.

    Reads frame by frame, checking ``Frame.more``, so every frame of the message and
    nothing of the next is read; a message with too many frames is drained and comes back
    as ``limit + 1`` frames.
    """
    try:
        first = _RECV(sock, NOBLOCK, False)
    except zmq.Again:
        return None
    if not first.more:
        return [first]
    frame = _RECV(sock, 0, False)
    frames = [first, frame]
    while frame.more:
        frame = _RECV(sock, 0, False)
        if len(frames) <= limit:
            frames.append(frame)
    return frames
