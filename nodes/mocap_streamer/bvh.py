"""BVH: the HIERARCHY into a `Skeleton`, MOTION lines into root positions and local rotations.

How the file's conventions become the project's (see `motion` for the glossary):

- Each joint's rotation channels compose in the order listed, intrinsically
  (``Zrotation Xrotation Yrotation`` is ``Rz * Rx * Ry``), in degrees; orders vary per joint.
- Position channels *replace* the OFFSET (the MHAD root has a non-zero OFFSET and absolute
  position channels). On joints other than the root they are checked against the OFFSET and
  ignored: the skeleton is the HIERARCHY's (Bandai's 6-channel joints carry their OFFSET);
  a clip whose joints really translate logs a warning.
- A root whose only child has position channels is a carrier (Bandai's ``joint_Root``, a node
  on the ground): it is folded into that child, which becomes the root
  (``p = p_carrier + R_carrier * p_child``, ``R = R_carrier * R_child``).
- ``End Site`` blocks become leaf joints named ``<joint>_end`` with identity rotation.
- Units are inferred from the skeleton's size (see `units`) unless given. The root gets the
  rest rotation `Y_UP_TO_Z_UP` and root positions are expressed in the Z-up world.
"""

from __future__ import annotations

import dataclasses
import logging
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
    MAX_FRAME_TIME_S,
    MAX_JOINTS,
    MIN_FRAME_TIME_S,
    checked,
)
from .motion import Y_UP_TO_Z_UP, Motion, rotation_to_quaternions, standing_height
from .semantic import resolve_semantic
from .units import infer_scale, rate_from_frame_time

logger = logging.getLogger(__name__)

_CHANNELS = {
    "xposition": "Xposition", "yposition": "Yposition", "zposition": "Zposition",
    "xrotation": "Xrotation", "yrotation": "Yrotation", "zrotation": "Zrotation",
}
_COUNT = re.compile(r"[0-9]{1,18}")
_TRANSLATION_TOLERANCE_M = 1e-3
"""Largest deviation of a non-root joint's position channels from its OFFSET before a warning."""


@dataclass(frozen=True, slots=True)
class BvhJoint:
    """One ``ROOT``/``JOINT``/``End Site`` of a HIERARCHY, in file units."""

    name: str
    parent: int                  # index into the hierarchy's joints, -1 for the root
    offset: tuple[float, float, float]
    channels: tuple[str, ...]    # canonical names, e.g. ("Xposition", ..., "Zrotation")
    first_channel: int           # column of its first channel in a motion line
    line: int                    # where it is declared
    end_site: bool


@dataclass(frozen=True, slots=True)
class BvhHierarchy:
    """A parsed HIERARCHY section, before any conversion."""

    joints: tuple[BvhJoint, ...]
    channel_count: int           # values per motion line

    def channel_names(self) -> list[str]:
        """``"<joint> <channel>"`` for every column of a motion line."""
        return [f"{j.name} {c}" for j in self.joints for c in j.channels]


class _Tokens:
    """Whitespace tokens of some lines, with their 1-based line numbers."""

    def __init__(self, lines: Sequence[str], first_line: int, path: Path | str) -> None:
        self.items = [
            (token, number)
            for number, line in enumerate(lines, start=first_line)
            for token in line.split()
        ]
        self.pos = 0
        self.path = path
        self.last_line = first_line + max(len(lines) - 1, 0)

    def peek(self) -> str | None:
        return self.items[self.pos][0] if self.pos < len(self.items) else None

    def line(self) -> int:
        return self.items[self.pos][1] if self.pos < len(self.items) else self.last_line

    def take(self, what: str) -> str:
        if self.pos >= len(self.items):
            raise MocapFormatError(self.path, self.last_line, f"expected {what}, the file ends")
        token = self.items[self.pos][0]
        self.pos += 1
        return token

    def expect(self, keyword: str) -> None:
        line = self.line()
        token = self.take(repr(keyword))
        if token.lower() != keyword.lower():
            raise MocapFormatError(self.path, line, f"expected {keyword!r}, got {token!r}")

    def number(self, what: str) -> float:
        line = self.line()
        token = self.take(what)
        try:
            value = float(token)
        except ValueError:
            raise MocapFormatError(self.path, line, f"expected {what}, got {token!r}") from None
        if not abs(value) <= MAX_ABS_VALUE:
            raise MocapFormatError(
                self.path, line,
                f"expected {what} of magnitude at most {MAX_ABS_VALUE:g}, got {token!r}",
            )
        return value

    def rest_of_line(self) -> str:
        line = self.line()
        words = []
        while self.pos < len(self.items) and self.items[self.pos][1] == line:
            if self.items[self.pos][0] == "{":
                break
            words.append(self.take("a name"))
        return " ".join(words)


