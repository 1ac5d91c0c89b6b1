"""Acclaim ASF (skeleton) and AMC (motion), as written by CMU and HDM05, into a `Motion`.

How the file's conventions become the project's (see `motion` for the glossary):

- Lengths are in the ASF's unit: ``:units length L`` means metres = value * 0.0254 / L (CMU and
  HDM05 use L = 0.45); angles in ``:units angle`` (``deg`` or ``rad``; an AMC ``:RADIANS`` /
  ``:DEGREES`` line wins). ``units`` given to the reader replace the ASF's length unit.
- World-aligned joints: joint ``j`` sits at the *start* of bone ``j`` (the end of its parent
  bone) and its local rotation is ``q = C * M * C^-1``, with ``C`` the bone's ``axis``
  (extrinsic, in the axis order given, e.g. ``XYZ``) and ``M`` the AMC values of its ``dof``
  list composed extrinsically in the order listed (``rx ry rz`` -> ``Rz * Ry * Rx``). Rest
  orientations are then identity and a joint's offset is its parent bone's
  ``direction * length``, so ASF rotations compare with BVH ones of similar poses.
- The root is joint ``root`` (AMC channels in its ``order``, rotation composed in its
  ``axis`` order, ``C`` from its ``orientation``); its AMC translation is absolute (the
  ASF ``position`` is not added, as in CMU's own viewer). It gets the rest rotation
  `Y_UP_TO_Z_UP`.
- The end of every leaf bone (head top, toes, fingers, thumbs) is an end-site joint
  ``<bone>_end``. Bones without dofs (``lhipjoint``) are joints whose rotation stays identity.
- Files are read as Latin-1 (HDM05 AMC headers hold a 0xFC byte); CRLF line ends are fine.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from protocol.messages import Skeleton

from .errors import MocapFormatError
from .limits import (
    MAX_ABS_VALUE,
    MAX_DEPTH,
    MAX_FRAME_JOINTS,
    MAX_JOINTS,
    MAX_LENGTH_UNIT,
    MIN_LENGTH_UNIT,
    checked,
)
from .motion import (
    Y_UP_TO_Z_UP,
    Motion,
    quaternions_to_rotation,
    rotation_to_quaternions,
)
from .semantic import resolve_semantic
from .units import unit_scale

_ROTATION_DOFS = ("rx", "ry", "rz")
_FRAME_NUMBER = re.compile(r"-?[0-9]{1,18}")


@dataclass(frozen=True, slots=True)
class AsfBone:
    """One bone of an ASF ``:bonedata`` block, in file units."""

    name: str
    direction: tuple[float, float, float]   # unit vector, world frame at rest
    length: float                           # file length units
    axis: tuple[float, float, float]        # angles of the bone frame C, file angle units
    axis_order: str                         # e.g. "XYZ"
    dofs: tuple[str, ...]                   # e.g. ("rx", "ry", "rz")
    line: int


@dataclass(frozen=True, slots=True)
class AsfSkeleton:
    """A parsed ASF file, before conversion to the project's `Skeleton`."""

    path: str
    bones: tuple[AsfBone, ...]              # in hierarchy (depth-first) order
    parents: tuple[str, ...]                # parent bone name of each bone, "root" for the root's
    root_order: tuple[str, ...]             # AMC channels of the root, e.g. ("tx", ..., "rz")
    root_axis: str                          # rotation order of the root, e.g. "XYZ"
    root_orientation: tuple[float, float, float]
    length_unit: float                      # the ASF ``:units length`` value (1 if absent)
    degrees: bool

    @property
    def scale(self) -> float:
        """Metres per file length unit, as the ASF states it."""
        return 0.0254 / self.length_unit



def _lines(text: str) -> list[tuple[int, list[str]]]:
    return [
        (number, words)
        for number, line in enumerate(text.split("\n"), start=1)
        if (words := line.split()) and not words[0].startswith("#")
    ]


