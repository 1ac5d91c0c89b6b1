"""The streamer node on the fake bus: file, bag, topic and tcp-bvh sources, timing, config,
limits on what a topic source accepts."""

from __future__ import annotations

import dataclasses
import socket
import time

import numpy as np
import pytest

from nodes.mocap_streamer import load_clip, resample
from nodes.mocap_streamer.limits import MAX_DEPTH
from nodes.mocap_streamer.node import KNOWN_SKELETONS, MocapStreamerNode, StreamerConfig
from nodes.mocap_streamer.sources import (
    SOURCES,
    BagSource,
    FileSource,
    TcpBvhSource,
    TopicSource,
)
from protocol.bagfile import BagMessage, BagWriter
from protocol.codec import encode
from protocol.messages import Pose, Skeleton, Status
from protocol.params import ConfigError, build_config
from protocol.testing import FakeBus


@pytest.fixture
def clip_path(synthetic):
    return synthetic.write("walk.bvh", synthetic.bvh_text(synthetic.bvh_values(40)))


def make_node(**params) -> tuple[MocapStreamerNode, FakeBus]:
    bus = FakeBus()
    node = MocapStreamerNode(build_config(StreamerConfig, params), port=bus)
    node.start()
    return node, bus


def poses(bus: FakeBus) -> list[Pose]:
    return [m for m in bus.messages("/mocap/pose") if isinstance(m, Pose)]


def test_file_as_fast_as_possible_matches_the_clip(clip_path):
    node, bus = make_node(source="file", clip=str(clip_path), speed="0", exit_at_end="true")
    node.run()
    clip = load_clip(clip_path)
    published = poses(bus)
    assert [p.frame for p in published] == list(range(40))
    np.testing.assert_array_equal(np.array([p.rotations for p in published]), clip.rotations)
    np.testing.assert_array_equal(
        np.array([p.root_position for p in published]), clip.root_positions
    )
    assert published[3].time_ns == round(3e9 / 30)
    assert all(p.skeleton == clip.skeleton.fingerprint() for p in published)
    skeleton = bus.messages("/mocap/skeleton")[0]
    assert isinstance(skeleton, Skeleton) and skeleton.fingerprint() == clip.skeleton.fingerprint()
    assert node.counters.sent == 41


def test_real_time_pacing_and_skeleton_every_second(clip_path):
    node, bus = make_node(source="file", clip=str(clip_path))
    node.step()
    assert len(poses(bus)) == 1
    bus.advance(0.5)
    node.step()
    assert len(poses(bus)) == 16                      # frames 0..15 by 0.5 s at 30 Hz
    deadline = node.started_ns + 3_100_000_000
    assert node.spin_until(deadline)
    assert len(bus.messages("/mocap/skeleton")) == 1 + 3
    assert any(isinstance(m, Status) for m in bus.messages("/status"))


def test_speed_factor(clip_path):
    node, bus = make_node(source="file", clip=str(clip_path), speed="2.0")
    bus.advance(0.25)
    node.step()
    assert len(poses(bus)) == 16                      # 0.25 s at twice 30 Hz


def test_rate_start_end_and_loop(synthetic):
    path = synthetic.write("fast.bvh", synthetic.bvh_text(synthetic.bvh_values(41),
                                                           frame_time="0.00833333"))
    node, bus = make_node(source="file", clip=str(path), rate="30", start_frame="8",
                          end_frame="33", loop="true", speed="0")
    node.step()
    published = poses(bus)
    expected = resample(load_clip(path).slice(8, 33), 30.0)
    assert expected.frames == 7
    assert [p.frame for p in published[:9]] == [2, 3, 4, 5, 6, 7, 8, 2, 3]
    assert published[0].time_ns == round(8e9 / 120)
    np.testing.assert_array_equal(published[8].rotations, expected.rotations[1])
    assert len(published) == 256 and not node.finished


def _write_bag(path, skeleton: Skeleton, messages: list[tuple[str, object, int]]) -> None:
    with BagWriter(path) as writer:
        for seq, (topic, message, log_ns) in enumerate(messages):
            frames = encode(message, seq=seq, stamp_ns=log_ns, source="/recorder")
            writer.write(BagMessage(
                topic=topic, message_type=type(message).__name__, version=message.VERSION,
                frames=tuple(bytes(f) for f in frames), log_time_ns=log_ns,
                publish_time_ns=log_ns, sequence=seq,
            ))