def parse_hierarchy(
    lines: Sequence[str], *, path: Path | str, first_line: int = 1
) -> tuple[BvhHierarchy, int]:
    """Parse ``HIERARCHY ... MOTION``; returns it and the index of the line after ``MOTION``.

    Nesting is followed with a stack of open joints, never by recursion, so a hostile file
    costs no more than its size.

    Raises
    ------
    MocapFormatError
        With the line and what was expected, for anything malformed, for more than
        `MAX_JOINTS` joints, nesting deeper than `MAX_DEPTH` or a joint name used twice.
    """
    end = next((i for i, line in enumerate(lines) if line.strip().upper() == "MOTION"), None)
    if end is None:
        tokens = _Tokens(lines, first_line, path)
        tokens.expect("HIERARCHY")
        raise MocapFormatError(
            path, first_line + max(len(lines) - 1, 0), "expected a MOTION line after the HIERARCHY"
        )
    tokens = _Tokens(lines[:end], first_line, path)
    tokens.expect("HIERARCHY")
    joints: list[BvhJoint] = []
    names: dict[str, int] = {}
    line = tokens.line()
    keyword = tokens.take("'ROOT'")
    if keyword.upper() != "ROOT":
        raise MocapFormatError(path, line, f"expected 'ROOT', got {keyword!r}")
    column = _joint_header(tokens, joints, names, parent=-1, column=0, line=line)
    open_joints = [0]
    while open_joints:
        index = open_joints[-1]
        name = joints[index].name
        line = tokens.line()
        keyword = tokens.take(f"JOINT, End Site or '}}' in {name}")
        upper = keyword.upper()
        if upper == "}":
            open_joints.pop()
            continue
        if len(open_joints) >= MAX_DEPTH:
            raise MocapFormatError(
                path, line, f"the HIERARCHY is nested deeper than {MAX_DEPTH} joints (the limit)"
            )
        if upper == "JOINT":
            column = _joint_header(tokens, joints, names, parent=index, column=column, line=line)
            open_joints.append(len(joints) - 1)
        elif upper == "END":
            tokens.expect("Site")
            tokens.expect("{")
            tokens.expect("OFFSET")
            end_offset = _offset(tokens, f"the End Site OFFSET of {name}")
            tokens.expect("}")
            _add(joints, names, BvhJoint(f"{name}_end", index, end_offset, (), column, line, True),
                 path=path)
        else:
            raise MocapFormatError(
                path, line, f"expected JOINT, End Site or '}}' in {name}, got {keyword!r}"
            )
    if tokens.peek() is not None:
        raise MocapFormatError(
            path, tokens.line(), f"expected 'MOTION' after the ROOT block, got {tokens.peek()!r}"
        )
    return BvhHierarchy(joints=tuple(joints), channel_count=column), end + 1


def _offset(tokens: _Tokens, what: str) -> tuple[float, float, float]:
    x = tokens.number(what)
    y = tokens.number(what)
    return x, y, tokens.number(what)


def _add(
    joints: list[BvhJoint], names: dict[str, int], joint: BvhJoint, *, path: Path | str
) -> None:
    if len(joints) >= MAX_JOINTS:
        raise MocapFormatError(
            path, joint.line, f"the HIERARCHY holds more than {MAX_JOINTS} joints (the limit)"
        )
    if not joint.name.isprintable():
        raise MocapFormatError(
            path, joint.line, f"expected a printable joint name, got {joint.name!r}"
        )
    if joint.name in names:
        first = joints[names[joint.name]].line
        raise MocapFormatError(
            path, joint.line, f"joint name {joint.name!r} is used twice (first on line {first})"
        )
    names[joint.name] = len(joints)
    joints.append(joint)


