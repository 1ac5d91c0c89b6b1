"""Every clip of the data folder, and the biomechanics of its walks (default settings).

- Every clip gives finite features for every output frame, and no torque peaks above 10
  N·m/kg but the knee flip of HDM05 dg lieDownFloor 014 (the data README's glitch), whose
  implausible frames are reported (the clips split over the cores, `tests.campaign`).
- Level walking (CMU 02_01 and 02_02, the ACCAD and Bandai-Namco walks; not CMU subject 03
  on uneven terrain): per clip, the median over strides of the per-stride peak sagittal
  ankle torque (plantarflexion, about the heading frame's medio-lateral axis) is between 0.8
  and 2.5 N·m/kg and of the per-stride peak vertical ground reaction force between 1.0 and
  1.6 body weights, the ranges gait laboratories report. Bandai's "happy" and "active"
  walks are stylised, bouncing gaits: their centre of mass rises and falls by 13-14 cm,
  against 4-5 cm in its normal walks, so the kinematics alone, ``m (g + z̈_com)``, demand
  about 2 body weights at each step. For these two the test checks instead that the
  estimated peaks are that demand (within 10%, computed here from MuJoCo's centre of mass
  and scipy's filter, without the estimator), and bounded.
- Over every walking frame, subject 03's uneven terrain included, the median residual root
  force is under 10% of body weight, and no frame (broken ones of 03_02 included) has a
  joint torque spike; over the level walks the median ankle peak is within 1.2-1.8 N·m/kg.
- Level walks never take quiet support (`quiet_windows`, the impact cut-off in long single
  support) between strides: their feet change every 0.1-0.5 s, so it can appear only where
  the clip cuts a stride, within half a second of its ends.
- Sitting down and the cartwheel: the median residual root force of each class under
  10% BW.
- Kicks, jumps and runs: no knee is ever a support (a still knee above its moving foot
  took the body's weight in 14 of these 103 clips, CMU BVH 10_01's kick peaking at 9.3
  N·m/kg).
"""

from __future__ import annotations

import itertools
from pathlib import Path

import mujoco
import numpy as np
import pytest
from scipy import signal

from nodes.mocap_streamer import load_clip
from nodes.torque_estimator import BodyConfig, BodyModel, EstimatorConfig, build_body, estimate
from nodes.torque_estimator.dynamics import Smoother, quiet_windows
from nodes.torque_estimator.model import GRAVITY, qpos_from_poses
from tests.campaign import in_workers
from tests.conftest import find_data_dir, read_labelled_clips

pytestmark = pytest.mark.slow

STYLISED = ("dataset-1_walk_happy_001", "dataset-2_walk_active_001")
GLITCH = "hdm05_asfamc/dg/HDM_dg_lieDownFloor_014_120.amc"   # the data README's knee flip
NO_KNEELING = {"kicking", "jumping_jacks", "jumping_in_place", "forward_jumping", "running"}
FIELDS = ("com", "torques", "positions", "rotations", "contact_force", "residual")


def finite_features(first: int, last: int, directory: Path) -> dict[str, int]:
    """Clips ``first .. last - 1`` of labels.csv checked as the module docstring says; how
    many of them are of a class in `NO_KNEELING` (``directory``, which `tests.campaign` gives
    each worker, is not needed)."""
    data_dir = find_data_dir()
    bodies = {}
    kneeless = 0
    for row in read_labelled_clips(data_dir)[first:last]:
        motion = load_clip(data_dir / row["file"])
        key = motion.skeleton.fingerprint()
        if key not in bodies:
            bodies[key] = build_body(motion.skeleton, BodyConfig())
        track = estimate(bodies[key], motion.root_positions, motion.rotations, motion.rate_hz)
        assert len(track.frame) >= motion.duration_s * 30.0, row["file"]
        for name in FIELDS:
            assert np.isfinite(getattr(track.features, name)).all(), (row["file"], name)
        peak = np.linalg.norm(track.features.torques, axis=2).max()
        if row["file"] == GLITCH:
            assert track.implausible > 0                        # reported, not hidden
        else:
            assert peak <= 10.0, (row["file"], peak)
        if row["class"] in NO_KNEELING:
            knees = [i for i, c in enumerate(bodies[key].contacts)
                     if c.name in ("l_knee", "r_knee")]
            assert not track.features.weights[:, knees].any(), row["file"]
            kneeless += 1
    return {"kneeless": kneeless}


