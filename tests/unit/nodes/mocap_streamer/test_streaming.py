"""Streaming core: playback timing, pose validation, live resampling, BVH stream, TCP client."""

from __future__ import annotations

import dataclasses
import socket
import time

import numpy as np
import pytest

from nodes.mocap_streamer import MocapFormatError, resample
from nodes.mocap_streamer.bvh import read_bvh
from nodes.mocap_streamer.streaming import (
    BvhStream,
    ClipPlayer,
    StreamFrame,
    StreamResampler,
    StreamSkeleton,
    TcpClient,
    validate_pose,
)


@pytest.fixture
def clip(synthetic):
    return read_bvh(synthetic.bvh_text(synthetic.bvh_values(10)), path="clip.bvh")


def test_player_real_time_and_speed(clip):
    player = ClipPlayer(clip, speed=1.0)
    assert [p.frame for p in player.take(0.0, limit=100)] == [0]
    assert [p.frame for p in player.take(0.05, limit=100)] == [1]        # 30 Hz
    assert [p.frame for p in player.take(0.2, limit=3)] == [2, 3, 4]     # limited burst
    assert [p.frame for p in player.take(0.2, limit=100)] == [5, 6]
    assert not player.finished
    assert [p.frame for p in player.take(10.0, limit=100)] == [7, 8, 9]
    assert player.finished and player.take(20.0, limit=100) == []
    fast = ClipPlayer(clip, speed=2.0)
    assert len(fast.take(0.1, limit=100)) == 7                         # 0.1 s at 60 Hz
    pose = fast.pose(4)
    assert pose.time_ns == round(4e9 / 30)
    np.testing.assert_array_equal(pose.rotations, clip.rotations[4])
    assert pose.skeleton == clip.skeleton.fingerprint()


def test_player_as_fast_as_possible_and_loop(clip):
    player = ClipPlayer(clip, speed=0.0, loop=True, first_frame=100, first_time_s=2.0)
    poses = player.take(0.0, limit=25)
    assert [p.frame for p in poses] == [100 + k % 10 for k in range(25)]
    assert poses[12].time_ns == round((2.0 + 2 / 30) * 1e9)
    assert not player.finished
    with pytest.raises(ValueError, match="`speed` must be >= 0"):
        ClipPlayer(clip, speed=-1.0)


def test_validate_pose(clip):
    pose = clip.pose(3)
    scaled = dataclasses.replace(pose, rotations=pose.rotations * 1.0005)
    checked = validate_pose(scaled, clip.skeleton)
    np.testing.assert_allclose(np.linalg.norm(checked.rotations, axis=1), 1.0)
    bad = [
        (dataclasses.replace(pose, skeleton="0123"), "`skeleton` is '0123'"),
        (dataclasses.replace(pose, rotations=pose.rotations[:5]), "`rotations` must have shape"),
        (dataclasses.replace(pose, root_position=np.array([0.0, np.nan, 0.0])),
         "`root_position` holds non-finite"),
        (dataclasses.replace(pose, rotations=pose.rotations * 2), "has norm 2.000000, not 1"),
        (dataclasses.replace(pose, frame=-1), "`frame` and `time_ns` must be >= 0"),
    ]
    for message, reason in bad:
        with pytest.raises(ValueError, match=reason.replace("(", r"\(").replace(")", r"\)")):
            validate_pose(message, clip.skeleton)


@pytest.mark.parametrize("rate", [12.0, 30.0, 50.0, 75.0])
def test_stream_resampler_equals_offline_resample(clip, rate):
    resampler = StreamResampler(clip.rate_hz, rate)
    out = []
    for k in range(clip.frames):
        out += resampler.push(k, clip.root_positions[k], clip.rotations[k])
    offline = resample(clip, rate)
    assert [frame for frame, _, _ in out] == list(range(offline.frames))
    np.testing.assert_allclose(np.array([r for _, r, _ in out]), offline.root_positions, atol=1e-12)
    np.testing.assert_allclose(np.array([q for _, _, q in out]), offline.rotations, atol=1e-12)


def _events(stream: BvhStream, text: str, chunk: int) -> list:
    data = text.encode()
    events = []
    for start in range(0, len(data), chunk):
        events += stream.feed(data[start:start + chunk])
    return events


