"""The torque estimator node on a FakeBus: the same features as the offline pipeline,
restarts at gaps, skipped input, rebuilds, parameters."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from nodes.mocap_streamer import load_clip
from nodes.torque_estimator import BodyConfig, EstimatorConfig, build_body, estimate
from nodes.torque_estimator.node import TorqueEstimatorConfig, TorqueEstimatorNode
from protocol.messages import Features, Pose, Skeleton
from protocol.params import ConfigError, build_config
from protocol.testing import FakeBus

from .conftest import make_motion, make_skeleton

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
