"""Against ground truth (`simulation`): the estimator's body of a real skeleton (CMU subject
02) simulated in MuJoCo with known joint torques and contact forces, recorded as a pose
sequence at 120 Hz (and every 4th frame at 30 Hz), which is all the estimator gets.

- *No floor*: free fall tracking a real walk (02_01) plus smooth random torques. Joint
  torques within 5% relative RMS error.
- *One-leg balance*: on the right foot, the arms tracking a real clip (02_05, punches) while
  the stance leg squats. Single support, so the ground reaction is determined by the motion:
  joint torques within 10% and vertical ground reaction force within 10% relative RMS
  error. (Double support is not used for torques: the internal forces between two planted
  feet, which a stiff PD controller produces in plenty, are unobservable from the
  kinematics by any inverse dynamics.)
- *Drops* from a platform 4 and 10 cm above the floor onto the stance foot (5.0 and 8.0 BW
  at touch-down): the landing's peak vertical force within 25% of the truth at 120 Hz,
  less than 0.3 BW estimated while nothing touches (the 6 Hz filter alone put 1-1.8 BW
  there), torques within 15%, the issue's figure (9.4% and 13.9%): the landing's window
  covers the foot's bounce and rocking after the touch-down (with 0.1 s of it, 17% and
  29%), and the ground explains it at the sharp cut-off, 35 Hz (at the impact cut-off
  alone, 20 Hz, 12.9% and 21.6%).
- *A hop*: its take-offs are impacts too, so the push is sharpened and the air after it
  mostly loses the force the 6 Hz filter smeared into it (1.5 BW without them, 0.7 with,
  0.12 at the sharp cut-off).
- *Where the rest of the error is*: from the exact, unfiltered poses the dynamics are
  within 15% on the drops and reproduce the one-leg force swing; with the 20 Hz impact
  cut-off the drops' torque error is that of the truth low-passed at 15 Hz, and the one-leg
  force, quiet support (`quiet_windows`) at the sharp cut-off, that of the truth low-passed
  at 35 Hz, its swing within 20% of the truth's (the 6 Hz filter alone: 29% short). What
  is missing is the band above, which the real clips' noise rules out outside the windows
  the ground explains (README, `torquematch features`).
- *Two feet*: standing on both, the weight shifted from side to side (`two_feet`): the
  vertical split between the feet within 25%.
- *Seated* on a box, leaning (`seated`): the seat carries most of the weight and the
  residual stays under 1% BW.
- *Hands on the floor*, crouching on hands and feet and rocking (`hands_floor`): priced like
  the feet, the hands carry within 25% of the truth's 0.2-0.4 BW, torques within 65%, the
  residual stays under 1% BW.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import signal

from nodes.mocap_streamer import load_clip
from nodes.torque_estimator import (
    BodyConfig,
    EstimatorConfig,
    build_body,
    estimate,
    poses_from_qpos,
)
from nodes.torque_estimator.contact import ContactRule
from nodes.torque_estimator.dynamics import (
    IMPACT_LEAD_S,
    IMPACT_RAMP_S,
    IMPACT_TAIL_S,
    SHARP_EDGE_S,
    InverseDynamics,
    Smoother,
    differences,
    impact_windows,
    quiet_support_allowed,
    quiet_windows,
    segment_kinematics,
)
from nodes.torque_estimator.model import BodyModel, qpos_from_poses
from nodes.torque_estimator.simulation import (
    RATE,
    Recording,
    fall,
    figures,
    hands_floor,
    one_leg,
    relative_rms,
    seated,
    smooth_reference,
    two_feet,
)


def reference(body: BodyModel, path) -> np.ndarray:
    clip = load_clip(path)
    return smooth_reference(body, qpos_from_poses(body, clip.root_positions, clip.rotations),
                            clip.rate_hz)


def estimated(recording: Recording, *, ground: bool):
    """The estimator's view: the recording as poses, default filter, all ball joints."""
    body = recording.body
    root, rotations = poses_from_qpos(body, recording.qpos)
    config = EstimatorConfig(ground=ground, max_root_speed=100.0)
    qpos = Smoother(body, RATE, config).segment(qpos_from_poses(body, root, rotations))
    qvel, qacc = differences(body.model, qpos, RATE)
    return InverseDynamics(body, config, rate_hz=RATE).run(qpos, qvel, qacc)


