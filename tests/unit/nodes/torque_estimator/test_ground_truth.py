"""Against ground truth: simulate the body of a real skeleton in MuJoCo with known joint
torques, record it as a 120 Hz pose sequence, run the estimator (default settings) on it.

- *No floor*: the body (CMU subject 02) falls freely under gravity while PD-tracking the
  joint angles of a real walking clip (02_01) plus smooth random torques. Joint torques
  within 5% relative RMS error.
- *Floor and contact*: the same body stands on its right foot on a MuJoCo floor (contact
  on), the left leg lifted, PD-tracking the arm motion of a real clip (02_05, punches) while
  the stance leg squats, kept balanced by an ankle strategy (the stance ankle's target tilts
  the body back over the foot). Single support, so the ground reaction is determined by the
  motion: joint torques within 15% and vertical ground reaction force within 10% relative
  RMS error. (Double support is not used for torques: the internal forces between two
  planted feet, which a stiff PD controller produces in plenty, are unobservable from the
  kinematics by any inverse dynamics.)

The simulated feet are spheres at the estimator's heel, ball and toe points and 4 cm either
side, levelled on the floor in the standing pose, so the centre of pressure can move under
the foot as a real one does. The truth is the torque applied at each recorded instant (PD
plus random plus joint damping, which the implicit integrator needs for the stiff small
bodies); the ground reaction is MuJoCo's contact force.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import pytest

from nodes.mocap_streamer import load_clip
from nodes.torque_estimator import BodyConfig, EstimatorConfig, build_body, poses_from_qpos
from nodes.torque_estimator.dynamics import InverseDynamics, Smoother, differences
from nodes.torque_estimator.model import BodyModel, qpos_from_poses

RATE = 120.0
TIMESTEP = 1.0 / 2400.0


@dataclass(frozen=True, slots=True)
class Recording:
    body: BodyModel
    qpos: np.ndarray            # (T, nq) recorded at RATE
    torques: np.ndarray         # (T, K, 3) applied joint torques at the recorded instants
    grf: np.ndarray             # (T, 3) total contact force on the body, world frame
    left_contact: np.ndarray    # (T,) bool, the lifted foot touched the floor
    com_offset: np.ndarray      # (T,) horizontal CoM distance from the stance foot


def reference(body: BodyModel, path) -> np.ndarray:
    clip = load_clip(path)
    qpos = qpos_from_poses(body, clip.root_positions, clip.rotations)
    return Smoother(body, clip.rate_hz, EstimatorConfig(cutoff_hz=4.0)).segment(qpos)


def interpolate(body: BodyModel, frames: np.ndarray, t: float) -> np.ndarray:
    i = min(int(t * RATE), len(frames) - 2)
    f = min(t * RATE - i, 1.0)
    q = (1.0 - f) * frames[i] + f * frames[i + 1]
    for adr in np.concatenate([[3], body.ball_qpos]):
        q[adr:adr + 4] /= np.linalg.norm(q[adr:adr + 4])
    return q


def turn(q: np.ndarray, adr: int, axis: np.ndarray, angle: float) -> None:
    """Rotate the ball joint at ``q[adr:adr+4]`` by ``angle`` about its local ``axis``."""
    step = np.zeros(4)
    mujoco.mju_axisAngle2Quat(step, axis, angle)
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, q[adr:adr + 4].copy(), step)
    q[adr:adr + 4] = out


class Simulation:
    """The estimator's body as a simulated system (contact optional), with joint PD."""

    def __init__(self, body: BodyModel, start: np.ndarray, *, floor: bool, w0_hz: float,
                 support: float) -> None:
        self.body = body
        spec = mujoco.MjSpec.from_string(body.xml)
        self.stance_sites: list[int] = []
        if floor:
            spec.option.disableflags = 0
            self._feet(spec, start)
        self.model = spec.compile()
        self.model.opt.timestep = TIMESTEP
        self.model.opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        self.data = mujoco.MjData(self.model)
        self.dofs = (body.ball_dof[:, None] + np.arange(3)).ravel()
        self.data.qpos[:] = start
        mujoco.mj_forward(self.model, self.data)
        mass = np.zeros((self.model.nv, self.model.nv))
        mujoco.mj_fullM(self.model, self.data, mass)
        legs = np.array([body.anatomy.segment[j][2:] in ("thigh", "shank", "foot")
                         or body.anatomy.segment[j] == "lower_trunk" for j in body.ball_joints])
        inertia = np.diag(mass)[self.dofs].reshape(-1, 3).mean(axis=1) + support * legs
        w0 = 2 * np.pi * w0_hz
        self.kp = np.repeat(w0**2 * inertia, 3)
        self.damping = np.repeat(2 * w0 * inertia, 3)
        self.model.dof_damping[self.dofs] = self.damping
        self._error = np.zeros(self.model.nv)

    def _feet(self, spec: mujoco.MjSpec, start: np.ndarray) -> None:
        body = self.body
        names = body.skeleton.joint_names
        data = mujoco.MjData(body.model)
        data.qpos[:] = start
        mujoco.mj_kinematics(body.model, data)
        points = {c.name: (c, s) for c, s in zip(body.contacts, body.contact_site, strict=True)}
        right = [points[f"r_{part}"] for part in ("heel", "ball", "toe")]
        self.stance_sites = [s for _, s in right]
        sole = min(data.site_xpos[s][2] for _, s in right) - 0.02
        for side in "lr":
            feet = [points[f"{side}_{part}"] for part in ("heel", "ball", "toe")]
            along = data.site_xpos[feet[2][1]] - data.site_xpos[feet[0][1]]
            along[2] = 0.0
            across = np.cross([0.0, 0.0, 1.0], along / np.linalg.norm(along))
            level = min(data.site_xpos[s][2] for _, s in feet) - 0.02
            for contact, site in feet:
                carrier = body.model.body(names[contact.joint]).id
                frame = data.xmat[carrier].reshape(3, 3)
                for offset in (-0.04, 0.04):
                    where = data.site_xpos[site] + offset * across
                    where[2] = level + 0.015
                    geom = spec.body(names[contact.joint]).add_geom()
                    geom.type = mujoco.mjtGeom.mjGEOM_SPHERE
                    geom.size = [0.015, 0.0, 0.0]
                    geom.pos = frame.T @ (where - data.xpos[carrier])
        plane = spec.worldbody.add_geom()
        plane.type = mujoco.mjtGeom.mjGEOM_PLANE
        plane.size = [50.0, 50.0, 0.1]
        plane.pos = [0.0, 0.0, sole]

    def torque(self, target: np.ndarray) -> np.ndarray:
        mujoco.mj_differentiatePos(self.model, self._error, 1.0, self.data.qpos, target)
        return self.kp * self._error[self.dofs]

    def record(self, seconds: float, target, noise=None) -> Recording:
        model, data = self.model, self.data
        frames = int(seconds * RATE)
        sub = round(1.0 / (RATE * TIMESTEP))
        qpos = np.zeros((frames, model.nq))
        torques = np.zeros((frames, len(self.dofs)))
        grf = np.zeros((frames, 3))
        left = np.zeros(frames, dtype=bool)
        offset = np.zeros(frames)
        force = np.zeros(6)
        left_bodies = {model.body(self.body.skeleton.joint_names[c.joint]).id
                       for c in self.body.contacts if c.name[:2] == "l_" and c.prior == 1.0}

        def applied() -> np.ndarray:
            tau = self.torque(target(data.time))
            return tau if noise is None else tau + noise(data.time)

        for k in range(frames):
            mujoco.mj_forward(model, data)
            qpos[k] = data.qpos
            torques[k] = applied() - self.damping * data.qvel[self.dofs]
            for i in range(data.ncon):
                mujoco.mj_contactForce(model, data, i, force)
                grf[k] += data.contact[i].frame.reshape(3, 3).T @ force[:3]
                geoms = (data.contact[i].geom1, data.contact[i].geom2)
                left[k] |= any(int(model.geom_bodyid[g]) in left_bodies for g in geoms)
            if self.stance_sites:
                foot = np.mean([data.site_xpos[s] for s in self.stance_sites], axis=0)
                offset[k] = float(np.linalg.norm(data.subtree_com[1][:2] - foot[:2]))
            for _ in range(sub):
                data.qfrc_applied[self.dofs] = applied()
                mujoco.mj_step(model, data)
        return Recording(self.body, qpos, torques.reshape(frames, -1, 3), grf, left, offset)


