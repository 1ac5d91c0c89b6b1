"""BVH reader: conversions against bvhio, the carrier root, end sites, units, malformed files."""

from __future__ import annotations

import logging
import re
from pathlib import Path

import bvhio
import numpy as np
import pytest

from nodes.mocap_streamer import MocapFormatError, forward_kinematics, load_clip, standing_height
from nodes.mocap_streamer.bvh import make_decoder, parse_hierarchy, read_bvh
from nodes.mocap_streamer.motion import Y_UP_TO_Z_UP


def bvhio_world_positions(path: Path) -> tuple[list[str], np.ndarray]:
    """Joint names and world positions (T, J, 3), file units, Y-up, from bvhio."""
    root = bvhio.readAsHierarchy(str(path))
    layout = [joint for joint, _, _ in root.layout()]
    frames = root.getKeyframeRange()[1] + 1
    positions = np.empty((frames, len(layout), 3))
    for frame in range(frames):
        root.loadPose(frame)
        positions[frame] = [tuple(joint.PositionWorld) for joint in layout]
    return [joint.Name for joint in layout], positions


def source_frame_positions(path: Path, *, scale: float) -> tuple[tuple[str, ...], np.ndarray]:
    """Our world positions of a file, taken back to its Y-up frame and units."""
    motion = load_clip(path)
    positions, _ = forward_kinematics(motion.skeleton, motion.root_positions, motion.rotations)
    back = Y_UP_TO_Z_UP.inv().apply(positions.reshape(-1, 3)).reshape(positions.shape)
    return motion.skeleton.joint_names, back / scale


def assert_matches_bvhio(path: Path, *, tolerance_cm: float = 1e-4) -> None:
    names, ours = source_frame_positions(path, scale=0.01)
    ref_names, reference = bvhio_world_positions(path)
    common = [n for n in ref_names if n in names]
    assert len(common) >= len(ref_names) - 1
    mine = ours[:, [names.index(n) for n in common]]
    theirs = reference[:, [ref_names.index(n) for n in common]]
    np.testing.assert_allclose(mine, theirs, atol=tolerance_cm)


def test_mixed_channel_orders_match_bvhio(synthetic):
    path = synthetic.write("walk.bvh", synthetic.bvh_text(synthetic.bvh_values(7)))
    assert_matches_bvhio(path)


def test_skeleton_layout_end_sites_and_rest(synthetic):
    motion = read_bvh(synthetic.bvh_text(synthetic.bvh_values(3)), path="walk.bvh")
    skeleton = motion.skeleton
    assert skeleton.joint_names[:5] == ("Hips", "Spine", "Chest", "Head", "Head_end")
    assert skeleton.parents[4] == 3
    np.testing.assert_allclose(skeleton.offsets[4], [0.0, 0.18, 0.02])
    np.testing.assert_allclose(skeleton.offsets[0], 0.0)
    ends = [j for j, name in enumerate(skeleton.joint_names) if name.endswith("_end")]
    assert len(ends) == 5
    np.testing.assert_array_equal(motion.rotations[:, ends], np.tile([1.0, 0, 0, 0], (3, 5, 1)))
    np.testing.assert_allclose(skeleton.rest_rotations[1:], np.tile([1.0, 0, 0, 0], (20, 1)))
    assert [skeleton.joint_names[j] for j in skeleton.semantic] == [
        "LeftHand", "RightHand", "LeftFoot", "RightFoot", "Head",
        "LeftForeArm", "RightForeArm", "LeftLeg", "RightLeg", "Chest",
    ]
    assert motion.rate_hz == 30.0
    leg = 0.40 + 0.42 + np.hypot(0.10, 0.05)
    trunk = 0.10 + np.hypot(0.15, 0.01) + 0.28
    assert standing_height(skeleton) == pytest.approx(leg + trunk + np.hypot(0.18, 0.02))


def test_root_position_channels_replace_the_offset_and_z_is_up(synthetic):
    values = synthetic.bvh_values(2)
    values[:, 3:] = 0.0
    values[0, :3] = [10.0, 95.0, 20.0]
    motion = read_bvh(synthetic.bvh_text(values), path="x.bvh")
    # source (x, y, z) cm -> world (z, x, y) m; the OFFSET (3, 90, -2) is not added
    np.testing.assert_allclose(motion.root_positions[0], [0.20, 0.10, 0.95], atol=1e-12)
    positions, _ = forward_kinematics(motion.skeleton, motion.root_positions, motion.rotations)
    head_end = motion.skeleton.joint_names.index("Head_end")
    left_hand = motion.skeleton.joint_names.index("LeftHand")
    assert positions[1, head_end, 2] > positions[1, 0, 2] + 0.5  # head above the hips
    assert positions[1, left_hand, 1] > positions[1, 0, 1] + 0.5  # the left arm towards +Y


