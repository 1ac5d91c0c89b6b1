"""Fuzz the live torque estimator node on a FakeBus with Skeleton and Pose messages: mutated
skeletons (trees, numbers, names, sizes) and poses (shapes, numbers, times) in any order.
No case may raise out of the node, hold its loop for seconds, write a file, provoke a
MuJoCo warning or grow memory; after them all the node still serves a good skeleton. The
slow campaigns are split over the cores (`tests.campaign`), a node a worker."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from nodes.mocap_streamer import load_clip
from nodes.torque_estimator.mujoco_log import WARNINGS
from nodes.torque_estimator.node import TorqueEstimatorNode
from protocol.codec import ProtocolError, encode
from protocol.messages import MAX_JOINTS, SEMANTIC_JOINTS, Features, Pose, Skeleton
from protocol.testing import FakeBus
from tests.campaign import in_workers, peak_kib, totals
from tests.conftest import find_data_dir

from .conftest import make_motion, make_skeleton

Mutation = Callable[[np.random.Generator, dict[str, object]], None]

HANG_S = 5.0
"""Longest a single case may hold the node's loop (a 10,000-joint skeleton took 6.6 s)."""

ODD_NUMBERS = (np.nan, np.inf, -np.inf, 0.0, -0.0, 1e300, -1e300, 1e-300, 1e6, 5.0, 1e-9)


def _joints(parts: dict[str, object]) -> int:
    return len(parts["joint_names"])  # type: ignore[arg-type]


def _odd_offset(rng: np.random.Generator, parts: dict[str, object]) -> None:
    offsets = np.array(parts["offsets"], dtype=np.float64)
    offsets[rng.integers(_joints(parts)), rng.integers(3)] = rng.choice(ODD_NUMBERS)
    parts["offsets"] = offsets


def _zero_bones(rng: np.random.Generator, parts: dict[str, object]) -> None:
    if _joints(parts) < 2:
        return
    offsets = np.array(parts["offsets"], dtype=np.float64)
    offsets[rng.integers(1, _joints(parts), size=rng.integers(1, 6))] = 0.0
    parts["offsets"] = offsets


def _scale(rng: np.random.Generator, parts: dict[str, object]) -> None:
    parts["offsets"] = np.asarray(parts["offsets"]) * 10.0 ** rng.uniform(-4, 4)


def _odd_rest(rng: np.random.Generator, parts: dict[str, object]) -> None:
    rest = np.array(parts["rest_rotations"], dtype=np.float64)
    j = rng.integers(_joints(parts))
    choice = rng.integers(4)
    if choice == 0:
        rest[j] = rng.normal(size=4)                         # not unit
    elif choice == 1:
        rest[j] = 0.0
    elif choice == 2:
        rest[j, rng.integers(4)] = rng.choice(ODD_NUMBERS)
    else:
        quat = rng.normal(size=4)
        rest[j] = quat / np.linalg.norm(quat)                # a valid, different rest pose
    parts["rest_rotations"] = rest


def _reattach(rng: np.random.Generator, parts: dict[str, object]) -> None:
    if _joints(parts) < 2:
        return
    parents = np.array(parts["parents"], dtype=np.int32)
    j = int(rng.integers(1, _joints(parts)))
    parents[j] = rng.integers(0, j)
    parts["parents"] = parents


def _bad_parent(rng: np.random.Generator, parts: dict[str, object]) -> None:
    parents = np.array(parts["parents"], dtype=np.int32)
    j = int(rng.integers(_joints(parts)))
    parents[j] = rng.choice([-1, j, j + 1, _joints(parts), -2, 2**31 - 1])
    parts["parents"] = parents


def _semantic(rng: np.random.Generator, parts: dict[str, object]) -> None:
    semantic = np.array(parts["semantic"], dtype=np.int32)
    k = rng.integers(len(SEMANTIC_JOINTS))
    semantic[k] = rng.choice([int(rng.integers(_joints(parts))), -1, _joints(parts), 2**31 - 1])
    parts["semantic"] = semantic


def _names(rng: np.random.Generator, parts: dict[str, object]) -> None:
    names = list(parts["joint_names"])  # type: ignore[call-overload]
    j, k = (int(x) for x in rng.integers(_joints(parts), size=2))
    odd = ["", names[k], "root", "semantic_head", "contact_l_heel", "a\x00b", "<&\">",
           "\n", "é" * 300, "x y"]
    names[j] = odd[rng.integers(len(odd))]
    parts["joint_names"] = tuple(names)