def estimated(recording: Recording, *, ground: bool):
    """The estimator's view: the recording as poses, default filter, all ball joints."""
    body = recording.body
    root, rotations = poses_from_qpos(body, recording.qpos)
    config = EstimatorConfig(ground=ground, max_root_speed=100.0)
    qpos = Smoother(body, RATE, config).segment(qpos_from_poses(body, root, rotations))
    qvel, qacc = differences(body.model, qpos, RATE)
    return InverseDynamics(body, config, rate_hz=RATE).run(qpos, qvel, qacc)


def relative_rms(estimate: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean((estimate - truth) ** 2)) / np.sqrt(np.mean(truth**2)))


@pytest.fixture(scope="module")
def subject02(data_dir) -> BodyModel:
    return build_body(load_clip(data_dir / "cmu_asfamc/02/02_01.amc").skeleton,
                      BodyConfig(body="actor"))


def test_no_floor_torques_within_5_percent(subject02, data_dir) -> None:
    body = subject02
    walk = reference(body, data_dir / "cmu_asfamc/02/02_01.amc")
    simulation = Simulation(body, walk[0], floor=False, w0_hz=3.0, support=0.0)
    rng = np.random.default_rng(0)
    count = len(simulation.dofs)
    frequency = rng.uniform(0.3, 2.0, size=(count, 3))
    phase = rng.uniform(0.0, 2 * np.pi, size=(count, 3))
    weight = rng.normal(size=(count, 3)) * 0.04 * simulation.kp[:, None] / np.sqrt(3)

    def noise(t: float) -> np.ndarray:
        return (weight * np.sin(2 * np.pi * frequency * t + phase)).sum(axis=1)

    recording = simulation.record(3.0, lambda t: interpolate(body, walk, t), noise)
    assert recording.qpos[-1, 2] < -40.0                  # it really fell for 3 s
    dyn = estimated(recording, ground=False)
    error = relative_rms(dyn.torques[6:-6], recording.torques[6:-6])
    assert error < 0.05, f"no-floor joint torques: {error:.2%} relative RMS error"


