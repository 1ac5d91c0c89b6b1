"""Skeleton tree geometry: small hand-checked trees, random trees against brute force, and
trees far deeper than Python's recursion limit."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from protocol.messages import MAX_DEPTH, MAX_JOINTS, SEMANTIC_JOINTS, Skeleton


def tree(parents: list[int], offsets: list[list[float]] | None = None) -> Skeleton:
    count = len(parents)
    return Skeleton(
        name="test",
        joint_names=tuple(f"j{j}" for j in range(count)),
        parents=np.array(parents, dtype=np.int32),
        offsets=np.array(offsets if offsets is not None else np.ones((count, 3)), dtype=float),
        rest_rotations=np.tile([1.0, 0.0, 0.0, 0.0], (count, 1)),
        semantic=np.zeros(len(SEMANTIC_JOINTS), dtype=np.int32),
    )


#        0
#      / | \
#     1  4  6
#    / \  \
#   2   3  5
SMALL = tree(
    [-1, 0, 1, 1, 0, 4, 0],
    [[9, 9, 9], [0, 0, 1], [3, 4, 0], [0, 0, 2], [1, 0, 0], [0, 0, 0.5], [0, 2, 0]],
)


def test_small_tree_by_hand() -> None:
    assert SMALL.children() == ((1, 4, 6), (2, 3), (), (), (5,), (), ())
    assert SMALL.ancestors(3) == (3, 1, 0)
    assert SMALL.ancestors(0) == (0,)
    assert SMALL.common_ancestor(2, 3) == 1
    assert SMALL.common_ancestor(2, 5) == 0
    assert SMALL.common_ancestor(1, 3) == 1
    assert SMALL.descendants(1) == (1, 2, 3)
    assert SMALL.descendants(0) == (0, 1, 4, 6, 2, 3, 5)
    assert SMALL.preorder() == (0, 1, 2, 3, 4, 5, 6)
    np.testing.assert_array_equal(SMALL.depths(), [0, 1, 2, 2, 1, 2, 1])
    levels = SMALL.levels()
    assert [level.tolist() for level in levels] == [[0], [1, 4, 6], [2, 3, 5]]
    # the root's own offset does not count; 2 is 1 + 5 m from the root
    np.testing.assert_allclose(SMALL.root_distances(), [0, 1, 6, 3, 1, 1.5, 2])


def test_root_distances_of_other_offsets() -> None:
    scaled = 2.0 * np.asarray(SMALL.offsets)
    np.testing.assert_allclose(SMALL.root_distances(scaled), 2.0 * SMALL.root_distances())
    with pytest.raises(ValueError, match=r"`offsets` must have shape \(7, 3\), got \(6, 3\)"):
        SMALL.root_distances(scaled[:6])


def random_tree(rng: np.random.Generator, count: int) -> Skeleton:
    parents = [-1] + [int(rng.integers(0, j)) for j in range(1, count)]
    return tree(parents, rng.normal(size=(count, 3)).tolist())


@pytest.mark.parametrize("seed", range(20))
def test_random_trees_against_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    skeleton = random_tree(rng, int(rng.integers(1, 60)))
    parents = skeleton.parents.tolist()
    count = len(parents)

    def above(j: int) -> list[int]:  # the reference: follow parents
        return [j] + ([] if parents[j] < 0 else above(parents[j]))

    for j in range(count):
        assert skeleton.ancestors(j) == tuple(above(j))
        below = [k for k in range(count) if j in above(k)]
        assert sorted(skeleton.descendants(j)) == below
        assert skeleton.children()[j] == tuple(k for k in range(count) if parents[k] == j)
        assert skeleton.depths()[j] == len(above(j)) - 1
        lengths = np.linalg.norm(skeleton.offsets, axis=1)
        assert skeleton.root_distances()[j] == pytest.approx(sum(lengths[k] for k in above(j)[:-1]))
    order = skeleton.preorder()
    assert sorted(order) == list(range(count))
    for j in range(count):  # depth first: every subtree is one contiguous run
        start = order.index(j)
        assert sorted(order[start : start + len(skeleton.descendants(j))]) == sorted(
            skeleton.descendants(j)
        )
    for d, level in enumerate(skeleton.levels()):
        assert level.tolist() == [k for k in range(count) if len(above(k)) == d + 1]
    a, b = (int(x) for x in rng.integers(0, count, size=2))
    shared = [k for k in above(a) if k in above(b)]
    assert skeleton.common_ancestor(a, b) == shared[0]


def test_a_chain_deeper_than_the_recursion_limit() -> None:
    count = 3 * sys.getrecursionlimit()
    chain = tree([-1, *range(count - 1)])
    last = count - 1
    assert chain.ancestors(last) == tuple(range(last, -1, -1))
    assert chain.descendants(0) == tuple(range(count))
    assert chain.preorder() == tuple(range(count))
    assert chain.common_ancestor(last, last - 1) == last - 1
    assert int(chain.depths()[-1]) == last
    assert len(chain.levels()) == count
    assert chain.root_distances()[-1] == pytest.approx(last * np.sqrt(3))


def test_ancestors_refuse_a_parent_after_its_child_instead_of_looping() -> None:
    cycle = tree([-1, 2, 1])
    with pytest.raises(ValueError, match="joint 1 has parent 2, parents must come before"):
        cycle.ancestors(1)


def test_one_joint() -> None:
    alone = tree([-1])
    assert alone.children() == ((),)
    assert alone.preorder() == (0,)
    assert [level.tolist() for level in alone.levels()] == [[0]]
    np.testing.assert_array_equal(alone.root_distances(), [0.0])


def humanoid_like(count: int = 5) -> dict[str, object]:
    """Fields of a valid 5-joint chain, to damage one at a time."""
    return {
        "name": "chain",
        "joint_names": tuple(f"j{j}" for j in range(count)),
        "parents": np.arange(-1, count - 1, dtype=np.int32),
        "offsets": np.full((count, 3), 0.1),
        "rest_rotations": np.tile([1.0, 0.0, 0.0, 0.0], (count, 1)),
        "semantic": np.zeros(len(SEMANTIC_JOINTS), dtype=np.int32),
    }


def damaged(**changes: object) -> Skeleton:
    return Skeleton(**{**humanoid_like(), **changes})  # type: ignore[arg-type]


def test_check_accepts_a_valid_tree() -> None:
    damaged().check()
    SMALL.check()


@pytest.mark.parametrize(("changes", "message"), [
    ({"joint_names": ()}, r"Skeleton.joint_names: 0 joints, a skeleton has 1 to 256"),
    ({"parents": np.array([-1, 0, 1, 2], dtype=np.int32)},
     r"Skeleton.parents: shape must be \(5,\), got \(4,\)"),
    ({"offsets": np.zeros((5, 2))}, r"Skeleton.offsets: shape must be \(5, 3\)"),
    ({"rest_rotations": np.zeros((5, 3))}, r"Skeleton.rest_rotations: shape must be \(5, 4\)"),
    ({"semantic": np.zeros(9, dtype=np.int32)}, r"Skeleton.semantic: shape must be \(10,\)"),
    ({"parents": np.array([-1, 0, 1, 2, 3], dtype=np.float64)},
     "Skeleton.parents: must be integers"),
    ({"parents": np.array([0, 0, 1, 2, 3], dtype=np.int32)},
     "the root's parent must be -1, got 0"),
    ({"parents": np.array([-1, 0, 3, 2, 3], dtype=np.int32)},
     r"joint 2 \('j2'\) has parent 3, parents must come before their children"),
    ({"parents": np.array([-1, 0, -1, 2, 3], dtype=np.int32)}, r"joint 2 \('j2'\) has parent -1"),
    ({"offsets": np.array([[0.1] * 3] * 3 + [[0.1, np.nan, 0.1]] + [[0.1] * 3])},
     r"Skeleton.offsets: joint 3 \('j3'\) is not finite: \[0.1, nan, 0.1\]"),
    ({"rest_rotations": np.array([[1.0, 0, 0, 0]] * 4 + [[np.inf, 0, 0, 0]])},
     r"Skeleton.rest_rotations: joint 4 \('j4'\) is not finite"),
    ({"rest_rotations": np.array([[1.0, 0, 0, 0]] + [[0.0, 0, 0, 0]] * 4)},
     r"Skeleton.rest_rotations: joint 1 \('j1'\) has norm 0, must be a unit quaternion"),
    ({"rest_rotations": np.array([[1.0, 0, 0, 0]] * 4 + [[1e300, 1e300, 0, 0]])},
     r"joint 4 \('j4'\) has norm inf"),
    ({"semantic": np.array([0] * 9 + [5], dtype=np.int32)},
     r"Skeleton.semantic: chest -> 5, not one of 5 joints"),
    ({"semantic": np.array([-1] + [0] * 9, dtype=np.int32)}, r"Skeleton.semantic: lwrist -> -1"),
    ({"joint_names": ("j0", "j1", "", "j3", "j4")},
     r"Skeleton.joint_names: joint 2 \(''\) must be a non-empty printable name"),
    ({"joint_names": ("j0", "j1", "a\x00b", "j3", "j4")}, r"joint 2 \('a\\x00b'\) must be"),
    ({"joint_names": ("j0", "j1", "j2", "j1", "j4")}, r"joint 3 \('j1'\) is repeated"),
    ({"name": "a\nforged log line"}, r"Skeleton.name: 'a\\nforged log line' must be printable"),
])
def test_check_names_the_field_and_joint(changes: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        damaged(**changes).check()


def test_check_limits_joints_and_depth() -> None:
    wide = humanoid_like(MAX_JOINTS)
    wide["parents"] = np.array([-1] + [0] * (MAX_JOINTS - 1), dtype=np.int32)
    Skeleton(**wide).check()  # type: ignore[arg-type]
    Skeleton(**humanoid_like(MAX_DEPTH)).check()  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=rf"joint {MAX_DEPTH} \('j{MAX_DEPTH}'\) is "
                                         rf"{MAX_DEPTH + 1} joints from the root, at most "
                                         rf"{MAX_DEPTH} are allowed"):
        Skeleton(**humanoid_like(MAX_DEPTH + 1)).check()  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=f"{MAX_JOINTS + 1} joints, a skeleton has 1 to "
                                         f"{MAX_JOINTS}"):
        Skeleton(**humanoid_like(MAX_JOINTS + 1)).check()  # type: ignore[arg-type]


def test_check_refuses_a_huge_skeleton_by_its_size_alone() -> None:
    """The count comes first: the other fields are not even looked at."""
    huge = damaged(joint_names=tuple(f"j{j}" for j in range(100_000)))
    with pytest.raises(ValueError, match="100000 joints"):
        huge.check()