@pytest.fixture(scope="module")
def subject02(data_dir) -> BodyModel:
    return build_body(load_clip(data_dir / "cmu_asfamc/02/02_01.amc").skeleton,
                      BodyConfig(body="actor"))


def test_no_floor_torques_within_5_percent(subject02, data_dir) -> None:
    body = subject02
    recording = fall(body, reference(body, data_dir / "cmu_asfamc/02/02_01.amc"))
    assert recording.qpos[-1, 2] < -40.0                  # it really fell for 3 s
    dyn = estimated(recording, ground=False)
    error = relative_rms(dyn.torques[6:-6], recording.torques[6:-6])
    assert error < 0.05, f"no-floor joint torques: {error:.2%} relative RMS error"


@pytest.fixture(scope="module")
def arms(subject02, data_dir) -> np.ndarray:
    return reference(subject02, data_dir / "cmu_asfamc/02/02_05.amc")


@pytest.fixture(scope="module")
def balance(subject02, arms) -> Recording:
    return one_leg(subject02, arms)


def test_single_support_torques_and_ground_reaction(subject02, balance) -> None:
    recording = balance
    assert recording.com_offset.max() < 0.06              # it stayed balanced
    assert not recording.left_contact.any()                # on one foot throughout
    dyn = estimated(recording, ground=True)
    window = slice(24, -6)                                 # after landing on the floor
    torque_error = relative_rms(dyn.torques[window], recording.torques[window])
    grf_error = relative_rms(dyn.forces.sum(axis=1)[window, 2], recording.grf[window, 2])
    assert torque_error < 0.10, f"joint torques: {torque_error:.2%} relative RMS error"
    assert grf_error < 0.10, f"vertical GRF: {grf_error:.2%} relative RMS error"
    # the measure, the 10 semantic joints through the whole estimator: 10.5% while
    # the force solve's regularisation pulled the centre of pressure to the foot's middle,
    # 9.2% while the heel was one point (no room for the centre of pressure across it),
    # 7.2% at the 6 Hz filter, 3.5% with quiet support at the sharp cut-off
    found = figures(recording, start_s=0.2)
    assert found.torque_error < 0.05, found


@pytest.fixture(scope="module")
def drops(subject02, arms) -> dict[float, Recording]:
    return {drop_m: one_leg(subject02, arms, drop_m=drop_m, squat=0.0, seconds=1.3)
            for drop_m in (0.04, 0.10)}


@pytest.mark.parametrize(("drop_m", "torque_limit"), [(0.04, 0.15), (0.10, 0.15)])
def test_a_drop_keeps_its_landing_peak(drops, drop_m: float, torque_limit: float) -> None:
    recording = drops[drop_m]
    assert (~recording.touching).sum() > 0.05 * RATE        # it flew
    assert not recording.left_contact.any()
    found = figures(recording, start_s=0.1)
    assert found.peak_grf_truth > 4.0                      # a real impact
    assert abs(found.peak_grf - found.peak_grf_truth) < 0.25 * found.peak_grf_truth, found
    assert found.in_flight < 0.3, found                    # little before touch-down
    assert found.torque_error < torque_limit, found


def test_a_hop_sharpens_its_take_offs(subject02, arms) -> None:
    """The hop: a squat-and-extend push off the right foot that leaves the floor (three
    short flights, the foot rising at up to 0.5 m/s). With its take-offs as impacts the
    force estimated while nothing touches falls from 1.5 BW (the push smeared into the air)
    to under 1 BW, the vertical force error from 48% to under 40% and the torques' from 68%
    to under 62%; without them (``take_offs=False``) the air keeps its 1.5 BW. With the
    sharp cut-off (35 Hz where the ground explains it) the air gets under 0.3 BW (0.13), the
    force error falls under 30% (28%) and the torques from 59% to under 57% (56%). (Its last
    landing's core took 35 Hz while its extension, too near the clip's end, kept 20 Hz: the
    torques were 62%, its right ankle worst, hence a landing's band whole or not at all.)"""
    recording = one_leg(subject02, arms, squat=0.0, hop=0.5, seconds=2.0)
    assert (~recording.touching).sum() > 0.1 * RATE and recording.touching[-1]   # it flew
    found = figures(recording)
    assert found.peak_grf_truth > 5.0                                           # a push
    assert found.in_flight < 0.3, found
    assert found.grf_error < 0.30 and found.torque_error < 0.57, found
    blunt = figures(recording, config=EstimatorConfig(max_root_speed=100.0, sharp_cutoff_hz=20.0))
    assert blunt.in_flight < 1.0, blunt
    assert blunt.grf_error < 0.40 and blunt.torque_error < 0.60, blunt
    without = figures(recording, config=EstimatorConfig(max_root_speed=100.0, take_offs=False,
                                                        sharp_cutoff_hz=20.0))
    assert without.in_flight > 1.2, without