def _grow(rng: np.random.Generator, parts: dict[str, object]) -> None:
    """Add a chain or a fan of joints under a random joint (up to well past the limits)."""
    count = _joints(parts)
    extra = max(1, int(rng.choice([1, 20, 100, MAX_JOINTS - count, MAX_JOINTS - count + 1,
                                    1200, 10_000])))
    at = int(rng.integers(count))
    chain = bool(rng.integers(2))
    parents = np.concatenate([
        np.asarray(parts["parents"], dtype=np.int32),
        (np.arange(count - 1, count + extra - 1) if chain else np.full(extra, count - 1))
        .astype(np.int32),
    ])
    parents[count] = at
    parts["parents"] = parents
    parts["joint_names"] = (*parts["joint_names"], *(f"extra{i}" for i in range(extra)))  # type: ignore[misc]
    step = rng.normal(scale=0.05, size=(extra, 3))
    parts["offsets"] = np.concatenate([np.asarray(parts["offsets"]), step])
    parts["rest_rotations"] = np.concatenate(
        [np.asarray(parts["rest_rotations"]), np.tile([1.0, 0.0, 0.0, 0.0], (extra, 1))]
    )


def _shrink(rng: np.random.Generator, parts: dict[str, object]) -> None:
    if _joints(parts) < 2:
        return
    keep = int(rng.integers(1, _joints(parts)))
    for field in ("parents", "offsets", "rest_rotations"):
        parts[field] = np.asarray(parts[field])[:keep]
    parts["joint_names"] = parts["joint_names"][:keep]  # type: ignore[index]
    parts["semantic"] = np.minimum(np.asarray(parts["semantic"]), keep - 1).astype(np.int32)


MUTATIONS: tuple[Mutation, ...] = (
    _odd_offset, _zero_bones, _scale, _odd_rest, _reattach, _bad_parent, _semantic, _names,
    _grow, _shrink,
)


def mutated(rng: np.random.Generator, good: Skeleton) -> Skeleton:
    parts: dict[str, object] = {f.name: getattr(good, f.name) for f in dataclasses.fields(good)}
    for _ in range(int(rng.integers(1, 4))):
        MUTATIONS[rng.integers(len(MUTATIONS))](rng, parts)
    names = [f"fuzz {rng.integers(1 << 30)}", "", "a\nb", "<\"&>", "x" * 5000]
    parts["name"] = names[rng.integers(len(names))]
    return Skeleton(**parts)  # type: ignore[arg-type]


def odd_pose(rng: np.random.Generator, good: Skeleton, root: np.ndarray, rotations: np.ndarray,
             frame: int) -> Pose:
    """A pose of ``good`` (mostly) with one kind of damage."""
    joints = len(good.joint_names)
    position = np.array(root[frame % len(root)])
    local = np.array(rotations[frame % len(rotations)])
    time_ns = round(frame * 1e9 / 120)
    skeleton = good.fingerprint()
    choice = rng.integers(8)
    if choice == 0:
        local = rng.normal(size=(int(rng.choice([0, 1, joints - 1, joints + 1, 300])), 4))
    elif choice == 1:
        local[rng.integers(joints), rng.integers(4)] = rng.choice(ODD_NUMBERS)
    elif choice == 2:
        position[rng.integers(3)] = rng.choice(ODD_NUMBERS)
    elif choice == 3:
        local *= rng.choice([0.0, 1e-8, 1e8, 1e200])
    elif choice == 4:
        time_ns = int(rng.choice([0, -1, 1, time_ns - 1, 2**62, -(2**62)]))
    elif choice == 5:
        frame = int(rng.choice([0, -1, frame + 1000, 2**62]))
    elif choice == 6:
        skeleton = rng.choice(["", "0" * 16, "x" * 200])
    return Pose(skeleton=skeleton, clip=f"clip{rng.integers(3)}", frame=frame, time_ns=time_ns,
                root_position=position, rotations=local)


def flipped(rng: np.random.Generator, topic: str, message: Skeleton | Pose) -> list[bytes]:
    """The bus frames of ``message`` on ``topic`` with a few random bytes changed."""
    frames = [bytearray(f) for f in encode(message, seq=0, stamp_ns=0, source="/fuzz",
                                           topic=topic)]
    for _ in range(int(rng.integers(1, 4))):
        frame = frames[rng.integers(len(frames))]
        if frame:
            frame[rng.integers(len(frame))] = rng.integers(256)
    return [bytes(f) for f in frames]


def rss_bytes() -> int:
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class _Tracebacks(logging.Handler):
    """The records with a traceback that reach it, formatted."""

    def __init__(self) -> None:
        super().__init__()
        self.texts: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.exc_info:
            self.texts.append(self.format(record))


@contextlib.contextmanager
def _tracebacks_logged() -> Iterator[list[str]]:
    """The tracebacks logged (to the root logger) in the block."""
    handler = _Tracebacks()
    logging.getLogger().addHandler(handler)
    try:
        yield handler.texts
    finally:
        logging.getLogger().removeHandler(handler)


