"""Lower bounds of subsequence DTW (never above the exact distance, on thousands of random
cases) and k-best pruning (always the brute-force answer)."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.motion_matcher.bounds import (
    envelope,
    k_best,
    k_best_reference,
    lb_keogh,
    lb_kim,
)
from nodes.motion_matcher.dtw import subsequence_dtw


def random_pair(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    n, m, dims = (int(v) for v in rng.integers(1, (12, 16, 31)))
    kind = rng.integers(4)
    if kind == 0:   # ties
        return (rng.integers(0, 2, (n, dims)).astype(float),
                rng.integers(0, 2, (m, dims)).astype(float))
    Y = rng.normal(size=(m, dims)).cumsum(axis=0)
    if kind == 1:   # the query is a noisy piece of the candidate: tight bounds
        start = int(rng.integers(m))
        X = Y[start:start + n] + 1e-3 * rng.normal(size=(min(n, m - start), dims))
        return X, Y
    if kind == 2:   # far apart: the envelope term dominates
        return rng.normal(size=(n, dims)) + 10 * rng.normal(size=dims), Y
    return rng.normal(size=(n, dims)) * 3, Y


def test_bounds_never_exceed_the_exact_distance() -> None:
    rng = np.random.default_rng(11)
    tight = 0
    for case in range(3000):
        X, Y = random_pair(rng)
        lower, upper = envelope(Y)
        keogh, kim = lb_keogh(X, lower, upper), lb_kim(X, Y, lower, upper)
        band = None if case % 3 else int(rng.integers(0, 4))
        exact = subsequence_dtw(X, Y, band=band)
        if exact is None:
            continue
        assert keogh <= kim <= exact.distance, (case, keogh, kim, exact.distance)
        tight += kim == exact.distance
    assert tight > 100   # the bounds are not vacuous: exact for n = 1, ties, copies


def test_bounds_against_plain_formulas() -> None:
    rng = np.random.default_rng(12)
    for _ in range(200):
        X, Y = random_pair(rng)
        lower, upper = Y.min(axis=0), Y.max(axis=0)
        box = np.linalg.norm(X - np.clip(X, lower, upper), axis=1)
        assert lb_keogh(X, lower, upper) == pytest.approx(box.sum(), rel=1e-12, abs=1e-12)
        costs = np.linalg.norm(X[:, None] - Y[None], axis=2)
        kim = costs[0].min() + (box[1:-1].sum() + costs[-1].min() if len(X) > 1 else 0.0)
        assert lb_kim(X, Y, lower, upper) == pytest.approx(kim, rel=1e-12, abs=1e-12)
        if len(X) == 1:
            assert lb_kim(X, Y, lower, upper) == subsequence_dtw(X, Y).distance


def candidate_set(rng: np.random.Generator, count: int, dims: int) -> list[np.ndarray]:
    pool = [rng.normal(size=(int(rng.integers(1, 25)), dims)).cumsum(axis=0)
            + rng.normal(size=dims) * rng.uniform(0, 8) for _ in range(count)]
    for _ in range(count // 4):   # exact duplicates: ties broken by index
        pool.insert(int(rng.integers(len(pool) + 1)), pool[int(rng.integers(len(pool)))])
    return pool


@pytest.mark.parametrize("band", [None, 2])
def test_k_best_is_the_brute_force_answer(band: int | None) -> None:
    rng = np.random.default_rng(13 + (band or 0))
    for trial in range(40):
        dims = int(rng.integers(1, 8))
        pool = candidate_set(rng, int(rng.integers(1, 30)), dims)
        X = pool[0][: int(rng.integers(1, 12))] + 0.1 * rng.normal(size=dims) \
            if trial % 2 else rng.normal(size=(int(rng.integers(1, 12)), dims)).cumsum(axis=0)
        for k in (1, 3, 10, 100):
            fast = k_best(X, pool, k, band=band)
            slow = k_best_reference(X, pool, k, band=band)
            assert fast.indices == slow.indices
            for a, b in zip(fast.alignments, slow.alignments, strict=True):
                assert a.distance == b.distance
                np.testing.assert_array_equal(a.path, b.path)
            feasible = sum(band is None or len(Y) >= len(X) - band for Y in pool)
            visited = fast.aligned + fast.abandoned + fast.pruned_kim + fast.pruned_keogh
            assert visited == feasible


def test_a_bound_equal_to_the_cutoff_is_not_pruned() -> None:
    """Candidate 1 (bound 0) sets the cut-off to 5; candidate 0 has bound = distance = 5
    and wins the tie by index, so it must not be pruned, by either bound or by abandoning."""
    X = np.zeros((1, 2))
    pool = [np.array([[3.0, 4.0]]), np.array([[5.0, 0.0], [-5.0, 0.0]])]
    assert lb_keogh(X, *envelope(pool[1])) == 0.0
    assert lb_keogh(X, *envelope(pool[0])) == 5.0
    assert k_best(X, pool, 1).indices == k_best_reference(X, pool, 1).indices == (0,)
    assert k_best(np.zeros((3, 2)), pool, 1).indices == (0,)


def test_pruning_saves_work_on_separated_candidates() -> None:
    rng = np.random.default_rng(14)
    target = rng.normal(size=(40, 6)).cumsum(axis=0)
    pool = [target + offset for offset in np.linspace(0, 50, 60)[:, None] * rng.normal(size=6)]
    rng.shuffle(pool)
    X = target[10:30]
    fast = k_best(X, pool, 5, envelopes=[envelope(Y) for Y in pool])
    assert fast.indices == k_best_reference(X, pool, 5).indices
    assert fast.aligned < 15 and fast.pruned_keogh + fast.pruned_kim > 40


@pytest.mark.parametrize(("kwargs", "error", "message"), [
    ({"k": 0}, ValueError, "`k` must be >= 1, got 0"),
    ({"k": 2.0}, TypeError, "`k` must be an int"),
    ({"k": 1, "candidates": [np.zeros((3, 2)), np.zeros((3, 3))]}, ValueError,
     r"trailing dimension of candidates\[1\] must be 2"),
    ({"k": 1, "envelopes": [(np.zeros(2), np.zeros(2))]}, ValueError,
     r"envelopes must have one entry per candidate \(2\), got 1"),
    ({"k": 1, "envelopes": [(np.zeros(2), np.zeros(3))] * 2}, ValueError,
     r"upper must have shape \(2,\), got \(3,\)"),
    ({"k": 1, "envelopes": [(np.ones(2), np.zeros(2))] * 2}, ValueError,
     "lower must be <= upper"),
])
def test_errors(kwargs: dict, error: type, message: str) -> None:
    arguments = {"candidates": [np.zeros((3, 2)), np.ones((4, 2))], **kwargs}
    with pytest.raises(error, match=message):
        k_best(np.zeros((2, 2)), **arguments)