def test_two_feet_weight_shift_split(subject02, arms) -> None:
    """Both feet on the floor, the weight shifted from one to the other: the vertical split
    between the feet follows from the moment (the centre of pressure), within 25% relative
    RMS of the simulated one. The knee and ankle torques are not checked: the feet's
    internal push on each other is unobservable (see `contact`)."""
    recording = two_feet(subject02, standing=arms[0])
    weight = subject02.mass_kg * 9.81
    share = recording.left_grf[12:, 2] / recording.grf[12:, 2]
    assert recording.touching.all() and recording.com_offset.max() < 0.08   # balanced
    assert share.min() < 0.3 and share.max() > 0.7, share                  # a real shift
    assert abs(recording.grf[12:, 2].mean() / weight - 1.0) < 0.05
    found = figures(recording, start_s=0.1)
    assert found.split_error < 0.25, found
    assert found.grf_error < 0.10, found


def test_seated_on_a_box_the_seat_carries_its_share(subject02, arms) -> None:
    """Sitting on a box, the feet on the floor, leaning: the still, low pelvis sits on a seat
    (without the seat rule it carries nothing and 6% BW is left as residual), so the motion
    is explained (residual under 1% BW), and the seat carries weight but no shear, so the
    moment is balanced by where the weight rests, not by a shear couple between the seat
    and the feet that no motion shows: the seat's share is within 15% of the truth's (about
    0.8 BW; 0.4 with a seat that takes shear like the floor, the torques then 480% off,
    about 100% now)."""
    recording = seated(subject02, arms, standing=arms[0])
    weight = subject02.mass_kg * 9.81
    truth = recording.seat_grf[24:, 2] / weight
    assert truth.min() > 0.5 and abs(recording.grf[24:, 2].mean() / weight - 1.0) < 0.05
    found = figures(recording, start_s=0.2)
    assert found.max_residual < 0.01, found
    assert abs(found.seat_force - found.seat_force_truth) < 0.15 * found.seat_force_truth, found
    assert found.grf_error < 0.05, found
    assert found.torque_error < 1.5, found
    sheared = figures(recording, start_s=0.2, config=EstimatorConfig(
        max_root_speed=100.0, contact=ContactRule(seat_friction=ContactRule().friction)))
    assert sheared.seat_force < 0.6 * found.seat_force_truth, sheared


def test_hands_on_the_floor_carry_load(subject02, arms) -> None:
    """Crouching on hands and feet, rocking forward and back: still, low palms are contacts,
    so the hands carry load and the motion is explained (residual under 1% BW). The moment
    fixes the hands' force only up to where each foot's centre of pressure lies; priced like
    the feet (on hands and feet alone, `EstimatorConfig.planted_hands`) they get 0.26 of the
    truth's 0.29 BW (17% off, torques 57%), following the rocking (correlation 0.93); priced
    like the other points, the least force moved the feet's load to the toes and left the
    hands 0.15 BW (51% off, torques 70%). The bounds hold these with a margin."""
    recording = hands_floor(subject02, standing=arms[0])
    weight = subject02.mass_kg * 9.81
    truth = recording.hand_grf[24:, 2] / weight
    assert truth.min() > 0.15 and truth.max() - truth.min() > 0.1, truth   # on the hands, rocking
    assert abs(recording.grf[24:, 2].mean() / weight - 1.0) < 0.05         # held up
    found = figures(recording, start_s=0.2)
    assert found.max_residual < 0.01, found
    assert found.grf_error < 0.10, found
    assert 0.22 < found.hand_force < 1.1 * found.hand_force_truth, found
    assert found.hand_error < 0.25, found
    assert found.torque_error < 0.65, found
    priced = figures(recording, start_s=0.2,
                     config=EstimatorConfig(max_root_speed=100.0, planted_hands=False))
    assert priced.hand_force < 0.2 and priced.hand_error > 0.4, priced      # the toes take it
    palms = [k for k, c in enumerate(subject02.contacts) if c.name in ("l_palm", "r_palm")]
    hands = estimated(recording, ground=True).forces[24:-6, palms, 2].sum(axis=1) / weight
    follows = np.corrcoef(hands, truth[:-6])[0, 1]
    assert follows > 0.8, f"the hands' force follows the rocking with correlation {follows:.2f}"


