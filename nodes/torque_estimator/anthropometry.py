"""Body segments of a mocap skeleton and their de Leva (1996) inertial parameters.

de Leva, P. (1996). Adjustments to Zatsiorsky-Seluyanov's segment inertia parameters.
*Journal of Biomechanics* 29(9), 1223-1230, Table 4 (male and female tables): mass fraction,
centre-of-mass position along the segment from its cranial/proximal endpoint and the radii of
gyration about the sagittal (antero-posterior), transverse (medio-lateral) and longitudinal
axes, as fractions of the segment length; mean segment lengths of the reference subjects
(used by the canonical body).

How the segments are found in a skeleton (`analyse`), from the tree and the semantic map
only, so that it works for every source (CMU/HDM05 ASF, CMU BVH, MHAD, ACCAD, Bandai):

- The **legs** branch from the knees' lowest common ancestor. On the branch from there to
  the knee, not counting twist joints (named ``*roll*``/``*twist*``, e.g. MHAD's
  ``LeftUpLegRoll``), the hip joint centre is the *second* joint when there are two or more
  (the first is a pelvis bone: ASF ``lhipjoint``, CMU BVH ``lButtock``) and the first
  otherwise. Hip joint -> knee is the **thigh**, knee -> ankle the **shank**, the ankle and
  everything below it the **foot**. Pelvis bones belong to the lower trunk.
- The **arms** likewise branch from the wrists' lowest common ancestor: the shoulder joint
  is the second non-twist joint on the branch to the elbow (the first is a clavicle:
  ASF ``lclavicle``, BVH ``lCollar``/``LeftShoulder``/``Shoulder_L``, upper trunk) or the
  first. Shoulder -> elbow is the **upper arm**, elbow -> wrist the **forearm**, the wrist
  and below the **hand**.
- The **head** segment (de Leva's head includes the neck) starts at the cervicale, the
  child of the wrists' common ancestor on the way to the head joint (ASF ``lowerneck``, BVH
  ``neck``/``Neck``).
- Everything else is **trunk**, split into de Leva's upper, middle and lower trunk along the
  line from the mid-hip point (between the hip joint centres) to the cervicale, at the
  reference subjects' proportions.

Small bones: descendants of the hand below its first branching joint (fingers, thumbs) and
descendants of the head joint (eyes, the skull's end site) are *rigid*: they become sites on
their parent's body, their rotations are ignored and their mass is their segment's. Every
other joint with children gets a body with a ball joint; end sites are sites.

Geometry uses each bone in its own joint frame (pose-invariant), and the skeleton's zero
pose (all local rotations identity) only for the trunk and pelvis, whose zero pose is upright
or straight in every source. Limbs and feet never rely on the zero pose: Bandai and MHAD lay
every bone along one local axis, some MHAD bones even point back along their parent, and no
source's zero pose has the feet flat the way they stand on the floor.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from protocol.messages import SEMANTIC_JOINTS, Skeleton


@dataclass(frozen=True, slots=True)
class SegmentParameters:
    """de Leva's parameters of one segment (fractions of body mass and segment length)."""

    mass: float                 # fraction of total body mass
    com: float                  # CoM from the cranial/proximal endpoint, fraction of length
    r_sagittal: float           # radius of gyration about the antero-posterior axis / length
    r_transverse: float         # about the medio-lateral axis / length
    r_longitudinal: float       # about the long axis / length
    length_m: float             # mean segment length of de Leva's reference subjects, metres


SEGMENTS: tuple[str, ...] = (
    "head", "upper_trunk", "middle_trunk", "lower_trunk",
    "upper_arm", "forearm", "hand", "thigh", "shank", "foot",
)
"""Segment kinds; limbs come in a left and a right copy (``l_thigh``, ``r_thigh``, ...)."""

TRUNK_SEGMENTS: tuple[str, ...] = ("lower_trunk", "middle_trunk", "upper_trunk")
"""The trunk parts from the hips up (lower trunk: mid-hip to omphalion; middle: to xiphion;
upper: to cervicale)."""

