"""Database motions as figures: the source clip, resampled to the database rate, posed."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from nodes.foxglove_bridge.dbposes import MotionPoses
from nodes.mocap_streamer import forward_kinematics, load_clip, resample
from protocol.database import Motion, write_database
from protocol.messages import FEATURE_SETS

CLIP = "cmu_asfamc/01/01_01.amc"


def _database(path: Path, data_dir: Path, frames: int) -> Path:
    motions = [
        Motion(name="01_01", file=CLIP, subject="cmu_01", label="jumping", first_row=0,
               frames=frames, rate_hz=30.0),
        Motion(name="gone", file="nowhere/missing.bvh", subject="x", label="", first_row=frames,
               frames=10, rate_hz=30.0),
    ]
    parts = [{name: np.zeros((m.frames, dim), np.float32) for name, dim in FEATURE_SETS.items()}
             for m in motions]
    write_database(path, motions=motions, parts=parts, manifest={
        "build": {"rate_hz": 30.0, "filter": "zero-phase", "mass_kg": 70.0,
                  "body": "canonical", "cutoff_hz": 6.0, "data_dir": str(data_dir)},
        "scaling": "standard", "software": {}})
    return path


@pytest.fixture(scope="module")
def reference(data_dir: Path) -> tuple[np.ndarray, int]:
    clip = resample(load_clip(data_dir / CLIP), 30.0)
    positions, _ = forward_kinematics(clip.skeleton, clip.root_positions, clip.rotations)
    return positions, clip.frames


def test_a_motion_is_its_clip_at_the_database_rate(tmp_path: Path, data_dir: Path,
                                                   reference: tuple[np.ndarray, int]) -> None:
    positions, frames = reference
    poses = MotionPoses(_database(tmp_path / "db", data_dir, frames), background=False)
    figure = poses.get("01_01")
    assert figure is not None
    assert (figure.label, figure.subject, figure.frames) == ("jumping", "cmu_01", frames)
    np.testing.assert_allclose(figure.positions, positions, atol=1e-9)
    assert poses.get("01_01") is figure  # cached


def test_background_loading_answers_none_until_the_clip_is_read(
        tmp_path: Path, data_dir: Path, reference: tuple[np.ndarray, int]) -> None:
    poses = MotionPoses(_database(tmp_path / "db", data_dir, reference[1]))
    try:
        assert poses.get("01_01") is None
        deadline = time.monotonic() + 30
        while (figure := poses.get("01_01")) is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert figure is not None and figure.frames == reference[1]
    finally:
        poses.close()


def test_unknown_and_unreadable_motions_give_no_figure(tmp_path: Path, data_dir: Path,
                                                       reference: tuple[np.ndarray, int],
                                                       caplog: pytest.LogCaptureFixture) -> None:
    poses = MotionPoses(_database(tmp_path / "db", data_dir, reference[1]), background=False)
    assert poses.get("not in the database") is None
    assert poses.get("gone") is None
    assert poses.failures == 1
    assert "missing.bvh" in caplog.text


def test_the_cache_is_bounded(tmp_path: Path, data_dir: Path,
                              reference: tuple[np.ndarray, int]) -> None:
    poses = MotionPoses(_database(tmp_path / "db", data_dir, reference[1]), background=False,
                        cached=1)
    assert poses.get("01_01") is not None
    poses.get("gone")
    assert list(poses._cache) == ["gone"]
