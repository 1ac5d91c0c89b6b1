"""Subsequence DTW: the compiled kernel against the plain reference, path validity, bands
and the boundary checks."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from nodes.motion_matcher.dtw import Alignment, subsequence_dtw, subsequence_dtw_reference


def check_path(alignment: Alignment, X: np.ndarray, Y: np.ndarray, band: int | None) -> None:
    """A valid path of the module's definition whose cost is the reported distance."""
    path = alignment.path
    assert path.dtype == np.int64 and path.ndim == 2 and path.shape[1] == 2
    assert path[0, 0] == 0 and path[-1, 0] == len(X) - 1
    assert (alignment.start, alignment.end) == (path[0, 1], path[-1, 1])
    assert 0 <= alignment.start <= alignment.end < len(Y)
    steps = {tuple(step) for step in np.diff(path, axis=0).tolist()}
    assert steps <= {(1, 1), (1, 0), (0, 1)}
    if band is not None:
        assert np.all(np.abs(path[:, 1] - alignment.start - path[:, 0]) <= band)
    cost = np.linalg.norm(X[path[:, 0]] - Y[path[:, 1]], axis=1).sum()
    np.testing.assert_allclose(alignment.distance, cost, rtol=1e-12, atol=1e-12)
    assert alignment.length == len(path)


def random_case(rng: np.random.Generator, *, ties: bool) -> tuple[np.ndarray, np.ndarray]:
    n, m, dims = (int(v) for v in rng.integers(1, (10, 14, 31)))
    if ties:   # few distinct values: many paths of equal cost
        return (rng.integers(0, 2, (n, dims)).astype(float),
                rng.integers(0, 2, (m, dims)).astype(float))
    return rng.normal(size=(n, dims)), rng.normal(size=(m, dims))


@pytest.mark.parametrize("band", [None, 0, 1, 3])
@pytest.mark.parametrize("ties", [False, True])
def test_kernel_equals_reference(band: int | None, ties: bool) -> None:
    rng = np.random.default_rng([7, band or 0, ties])
    for _ in range(60):
        X, Y = random_case(rng, ties=ties)
        fast = subsequence_dtw(X, Y, band=band)
        slow = subsequence_dtw_reference(X, Y, band=band)
        if slow is None:   # the band admits no path
            assert fast is None and band is not None and len(Y) < len(X) - band
            continue
        assert fast is not None
        np.testing.assert_allclose(fast.distance, slow.distance, rtol=1e-12)
        check_path(fast, X, Y, band)
        check_path(slow, X, Y, band)


@pytest.mark.parametrize(("n", "m", "dims"), [
    (1, 1, 1), (1, 9, 3), (9, 1, 3), (12, 4, 2), (4, 12, 30), (1, 1, 30),
])
def test_edge_shapes(n: int, m: int, dims: int) -> None:
    rng = np.random.default_rng(n * 100 + m)
    X, Y = rng.normal(size=(n, dims)), rng.normal(size=(m, dims))
    fast = subsequence_dtw(X, Y)
    assert fast is not None
    check_path(fast, X, Y, None)
    slow = subsequence_dtw_reference(X, Y)
    assert slow is not None
    np.testing.assert_allclose(fast.distance, slow.distance, rtol=1e-12)
    costs = np.linalg.norm(X[:, None, :] - Y[None, :, :], axis=2)
    if n == 1:   # one query frame: its nearest candidate frame
        assert fast.distance == pytest.approx(costs.min(), rel=1e-12)
    if m == 1:   # one candidate frame: every query frame on it
        assert fast.distance == pytest.approx(costs[:, 0].sum(), rel=1e-12)


def test_finds_an_embedded_copy() -> None:
    rng = np.random.default_rng(3)
    X = rng.normal(size=(15, 6))
    Y = np.concatenate([rng.normal(size=(20, 6)) + 5, X, rng.normal(size=(9, 6)) + 5])
    for band in (None, 0, 2):
        found = subsequence_dtw(X, Y, band=band)
        assert found is not None
        assert found.distance == 0.0
        assert (found.start, found.end, found.length) == (20, 34, 15)


def test_band_only_ever_raises_the_distance_and_zero_band_is_a_sliding_window() -> None:
    rng = np.random.default_rng(4)
    X, Y = rng.normal(size=(8, 3)), rng.normal(size=(30, 3))
    distances = [subsequence_dtw(X, Y, band=band).distance for band in (0, 1, 2, 4, 8)]
    distances.append(subsequence_dtw(X, Y).distance)
    assert all(a >= b for a, b in itertools.pairwise(distances))
    windows = [np.linalg.norm(X - Y[s:s + 8], axis=1).sum() for s in range(30 - 8 + 1)]
    assert distances[0] == pytest.approx(min(windows), rel=1e-12)


def test_band_too_narrow_for_a_short_candidate() -> None:
    X, Y = np.zeros((10, 2)), np.zeros((6, 2))
    assert subsequence_dtw(X, Y, band=3) is None
    assert subsequence_dtw(X, Y, band=4) is not None


def test_abandoning() -> None:
    rng = np.random.default_rng(5)
    X, Y = rng.normal(size=(10, 4)), rng.normal(size=(25, 4))
    for band in (None, 2):
        exact = subsequence_dtw(X, Y, band=band)
        assert exact is not None
        assert subsequence_dtw(X, Y, band=band, abandon_above=exact.distance * 0.999) is None
        kept = subsequence_dtw(X, Y, band=band, abandon_above=exact.distance)
        assert kept is not None and kept.distance == exact.distance


@pytest.mark.parametrize(("X", "Y", "kwargs", "error", "message"), [
    (np.zeros(5), np.zeros((3, 1)), {}, ValueError,
     r"X must be 2-D \(frames, D\), got shape \(5,\)"),
    (np.zeros((3, 2)), np.zeros((3, 3)), {}, ValueError,
     r"trailing dimension of Y must be 2, got shape \(3, 3\)"),
    (np.zeros((0, 2)), np.zeros((3, 2)), {}, ValueError, "X must have at least one frame"),
    (np.zeros((2, 2)), np.full((3, 2), math.nan), {}, ValueError, "Y must be finite"),
    (np.zeros((2, 2)), np.zeros((3, 2)), {"band": -1}, ValueError, "`band` must be >= 0"),
    (np.zeros((2, 2)), np.zeros((3, 2)), {"band": 1.5}, TypeError, "`band` must be an int"),
])
def test_errors(X, Y, kwargs, error, message) -> None:
    for function in (subsequence_dtw, subsequence_dtw_reference):
        with pytest.raises(error, match=message):
            function(X, Y, **kwargs)
