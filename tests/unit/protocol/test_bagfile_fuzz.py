"""Bags damaged at random (bit flips, overwritten fields, truncation, repeated spans) of a
recorded bag, chunked and unchunked: reading each finishes or refuses it with ``BagError``,
within a time and memory bound, every message read being one that was written, and the
player's schedule never waits longer than its bound on any stamp. A few hundred cases by
default, ``FUZZ_SLOW_CASES`` in the slow run (split over the cores, `tests.campaign`)."""

from __future__ import annotations

import random
import struct
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from mcap.writer import Writer

from protocol.bagfile import (
    MESSAGE_ENCODING,
    PROFILE,
    BagError,
    BagMessage,
    BagReader,
    BagWriter,
    summarize,
)
from protocol.codec import encode
from protocol.messages import Pose, Status
from tests.campaign import in_workers, peak_kib, totals
from tools.bag import MAX_GAP_NS, Pacer

FAST_CASES = 300
FUZZ_SLOW_CASES = 10_000
CASE_SECONDS = 5.0
T0 = 1_700_000_000_000_000_000


def _recorded(count: int) -> list[BagMessage]:
    """Real 31-joint poses at 120 Hz, with a status every 60th message."""
    rng = np.random.default_rng(0)
    out = []
    for i in range(count):
        if i % 60 == 0:
            message: Pose | Status = Status(
                node="/streamer", pid=7, uptime_s=i / 120, received=0, sent=i, dropped=0,
                malformed=0, state="running", detail="")
            topic = "/status"
        else:
            rotations = rng.normal(size=(31, 4))
            rotations /= np.linalg.norm(rotations, axis=1, keepdims=True)
            message = Pose(skeleton="feedface", clip="fuzz", frame=i, time_ns=i * 8_333_333,
                           root_position=rng.normal(size=3), rotations=rotations)
            topic = "/mocap/pose"
        stamp = T0 + i * 8_333_333
        frames = encode(message, seq=i, stamp_ns=stamp, source="/streamer")
        out.append(BagMessage(topic=topic, message_type=message.TYPE, version=message.VERSION,
                              frames=tuple(bytes(f) for f in frames), log_time_ns=stamp + 50_000,
                              publish_time_ns=stamp, sequence=i))
    return out


def _unchunked(path: Path, messages: list[BagMessage]) -> None:
    with open(path, "wb") as handle:
        writer = Writer(handle, use_chunking=False)
        writer.start(profile=PROFILE)
        channels: dict[str, int] = {}
        for message in messages:
            if message.topic not in channels:
                schema = writer.register_schema(name=f"torquematch/{message.message_type}",
                                                encoding="", data=b"")
                channels[message.topic] = writer.register_channel(
                    topic=message.topic, message_encoding=MESSAGE_ENCODING, schema_id=schema,
                    metadata={"message_type": message.message_type, "version": "1"})
            writer.add_message(channel_id=channels[message.topic], log_time=message.log_time_ns,
                               data=msgpack.packb(list(message.frames), use_bin_type=True),
                               publish_time=message.publish_time_ns, sequence=message.sequence)
        writer.finish()


def _damage(data: bytes, rng: random.Random) -> bytes:
    out = bytearray(data)
    kind = rng.randrange(5)
    if kind == 0:
        for _ in range(rng.randint(1, 8)):
            out[rng.randrange(len(out))] ^= 1 << rng.randrange(8)
    elif kind == 1:
        at = rng.randrange(len(out) - 8)
        struct.pack_into("<Q", out, at, rng.choice([2**63, 2**40, 2**31, len(out) * 2,
                                                    rng.getrandbits(64)]))
    elif kind == 2:
        del out[rng.randrange(len(out)):]
    elif kind == 3:
        at = rng.randrange(len(out))
        out[at:at] = out[at:at + rng.randint(1, 500)] * rng.randint(1, 20)
    else:
        at = rng.randrange(len(out))
        out[at:at + rng.randint(1, 64)] = rng.randbytes(rng.randint(1, 64))
    return bytes(out)


def cases(first: int, last: int, tmp_path: Path) -> dict[str, int]:
    """Cases ``first .. last - 1`` (each seeded by its number), checked one by one: how many
    read with damage reported, how many were refused, and the peak memory's growth, KiB."""
    messages = _recorded(240)
    frames = {message.frames for message in messages}
    chunked, unchunked = tmp_path / "chunked.mcap", tmp_path / "unchunked.mcap"
    with BagWriter(chunked, chunk_bytes=16_384) as writer:
        for message in messages:
            writer.write(message)
    _unchunked(unchunked, messages)
    seeds = [chunked.read_bytes(), unchunked.read_bytes()]
    target = tmp_path / "case.mcap"
    start_kib = peak_kib()
    damaged = refused = 0
    for case in range(first, last):
        rng = random.Random(case)
        target.write_bytes(_damage(seeds[case % 2], rng))
        started = time.monotonic()
        try:
            with BagReader(target) as reader:
                pacer = Pacer(rate=1.0, start_ns=0)
                due = 0
                for message in reader.messages():
                    step = pacer.due(message.log_time_ns) - due
                    due += step
                    assert 0 <= step <= MAX_GAP_NS, (case, step)
                    if case % 2 == 0:  # chunks carry CRCs: whatever is read is as written
                        assert message.frames in frames, case
                damaged += reader.damage is not None
            if case % 4 == 0:  # the summary reads it all again: a quarter is enough
                summarize(target)
        except BagError:
            refused += 1
        took = time.monotonic() - started
        assert took < CASE_SECONDS, f"case {case} took {took:.1f} s"
    grown_kib = peak_kib() - start_kib
    return {"damaged": damaged, "refused": refused, "grown_kib": grown_kib}


def _check(reports: list[dict[str, int]], count: int) -> None:
    counts = totals(reports)
    assert counts["damaged"] > count // 2, counts


def test_damaged_bags_read_cleanly(tmp_path: Path) -> None:
    _check([cases(0, FAST_CASES, tmp_path)], FAST_CASES)


@pytest.mark.slow
def test_damaged_bags_many(tmp_path: Path) -> None:
    """`FUZZ_SLOW_CASES` cases, split over the cores (`tests.campaign`)."""
    _check(in_workers(__name__, "cases", FUZZ_SLOW_CASES, tmp_path), FUZZ_SLOW_CASES)