DE_LEVA: dict[str, dict[str, SegmentParameters]] = {
    "male": {
        "head": SegmentParameters(0.0694, 0.5976, 0.362, 0.376, 0.312, 0.2429),
        "upper_trunk": SegmentParameters(0.1596, 0.2999, 0.716, 0.454, 0.659, 0.2421),
        "middle_trunk": SegmentParameters(0.1633, 0.4502, 0.482, 0.383, 0.468, 0.2155),
        "lower_trunk": SegmentParameters(0.1117, 0.6115, 0.615, 0.551, 0.587, 0.1457),
        "upper_arm": SegmentParameters(0.0271, 0.5772, 0.285, 0.269, 0.158, 0.2817),
        "forearm": SegmentParameters(0.0162, 0.4574, 0.276, 0.265, 0.121, 0.2689),
        "hand": SegmentParameters(0.0061, 0.7900, 0.628, 0.513, 0.401, 0.0862),
        "thigh": SegmentParameters(0.1416, 0.4095, 0.329, 0.329, 0.149, 0.4222),
        "shank": SegmentParameters(0.0433, 0.4459, 0.255, 0.249, 0.103, 0.4340),
        "foot": SegmentParameters(0.0137, 0.4415, 0.257, 0.245, 0.124, 0.2581),
    },
    "female": {
        "head": SegmentParameters(0.0668, 0.5894, 0.330, 0.359, 0.318, 0.2437),
        "upper_trunk": SegmentParameters(0.1545, 0.2077, 0.746, 0.502, 0.718, 0.2280),
        "middle_trunk": SegmentParameters(0.1465, 0.4512, 0.433, 0.354, 0.415, 0.2053),
        "lower_trunk": SegmentParameters(0.1247, 0.4920, 0.433, 0.402, 0.444, 0.1815),
        "upper_arm": SegmentParameters(0.0255, 0.5754, 0.278, 0.260, 0.148, 0.2751),
        "forearm": SegmentParameters(0.0138, 0.4559, 0.261, 0.257, 0.094, 0.2643),
        "hand": SegmentParameters(0.0056, 0.7474, 0.531, 0.454, 0.335, 0.0780),
        "thigh": SegmentParameters(0.1478, 0.3612, 0.369, 0.364, 0.162, 0.3685),
        "shank": SegmentParameters(0.0481, 0.4416, 0.271, 0.267, 0.093, 0.4323),
        "foot": SegmentParameters(0.0129, 0.4014, 0.299, 0.279, 0.139, 0.2283),
    },
}
"""de Leva (1996) Table 4, per sex. Trunk parts: upper cervicale-xiphion, middle
xiphion-omphalion, lower omphalion-mid-hip; head: vertex-cervicale; hand: wrist-3rd
metacarpal head; foot: heel-toe tip. Masses sum to 1 (female 0.9999, normalised on use)."""

SEXES: tuple[str, ...] = tuple(DE_LEVA)

_TWIST = re.compile(r"roll|twist", re.IGNORECASE)


def trunk_length(sex: str) -> float:
    """Mid-hip to cervicale length of de Leva's reference subjects, metres."""
    table = DE_LEVA[sex]
    return sum(table[name].length_m for name in TRUNK_SEGMENTS)


@dataclass(frozen=True, slots=True, kw_only=True)
class Anatomy:
    """The segments of a skeleton (see the module docstring for the rules).

    Joint indices refer to the skeleton. ``segment[j]`` labels the *body* of joint ``j`` (the
    bones from ``j`` to its children), e.g. ``"l_thigh"`` for the hip joint;
    ``"trunk"`` bodies are split into trunk parts by position (`trunk_part`).
    """

    segment: tuple[str, ...]     # (J,) segment label of each joint's body, "" for end sites
    moving: np.ndarray           # (J,) bool, the joint gets a body with a (free or ball) joint
    hip: tuple[int, int]         # left, right hip joint centre
    shoulder: tuple[int, int]    # left, right shoulder joint centre
    knee: tuple[int, int]
    ankle: tuple[int, int]
    elbow: tuple[int, int]
    wrist: tuple[int, int]
    head: int                    # the semantic head joint
    chest: int                   # the semantic chest joint
    cervicale: int               # first joint of the neck
    spine: tuple[int, ...]       # root ... the wrists' common ancestor (trunk carriers)


def zero_pose(skeleton: Skeleton, offsets: np.ndarray | None = None) -> tuple[np.ndarray, Rotation]:
    """Joint positions and frames of the zero pose (every local rotation identity).

    The root sits at the origin with its rest rotation, so the result is in the world's
    orientation (Z up).

    Returns
    -------
    positions : (J, 3) ndarray
        Metres.
    frames : Rotation
        ``J`` joint frames in the world.
    """
    offsets = np.asarray(skeleton.offsets if offsets is None else offsets, dtype=np.float64)
    rest = Rotation.from_quat(np.asarray(skeleton.rest_rotations), scalar_first=True)
    positions = np.zeros((len(skeleton.parents), 3))
    quats = np.zeros((len(skeleton.parents), 4))
    frames: list[Rotation] = []
    for j, parent in enumerate(skeleton.parents.tolist()):
        if parent < 0:
            frames.append(rest[j])
        else:
            positions[j] = positions[parent] + frames[parent].apply(offsets[j])
            frames.append(frames[parent] * rest[j])
        quats[j] = frames[j].as_quat(scalar_first=True)
    return positions, Rotation.from_quat(quats, scalar_first=True)


def _branch(skeleton: Skeleton, top: int, joint: int) -> list[int]:
    """Joints strictly below ``top`` on the path down to ``joint`` (excluding ``joint``)."""
    path = skeleton.ancestors(joint)
    return list(path[1 : path.index(top)][::-1])


