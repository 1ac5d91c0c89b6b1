"""The MuJoCo body of a skeleton: MJCF with de Leva inertias, contact points, pose <-> qpos.

Every joint with children gets a body at the joint's origin, oriented like the skeleton's
joint frame (``pos`` = the joint's offset, ``quat`` = its rest rotation), with a free joint
at the root and a ball joint elsewhere, so that a pose maps straight to ``qpos``: the root's
position and world rotation (``rest_rotations[0] * rotations[0]``), then each ball joint's
local rotation ``rotations[j]`` (wxyz, MuJoCo's order). End sites and the rigid small bones
(fingers, eyes; see `anthropometry`) are sites on their parent's body.

Masses: de Leva's segment mass fractions of the total body mass. Each segment's mass, centre
of mass and inertia go to its *carrier*, the body of the segment whose bones pass closest to
the segment's centre of mass; the segment's other bodies (twist joints, pelvis bones,
clavicles, spare spine links, toes) carry `SHARE` of its mass in proportion to their bone
lengths, and the carrier's centre of mass is moved so that the segment's stays where de Leva
puts it. Limbs use the mean of the two transverse radii of gyration (they differ by a few
per cent and the limb's roll about its axis is unknown from the bones alone); trunk parts
and the head use the antero-posterior and medio-lateral axes of the pelvis.

Two bodies (`BodyConfig.body`):

- ``"actor"``: the skeleton's own bone lengths.
- ``"canonical"``: the same lengths, masses and inertias for every actor (as the method
  prescribes): every bone is scaled so that each segment has de Leva's mean length (the
  thigh, shank, upper arm, forearm and mid-hip-to-cervicale trunk are measured; bones of the
  hand and neck/head scale with the forearm and trunk), the foot has de Leva's length with
  the ball `FOOT_BALL` and the toe tip `FOOT_REACH` of it ahead of the heel on every source
  (some end the foot at the ball: their tip is placed on the ankle-ball line), and root
  positions are
  scaled by the ratio of canonical to actor leg length (thigh + shank), so that a stance foot
  stays still.

Contact points are sites: per foot the heel (behind the ankle on the line of the foot's
first bone, at anthropometric proportions: the ankle sits `FOOT_REACH` of the foot length
from the toe tip) and the ball (the toe joint), each with a ring of 4 points around it
across the foot's axis (`HEEL_HALF_WIDTH` and `FOOT_HALF_WIDTH` of the foot length), and
the toe tip; per side the palm, knee, elbow and shoulder; the pelvis (mid-hip), the chest
and the head. They lie on the bones, because no source's rest pose says how a foot sits
flat on the floor (nor which way its width points, hence a ring: whatever the foot's roll,
two of its points lie across the foot and let the centre of pressure move sideways; a
ring takes its centre's contact weight).
Each point has a surface offset (how far the skin facing the ground is below it, e.g. 7 cm
under the heel point) and a prior weight (feet are the usual support; other points carry
load only when the feet cannot explain the motion). A knee, an elbow or a shoulder knows the
points further down its limb (`BodyModel.contact_below`), which the contact rule counts in
its support whether they move or not.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from protocol.messages import SEMANTIC_JOINTS, Skeleton

from .anthropometry import (
    DE_LEVA,
    SEXES,
    TRUNK_SEGMENTS,
    Anatomy,
    SegmentParameters,
    analyse,
    trunk_length,
    zero_pose,
)
from .mujoco_log import route_warnings

route_warnings()  # a body that provokes MuJoCo warnings must not write MUJOCO_LOG.TXT

BODIES: tuple[str, ...] = ("canonical", "actor")
"""The body modes (see the module docstring)."""

SHARE = 0.1
"""Fraction of a segment's mass carried by its bodies other than the carrier."""

GRAVITY = 9.81
"""Standard gravity of the model, m/s² (along -Z)."""

FOOT_HALF_WIDTH = 0.16
"""Radius of the ball of the foot's contact patch, fraction of the foot length."""

HEEL_HALF_WIDTH = 0.13
"""Radius of the heel's contact patch, fraction of the foot length (a heel is about a
quarter of the foot's length wide)."""

FOOT_REACH = 0.78
"""Fraction of the heel-to-toe length in front of the ankle (anthropometric proportion)."""

FOOT_BALL = 0.51
"""Fraction of the heel-to-toe length from the ankle to the ball (metatarsal heads)."""

MIN_TOE = 0.2
"""Shortest toe bone (ball to tip) that counts as a toe, fraction of ankle to ball."""

_MIN_RADIUS = 0.01
"""Isotropic inertia floor, metres of radius of gyration, so that no moving body is singular."""

MAX_BONE_M = 3.0
"""Longest bone (offset of a non-root joint), metres (the shared data: 0.49 m). Longer ones
are refused: the skeleton is not human, or not in metres."""