def _joint_header(
    tokens: _Tokens,
    joints: list[BvhJoint],
    names: dict[str, int],
    *,
    parent: int,
    column: int,
    line: int,
) -> int:
    """Read a joint's name, ``{``, OFFSET and CHANNELS; append it; return the next column."""
    name = tokens.rest_of_line()
    if not name:
        raise MocapFormatError(tokens.path, line, "expected a joint name after ROOT/JOINT")
    tokens.expect("{")
    tokens.expect("OFFSET")
    offset = _offset(tokens, f"the OFFSET of {name}")
    channels: tuple[str, ...] = ()
    if (tokens.peek() or "").upper() == "CHANNELS":
        tokens.take("CHANNELS")
        count_line = tokens.line()
        count = tokens.number(f"the channel count of {name}")
        if count != int(count) or not 0 <= count <= 6:
            raise MocapFormatError(
                tokens.path, count_line, f"expected a channel count 0-6 for {name}, got {count:g}"
            )
        listed = []
        for _ in range(int(count)):
            channel_line = tokens.line()
            channel = tokens.take(f"a channel name of {name}")
            if channel.lower() not in _CHANNELS:
                raise MocapFormatError(
                    tokens.path, channel_line,
                    f"expected a channel name (Xposition ... Zrotation) for {name}, "
                    f"got {channel!r}",
                )
            listed.append(_CHANNELS[channel.lower()])
        if len(set(listed)) != len(listed):
            raise MocapFormatError(tokens.path, count_line, f"{name} repeats a channel: {listed}")
        channels = tuple(listed)
    _add(joints, names, BvhJoint(name, parent, offset, channels, column, line, False),
         path=tokens.path)
    return column + len(channels)


@dataclass(frozen=True, slots=True)
class MotionHeader:
    """The ``Frames:`` and ``Frame Time:`` lines after ``MOTION``."""

    count: int | None            # declared frames, None when the line is absent (streams)
    count_line: int | None       # 1-based line of ``Frames:``
    frame_time: float            # seconds
    data_start: int              # index (0-based) of the first data line


def parse_motion_header(
    lines: Sequence[str], start: int, *, path: Path | str, require_count: bool = True
) -> MotionHeader:
    """Parse ``Frames: N`` (optional unless ``require_count``) and ``Frame Time: dt``.

    ``lines[start]`` is the line after ``MOTION``.
    """
    index = start
    while index < len(lines) and not lines[index].strip():
        index += 1
    count: int | None = None
    count_line: int | None = None
    words = lines[index].split() if index < len(lines) else []
    if words[:1] == ["Frames:"] or (words and words[0].lower() == "frames:"):
        if len(words) != 2 or not _COUNT.fullmatch(words[1]):
            raise MocapFormatError(
                path, index + 1, f"expected 'Frames: <count>', got {lines[index].strip()!r}"
            )
        count, count_line = int(words[1]), index + 1
        index += 1
    elif require_count:
        raise MocapFormatError(path, index + 1, "expected 'Frames: <count>' after MOTION")
    words = lines[index].split() if index < len(lines) else []
    if len(words) != 3 or [w.lower() for w in words[:2]] != ["frame", "time:"]:
        got = lines[index].strip() if index < len(lines) else "the end of the file"
        raise MocapFormatError(path, index + 1, f"expected 'Frame Time: <seconds>', got {got!r}")
    try:
        frame_time = float(words[2])
    except ValueError:
        raise MocapFormatError(
            path, index + 1, f"expected a frame time in seconds, got {words[2]!r}"
        ) from None
    if not MIN_FRAME_TIME_S <= frame_time <= MAX_FRAME_TIME_S:
        raise MocapFormatError(
            path, index + 1,
            f"expected a frame time from {MIN_FRAME_TIME_S:g} to {MAX_FRAME_TIME_S:g} s, "
            f"got {words[2]!r}",
        )
    return MotionHeader(count, count_line, frame_time, index + 1)


def parse_motion_values(
    lines: Sequence[str], start: int, hierarchy: BvhHierarchy, *, path: Path | str
) -> np.ndarray:
    """The data lines ``lines[start:]`` as a ``(T, C)`` float64 array (blank lines skipped).

    Raises
    ------
    MocapFormatError
        For a line with the wrong number of values or a non-numeric value: names the line,
        the expected count or the channel.
    """
    expected = hierarchy.channel_count
    numbers: list[int] = []
    rows: list[np.ndarray] = []
    for index in range(start, len(lines)):
        words = lines[index].split()
        if not words:
            continue
        if len(words) != expected:
            raise MocapFormatError(
                path, index + 1,
                f"expected {expected} values (the channels of the HIERARCHY), got {len(words)}",
            )
        try:
            rows.append(np.array(words, dtype=np.float64))
        except ValueError:
            column, word = next((k, w) for k, w in enumerate(words) if not _is_number(w))
            raise MocapFormatError(
                path, index + 1,
                f"expected a number for channel {column + 1} "
                f"({hierarchy.channel_names()[column]}), got {word!r}",
            ) from None
        numbers.append(index + 1)
    values = np.array(rows, dtype=np.float64).reshape(len(rows), expected)
    bad = check_values(values)
    if bad is not None:
        row, column = bad
        raise MocapFormatError(
            path, numbers[row],
            f"expected a finite number for channel {column + 1} "
            f"({hierarchy.channel_names()[column]}), at most {MAX_ABS_VALUE:g} in magnitude, "
            f"got {lines[numbers[row] - 1].split()[column]!r}",
        )
    return values