def _floats(words: Sequence[str], count: int, *, path: str, line: int, what: str) -> list[float]:
    if len(words) < count:
        raise MocapFormatError(path, line, f"expected {count} numbers for {what}, got {len(words)}")
    try:
        values = [float(w) for w in words[:count]]
    except ValueError:
        raise MocapFormatError(
            path, line, f"expected {count} numbers for {what}, got {' '.join(words[:count])!r}"
        ) from None
    if not all(abs(v) <= MAX_ABS_VALUE for v in values):
        raise MocapFormatError(
            path, line,
            f"expected finite numbers of magnitude at most {MAX_ABS_VALUE:g} for {what}, "
            f"got {' '.join(words[:count])!r}",
        )
    return values


def parse_asf(text: str, *, path: Path | str) -> AsfSkeleton:
    """Parse an ASF file's text.

    Raises
    ------
    MocapFormatError
        With the line and what was expected, for anything malformed.
    """
    source = str(path)
    lines = _lines(text)
    sections: dict[str, list[tuple[int, list[str]]]] = {}
    current: list[tuple[int, list[str]]] | None = None
    for number, words in lines:
        if words[0].startswith(":"):
            current = sections.setdefault(words[0].lower(), [])
            if len(words) > 1:
                current.append((number, words[1:]))
        elif current is None:
            raise MocapFormatError(source, number, f"expected a ':keyword' line, got {words[0]!r}")
        else:
            current.append((number, words))
    for needed in (":root", ":bonedata", ":hierarchy"):
        if needed not in sections:
            raise MocapFormatError(source, None, f"expected a {needed} section in the ASF file")

    length_unit, degrees = 1.0, True
    for number, words in sections.get(":units", []):
        key = words[0].lower()
        if key == "length":
            what = "the length unit"
            length_unit = _floats(words[1:], 1, path=source, line=number, what=what)[0]
            if not MIN_LENGTH_UNIT <= length_unit <= MAX_LENGTH_UNIT:
                raise MocapFormatError(
                    source, number,
                    f"expected a length unit from {MIN_LENGTH_UNIT:g} to {MAX_LENGTH_UNIT:g}, "
                    f"got {words[1]!r}",
                )
        elif key == "angle":
            unit = words[1].lower() if len(words) > 1 else ""
            if unit not in ("deg", "rad"):
                raise MocapFormatError(
                    source, number, f"expected 'angle deg' or 'angle rad', got {unit!r}"
                )
            degrees = unit == "deg"

    root_order: tuple[str, ...] = ("tx", "ty", "tz", "rx", "ry", "rz")
    root_axis, orientation = "XYZ", (0.0, 0.0, 0.0)
    for number, words in sections[":root"]:
        key = words[0].lower()
        if key == "order":
            root_order = tuple(w.lower() for w in words[1:])
            bad = [w for w in root_order if w not in ("tx", "ty", "tz", *_ROTATION_DOFS)]
            if bad or len(set(root_order)) != len(root_order):
                raise MocapFormatError(
                    source, number,
                    f"expected root channels among TX TY TZ RX RY RZ, got {words[1:]}",
                )
        elif key == "axis":
            root_axis = _axis_order(words[1:2], path=source, line=number)
        elif key == "orientation":
            x, y, z = _floats(words[1:], 3, path=source, line=number, what="the root orientation")
            orientation = (x, y, z)

    bones = _parse_bones(sections[":bonedata"], path=source)
    by_name = {bone.name: bone for bone in bones}
    order, parents = _parse_hierarchy(sections[":hierarchy"], by_name, path=source)
    return AsfSkeleton(
        path=source,
        bones=tuple(by_name[name] for name in order),
        parents=tuple(parents),
        root_order=root_order,
        root_axis=root_axis,
        root_orientation=orientation,
        length_unit=length_unit,
        degrees=degrees,
    )


def _axis_order(words: Sequence[str], *, path: str, line: int) -> str:
    order = words[0].upper() if words else ""
    if len(order) != 3 or sorted(order) != ["X", "Y", "Z"]:
        raise MocapFormatError(path, line, f"expected an axis order such as XYZ, got {order!r}")
    return order


