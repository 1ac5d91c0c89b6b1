"""Every clip of the shared data folder loads, with rigid bones, a human height, and BVH world
positions that agree with an independent reader (bvhio).

One pass over the folder (module fixture, the files split over the cores, `tests.campaign`)
loads each file once and records what the tests check; bvhio reads a copy of each BVH cut
down to 24 evenly spaced frames (its parser is too slow for every frame), written to a
temporary folder.
"""

from __future__ import annotations

import csv
from dataclasses import asdict, dataclass
from pathlib import Path

import bvhio
import numpy as np
import pytest

from nodes.mocap_streamer import (
    MocapFormatError,
    forward_kinematics,
    load_clip,
    standing_height,
)
from nodes.mocap_streamer.motion import Y_UP_TO_Z_UP
from protocol.messages import SEMANTIC_JOINTS
from tests.campaign import in_workers
from tests.conftest import find_data_dir

pytestmark = pytest.mark.slow

BVHIO_FRAMES = 24

SEMANTIC_BY_SOURCE = {
    "cmu_asfamc": ("lwrist", "rwrist", "lfoot", "rfoot", "head", "lradius", "rradius", "ltibia",
                   "rtibia", "thorax"),
    "hdm05_asfamc": ("lwrist", "rwrist", "lfoot", "rfoot", "head", "lradius", "rradius", "ltibia",
                     "rtibia", "thorax"),
    "cmu_bvh": ("lHand", "rHand", "lFoot", "rFoot", "head", "lForeArm", "rForeArm", "lShin",
                "rShin", "chest"),
    "mhad_bvh": ("LeftHand", "RightHand", "LeftFoot", "RightFoot", "Head", "LeftForeArm",
                 "RightForeArm", "LeftLeg", "RightLeg", "spine2"),
    "accad_bvh": ("LeftHand", "RightHand", "LeftFoot", "RightFoot", "Head", "LeftForeArm",
                  "RightForeArm", "LeftLeg", "RightLeg", "Spine1"),
    "bandai_bvh": ("Hand_L", "Hand_R", "Foot_L", "Foot_R", "Head", "LowerArm_L", "LowerArm_R",
                   "LowerLeg_L", "LowerLeg_R", "Chest"),
}


@dataclass(frozen=True, slots=True)
class Clip:
    """What one file's load showed."""

    file: str                    # path relative to the data folder
    source: str                  # its top folder, e.g. "mhad_bvh"
    error: str                   # "" when it loaded
    frames: int = 0
    rate_hz: float = 0.0
    height_m: float = 0.0
    bone_error_m: float = 0.0    # largest change of any bone length across frames
    semantic: tuple[str, ...] = ()
    bvhio_error_m: float = -1.0  # largest world-position disagreement with bvhio, -1 for AMC


def _bvhio_positions(path: Path, frames: np.ndarray, scratch: Path) -> tuple[list[str], np.ndarray]:
    lines = path.read_text().splitlines()
    frame_time = next(i for i, line in enumerate(lines) if line.strip().startswith("Frame Time"))
    data = [line for line in lines[frame_time + 1:] if line.strip()]
    cut = scratch / path.name
    cut.write_text(
        "\n".join(
            [*lines[: frame_time - 1], f"Frames: {len(frames)}", lines[frame_time]]
            + [data[k] for k in frames]
        )
        + "\n"
    )
    root = bvhio.readAsHierarchy(str(cut))
    layout = [joint for joint, _, _ in root.layout()]
    positions = np.empty((len(frames), len(layout), 3))
    for k in range(len(frames)):
        root.loadPose(k)
        positions[k] = [tuple(joint.PositionWorld) for joint in layout]
    return [joint.Name for joint in layout], positions