def _is_number(word: str) -> bool:
    try:
        float(word)
    except ValueError:
        return False
    return True


def check_values(values: np.ndarray) -> tuple[int, int] | None:
    """``(row, column)`` of the first value that is not finite or exceeds `MAX_ABS_VALUE`."""
    bad = ~(np.abs(values) <= MAX_ABS_VALUE)
    if not bad.any():
        return None
    row, column = np.argwhere(bad)[0]
    return int(row), int(column)


@dataclass(frozen=True, slots=True)
class _RotationGroup:
    order: str                   # intrinsic axis order for scipy, e.g. "ZXY"
    joints: np.ndarray           # (n,) hierarchy joint indices
    columns: np.ndarray          # (n, len(order)) motion-line columns


@dataclass(frozen=True, slots=True, kw_only=True)
class BvhDecoder:
    """Turns motion lines of one HIERARCHY into root positions and local rotations.

    Built once per hierarchy by `make_decoder`; `decode` works on a whole clip or one line.
    """

    skeleton: Skeleton
    hierarchy: BvhHierarchy
    scale: float                  # metres per file unit
    output_joints: np.ndarray     # (J,) hierarchy index of each skeleton joint
    carrier: int                  # hierarchy index of a folded carrier root, -1 if none
    groups: tuple[_RotationGroup, ...]
    path: str

    @property
    def channel_count(self) -> int:
        """Values per motion line."""
        return self.hierarchy.channel_count

    def _translation(self, values: np.ndarray, joint: int) -> np.ndarray:
        record = self.hierarchy.joints[joint]
        result = np.tile(np.asarray(record.offset, dtype=np.float64), (len(values), 1))
        for i, channel in enumerate(record.channels):
            if channel.endswith("position"):
                result[:, "XYZ".index(channel[0])] = values[:, record.first_channel + i]
        return result

    def decode(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Root positions ``(T, 3)`` (metres, world) and rotations ``(T, J, 4)`` (wxyz).

        Parameters
        ----------
        values : (T, C) array_like
            Motion lines, ``C = channel_count``, file units and degrees.
        """
        values = np.asarray(values, dtype=np.float64)
        if values.ndim != 2 or values.shape[1] != self.channel_count:
            raise ValueError(
                f"`values` must have shape (T, {self.channel_count}), got {values.shape}"
            )
        frames = len(values)
        count = len(self.hierarchy.joints)
        local = np.zeros((frames, count, 4))
        local[..., 0] = 1.0
        for group in self.groups:
            angles = values[:, group.columns]
            rotation = Rotation.from_euler(group.order, angles, degrees=True)
            local[:, group.joints] = rotation_to_quaternions(rotation)
        root = int(self.output_joints[0])
        position = self._translation(values, root)
        rotation = Rotation.from_quat(local[:, root], scalar_first=True)
        if self.carrier >= 0:
            carrier = Rotation.from_quat(local[:, self.carrier], scalar_first=True)
            position = self._translation(values, self.carrier) + carrier.apply(position)
            rotation = carrier * rotation
        rotations = local[:, self.output_joints]
        rotations[:, 0] = rotation_to_quaternions(rotation)
        return Y_UP_TO_Z_UP.apply(position * self.scale).reshape(frames, 3), rotations

    def check_translations(self, values: np.ndarray) -> None:
        """Log a warning for joints whose position channels stray from their OFFSET."""
        for joint in self.output_joints[1:].tolist():
            record = self.hierarchy.joints[joint]
            if not any(c.endswith("position") for c in record.channels):
                continue
            deviation = np.abs(self._translation(values, joint) - np.asarray(record.offset)).max()
            if deviation * self.scale > _TRANSLATION_TOLERANCE_M:
                logger.warning(
                    "%s: joint %s translates by up to %.1f mm; the skeleton keeps its OFFSET",
                    self.path, record.name, deviation * self.scale * 1e3,
                )


def make_decoder(
    hierarchy: BvhHierarchy,
    *,
    path: Path | str,
    units: str | float | None = None,
    joint_map: Mapping[str, str] | None = None,
) -> BvhDecoder:
    """The skeleton of a HIERARCHY and a decoder for its motion lines.

    Raises
    ------
    JointMapError
        If the semantic joints cannot be resolved (pass ``joint_map``).
    ValueError
        For a bad ``units`` or ``joint_map``.
    """
    joints = hierarchy.joints
    carrier = -1
    root_children = [j for j, record in enumerate(joints) if record.parent == 0]
    if (
        len(root_children) == 1
        and not joints[root_children[0]].end_site
        and any(c.endswith("position") for c in joints[root_children[0]].channels)
    ):
        carrier = 0
    output = [j for j in range(len(joints)) if j != carrier]
    position_of = {j: i for i, j in enumerate(output)}
    parents = np.array(
        [position_of.get(joints[j].parent, -1) for j in output], dtype=np.int32
    )
    names = tuple(joints[j].name for j in output)
    offsets = np.array([joints[j].offset for j in output], dtype=np.float64)
    offsets[0] = 0.0
    rest = np.zeros((len(output), 4))
    rest[:, 0] = 1.0
    rest[0] = rotation_to_quaternions(Y_UP_TO_Z_UP)
    in_file_units = Skeleton(
        name=_short_name(path),
        joint_names=names,
        parents=parents,
        offsets=offsets,
        rest_rotations=rest,
        semantic=resolve_semantic(names, parents, joint_map=joint_map, source=path),
    )
    scale = infer_scale(units, standing_height(in_file_units), source=path)
    skeleton = checked(dataclasses.replace(in_file_units, offsets=offsets * scale), path=path)
    by_order: dict[str, tuple[list[int], list[list[int]]]] = {}
    for j, record in enumerate(joints):
        axes = [(i, c[0]) for i, c in enumerate(record.channels) if c.endswith("rotation")]
        if axes:
            order = "".join(axis for _, axis in axes)
            members, columns = by_order.setdefault(order, ([], []))
            members.append(j)
            columns.append([record.first_channel + i for i, _ in axes])
    groups = tuple(
        _RotationGroup(order, np.array(members), np.array(columns))
        for order, (members, columns) in by_order.items()
    )
    return BvhDecoder(
        skeleton=skeleton,
        hierarchy=hierarchy,
        scale=scale,
        output_joints=np.array(output),
        carrier=carrier,
        groups=groups,
        path=str(path),
    )


def _short_name(path: Path | str) -> str:
    parts = Path(path).parts
    return "/".join(parts[-3:]) if parts else str(path)


def read_bvh(
    text: str,
    *,
    path: Path | str,
    units: str | float | None = None,
    joint_map: Mapping[str, str] | None = None,
    name: str | None = None,
) -> Motion:
    """A whole BVH file's text as a `Motion` (see the module docstring for the conversions).

    Raises
    ------
    MocapFormatError
        With file, line and what was expected for malformed, truncated or empty files.
    """
    lines = text.split("\n")
    hierarchy, after_motion = parse_hierarchy(lines, path=path)
    header = parse_motion_header(lines, after_motion, path=path)
    declared = header.count
    if not declared:
        raise MocapFormatError(
            path, header.count_line, "the MOTION section holds no frames (Frames: 0)"
        )
    values = parse_motion_values(lines, header.data_start, hierarchy, path=path)
    if len(values) != declared:
        last = len(lines) if lines[-1].strip() else len(lines) - 1
        raise MocapFormatError(
            path, last,
            f"expected {declared} frames as 'Frames:' declares, found {len(values)}"
            + (" (truncated file)" if len(values) < declared else ""),
        )
    if declared * len(hierarchy.joints) > MAX_FRAME_JOINTS:
        raise MocapFormatError(
            path, header.count_line,
            f"{declared} frames of {len(hierarchy.joints)} joints are more than "
            f"{MAX_FRAME_JOINTS} frame-joints (the limit)",
        )
    decoder = make_decoder(hierarchy, path=path, units=units, joint_map=joint_map)
    decoder.check_translations(values)
    root_positions, rotations = decoder.decode(values)
    return Motion(
        skeleton=decoder.skeleton,
        root_positions=root_positions,
        rotations=rotations,
        rate_hz=rate_from_frame_time(header.frame_time),
        name=name if name is not None else _clip_name(path),
        source=Path(path),
    )


def _clip_name(path: Path | str) -> str:
    name = Path(path).name
    for suffix in (".gz", ".bvh", ".amc"):
        if name.lower().endswith(suffix):
            name = name[: -len(suffix)]
    return name

