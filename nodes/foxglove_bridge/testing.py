"""Test helpers for the viewer: a plain Foxglove WebSocket client and protobuf decoding
from a channel's advertised schema (needs the test extra: ``websockets``, ``protobuf``).

The client speaks the SDK's subprotocol (``foxglove.sdk.v1``): JSON text frames for
``serverInfo``/``advertise``/``subscribe``, binary ``messageData`` frames (opcode 1, u32
subscription id, u64 log time, payload), and never waits without a timeout.
"""

from __future__ import annotations

import base64
import json
import struct
import time
from dataclasses import dataclass
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from websockets.sync.client import ClientConnection, connect

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01


def protobuf_class(schema_name: str, schema: bytes) -> type[Any]:
    """The protobuf message class ``schema_name`` of a serialised FileDescriptorSet."""
    files = descriptor_pb2.FileDescriptorSet.FromString(schema)
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


@dataclass(frozen=True, slots=True)
class Received:
    topic: str
    log_time_ns: int
    message: Any        # a protobuf message, or the dict of a JSON message


class FoxgloveClient:
    """Connects, lists advertised channels, subscribes and decodes what arrives."""

    def __init__(self, url: str, *, timeout_s: float = 10.0) -> None:
        self.connection: ClientConnection = connect(
            url, subprotocols=[SUBPROTOCOL], open_timeout=timeout_s, max_size=64 * 2**20)
        self.channels: dict[int, dict[str, Any]] = {}
        self._subscriptions: dict[int, dict[str, Any]] = {}
        self._classes: dict[int, type[Any]] = {}

    def close(self) -> None:
        self.connection.close()

    def __enter__(self) -> FoxgloveClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _handle_text(self, text: str) -> None:
        op = json.loads(text)
        if op.get("op") == "advertise":
            for channel in op["channels"]:
                self.channels[channel["id"]] = channel
        elif op.get("op") == "unadvertise":
            for channel_id in op["channelIds"]:
                self.channels.pop(channel_id, None)

    def wait_for_topics(self, topics: set[str], timeout_s: float = 10.0) -> dict[str, int]:
        """Topic -> channel id once every topic of ``topics`` is advertised; TimeoutError
        naming the missing ones after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            have = {c["topic"]: cid for cid, c in self.channels.items()}
            if topics <= have.keys():
                return {t: have[t] for t in topics}
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"not advertised within {timeout_s} s: "
                                   f"{sorted(topics - have.keys())}")
            frame = self.connection.recv(timeout=left)
            if isinstance(frame, str):
                self._handle_text(frame)

    def subscribe(self, channel_ids: list[int]) -> None:
        subscriptions = []
        for channel_id in channel_ids:
            sub_id = len(self._subscriptions) + 1
            channel = self.channels[channel_id]
            self._subscriptions[sub_id] = channel
            if channel["encoding"] == "protobuf":
                self._classes[sub_id] = protobuf_class(
                    channel["schemaName"], base64.b64decode(channel["schema"]))
            subscriptions.append({"id": sub_id, "channelId": channel_id})
        self.connection.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))

    def receive(self, timeout_s: float) -> Received | None:
        """The next decoded message (None after ``timeout_s`` without one)."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                frame = self.connection.recv(timeout=left)
            except TimeoutError:
                return None
            if isinstance(frame, str):
                self._handle_text(frame)
                continue
            if not frame or frame[0] != MESSAGE_DATA:
                continue
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            payload = bytes(frame[13:])
            channel = self._subscriptions[sub_id]
            decoder = self._classes.get(sub_id)
            message = decoder.FromString(payload) if decoder else json.loads(payload)
            return Received(channel["topic"], log_time, message)
        return None
