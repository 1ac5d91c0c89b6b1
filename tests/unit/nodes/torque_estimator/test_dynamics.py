"""Segments, filters, differences and inverse dynamics with contact, against references."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nodes.torque_estimator.dynamics import (
    IMPACT_CORE_S,
    IMPACT_LEAD_S,
    IMPACT_RAMP_S,
    IMPACT_TAIL_S,
    QUIET_RESIDUAL_BW,
    EstimatorConfig,
    ImpactWindows,
    InverseDynamics,
    Smoother,
    central,
    continuous_signs,
    differences,
    explained_impacts,
    explained_quiet,
    impact_events,
    impact_windows,
    jump_starts,
    segment_bounds,
)
from nodes.torque_estimator.model import GRAVITY, BodyConfig, build_body, qpos_from_poses
from protocol.messages import Skeleton

from .conftest import make_motion


@pytest.fixture(scope="module")
def body(humanoid: Skeleton):
    return build_body(humanoid, BodyConfig(body="actor"))


@pytest.fixture(scope="module")
def motion(body, humanoid: Skeleton):
    root, rotations = make_motion(humanoid, frames=240)
    return qpos_from_poses(body, root, rotations)


def test_smooth_motion_is_one_segment(body, motion) -> None:
    starts = jump_starts(motion, body, 120.0, EstimatorConfig())
    assert starts.tolist() == [True] + [False] * (len(motion) - 1)
    assert segment_bounds(starts) == [(0, len(motion))]


def test_glitches_start_segments(body, motion) -> None:
    glitched = motion.copy()
    glitched[100:, 0] += 0.5                      # the root jumps 0.5 m in one frame
    k = 3                                         # a joint snaps by 90 degrees and back
    adr = body.ball_qpos[k]
    snap = Rotation.from_quat(motion[150:160, adr:adr + 4], scalar_first=True)
    glitched[150:160, adr:adr + 4] = (snap * Rotation.from_euler("x", 90, degrees=True)).as_quat(
        scalar_first=True)
    starts = jump_starts(glitched, body, 120.0, EstimatorConfig())
    assert np.flatnonzero(starts).tolist() == [0, 100, 150, 160]
    assert segment_bounds(starts) == [(0, 100), (100, 150), (150, 160), (160, 240)]


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="`cutoff_hz` must be > 0, got -1"):
        EstimatorConfig(cutoff_hz=-1)
    with pytest.raises(ValueError, match=r"`order` must be in \[1, 8\], got 0"):
        EstimatorConfig(order=0)
    with pytest.raises(ValueError, match="`sharp_cutoff_hz` must be > 0, got nan"):
        EstimatorConfig(sharp_cutoff_hz=float("nan"))


def test_continuous_signs() -> None:
    angles = np.outer(np.linspace(0.0, 1.0, 5), [0.0, 0.0, 1.0])
    q = Rotation.from_rotvec(angles).as_quat(scalar_first=True)[:, None, :]
    flipped = q.copy()
    flipped[2:] *= -1
    flipped[4] *= -1
    fixed = continuous_signs(flipped)
    np.testing.assert_allclose(fixed, q)
    np.testing.assert_allclose(continuous_signs(flipped[3:], previous=q[2]), q[3:])


def test_causal_filter_step_by_step_equals_the_batch(body, motion) -> None:
    smoother = Smoother(body, 120.0, EstimatorConfig(causal=True))
    batch = smoother.segment(motion)
    filtered, state = smoother.start(motion[0])
    rows = [filtered]
    raw = motion[0]
    for frame in motion[1:]:
        filtered, raw, state = smoother.step(frame, raw, state)
        rows.append(filtered)
    np.testing.assert_allclose(np.array(rows), batch, rtol=1e-12, atol=1e-14)


def test_zero_phase_filter_keeps_a_parabola_to_its_edges(body, motion) -> None:
    t = np.arange(120) / 120.0
    qpos = np.repeat(motion[:1], 120, axis=0)
    qpos[:, 2] = 1.0 + 0.3 * t - 0.5 * GRAVITY * t**2     # free fall of the root
    filtered = Smoother(body, 120.0, EstimatorConfig()).segment(qpos)
    np.testing.assert_allclose(filtered[:, 2], qpos[:, 2], atol=1e-6)
    _, qacc = differences(body.model, filtered, 120.0)
    np.testing.assert_allclose(qacc[1:-1, 2], -GRAVITY, rtol=1e-3)


def test_filter_removes_jitter(body, motion) -> None:
    rng = np.random.default_rng(1)
    noisy = motion.copy()
    noisy[:, :3] += rng.normal(scale=0.005, size=(len(motion), 3))
    filtered = Smoother(body, 120.0, EstimatorConfig()).segment(noisy)
    assert np.abs(filtered[:, :3] - motion[:, :3]).std() < 0.4 * 0.005


def test_differences_of_a_constant_spin(body, motion) -> None:
    """A ball joint turning at 2 rad/s: mj_differentiatePos central differences recover it."""
    k = 5
    adr, dof = body.ball_qpos[k], body.ball_dof[k]
    qpos = np.repeat(motion[:1], 30, axis=0)
    spin = Rotation.from_rotvec(np.outer(np.arange(30) / 120.0, [0.0, 2.0, 0.0]))
    qpos[:, adr:adr + 4] = spin.as_quat(scalar_first=True)
    qvel, qacc = differences(body.model, qpos, 120.0)
    np.testing.assert_allclose(qvel[:, dof:dof + 3], np.tile([0.0, 2.0, 0.0], (30, 1)),
                               atol=1e-9)
    np.testing.assert_allclose(qacc[:, dof:dof + 3], 0.0, atol=1e-6)


@pytest.mark.parametrize("frames", [0, 1, 2, 3])
def test_central_differences_at_segment_edges(frames: int) -> None:
    steps = np.arange(max(frames - 1, 0) * 2, dtype=float).reshape(-1, 2) + 1.0
    qvel, qacc = central(steps, frames, 10.0)
    assert qvel.shape == qacc.shape == (frames, 2)
    if frames >= 2:
        np.testing.assert_array_equal(qvel[0], steps[0])
        np.testing.assert_array_equal(qvel[-1], steps[-1])
        assert (qacc[[0, -1]] == 0).all()
    if frames == 3:
        np.testing.assert_allclose(qvel[1], 0.5 * (steps[0] + steps[1]))
        np.testing.assert_allclose(qacc[1], (steps[1] - steps[0]) * 10.0)


def standing(body) -> np.ndarray:
    """A frame standing still with both feet flat on the floor (z = 0 under the heels)."""
    qpos = qpos_from_poses(body, np.array([[0.0, 0.0, 0.97]]),
                           np.tile([1.0, 0.0, 0.0, 0.0], (1, len(body.skeleton.joint_names), 1)))
    return qpos


def test_standing_still_is_held_by_the_feet(body) -> None:
    qpos = standing(body)
    zeros = np.zeros((1, body.model.nv))
    dyn = InverseDynamics(body, EstimatorConfig(), rate_hz=120.0).run(qpos, zeros, zeros)
    names = [c.name for c in body.contacts]
    feet = [i for i, n in enumerate(names) if n[2:].split("_")[0] in ("heel", "ball", "toe")]
    assert (dyn.weights[0, feet] > 0).all()
    assert dyn.forces[0].sum(axis=0)[2] == pytest.approx(70.0 * GRAVITY, rel=1e-3)
    assert np.abs(dyn.residual[0, :3]).max() < 0.01 * 70.0 * GRAVITY
    assert dyn.forces[0, :, 2].min() >= 0.0
    others = [i for i in range(len(names)) if i not in feet]
    assert np.abs(dyn.forces[0, others]).max() == 0.0


def test_without_ground_the_whole_wrench_is_residual(body) -> None:
    qpos = standing(body)
    zeros = np.zeros((1, body.model.nv))
    dynamics = InverseDynamics(body, EstimatorConfig(ground=False), rate_hz=120.0)
    dyn = dynamics.run(qpos, zeros, zeros)
    assert (dyn.forces == 0).all()
    np.testing.assert_allclose(dyn.residual[0, :3], dyn.qfrc[0, :3])
    assert dyn.residual[0, 2] == pytest.approx(70.0 * GRAVITY, rel=1e-9)


def test_torques_match_the_mj_jac_reference(body, motion) -> None:
    """qfrc_inverse - sum_i J_i^T f_i, with MuJoCo's Jacobians, on the batched result."""
    qvel, qacc = differences(body.model, Smoother(body, 120.0, EstimatorConfig()).segment(
        motion), 120.0)
    frames = [10, 50, 200]
    dyn = InverseDynamics(body, EstimatorConfig(), rate_hz=120.0).run(motion[frames], qvel[frames],
                                                      qacc[frames])
    data = mujoco.MjData(body.model)
    jac = np.zeros((3, body.model.nv))
    for row, t in enumerate(frames):
        data.qpos[:] = motion[t]
        mujoco.mj_kinematics(body.model, data)
        mujoco.mj_comPos(body.model, data)
        total = np.zeros(body.model.nv)
        for c in range(len(body.contacts)):
            mujoco.mj_jac(body.model, data, jac, None, dyn.points[row, c],
                          int(body.contact_body[c]))
            total += jac.T @ dyn.forces[row, c]
        expected = (dyn.qfrc[row] - total)[body.ball_dof[:, None] + np.arange(3)]
        np.testing.assert_allclose(dyn.torques[row], expected, atol=1e-8)
        np.testing.assert_allclose(dyn.qfrc[row, :3] - total[:3], dyn.residual[row, :3],
                                   atol=1e-8)