def _survey_one(data_dir: Path, path: Path, scratch: Path) -> Clip:
    relative = path.relative_to(data_dir).as_posix()
    source = relative.split("/")[0]
    try:
        motion = load_clip(path)
    except (MocapFormatError, OSError) as error:
        return Clip(relative, source, str(error) or repr(error))
    skeleton = motion.skeleton
    positions, _ = forward_kinematics(skeleton, motion.root_positions, motion.rotations)
    child = np.arange(1, len(skeleton.parents))
    lengths = np.linalg.norm(positions[:, child] - positions[:, skeleton.parents[child]], axis=2)
    bone_error = float(np.abs(lengths - np.linalg.norm(skeleton.offsets[child], axis=1)).max())
    bvhio_error = -1.0
    if path.suffix == ".bvh":
        frames = np.unique(np.linspace(0, motion.frames - 1, BVHIO_FRAMES).round().astype(int))
        names, reference = _bvhio_positions(path, frames, scratch)
        ours = Y_UP_TO_Z_UP.inv().apply(positions[frames].reshape(-1, 3)).reshape(
            len(frames), -1, 3
        )
        common = [n for n in names if n in skeleton.joint_names]
        index = [skeleton.joint_names.index(n) for n in common]
        theirs = reference[:, [names.index(n) for n in common]] * 0.01   # centimetres
        bvhio_error = float(np.abs(ours[:, index] - theirs).max())
    return Clip(
        relative,
        source,
        "",
        frames=motion.frames,
        rate_hz=motion.rate_hz,
        height_m=standing_height(skeleton),
        bone_error_m=bone_error,
        semantic=tuple(skeleton.joint_names[j] for j in skeleton.semantic),
        bvhio_error_m=bvhio_error,
    )


def _files(data_dir: Path) -> list[Path]:
    """The folder's BVH and AMC files, sorted."""
    return sorted(p for p in data_dir.rglob("*") if p.suffix in (".bvh", ".amc"))


def surveyed(first: int, last: int, scratch: Path) -> dict[str, list[dict[str, object]]]:
    """The `Clip` fields of files ``first .. last - 1`` (`_files`), bvhio's copies written to
    ``scratch``."""
    data_dir = find_data_dir()
    return {"clips": [asdict(_survey_one(data_dir, path, scratch))
                      for path in _files(data_dir)[first:last]]}


@pytest.fixture(scope="module")
def survey(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> list[Clip]:
    """Every file's `Clip` (`surveyed`, split over the cores), its names a tuple again."""
    reports = in_workers(__name__, "surveyed", len(_files(data_dir)),
                         tmp_path_factory.mktemp("bvhio"))
    return [Clip(**{**fields, "semantic": tuple(fields["semantic"])})
            for report in reports for fields in report["clips"]]


def test_every_file_loads(survey, data_dir, labelled_clips):
    failures = [f"{clip.file}: {clip.error}" for clip in survey if clip.error]
    assert not failures, "\n".join(failures)
    loaded = {clip.file: clip for clip in survey}
    assert len(labelled_clips) == 345
    for row in labelled_clips:
        assert row["file"] in loaded, row["file"]
        assert loaded[row["file"]].rate_hz == float(row["frame_rate"]), row["file"]
    with open(data_dir / "manifest.csv", newline="", encoding="utf-8") as handle:
        manifest = {row["file"]: row for row in csv.DictReader(handle)}
    for clip in survey:
        assert clip.frames == int(manifest[clip.file]["frames"]), clip.file


def test_bones_keep_their_length(survey):
    worst = max(survey, key=lambda clip: clip.bone_error_m)
    assert worst.bone_error_m < 1e-9, worst.file


def test_standing_height_is_human(survey):
    outside = [(c.file, round(c.height_m, 3)) for c in survey if not 1.3 <= c.height_m <= 2.1]
    assert not outside


def test_bvh_world_positions_agree_with_bvhio(survey):
    bvh = [clip for clip in survey if clip.bvhio_error_m >= 0]
    assert len(bvh) == 106
    worst = max(bvh, key=lambda clip: clip.bvhio_error_m)
    assert worst.bvhio_error_m < 1e-3, worst.file


def test_semantic_maps_per_source(survey):
    for clip in survey:
        assert clip.semantic == SEMANTIC_BY_SOURCE[clip.source], clip.file
        assert len(clip.semantic) == len(SEMANTIC_JOINTS)
