"""The semantic joint map: which joint of a skeleton is each of ``SEMANTIC_JOINTS``.

Resolution, per semantic joint, first match wins:

1. a user-supplied map (``{"lwrist": "LeftHand", ...}``; it may name only some joints);
2. the first known naming (`KNOWN_MAPS`, all but the chest) whose joints all exist in the
   skeleton: CMU/HDM05 ASF, Mixamo-like, Berkeley MHAD, ACCAD, CMU BVH (Poser style),
   Bandai-Namco;
3. naming patterns, for skeletons not seen before. Joint names are compared without a
   namespace (``mixamorig:LeftHand`` -> ``LeftHand``), case-insensitively. The side is a
   ``Left``/``L``/``l`` (``Right``/``R``/``r``) prefix, optionally followed by ``_``, ``.``, ``:``
   or a space, or a ``_L``/``_l``/``.L``/``.l`` suffix; the rest (the stem) names the part:

   - wrist: a stem holding ``wrist``, else one starting with ``hand``;
   - ankle: ``ankle``, else a stem starting with ``foot``;
   - elbow: ``elbow``, else ``forearm``, else ``lowerarm``; an ancestor of that side's wrist;
   - knee: ``knee``, else ``shin``, else a stem starting with ``leg``, ``lowerleg`` or
     ``lowleg``; an ancestor of that side's ankle;
   - head: a joint named ``head``, else one whose name starts with ``head``;
   - chest: whatever the names, the spine joint where the two arms branch (the wrists'
     lowest common ancestor): ``thorax`` on CMU/HDM05 ASF skeletons, ``Chest2`` rather than
     ``Chest`` on a spine where the arms branch above a single-child ``Chest``.

   Among several matches the one closest to the root wins (``LeftForeArm`` before
   ``LeftForeArmRoll``, ``LeftHand`` before ``LeftHandIndex1``).

A semantic joint none of these resolves raises `JointMapError`, naming the missing joints and
how to pass a map.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

from protocol.messages import SEMANTIC_JOINTS, Skeleton

from .errors import JointMapError

KNOWN_MAPS: dict[str, dict[str, str]] = {
    "CMU/HDM05 ASF": {
        "lwrist": "lwrist", "rwrist": "rwrist", "lankle": "lfoot", "rankle": "rfoot",
        "head": "head", "lelbow": "lradius", "relbow": "rradius", "lknee": "ltibia",
        "rknee": "rtibia",
    },
    "Mixamo-like": {
        "lwrist": "LeftHand", "rwrist": "RightHand", "lankle": "LeftFoot",
        "rankle": "RightFoot", "head": "Head", "lelbow": "LeftForeArm",
        "relbow": "RightForeArm", "lknee": "LeftLeg", "rknee": "RightLeg",
    },
    "Berkeley MHAD": {
        "lwrist": "LeftHand", "rwrist": "RightHand", "lankle": "LeftFoot",
        "rankle": "RightFoot", "head": "Head", "lelbow": "LeftForeArm",
        "relbow": "RightForeArm", "lknee": "LeftLeg", "rknee": "RightLeg",
    },
    "ACCAD": {
        "lwrist": "LeftHand", "rwrist": "RightHand", "lankle": "LeftFoot",
        "rankle": "RightFoot", "head": "Head", "lelbow": "LeftForeArm",
        "relbow": "RightForeArm", "lknee": "LeftLeg", "rknee": "RightLeg",
    },
    "CMU BVH (Poser)": {
        "lwrist": "lHand", "rwrist": "rHand", "lankle": "lFoot", "rankle": "rFoot",
        "head": "head", "lelbow": "lForeArm", "relbow": "rForeArm", "lknee": "lShin",
        "rknee": "rShin",
    },
    "Bandai-Namco": {
        "lwrist": "Hand_L", "rwrist": "Hand_R", "lankle": "Foot_L", "rankle": "Foot_R",
        "head": "Head", "lelbow": "LowerArm_L", "relbow": "LowerArm_R",
        "lknee": "LowerLeg_L", "rknee": "LowerLeg_R",
    },
}
"""Semantic maps of the namings in the shared data (names without namespace), tried in order;
the chest is not named in them: it is where the arms branch on every skeleton."""

_SUFFIX = re.compile(r"^(?P<stem>.+?)[_.](?P<side>[LlRr])$")
_LONG_PREFIX = re.compile(r"^(?P<side>left|right)[_.: ]?(?P<stem>.+)$", re.IGNORECASE)
_SHORT_PREFIX = re.compile(r"^(?P<side>[LlRr])[_.: ]?(?P<stem>.+)$")


def bare_name(name: str) -> str:
    """A joint name without its namespace (``mixamorig:LeftHand`` -> ``LeftHand``)."""
    return name.rsplit(":", 1)[-1].rsplit("|", 1)[-1]


def _letters(text: str) -> str:
    return re.sub(r"[^a-z0-9]", "", text.lower())


def split_side(name: str) -> tuple[str, str] | None:
    """``("l" | "r", stem)`` for a sided joint name (stem lower-case, letters and digits only).

    A single-letter prefix is ambiguous (``lowerback``), so callers accept it only when the stem
    starts with a body-part word; `split_side` reports it and leaves that test to them.
    """
    bare = bare_name(name)
    for pattern in (_SUFFIX, _LONG_PREFIX, _SHORT_PREFIX):
        found = pattern.match(bare)
        if found:
            return found["side"][0].lower(), _letters(found["stem"])
    return None


_SIDED_RULES: dict[str, tuple[Callable[[str], bool], ...]] = {
    "wrist": (lambda s: "wrist" in s, lambda s: s.startswith("hand")),
    "ankle": (lambda s: "ankle" in s, lambda s: s.startswith("foot")),
    "elbow": (lambda s: "elbow" in s, lambda s: "forearm" in s, lambda s: "lowerarm" in s),
    "knee": (
        lambda s: "knee" in s,
        lambda s: "shin" in s,
        lambda s: s.startswith(("leg", "lowerleg", "lowleg")),
    ),
}
_PART_OF = {
    "lwrist": ("l", "wrist"), "rwrist": ("r", "wrist"), "lankle": ("l", "ankle"),
    "rankle": ("r", "ankle"), "lelbow": ("l", "elbow"), "relbow": ("r", "elbow"),
    "lknee": ("l", "knee"), "rknee": ("r", "knee"),
}


class _Tree:
    """The joints being mapped, walked with `Skeleton`'s tree methods (the skeleton's
    offsets, rest rotations and semantic map are placeholders: they are not known yet)."""

    def __init__(self, names: Sequence[str], parents: np.ndarray) -> None:
        self.names = list(names)
        rest = np.zeros((len(self.names), 4))
        rest[:, 0] = 1.0
        self.skeleton = Skeleton(
            name="", joint_names=tuple(self.names), parents=np.asarray(parents, dtype=np.int32),
            offsets=np.zeros((len(self.names), 3)), rest_rotations=rest,
            semantic=np.zeros(len(SEMANTIC_JOINTS), dtype=np.int32),
        )
        self.depth = self.skeleton.depths().tolist()

    def ancestors(self, joint: int) -> tuple[int, ...]:
        return self.skeleton.ancestors(joint)

    def closest_to_root(self, candidates: list[int]) -> int | None:
        return min(candidates, key=lambda j: (self.depth[j], j)) if candidates else None


def _by_rules(tree: _Tree, semantic: str, found: dict[str, int]) -> int | None:
    if semantic == "head":
        bare = [_letters(bare_name(n)) for n in tree.names]
        exact = [j for j, n in enumerate(bare) if n == "head"]
        starts = [j for j, n in enumerate(bare) if n.startswith("head")]
        return tree.closest_to_root(exact or starts)
    if semantic == "chest":
        wrists = [found.get("lwrist"), found.get("rwrist")]
        if wrists[0] is None or wrists[1] is None:
            return None
        return tree.skeleton.common_ancestor(wrists[0], wrists[1])
    side, part = _PART_OF[semantic]
    stems: dict[int, str] = {}
    for j, name in enumerate(tree.names):
        split = split_side(name)
        if split is not None and split[0] == side:
            stems[j] = split[1]
    allowed = set(stems)
    below = {"elbow": f"{side}wrist", "knee": f"{side}ankle"}.get(part)
    if below is not None and below in found:
        allowed &= set(tree.ancestors(found[below]))
    for rule in _SIDED_RULES[part]:
        matches = [j for j in sorted(allowed) if rule(stems[j])]
        if matches:
            return tree.closest_to_root(matches)
    return None


def parse_joint_map(text: str) -> dict[str, str]:
    """A joint map from ``"lwrist=LeftHand,rwrist:RightHand"`` text (``=`` or ``:``, commas).

    Raises
    ------
    ValueError
        If an item is not ``key=value`` or names an unknown semantic joint.
    """
    result: dict[str, str] = {}
    for item in (part.strip() for part in text.split(",")):
        if not item:
            continue
        key, sep, value = item.partition("=")
        if not sep:
            key, sep, value = item.partition(":")
        if not sep or not key.strip() or not value.strip():
            raise ValueError(
                f"`joint_map` item {item!r} must be semantic=joint, e.g. lwrist=LeftHand"
            )
        result[key.strip()] = value.strip()
    _check_keys(result)
    return result


def _check_keys(joint_map: Mapping[str, str]) -> None:
    unknown = sorted(set(joint_map) - set(SEMANTIC_JOINTS))
    if unknown:
        raise ValueError(
            f"`joint_map` names unknown semantic joints {', '.join(unknown)}; "
            f"known: {' '.join(SEMANTIC_JOINTS)}"
        )


def resolve_semantic(
    names: Sequence[str],
    parents: np.ndarray,
    *,
    joint_map: Mapping[str, str] | None = None,
    source: Path | str = "<skeleton>",
) -> np.ndarray:
    """Indices of ``SEMANTIC_JOINTS`` in a skeleton, ``(10,)`` int32 (see the module docstring).

    Parameters
    ----------
    names : sequence of str
        The skeleton's joint names, parents first.
    parents : (J,) array_like of int
        Parent index of each joint, -1 for the root.
    joint_map : mapping, optional
        Semantic joint -> joint name overrides; may be partial.
    source : path or str
        The file the skeleton came from, for error messages.

    Raises
    ------
    ValueError
        If ``joint_map`` names an unknown semantic joint or a joint the skeleton lacks.
    JointMapError
        If some semantic joints cannot be resolved; the message names them.
    """
    tree = _Tree(names, np.asarray(parents))
    index = {name: j for j, name in enumerate(tree.names)}
    found: dict[str, int] = {}
    if joint_map:
        _check_keys(joint_map)
        for semantic, joint in joint_map.items():
            if joint not in index:
                raise ValueError(
                    f"`joint_map` maps {semantic} to {joint!r}, which {source} does not have; "
                    f"its joints: {', '.join(tree.names)}"
                )
            found[semantic] = index[joint]
    bare_index = {bare_name(name): j for j, name in enumerate(tree.names)}
    for table in KNOWN_MAPS.values():
        if all(joint in bare_index for joint in table.values()):
            for semantic, joint in table.items():
                found.setdefault(semantic, bare_index[joint])
            break
    for semantic in SEMANTIC_JOINTS:
        if semantic not in found:
            resolved = _by_rules(tree, semantic, found)
            if resolved is not None:
                found[semantic] = resolved
    missing = [s for s in SEMANTIC_JOINTS if s not in found]
    if missing:
        example = ",".join(f"{s}=<joint>" for s in missing)
        raise JointMapError(
            source,
            missing,
            f"cannot find the semantic joints {', '.join(missing)} among the joints "
            f"{', '.join(tree.names)}; pass them with joint_map={{'{missing[0]}': '<joint>', ...}} "
            f"to load_clip, or the streamer parameter joint_map={example}",
        )
    return np.array([found[s] for s in SEMANTIC_JOINTS], dtype=np.int32)