CARRIER = """HIERARCHY
ROOT joint_Root
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Hips
  {
    OFFSET 0 90 0
    CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
    JOINT Spine
    {
      OFFSET 12 0 0
      CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
      End Site
      {
        OFFSET 10 0 0
      }
    }
  }
}
"""


def test_carrier_root_is_folded_into_its_child(synthetic):
    rng = np.random.default_rng(3)
    values = np.zeros((6, 18))
    values[:, 0:3] = rng.normal(0.0, 50.0, size=(6, 3))      # the carrier moves ...
    values[:, 3:6] = rng.uniform(-40.0, 40.0, size=(6, 3))   # ... and turns
    values[:, 6:9] = np.array([1.0, 88.0, -3.0]) + rng.normal(0.0, 5.0, size=(6, 3))
    values[:, 9:12] = rng.uniform(-40.0, 40.0, size=(6, 3))
    values[:, 12:15] = [12.0, 0.0, 0.0]                      # a constant translation
    values[:, 15:18] = rng.uniform(-40.0, 40.0, size=(6, 3))
    text = synthetic.bvh_text(values, hierarchy=CARRIER)
    hierarchy, _ = parse_hierarchy(text.split("\n"), path="carrier.bvh")
    decoder = make_decoder(
        hierarchy, path="carrier.bvh", units="cm",
        joint_map=dict.fromkeys(
            ("lwrist", "rwrist", "lankle", "rankle", "head", "lelbow", "relbow",
             "lknee", "rknee", "chest"), "Spine_end",
        ),
    )
    assert decoder.skeleton.joint_names == ("Hips", "Spine", "Spine_end")
    assert decoder.skeleton.parents.tolist() == [-1, 0, 1]
    path = synthetic.write("carrier.bvh", text)
    root, positions = decoder.decode(values)
    ours, _ = forward_kinematics(decoder.skeleton, root, positions)
    ours = Y_UP_TO_Z_UP.inv().apply(ours.reshape(-1, 3)).reshape(ours.shape) / 0.01
    names, reference = bvhio_world_positions(path)
    theirs = reference[:, [names.index("Hips"), names.index("Spine")]]
    np.testing.assert_allclose(ours[:, :2], theirs, atol=1e-4)  # cm; bvhio computes in float32


def test_translating_non_root_joint_warns(synthetic, caplog):
    values = np.zeros((3, 18))
    values[:, 7] = 90.0
    values[:, 12:15] = [12.0, 0.0, 0.0]
    values[2, 12] = 17.0                                     # Spine moves by 5 cm in frame 2
    text = synthetic.bvh_text(values, hierarchy=CARRIER)
    hierarchy, _ = parse_hierarchy(text.split("\n"), path="moving.bvh")
    decoder = make_decoder(
        hierarchy, path="moving.bvh", units="cm",
        joint_map=dict.fromkeys(
            ("lwrist", "rwrist", "lankle", "rankle", "head", "lelbow", "relbow",
             "lknee", "rknee", "chest"), "Spine_end",
        ),
    )
    with caplog.at_level(logging.WARNING):
        decoder.check_translations(values)
    assert "joint Spine translates by up to 50.0 mm" in caplog.text
    np.testing.assert_allclose(decoder.skeleton.offsets[1], [0.12, 0.0, 0.0])


def test_decoding_line_by_line_equals_the_whole_clip(synthetic):
    values = synthetic.bvh_values(5)
    hierarchy, _ = parse_hierarchy(synthetic.bvh_text(values).split("\n"), path="x.bvh")
    decoder = make_decoder(hierarchy, path="x.bvh")
    root, rotations = decoder.decode(values)
    for k in range(5):
        one_root, one_rotations = decoder.decode(values[k:k + 1])
        np.testing.assert_allclose(one_root[0], root[k], atol=1e-12)
        np.testing.assert_allclose(one_rotations[0], rotations[k], atol=1e-12)


@pytest.mark.parametrize(
    ("units", "scale"), [(None, 0.01), ("cm", 0.01), ("m", 1.0), ("in", 0.0254), (0.005, 0.005)]
)
def test_units_inferred_or_given(synthetic, units, scale):
    motion = read_bvh(synthetic.bvh_text(synthetic.bvh_values(2)), path="x.bvh", units=units)
    np.testing.assert_allclose(motion.skeleton.offsets[1], np.array([0.0, 10.0, 0.0]) * scale)


def test_units_inferred_for_a_skeleton_in_metres(synthetic):
    metres = re.sub(
        r"OFFSET ([-\d.]+) ([-\d.]+) ([-\d.]+)",
        lambda m: "OFFSET " + " ".join(str(float(v) / 100) for v in m.groups()),
        synthetic.bvh_hierarchy,
    )
    motion = read_bvh(synthetic.bvh_text(synthetic.bvh_values(2), hierarchy=metres), path="m.bvh")
    assert standing_height(motion.skeleton) == pytest.approx(1.6432, abs=1e-3)