def test_bag_replays_recorded_timing(clip_path, tmp_path):
    clip = load_clip(clip_path)
    early = clip.pose(0)
    recorded = [("/mocap/pose", early, 10_000_000_000)]
    recorded.append(("/mocap/skeleton", clip.skeleton, 10_000_000_000))
    recorded += [("/mocap/pose", clip.pose(k), 10_000_000_000 + k * 100_000_000)
                 for k in range(1, 6)]
    recorded.append(("/other", Status(node="/x", pid=1, uptime_s=0.0, received=0, sent=0,
                                      dropped=0, malformed=0, state="running", detail=""),
                     10_200_000_000))
    bag = tmp_path / "take.mcap"
    _write_bag(bag, clip.skeleton, recorded)
    node, bus = make_node(source="bag", bag=str(bag))
    node.step()
    assert node.counters.malformed == 1                      # the pose before its skeleton
    assert len(bus.messages("/mocap/skeleton")) == 1
    assert poses(bus) == []
    bus.advance(0.25)
    node.step()
    assert [p.frame for p in poses(bus)] == [1, 2]           # recorded 0.1 s apart
    bus.advance(1.0)
    node.step()
    assert [p.frame for p in poses(bus)] == [1, 2, 3, 4, 5]
    np.testing.assert_array_equal(poses(bus)[2].rotations, clip.rotations[3])
    assert node.finished


def test_bag_without_poses_fails_setup(clip_path, tmp_path):
    clip = load_clip(clip_path)
    bag = tmp_path / "empty.mcap"
    _write_bag(bag, clip.skeleton, [("/mocap/skeleton", clip.skeleton, 1)])
    node = MocapStreamerNode(StreamerConfig(source="bag", bag=str(bag)), port=FakeBus())
    with pytest.raises(ValueError, match="holds no poses on /mocap/pose"):
        node.start()


def test_topic_source_validates_and_republishes(clip_path):
    clip = load_clip(clip_path)
    node, bus = make_node(source="topic")
    bus.inject("/mocap/input/pose", clip.pose(0))                  # skeleton not known yet
    bus.inject("/mocap/input/skeleton", clip.skeleton)
    good = clip.pose(1)
    bus.inject("/mocap/input/pose", dataclasses.replace(good, rotations=good.rotations * 1.0002))
    bus.inject("/mocap/input/pose", dataclasses.replace(good, rotations=good.rotations * 3))
    bus.inject("/mocap/input/skeleton", good)                      # wrong type
    node.spin_once(0.0)
    published = poses(bus)
    assert len(published) == 1
    np.testing.assert_allclose(published[0].rotations, clip.rotations[1], atol=1e-12)
    assert (node.counters.malformed, node.counters.rejected) == (1, 2)
    assert node.counters.errors == 0
    assert "expected Skeleton, got Pose" in node.detail
    assert len(bus.messages("/mocap/skeleton")) == 1


def test_topic_source_refuses_a_loop():
    node = MocapStreamerNode(
        StreamerConfig(source="topic", input_pose_topic="/mocap/pose"), port=FakeBus()
    )
    with pytest.raises(ValueError, match="also an output topic"):
        node.start()


@pytest.mark.parametrize(
    ("params", "match"),
    [
        ({"source": "camera"}, "`source` must be one of file, bag, tcp-bvh, topic"),
        ({"source": "file"}, "`clip` must name"),
        ({"source": "bag"}, "`bag` must name"),
        ({"source": "topic", "speed": "-1"}, "`speed` must be >= 0"),
        ({"source": "topic", "rate": "nan"}, "`rate` must be >= 0"),
        ({"source": "topic", "end_frame": "0"}, "`end_frame` must be -1 or > start_frame"),
        ({"source": "topic", "units": "furlong"}, "`units` must be one of"),
        ({"source": "topic", "joint_map": "lwrist"}, "must be semantic=joint"),
        ({"source": "topic", "port": "70000"}, "`port` must be in 1..65535"),
        ({"source": "topic", "loop": "maybe"}, "expects a bool"),
    ],
)
def test_config_errors(params, match):
    with pytest.raises(ConfigError, match=match.replace(".", r"\.").replace("(", r"\(")):
        build_config(StreamerConfig, params)


def test_config_joint_map_and_units():
    config = build_config(
        StreamerConfig, {"source": "topic", "joint_map": "lwrist=Paw_L, head: Skull",
                         "units": "0.01"}
    )
    assert config.joint_overrides == {"lwrist": "Paw_L", "head": "Skull"}
    assert config.units_option == "0.01"


def test_tcp_source_publishes_a_broadcast(synthetic):
    values = synthetic.bvh_values(6)
    text = synthetic.bvh_text(values)
    server = socket.socket()
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    server.settimeout(5.0)
    port = server.getsockname()[1]
    node, bus = make_node(source="tcp-bvh", port=str(port), rate="60", reconnect_s="0.05")
    try:
        deadline = time.monotonic() + 5.0
        while not node.source.client.connected and time.monotonic() < deadline:
            node.step()
        peer, _ = server.accept()
        peer.sendall(text.encode())
        peer.close()
        deadline = time.monotonic() + 5.0
        while len(poses(bus)) < 11 and time.monotonic() < deadline:
            node.step()
    finally:
        node.shutdown()
        server.close()
    published = poses(bus)
    expected = resample(load_clip(synthetic.write("same.bvh", text)), 60.0)
    assert [p.frame for p in published] == list(range(expected.frames))
    np.testing.assert_allclose(np.array([p.rotations for p in published]), expected.rotations,
                               atol=1e-12)
    assert published[0].clip == f"tcp://127.0.0.1:{port}"
    assert published[2].time_ns == round(2e9 / 60)