def _proximal(names: tuple[str, ...], branch: list[int], what: str) -> int:
    candidates = [j for j in branch if not _TWIST.search(names[j])]
    if not candidates:
        raise ValueError(f"cannot find the {what}: no joint between the trunk and it")
    return candidates[1] if len(candidates) >= 2 else candidates[0]


def analyse(skeleton: Skeleton) -> Anatomy:
    """Segments, landmarks and rigid small bones of a skeleton (rules in the module docstring).

    Raises
    ------
    ValueError
        If the semantic joints do not form two legs, two arms and a head on the tree (for
        example a knee that is not an ancestor of its ankle), or a hip, knee, ankle,
        shoulder or elbow would get no body (an end site, or below the head or a hand).
    """
    names = tuple(skeleton.joint_names)
    count = len(names)
    children = skeleton.children()
    index = dict(zip(SEMANTIC_JOINTS, np.asarray(skeleton.semantic).tolist(), strict=True))
    for upper, lower in (("lknee", "lankle"), ("rknee", "rankle"),
                         ("lelbow", "lwrist"), ("relbow", "rwrist")):
        if index[upper] not in skeleton.ancestors(index[lower])[1:]:
            raise ValueError(
                f"skeleton {skeleton.name!r}: semantic {upper} ({names[index[upper]]}) is not "
                f"an ancestor of {lower} ({names[index[lower]]})"
            )
    legs_top = skeleton.common_ancestor(index["lknee"], index["rknee"])
    arms_top = skeleton.common_ancestor(index["lwrist"], index["rwrist"])
    head = index["head"]
    if arms_top not in skeleton.ancestors(head)[1:]:
        raise ValueError(
            f"skeleton {skeleton.name!r}: the head ({names[head]}) is not below the joint where "
            f"the arms branch ({names[arms_top]})"
        )
    cervicale = [*_branch(skeleton, arms_top, head), head][0]

    segment = ["trunk"] * count
    hips, shoulders = [], []
    for side in "lr":
        knee, ankle = index[f"{side}knee"], index[f"{side}ankle"]
        elbow, wrist = index[f"{side}elbow"], index[f"{side}wrist"]
        branch = _branch(skeleton, legs_top, knee)
        hip = _proximal(names, branch, f"{side} hip joint")
        hips.append(hip)
        for j in branch[: branch.index(hip)]:
            segment[j] = "lower_trunk"
        for j in [hip, *_branch(skeleton, hip, knee)]:
            segment[j] = f"{side}_thigh"
        for j in [knee, *_branch(skeleton, knee, ankle)]:
            segment[j] = f"{side}_shank"
        for j in skeleton.descendants(ankle):
            segment[j] = f"{side}_foot"
        branch = _branch(skeleton, arms_top, elbow)
        shoulder = _proximal(names, branch, f"{side} shoulder joint")
        shoulders.append(shoulder)
        for j in branch[: branch.index(shoulder)]:
            segment[j] = "upper_trunk"
        for j in [shoulder, *_branch(skeleton, shoulder, elbow)]:
            segment[j] = f"{side}_upper_arm"
        for j in [elbow, *_branch(skeleton, elbow, wrist)]:
            segment[j] = f"{side}_forearm"
        for j in skeleton.descendants(wrist):
            segment[j] = f"{side}_hand"
    for j in skeleton.descendants(cervicale):
        segment[j] = "head"

    moving = np.array([bool(children[j]) for j in range(count)])
    rigid_tops = [head]
    for wrist in (index["lwrist"], index["rwrist"]):
        j = wrist
        while len(children[j]) == 1:
            j = children[j][0]
        rigid_tops.append(j)
    for top in rigid_tops:
        for j in skeleton.descendants(top)[1:]:
            moving[j] = False
    for j in range(count):
        if not children[j]:
            segment[j] = ""
    carried = {"hip": hips, "shoulder": shoulders, "knee": [index["lknee"], index["rknee"]],
               "ankle": [index["lankle"], index["rankle"]],
               "elbow": [index["lelbow"], index["relbow"]]}
    for what, joints in carried.items():
        for j in joints:
            if not moving[j]:
                raise ValueError(
                    f"skeleton {skeleton.name!r}: the {what} ({names[j]}) needs a body, but it "
                    "is an end site or a small bone of a hand or the head"
                )

    spine = tuple(skeleton.ancestors(arms_top)[::-1])
    return Anatomy(
        segment=tuple(segment),
        moving=moving,
        hip=(hips[0], hips[1]),
        shoulder=(shoulders[0], shoulders[1]),
        knee=(index["lknee"], index["rknee"]),
        ankle=(index["lankle"], index["rankle"]),
        elbow=(index["lelbow"], index["relbow"]),
        wrist=(index["lwrist"], index["rwrist"]),
        head=head,
        chest=index["chest"],
        cervicale=cervicale,
        spine=spine,
    )
