"""Fixtures of the torque estimator tests: a hand-made humanoid skeleton (Z-up, facing +X,
metres) with a smooth synthetic motion, and real clips of the data folder (one per source)."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from protocol.messages import SEMANTIC_JOINTS, Skeleton

#: name, parent, offset (x forward, y left, z up)
HUMANOID: tuple[tuple[str, str | None, tuple[float, float, float]], ...] = (
    ("pelvis", None, (0.0, 0.0, 0.0)),
    ("lhip", "pelvis", (0.0, 0.09, -0.06)),
    ("lknee", "lhip", (0.0, 0.0, -0.42)),
    ("lankle", "lknee", (0.0, 0.0, -0.42)),
    ("ltoe", "lankle", (0.14, 0.0, -0.06)),
    ("ltoe_end", "ltoe", (0.05, 0.0, 0.0)),
    ("rhip", "pelvis", (0.0, -0.09, -0.06)),
    ("rknee", "rhip", (0.0, 0.0, -0.42)),
    ("rankle", "rknee", (0.0, 0.0, -0.42)),
    ("rtoe", "rankle", (0.14, 0.0, -0.06)),
    ("rtoe_end", "rtoe", (0.05, 0.0, 0.0)),
    ("spine", "pelvis", (0.0, 0.0, 0.12)),
    ("chest", "spine", (0.0, 0.0, 0.25)),
    ("neck", "chest", (0.0, 0.0, 0.2)),
    ("head", "neck", (0.0, 0.0, 0.1)),
    ("head_end", "head", (0.0, 0.0, 0.15)),
    ("lclavicle", "chest", (0.0, 0.03, 0.18)),
    ("lshoulder", "lclavicle", (0.0, 0.15, 0.0)),
    ("lelbow", "lshoulder", (0.0, 0.28, 0.0)),
    ("lwrist", "lelbow", (0.0, 0.26, 0.0)),
    ("lhand_end", "lwrist", (0.0, 0.08, 0.0)),
    ("rclavicle", "chest", (0.0, -0.03, 0.18)),
    ("rshoulder", "rclavicle", (0.0, -0.15, 0.0)),
    ("relbow", "rshoulder", (0.0, -0.28, 0.0)),
    ("rwrist", "relbow", (0.0, -0.26, 0.0)),
    ("rhand_end", "rwrist", (0.0, -0.08, 0.0)),
)

SEMANTIC_NAMES = {
    "lwrist": "lwrist", "rwrist": "rwrist", "lankle": "lankle", "rankle": "rankle",
    "head": "head", "lelbow": "lelbow", "relbow": "relbow", "lknee": "lknee",
    "rknee": "rknee", "chest": "chest",
}


def make_skeleton(root_rest: Rotation | None = None) -> Skeleton:
    """The hand-made humanoid; ``root_rest`` rotates it as a whole (a source's up axis)."""
    names = tuple(name for name, _, _ in HUMANOID)
    parents = np.array([-1 if p is None else names.index(p) for _, p, _ in HUMANOID],
                       dtype=np.int32)
    offsets = np.array([o for _, _, o in HUMANOID], dtype=np.float64)
    rest = np.tile([1.0, 0.0, 0.0, 0.0], (len(names), 1))
    if root_rest is not None:
        rest[0] = root_rest.as_quat(scalar_first=True)
        offsets = offsets @ root_rest.as_matrix()
    semantic = np.array([names.index(SEMANTIC_NAMES[s]) for s in SEMANTIC_JOINTS],
                        dtype=np.int32)
    return Skeleton(name="test humanoid", joint_names=names, parents=parents, offsets=offsets,
                    rest_rotations=rest, semantic=semantic)


def chain_under(skeleton: Skeleton, joint: int, extra: int) -> Skeleton:
    """``skeleton`` with a chain of ``extra`` 1 cm bones added below joint ``joint``."""
    count = len(skeleton.joint_names)
    parents = np.concatenate([skeleton.parents, np.arange(count - 1, count + extra - 1)])
    parents[count] = joint
    return dataclasses.replace(
        skeleton, name=f"{skeleton.name} + {extra}",
        joint_names=(*skeleton.joint_names, *(f"link{i}" for i in range(extra))),
        parents=parents.astype(np.int32),
        offsets=np.concatenate([skeleton.offsets, np.tile([0.0, 0.0, 0.01], (extra, 1))]),
        rest_rotations=np.concatenate([skeleton.rest_rotations,
                                       np.tile([1.0, 0.0, 0.0, 0.0], (extra, 1))]),
    )


def make_motion(skeleton: Skeleton, frames: int = 240, rate_hz: float = 120.0,
                seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Smooth joint rotations (< 0.3 rad at < 1.5 Hz) and a slowly moving root."""
    rng = np.random.default_rng(seed)
    joints = len(skeleton.joint_names)
    t = np.arange(frames)[:, None, None] / rate_hz
    amplitude = rng.uniform(0.0, 0.3, size=(1, joints, 3))
    frequency = rng.uniform(0.3, 1.5, size=(1, joints, 3))
    phase = rng.uniform(0.0, 2 * np.pi, size=(1, joints, 3))
    rotvec = amplitude * np.sin(2 * np.pi * frequency * t + phase)
    leaves = [j for j in range(joints) if j not in set(skeleton.parents.tolist())]
    rotvec[:, leaves] = 0.0
    rotations = Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_quat(scalar_first=True)
    rotations = rotations.reshape(frames, joints, 4)
    root = np.zeros((frames, 3))
    root[:, 0] = 0.5 * t[:, 0, 0]
    root[:, 2] = 0.95 + 0.02 * np.sin(2 * np.pi * t[:, 0, 0])
    return root, rotations


CHECKOUT = Path(__file__).resolve().parents[4]


@pytest.fixture(autouse=True)
def no_mujoco_log_in_the_checkout() -> Iterator[None]:
    """MuJoCo's default warning handler appends to MUJOCO_LOG.TXT in the working directory;
    `mujoco_log.route_warnings` must keep every test of the estimator from writing one."""
    log = CHECKOUT / "MUJOCO_LOG.TXT"
    before = log.exists()
    yield
    assert before or not log.exists(), f"the test wrote {log}"


@pytest.fixture(scope="session")
def humanoid() -> Skeleton:
    return make_skeleton()


@pytest.fixture(scope="session")
def clips_by_source(data_dir: Path) -> dict[str, Path]:
    """One clip of each source (and skeleton convention) in the data folder."""
    wanted = {
        "cmu_asf": "cmu_asfamc/02/02_01.amc",
        "hdm05_asf": "hdm05_asfamc/bd/HDM_bd_squat1Reps_001_120.amc",
        "cmu_bvh": "cmu_bvh/10/10_01.bvh",
        "mhad": "mhad_bvh/s01/skl_s01_a05_r01.bvh",
        "accad": "accad_bvh/Male1/Male1_B3_Walk.bvh",
        "accad_no_tospine": "accad_bvh/Male2/Male2_C19_RunToJumpToWalk.bvh",
        "bandai": "bandai_bvh/dataset-1/dataset-1_walk_normal_001.bvh",
    }
    return {key: data_dir / path for key, path in wanted.items()}


@pytest.fixture(scope="session")
def walking_rows(labelled_clips: list[dict[str, str]]) -> list[dict[str, str]]:
    return [row for row in labelled_clips if row["class"] == "walking"]



@pytest.fixture(scope="session")
def data_skeletons(data_dir: Path, labelled_clips: list[dict[str, str]]) -> list[Skeleton]:
    """Every distinct skeleton of the data folder: each BVH file's HIERARCHY (parsed without
    its motion) and each ASF (through one of its clips)."""
    from nodes.mocap_streamer import load_clip
    from nodes.mocap_streamer.bvh import make_decoder, parse_hierarchy

    found: dict[str, Skeleton] = {}
    asf_folders: set[Path] = set()
    for row in labelled_clips:
        path = data_dir / row["file"]
        if path.suffix == ".bvh":
            lines = path.read_text(encoding="latin-1").split("\n")
            hierarchy, _ = parse_hierarchy(lines, path=path)
            skeleton = make_decoder(hierarchy, path=path).skeleton
        elif path.parent not in asf_folders:
            asf_folders.add(path.parent)
            skeleton = load_clip(path).skeleton
        else:
            continue
        found.setdefault(skeleton.fingerprint(), skeleton)
    return list(found.values())