def _status(node: str, state: str) -> Status:
    return Status(node=node, pid=1, uptime_s=0.1, received=0, sent=0, dropped=0, malformed=0,
                  state=state, detail="")


def test_wait_for_holds_playback_until_the_node_runs(clip_path):
    node, bus = make_node(source="file", clip=str(clip_path), speed="0", exit_at_end="true",
                          wait_for="estimator, /recorder", wait_timeout_s="30")
    begin = bus.now_ns()
    bus.inject("/status", _status("/estimator", "starting"))
    bus.inject("/status", _status("/estimator", "running"))
    bus.inject("/status", _status("/recorder", "running"))
    node.run()
    assert node.waiting == set()
    assert len(poses(bus)) == 40
    assert node.started_ns - begin < 1_000_000_000          # released well before the timeout
    first_pose = next(i for i, r in enumerate(bus.published) if r.topic == "/mocap/pose")
    assert bus.published[first_pose - 1].topic == "/mocap/skeleton"   # re-sent just before


def test_wait_for_gives_up_after_the_timeout(clip_path, caplog):
    node, bus = make_node(source="file", clip=str(clip_path), speed="0", exit_at_end="true",
                          wait_for="/estimator", wait_timeout_s="2")
    begin = bus.now_ns()
    bus.inject("/status", _status("/estimator", "starting"))
    bus.inject("/status", _status("/other", "running"))
    node.run()
    assert node.waiting == {"/estimator"}
    assert node.started_ns - begin >= 2_000_000_000
    assert len(poses(bus)) == 40
    assert "/estimator did not report running within 2 s" in caplog.text


def test_each_source_is_a_class_behind_one_interface(clip_path, tmp_path):
    clip = load_clip(clip_path)
    bag = tmp_path / "take.mcap"
    _write_bag(bag, clip.skeleton, [("/mocap/skeleton", clip.skeleton, 1),
                                    ("/mocap/pose", clip.pose(0), 2)])
    for params, kind, paced in [
        ({"source": "file", "clip": str(clip_path)}, FileSource, True),
        ({"source": "bag", "bag": str(bag)}, BagSource, True),
        ({"source": "tcp-bvh", "port": "9"}, TcpBvhSource, False),
        ({"source": "topic"}, TopicSource, False),
    ]:
        node, _ = make_node(**params)
        assert SOURCES[params["source"]] is kind and isinstance(node.source, kind)
        assert node.source.paced is paced
        node.shutdown()


def _chain_skeleton(joints: int) -> Skeleton:
    rest = np.zeros((joints, 4))
    rest[:, 0] = 1.0
    return Skeleton(
        name="chain", joint_names=tuple(f"j{k}" for k in range(joints)),
        parents=np.arange(-1, joints - 1, dtype=np.int32), offsets=np.ones((joints, 3)),
        rest_rotations=rest, semantic=np.zeros(10, dtype=np.int32),
    )


def test_topic_source_refuses_skeletons_beyond_the_limits():
    node, bus = make_node(source="topic")
    bus.inject("/mocap/input/skeleton", _chain_skeleton(MAX_DEPTH + 1))
    bus.inject("/mocap/input/skeleton", _chain_skeleton(MAX_DEPTH))
    node.spin_once(0.0)
    assert node.counters.rejected == 1
    assert f"is {MAX_DEPTH + 1} joints from the root, at most {MAX_DEPTH} are allowed" in (
        node.detail
    )
    assert [len(m.joint_names) for m in bus.messages("/mocap/skeleton")] == [MAX_DEPTH]


def test_known_skeletons_are_bounded():
    node, bus = make_node(source="topic")
    for joints in range(2, KNOWN_SKELETONS + 12):
        bus.inject("/mocap/input/skeleton", _chain_skeleton(joints))
    node.spin_once(0.0)
    assert len(bus.messages("/mocap/skeleton")) == KNOWN_SKELETONS + 10
    assert len(node.known) == KNOWN_SKELETONS
    newest = _chain_skeleton(KNOWN_SKELETONS + 11).fingerprint()
    assert list(node.known)[-1] == newest


@pytest.mark.parametrize("rate", ["0.5", "20000"])
def test_config_rate_range(rate):
    with pytest.raises(ConfigError, match=r"`rate` must be 0 or from 1 to 10000 Hz"):
        build_config(StreamerConfig, {"source": "topic", "rate": rate})
