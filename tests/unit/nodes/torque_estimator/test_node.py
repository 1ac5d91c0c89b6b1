"""The torque estimator node on a FakeBus: the same features as the offline pipeline,
restarts at gaps, skipped input, rebuilds, parameters."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from nodes.mocap_streamer import load_clip
from nodes.torque_estimator import BodyConfig, EstimatorConfig, build_body, estimate
from nodes.torque_estimator.node import TorqueEstimatorConfig, TorqueEstimatorNode
from protocol.messages import Features, Pose, Skeleton
from protocol.params import ConfigError, build_config
from protocol.testing import FakeBus

from .conftest import chain_under, make_motion, make_skeleton

FIELDS = ("com", "torques", "positions", "rotations", "contact_force", "residual")


def start(config: TorqueEstimatorConfig | None = None) -> tuple[FakeBus, TorqueEstimatorNode]:
    bus = FakeBus()
    node = TorqueEstimatorNode(config, port=bus)
    node.start()
    return bus, node


def pose(skeleton: Skeleton, root, rotations, frame: int, rate_hz: float = 120.0,
         clip: str = "clip") -> Pose:
    return Pose(skeleton=skeleton.fingerprint(), clip=clip, frame=frame,
                time_ns=round(frame * 1e9 / rate_hz), root_position=np.asarray(root[frame]),
                rotations=np.asarray(rotations[frame]))


def features(bus: FakeBus) -> list[Features]:
    return [m for m in bus.messages("/features") if isinstance(m, Features)]


def assert_matches(messages: list[Features], track, rtol: float = 1e-6) -> None:
    """The node's messages are the offline output frames (all but the last, which the node
    publishes only when a later pose or a flush completes it)."""
    assert len(messages) >= len(track.frame) - 1 > 0
    for i, message in enumerate(messages):
        assert message.frame == track.frame[i]
        assert message.time_ns == track.time_ns[i]
        for name in FIELDS:
            offline = getattr(track.features, name)[i]
            scale = max(float(np.abs(getattr(track.features, name)).max()), 1e-12)
            np.testing.assert_allclose(getattr(message, name), offline, rtol=0,
                                       atol=rtol * scale, err_msg=name)


def test_node_matches_the_offline_causal_pipeline_on_a_real_clip(data_dir) -> None:
    motion = load_clip(data_dir / "cmu_asfamc/02/02_01.amc")
    bus, node = start()
    bus.inject("/mocap/skeleton", motion.skeleton)
    for k in range(motion.frames):
        bus.inject("/mocap/pose", motion.pose(k))
        node.spin_once(0.0)
    body = build_body(motion.skeleton, BodyConfig())
    track = estimate(body, motion.root_positions, motion.rotations, motion.rate_hz,
                     config=EstimatorConfig(causal=True))
    messages = features(bus)
    assert len(messages) == len(track.frame)
    assert_matches(messages, track, 1e-6)
    assert all(m.clip == motion.name and m.skeleton == motion.skeleton.fingerprint()
               for m in messages)


@pytest.fixture(scope="module")
def humanoid_motion(humanoid):
    return make_motion(humanoid, frames=120)


def run(skeleton, root, rotations, frames, *, config=None, seq_of=None):
    bus, node = start(config)
    bus.inject("/mocap/skeleton", skeleton)
    for k in frames:
        seq = None if seq_of is None else seq_of(k)
        bus.inject("/mocap/pose", pose(skeleton, root, rotations, k), seq=seq)
        node.spin_once(0.0)
    return bus, node


def test_a_dropped_pose_restarts_like_a_skipped_frame(humanoid, humanoid_motion) -> None:
    root, rotations = humanoid_motion
    frames = [k for k in range(120) if k != 60]
    bus, node = run(humanoid, root, rotations, frames, seq_of=lambda k: k)
    assert node.restarts == 1
    assert node.counters.dropped == 1
    broken = rotations.copy()
    broken[60] = np.nan
    track = estimate(build_body(humanoid, BodyConfig()), root, broken, 120.0,
                     config=EstimatorConfig(causal=True))
    assert_matches(features(bus), track)


def test_non_finite_poses_are_counted_and_never_published(humanoid, humanoid_motion) -> None:
    root, rotations = humanoid_motion
    broken = rotations.copy()
    broken[30:33] = np.nan
    bus, node = run(humanoid, root, broken, range(120))
    assert node.skipped_invalid == 3
    assert "3 non-finite poses" in node.detail
    for message in features(bus):
        for name in FIELDS:
            assert np.isfinite(getattr(message, name)).all()


def test_poses_before_their_skeleton_are_skipped(humanoid, humanoid_motion) -> None:
    root, rotations = humanoid_motion
    bus, node = start()
    for k in range(5):
        bus.inject("/mocap/pose", pose(humanoid, root, rotations, k))
    node.spin_once(0.0)
    assert node.skipped_unknown == 5 and features(bus) == []
    bus.inject("/mocap/skeleton", humanoid)
    for k in range(5, 40):
        bus.inject("/mocap/pose", pose(humanoid, root, rotations, k))
    node.spin_once(0.0)
    assert len(features(bus)) == 8


def test_a_new_skeleton_rebuilds_the_body(humanoid, humanoid_motion) -> None:
    root, rotations = humanoid_motion
    bus, node = run(humanoid, root, rotations, range(20))
    first = node.body
    bus.inject("/mocap/skeleton", humanoid)
    node.spin_once(0.0)
    assert node.body is first
    bigger = dataclasses.replace(make_skeleton(), offsets=make_skeleton().offsets * 1.1,
                                 name="bigger")
    bus.inject("/mocap/skeleton", bigger)
    node.spin_once(0.0)
    assert node.body is not first and node.fingerprint == bigger.fingerprint()
    published = len(features(bus))
    for k in range(20, 60):
        bus.inject("/mocap/pose", pose(bigger, root, rotations, k))
    node.spin_once(0.0)
    assert len(features(bus)) > published
    assert features(bus)[-1].skeleton == bigger.fingerprint()


def test_a_pose_of_the_wrong_shape_is_rejected(humanoid, humanoid_motion) -> None:
    root, rotations = humanoid_motion
    bus, node = run(humanoid, root, rotations, range(3))
    bad = dataclasses.replace(pose(humanoid, root, rotations, 3), rotations=np.ones((5, 4)))
    bus.inject("/mocap/pose", bad)
    node.spin_once(0.0)
    assert (node.counters.rejected, node.counters.malformed, node.counters.errors) == (1, 0, 0)
    assert "the skeleton has 26 joints" in node.detail


def test_input_rate_is_measured_or_given(humanoid) -> None:
    root, rotations = make_motion(humanoid, frames=50, rate_hz=100.0)
    bus, node = start()
    bus.inject("/mocap/skeleton", humanoid)
    for k in range(50):
        bus.inject("/mocap/pose", pose(humanoid, root, rotations, k, rate_hz=100.0))
    node.spin_once(0.0)
    assert node.stream is not None and node.stream.rate_hz == 100.0
    assert [m.frame for m in features(bus)] == list(range(15))
    bus, node = start(TorqueEstimatorConfig(input_rate_hz=50.0))
    bus.inject("/mocap/skeleton", humanoid)
    bus.inject("/mocap/pose", pose(humanoid, root, rotations, 0, rate_hz=50.0))
    node.spin_once(0.0)
    assert node.stream is not None and node.stream.rate_hz == 50.0


@pytest.mark.parametrize(("params", "message"), [
    ({"mass_kg": "-3"}, "`mass_kg` must be > 0, got -3.0"),
    ({"body": "robot"}, "`body` must be one of canonical, actor"),
    ({"output_rate_hz": "0"}, "`output_rate_hz` must be > 0"),
    ({"input_rate_hz": "-1"}, "`input_rate_hz` must be >= 0"),
    ({"cutoff_hz": "0"}, "`cutoff_hz` must be > 0"),
    ({"colour": "red"}, "unknown parameter 'colour'"),
])
def test_parameters(params: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        build_config(TorqueEstimatorConfig, params)


def test_parameters_from_text() -> None:
    config = build_config(TorqueEstimatorConfig, {"mass_kg": "80", "body": "actor",
                                                  "ground": "false"})
    assert config == TorqueEstimatorConfig(mass_kg=80.0, body="actor", ground=False)


def serving(bus: FakeBus, node: TorqueEstimatorNode, skeleton: Skeleton, root, rotations,
            frames: range) -> int:
    """Feed poses of ``skeleton``; the count of features this published."""
    before = len(features(bus))
    for k in frames:
        bus.inject("/mocap/pose", pose(skeleton, root, rotations, k))
    node.spin_once(0.0)
    return len(features(bus)) - before


@pytest.mark.parametrize(("extra", "at", "message"), [
    (1200, "pelvis", "1226 joints, a skeleton has 1 to 256"),     # issue 9, defect 3
    (200, "lwrist", "joint 83 ('link57') is 65 joints from the root, at most 64"),
    (10_000, "chest", "10026 joints, a skeleton has 1 to 256"),   # issue 9, defect 6
])
def test_a_skeleton_beyond_the_limits_is_refused_and_the_node_keeps_serving(
    humanoid, humanoid_motion, monkeypatch, extra: int, at: str, message: str,
) -> None:
    root, rotations = humanoid_motion
    bus, node = run(humanoid, root, rotations, range(30))
    body = node.body

    def no_mujoco(*args: object, **kwargs: object) -> None:
        raise AssertionError("build_body called for a skeleton beyond the limits")

    monkeypatch.setattr("nodes.torque_estimator.node.build_body", no_mujoco)
    big = chain_under(humanoid, humanoid.joint_names.index(at), extra)
    for _ in range(3):  # re-sent, as a streamer does, or a peer twice a second
        bus.inject("/mocap/skeleton", big)
        node.spin_once(0.0)
    assert node.counters.rejected == 3
    assert message in node.detail and "on_skeleton" in node.detail
    assert node.body is body and node.fingerprint == humanoid.fingerprint()
    assert serving(bus, node, humanoid, root, rotations, range(30, 90)) >= 14


def test_a_refused_skeleton_is_remembered_and_not_rebuilt(humanoid, monkeypatch) -> None:
    calls = []
    real = build_body

    def counting(skeleton: Skeleton, config: BodyConfig) -> object:
        calls.append(skeleton.name)
        return real(skeleton, config)

    monkeypatch.setattr("nodes.torque_estimator.node.build_body", counting)
    semantic = humanoid.semantic.copy()
    semantic[7] = humanoid.joint_names.index("ltoe")   # lknee below its ankle
    broken = dataclasses.replace(humanoid, semantic=semantic)
    bus, node = start()
    for _ in range(4):
        bus.inject("/mocap/skeleton", broken)
    node.spin_once(0.0)
    assert calls == ["test humanoid"]
    assert node.counters.rejected == 4 and "is not an ancestor of lankle" in node.detail
    assert node.body is None


@pytest.mark.parametrize(("field", "where", "value", "message"), [
    ("offsets", (3, 1), np.nan, r"Skeleton.offsets: joint 3 \('lankle'\) is not finite"),
    ("offsets", (12, 2), np.inf, r"Skeleton.offsets: joint 12 \('chest'\) is not finite"),
    ("offsets", (2, 2), 1e300, "the bone to lknee is inf m, at most 3.0 m"),
    ("offsets", (19,), 0.0, "the l_forearm is 0 m long"),
    ("rest_rotations", (5,), 0.0, r"joint 5 \('ltoe_end'\) has norm 0, must be a unit"),
    ("rest_rotations", (0, 0), np.nan, r"Skeleton.rest_rotations: joint 0 \('pelvis'\) is not"),
    ("semantic", (4,), 3, r"the head \(lankle\) is not below the joint where the arms branch"),
])
def test_what_the_body_cannot_use_is_refused_before_mujoco_and_writes_no_file(
    humanoid, humanoid_motion, tmp_path, monkeypatch, caplog, field, where, value, message,
) -> None:
    """Issue 9, defect 5: a NaN offset made MuJoCo append to MUJOCO_LOG.TXT in the working
    directory on every message."""
    monkeypatch.chdir(tmp_path)
    root, rotations = humanoid_motion
    bus, node = run(humanoid, root, rotations, range(30))
    array = getattr(humanoid, field).copy()
    array[where] = value
    bad = dataclasses.replace(humanoid, **{field: array})
    compiled = []
    monkeypatch.setattr("mujoco.MjModel.from_xml_string", lambda xml: compiled.append(xml))
    for _ in range(1000):
        bus.inject("/mocap/skeleton", bad)
    for _ in range(4):  # 256 messages a spin
        node.spin_once(0.0)
    assert compiled == []
    assert node.counters.rejected == 1000
    assert re.search(message, node.detail), node.detail
    assert len([r for r in caplog.records if "on_skeleton" in r.getMessage()]) == 1
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    assert serving(bus, node, humanoid, root, rotations, range(30, 90)) >= 14


@pytest.mark.parametrize(("where", "value"), [
    ("root", np.nan), ("root", 1e300), ("root", -2e4), ("quat", np.inf), ("quat", 1e200),
    ("quat", 0.0),
])
def test_poses_with_numbers_the_body_cannot_use_are_skipped(
    humanoid, humanoid_motion, where: str, value: float,
) -> None:
    root, rotations = humanoid_motion
    root, rotations = root.copy(), rotations.copy()
    if where == "root":
        root[40:43, 2] = value
    else:
        rotations[40:43, humanoid.joint_names.index("lknee")] = value
    bus, node = run(humanoid, root, rotations, range(120))
    assert node.skipped_invalid == 3 and node.not_finite == 0
    assert all(np.isfinite(getattr(m, name)).all() for m in features(bus) for name in FIELDS)


def test_an_input_rate_outside_the_limits_is_refused_and_measured_again(
    humanoid, humanoid_motion,
) -> None:
    root, rotations = humanoid_motion
    bus, node = start()
    bus.inject("/mocap/skeleton", humanoid)
    for k, time_ns in enumerate([0, 1]):  # 1 GHz
        bus.inject("/mocap/pose", dataclasses.replace(pose(humanoid, root, rotations, k),
                                                      time_ns=time_ns))
    node.spin_once(0.0)
    assert node.counters.rejected == 1
    assert "input rate 1e+09 Hz measured from frames 0 and 1" in node.detail
    assert "must be 1 to 10000 Hz" in node.detail
    assert node.stream is None
    for k in range(2, 60):
        bus.inject("/mocap/pose", pose(humanoid, root, rotations, k))
    node.spin_once(0.0)
    assert node.stream is not None and node.stream.rate_hz == 120.0


def test_each_frame_carries_the_stamp_of_the_pose_that_released_it(humanoid,
                                                                    humanoid_motion) -> None:
    root, rotations = humanoid_motion
    bus, node = start()
    bus.inject("/mocap/skeleton", humanoid)
    released: dict[int, int] = {}  # features frame -> stamp of the pose just injected
    for k in range(120):
        stamp = 1_765_000_000_000_000_000 + 7_919 * k
        bus.inject("/mocap/pose", pose(humanoid, root, rotations, k), stamp_ns=stamp)
        before = len(features(bus))
        node.spin_once(0.0)
        released.update((m.frame, stamp) for m in features(bus)[before:])
    messages = features(bus)
    assert len(messages) >= 25
    assert {m.frame: m.pose_stamp_ns for m in messages} == released
