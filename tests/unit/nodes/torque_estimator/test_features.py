"""Heading, the feature layout, invariances and the choice of output frames."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nodes.torque_estimator import BodyConfig, EstimatorConfig, build_body, estimate
from nodes.torque_estimator.estimator import StreamOutput
from nodes.torque_estimator.features import feature_matrix, heading_yaw, output_selection
from nodes.torque_estimator.node import to_message
from protocol.messages import FEATURE_SETS, feature_vector

from .conftest import make_motion


@pytest.fixture(scope="module")
def body(humanoid):
    return build_body(humanoid, BodyConfig(body="actor"))


@pytest.fixture(scope="module")
def motion(humanoid):
    return make_motion(humanoid, frames=240)


def test_heading_of_a_turned_and_tilted_body() -> None:
    axes = np.eye(3)
    turned = Rotation.from_euler("z", 40, degrees=True)
    assert heading_yaw(turned.as_matrix()[None], axes)[0] == pytest.approx(np.radians(40))
    lying = Rotation.from_euler("zy", [40, -90], degrees=True)   # on the back, feet to yaw 40
    assert heading_yaw(lying.as_matrix()[None], axes)[0] == pytest.approx(np.radians(40))
    side = Rotation.from_euler("zx", [-30, 80], degrees=True)    # on the side
    assert heading_yaw(side.as_matrix()[None], axes)[0] == pytest.approx(np.radians(-30))


def turned(root: np.ndarray, rotations: np.ndarray, degrees: float, shift: np.ndarray):
    """The same motion turned about world Z and moved on the ground."""
    turn = Rotation.from_euler("z", degrees, degrees=True)
    rotations = rotations.copy()
    rotations[:, 0] = (turn * Rotation.from_quat(rotations[:, 0], scalar_first=True)).as_quat(
        scalar_first=True)
    return turn.apply(root) + shift, rotations


def test_features_ignore_where_the_motion_is_and_which_way_it_faces(body, motion) -> None:
    root, rotations = motion
    base = estimate(body, root, rotations, 120.0).features
    moved_root, moved_rotations = turned(root, rotations, 130.0, np.array([3.0, -2.0, 0.0]))
    moved = estimate(body, moved_root, moved_rotations, 120.0).features
    for name in FEATURE_SETS:
        np.testing.assert_allclose(feature_matrix(moved, name), feature_matrix(base, name),
                                   atol=1e-8, err_msg=name)
    np.testing.assert_allclose(moved.contact_force, base.contact_force, atol=1e-8)
    np.testing.assert_allclose(moved.residual, base.residual, atol=1e-8)


def test_layout_matches_the_protocol(body, motion) -> None:
    root, rotations = motion
    track = estimate(body, root, rotations, 120.0)
    rows = [3, 17]
    for row in rows:
        features = type(track.features)(**{
            name: getattr(track.features, name)[row:row + 1]
            for name in type(track.features).__slots__
        })
        message = to_message(StreamOutput(frame=0, time_ns=0, input_index=0, features=features),
                             skeleton="s", clip="c")
        for name, size in FEATURE_SETS.items():
            matrix = feature_matrix(track.features, name)
            assert matrix.shape == (len(track.frame), size)
            np.testing.assert_allclose(matrix[row], feature_vector(message, name), err_msg=name)


def test_torques_are_per_kilogram(humanoid, motion) -> None:
    root, rotations = motion
    light = estimate(build_body(humanoid, BodyConfig(body="actor", mass_kg=50.0)), root,
                     rotations, 120.0).features
    heavy = estimate(build_body(humanoid, BodyConfig(body="actor", mass_kg=100.0)), root,
                     rotations, 120.0).features
    np.testing.assert_allclose(heavy.torques, light.torques, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(heavy.contact_force, light.contact_force, rtol=1e-6, atol=1e-9)


def test_rotation_features_are_the_local_rotations(body, motion) -> None:
    root, rotations = motion
    track = estimate(body, root, rotations, 120.0, config=EstimatorConfig(cutoff_hz=50.0))
    knee = body.skeleton.semantic[7]
    expected = Rotation.from_quat(rotations[track.input_frame, knee], scalar_first=True)
    np.testing.assert_allclose(track.features.rotations[:, 7], expected.as_rotvec(), atol=2e-3)


@pytest.mark.parametrize(("rate_in", "count", "expected_frames", "expected_ticks"), [
    (120.0, 13, [0, 4, 8, 12], [0, 1, 2, 3]),
    (30.0, 4, [0, 1, 2, 3], [0, 1, 2, 3]),
    (100.0, 11, [0, 3, 7, 10], [0, 1, 2, 3]),
    (20.0, 3, [0, 1, 2], [0, 1, 3]),
])
def test_output_frames_are_the_nearest_input_frames(rate_in, count, expected_frames,
                                                    expected_ticks) -> None:
    times = np.round(np.arange(count) * 1e9 / rate_in).astype(np.int64)
    selected, ticks = output_selection(times, 30.0, rate_in)
    assert np.flatnonzero(selected).tolist() == expected_frames
    assert ticks[selected].tolist() == expected_ticks


def test_output_selection_one_frame_at_a_time_equals_the_batch() -> None:
    times = np.round(np.arange(50) * 1e9 / 90.0).astype(np.int64)
    selected, ticks = output_selection(times, 30.0, 90.0)
    for i, t in enumerate(times.tolist()):
        one, tick = output_selection(
            np.array([t]), 30.0, 90.0,
            previous_ns=int(times[i - 1]) if i else None,
            next_ns=int(times[i + 1]) if i + 1 < len(times) else None,
        )
        assert one[0] == selected[i]
        assert tick[0] == ticks[i]


def test_unknown_feature_set(body, motion) -> None:
    root, rotations = motion
    track = estimate(body, root[:10], rotations[:10], 120.0)
    with pytest.raises(ValueError, match="unknown feature set 'T7'"):
        feature_matrix(track.features, "T7")