def single_leg_start(body: BodyModel, standing: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lift the left foot and lean the body so its CoM is over the right foot."""
    model, data = body.model, mujoco.MjData(body.model)
    q = standing.copy()
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    heading = data.xmat[1].reshape(3, 3) @ body.heading_axes
    lateral = heading[:, 1].copy()
    lateral[2] = 0.0
    lateral /= np.linalg.norm(lateral)
    ball = {j: k for k, j in enumerate(body.ball_joints.tolist())}

    def local(joint: int, axis: np.ndarray) -> np.ndarray:
        return data.xmat[body.ball_body[ball[joint]]].reshape(3, 3).T @ axis

    turn(q, body.ball_qpos[ball[body.anatomy.hip[0]]], local(body.anatomy.hip[0], lateral), -0.5)
    turn(q, body.ball_qpos[ball[body.anatomy.knee[0]]], local(body.anatomy.knee[0], lateral), 1.0)
    names = [c.name for c in body.contacts]
    sites = [body.contact_site[names.index(f"r_{part}")] for part in ("heel", "ball", "toe")]
    for _ in range(30):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        foot = np.mean([data.site_xpos[s] for s in sites], axis=0)
        miss = data.subtree_com[1][:2] - foot[:2]
        if np.linalg.norm(miss) < 1e-5:
            break
        axis = np.cross([0.0, 0.0, 1.0], [-miss[0], -miss[1], 0.0])
        angle = np.linalg.norm(axis) / (data.subtree_com[1][2] - foot[2])
        lean = np.zeros(4)
        mujoco.mju_axisAngle2Quat(lean, axis / np.linalg.norm(axis), angle)
        rotated = np.zeros(3)
        mujoco.mju_rotVecQuat(rotated, q[0:3] - foot, lean)
        q[0:3] = foot + rotated
        root = np.zeros(4)
        mujoco.mju_mulQuat(root, lean, q[3:7].copy())
        q[3:7] = root
    return q, lateral


def test_single_support_torques_and_ground_reaction(subject02, data_dir) -> None:
    body = subject02
    arms = reference(body, data_dir / "cmu_asfamc/02/02_05.amc")
    start, lateral = single_leg_start(body, arms[0])
    simulation = Simulation(body, start, floor=True, w0_hz=8.0, support=5.0)
    data = simulation.data
    ball = {j: k for k, j in enumerate(body.ball_joints.tolist())}
    reference_data = mujoco.MjData(body.model)
    reference_data.qpos[:] = start
    mujoco.mj_kinematics(body.model, reference_data)

    def joint(j: int) -> tuple[int, np.ndarray]:
        k = ball[j]
        frame = reference_data.xmat[body.ball_body[k]].reshape(3, 3)
        return int(body.ball_qpos[k]), frame

    legs = np.array([body.anatomy.segment[j][2:] in ("thigh", "shank", "foot")
                     or body.anatomy.segment[j] == "lower_trunk" for j in body.ball_joints])
    upper = np.concatenate([body.ball_qpos[k] + np.arange(4) for k in np.flatnonzero(~legs)])
    squat = [(joint(body.anatomy.hip[1]), -0.5), (joint(body.anatomy.knee[1]), 1.0),
             (joint(body.anatomy.ankle[1]), -0.5)]
    ankle, ankle_frame = joint(body.anatomy.ankle[1])

    def target(t: float) -> np.ndarray:
        q = start.copy()
        q[upper] = interpolate(body, arms, t)[upper]
        depth = 0.3 * 0.5 * (1.0 - np.cos(2 * np.pi * 0.7 * t))
        for (adr, frame), gain in squat:
            turn(q, adr, frame.T @ lateral, gain * depth)
        foot = np.mean([data.site_xpos[s] for s in simulation.stance_sites], axis=0)
        miss = data.subtree_com[1][:2] - foot[:2] + 0.3 * data.subtree_linvel[1][:2]
        tilt = 6.0 * np.cross([0.0, 0.0, 1.0], [miss[0], miss[1], 0.0])
        size = float(np.linalg.norm(tilt))
        if size > 1e-9:
            turn(q, ankle, ankle_frame.T @ (tilt / size), size)
        return q

    recording = simulation.record(3.0, target)
    assert recording.com_offset.max() < 0.06              # it stayed balanced
    assert not recording.left_contact.any()                # on one foot throughout
    dyn = estimated(recording, ground=True)
    window = slice(24, -6)                                 # after landing on the floor
    torque_error = relative_rms(dyn.torques[window], recording.torques[window])
    grf_error = relative_rms(dyn.forces.sum(axis=1)[window, 2], recording.grf[window, 2])
    assert torque_error < 0.15, f"joint torques: {torque_error:.2%} relative RMS error"
    assert grf_error < 0.10, f"vertical GRF: {grf_error:.2%} relative RMS error"