def _parse_bones(block: list[tuple[int, list[str]]], *, path: str) -> list[AsfBone]:
    bones: list[AsfBone] = []
    fields: dict[str, tuple[int, list[str]]] | None = None
    begin_line = 0
    for number, words in block:
        key = words[0].lower()
        if key == "begin":
            if fields is not None:
                raise MocapFormatError(path, number, "expected 'end' before the next 'begin'")
            if len(bones) >= MAX_JOINTS:
                raise MocapFormatError(
                    path, number, f"the skeleton has more than {MAX_JOINTS} bones (the limit)"
                )
            fields, begin_line = {}, number
        elif key == "end":
            if fields is None:
                raise MocapFormatError(path, number, "expected 'begin' before 'end'")
            bones.append(_bone(fields, path=path, line=begin_line))
            fields = None
        elif fields is None:
            raise MocapFormatError(path, number, f"expected 'begin' in :bonedata, got {words[0]!r}")
        elif key in ("name", "direction", "length", "axis", "dof"):
            fields[key] = (number, words[1:])
    if fields is not None:
        raise MocapFormatError(path, begin_line, "expected 'end' for this bone, the section ends")
    seen = {"root"}
    for bone in bones:
        if bone.name in seen:
            raise MocapFormatError(path, bone.line, f"bone name {bone.name!r} is used twice")
        seen.add(bone.name)
    return bones


def _bone(fields: dict[str, tuple[int, list[str]]], *, path: str, line: int) -> AsfBone:
    for key in ("name", "direction", "length", "axis"):
        if key not in fields:
            raise MocapFormatError(path, line, f"expected a '{key}' line in this bone")
    name_line, name_words = fields["name"]
    if len(name_words) != 1:
        raise MocapFormatError(path, name_line, f"expected one bone name, got {name_words}")
    name = name_words[0]
    if not name.isprintable():
        raise MocapFormatError(path, name_line, f"expected a printable bone name, got {name!r}")
    number, words = fields["direction"]
    dx, dy, dz = _floats(words, 3, path=path, line=number, what=f"the direction of {name}")
    norm = math.sqrt(dx * dx + dy * dy + dz * dz)
    number, words = fields["length"]
    length = _floats(words, 1, path=path, line=number, what=f"the length of {name}")[0]
    if length < 0:
        raise MocapFormatError(
            path, number, f"expected a bone length >= 0 for {name}, got {length}"
        )
    if norm == 0 and length > 0:
        raise MocapFormatError(path, fields["direction"][0], f"the direction of {name} is zero")
    number, words = fields["axis"]
    ax, ay, az = _floats(words, 3, path=path, line=number, what=f"the axis of {name}")
    order = _axis_order(words[3:4], path=path, line=number)
    dofs: tuple[str, ...] = ()
    if "dof" in fields:
        number, words = fields["dof"]
        dofs = tuple(w.lower() for w in words)
        bad = [w for w in dofs if w not in _ROTATION_DOFS]
        if bad or len(set(dofs)) != len(dofs):
            raise MocapFormatError(
                path, number,
                f"expected rotation dofs among rx ry rz for {name}, got {words} "
                "(translation and length dofs are not supported)",
            )
    scale = 1.0 / norm if norm else 0.0
    return AsfBone(
        name=name,
        direction=(dx * scale, dy * scale, dz * scale),
        length=length,
        axis=(ax, ay, az),
        axis_order=order,
        dofs=dofs,
        line=line,
    )