def test_gzip_file_loads_like_the_plain_one(synthetic):
    text = synthetic.bvh_text(synthetic.bvh_values(4))
    plain = load_clip(synthetic.write("clip.bvh", text))
    packed = load_clip(synthetic.write("clip2.bvh.gz", text))
    assert packed.name == "clip2"
    np.testing.assert_array_equal(packed.rotations, plain.rotations)
    np.testing.assert_array_equal(packed.root_positions, plain.root_positions)


def test_one_frame_and_frame_time(synthetic):
    motion = read_bvh(synthetic.bvh_text(synthetic.bvh_values(1), frame_time="0.00208333"),
                      path="one.bvh")
    assert motion.frames == 1
    assert motion.rate_hz == 480.0


def _bad(synthetic, text: str, name: str = "bad.bvh") -> MocapFormatError:
    path = synthetic.write(name, text)
    with pytest.raises(MocapFormatError) as caught:
        load_clip(path)
    assert caught.value.path == path
    assert str(caught.value).startswith(f"{path}:")
    return caught.value


def _header_lines(synthetic) -> int:
    return synthetic.bvh_hierarchy.count("\n") + 3          # + MOTION, Frames, Frame Time


def test_empty_motion_section(synthetic):
    text = synthetic.bvh_hierarchy + "MOTION\nFrames: 0\nFrame Time: 0.0333333\n"
    error = _bad(synthetic, text)
    assert error.line == _header_lines(synthetic) - 1
    assert "no frames" in error.reason


def test_truncated_mid_line(synthetic):
    text = synthetic.bvh_text(synthetic.bvh_values(4))
    error = _bad(synthetic, text[: len(text) - 40])
    assert error.line == _header_lines(synthetic) + 4
    assert f"expected {synthetic.bvh_channels} values" in error.reason


def test_truncated_at_a_line_end(synthetic):
    text = synthetic.bvh_text(synthetic.bvh_values(4)).replace("Frames: 4", "Frames: 6")
    error = _bad(synthetic, text)
    assert "expected 6 frames as 'Frames:' declares, found 4 (truncated file)" in error.reason
    assert error.line == _header_lines(synthetic) + 4


def test_truncated_in_the_hierarchy(synthetic):
    text = synthetic.bvh_hierarchy[:300]
    error = _bad(synthetic, text)
    assert "expected a MOTION line" in error.reason


def test_wrong_channel_count_on_a_line(synthetic):
    values = synthetic.bvh_values(5)
    lines = synthetic.bvh_text(values).split("\n")
    third = _header_lines(synthetic) + 2
    lines[third] = lines[third] + " 1.0"
    error = _bad(synthetic, "\n".join(lines))
    assert error.line == third + 1
    assert error.reason == (
        f"expected {synthetic.bvh_channels} values (the channels of the HIERARCHY), "
        f"got {synthetic.bvh_channels + 1}"
    )


@pytest.mark.parametrize(("word", "expected"), [("abc", "expected a number"),
                                                 ("nan", "expected a finite number"),
                                                 ("-inf", "expected a finite number"),
                                                 ("2e6", "expected a finite number")])
def test_non_numeric_value_names_line_and_channel(synthetic, word, expected):
    lines = synthetic.bvh_text(synthetic.bvh_values(3)).split("\n")
    second = _header_lines(synthetic) + 1
    words = lines[second].split()
    words[7] = word
    lines[second] = " ".join(words)
    error = _bad(synthetic, "\n".join(lines))
    assert error.line == second + 1
    assert f"{expected} for channel 8 (Spine Yrotation)" in error.reason


@pytest.mark.parametrize(
    ("old", "new", "reason"),
    [
        ("ROOT Hips", "ROOTS Hips", "expected 'ROOT', got 'ROOTS'"),
        ("OFFSET 0 10 0", "OFFSET 0 ten 0", "expected the OFFSET of Spine, got 'ten'"),
        ("CHANNELS 1 Yrotation", "CHANNELS 1 Wrotation", "expected a channel name"),
        ("CHANNELS 2 Zrotation", "CHANNELS 9 Zrotation", "expected a channel count 0-6"),
        ("End Site", "End Sight", "expected 'Site', got 'Sight'"),
        ("JOINT LeftArm", "JOIN LeftArm", "expected JOINT, End Site or '}' in Chest"),
    ],
)
def test_malformed_hierarchy_names_the_line(synthetic, old, new, reason):
    text = synthetic.bvh_text(synthetic.bvh_values(2)).replace(old, new, 1)
    error = _bad(synthetic, text)
    assert error.line == next(i for i, line in enumerate(text.split("\n"), 1) if new in line)
    assert reason in error.reason


def test_missing_frame_time(synthetic):
    text = synthetic.bvh_text(synthetic.bvh_values(2)).replace("Frame Time: 0.0333333", "Fps 30")
    error = _bad(synthetic, text)
    assert error.line == _header_lines(synthetic)
    assert "expected 'Frame Time: <seconds>', got 'Fps 30'" in error.reason
