"""The semantic joint map: known namings, patterns for unseen skeletons, user maps, errors."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.mocap_streamer import KNOWN_MAPS, JointMapError, resolve_semantic
from nodes.mocap_streamer.bvh import read_bvh
from nodes.mocap_streamer.semantic import parse_joint_map, split_side
from protocol.messages import SEMANTIC_JOINTS


def humanoid(names: dict[str, str]) -> tuple[list[str], np.ndarray]:
    """A humanoid tree with these names for its parts (keys below), parents first.

    Parts: hips spine chest neck head, and per side (l/r) shoulder arm forearm forearmroll
    hand finger upleg leg legroll foot toe.
    """
    layout = [
        ("hips", None), ("spine", "hips"), ("chest", "spine"), ("neck", "chest"),
        ("head", "neck"),
    ]
    for side in "lr":
        layout += [
            (f"{side}shoulder", "chest"), (f"{side}arm", f"{side}shoulder"),
            (f"{side}forearm", f"{side}arm"), (f"{side}forearmroll", f"{side}forearm"),
            (f"{side}hand", f"{side}forearmroll"), (f"{side}finger", f"{side}hand"),
            (f"{side}upleg", "hips"), (f"{side}leg", f"{side}upleg"),
            (f"{side}legroll", f"{side}leg"), (f"{side}foot", f"{side}legroll"),
            (f"{side}toe", f"{side}foot"),
        ]
    order = [part for part, _ in layout]
    parents = np.array([order.index(p) if p else -1 for _, p in layout], dtype=np.int32)
    return [names[part] for part in order], parents


def styled(left: str, right: str, parts: dict[str, str], **middle: str) -> dict[str, str]:
    """Names of a naming style: ``left``/``right`` are format strings around a part name."""
    names = {"hips": "Hips", "spine": "Spine", "chest": "Spine3", "neck": "Neck", "head": "Head"}
    names.update(middle)
    for side, pattern in (("l", left), ("r", right)):
        for part, word in parts.items():
            names[side + part] = pattern.format(word)
    return names


CAMEL = {
    "shoulder": "Shoulder", "arm": "Arm", "forearm": "ForeArm", "forearmroll": "ForeArmRoll",
    "hand": "Hand", "finger": "HandIndex1", "upleg": "UpLeg", "leg": "Leg", "legroll": "LegRoll",
    "foot": "Foot", "toe": "ToeBase",
}
ANATOMICAL = {
    "shoulder": "clavicle", "arm": "upperarm", "forearm": "elbow", "forearmroll": "forearm_twist",
    "hand": "wrist", "finger": "finger", "upleg": "hip", "leg": "knee", "legroll": "shin_twist",
    "foot": "ankle", "toe": "toe",
}
BANDAI_LIKE = {
    "shoulder": "Shoulder", "arm": "UpperArm", "forearm": "LowerArm",
    "forearmroll": "LowerArmTwist", "hand": "Hand", "finger": "Finger", "upleg": "UpperLeg",
    "leg": "LowerLeg",
    "legroll": "LowerLegTwist", "foot": "Foot", "toe": "Toes",
}
SHIN = {**CAMEL, "leg": "Shin", "legroll": "ShinTwist", "upleg": "Thigh"}

EXPECTED_PARTS = ("lhand", "rhand", "lfoot", "rfoot", "head", "lforearm", "rforearm", "lleg",
                  "rleg", "chest")


@pytest.mark.parametrize(
    "names",
    [
        styled("mixamorig:Left{}", "mixamorig:Right{}", CAMEL),
        styled("L_{}", "R_{}", ANATOMICAL),
        styled("{}_l", "{}_r", ANATOMICAL, chest="UpperChest"),
        styled("{}.L", "{}.R", BANDAI_LIKE),
        styled("l{}", "r{}", SHIN),
        styled("left_{}", "right_{}", ANATOMICAL, chest="thorax"),
        styled("Left {}", "Right {}", CAMEL),
    ],
    ids=[
        "mixamo-namespace", "L_-anatomical", "_l-suffix", ".L-suffix", "l-prefix", "left_",
        "space",
    ],
)
def test_unseen_naming_patterns(names):
    joint_names, parents = humanoid(names)
    semantic = resolve_semantic(joint_names, parents)
    assert [joint_names[j] for j in semantic] == [names[part] for part in EXPECTED_PARTS]


def test_chest_is_the_upper_spine_where_the_arms_branch():
    names = styled("Left{}", "Right{}", CAMEL, chest="Spine1")
    names["spine"] = "Torso"
    joint_names, parents = humanoid(names)
    semantic = resolve_semantic(joint_names, parents)
    assert joint_names[semantic[SEMANTIC_JOINTS.index("chest")]] == "Spine1"


@pytest.mark.parametrize(
    "names",
    [
        styled("Left{}", "Right{}", CAMEL, spine="Chest", chest="Chest2"),
        styled("{}_L", "{}_R", BANDAI_LIKE, spine="Chest", chest="Chest2"),
        styled("l{}", "r{}", SHIN, spine="chest", chest="thorax"),
        styled("l{}", "r{}", SHIN, spine="thorax", chest="upperback"),
    ],
    ids=["patterns", "bandai-table", "named-both", "thorax-below"],
)
def test_chest_is_where_the_arms_branch_whatever_the_spine_is_named(names):
    joint_names, parents = humanoid(names)
    assert parents[joint_names.index(names["chest"])] == joint_names.index(names["spine"])
    semantic = resolve_semantic(joint_names, parents)
    assert joint_names[semantic[SEMANTIC_JOINTS.index("chest")]] == names["chest"]


def test_a_two_chest_bvh_spine_gets_the_upper_chest(synthetic):
    hierarchy = synthetic.bvh_hierarchy.replace("JOINT Chest", "JOINT Chest2")
    hierarchy = hierarchy.replace("JOINT Spine", "JOINT Chest")
    motion = read_bvh(synthetic.bvh_text(synthetic.bvh_values(2), hierarchy=hierarchy),
                      path="two-chests.bvh")
    names = motion.skeleton.joint_names
    assert names[:3] == ("Hips", "Chest", "Chest2")
    assert names[motion.skeleton.semantic[SEMANTIC_JOINTS.index("chest")]] == "Chest2"


@pytest.mark.parametrize("table", list(KNOWN_MAPS))
def test_known_namings_resolve_exactly(table):
    mapping = KNOWN_MAPS[table]
    assert "chest" not in mapping
    names = ["Root", *dict.fromkeys(mapping.values())]
    parents = np.array([-1] + [0] * (len(names) - 1), dtype=np.int32)
    semantic = resolve_semantic(names, parents)
    assert [names[j] for j in semantic] == [mapping.get(s, "Root") for s in SEMANTIC_JOINTS]


def test_unresolvable_skeleton_names_the_missing_joints_and_the_remedy():
    names = ["pelvis", "a1", "a2", "a3", "b1", "b2", "b3", "skull"]
    parents = np.array([-1, 0, 1, 2, 0, 4, 5, 0], dtype=np.int32)
    with pytest.raises(JointMapError) as caught:
        resolve_semantic(names, parents, source="odd.bvh")
    error = caught.value
    assert error.missing == SEMANTIC_JOINTS
    message = str(error)
    assert message.startswith("odd.bvh: cannot find the semantic joints lwrist, rwrist, lankle")
    assert "among the joints pelvis, a1, a2, a3, b1, b2, b3, skull" in message
    assert "joint_map={'lwrist': '<joint>', ...} to load_clip" in message
    assert "the streamer parameter joint_map=lwrist=<joint>,rwrist=<joint>" in message


def test_user_map_fills_what_rules_miss_and_overrides():
    names = ["pelvis", "a1", "a2", "a3", "b1", "b2", "b3", "c1", "c2", "d1", "d2", "Head"]
    parents = np.array([-1, 0, 1, 2, 0, 4, 5, 0, 7, 0, 9, 0], dtype=np.int32)
    joint_map = {
        "lwrist": "a3", "rwrist": "b3", "lelbow": "a2", "relbow": "b2", "lknee": "c1",
        "lankle": "c2", "rknee": "d1", "rankle": "d2", "chest": "pelvis",
    }
    semantic = resolve_semantic(names, parents, joint_map=joint_map)
    assert [names[j] for j in semantic] == [
        "a3", "b3", "c2", "d2", "Head", "a2", "b2", "c1", "d1", "pelvis",
    ]
    override = resolve_semantic(names, parents, joint_map={**joint_map, "head": "a1"})
    assert names[override[SEMANTIC_JOINTS.index("head")]] == "a1"


def test_user_map_errors():
    names, parents = humanoid(styled("Left{}", "Right{}", CAMEL))
    with pytest.raises(ValueError, match=r"maps lwrist to 'Paw', which x\.bvh does not have"):
        resolve_semantic(names, parents, joint_map={"lwrist": "Paw"}, source="x.bvh")
    with pytest.raises(ValueError, match="unknown semantic joints lpaw"):
        resolve_semantic(names, parents, joint_map={"lpaw": "LeftHand"})


def test_parse_joint_map():
    assert parse_joint_map("lwrist=LeftHand, rwrist:RightHand,") == {
        "lwrist": "LeftHand", "rwrist": "RightHand",
    }
    assert parse_joint_map("") == {}
    with pytest.raises(ValueError, match="must be semantic=joint"):
        parse_joint_map("lwrist")
    with pytest.raises(ValueError, match="unknown semantic joints nose"):
        parse_joint_map("nose=Head")


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("LeftHand", ("l", "hand")), ("Hand_R", ("r", "hand")), ("lShin", ("l", "shin")),
        ("L_Knee", ("l", "knee")), ("foot.l", ("l", "foot")), ("RIGHT_ANKLE", ("r", "ankle")),
        ("Hips", None), ("Neck", None),
    ],
)
def test_split_side(name, expected):
    assert split_side(name) == expected


def test_lowerback_is_not_a_left_joint():
    assert split_side("lowerback") == ("l", "owerback")   # stem rules then reject it
    names = ["root", "lowerback", "lupperarm", "lwrist"]
    parents = np.array([-1, 0, 1, 2], dtype=np.int32)
    with pytest.raises(JointMapError) as caught:
        resolve_semantic(names, parents)
    assert "lelbow" in caught.value.missing