def _parse_hierarchy(
    block: list[tuple[int, list[str]]], bones: dict[str, AsfBone], *, path: str
) -> tuple[list[str], list[str]]:
    children: dict[str, list[str]] = {}
    parent_of: dict[str, str] = {}
    for number, words in block:
        if words[0].lower() in ("begin", "end"):
            continue
        parent, kids = words[0], words[1:]
        if parent != "root" and parent not in bones:
            raise MocapFormatError(path, number, f"unknown bone {parent!r} in :hierarchy")
        for kid in kids:
            if kid not in bones:
                raise MocapFormatError(path, number, f"unknown bone {kid!r} in :hierarchy")
            if kid in parent_of:
                raise MocapFormatError(path, number, f"bone {kid!r} has two parents")
            parent_of[kid] = parent
        children.setdefault(parent, []).extend(kids)
    order: list[str] = []
    stack = [(kid, 2) for kid in reversed(children.get("root", []))]     # the root is depth 1
    while stack:
        bone, depth = stack.pop()
        kids = children.get(bone, [])
        if depth + (not kids) > MAX_DEPTH:                  # a leaf bone adds its end joint
            raise MocapFormatError(
                path, bones[bone].line,
                f"bone {bone!r} lies deeper than {MAX_DEPTH} joints from the root (the limit)",
            )
        if not kids and f"{bone}_end" in bones:
            raise MocapFormatError(
                path, bones[f"{bone}_end"].line,
                f"bone name {bone}_end is also the end joint of the leaf bone {bone!r}",
            )
        order.append(bone)
        stack.extend((kid, depth + 1) for kid in reversed(kids))
    orphans = [name for name in bones if name not in parent_of]
    if orphans or len(order) != len(bones):
        raise MocapFormatError(
            path, block[0][0] if block else None,
            "expected every bone under root in :hierarchy; not reached: "
            + ", ".join(orphans or bones),
        )
    joints = 1 + len(order) + sum(1 for name in order if not children.get(name))
    if joints > MAX_JOINTS:
        raise MocapFormatError(
            path, None, f"the skeleton has {joints} joints, more than {MAX_JOINTS} (the limit)"
        )
    return order, [parent_of[name] for name in order]


@dataclass(frozen=True, slots=True)
class AmcFrames:
    """The numbers of an AMC file: per bone (``"root"`` included) a ``(T, channels)`` array."""

    values: dict[str, np.ndarray]   # bone -> (T, len(channels)) float64, file units
    frames: int
    degrees: bool | None            # the header's :DEGREES / :RADIANS, None if absent


def _amc_header(lines: list[str], path: str) -> tuple[int, bool | None]:
    degrees: bool | None = None
    for index, line in enumerate(lines):
        word = line.strip()
        if not word or word.startswith("#"):
            continue
        if word.startswith(":"):
            if word.upper() == ":RADIANS":
                degrees = False
            elif word.upper() == ":DEGREES":
                degrees = True
            continue
        return index, degrees
    raise MocapFormatError(path, len(lines), "the AMC file holds no frames")


def parse_amc(text: str, asf: AsfSkeleton, *, path: Path | str) -> AmcFrames:
    """Parse an AMC file's text against its skeleton.

    A fast path reads files whose frames all list the same bones in the same order (every
    CMU and HDM05 file) as one array; anything else goes through `parse_amc_lines`, which
    also finds the line of any error.

    Raises
    ------
    MocapFormatError
        With the line and what was expected, for anything malformed.
    """
    source = str(path)
    lines = text.split("\n")
    start, degrees = _amc_header(lines, source)
    fast = _parse_amc_fast(lines, start, asf)
    if fast is not None:
        return AmcFrames(values=fast[0], frames=fast[1], degrees=degrees)
    values, frames = parse_amc_lines(lines, start, asf, path=source)
    return AmcFrames(values=values, frames=frames, degrees=degrees)


def known_channels(asf: AsfSkeleton) -> dict[str, tuple[str, ...]]:
    """AMC channels of every bone, ``"root"`` first."""
    return {"root": asf.root_order, **{b.name: b.dofs for b in asf.bones}}


def _parse_amc_fast(
    lines: list[str], start: int, asf: AsfSkeleton
) -> tuple[dict[str, np.ndarray], int] | None:
    first = lines[start].split()
    if len(first) != 1 or not _FRAME_NUMBER.fullmatch(first[0]):
        return None
    layout: list[tuple[str, int]] = []
    for line in lines[start + 1:]:
        words = line.split()
        if not words:
            continue
        if len(words) == 1 and _FRAME_NUMBER.fullmatch(words[0]):
            break
        layout.append((words[0], len(words) - 1))
    known = {name: len(channels) for name, channels in known_channels(asf).items()}
    if any(known.get(name) != count for name, count in layout):
        return None
    if len({name for name, _ in layout}) != len(layout):
        return None
    width = 1 + sum(1 + count for _, count in layout)
    tokens = "\n".join(lines[start:]).split()
    if not layout or len(tokens) % width:
        return None
    table = np.array(tokens, dtype=object).reshape(-1, width)
    frames = len(table)
    first_number = int(first[0])
    numbers = np.array([str(first_number + k) for k in range(frames)], dtype=object)
    if not (table[:, 0] == numbers).all():
        return None
    values: dict[str, np.ndarray] = {}
    column = 1
    for name, count in layout:
        if not (table[:, column] == name).all():
            return None
        try:
            values[name] = table[:, column + 1: column + 1 + count].astype(np.float64)
        except ValueError:
            return None
        column += 1 + count
    if not all((np.abs(v) <= MAX_ABS_VALUE).all() for v in values.values()):
        return None
    if any(channels and name not in values for name, channels in known_channels(asf).items()):
        return None
    return values, frames


