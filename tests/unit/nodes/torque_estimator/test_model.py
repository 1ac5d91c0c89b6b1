"""The MuJoCo body: masses and inertias, pose <-> qpos, canonical bodies, conventions."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nodes.mocap_streamer import forward_kinematics, load_clip
from nodes.torque_estimator.anthropometry import DE_LEVA, trunk_length
from nodes.torque_estimator.model import (
    FOOT_BALL,
    FOOT_HALF_WIDTH,
    FOOT_REACH,
    HEEL_HALF_WIDTH,
    MAX_BONE_M,
    MIN_SEGMENT_M,
    BodyConfig,
    build_body,
    poses_from_qpos,
    qpos_from_poses,
)
from protocol.messages import MAX_DEPTH, MAX_JOINTS, SEMANTIC_JOINTS, Skeleton

from .conftest import chain_under, make_motion, make_skeleton


@pytest.fixture(scope="module")
def actor(humanoid: Skeleton):
    return build_body(humanoid, BodyConfig(body="actor"))


def test_total_and_segment_masses(actor) -> None:
    assert actor.model.body_mass.sum() == pytest.approx(70.0, rel=1e-9)
    assert actor.segment_mass["l_thigh"] == pytest.approx(0.1416 * 70.0, rel=1e-3)
    assert actor.segment_mass["head"] == pytest.approx(0.0694 * 70.0, rel=1e-3)
    moving = actor.model.body_mass[1:]
    assert (moving > 0).all()
    assert (actor.model.body_inertia[1:] > 0).all()


@pytest.mark.parametrize(("field", "value", "message"), [
    ("mass_kg", -1.0, "`mass_kg` must be > 0, got -1.0"),
    ("sex", "other", "`sex` must be one of male, female, got 'other'"),
    ("body", "robot", "`body` must be one of canonical, actor, got 'robot'"),
])
def test_body_config_validation(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        BodyConfig(**{field: value})


def test_mass_scales_with_the_parameter(humanoid: Skeleton) -> None:
    heavy = build_body(humanoid, BodyConfig(mass_kg=100.0, body="actor"))
    assert heavy.model.body_mass.sum() == pytest.approx(100.0, rel=1e-9)


def test_female_table(humanoid: Skeleton) -> None:
    female = build_body(humanoid, BodyConfig(sex="female", body="actor"))
    assert female.segment_mass["l_thigh"] == pytest.approx(0.1478 * 70.0 / 0.9999, rel=1e-3)


def test_the_pelvis_carries_the_lower_trunk_close_to_the_hips(actor) -> None:
    data = mujoco.MjData(actor.model)
    mujoco.mj_kinematics(actor.model, data)
    mujoco.mj_comPos(actor.model, data)
    com = data.subtree_com[1]
    assert com[0] == pytest.approx(0.0, abs=0.02)
    assert com[1] == pytest.approx(0.0, abs=1e-9)
    assert 0.0 < com[2] < 0.2      # whole-body CoM a little above the pelvis origin


def test_qpos_maps_poses_to_the_skeleton_kinematics(actor, humanoid: Skeleton) -> None:
    root, rotations = make_motion(humanoid, frames=20)
    rest = Rotation.from_euler("z", 30, degrees=True)
    rotations[:, 0] = (rest * Rotation.from_quat(rotations[:, 0], scalar_first=True)).as_quat(
        scalar_first=True)
    qpos = qpos_from_poses(actor, root, rotations)
    positions, _ = forward_kinematics(humanoid, root, rotations)
    data = mujoco.MjData(actor.model)
    for t in (0, 7, 19):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(actor.model, data)
        for i, joint in enumerate(humanoid.semantic.tolist()):
            np.testing.assert_allclose(data.site_xpos[actor.semantic_site[i]],
                                       positions[t, joint], atol=1e-9)


def test_rest_rotation_of_the_root_is_honoured() -> None:
    skeleton = make_skeleton(Rotation.from_euler("x", 90, degrees=True))
    body = build_body(skeleton, BodyConfig(body="actor"))
    root, rotations = make_motion(skeleton, frames=5)
    positions, _ = forward_kinematics(skeleton, root, rotations)
    data = mujoco.MjData(body.model)
    data.qpos[:] = qpos_from_poses(body, root, rotations)[3]
    mujoco.mj_kinematics(body.model, data)
    head = SEMANTIC_JOINTS.index("head")
    np.testing.assert_allclose(data.site_xpos[body.semantic_site[head]],
                               positions[3, skeleton.semantic[head]], atol=1e-9)


def test_poses_round_trip_through_qpos(actor, humanoid: Skeleton) -> None:
    root, rotations = make_motion(humanoid, frames=10)
    back_root, back = poses_from_qpos(actor, qpos_from_poses(actor, root, rotations))
    np.testing.assert_allclose(back_root, root, atol=1e-12)
    moving = np.flatnonzero(actor.anatomy.moving)
    same = np.abs(np.einsum("tjk,tjk->tj", back[:, moving], rotations[:, moving]))
    np.testing.assert_allclose(same, 1.0, atol=1e-12)


@pytest.mark.parametrize(("shape", "message"), [
    ((4, 3, 4),
     r"`rotations` must have shape \(T, 26, 4\) for skeleton .test humanoid., got \(4, 3, 4\)"),
])
def test_qpos_shape_errors(actor, shape: tuple[int, ...], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        qpos_from_poses(actor, np.zeros((4, 3)), np.ones(shape))
    with pytest.raises(ValueError, match=r"`root_positions` must have shape \(2, 3\)"):
        qpos_from_poses(actor, np.zeros((3, 3)), np.ones((2, 26, 4)))
    with pytest.raises(ValueError, match=r"`qpos` must have shape \(T, "):
        poses_from_qpos(actor, np.zeros((3, 5)))


def test_ball_joint_forces_are_torques_in_the_child_frame(actor, humanoid: Skeleton) -> None:
    """The conventions the torque computation relies on, checked against mj_jac."""
    model = actor.model
    data = mujoco.MjData(model)
    root, rotations = make_motion(humanoid, frames=3)
    data.qpos[:] = qpos_from_poses(actor, root, rotations)[1]
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    rng = np.random.default_rng(3)
    for c in range(len(actor.contacts)):
        point = data.site_xpos[actor.contact_site[c]].copy()
        force = rng.normal(size=3)
        jac = np.zeros((3, model.nv))
        mujoco.mj_jac(model, data, jac, None, point, int(actor.contact_body[c]))
        generalised = jac.T @ force
        root_rotation = data.xmat[1].reshape(3, 3)
        np.testing.assert_allclose(generalised[:3], force, atol=1e-12)
        np.testing.assert_allclose(
            generalised[3:6], root_rotation.T @ np.cross(point - data.xpos[1], force), atol=1e-12)
        for k, body in enumerate(actor.ball_body.tolist()):
            frame = data.xmat[body].reshape(3, 3)
            expected = frame.T @ np.cross(point - data.xpos[body], force)
            expected = expected if actor.contact_in_subtree[k, c] else np.zeros(3)
            dof = actor.ball_dof[k]
            np.testing.assert_allclose(generalised[dof:dof + 3], expected, atol=1e-12)


def test_heading_axes_are_a_right_handed_frame(actor) -> None:
    axes = actor.heading_axes
    np.testing.assert_allclose(axes.T @ axes, np.eye(3), atol=1e-12)
    assert np.linalg.det(axes) == pytest.approx(1.0)
    np.testing.assert_allclose(axes[:, 0], [1.0, 0.0, 0.0], atol=1e-12)


def test_contact_points_and_their_leaders(actor) -> None:
    names = [c.name for c in actor.contacts]
    data = mujoco.MjData(actor.model)
    mujoco.mj_kinematics(actor.model, data)
    for side, prefix in enumerate("lr"):
        for part in ("heel", "ball", "toe", "palm", "knee", "elbow", "shoulder"):
            assert f"{prefix}_{part}" in names
        for centre, half_width in (("heel", HEEL_HALF_WIDTH), ("ball", FOOT_HALF_WIDTH)):
            ring = [names.index(n) for n in names if n.startswith(f"{prefix}_{centre}_")]
            assert len(ring) == 4
            assert {names[i] for i in actor.contact_leader[ring]} == {f"{prefix}_{centre}"}
            # around the centre, across the foot's axis (the ankle-heel line), at the ring's
            # radius in foot lengths (the ankle is `1 - FOOT_REACH` of one from the heel)
            ankle = data.xpos[actor.joint_body[actor.anatomy.ankle[side]]]
            heel, middle = (data.site_xpos[actor.contact_site[names.index(f"{prefix}_{n}")]]
                            for n in ("heel", centre))
            length = float(np.linalg.norm(heel - ankle)) / (1.0 - FOOT_REACH)
            for k in ring:
                offset = data.site_xpos[actor.contact_site[k]] - middle
                assert abs(np.dot(offset, heel - ankle)) < 1e-9
                assert np.linalg.norm(offset) == pytest.approx(half_width * length, rel=1e-6)
    for name in ("pelvis", "chest", "head"):
        assert name in names
    priors = dict(zip(names, actor.contact_prior, strict=True))
    assert priors["l_heel"] == 1.0 and priors["pelvis"] > 1.0


def test_rigid_small_bones_become_sites(data_dir) -> None:
    skeleton = load_clip(data_dir / "cmu_bvh/10/10_01.bvh").skeleton
    body = build_body(skeleton, BodyConfig(body="actor"))
    joints = {body.model.joint(i).name for i in range(body.model.njnt)}
    assert "lHand" in joints and "lIndex1" not in joints and "leftEye" not in joints
    assert mujoco.mj_name2id(body.model, mujoco.mjtObj.mjOBJ_SITE, "lIndex2_end") >= 0


def _segment_length(body, a: str, b: str) -> float:
    skeleton = body.skeleton
    names = skeleton.joint_names
    data = mujoco.MjData(body.model)
    mujoco.mj_kinematics(body.model, data)
    pa = data.xpos[body.joint_body[names.index(a)]]
    pb = data.xpos[body.joint_body[names.index(b)]]
    return float(np.linalg.norm(pa - pb))


def test_canonical_bodies_are_the_same_for_every_actor(data_dir) -> None:
    bodies = [
        build_body(load_clip(data_dir / path).skeleton)
        for path in ("cmu_asfamc/02/02_01.amc", "cmu_asfamc/03/03_01.amc",
                     "hdm05_asfamc/bd/HDM_bd_squat1Reps_001_120.amc")
    ]
    table = DE_LEVA["male"]
    for body in bodies:
        assert _segment_length(body, "lfemur", "ltibia") == pytest.approx(
            table["thigh"].length_m, rel=1e-7)
        assert _segment_length(body, "ltibia", "lfoot") == pytest.approx(
            table["shank"].length_m, rel=1e-7)
        assert _segment_length(body, "lhumerus", "lradius") == pytest.approx(
            table["upper_arm"].length_m, rel=1e-7)
    first = bodies[0]
    limbs = [first.model.body(name).id for name in ("lfemur", "ltibia", "lfoot", "lradius")]
    for other in bodies[1:]:
        assert other.segment_mass == pytest.approx(first.segment_mass, rel=1e-12)
        np.testing.assert_allclose(other.model.body_mass[limbs], first.model.body_mass[limbs],
                                   rtol=1e-6)
        np.testing.assert_allclose(other.model.body_inertia[limbs],
                                   first.model.body_inertia[limbs], rtol=1e-6)
    actor = build_body(load_clip(data_dir / "cmu_asfamc/02/02_01.amc").skeleton,
                       BodyConfig(body="actor"))
    assert actor.root_scale == 1.0 and first.root_scale != 1.0
    midhip_to_neck = trunk_length("male")
    assert midhip_to_neck == pytest.approx(0.6033)


def test_a_body_for_every_skeleton_of_the_data(data_skeletons: list[Skeleton]) -> None:
    assert len(data_skeletons) >= 20
    for skeleton in data_skeletons:
        for mode in ("canonical", "actor"):
            body = build_body(skeleton, BodyConfig(body=mode))
            assert body.model.body_mass.sum() == pytest.approx(70.0, rel=1e-9), skeleton.name
            assert (body.semantic_ball >= 0).all(), skeleton.name
            assert (body.model.body_mass[1:] > 0).all(), skeleton.name


def test_the_points_down_each_limb_are_the_same_on_every_source(
        data_skeletons: list[Skeleton]) -> None:
    """`BodyModel.contact_below`: a knee over its own foot's points, an elbow over its palm,
    a shoulder over both; none for the trunk or within a foot, whatever the skeleton."""
    for skeleton in data_skeletons:
        body = build_body(skeleton)
        names = [c.name for c in body.contacts]
        found = {names[i]: {names[j] for j in np.flatnonzero(row)}
                 for i, row in enumerate(body.contact_below) if row.any()}
        expected = {}
        for p in "lr":
            expected[f"{p}_knee"] = {n for n in names
                                     if n.startswith((f"{p}_heel", f"{p}_ball", f"{p}_toe"))}
            expected[f"{p}_elbow"] = {f"{p}_palm"}
            expected[f"{p}_shoulder"] = {f"{p}_palm", f"{p}_elbow"}
        assert found == expected, skeleton.name
        assert len(expected["l_knee"]) == 11


def test_the_canonical_foot_is_the_same_on_every_source(
        data_skeletons: list[Skeleton]) -> None:
    """Ankle to heel, to ball and, along the bones, to toe tip (the contact points) at de
    Leva's foot length times ``1 - FOOT_REACH``, FOOT_BALL and FOOT_REACH, whether the
    source's foot ends at the toe tip (ASF, MHAD, ACCAD) or at the ball (CMU BVH, Bandai,
    whose tip is placed on that line). In a straight line the tip is 0.191-0.201 m: the toe
    bones' rest bend differs between skeletons (up to 5% shorter on HDM05 mm's)."""
    length = DE_LEVA["male"]["foot"].length_m
    for skeleton in data_skeletons:
        body = build_body(skeleton)
        data = mujoco.MjData(body.model)
        mujoco.mj_kinematics(body.model, data)
        names = [c.name for c in body.contacts]
        for side, prefix in enumerate("lr"):
            ankle_body = body.joint_body[body.anatomy.ankle[side]]
            ankle = data.xpos[ankle_body]

            site = {point: data.site_xpos[body.contact_site[names.index(f"{prefix}_{point}")]]
                    for point in ("heel", "ball", "toe")}
            toe = body.contacts[names.index(f"{prefix}_toe")]
            toe_body = body.joint_body[toe.joint]
            along = (float(np.linalg.norm(site["toe"] - ankle)) if toe_body == ankle_body else
                     float(np.linalg.norm(data.xpos[toe_body] - ankle)
                           + np.linalg.norm(site["toe"] - data.xpos[toe_body])))
            assert along == pytest.approx(FOOT_REACH * length, rel=1e-6), skeleton.name
            assert float(np.linalg.norm(site["ball"] - ankle)) == pytest.approx(
                FOOT_BALL * length, rel=1e-6), skeleton.name
            assert float(np.linalg.norm(site["heel"] - ankle)) == pytest.approx(
                (1 - FOOT_REACH) * length, rel=1e-6), skeleton.name


def test_the_data_passes_every_limit_with_a_wide_margin(data_skeletons: list[Skeleton]) -> None:
    """The limits refuse what is not a human skeleton in metres, far from any real one."""
    for skeleton in data_skeletons:
        skeleton.check()
        assert len(skeleton.joint_names) * 4 <= MAX_JOINTS, skeleton.name
        assert (int(skeleton.depths().max()) + 1) * 4 <= MAX_DEPTH, skeleton.name
        bones = np.linalg.norm(skeleton.offsets[1:], axis=1)
        assert bones.max() * 4 <= MAX_BONE_M, skeleton.name
        body = build_body(skeleton, BodyConfig(body="actor"))
        anatomy, chain = body.anatomy, skeleton.root_distances()
        for a, b in (*zip(anatomy.hip, anatomy.knee, strict=True),
                     *zip(anatomy.elbow, anatomy.wrist, strict=True)):
            assert chain[b] - chain[a] >= 4 * MIN_SEGMENT_M, skeleton.name


def test_a_body_as_deep_as_the_limit_is_built_without_recursion(humanoid: Skeleton) -> None:
    """The spine is the second joint from the root: a chain to the depth limit below it nests
    that many bodies in the MJCF (written from `Skeleton.preorder`, not recursively)."""
    deep = chain_under(humanoid, humanoid.joint_names.index("spine"), MAX_DEPTH - 2)
    assert int(deep.depths().max()) + 1 == MAX_DEPTH
    body = build_body(deep, BodyConfig(body="actor"))
    assert body.model.nbody == 1 + int(body.anatomy.moving.sum())
    assert body.model.body_mass.sum() == pytest.approx(70.0, rel=1e-9)
    link = mujoco.mj_name2id(body.model, mujoco.mjtObj.mjOBJ_BODY, f"link{MAX_DEPTH - 4}")
    depth = 0
    while link > 0:
        link, depth = int(body.model.body_parentid[link]), depth + 1
    assert depth == MAX_DEPTH - 1  # the last link is an end site, a site on its parent


def test_too_long_bones_and_too_short_segments_are_refused(humanoid: Skeleton) -> None:
    offsets = humanoid.offsets.copy()
    offsets[humanoid.joint_names.index("lknee")] *= 100.0   # a skeleton in centimetres
    with pytest.raises(ValueError, match=rf"the bone to lknee is 42 m, at most {MAX_BONE_M} m"):
        build_body(dataclasses.replace(humanoid, offsets=offsets))
    offsets = humanoid.offsets.copy()
    offsets[humanoid.joint_names.index("rwrist")] = 0.0
    with pytest.raises(ValueError, match=rf"the r_forearm is 0 m long, at least {MIN_SEGMENT_M}"):
        build_body(dataclasses.replace(humanoid, offsets=offsets))


def test_a_skeleton_is_checked_before_anything_else(humanoid: Skeleton) -> None:
    offsets = humanoid.offsets.copy()
    offsets[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"Skeleton.offsets: joint 3 \('lankle'\) is not finite"):
        build_body(dataclasses.replace(humanoid, offsets=offsets))
