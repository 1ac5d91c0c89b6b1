"""Whole-clip DTW: the kernel equals the Python table, and the normalisation is as stated."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nodes.motion_matcher.whole import (
    whole_alignment,
    whole_alignment_reference,
    whole_dtw,
    whole_dtw_reference,
)


def test_kernel_equals_reference() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        n, m, dims = (int(v) for v in rng.integers(1, (15, 15, 6)))
        X, Y = rng.normal(size=(n, dims)), rng.normal(size=(m, dims))
        assert whole_dtw(X, Y) == pytest.approx(whole_dtw_reference(X, Y), rel=1e-12)


def test_hand_case() -> None:
    # X = 0, 1 ; Y = 0, 0, 1: best path (0,0) (0,1) (1,2), squared costs 0
    assert whole_dtw([[0.0], [1.0]], [[0.0], [0.0], [1.0]]) == 0.0
    # X = 0 ; Y = 1, 2: both pairs taken, squared costs 1 + 4, over √(1 + 2)
    assert whole_dtw([[0.0]], [[1.0], [2.0]]) == pytest.approx(math.sqrt(5) / math.sqrt(3))


def test_width_mismatch_names_the_argument() -> None:
    with pytest.raises(ValueError, match="trailing dimension of Y must be 2"):
        whole_dtw(np.zeros((3, 2)), np.zeros((3, 3)))


def test_whole_alignment_cost_and_path() -> None:
    rng = np.random.default_rng(5)
    for _ in range(100):
        n, m, dims = (int(v) for v in rng.integers(1, (12, 12, 5)))
        X, Y = rng.normal(size=(n, dims)), rng.normal(size=(m, dims))
        found = whole_alignment(X, Y)
        assert found.distance == pytest.approx(whole_alignment_reference(X, Y), rel=1e-12)
        path = found.path
        assert tuple(path[0]) == (0, 0) and tuple(path[-1]) == (n - 1, m - 1)
        steps = np.diff(path, axis=0)
        assert ((steps >= 0) & (steps <= 1)).all() and (steps.sum(axis=1) >= 1).all()
        cost = np.linalg.norm(X[path[:, 0]] - Y[path[:, 1]], axis=1).sum()
        assert cost == pytest.approx(found.distance, rel=1e-12)