def parse_amc_lines(
    lines: Sequence[str], start: int, asf: AsfSkeleton, *, path: str
) -> tuple[dict[str, np.ndarray], int]:
    """The line-by-line AMC reader: slow, any bone order, precise errors.

    Returns per bone a ``(T, channels)`` array and ``T``; ``lines[start]`` is the first frame
    number.
    """
    known = known_channels(asf)
    required = [name for name, channels in known.items() if channels]
    rows: dict[str, list[list[float]]] = {name: [] for name in required}
    expected_number: int | None = None
    frame_count = 0
    frame_line = 0
    seen: set[str] = set()

    def close_frame() -> None:
        missing = [name for name in required if name not in seen]
        if missing:
            raise MocapFormatError(
                path, frame_line,
                f"frame {expected_number} lacks the bones {', '.join(missing)} (truncated file?)",
            )

    for index in range(start, len(lines)):
        number = index + 1
        words = lines[index].split()
        if not words:
            continue
        if len(words) == 1 and _FRAME_NUMBER.fullmatch(words[0]):
            if expected_number is not None:
                close_frame()
                if int(words[0]) != expected_number + 1:
                    raise MocapFormatError(
                        path, number, f"expected frame number {expected_number + 1}, got {words[0]}"
                    )
            expected_number, frame_line, seen = int(words[0]), number, set()
            frame_count += 1
            continue
        if expected_number is None:
            raise MocapFormatError(
                path, number, f"expected a frame number, got {lines[index].strip()!r}"
            )
        name = words[0]
        if name not in known:
            raise MocapFormatError(path, number, f"unknown bone {name!r} (not in {asf.path})")
        if name in seen:
            raise MocapFormatError(
                path, number, f"bone {name!r} appears twice in frame {expected_number}"
            )
        channels = known[name]
        if len(words) - 1 != len(channels):
            raise MocapFormatError(
                path, number,
                f"expected {len(channels)} values for {name} ({' '.join(channels) or 'no dofs'}), "
                f"got {len(words) - 1}",
            )
        row: list[float] = []
        for channel, word in zip(channels, words[1:], strict=True):
            try:
                value = float(word)
            except ValueError:
                raise MocapFormatError(
                    path, number, f"expected a number for {name} {channel}, got {word!r}"
                ) from None
            if not abs(value) <= MAX_ABS_VALUE:
                raise MocapFormatError(
                    path, number,
                    f"expected a finite number of magnitude at most {MAX_ABS_VALUE:g} for "
                    f"{name} {channel}, got {word!r}",
                )
            row.append(value)
        seen.add(name)
        if channels:
            rows[name].append(row)
    if expected_number is None:
        raise MocapFormatError(path, len(lines), "the AMC file holds no frames")
    close_frame()
    values = {
        name: np.array(r, dtype=np.float64).reshape(frame_count, len(known[name]))
        for name, r in rows.items()
    }
    return values, frame_count