def test_inverse_dynamics_batched_equals_one_frame_at_a_time(body, motion) -> None:
    qvel, qacc = differences(body.model, motion, 120.0)
    dynamics = InverseDynamics(body, EstimatorConfig(), rate_hz=120.0)
    batch = dynamics.run(motion[:6], qvel[:6], qacc[:6])
    for t in range(6):
        single = dynamics.run(motion[t:t + 1], qvel[t:t + 1], qacc[t:t + 1])
        np.testing.assert_allclose(single.torques[0], batch.torques[t], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(single.forces[0], batch.forces[t], rtol=1e-12, atol=1e-12)


def test_a_planted_palm_beside_planted_feet_is_priced_like_a_foot(body) -> None:
    """On hands and feet alone the palms take the feet's prior; with a knee or the trunk on
    the floor, without a planted foot, or off (`planted_hands=False`) the other points'
    (and a seat, the pelvis held up by the seat rule alone, does not count as on the floor);
    in between the prior moves geometrically with the smallest weight."""
    names = [c.name for c in body.contacts]
    palms = [names.index("l_palm"), names.index("r_palm")]
    feet = [i for i, c in enumerate(body.contacts) if c.prior == 1.0]
    other = body.contact_prior[palms[0]]
    assert other > 1.0
    frames = 6
    loading = np.zeros((frames, len(names)))
    loading[:, palms] = 1.0
    loading[:, feet] = 1.0
    on_floor = loading.copy()
    loading[1, names.index("pelvis")] = 1.0            # a seat: loaded, not on the floor
    on_floor[2, names.index("r_knee")] = 1.0           # kneeling
    on_floor[3, names.index("chest")] = 1.0            # lying
    loading[4, feet] = 0.0                             # no planted foot (a handstand)
    on_floor[4, feet] = 0.0
    loading[5, palms[0]] = 0.5                         # half planted
    on_floor[5, palms[0]] = 0.5
    prior = InverseDynamics(body, EstimatorConfig(), rate_hz=120.0).priors(loading, on_floor)
    np.testing.assert_allclose(prior[:, palms],
                               [[1.0, 1.0], [1.0, 1.0], [other, other], [other, other],
                                [other, other], [other**0.5, 1.0]])
    np.testing.assert_array_equal(prior[:, feet], 1.0)
    others = [i for i in range(len(names)) if i not in palms and i not in feet]
    np.testing.assert_array_equal(prior[:, others], body.contact_prior[others][None, :]
                                  .repeat(frames, axis=0))
    off = InverseDynamics(body, EstimatorConfig(planted_hands=False), rate_hz=120.0)
    np.testing.assert_array_equal(off.priors(loading, on_floor),
                                  np.broadcast_to(body.contact_prior, loading.shape))


def jump(body, *, rate_hz: float = 120.0, rise: float = 2.0) -> tuple[np.ndarray, float, float]:
    """A stiff body standing 0.5 s, leaving the floor upwards at ``rise`` m/s, flying and
    landing where it left, and standing 0.6 s: ``(qpos (T, nq), take-off s, landing s)``."""
    flight = 2.0 * rise / GRAVITY
    times = np.arange(round((1.1 + flight) * rate_hz)) / rate_hz
    up = np.clip(times - 0.5, 0.0, flight)
    qpos = np.repeat(standing(body), len(times), axis=0)
    qpos[:, 2] += rise * up - 0.5 * GRAVITY * up**2
    return qpos, 0.5, 0.5 + flight


def test_a_jump_has_one_take_off_and_one_landing(body) -> None:
    qpos, take_off, landing = jump(body)
    landings, take_offs = impact_events(body, qpos, 120.0, EstimatorConfig())
    assert len(landings) == 1 and len(take_offs) == 1, (landings, take_offs)
    assert abs(landings[0, 0] / 120.0 - landing) <= 1.5 / 120.0
    assert abs(take_offs[0, 1] / 120.0 - take_off) <= 1.5 / 120.0
    none, _ = impact_events(body, qpos[:60], 120.0, EstimatorConfig())   # standing only
    assert none.shape == (0, 2)
    _, off = impact_events(body, qpos, 120.0, EstimatorConfig(take_offs=False))
    assert off.shape == (0, 2)


def test_impact_windows_are_short_on_the_flight_side_and_long_on_the_support_side(body) -> None:
    """A landing's window covers `IMPACT_LEAD_S` of the flight before it and `IMPACT_TAIL_S`
    of the support after it (a core to `IMPACT_CORE_S`, an extension beyond), a take-off's
    `IMPACT_CORE_S` of the support before it and `IMPACT_LEAD_S` of the flight after; a
    raised cosine of `IMPACT_RAMP_S` outside, and the middle of the flight and the standing
    far from both keep the normal filter."""
    rate = 120.0
    qpos, _, _ = jump(body, rate_hz=rate)
    windows = impact_windows(body, qpos, rate, EstimatorConfig())
    assert len(windows) == 3 and windows.core.tolist() == [-1, -1, 0]
    assert windows.weights.shape[1] < 0.8 * rate      # a span each, not the whole segment
    landings, take_offs = impact_events(body, qpos, rate, EstimatorConfig())
    touch, leave = landings[0, 0] / rate, take_offs[0, 1] / rate
    times = np.arange(len(qpos)) / rate
    weight = windows.keep(np.ones(3, dtype=bool))

    def at(t: float) -> float:
        return float(np.interp(t, times, weight))

    step = 1.5 / rate
    assert at(touch - IMPACT_LEAD_S + step) == 1.0 and at(touch + IMPACT_TAIL_S - step) == 1.0
    assert at(leave - IMPACT_CORE_S + step) == 1.0 and at(leave + IMPACT_LEAD_S - step) == 1.0
    assert 0.0 < at(touch - IMPACT_LEAD_S - 0.5 * IMPACT_RAMP_S) < 1.0
    assert at(touch - IMPACT_LEAD_S - IMPACT_RAMP_S - step) == 0.0        # mid-flight
    assert at(leave + IMPACT_LEAD_S + IMPACT_RAMP_S + step) == 0.0
    assert at(touch + IMPACT_TAIL_S + IMPACT_RAMP_S + step) == 0.0        # standing after
    assert at(leave - IMPACT_CORE_S - IMPACT_RAMP_S - step) == 0.0        # standing before
    assert times[windows.inside(0)].max() < touch + IMPACT_CORE_S + IMPACT_RAMP_S + step
    assert times[windows.inside(2)].max() > touch + IMPACT_TAIL_S
    alone = impact_windows(body, qpos, rate, EstimatorConfig(take_offs=False))
    kept = alone.keep(np.ones(len(alone), dtype=bool))
    assert len(alone) == 2 and kept[times < leave + IMPACT_LEAD_S].max() == 0.0


def test_a_quiet_window_keeps_the_impact_cut_off_only_where_the_ground_answers_it() -> None:
    """`explained_quiet`: a window falls back to the normal filter if at any of its frames
    the sharper kinematics raise the residual by over `QUIET_RESIDUAL_BW`; the others keep
    theirs, a raise up to that bound is kept, and a residual already high in the normal
    filter's kinematics (which the sharper band does not raise) counts against nobody; with
    ``among``, only those windows are judged and kept."""
    frames = 30
    weights = np.zeros((3, 8))
    weights[:, 1:7] = 1.0
    windows = ImpactWindows(frames, np.array([0, 10, 20]), weights, np.full(3, -1))
    base = [np.zeros((frames, 1)) for _ in range(3)]
    base[2][12] = 5.0                           # unexplained by the normal filter already
    sharp = [values.copy() for values in base]
    sharp[2][4] += QUIET_RESIDUAL_BW            # raised, but within the bound
    sharp[2][24] += 2.0 * QUIET_RESIDUAL_BW     # a spike the ground does not answer

    def residual(q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        return np.abs(a[:, 0])

    assert explained_quiet(windows, base, sharp, residual).tolist() == [True, True, False]
    among = np.array([False, True, True])                           # a second level's
    assert explained_quiet(windows, base, sharp, residual, among=among).tolist() == [
        False, True, False]
    empty = ImpactWindows(frames, np.zeros(0, dtype=np.int64), np.zeros((0, 8)),
                          np.zeros(0, dtype=np.int64))
    assert explained_quiet(empty, base, sharp, residual).tolist() == []


def test_impact_windows_are_judged_one_by_one() -> None:
    """`explained_impacts`: a window with an unexplained frame falls back (its extension with
    it), the others keep their sharpening even where they overlap it, and a frame the
    fallen window alone sharpened no longer counts against them; after the first round only
    the frames whose blend the fallen windows changed are judged again."""
    frames = 40
    weights = np.zeros((4, 13))
    weights[0, :10] = 1.0                 # a core, frames 5-14
    weights[1, :13] = 1.0                 # its extension, 12-24
    weights[2, :10] = 1.0                 # another core overlapping the extension, 20-29
    weights[3, :5] = 1.0                  # a core far from the others, 33-37
    windows = ImpactWindows(frames, np.array([5, 12, 20, 33]), weights,
                            np.array([-1, 0, -1, -1]))
    calls = []

    def blend(chosen: np.ndarray) -> list[np.ndarray]:
        keep = windows.keep(chosen)[:, None]
        return [keep, keep, np.arange(frames, dtype=np.float64)[:, None]]

    def explained_unless(bad: list[int]):
        def explained(q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
            calls.append(a[:, 0].astype(int).tolist())
            return ~(np.isin(a[:, 0], bad) & (q[:, 0] > 0.0))       # noise once sharpened
        return explained

    accepted = explained_impacts(windows, blend, explained_unless([22]))
    assert accepted.tolist() == [True, False, False, True]          # 22: the extension and C
    accepted = explained_impacts(windows, blend, explained_unless([17]))
    assert accepted.tolist() == [True, False, True, True]           # the extension alone
    # judged again: only where the fallen extension changed the blend of windows still kept
    assert calls[-2:] == [sorted({*range(5, 30), *range(33, 38)}),
                          [12, 13, 14, 20, 21, 22, 23, 24]]
    accepted = explained_impacts(windows, blend, explained_unless([7]))
    assert accepted.tolist() == [False, False, True, True]          # the core takes its tail
    accepted = explained_impacts(windows, blend, explained_unless([]))
    assert accepted.all()
    among = np.array([True, True, False, True])                     # a second level's
    assert explained_impacts(windows, blend, explained_unless([]), among=among).tolist() == [
        True, True, False, True]
