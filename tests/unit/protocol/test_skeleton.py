"""Skeleton tree geometry: small hand-checked trees, random trees against brute force, and
trees far deeper than Python's recursion limit."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from protocol.messages import SEMANTIC_JOINTS, Skeleton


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