def test_a_landing_is_sharpened_only_if_the_ground_explains_it(subject02, drops) -> None:
    """The 4 cm drop's landing: sharpened when its window's motion is explained (as the
    simulated one is), the normal filter's kinematics when it is not. Its window (core and
    extension) runs from `IMPACT_LEAD_S` before the touch-down to `IMPACT_TAIL_S` after it,
    plus the ramps. (The quiet support after it, judged apart, is left out here.)"""
    recording = drops[0.04]
    body = subject02
    root, rotations = poses_from_qpos(body, recording.qpos)
    qpos = qpos_from_poses(body, root, rotations)
    config = EstimatorConfig(max_root_speed=100.0, quiet=False)
    smoother = Smoother(body, RATE, config)
    plain = segment_kinematics(Smoother(body, RATE, EstimatorConfig(
        max_root_speed=100.0, impact_cutoff_hz=config.cutoff_hz)), qpos)
    calls = []

    def never(q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        calls.append(len(q))
        return np.zeros(len(q), dtype=bool)

    sharp = segment_kinematics(smoother, qpos, explained=lambda q, v, a: np.ones(len(q), bool))
    rejected = segment_kinematics(smoother, qpos, explained=never)
    span = (IMPACT_LEAD_S + IMPACT_TAIL_S + 2 * IMPACT_RAMP_S) * RATE
    assert len(calls) == 1 and abs(calls[0] - span) <= 3, calls     # one landing's windows
    assert np.abs(sharp[2] - plain[2]).max() > 10.0                 # the landing sharpened
    for values, reference in zip(rejected, plain, strict=True):
        np.testing.assert_allclose(values, reference, atol=1e-9)
    dynamics = InverseDynamics(body, config, rate_hz=RATE)
    default = segment_kinematics(smoother, qpos, explained=lambda q, v, a: np.linalg.norm(
        dynamics.run(q, v, a).residual[:, :3], axis=1) <= body.mass_kg * 9.81)
    np.testing.assert_array_equal(default[2], sharp[2])             # a clean landing


def test_a_landing_takes_the_sharp_band_only_where_the_ground_explains_it(subject02,
                                                                           drops) -> None:
    """The 10 cm drop's landing: kept at the impact cut-off, it is tried at the sharp one
    and keeps it only where the ground explains that too (else exactly the impact
    cut-off's kinematics); a landing within `SHARP_EDGE_S` of the segment's end is not
    tried, nor its core alone when only its extension is, and a sharp cut-off not above the
    impact one tries nothing. (The quiet support after it is left out.)"""
    recording = drops[0.10]
    root, rotations = poses_from_qpos(subject02, recording.qpos)
    qpos = qpos_from_poses(subject02, root, rotations)
    smoother = Smoother(subject02, RATE, EstimatorConfig(max_root_speed=100.0, quiet=False))
    blunt = Smoother(subject02, RATE, EstimatorConfig(max_root_speed=100.0, quiet=False,
                                                      sharp_cutoff_hz=20.0))
    assert smoother.sharpens and not blunt.sharpens

    def always(q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        return np.ones(len(q), dtype=bool)

    calls = []

    def first_round_only(q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        calls.append(len(q))
        return np.full(len(q), len(calls) == 1)

    impact = segment_kinematics(blunt, qpos, explained=always)
    sharp = segment_kinematics(smoother, qpos, explained=always)
    assert np.abs(sharp[2] - impact[2]).max() > 10.0                   # sharper still
    refused = segment_kinematics(smoother, qpos, explained=first_round_only)
    assert len(calls) == 2                                             # tried, refused
    for values, reference in zip(refused, impact, strict=True):
        np.testing.assert_allclose(values, reference, atol=1e-9)
    touch_down = int(np.flatnonzero(recording.touching[1:] & ~recording.touching[:-1])[-1]) + 1
    for end_s in (0.5 * SHARP_EDGE_S, 0.35):       # mid-impact; after the core, before the
        cut = qpos[:touch_down + round(end_s * RATE)]  # extension's end
        for values, reference in zip(segment_kinematics(smoother, cut, explained=always),
                                     segment_kinematics(blunt, cut, explained=always),
                                     strict=True):
            np.testing.assert_allclose(values, reference, atol=1e-9)


UNFILTERED = EstimatorConfig(max_root_speed=100.0, cutoff_hz=RATE, impact_cutoff_hz=RATE)
"""No low-pass at all (a cut-off above the Nyquist rate): what the dynamics give from the
simulation's exact, noise-free poses."""


def band_limited(truth: np.ndarray, cutoff_hz: float, rate_hz: float) -> np.ndarray:
    """``truth (T, ...)`` low-passed along frames by the estimator's filter type (2nd order
    Butterworth, zero phase): the best any estimate that keeps only that band can do."""
    sos = signal.butter(2, cutoff_hz, fs=rate_hz, output="sos")
    return np.asarray(signal.sosfiltfilt(sos, truth, axis=0))


def test_the_one_leg_swing_is_in_the_poses_and_quiet_support_keeps_its_band(balance) -> None:
    """The truth's vertical force swing on one leg (std 0.066 BW, range 0.61) lies mostly
    above 6 Hz (the truth low-passed at 6 Hz keeps a std of 0.041). The noise-free poses
    carry all of it: with no filter the estimate's swing is the truth's within 5% and its
    force within 1.5%. The 6 Hz filter alone (``quiet=False``) gives the truth low-passed
    at 6 Hz within 2% and swings 29% short of the full truth (its range 61% short). The
    balance is quiet support in poses whose noise allows the sharp cut-off
    (`quiet_support_allowed`), so by default the estimate is the truth low-passed there
    (35 Hz) within 1.5% and swings within the issue's 20% of the truth, as a standard
    deviation (0.064 BW, 3% short) and as a range (0.56, 8% short)."""
    recording = balance
    body = recording.body
    window = slice(round(0.2 * RATE), -2)
    truth = recording.grf[:, 2] / (body.mass_kg * 9.81)
    config = EstimatorConfig(max_root_speed=100.0)
    kept = band_limited(truth, config.cutoff_hz, RATE)[window]
    quiet_band = band_limited(truth, config.sharp_cutoff_hz, RATE)[window]

    def vertical(config: EstimatorConfig) -> np.ndarray:
        root, rotations = poses_from_qpos(body, recording.qpos)
        track = estimate(body, root, rotations, RATE, config=config, output_rate_hz=RATE)
        return np.asarray(track.features.contact_force[:, 2] / 9.81)[window]

    default = vertical(config)
    normal = vertical(dataclasses.replace(config, quiet=False))
    raw = vertical(UNFILTERED)
    truth = truth[window]
    assert kept.std() < 0.75 * truth.std()                    # mostly above 6 Hz
    assert abs(raw.std() / truth.std() - 1.0) < 0.05, (raw.std(), truth.std())
    assert relative_rms(raw, truth) < 0.015
    assert relative_rms(normal, kept) < 0.02 < relative_rms(normal, truth)
    assert normal.std() < 0.8 * truth.std(), (normal.std(), truth.std())
    assert relative_rms(default, quiet_band) < 0.015 < relative_rms(default, truth)
    assert abs(default.std() / truth.std() - 1.0) < 0.20, (default.std(), truth.std())
    assert abs(np.ptp(default) / np.ptp(truth) - 1.0) < 0.20, (np.ptp(default), np.ptp(truth))


def test_quiet_support_is_the_balance_and_the_settled_drop_not_its_landing(subject02, balance,
                                                                         drops) -> None:
    """`quiet_windows`: the whole one-leg balance is quiet support (weight 1 on all but its
    ends' ramps); on the 4 cm drop nothing before the end of the landing's windows
    (`impact_windows`) is (its 0.3 s on the platform end in the fall, within `QUIET_MARGIN_S`
    and the ramps), and the settled stance after them is."""
    config = EstimatorConfig(max_root_speed=100.0)
    smoother = Smoother(subject02, RATE, config)

    def weights(recording: Recording) -> tuple[np.ndarray, np.ndarray]:
        at_impact = smoother.segment(recording.qpos, impact=True)
        busy = impact_windows(subject02, at_impact, RATE, config)
        busy = busy.keep(np.ones(len(busy), dtype=bool)) > 0.0
        quiet = quiet_windows(subject02, at_impact, RATE, config, busy)
        return quiet.keep(np.ones(len(quiet), dtype=bool)), busy

    balance_weight, balance_busy = weights(balance)
    assert not balance_busy.any()
    assert (balance_weight == 1.0).mean() > 0.95, (balance_weight == 1.0).mean()
    drop_weight, drop_busy = weights(drops[0.04])
    last_busy = np.flatnonzero(drop_busy)[-1]
    assert drop_busy.any() and not drop_weight[: last_busy + 1].any()
    settled = drop_weight[last_busy + round(IMPACT_RAMP_S * RATE) + 2 : -12]
    assert settled.size > 0.25 * RATE and (settled == 1.0).all()


def test_quiet_support_takes_the_band_the_poses_noise_allows(balance) -> None:
    """`quiet_support_allowed` admits the simulation's poses and those with ACCAD's noise
    (0.001 mm white) at the sharp cut-off, poses with 0.012 mm (HDM05's quieter clips) at
    the impact cut-off alone, and refuses CMU's quietest (0.1 mm) and a 30 Hz recording,
    which has no band above `NOISE_BAND_HZ` to measure. The estimate follows: the 0.012 mm
    balance takes the impact cut-off and not the sharp one, the 0.1 mm one neither."""
    root = balance.qpos[:, :3]
    config = EstimatorConfig(max_root_speed=100.0)
    impact, sharp = config.impact_cutoff_hz, config.sharp_cutoff_hz
    rng = np.random.default_rng(7)
    middling = root + rng.normal(0.0, 1.2e-5, root.shape)
    noisy = root + rng.normal(0.0, 1e-4, root.shape)
    assert quiet_support_allowed(root, RATE, sharp)
    assert quiet_support_allowed(root + rng.normal(0.0, 1e-6, root.shape), RATE, sharp)
    assert quiet_support_allowed(middling, RATE, impact)
    assert not quiet_support_allowed(middling, RATE, sharp)
    assert not quiet_support_allowed(noisy, RATE, impact)
    assert not quiet_support_allowed(root[::4], RATE / 4, impact)
    body = balance.body

    def forces(root: np.ndarray, config: EstimatorConfig) -> np.ndarray:
        qpos = balance.qpos.copy()
        qpos[:, :3] = root
        moved, rotations = poses_from_qpos(body, qpos)
        return estimate(body, moved, rotations, RATE, config=config).features.contact_force

    blunt = dataclasses.replace(config, sharp_cutoff_hz=impact)       # no sharp level
    plain = dataclasses.replace(config, quiet=False)
    np.testing.assert_array_equal(forces(middling, config), forces(middling, blunt))
    assert np.abs(forces(middling, config) - forces(middling, plain)).max() > 0.05 * 9.81
    np.testing.assert_array_equal(forces(noisy, config), forces(noisy, plain))


@pytest.mark.parametrize("drop_m", [0.04, 0.10])
def test_drop_torques_are_those_of_the_band_the_filter_keeps(drops, drop_m: float) -> None:
    """Where the drops' torque error comes from: from the exact poses the dynamics are within
    15% (the issue's figure), and the estimator's error (13%, 22%) is that of the truth
    itself low-passed at 20 Hz (11%, 20%) within 3 points: the landing's window keeps the
    impact and the foot's bounce and rocking after it (to 0.4 s after the touch-down) at
    the 20 Hz impact cut-off, and what is lost is the content above. (With the window's
    0.1 s after the touch-down of before, the error was 17% and 29%, the 15 Hz band's.)"""
    recording = drops[drop_m]
    body = recording.body
    has = body.semantic_ball >= 0
    truth = recording.torques[:, body.semantic_ball[has]]
    window = slice(round(0.1 * RATE), -2)
    floor = relative_rms(band_limited(truth, 20.0, RATE)[window], truth[window])
    default = figures(recording, start_s=0.1)
    raw = figures(recording, start_s=0.1, config=UNFILTERED)
    assert raw.torque_error < 0.15, raw
    assert default.torque_error < floor + 0.03, (default, floor)