def test_every_clip_gives_finite_features(labelled_clips, tmp_path) -> None:
    """`finite_features` of every clip, split over the cores (`tests.campaign`)."""
    reports = in_workers(__name__, "finite_features", len(labelled_clips), tmp_path)
    assert sum(report["kneeless"] for report in reports) >= 100


def strides(weights_force: np.ndarray, rate_hz: float) -> list[tuple[int, int]]:
    """Frame ranges between successive foot strikes (the foot's load rising over 5% BW)."""
    loaded = weights_force > 0.05
    strikes = np.flatnonzero(loaded[1:] & ~loaded[:-1]) + 1
    return [(a, b) for a, b in itertools.pairwise(strikes) if (b - a) / rate_hz < 2.5]


def vertical_demand(body: BodyModel, root_positions: np.ndarray, rotations: np.ndarray,
                    rate_hz: float) -> np.ndarray:
    """(T,) body weights: ``1 + z̈_com / g``, the vertical ground force the motion needs,
    from MuJoCo's whole-body centre of mass low-passed at 6 Hz (zero phase)."""
    data = mujoco.MjData(body.model)
    height = np.empty(len(root_positions))
    for t, qpos in enumerate(qpos_from_poses(body, root_positions, rotations)):
        data.qpos[:] = qpos
        mujoco.mj_kinematics(body.model, data)
        mujoco.mj_comPos(body.model, data)
        height[t] = data.subtree_com[1, 2]
    sos = signal.butter(2, 6.0, fs=rate_hz, output="sos")
    smooth = signal.sosfiltfilt(sos, height)
    return 1.0 + np.gradient(np.gradient(smooth, 1 / rate_hz), 1 / rate_hz) / GRAVITY


@pytest.fixture(scope="module")
def walks(walking_rows, data_dir) -> dict[str, dict[str, object]]:
    results = {}
    for row in walking_rows:
        motion = load_clip(data_dir / row["file"])
        body = build_body(motion.skeleton, BodyConfig())
        track = estimate(body, motion.root_positions, motion.rotations, motion.rate_hz,
                         output_rate_hz=motion.rate_hz)
        f = track.features
        names = [c.name for c in body.contacts]
        vertical = f.contact_force[:, 2] / GRAVITY
        demand = vertical_demand(body, motion.root_positions, motion.rotations, motion.rate_hz)
        peaks_grf, peaks_ankle, peaks_demand = [], [], []
        for side, prefix in enumerate("lr"):
            foot = [i for i, n in enumerate(names)
                    if n.startswith(prefix + "_") and n[2:].split("_")[0] in ("heel", "ball",
                                                                              "toe")]
            load = f.point_forces[:, foot, 2].sum(axis=1) / GRAVITY
            for a, b in strides(load, motion.rate_hz):
                peaks_grf.append(vertical[a:b].max())
                peaks_demand.append(demand[a:b].max())
                peaks_ankle.append(f.torques_heading[a:b, 2 + side, 1].max())
        results[row["clip_id"]] = {
            "subject": row["subject"],
            "grf": peaks_grf,
            "demand": peaks_demand,
            "ankle": peaks_ankle,
            "residual": np.linalg.norm(f.residual[:, :3], axis=1) / GRAVITY,
            "torque_max": float(np.abs(f.torques).max()),
        }
    return results


