"""The contact rule (a table of cases) and the NNLS kernel against scipy's."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nodes.torque_estimator.contact import (
    ContactRule,
    contact_weights,
    friction_edges,
    solve_contacts,
    solve_contacts_reference,
    transition_rows,
    transition_shares,
    wrench_columns,
)

RULE = ContactRule()


def weights(heights, speeds, xy, com=1.0) -> np.ndarray:
    heights = np.atleast_2d(np.asarray(heights, dtype=float))
    speeds = np.atleast_2d(np.asarray(speeds, dtype=float))
    xy = np.asarray(xy, dtype=float).reshape(1, -1, 2)
    return contact_weights(heights, speeds, xy, np.array([com]), RULE)[0]


@pytest.mark.parametrize(("heights", "speeds", "xy", "expected"), [
    # one still point on the floor
    ([0.0], [0.0], [[0, 0]], [1.0]),
    # moving: none; half way between still and moving: half
    ([0.0], [1.0], [[0, 0]], [0.0]),
    ([0.0], [0.425], [[0, 0]], [0.5]),
    # a still point 12 cm above a still neighbour is not a support, 6 cm above is half one
    ([0.0, 0.12], [0.0, 0.0], [[0, 0], [0.2, 0]], [1.0, 0.0]),
    ([0.0, 0.06], [0.0, 0.0], [[0, 0], [0.2, 0]], [1.0, 0.5]),
    # uneven terrain: a still foot on a 30 cm step with no still point lower nearby
    ([0.0, 0.3], [0.0, 0.0], [[0, 0], [0.8, 0]], [1.0, 1.0]),
    # ... while a swinging foot below it does not steal its support
    ([0.3, 0.1], [0.0, 2.0], [[0, 0], [0.1, 0]], [1.0, 0.0]),
    # a still hand held up above the centre of mass is not a support
    ([0.0, 1.2], [0.0, 0.0], [[0, 0], [2.0, 0]], [1.0, 0.0]),
])
def test_contact_rule(heights, speeds, xy, expected) -> None:
    np.testing.assert_allclose(weights(heights, speeds, xy), expected, atol=1e-12)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"still_speed": 0.0}, "`still_speed` must be > 0, got 0.0"),
    ({"moving_speed": 0.1}, r"`moving_speed` must be > `still_speed` \(0.25\), got 0.1"),
    ({"fade_height": 0.01}, r"`fade_height` must be > `low_height` \(0.04\), got 0.01"),
    ({"friction": float("nan")}, "`friction` must be > 0, got nan"),
    ({"seat_friction": -0.1}, "`seat_friction` must be >= 0, got -0.1"),
    ({"fade_regularisation": 0.0}, "`fade_regularisation` must be > 0, got 0.0"),
])
def test_rule_validation(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ContactRule(**kwargs)


def random_problems(frames: int, unknowns: int, seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    columns = rng.normal(size=(frames, 6, unknowns))
    target = rng.normal(size=(frames, 6))
    rho = 10.0 ** rng.uniform(-4, 1, size=(frames, unknowns))
    rho[rng.uniform(size=rho.shape) < 0.4] = np.inf
    rho[0] = np.inf                       # a frame without contacts
    return columns, target, rho


@pytest.mark.parametrize(("unknowns", "seed"), [(1, 0), (4, 1), (28, 2), (100, 3)])
def test_kernel_matches_scipy(unknowns: int, seed: int) -> None:
    columns, target, rho = random_problems(60, unknowns, seed)
    fast = solve_contacts(columns, target, rho)
    slow = solve_contacts_reference(columns, target, rho)
    np.testing.assert_allclose(fast, slow, atol=1e-9)
    assert (fast >= 0).all()
    assert (fast[~np.isfinite(rho)] == 0).all()
    assert (fast[0] == 0).all()


def test_kernel_batched_equals_one_frame_at_a_time() -> None:
    columns, target, rho = random_problems(20, 16, 4)
    batched = solve_contacts(columns, target, rho)
    for t in range(20):
        single = solve_contacts(columns[t:t + 1], target[t:t + 1], rho[t:t + 1])
        np.testing.assert_array_equal(single[0], batched[t])


def test_zero_target_gives_zero_forces() -> None:
    columns, _, rho = random_problems(5, 12, 5)
    assert (solve_contacts(columns, np.zeros((5, 6)), rho) == 0).all()


@pytest.mark.parametrize(("shapes", "message"), [
    (((2, 5, 4), (2, 6), (2, 4)),
     r"`columns` must have shape \(T, 6, N\) or \(T, 9, N\), got \(2, 5, 4\)"),
    (((2, 9, 4), (2, 6), (2, 4)), r"`target` must have shape \(2, 9\), got \(2, 6\)"),
    (((2, 6, 4), (3, 6), (2, 4)), r"`target` must have shape \(2, 6\), got \(3, 6\)"),
    (((2, 6, 4), (2, 6), (2, 5)), r"`rho` must have shape \(2, 4\), got \(2, 5\)"),
])
def test_kernel_shape_errors(shapes, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        solve_contacts(*(np.ones(s) for s in shapes))


def test_rho_must_be_positive() -> None:
    with pytest.raises(ValueError, match="`rho` must be > 0"):
        solve_contacts(np.ones((1, 6, 2)), np.ones((1, 6)), np.array([[1.0, 0.0]]))


def test_a_standing_body_is_held_by_its_feet() -> None:
    """Weight over two feet: the solution supports it, splits it evenly, no pulling."""
    feet = np.array([[[0.0, 0.1, 0.0], [0.0, -0.1, 0.0]]])
    columns = wrench_columns(feet, np.array([[0.0, 0.0, 1.0]]), np.eye(3)[None],
                             friction_edges(0.8)[None])
    target = np.array([[0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
    rho = np.full((1, 8), 1e-3)
    edges = solve_contacts(columns, target, rho).reshape(2, 4)
    forces = edges @ friction_edges(0.8)
    np.testing.assert_allclose(forces.sum(axis=0), [0.0, 0.0, 1.0], atol=1e-2)
    assert forces[0, 2] == pytest.approx(forces[1, 2], rel=1e-9)
    assert (forces[:, 2] > 0).all()


@pytest.mark.parametrize("cop", [(0.16, 0.0), (0.12, 0.01), (0.05, -0.01), (0.0, 0.0)])
def test_one_foot_keeps_a_centre_of_pressure_inside_its_points(cop) -> None:
    """One foot 0.9 m under the root (heel, ball and 4 cm either side of it, toe) carrying
    the body weight with its centre of pressure anywhere inside those points: the default
    regularisation's pull towards the points' middle moves it by under 0.5 mm (at 1e-3 it
    was 0.9-1.9 mm, a moment residual the ankle torque then missed)."""
    foot = [(-0.05, 0.0), (0.10, 0.0), (0.10, 0.04), (0.10, -0.04), (0.18, 0.0)]
    points = np.array([[(x, y, -0.9) for x, y in foot]])
    columns = wrench_columns(points, np.zeros((1, 3)), np.eye(3)[None],
                             friction_edges(RULE.friction)[None])
    where = np.array([*cop, -0.9])
    target = np.concatenate([[0.0, 0.0, 1.0], np.cross(where, [0.0, 0.0, 1.0])])[None]
    edges = solve_contacts(columns, target, np.full((1, 20), RULE.regularisation))
    wrench = columns[0] @ edges[0]
    found = np.array([-wrench[4], wrench[3]]) / wrench[2]
    np.testing.assert_allclose(found, cop, atol=5e-4)


@pytest.mark.parametrize("weight", [0.03, 0.1, 0.3])
def test_a_ring_fades_as_one_point(weight: float) -> None:
    """A ring of 4 points sharing one contact weight (around a heel or a ball), each priced
    with ``shared=4``, carries what its centre alone would at that weight: a point about to
    lift off is not made stronger by being drawn as four (priced one by one, the ring
    carried 0.94 BW where one point carries 0.78 at weight 0.03)."""
    edges = friction_edges(RULE.friction)[None]
    target = np.array([[0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])

    def carried(points: list[tuple[float, float]], shared: float) -> float:
        where = np.array([[(x, y, -0.9) for x, y in points]])
        columns = wrench_columns(where, np.zeros((1, 3)), np.eye(3)[None], edges)
        rho = np.full((1, columns.shape[2]), float(RULE.rho(np.array(weight), shared)))
        return float((columns[0] @ solve_contacts(columns, target, rho)[0])[2])

    ring = [(0.03, 0.0), (-0.03, 0.0), (0.0, 0.03), (0.0, -0.03)]
    alone = carried([(0.0, 0.0)], 1.0)
    assert carried(ring, 4.0) == pytest.approx(alone, abs=1e-3)
    assert carried(ring, 1.0) > alone + (0.1 if weight < 0.05 else 0.001)


def test_pyramid_turns_with_the_heading() -> None:
    edges = friction_edges(0.8, np.array([np.pi / 2]))[0]
    expected = [[0.0, 0.8, 1.0], [0.0, -0.8, 1.0], [-0.8, 0.0, 1.0], [0.8, 0.0, 1.0]]
    np.testing.assert_allclose(edges, expected, atol=1e-12)


def test_wrench_columns_are_root_wrenches() -> None:
    rng = np.random.default_rng(6)
    points = rng.normal(size=(3, 2, 3))
    root = rng.normal(size=(3, 3))
    rotation = Rotation.random(3, random_state=7).as_matrix()
    edges = friction_edges(0.5, np.array([0.0, 0.7, -2.0]))
    columns = wrench_columns(points, root, rotation, edges).reshape(3, 6, 2, 4)
    edge = edges[1, 2]
    np.testing.assert_allclose(np.linalg.norm(edge[:2]), 0.5)
    np.testing.assert_allclose(columns[1, :3, 1, 2], edge)
    np.testing.assert_allclose(columns[1, 3:, 1, 2],
                               rotation[1].T @ np.cross(points[1, 1] - root[1], edge))


def test_kernel_with_split_rows_matches_scipy() -> None:
    rng = np.random.default_rng(8)
    columns = rng.normal(size=(30, 9, 24))
    target = np.concatenate([rng.normal(size=(30, 6)), np.zeros((30, 3))], axis=1)
    rho = 10.0 ** rng.uniform(-4, 1, size=(30, 24))
    np.testing.assert_allclose(solve_contacts(columns, target, rho),
                               solve_contacts_reference(columns, target, rho), atol=1e-9)


L, R, BOTH = [True, False], [False, True], [True, True]


@pytest.mark.parametrize(("loaded", "trailing", "share"), [
    # left to right over three frames of double support: the cubic at u = 1/4, 1/2, 3/4
    ([L, L, BOTH, BOTH, BOTH, R], [-1, -1, 0, 0, 0, -1], [0.84375, 0.5, 0.15625]),
    ([R, BOTH, L, L], [-1, 1, -1, -1], [0.5]),
    # back onto the same foot, or standing on both from the start or to the end: no handover
    ([L, BOTH, BOTH, L], [-1, -1, -1, -1], []),
    ([BOTH, BOTH, R, R], [-1, -1, -1, -1], []),
    ([L, BOTH, BOTH, BOTH], [-1, -1, -1, -1], []),
    # flight in between is not a handover
    ([L, [False, False], R], [-1, -1, -1], []),
])
def test_transition_shares(loaded, trailing, share) -> None:
    found_trailing, found_share = transition_shares(np.array(loaded), np.arange(len(loaded)) * 0.05)
    np.testing.assert_array_equal(found_trailing, trailing)
    np.testing.assert_allclose(found_share[found_trailing >= 0], share)
    assert np.isnan(found_share[found_trailing < 0]).all()


def test_a_long_double_support_is_not_a_handover() -> None:
    loaded = np.array([L] + [BOTH] * 11 + [R])
    times = np.arange(13) * 0.05                               # 0.6 s from last L to first R
    assert (transition_shares(loaded, times)[0] == -1).all()
    assert (transition_shares(loaded, times, max_s=0.7)[0] == 0).sum() == 11


def test_split_rows_set_the_share_the_moment_leaves_free() -> None:
    """Heel and toe of each foot, the left ahead of the body and the right behind: the
    moment allows a left share from 0.25 to 0.75. The least-force split takes 0.5; the
    split rows take the transition's 0.4."""
    points = np.array([[[0.1, 0.1, 0.0], [0.3, 0.1, 0.0], [-0.3, -0.1, 0.0], [-0.1, -0.1, 0.0]]])
    edges = friction_edges(0.8)[None]
    columns = wrench_columns(points, np.array([[0.0, 0.0, 1.0]]), np.eye(3)[None], edges)
    target = np.array([[0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
    rho = np.full((1, 16), 1e-3)
    foot = np.array([0, 0, 1, 1])

    def left_share(columns: np.ndarray, target: np.ndarray) -> float:
        forces = solve_contacts(columns, target, rho).reshape(4, 4) @ edges[0]
        return float(forces[:2, 2].sum() / forces[:, 2].sum())

    assert left_share(columns, target) == pytest.approx(0.5, abs=0.01)
    rows = transition_rows(edges, foot, np.array([0]), np.array([0.4]))
    assert rows.shape == (1, 3, 16)
    split = left_share(np.concatenate([columns, rows], axis=1),
                       np.concatenate([target, np.zeros((1, 3))], axis=1))
    assert split == pytest.approx(0.4, abs=0.01)
    assert (transition_rows(edges, foot, np.array([-1]), np.array([np.nan])) == 0).all()


@pytest.mark.parametrize(("knee", "foot", "foot_speed", "expected"), [
    (0.45, 0.0, 1.0, 0.0),  # a still knee above its moving foot (a kick's pivot): no support
    (0.45, 0.0, 0.0, 0.0),  # ... nor above its still foot (the plain rule alone)
    (0.0, 0.0, 1.0, 1.0),   # kneeling: the knee on the floor beside its moving foot
    (0.0, 0.3, 1.0, 1.0),   # ... and with the foot lifted behind it
])
def test_a_limb_is_not_its_own_support_above_its_end(knee: float, foot: float,
                                                     foot_speed: float, expected: float) -> None:
    """A knee's support counts its own foot's points whether still or not; other moving
    points stay out (the plain rule, which makes the lone still knee its own support)."""
    heights = np.array([[foot, knee]])
    speeds = np.array([[foot_speed, 0.0]])
    xy = np.array([[[0.1, 0.0], [0.0, 0.0]]])
    below = np.array([[False, False], [True, False]])          # the foot is below the knee
    found = contact_weights(heights, speeds, xy, np.array([1.0]), RULE, below=below)[0]
    assert found[1] == pytest.approx(expected)
    plain = contact_weights(heights, speeds, xy, np.array([1.0]), RULE)[0]
    assert plain[1] == pytest.approx(1.0 if foot_speed else expected)


@pytest.mark.parametrize(("pelvis", "speed", "expected"), [
    (0.45, 0.0, 1.0),      # seated: a still pelvis 45 cm above the still feet
    (0.62, 0.0, 0.5),      # half way through the fade above the seat height (0.6 m)
    (0.90, 0.0, 0.0),      # standing: a leg length up is no seat
    (0.45, 1.0, 0.0),      # sitting down, still moving
])
def test_a_still_low_pelvis_sits_on_a_seat(pelvis: float, speed: float,
                                            expected: float) -> None:
    heights = np.array([[0.0, pelvis]])
    xy = np.array([[[0.3, 0.0], [0.0, 0.0]]])                 # the feet 30 cm ahead
    found = contact_weights(heights, np.array([[0.0, speed]]), xy, np.array([1.2]), RULE,
                            seat_height=np.array([0.0, 0.6]))[0]
    assert found[0] == 1.0
    assert found[1] == pytest.approx(expected)
    without = contact_weights(heights, np.array([[0.0, speed]]), xy, np.array([1.2]), RULE)[0]
    assert without[1] == 0.0                                   # the plain rule: too high
