"""``torquematch features`` and ``torquematch bench features`` as real processes."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from protocol.messages import FEATURE_SETS
from tools.launch_engine.testing import Command

CLIP = "hdm05_asfamc/bd/HDM_bd_squat1Reps_001_120.amc"


def test_features_of_a_clip(data_dir: Path, tmp_path: Path) -> None:
    out, model = tmp_path / "squat.npz", tmp_path / "body.xml"
    with Command("features", str(data_dir / CLIP), "-o", str(out), "--rate", "30",
                 "--mass", "80", "--body", "actor", "--sharp-cutoff", "30",
                 "--dump-model", str(model)) as command:
        assert command.wait(120) == 0, command.stderr
        assert command.stdout == ""
        assert "output frames at 30 Hz" in command.stderr
    with np.load(out, allow_pickle=False) as arrays:
        frames = len(arrays["frame"])
        assert frames > 30
        for name, size in FEATURE_SETS.items():
            assert arrays[name].shape == (frames, size)
            assert np.isfinite(arrays[name]).all()
        assert arrays["contact_force"].shape == (frames, 3)
        assert arrays["residual"].shape == (frames, 6)
        assert arrays["time_ns"].dtype == np.int64
        assert float(arrays["mass_kg"]) == 80.0 and str(arrays["body"]) == "actor"
        assert str(arrays["filter"]) == "zero-phase"
        assert float(arrays["impact_cutoff_hz"]) == 20.0
        assert float(arrays["sharp_cutoff_hz"]) == 30.0
        # starting and ending at rest, the feet carry the body weight on average
        assert 0.85 < np.mean(arrays["contact_force"][:, 2]) / 9.81 < 1.15
    body = mujoco.MjModel.from_xml_path(str(model))
    assert abs(body.body_mass.sum() - 80.0) < 1e-6


def test_bad_clip_and_nothing_to_do(tmp_path: Path, data_dir: Path) -> None:
    with Command("features", str(tmp_path / "missing.bvh"), "-o", str(tmp_path / "x.npz")) as c:
        assert c.wait(60) == 2
        assert c.stderr.count("\n") == 0 and "missing.bvh" in c.stderr
        assert not (tmp_path / "x.npz").exists()
    with Command("features", str(data_dir / CLIP)) as c:
        assert c.wait(60) == 2
        assert "nothing to do" in c.stderr


@pytest.mark.slow
def test_report_prints_the_ground_truth_figures(data_dir: Path) -> None:
    """``--report`` on CMU 02_05's body: every scenario at both rates, the drops' peaks
    within 25% of the simulated truth at 120 Hz, the free fall's torques within 5%, the
    two-foot weight shift's split within 25%, the seat carrying a share of a seated body,
    the hands a share of a crouch on hands and feet."""
    clip = data_dir / "cmu_asfamc/02/02_05.amc"
    with Command("features", str(clip), "--report") as command:
        assert command.wait(600) == 0, command.stderr
        report = json.loads(command.stdout)
    scenarios = report["scenarios"]
    assert set(scenarios) == {"fall", "balance", "drop_4cm", "drop_10cm", "hop", "two_feet",
                              "seated", "hands_floor"}
    for figures in scenarios.values():
        assert set(figures) == {"120 Hz", "30 Hz"}
    for drop in ("drop_4cm", "drop_10cm"):
        found = scenarios[drop]["120 Hz"]
        assert found["peak_grf_truth"] > 4.0
        assert abs(found["peak_grf"] - found["peak_grf_truth"]) < 0.25 * found["peak_grf_truth"]
    assert scenarios["fall"]["120 Hz"]["torque_error"] < 0.05
    assert scenarios["fall"]["120 Hz"]["grf_error"] is None      # no floor, no GRF
    assert scenarios["balance"]["120 Hz"]["split_error"] is None  # the left foot is lifted
    assert scenarios["two_feet"]["120 Hz"]["split_error"] < 0.25
    assert scenarios["seated"]["120 Hz"]["seat_force"] > 0.3
    assert scenarios["hands_floor"]["120 Hz"]["hand_force"] > 0.1


def test_bench_prints_json_figures(data_dir: Path) -> None:
    with Command("bench", "features", "--data", str(data_dir), "--limit", "3") as command:
        assert command.wait(180) == 0, command.stderr
        report = json.loads(command.stdout)
    assert report["clips"] == 3 and report["cores"] == 1
    assert report["input_frames"] > 0 and report["input_frames_per_s"] > 0
    for stage in ("load", "model", "filter_differences", "mj_inverse", "contact_solve",
                  "features"):
        assert stage in report["seconds"]
    assert report["target_input_frames_per_s"] == 5000.0
