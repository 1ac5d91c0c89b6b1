"""CCA spatial alignment and the distance S: the SVD fit against scipy's generalised
eigensolver, invariances, well-posedness on short windows, and the Euclidean case."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from nodes.motion_matcher.dtw import subsequence_dtw
from nodes.motion_matcher.spatial import fit_cca, fit_cca_reference, motion_distance


def correlated(rng: np.random.Generator, pairs: int, dx: int, dy: int) -> tuple[np.ndarray, ...]:
    """Two views of shared latent motion plus noise."""
    latent = rng.normal(size=(pairs, min(dx, dy)))
    X = latent @ rng.normal(size=(latent.shape[1], dx)) + 0.3 * rng.normal(size=(pairs, dx))
    Y = latent @ rng.normal(size=(latent.shape[1], dy)) + 0.3 * rng.normal(size=(pairs, dy))
    return X, Y


@pytest.mark.parametrize(("pairs", "dx", "dy", "components", "ridge"), [
    (200, 5, 5, None, 1e-6), (200, 6, 4, 3, 0.1), (40, 10, 10, 2, 0.5),
    (3, 30, 30, None, 0.1), (1, 4, 4, 1, 0.1), (50, 1, 1, None, 1e-3),
])
def test_fit_equals_reference(pairs: int, dx: int, dy: int, components, ridge: float) -> None:
    X, Y = correlated(np.random.default_rng(pairs + dx), pairs, dx, dy)
    fast = fit_cca(X, Y, components=components, ridge=ridge)
    slow = fit_cca_reference(X, Y, components=components, ridge=ridge)
    np.testing.assert_allclose(fast.correlations**2, slow.correlations**2, atol=1e-9)
    assert np.all(np.diff(fast.correlations) <= 1e-12)
    assert np.all((fast.correlations >= 0) & (fast.correlations <= 1 + 1e-12))
    # the directions are defined up to a joint sign (or rotation among equal correlations):
    # compare what the distance uses
    np.testing.assert_allclose(fast.pose_distances(X, Y), slow.pose_distances(X, Y),
                               rtol=1e-6, atol=1e-9)
    # unit-variance canonical variates (the ridge included in the covariance)
    xc = X - X.mean(axis=0)
    cov = xc.T @ xc / pairs
    cov += ridge * (np.trace(cov) / dx if np.trace(cov) > 0 else 1.0) * np.eye(dx)
    np.testing.assert_allclose(fast.v_x.T @ cov @ fast.v_x, np.eye(fast.v_x.shape[1]),
                               atol=1e-8)


def aligned(rng: np.random.Generator, n: int, dims: int) -> tuple[np.ndarray, ...]:
    """A query, a candidate that is a noisy linear view of it, and a monotone path with
    repeated frames on both sides."""
    X, Y = correlated(rng, n, dims, dims)
    steps = rng.choice([(1, 1), (1, 0), (0, 1)], size=n, p=[0.6, 0.2, 0.2])
    path = np.concatenate([[[0, 0]], np.cumsum(steps, axis=0)])
    keep = (path[:, 0] < n) & (path[:, 1] < n)
    return X, Y, path[keep]


def test_none_is_the_euclidean_path_cost() -> None:
    rng = np.random.default_rng(1)
    for n, m, dims in [(1, 1, 1), (1, 5, 3), (7, 1, 2), (12, 30, 10), (30, 12, 30)]:
        X, Y = rng.normal(size=(n, dims)), rng.normal(size=(m, dims))
        alignment = subsequence_dtw(X, Y)
        assert alignment is not None
        result = motion_distance(X, Y, alignment.path, spatial="none")
        assert result.pose_term == pytest.approx(alignment.distance, rel=1e-12)
        xa, ya = X[alignment.path[:, 0]], Y[alignment.path[:, 1]]
        velocity = sum(np.linalg.norm((xa[t] - xa[t - 1]) - (ya[t] - ya[t - 1]))
                       for t in range(1, alignment.length))
        assert result.velocity_term == pytest.approx(velocity, rel=1e-12, abs=1e-15)
        assert result.length == alignment.length
        assert result.distance == pytest.approx(
            (result.pose_term + result.velocity_term) / (2 * alignment.length), rel=1e-12)


def test_cca_is_invariant_to_an_affine_map_of_the_candidate() -> None:
    rng = np.random.default_rng(2)
    X, Y, path = aligned(rng, 80, 5)
    mapping = rng.normal(size=(5, 5)) + 3 * np.eye(5)   # invertible, not orthogonal
    assert abs(np.linalg.det(mapping)) > 1
    moved = 1.7 * Y @ mapping + rng.normal(size=5)
    before = motion_distance(X, Y, path, ridge=1e-9)
    after = motion_distance(X, moved, path, ridge=1e-9)
    assert after.distance == pytest.approx(before.distance, rel=1e-5)
    euclidean = motion_distance(X, moved, path, spatial="none")
    assert euclidean.distance > 10 * before.distance   # what CCA removes is large
    # a real ridge breaks the invariance only a little
    ridged = motion_distance(X, moved, path, ridge=0.01).distance
    assert ridged == pytest.approx(motion_distance(X, Y, path, ridge=0.01).distance, rel=0.2)


def test_cca_is_symmetric_in_query_and_candidate() -> None:
    rng = np.random.default_rng(3)
    X, Y, path = aligned(rng, 25, 8)
    forward = motion_distance(X, Y, path, components=4, ridge=0.1)
    backward = motion_distance(Y, X, path[:, ::-1], components=4, ridge=0.1)
    assert backward.distance == pytest.approx(forward.distance, rel=1e-9)


def test_identical_motions_are_at_distance_zero() -> None:
    rng = np.random.default_rng(4)
    X = rng.normal(size=(20, 6))
    path = np.stack([np.arange(20), np.arange(20)], axis=1)
    for spatial in ("cca", "none"):
        assert motion_distance(X, X, path, spatial=spatial).distance == pytest.approx(
            0.0, abs=1e-9)


@pytest.mark.parametrize("pairs", [1, 2, 5, 29])
def test_short_windows_stay_finite(pairs: int) -> None:
    rng = np.random.default_rng(pairs)
    X, Y = rng.normal(size=(pairs, 30)), rng.normal(size=(pairs + 3, 30))
    alignment = subsequence_dtw(X, Y)
    assert alignment is not None
    for components in (None, 1, 5):
        result = motion_distance(X, Y, alignment.path, components=components, ridge=0.1)
        assert np.isfinite(result.distance) and result.distance >= 0
    constant = motion_distance(np.ones((4, 30)), np.ones((4, 30)),
                               np.stack([np.arange(4)] * 2, axis=1))
    assert constant.distance == 0.0


def test_fewer_components_fit_worse() -> None:
    rng = np.random.default_rng(5)
    X, Y, path = aligned(rng, 60, 6)
    distances = [motion_distance(X, Y, path, components=c, ridge=0.01).pose_term
                 for c in range(1, 7)]
    # each added pair of canonical variates adds a non-negative term per pair
    assert all(b >= a - 1e-9 for a, b in itertools.pairwise(distances))


@pytest.mark.parametrize(("args", "kwargs", "error", "message"), [
    ((np.zeros((3, 2)), np.zeros((4, 2))), {}, ValueError, "same number of aligned pairs"),
    ((np.zeros((3, 2)), np.zeros((3, 2))), {"ridge": 0.0}, ValueError, "`ridge` must be"),
    ((np.zeros((3, 2)), np.zeros((3, 2))), {"components": 3}, ValueError,
     r"`components` must be in \[1, 2\]"),
    ((np.zeros((3, 2)), np.zeros((3, 2))), {"components": 1.0}, TypeError,
     "`components` must be an int"),
])
def test_fit_errors(args, kwargs, error, message) -> None:
    for function in (fit_cca, fit_cca_reference):
        with pytest.raises(error, match=message):
            function(*args, **kwargs)


@pytest.mark.parametrize(("path", "kwargs", "error", "message"), [
    (np.zeros((0, 2), int), {}, ValueError, r"path must be \(L, 2\) with L >= 1"),
    (np.zeros((3, 3), int), {}, ValueError, r"path must be \(L, 2\)"),
    (np.zeros((3, 2)), {}, TypeError, "path must hold integers"),
    (np.array([[0, 0], [3, 0]]), {}, ValueError, "path indexes outside X"),
    (np.array([[0, 0]]), {"spatial": "pca"}, ValueError, "`spatial` must be 'cca' or 'none'"),
])
def test_distance_errors(path, kwargs, error, message) -> None:
    with pytest.raises(error, match=message):
        motion_distance(np.zeros((3, 2)), np.zeros((3, 2)), path, **kwargs)
