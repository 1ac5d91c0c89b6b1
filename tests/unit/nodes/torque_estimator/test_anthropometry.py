"""de Leva tables and the segments of a skeleton, on a hand-made humanoid and every source."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from nodes.mocap_streamer import load_clip
from nodes.torque_estimator.anthropometry import (
    DE_LEVA,
    TRUNK_SEGMENTS,
    analyse,
    trunk_length,
    zero_pose,
)
from protocol.messages import SEMANTIC_JOINTS, Skeleton

LIMBS = ("upper_arm", "forearm", "hand", "thigh", "shank", "foot")


@pytest.mark.parametrize("sex", ["male", "female"])
def test_de_leva_masses_sum_to_one(sex: str) -> None:
    table = DE_LEVA[sex]
    total = table["head"].mass + sum(table[k].mass for k in TRUNK_SEGMENTS)
    total += 2 * sum(table[k].mass for k in LIMBS)
    assert total == pytest.approx(1.0, abs=2e-4)


@pytest.mark.parametrize(("sex", "length"), [("male", 0.6033), ("female", 0.6148)])
def test_trunk_parts_add_up_to_the_trunk(sex: str, length: float) -> None:
    assert trunk_length(sex) == pytest.approx(length, abs=1e-4)


@pytest.mark.parametrize("sex", ["male", "female"])
def test_radii_of_gyration_make_physical_inertias(sex: str) -> None:
    for name, params in DE_LEVA[sex].items():
        radii = sorted([params.r_sagittal, params.r_transverse, params.r_longitudinal])
        squares = [r * r for r in radii]
        assert squares[0] + squares[1] >= squares[2], name
        assert 0.0 < params.com < 1.0, name


def test_humanoid_segments(humanoid: Skeleton) -> None:
    anatomy = analyse(humanoid)
    names = humanoid.joint_names
    label = dict(zip(names, anatomy.segment, strict=True))
    assert [names[j] for j in anatomy.hip] == ["lhip", "rhip"]
    assert [names[j] for j in anatomy.shoulder] == ["lshoulder", "rshoulder"]
    assert names[anatomy.cervicale] == "neck"
    assert label["lhip"] == "l_thigh" and label["lknee"] == "l_shank"
    assert label["lankle"] == "l_foot" and label["ltoe"] == "l_foot"
    assert label["lclavicle"] == "upper_trunk" and label["lshoulder"] == "l_upper_arm"
    assert label["lelbow"] == "l_forearm" and label["lwrist"] == "l_hand"
    assert label["neck"] == "head" and label["head"] == "head"
    assert label["pelvis"] == "trunk" and label["spine"] == "trunk"
    assert label["ltoe_end"] == "" and label["head_end"] == ""
    assert [names[j] for j in anatomy.spine] == ["pelvis", "spine", "chest"]
    moving = {names[j] for j in np.flatnonzero(anatomy.moving)}
    assert moving == {n for n in names if not n.endswith("_end")}


def test_zero_pose_follows_the_conventions(humanoid: Skeleton) -> None:
    positions, frames = zero_pose(humanoid)
    lankle = humanoid.joint_names.index("lankle")
    np.testing.assert_allclose(positions[lankle], [0.0, 0.09, -0.9], atol=1e-12)
    np.testing.assert_allclose(frames.as_quat(scalar_first=True)[:, 0], 1.0)


def test_a_knee_below_its_ankle_is_rejected(humanoid: Skeleton) -> None:
    semantic = humanoid.semantic.copy()
    semantic[7] = humanoid.joint_names.index("ltoe")   # lknee -> a joint below the ankle
    broken = dataclasses.replace(humanoid, semantic=semantic)
    with pytest.raises(ValueError, match=r"lknee \(ltoe\) is not an ancestor of lankle"):
        analyse(broken)


def test_an_ankle_without_a_foot_is_rejected(humanoid: Skeleton) -> None:
    """The foot's mass and contact points need a body at the ankle: here the toe hangs from
    the knee instead, and the ankle is an end site."""
    parents = humanoid.parents.copy()
    parents[humanoid.joint_names.index("rtoe")] = humanoid.joint_names.index("rknee")
    broken = dataclasses.replace(humanoid, parents=parents)
    with pytest.raises(ValueError, match=r"the ankle \(rankle\) needs a body, but it is an end "
                                         "site"):
        analyse(broken)


EXPECTED = {
    "cmu_asf": ("lfemur", "lhumerus", "lowerneck", {"lhand", "lthumb"}),
    "hdm05_asf": ("lfemur", "lhumerus", "lowerneck", {"lhand", "lthumb"}),
    "cmu_bvh": ("lThigh", "lShldr", "neck", {"lThumb1", "lIndex1", "leftEye"}),
    "mhad": ("LeftUpLeg", "LeftArm", "Neck", set()),
    "accad": ("LeftUpLeg", "LeftArm", "Neck", set()),
    "accad_no_tospine": ("LeftUpLeg", "LeftArm", "Neck", set()),
    "bandai": ("UpperLeg_L", "UpperArm_L", "Neck", set()),
}


@pytest.mark.parametrize("source", sorted(EXPECTED))
def test_segments_of_every_source(source: str, clips_by_source: dict) -> None:
    skeleton = load_clip(clips_by_source[source]).skeleton
    anatomy = analyse(skeleton)
    names = skeleton.joint_names
    hip, shoulder, cervicale, rigid_some = EXPECTED[source]
    assert names[anatomy.hip[0]] == hip
    assert names[anatomy.shoulder[0]] == shoulder
    assert names[anatomy.cervicale] == cervicale
    rigid = {names[j] for j in range(len(names)) if not anatomy.moving[j]}
    assert rigid_some <= rigid
    label = dict(zip(names, anatomy.segment, strict=True))
    for semantic, segment in (("lknee", "l_shank"), ("lankle", "l_foot"),
                              ("lelbow", "l_forearm"), ("lwrist", "l_hand"),
                              ("rknee", "r_shank"), ("head", "head")):
        joint = names[int(skeleton.semantic[SEMANTIC_JOINTS.index(semantic)])]
        assert label[joint] == segment, (semantic, joint)
    assert label[names[0]] in ("trunk", "lower_trunk")