@pytest.mark.parametrize("chunk", [1, 7, 4096])
def test_bvh_stream_matches_the_file_reader(synthetic, clip, chunk):
    text = synthetic.bvh_text(synthetic.bvh_values(10)).replace("Frames: 10\n", "")
    stream = BvhStream(name="tcp://mocap:7001")
    events = _events(stream, "garbage before\n" + text, chunk)
    assert isinstance(events[0], MocapFormatError)
    assert "skipped 1 lines before the HIERARCHY" in str(events[0])
    skeleton = events[1]
    assert isinstance(skeleton, StreamSkeleton)
    assert skeleton.rate_hz == 30.0 and skeleton.frame_time_given
    assert skeleton.decoder.skeleton.fingerprint() == clip.skeleton.fingerprint()
    frames = events[2:]
    assert [f.index for f in frames] == list(range(10))
    np.testing.assert_allclose(np.array([f.rotations for f in frames]), clip.rotations, atol=1e-12)
    np.testing.assert_allclose(
        np.array([f.root_position for f in frames]), clip.root_positions, atol=1e-12
    )


def test_bvh_stream_survives_bad_lines_and_restarts(synthetic):
    values = synthetic.bvh_values(4)
    text = synthetic.bvh_text(values)
    lines = text.split("\n")
    header = synthetic.bvh_hierarchy.count("\n") + 3
    lines.insert(header + 2, "1 2 3")
    lines.insert(header + 3, " ".join(["x"] * synthetic.bvh_channels))
    stream = BvhStream(name="tcp://mocap:7001")
    events = stream.feed(("\n".join(lines) + text).encode())
    errors = [e for e in events if isinstance(e, MocapFormatError)]
    assert [e.line for e in errors] == [header + 3, header + 4]
    assert f"expected {synthetic.bvh_channels} values" in errors[0].reason
    assert "numbers only" in errors[1].reason
    skeletons = [e for e in events if isinstance(e, StreamSkeleton)]
    assert len(skeletons) == 2                       # the HIERARCHY came twice
    indices = [e.index for e in events if isinstance(e, StreamFrame)]
    assert indices == [0, 1, 2, 3, 0, 1, 2, 3]


def test_bvh_stream_without_frame_time_uses_the_fallback_rate(synthetic):
    text = synthetic.bvh_hierarchy + "MOTION\n" + "\n".join(
        " ".join(str(v) for v in row) for row in synthetic.bvh_values(2)
    ) + "\n"
    events = BvhStream(name="s", fallback_rate_hz=120.0).feed(text.encode())
    assert isinstance(events[0], StreamSkeleton)
    assert events[0].rate_hz == 120.0 and not events[0].frame_time_given
    assert [e.index for e in events[1:]] == [0, 1]


def test_bvh_stream_reports_a_bad_hierarchy(synthetic):
    text = synthetic.bvh_text(synthetic.bvh_values(2)).replace("OFFSET 0 10 0", "OFFSET 0 x 0")
    events = BvhStream(name="tcp://h:1").feed(text.encode())
    assert len(events) == 1 and isinstance(events[0], MocapFormatError)
    assert events[0].line == 8 and "expected the OFFSET of Spine" in events[0].reason


def _poll_until(client: TcpClient, wanted: str, timeout_s: float = 5.0) -> bytes:
    data = b""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        chunk, events = client.poll(0.05)
        data += chunk
        if wanted in events:
            return data
    raise AssertionError(f"no {wanted!r} event within {timeout_s} s")


def test_tcp_client_connects_receives_and_reconnects():
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    server.settimeout(5.0)
    client = TcpClient("127.0.0.1", server.getsockname()[1], reconnect_s=0.05)
    try:
        _poll_until(client, "connected")
        peer, _ = server.accept()
        peer.sendall(b"HIERARCHY\nROOT x\n")
        peer.close()
        data = _poll_until(client, "disconnected")
        assert data == b"HIERARCHY\nROOT x\n"
        assert not client.connected
        _poll_until(client, "connected")
        peer, _ = server.accept()
        peer.close()
    finally:
        client.close()
        server.close()


def test_tcp_client_retries_a_refused_port():
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    client = TcpClient("127.0.0.1", port, reconnect_s=0.05)
    try:
        _poll_until(client, "failed")
        assert not client.connected
    finally:
        client.close()
    with pytest.raises(ValueError, match=r"`port` must be in 1\.\.65535"):
        TcpClient("127.0.0.1", 0)