def asf_to_skeleton(
    asf: AsfSkeleton,
    *,
    units: str | float | None = None,
    joint_map: Mapping[str, str] | None = None,
) -> tuple[Skeleton, float]:
    """The project's `Skeleton` of an ASF (world-aligned joints) and its metres per unit."""
    scale = unit_scale(units) if units is not None else asf.scale
    names = ["root"]
    parents = [-1]
    offsets = [np.zeros(3)]
    index = {"root": 0}
    has_child = {p for p in asf.parents}
    for bone, parent in zip(asf.bones, asf.parents, strict=True):
        index[bone.name] = len(names)
        names.append(bone.name)
        parents.append(index[parent])
        offsets.append(_bone_vector(asf, parent) * scale)
        if bone.name not in has_child:
            names.append(f"{bone.name}_end")
            parents.append(index[bone.name])
            offsets.append(_bone_vector(asf, bone.name) * scale)
    parent_array = np.array(parents, dtype=np.int32)
    semantic = resolve_semantic(names, parent_array, joint_map=joint_map, source=asf.path)
    rest = np.zeros((len(names), 4))
    rest[:, 0] = 1.0
    rest[0] = rotation_to_quaternions(Y_UP_TO_Z_UP)
    parts = Path(asf.path).parts
    skeleton = Skeleton(
        name="/".join(parts[-3:]),
        joint_names=tuple(names),
        parents=parent_array,
        offsets=np.array(offsets),
        rest_rotations=rest,
        semantic=semantic,
    )
    return checked(skeleton, path=asf.path), scale


def _bone_vector(asf: AsfSkeleton, name: str) -> np.ndarray:
    if name == "root":
        return np.zeros(3)
    bone = next(b for b in asf.bones if b.name == name)
    return np.asarray(bone.direction) * bone.length


def amc_to_motion(
    asf: AsfSkeleton,
    amc: AmcFrames,
    *,
    path: Path | str,
    rate_hz: float,
    name: str,
    units: str | float | None = None,
    joint_map: Mapping[str, str] | None = None,
) -> Motion:
    """Convert parsed ASF + AMC into a `Motion` (see the module docstring)."""
    skeleton, scale = asf_to_skeleton(asf, units=units, joint_map=joint_map)
    degrees = asf.degrees if amc.degrees is None else amc.degrees
    frames = amc.frames
    joints = len(skeleton.joint_names)
    if frames * joints > MAX_FRAME_JOINTS:
        raise MocapFormatError(
            path, None,
            f"{frames} frames of {joints} joints are more than {MAX_FRAME_JOINTS} "
            "frame-joints (the limit)",
        )
    rotations = np.zeros((frames, joints, 4))
    rotations[..., 0] = 1.0
    position = {n: j for j, n in enumerate(skeleton.joint_names)}

    root_values = amc.values.get("root", np.zeros((frames, 0)))
    root_channels = list(asf.root_order)
    translation = np.zeros((frames, 3))
    for k, axis in enumerate(("tx", "ty", "tz")):
        if axis in root_channels:
            translation[:, k] = root_values[:, root_channels.index(axis)]
    root_angles = np.zeros((frames, 3))
    for k, axis in enumerate(asf.root_axis.lower()):
        if f"r{axis}" in root_channels:
            root_angles[:, k] = root_values[:, root_channels.index(f"r{axis}")]
    frame_c = Rotation.from_euler(
        asf.root_axis.lower(), asf.root_orientation, degrees=asf.degrees
    )
    motion = Rotation.from_euler(asf.root_axis.lower(), root_angles, degrees=degrees)
    rotations[:, 0] = rotation_to_quaternions(frame_c * motion * frame_c.inv())

    by_dofs: dict[tuple[str, ...], list[AsfBone]] = {}
    for bone in asf.bones:
        if bone.dofs:
            by_dofs.setdefault(bone.dofs, []).append(bone)
    for dofs, bones in by_dofs.items():
        angles = np.stack([amc.values[b.name] for b in bones], axis=1)
        motion = Rotation.from_euler("".join(d[1] for d in dofs), angles, degrees=degrees)
        frame_q = np.stack(
            [
                rotation_to_quaternions(
                    Rotation.from_euler(b.axis_order.lower(), b.axis, degrees=asf.degrees)
                )
                for b in bones
            ]
        )
        frame_c = quaternions_to_rotation(frame_q[None])
        local = frame_c * motion * frame_c.inv()
        rotations[:, [position[b.name] for b in bones]] = rotation_to_quaternions(local)
    return Motion(
        skeleton=skeleton,
        root_positions=Y_UP_TO_Z_UP.apply(translation * scale).reshape(frames, 3),
        rotations=rotations,
        rate_hz=rate_hz,
        name=name,
        source=Path(path),
    )
