"""Motion container, forward kinematics against a per-frame reference, SLERP resampling."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from nodes.mocap_streamer import Motion, forward_kinematics, resample
from protocol.messages import Pose, Skeleton


def random_skeleton(rng: np.random.Generator, joints: int = 9) -> Skeleton:
    parents = np.array([-1] + [int(rng.integers(0, j)) for j in range(1, joints)], dtype=np.int32)
    return Skeleton(
        name="random",
        joint_names=tuple(f"j{j}" for j in range(joints)),
        parents=parents,
        offsets=rng.normal(0.0, 0.3, size=(joints, 3)),
        rest_rotations=Rotation.random(joints, random_state=rng).as_quat(scalar_first=True),
        semantic=np.zeros(10, dtype=np.int32),
    )


def random_motion(rng: np.random.Generator, frames: int, rate_hz: float, joints: int = 9) -> Motion:
    skeleton = random_skeleton(rng, joints)
    rotations = Rotation.random(frames * joints, random_state=rng).as_quat(scalar_first=True)
    return Motion(
        skeleton=skeleton,
        root_positions=rng.normal(0.0, 1.0, size=(frames, 3)),
        rotations=rotations.reshape(frames, joints, 4),
        rate_hz=rate_hz,
        name="random",
        source="random.bvh",
    )


def reference_fk(skeleton: Skeleton, root: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """Per frame and joint, with 3x3 matrices: the conventions of protocol/messages.py."""
    frames, joints = rotations.shape[:2]
    positions = np.empty((frames, joints, 3))
    for t in range(frames):
        world = [np.eye(3)] * joints
        for j in range(joints):
            rest = Rotation.from_quat(skeleton.rest_rotations[j], scalar_first=True).as_matrix()
            local = Rotation.from_quat(rotations[t, j], scalar_first=True).as_matrix()
            parent = skeleton.parents[j]
            if parent < 0:
                world[j] = rest @ local
                positions[t, j] = root[t]
            else:
                world[j] = world[parent] @ rest @ local
                positions[t, j] = positions[t, parent] + world[parent] @ skeleton.offsets[j]
    return positions


def test_forward_kinematics_matches_the_per_frame_reference():
    rng = np.random.default_rng(1)
    motion = random_motion(rng, 5, 30.0)
    positions, world = forward_kinematics(motion.skeleton, motion.root_positions, motion.rotations)
    np.testing.assert_allclose(
        positions, reference_fk(motion.skeleton, motion.root_positions, motion.rotations),
        atol=1e-12,
    )
    assert world.shape == (5, 9, 4)
    leaf = 8
    parent = motion.skeleton.parents[leaf]
    expected = (
        Rotation.from_quat(world[:, parent], scalar_first=True)
        * Rotation.from_quat(motion.skeleton.rest_rotations[leaf], scalar_first=True)
        * Rotation.from_quat(motion.rotations[:, leaf], scalar_first=True)
    )
    assert np.allclose(
        np.abs(np.sum(expected.as_quat(scalar_first=True) * world[:, leaf], axis=1)), 1.0
    )


def test_forward_kinematics_batched_equals_per_frame():
    rng = np.random.default_rng(2)
    motion = random_motion(rng, 4, 30.0)
    batched, _ = forward_kinematics(motion.skeleton, motion.root_positions, motion.rotations)
    for t in range(4):
        single, _ = forward_kinematics(
            motion.skeleton, motion.root_positions[t:t + 1], motion.rotations[t:t + 1]
        )
        np.testing.assert_allclose(single[0], batched[t], atol=1e-14)


def test_forward_kinematics_shape_errors():
    rng = np.random.default_rng(3)
    motion = random_motion(rng, 2, 30.0)
    with pytest.raises(ValueError, match=r"`rotations` must have shape \(T, 9, 4\)"):
        forward_kinematics(motion.skeleton, motion.root_positions, motion.rotations[:, :8])
    with pytest.raises(ValueError, match=r"`root_positions` must have shape \(2, 3\)"):
        forward_kinematics(motion.skeleton, motion.root_positions[:1], motion.rotations)


def slerp_reference(motion: Motion, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    times = np.arange(motion.frames) / motion.rate_hz
    targets = np.arange(int(np.floor(times[-1] * rate_hz + 1e-9)) + 1) / rate_hz
    targets = np.minimum(targets, times[-1])
    rotations = np.stack(
        [
            Slerp(times, Rotation.from_quat(motion.rotations[:, j], scalar_first=True))(
                targets
            ).as_matrix()
            for j in range(motion.rotations.shape[1])
        ],
        axis=1,
    )
    positions = np.stack(
        [np.interp(targets, times, motion.root_positions[:, k]) for k in range(3)], axis=1
    )
    return rotations, positions


@pytest.mark.parametrize(("source", "target"), [(120.0, 50.0), (30.0, 120.0), (120.0, 7.0)])
def test_resample_matches_scipy_slerp(source, target):
    rng = np.random.default_rng(4)
    motion = random_motion(rng, 40, source)
    smooth = Rotation.from_rotvec(
        np.cumsum(rng.normal(0.0, 0.2, size=(40, 9, 3)), axis=0).reshape(-1, 3)
    )
    motion = dataclasses.replace(
        motion, rotations=smooth.as_quat(scalar_first=True).reshape(40, 9, 4)
    )
    result = resample(motion, target)
    matrices, positions = slerp_reference(motion, target)
    assert result.rate_hz == target
    assert result.frames == len(positions)
    ours = Rotation.from_quat(result.rotations.reshape(-1, 4), scalar_first=True).as_matrix()
    np.testing.assert_allclose(ours.reshape(matrices.shape), matrices, atol=1e-12)
    np.testing.assert_allclose(result.root_positions, positions, atol=1e-12)


def test_resample_is_exact_at_source_sample_times():
    rng = np.random.default_rng(5)
    motion = random_motion(rng, 121, 120.0)
    quarter = resample(motion, 30.0)
    assert quarter.frames == 31
    np.testing.assert_array_equal(quarter.rotations, motion.rotations[::4])
    np.testing.assert_array_equal(quarter.root_positions, motion.root_positions[::4])
    double = resample(motion, 240.0)
    np.testing.assert_array_equal(double.rotations[::2], motion.rotations)


def test_resample_edges():
    rng = np.random.default_rng(6)
    one = random_motion(rng, 1, 120.0)
    assert resample(one, 30.0).frames == 1
    assert resample(one, 30.0).rate_hz == 30.0
    with pytest.raises(ValueError, match="`rate_hz` must be > 0, got 0"):
        resample(one, 0.0)
    with pytest.raises(ValueError, match="`rate_hz` must be > 0, got nan"):
        resample(one, float("nan"))


def test_motion_validation_and_helpers():
    rng = np.random.default_rng(7)
    motion = random_motion(rng, 6, 120.0)
    assert motion.frames == 6
    assert motion.duration_s == pytest.approx(5 / 120)
    assert motion.time_ns(3) == 25_000_000
    with pytest.raises(ValueError):
        motion.rotations[0, 0, 0] = 2.0
    pose = motion.pose(2)
    assert isinstance(pose, Pose)
    assert pose.skeleton == motion.skeleton.fingerprint()
    assert pose.frame == 2 and pose.time_ns == round(2e9 / 120)
    np.testing.assert_array_equal(pose.rotations, motion.rotations[2])
    part = motion.slice(2, 5)
    assert part.frames == 3
    np.testing.assert_array_equal(part.root_positions, motion.root_positions[2:5])
    with pytest.raises(ValueError, match=r"frame range \[4, 4\)"):
        motion.slice(4, 4)
    with pytest.raises(ValueError, match=r"`frame` must be in \[0, 6\), got 6"):
        motion.pose(6)
    with pytest.raises(ValueError, match=r"`rotations` must have shape \(T, 9, 4\)"):
        dataclasses.replace(motion, rotations=motion.rotations[:, :3])
    with pytest.raises(ValueError, match="at least one frame"):
        dataclasses.replace(motion, rotations=motion.rotations[:0], root_positions=np.zeros((0, 3)))
    with pytest.raises(ValueError, match=r"`root_positions` must have shape \(6, 3\)"):
        dataclasses.replace(motion, root_positions=np.zeros((5, 3)))
    with pytest.raises(ValueError, match="`rate_hz` must be > 0, got -1"):
        dataclasses.replace(motion, rate_hz=-1.0)