MIN_SEGMENT_M = 0.02
"""Shortest thigh, shank, upper arm, forearm (bones along the tree between their joints)
and trunk (mid-hip to cervicale), metres (the shared data: 0.16 m, a forearm)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class BodyConfig:
    """How to build the body of a skeleton."""

    mass_kg: float = 70.0       # total body mass
    sex: str = "male"           # de Leva table: "male" or "female"
    body: str = "canonical"     # "canonical" or "actor" (see module docstring)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.mass_kg) and self.mass_kg > 0):
            raise ValueError(f"`mass_kg` must be > 0, got {self.mass_kg}")
        if self.sex not in SEXES:
            raise ValueError(f"`sex` must be one of {', '.join(SEXES)}, got {self.sex!r}")
        if self.body not in BODIES:
            raise ValueError(f"`body` must be one of {', '.join(BODIES)}, got {self.body!r}")


@dataclass(frozen=True, slots=True)
class ContactPoint:
    """A body point that may touch the ground."""

    name: str                   # e.g. "l_heel"
    joint: int                  # skeleton joint whose body carries it
    position: np.ndarray        # (3,) float64, metres, in that body's frame
    surface: float              # metres from the point down to the skin facing the ground
    prior: float                # regularisation weight (1 for feet, larger elsewhere)
    leader: str                 # the point whose contact weight it shares ("" for itself)


@dataclass(frozen=True, slots=True, kw_only=True)
class BodyModel:
    """A compiled MuJoCo body for one skeleton and the maps between the two."""

    skeleton: Skeleton
    config: BodyConfig
    anatomy: Anatomy
    xml: str                    # the MJCF text
    model: mujoco.MjModel
    offsets: np.ndarray         # (J, 3) float64, metres, the model's bone offsets
    root_scale: float           # factor applied to root positions (1 for the actor body)
    ball_joints: np.ndarray     # (K,) int64, skeleton joint of each ball joint, qpos order
    ball_qpos: np.ndarray       # (K,) int64, qpos address of each ball joint
    ball_dof: np.ndarray        # (K,) int64, dof address of each ball joint
    ball_body: np.ndarray       # (K,) int64, MuJoCo body id of each ball joint
    joint_body: np.ndarray      # (J,) int64, body carrying each skeleton joint (self or
                                # nearest moving ancestor)
    semantic_site: np.ndarray   # (10,) int64, site at each semantic joint
    semantic_ball: np.ndarray   # (10,) int64, ball joint (index into ball_joints) whose torque
                                # represents each semantic joint, -1 for none
    contacts: tuple[ContactPoint, ...]
    contact_site: np.ndarray    # (C,) int64, site id of each contact point
    contact_body: np.ndarray    # (C,) int64, body id of each contact point
    contact_surface: np.ndarray  # (C,) float64, metres
    contact_prior: np.ndarray   # (C,) float64
    contact_leader: np.ndarray  # (C,) int64, point whose contact weight each point takes
    contact_in_subtree: np.ndarray  # (K, C) bool, contact point is on ball joint k's subtree
    contact_below: np.ndarray   # (C, C) bool, [i, j]: point j lies further down point i's limb
    heading_axes: np.ndarray    # (3, 3) float64, columns: forward, left, up in the root frame
    segment_mass: dict[str, float]  # kg per segment instance ("l_thigh", "upper_trunk", ...)

    @property
    def mass_kg(self) -> float:
        """Total body mass, kg."""
        return self.config.mass_kg


_Item = tuple[float, np.ndarray, np.ndarray]
"""A mass contribution to a body: mass (kg), centre of mass and inertia about it (body frame)."""


def _unit(vector: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    norm = float(np.linalg.norm(vector))
    chosen = vector / norm if norm > 1e-6 else fallback / np.linalg.norm(fallback)
    return np.asarray(chosen, dtype=np.float64)


def _perpendicular(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    first = np.cross(axis, helper)
    first /= np.linalg.norm(first)
    return first, np.cross(axis, first)


def _inertia(mass: float, length: float, axes: list[tuple[np.ndarray, float]]) -> np.ndarray:
    """Inertia tensor with radius of gyration ``radius * length`` about each unit axis."""
    tensor = np.zeros((3, 3))
    for axis, radius in axes:
        tensor += mass * (radius * length) ** 2 * np.outer(axis, axis)
    return tensor


def _limb_inertia(
    params: SegmentParameters, mass: float, length: float, axis: np.ndarray
) -> np.ndarray:
    radial = 0.5 * (params.r_sagittal + params.r_transverse)
    first, second = _perpendicular(axis)
    axes = [(first, radial), (second, radial), (axis, params.r_longitudinal)]
    return _inertia(mass, length, axes)


class _Geometry:
    """The model skeleton's bones: per-body (pose-invariant) vectors and the zero pose."""

    def __init__(self, skeleton: Skeleton, anatomy: Anatomy, offsets: np.ndarray) -> None:
        self.skeleton = skeleton
        self.anatomy = anatomy
        self.parents = np.asarray(skeleton.parents)
        self.children = skeleton.children()
        self.offsets = offsets
        self.rest = Rotation.from_quat(np.asarray(skeleton.rest_rotations), scalar_first=True)
        self.positions, self.frames = zero_pose(skeleton, offsets)
        self.chain = skeleton.root_distances(offsets)
        hips = self.positions[list(anatomy.hip)]
        self.midhip = hips.mean(axis=0)
        self.cervicale = self.positions[anatomy.cervicale]
        self.up = _unit(self.cervicale - self.midhip, np.array([0.0, 0.0, 1.0]))
        left = hips[0] - hips[1]
        self.left = _unit(left - np.dot(left, self.up) * self.up, np.cross(self.up, [1.0, 0, 0]))
        self.forward = np.cross(self.left, self.up)
        self.trunk_length = float(np.linalg.norm(self.cervicale - self.midhip))

    def carrier(self, joint: int) -> int:
        """The joint itself if it has a body, else its nearest ancestor with one."""
        return next(j for j in self.skeleton.ancestors(joint) if self.anatomy.moving[j])

    def local(self, body: int, point: np.ndarray) -> np.ndarray:
        """A zero-pose world point in the frame of ``body``'s joint."""
        return np.asarray(self.frames[body].inv().apply(point - self.positions[body]))

    def local_direction(self, body: int, vector: np.ndarray) -> np.ndarray:
        return np.asarray(self.frames[body].inv().apply(vector))

    def incoming(self, joint: int) -> np.ndarray:
        """Unit direction of the bone into ``joint``, in the joint's own frame."""
        fallback = self.local_direction(joint, -self.up)
        if self.parents[joint] < 0:
            return fallback
        return _unit(self.rest[joint].inv().apply(self.offsets[joint]), fallback)

    def path(self, a: int, b: int) -> list[int]:
        """``a`` and the joints below it on the way to ``b`` (excluding ``b``)."""
        chain = self.skeleton.ancestors(b)
        return list(chain[1 : chain.index(a) + 1][::-1])

    def length(self, a: int, b: int) -> float:
        """Bone length along the tree from ``a`` down to its descendant ``b``."""
        return float(self.chain[b] - self.chain[a])

    def bone_midpoint(self, joint: int) -> np.ndarray:
        """Mean of the midpoints of a body's bones, in its frame."""
        kids = self.children[joint]
        if not kids:
            return np.zeros(3)
        return np.asarray(0.5 * np.mean([self.offsets[k] for k in kids], axis=0))

    def bone_length(self, joint: int) -> float:
        return max(sum(float(np.linalg.norm(self.offsets[k])) for k in self.children[joint]), 0.01)

    def spread(self, joint: int) -> np.ndarray:
        """Mean position of a joint's descendants relative to it, in its frame (zero pose)."""
        below = list(self.skeleton.descendants(joint)[1:])
        if not below:
            return np.zeros(3)
        return self.local(joint, self.positions[below].mean(axis=0))

    def hand_axis(self, side: int) -> np.ndarray:
        wrist = self.anatomy.wrist[side]
        return _unit(self.spread(wrist), self.incoming(wrist))

    def foot(self, side: int) -> tuple[int, int]:
        """The toe tip (furthest end site below the ankle) and ball (toe joint, or the tip)."""
        ankle = self.anatomy.ankle[side]
        below = self.skeleton.descendants(ankle)[1:]
        leaves = [j for j in below if not self.children[j]]
        if not leaves:
            return ankle, ankle
        tip = max(leaves, key=lambda j: self.chain[j])
        on_path = [j for j in self.skeleton.ancestors(tip) if j in below and self.children[j]]
        return tip, (on_path[-1] if on_path else tip)

    def has_toe(self, side: int) -> bool:
        """The foot has a toe bone (ball to tip at least `MIN_TOE` of ankle to ball); some
        sources end the foot at the ball (CMU BVH ``lFoot_end``, Bandai ``Toes_L``)."""
        ankle = self.anatomy.ankle[side]
        tip, ball = self.foot(side)
        return ball != tip and self.length(ball, tip) >= MIN_TOE * self.length(ankle, ball)

    def foot_line(self, side: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """The foot along its first bone, in the ankle's frame: unit axis, heel point, ball
        point, and heel-to-toe length (the ankle-to-toe-tip bones are `FOOT_REACH` of it,
        the ankle-to-ball bones `FOOT_BALL` when the foot ends at the ball)."""
        ankle = self.anatomy.ankle[side]
        tip, ball = self.foot(side)
        path = self.path(ankle, tip) if tip != ankle else [ankle]
        first = path[1] if len(path) > 1 else tip
        axis = _unit(self.offsets[first], self.incoming(ankle))
        if self.has_toe(side):
            length = max(self.length(ankle, tip), 0.05) / FOOT_REACH
            ball_point = self.local(ankle, self.positions[ball])
        else:
            length = max(self.length(ankle, tip), 0.05 * FOOT_BALL / FOOT_REACH) / FOOT_BALL
            ball_point = (FOOT_BALL * length * axis if tip == ankle
                          else self.local(ankle, self.positions[tip]))
        return axis, -(1.0 - FOOT_REACH) * length * axis, ball_point, length

    def toe_tip(self, side: int) -> tuple[int, np.ndarray]:
        """The toe tip: its body joint and position in that body's frame; on a foot that ends
        at the ball, a point `FOOT_REACH` of the foot length ahead of the ankle, through the
        ball, on the ankle's body."""
        ankle = self.anatomy.ankle[side]
        tip, _ = self.foot(side)
        if self.has_toe(side):
            body = self.carrier(tip)
            return body, self.local(body, self.positions[tip])
        axis, _, ball, length = self.foot_line(side)
        return ankle, FOOT_REACH * length * _unit(ball, axis)


def _check_bones(skeleton: Skeleton) -> None:
    """Refuse (``ValueError``) a bone longer than `MAX_BONE_M`."""
    with np.errstate(over="ignore"):
        bones = np.linalg.norm(np.asarray(skeleton.offsets)[1:], axis=1)
    if bones.size and float(bones.max()) > MAX_BONE_M:
        j = int(np.argmax(bones)) + 1
        raise ValueError(
            f"skeleton {skeleton.name!r}: the bone to {skeleton.joint_names[j]} is "
            f"{bones[j - 1]:.4g} m, at most {MAX_BONE_M} m (offsets are in metres)"
        )


def _check_segments(geo: _Geometry) -> None:
    """Refuse (``ValueError``) a limb segment or trunk shorter than `MIN_SEGMENT_M` on the
    skeleton's own offsets, before anything is scaled by them."""
    skeleton, anatomy = geo.skeleton, geo.anatomy
    segments = {"trunk": geo.trunk_length}
    for side, prefix in enumerate("lr"):
        for kind, (a, b) in {
            "thigh": (anatomy.hip[side], anatomy.knee[side]),
            "shank": (anatomy.knee[side], anatomy.ankle[side]),
            "upper_arm": (anatomy.shoulder[side], anatomy.elbow[side]),
            "forearm": (anatomy.elbow[side], anatomy.wrist[side]),
        }.items():
            segments[f"{prefix}_{kind}"] = geo.length(a, b)
    for name, length in segments.items():
        if not length >= MIN_SEGMENT_M:
            raise ValueError(
                f"skeleton {skeleton.name!r}: the {name} is {length:.4g} m long, "
                f"at least {MIN_SEGMENT_M} m"
            )


def _canonical_offsets(geo: _Geometry, sex: str) -> tuple[np.ndarray, float]:
    """Bone offsets scaled to de Leva's mean segment lengths, and the root position scale,
    from the geometry of the skeleton's own offsets."""
    skeleton, anatomy = geo.skeleton, geo.anatomy
    table = DE_LEVA[sex]
    trunk = trunk_length(sex) / max(geo.trunk_length, 1e-3)
    scale_of = {"trunk": trunk, "lower_trunk": trunk, "upper_trunk": trunk, "head": trunk}
    legs = []
    for side, prefix in enumerate("lr"):
        limbs = {
            "thigh": (anatomy.hip[side], anatomy.knee[side]),
            "shank": (anatomy.knee[side], anatomy.ankle[side]),
            "upper_arm": (anatomy.shoulder[side], anatomy.elbow[side]),
            "forearm": (anatomy.elbow[side], anatomy.wrist[side]),
        }
        measured = {kind: max(geo.length(a, b), 1e-3) for kind, (a, b) in limbs.items()}
        for kind, length in measured.items():
            scale_of[f"{prefix}_{kind}"] = table[kind].length_m / length
        scale_of[f"{prefix}_hand"] = scale_of[f"{prefix}_forearm"]
        legs.append(measured["thigh"] + measured["shank"])
    offsets = np.array(skeleton.offsets, dtype=np.float64)
    for j, parent in enumerate(skeleton.parents.tolist()):
        if parent >= 0 and not anatomy.segment[parent].endswith("_foot"):
            offsets[j] *= scale_of[anatomy.segment[parent]]
    for side in range(2):
        for j, factor in _foot_scales(geo, side, table["foot"].length_m).items():
            offsets[j] *= factor
    root_scale = (table["thigh"].length_m + table["shank"].length_m) / float(np.mean(legs))
    return offsets, root_scale


def _foot_scales(geo: _Geometry, side: int, length_m: float) -> dict[int, float]:
    """Scale of the bone into each joint below the ankle, so that every source's foot has
    the canonical proportions: ankle to ball `FOOT_BALL`, ankle to toe tip `FOOT_REACH` of
    ``length_m`` (on a foot without toes, its bones end at the ball)."""
    ankle = geo.anatomy.ankle[side]
    tip, ball = geo.foot(side)
    below = geo.skeleton.descendants(ankle)[1:]
    if not geo.has_toe(side):
        factor = FOOT_BALL * length_m / max(geo.length(ankle, tip), 1e-3)
        return dict.fromkeys(below, factor)
    toes = set(geo.skeleton.descendants(ball)[1:])
    to_ball = FOOT_BALL * length_m / max(geo.length(ankle, ball), 1e-3)
    to_tip = (FOOT_REACH - FOOT_BALL) * length_m / max(geo.length(ball, tip), 1e-3)
    return {j: to_tip if j in toes else to_ball for j in below}


def _mass_sum(sex: str) -> float:
    table = DE_LEVA[sex]
    limbs = ("upper_arm", "forearm", "hand", "thigh", "shank", "foot")
    return table["head"].mass + sum(table[k].mass for k in TRUNK_SEGMENTS) + 2 * sum(
        table[k].mass for k in limbs
    )


def _share(
    geo: _Geometry, items: dict[int, list[_Item]], bodies: list[int], mass: float
) -> list[float]:
    """Spread ``mass`` over ``bodies`` by bone length, at their bone midpoints."""
    if not bodies:
        return []
    lengths = np.array([geo.bone_length(j) for j in bodies])
    parts: list[float] = (mass * lengths / float(lengths.sum())).tolist()
    for j, part, length in zip(bodies, parts, lengths.tolist(), strict=True):
        radius = 0.3 * max(length, 0.02)
        items[j].append((part, geo.bone_midpoint(j), part * radius**2 * np.eye(3)))
    return parts


def _place_chain(
    geo: _Geometry, items: dict[int, list[_Item]], params: SegmentParameters, mass: float,
    a: int, b: int, length: float | None,
) -> None:
    """A limb segment from joint ``a`` to ``b``, its CoM at de Leva's fraction along the bones.

    The carrier is the body whose bone holds that point; the CoM moves along the carrier's
    bone (within it) so that the segment's, shares included, stays at de Leva's fraction.
    """
    path = geo.path(a, b)
    bones = [geo.offsets[n] for n in [*path[1:], b]]
    lengths = np.array([float(np.linalg.norm(v)) for v in bones])
    ends = np.cumsum(lengths)
    total = float(ends[-1])
    where = params.com * total
    carrier = min(int(np.searchsorted(ends, where - 1e-12)), len(path) - 1) if total > 0 else 0
    others = [k for k in range(len(path)) if k != carrier]
    parts = _share(geo, items, [path[k] for k in others], SHARE * mass if others else 0.0)
    own = mass - sum(parts)
    moment = sum(
        part * float(ends[k] - 0.5 * lengths[k]) for k, part in zip(others, parts, strict=True)
    )
    start = float(ends[carrier] - lengths[carrier])
    along = float(np.clip((mass * where - moment) / own, start, ends[carrier]))
    joint = path[carrier]
    axis = _unit(bones[carrier], geo.incoming(joint))
    inertia = _limb_inertia(params, own, length if length is not None else total, axis)
    items[joint].append((own, axis * (along - start), inertia))


def _place_at(
    geo: _Geometry, items: dict[int, list[_Item]], carrier: int, members: list[int],
    mass: float, com: np.ndarray, inertia: np.ndarray,
) -> None:
    """A segment carried by one body (CoM and inertia given in its frame), the rest shared."""
    others = [j for j in members if j != carrier]
    own = mass - sum(_share(geo, items, others, SHARE * mass if others else 0.0))
    items[carrier].append((own, com, inertia * (own / mass)))


def _segment_items(
    geo: _Geometry, config: BodyConfig
) -> tuple[dict[int, list[_Item]], dict[str, float], dict[str, np.ndarray]]:
    """Mass contributions per body, mass per segment, and the head/palm points for contacts."""
    anatomy = geo.anatomy
    table = DE_LEVA[config.sex]
    scale = config.mass_kg / _mass_sum(config.sex)
    canonical = config.body == "canonical"
    labels = anatomy.segment
    moving = anatomy.moving
    items: dict[int, list[_Item]] = {j: [] for j in range(len(labels)) if moving[j]}
    masses: dict[str, float] = {}
    points: dict[str, np.ndarray] = {}

    def members(name: str) -> list[int]:
        return [j for j in range(len(labels)) if moving[j] and labels[j] == name]

    for side, prefix in enumerate("lr"):
        limbs = (
            ("thigh", anatomy.hip[side], anatomy.knee[side]),
            ("shank", anatomy.knee[side], anatomy.ankle[side]),
            ("upper_arm", anatomy.shoulder[side], anatomy.elbow[side]),
            ("forearm", anatomy.elbow[side], anatomy.wrist[side]),
        )
        for kind, a, b in limbs:
            mass = table[kind].mass * scale
            masses[f"{prefix}_{kind}"] = mass
            _place_chain(geo, items, table[kind], mass, a, b,
                         table[kind].length_m if canonical else None)

        params = table["hand"]
        wrist = anatomy.wrist[side]
        carrier = geo.carrier(wrist)
        forearm = geo.length(anatomy.elbow[side], wrist)
        ratio = params.length_m / table["forearm"].length_m
        length = params.length_m if canonical else forearm * ratio
        axis = geo.hand_axis(side)
        mass = params.mass * scale
        masses[f"{prefix}_hand"] = mass
        _place_at(geo, items, carrier, members(f"{prefix}_hand"), mass,
                  params.com * length * axis, _limb_inertia(params, mass, length, axis))
        points[f"{prefix}_palm"] = 0.5 * length * axis

        params = table["foot"]
        ankle = anatomy.ankle[side]
        axis, heel, _, span = geo.foot_line(side)
        length = params.length_m if canonical else span
        mass = params.mass * scale
        masses[f"{prefix}_foot"] = mass
        _place_at(geo, items, ankle, members(f"{prefix}_foot"), mass,
                  heel + params.com * span * axis, _limb_inertia(params, mass, length, axis))

    fractions = np.cumsum([0.0] + [table[k].length_m for k in TRUNK_SEGMENTS])
    fractions /= trunk_length(config.sex)
    trunk_bodies = [
        j for j in range(len(labels))
        if moving[j] and labels[j] in ("trunk", "lower_trunk", "upper_trunk")
    ]
    part_of = {}
    for j in trunk_bodies:
        if labels[j] != "trunk":
            part_of[j] = labels[j]
            continue
        midpoint = geo.positions[j] + geo.frames[j].apply(geo.bone_midpoint(j))
        u = float(np.dot(midpoint - geo.midhip, geo.up)) / max(geo.trunk_length, 1e-6)
        part = int(np.clip(np.searchsorted(fractions, u, side="right") - 1, 0, 2))
        part_of[j] = TRUNK_SEGMENTS[part]
    spine = [j for j in anatomy.spine if moving[j]]
    full = trunk_length(config.sex) if canonical else geo.trunk_length
    for part, kind in enumerate(TRUNK_SEGMENTS):
        params = table[kind]
        caudal = geo.midhip + fractions[part] * geo.trunk_length * geo.up
        cranial = geo.midhip + fractions[part + 1] * geo.trunk_length * geo.up
        com = cranial + params.com * (caudal - cranial)
        mass = params.mass * scale
        masses[kind] = mass
        inertia = _inertia(mass, (fractions[part + 1] - fractions[part]) * full, [
            (geo.forward, params.r_sagittal), (geo.left, params.r_transverse),
            (geo.up, params.r_longitudinal),
        ])
        carrier = min(spine, key=lambda j: _bone_distance(geo, j, com))
        rotation = geo.frames[carrier].as_matrix()
        _place_at(geo, items, carrier, [j for j in trunk_bodies if part_of[j] == kind], mass,
                  geo.local(carrier, com), rotation.T @ inertia @ rotation)

    params = table["head"]
    head = geo.carrier(anatomy.head)
    reach = geo.spread(head)
    length = params.length_m if canonical else (
        geo.trunk_length * params.length_m / trunk_length(config.sex)
    )
    skull = float(np.linalg.norm(reach))
    if skull < 0.03:
        skull = 0.5 * length
    axis = _unit(reach, geo.incoming(head))
    side_axis = geo.local_direction(head, geo.left)
    side_axis = _unit(side_axis - np.dot(side_axis, axis) * axis, _perpendicular(axis)[0])
    mass = params.mass * scale
    masses["head"] = mass
    inertia = _inertia(mass, length, [
        (np.cross(side_axis, axis), params.r_sagittal), (side_axis, params.r_transverse),
        (axis, params.r_longitudinal),
    ])
    _place_at(geo, items, head, members("head"), mass, 0.4 * skull * axis, inertia)
    points["head"] = 0.4 * skull * axis
    return items, masses, points


def _bone_distance(geo: _Geometry, joint: int, point: np.ndarray) -> float:
    """Distance from a zero-pose point to the nearest bone of a body."""
    a = geo.positions[joint]
    best = float(np.linalg.norm(point - a))
    for k in geo.children[joint]:
        span = geo.positions[k] - a
        denom = float(np.dot(span, span))
        t = 0.0 if denom < 1e-12 else float(np.clip(np.dot(point - a, span) / denom, 0.0, 1.0))
        best = min(best, float(np.linalg.norm(point - (a + t * span))))
    return best


OTHER_PRIOR = 30.0
"""Regularisation weight of non-foot contact points relative to foot points."""

_CONTACT_SURFACE = {
    "heel": 0.07, "ball": 0.02, "toe": 0.02, "palm": 0.03, "knee": 0.05, "elbow": 0.04,
    "shoulder": 0.06, "pelvis": 0.10, "chest": 0.10, "head": 0.09,
}
"""Metres from each kind of contact point down to the skin that touches the ground."""

_FOOT_KINDS = frozenset({"heel", "ball", "toe"})


def _contact_points(
    geo: _Geometry, points: dict[str, np.ndarray]
) -> list[tuple[str, int, np.ndarray, str, str]]:
    """(name, body joint, point in that body's frame, kind, leader) of every contact point."""
    anatomy = geo.anatomy
    result: list[tuple[str, int, np.ndarray, str, str]] = []
    for side, prefix in enumerate("lr"):
        ankle = anatomy.ankle[side]
        axis, heel, ball, length = geo.foot_line(side)
        for part, centre, half_width in (("heel", heel, HEEL_HALF_WIDTH),
                                         ("ball", ball, FOOT_HALF_WIDTH)):
            result.append((f"{prefix}_{part}", ankle, centre, part, ""))
            for k, direction in enumerate(_perpendicular(axis)):
                for sign in (1.0, -1.0):
                    result.append((f"{prefix}_{part}_{'ab'[k]}{'+-'[sign < 0]}", ankle,
                                   centre + sign * half_width * length * direction, part,
                                   f"{prefix}_{part}"))
        tip_body, tip = geo.toe_tip(side)
        result.append((f"{prefix}_toe", tip_body, tip, "toe", ""))
        wrist = geo.carrier(anatomy.wrist[side])
        result += [
            (f"{prefix}_palm", wrist, points[f"{prefix}_palm"], "palm", ""),
            (f"{prefix}_knee", anatomy.knee[side], np.zeros(3), "knee", ""),
            (f"{prefix}_elbow", anatomy.elbow[side], np.zeros(3), "elbow", ""),
            (f"{prefix}_shoulder", anatomy.shoulder[side], np.zeros(3), "shoulder", ""),
        ]
    chest = geo.carrier(anatomy.chest)
    result += [
        ("pelvis", 0, geo.local(0, geo.midhip), "pelvis", ""),
        ("chest", chest, geo.local(chest, geo.positions[anatomy.chest]), "chest", ""),
        ("head", geo.carrier(anatomy.head), points["head"], "head", ""),
    ]
    return result


def _limb_below(skeleton: Skeleton, anatomy: Anatomy,
                contacts: list[ContactPoint]) -> np.ndarray:
    """(C, C) bool: ``[i, j]`` where point i is on a limb above its end (a knee, an elbow, a
    shoulder) and point j's joint descends from i's (the knee's foot points, the elbow's
    palm). Neither the trunk (the joints above both ankles or both wrists) nor the points
    of a foot or a hand among themselves: whether the toe tip has a joint of its own
    depends on the source's skeleton."""
    limb: set[int] = set()
    trunk: set[int] = set()
    for left, right in (anatomy.ankle, anatomy.wrist):
        limb |= set(skeleton.ancestors(left)[1:]) | set(skeleton.ancestors(right)[1:])
        trunk |= set(skeleton.ancestors(left)) & set(skeleton.ancestors(right))
    above = limb - trunk
    chains = [set(skeleton.ancestors(c.joint)) for c in contacts]
    return np.array([[a.joint in above and a.joint != b.joint and a.joint in chain
                      for b, chain in zip(contacts, chains, strict=True)] for a in contacts],
                    dtype=bool)


def _combine(items: list[_Item]) -> _Item:
    total = sum(m for m, _, _ in items)
    com = np.sum([m * x for m, x, _ in items], axis=0) / total
    inertia = total * _MIN_RADIUS**2 * np.eye(3)
    for m, x, tensor in items:
        d = x - com
        inertia = inertia + tensor + m * (np.dot(d, d) * np.eye(3) - np.outer(d, d))
    return float(total), com, inertia

def _fmt(values: np.ndarray | list[float] | tuple[float, ...]) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


def _write_mjcf(
    geo: _Geometry, inertials: dict[int, _Item], sites: dict[int, list[tuple[str, np.ndarray]]]
) -> str:
    skeleton = geo.skeleton
    lines = [
        f"<mujoco model={quoteattr('torquematch ' + skeleton.name)}>",
        '  <compiler angle="radian" inertiafromgeom="false"/>',
        f'  <option gravity="0 0 {-GRAVITY:g}">',
        '    <flag contact="disable"/>',
        "  </option>",
        "  <worldbody>",
    ]

    open_bodies: list[int] = []  # the bodies enclosing the next one, outermost first
    for j in skeleton.preorder():
        if not geo.anatomy.moving[j]:
            continue
        while open_bodies and open_bodies[-1] != geo.parents[j]:
            open_bodies.pop()
            lines.append(f"{'  ' * (2 + len(open_bodies))}</body>")
        pad = "  " * (2 + len(open_bodies))
        open_bodies.append(j)
        name = quoteattr(skeleton.joint_names[j])
        pos = geo.offsets[j] if geo.parents[j] >= 0 else np.zeros(3)
        rest = np.asarray(skeleton.rest_rotations[j], dtype=np.float64)
        lines.append(f'{pad}<body name={name} pos="{_fmt(pos)}" quat="{_fmt(rest)}">')
        if geo.parents[j] < 0:
            lines.append(f'{pad}  <freejoint name="root"/>')
        else:
            lines.append(f'{pad}  <joint name={name} type="ball"/>')
        mass, com, inertia = inertials[j]
        full = [inertia[0, 0], inertia[1, 1], inertia[2, 2],
                inertia[0, 1], inertia[0, 2], inertia[1, 2]]
        lines.append(
            f'{pad}  <inertial pos="{_fmt(com)}" mass="{mass:.9g}" fullinertia="{_fmt(full)}"/>'
        )
        for k in geo.children[j]:
            end = geo.local(j, geo.positions[k])
            if np.linalg.norm(end) > 1e-4:
                lines.append(
                    f'{pad}  <geom type="capsule" fromto="0 0 0 {_fmt(end)}" size="0.02" '
                    'contype="0" conaffinity="0" group="1"/>'
                )
        for site, where in sites.get(j, []):
            lines.append(f'{pad}  <site name={quoteattr(site)} pos="{_fmt(where)}" size="0.01"/>')
    while open_bodies:
        open_bodies.pop()
        lines.append(f"{'  ' * (2 + len(open_bodies))}</body>")
    lines += ["  </worldbody>", "</mujoco>", ""]
    return "\n".join(lines)


def build_body(skeleton: Skeleton, config: BodyConfig | None = None) -> BodyModel:
    """The MuJoCo body of ``skeleton`` (see the module docstring).

    Raises
    ------
    ValueError
        Before any MuJoCo work, if the skeleton fails `Skeleton.check` (size, depth, tree,
        finite numbers, names), its semantic joints do not form a humanoid (see
        `anthropometry.analyse`), or a bone or segment is out of `MAX_BONE_M` /
        `MIN_SEGMENT_M`; after, if MuJoCo rejects the model.
    """
    config = BodyConfig() if config is None else config
    skeleton.check()
    skeleton = dataclasses.replace(
        skeleton,
        parents=np.array(skeleton.parents, dtype=np.int32),
        offsets=np.array(skeleton.offsets, dtype=np.float64),
        rest_rotations=np.array(skeleton.rest_rotations, dtype=np.float64),
        semantic=np.array(skeleton.semantic, dtype=np.int32),
    )
    _check_bones(skeleton)
    anatomy = analyse(skeleton)
    geo = _Geometry(skeleton, anatomy, np.asarray(skeleton.offsets))
    _check_segments(geo)
    if config.body == "canonical":
        offsets, root_scale = _canonical_offsets(geo, config.sex)
        geo = _Geometry(skeleton, anatomy, offsets)
    else:
        offsets, root_scale = np.array(skeleton.offsets), 1.0
    items, masses, points = _segment_items(geo, config)
    inertials = {j: _combine(parts) for j, parts in items.items()}

    sites: dict[int, list[tuple[str, np.ndarray]]] = {}
    for j, name in enumerate(skeleton.joint_names):
        if not anatomy.moving[j]:
            carrier = geo.carrier(j)
            sites.setdefault(carrier, []).append((name, geo.local(carrier, geo.positions[j])))
    for name, j in zip(SEMANTIC_JOINTS, skeleton.semantic.tolist(), strict=True):
        carrier = geo.carrier(j)
        sites.setdefault(carrier, []).append(
            (f"semantic_{name}", geo.local(carrier, geo.positions[j]))
        )
    contacts = []
    for name, joint, where, kind, leader in _contact_points(geo, points):
        sites.setdefault(joint, []).append((f"contact_{name}", where))
        prior = 1.0 if kind in _FOOT_KINDS else OTHER_PRIOR
        contacts.append(ContactPoint(name, joint, where, _CONTACT_SURFACE[kind], prior, leader))

    names_of_contacts = [c.name for c in contacts]
    xml = _write_mjcf(geo, inertials, sites)
    try:
        model = mujoco.MjModel.from_xml_string(xml)
    except ValueError as error:
        raise ValueError(f"skeleton {skeleton.name!r}: MuJoCo rejects its body: {error}") from error

    def find(kind: mujoco.mjtObj, name: str) -> int:
        return int(mujoco.mj_name2id(model, kind, name))

    names = skeleton.joint_names
    balls = [j for j in range(len(names)) if anatomy.moving[j] and geo.parents[j] >= 0]
    joint_ids = [find(mujoco.mjtObj.mjOBJ_JOINT, names[j]) for j in balls]
    order = np.argsort([int(model.jnt_qposadr[i]) for i in joint_ids], kind="stable")
    balls = [balls[i] for i in order]
    joint_ids = [joint_ids[i] for i in order]
    ball_index = {j: k for k, j in enumerate(balls)}
    ball_body = np.array([find(mujoco.mjtObj.mjOBJ_BODY, names[j]) for j in balls], dtype=np.int64)
    contact_body = np.array(
        [find(mujoco.mjtObj.mjOBJ_BODY, names[c.joint]) for c in contacts], dtype=np.int64
    )
    in_subtree = np.zeros((len(balls), len(contacts)), dtype=bool)
    for c, contact in enumerate(contacts):
        chain = set(skeleton.ancestors(contact.joint))
        in_subtree[:, c] = [j in chain for j in balls]
    root_rotation = geo.frames[0].as_matrix()
    return BodyModel(
        skeleton=skeleton,
        config=config,
        anatomy=anatomy,
        xml=xml,
        model=model,
        offsets=offsets,
        root_scale=float(root_scale),
        ball_joints=np.array(balls, dtype=np.int64),
        ball_qpos=np.array([model.jnt_qposadr[i] for i in joint_ids], dtype=np.int64),
        ball_dof=np.array([model.jnt_dofadr[i] for i in joint_ids], dtype=np.int64),
        ball_body=ball_body,
        joint_body=np.array(
            [find(mujoco.mjtObj.mjOBJ_BODY, names[geo.carrier(j)]) for j in range(len(names))],
            dtype=np.int64,
        ),
        semantic_site=np.array(
            [find(mujoco.mjtObj.mjOBJ_SITE, f"semantic_{n}") for n in SEMANTIC_JOINTS],
            dtype=np.int64,
        ),
        semantic_ball=np.array(
            [ball_index.get(geo.carrier(j), -1) for j in skeleton.semantic.tolist()],
            dtype=np.int64,
        ),
        contacts=tuple(contacts),
        contact_site=np.array(
            [find(mujoco.mjtObj.mjOBJ_SITE, f"contact_{c.name}") for c in contacts], dtype=np.int64
        ),
        contact_body=contact_body,
        contact_surface=np.array([c.surface for c in contacts]),
        contact_prior=np.array([c.prior for c in contacts]),
        contact_leader=np.array(
            [names_of_contacts.index(c.leader or c.name) for c in contacts], dtype=np.int64
        ),
        contact_in_subtree=in_subtree,
        contact_below=_limb_below(skeleton, anatomy, contacts),
        heading_axes=root_rotation.T @ np.column_stack([geo.forward, geo.left, geo.up]),
        segment_mass=masses,
    )


def qpos_from_poses(
    body: BodyModel, root_positions: np.ndarray, rotations: np.ndarray
) -> np.ndarray:
    """MuJoCo ``qpos`` of poses on the body's skeleton, vectorised over frames.

    Parameters
    ----------
    root_positions : (T, 3) array_like
        Metres, world frame (scaled by `BodyModel.root_scale`).
    rotations : (T, J, 4) array_like
        Local joint rotations, wxyz.

    Returns
    -------
    (T, nq) ndarray
        Root position and world rotation, then each ball joint's rotation.

    Raises
    ------
    ValueError
        If the shapes do not match the skeleton.
    """
    root_positions, rotations = body.skeleton.pose_arrays(root_positions, rotations)
    frames = rotations.shape[0]
    qpos = np.empty((frames, body.model.nq))
    qpos[:, 0:3] = root_positions * body.root_scale
    rest = Rotation.from_quat(body.skeleton.rest_rotations[0], scalar_first=True)
    if frames:
        root = rest * Rotation.from_quat(rotations[:, 0], scalar_first=True)
        qpos[:, 3:7] = root.as_quat(scalar_first=True)
    columns = body.ball_qpos[:, None] + np.arange(4)
    qpos[:, columns] = rotations[:, body.ball_joints]
    return qpos


def poses_from_qpos(body: BodyModel, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Root positions ``(T, 3)`` and local rotations ``(T, J, 4)`` of MuJoCo ``qpos`` ``(T, nq)``.

    Joints without a ball joint (end sites, rigid small bones) get the identity rotation.
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != body.model.nq:
        raise ValueError(f"`qpos` must have shape (T, {body.model.nq}), got {qpos.shape}")
    frames, joints = qpos.shape[0], len(body.skeleton.joint_names)
    rotations = np.zeros((frames, joints, 4))
    rotations[:, :, 0] = 1.0
    rest = Rotation.from_quat(body.skeleton.rest_rotations[0], scalar_first=True)
    if frames:
        root = rest.inv() * Rotation.from_quat(qpos[:, 3:7], scalar_first=True)
        rotations[:, 0] = root.as_quat(scalar_first=True)
    columns = body.ball_qpos[:, None] + np.arange(4)
    rotations[:, body.ball_joints] = qpos[:, columns]
    return qpos[:, 0:3] / body.root_scale, rotations