def test_level_walking_matches_gait_laboratories(walks) -> None:
    checked = 0
    for clip, result in walks.items():
        if result["subject"] == "cmu03" or clip in STYLISED or not result["grf"]:
            continue
        checked += 1
        grf, ankle = np.median(result["grf"]), np.median(result["ankle"])
        assert 1.0 <= grf <= 1.6, f"{clip}: peak vertical GRF {grf:.2f} BW"
        assert 0.8 <= ankle <= 2.5, f"{clip}: peak ankle plantarflexion {ankle:.2f} N·m/kg"
    assert checked >= 9


def test_median_ankle_peak_over_level_walks(walks) -> None:
    """Over the level walks (as above), the median of the per-walk median sagittal ankle
    peaks is within 1.2-1.8 N·m/kg, the range of gait laboratories."""
    medians = [np.median(result["ankle"]) for clip, result in walks.items()
               if result["subject"] != "cmu03" and clip not in STYLISED and result["ankle"]]
    assert len(medians) >= 9
    assert 1.2 <= np.median(medians) <= 1.8, sorted(medians)


def test_seats_and_cartwheels_leave_little_residual(labelled_clips, data_dir) -> None:
    """Sitting down and the cartwheel (hands on the floor): over every frame of each class,
    the median residual root force is under 10% BW, and per sit-down clip under 2% (the
    still, low pelvis sits on a seat: before it was a contact candidate, MHAD s01's and
    s07's sit-downs kept 11-12%)."""
    residuals: dict[str, list[np.ndarray]] = {"sitting_down": [], "cartwheel": []}
    for row in labelled_clips:
        if row["class"] not in residuals:
            continue
        motion = load_clip(data_dir / row["file"])
        body = build_body(motion.skeleton, BodyConfig())
        track = estimate(body, motion.root_positions, motion.rotations, motion.rate_hz)
        residual = np.linalg.norm(track.features.residual[:, :3], axis=1) / GRAVITY
        residuals[row["class"]].append(residual)
        if row["class"] == "sitting_down":
            assert np.median(residual) < 0.02, (row["file"], np.median(residual))
    assert len(residuals["sitting_down"]) >= 7 and residuals["cartwheel"]
    for kind, values in residuals.items():
        assert np.median(np.concatenate(values)) < 0.10, kind


def test_stylised_walks_get_the_force_their_bounce_demands(walks) -> None:
    for clip in STYLISED:
        result = walks[clip]
        grf, demand = np.median(result["grf"]), np.median(result["demand"])
        assert demand > 1.6, f"{clip}: the kinematics demand only {demand:.2f} BW"
        assert abs(grf - demand) < 0.10 * demand, f"{clip}: {grf:.2f} BW for {demand:.2f}"
        assert grf <= 2.5
        assert 0.8 <= np.median(result["ankle"]) <= 2.5


def test_walking_residual_and_no_spikes(walks) -> None:
    residual = np.concatenate([r["residual"] for r in walks.values()])
    assert np.median(residual) < 0.10
    uneven = np.concatenate([r["residual"] for r in walks.values() if r["subject"] == "cmu03"])
    assert np.median(uneven) < 0.10
    for clip, result in walks.items():
        assert result["torque_max"] < 5.0, f"{clip}: a torque of {result['torque_max']:.1f}"


def test_level_walks_take_no_quiet_support_between_strides(walking_rows, data_dir) -> None:
    config = EstimatorConfig()
    checked = 0
    for row in walking_rows:
        if row["subject"] == "cmu03":                     # stepping over obstacles, slowly
            continue
        motion = load_clip(data_dir / row["file"])
        body = build_body(motion.skeleton, BodyConfig())
        qpos = qpos_from_poses(body, motion.root_positions, motion.rotations)
        at_impact = Smoother(body, motion.rate_hz, config).segment(qpos, impact=True)
        quiet = quiet_windows(body, at_impact, motion.rate_hz, config,
                              np.zeros(len(qpos), dtype=bool))
        weight = quiet.keep(np.ones(len(quiet), dtype=bool))
        half = round(0.5 * motion.rate_hz)
        assert not weight[half:-half].any(), (row["file"], np.flatnonzero(weight) / motion.rate_hz)
        checked += 1
    assert checked >= 11