def _send(rng: np.random.Generator, bus: FakeBus, good: Skeleton, root: np.ndarray,
          rotations: np.ndarray, frame: int) -> int:
    """One case's messages, drawn with ``rng``, injected into ``bus``; returns the frame
    of the next good pose."""
    kind = rng.random()
    if kind < 0.25:
        bus.inject("/mocap/skeleton", mutated(rng, good))
    elif kind < 0.3:
        message = good if rng.integers(2) else odd_pose(rng, good, root, rotations, frame)
        topic = "/mocap/skeleton" if isinstance(message, Skeleton) else "/mocap/pose"
        bus.inject_frames(flipped(rng, topic, message))
    elif kind < 0.35:
        bus.inject("/mocap/skeleton", good)
    elif kind < 0.65:
        bus.inject("/mocap/pose", odd_pose(rng, good, root, rotations, frame))
    else:
        for _ in range(int(rng.integers(1, 8))):
            bus.inject("/mocap/pose", Pose(
                skeleton=good.fingerprint(), clip="clip0", frame=frame,
                time_ns=round(frame * 1e9 / 120), root_position=root[frame % len(root)],
                rotations=rotations[frame % len(root)]))
            frame += 1
    return frame


def fuzz(cases: range, seed: int, directory: Path, good: Skeleton | None = None,
         motion: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, int]:
    """Cases ``cases``, each seeded by ``seed`` and its number, through a new node working in
    ``directory``: messages mutated from ``good`` (default: the hand-made humanoid) and its
    120 Hz ``motion`` (root positions (T, 3), rotations (T, J, 4); T >= 40). Returns how many
    cases reached the node, how many the codec refused on the way out, and the peak
    memory's growth, KiB."""
    good = make_skeleton() if good is None else good
    root, rotations = make_motion(good, frames=120) if motion is None else motion
    with contextlib.chdir(directory), _tracebacks_logged() as tracebacks:
        bus = FakeBus()
        node = TorqueEstimatorNode(port=bus)
        node.start()
        bus.inject("/mocap/skeleton", good)
        warnings = WARNINGS.count
        start_kib = peak_kib()
        frame = baseline = refused = 0
        for case in cases:
            if case == cases[min(200, len(cases) // 2)]:
                baseline = rss_bytes()  # after the allocator and the caches have warmed up
            try:
                frame = _send(np.random.default_rng((seed, case)), bus, good, root, rotations,
                              frame)
            except ProtocolError:
                refused += 1  # the codec refuses it on the way out: not the node's business
                continue
            started = time.monotonic()
            node.spin_once(0.0)
            assert time.monotonic() - started < HANG_S, f"case {case} blocked the loop"
        assert not os.listdir(directory), f"files written: {os.listdir(directory)}"
        assert WARNINGS.count == warnings, f"{WARNINGS.count - warnings} MuJoCo warnings"
        assert not tracebacks, f"a traceback was logged:\n{tracebacks[0]}"
        growth = rss_bytes() - baseline
        assert growth < 64 << 20, f"memory grew by {growth / 2**20:.0f} MB over {len(cases)} cases"
        bus.inject("/mocap/skeleton", good)
        published = len(bus.messages("/features"))
        for k in range(40):
            bus.inject("/mocap/pose", Pose(
                skeleton=good.fingerprint(), clip="after", frame=k, time_ns=round(k * 1e9 / 120),
                root_position=root[k], rotations=rotations[k]))
        node.spin_once(0.0)
        after = [m for m in bus.messages("/features")[published:] if isinstance(m, Features)]
        assert len(after) >= 8 and all(np.isfinite(m.torques).all() for m in after), (
            f"{len(after)} features after the campaign")
        grown_kib = peak_kib() - start_kib
    return {"reached": len(cases) - refused, "refused": refused, "grown_kib": grown_kib}


def _check(reports: list[dict[str, int]], cases: int) -> None:
    counts = totals(reports)
    assert sum(counts.values()) == cases and counts["reached"] > cases // 2, counts


def humanoid_cases(first: int, last: int, directory: Path) -> dict[str, int]:
    """Cases ``first .. last - 1`` of the ten thousand of the hand-made humanoid."""
    return fuzz(range(first, last), 1, directory)


def finger_cases(first: int, last: int, directory: Path) -> dict[str, int]:
    """Cases ``first .. last - 1`` of CMU's BVH skeleton: 57 joints with fingers and eyes
    (rigid small bones)."""
    clip = load_clip(find_data_dir() / "cmu_bvh/10/10_01.bvh").slice(0, 240)
    assert clip.rate_hz == 120.0
    return fuzz(range(first, last), 2, directory, clip.skeleton,
                (clip.root_positions, clip.rotations))


def test_fuzz_a_few_hundred_messages(tmp_path: Path) -> None:
    _check([fuzz(range(300), 0, tmp_path)], 300)


@pytest.mark.slow
def test_fuzz_a_real_skeleton_with_fingers(data_dir: Path, tmp_path: Path) -> None:
    """3,000 cases (`finger_cases`), split over the cores (`tests.campaign`); ``data_dir``
    skips (or fails) here, before the workers, when the data folder is missing."""
    _check(in_workers(__name__, "finger_cases", 3000, tmp_path), 3000)


@pytest.mark.slow
def test_fuzz_ten_thousand_messages(tmp_path: Path) -> None:
    """Split over the cores (`tests.campaign`)."""
    _check(in_workers(__name__, "humanoid_cases", 10_000, tmp_path), 10_000)
