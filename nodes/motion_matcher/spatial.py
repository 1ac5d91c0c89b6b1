"""Spatial alignment and the motion distance: CCA on the DTW-aligned pairs, then
``S = ½ (S1 + S2)`` over poses and velocities (the paper's equations 8-11).

Glossary: aligned pairs ``(x̃_t, ỹ_t)``, ``t = 0 .. L − 1``, taken along a warping path;
``V_x`` ``(D_x, c)``, ``V_y`` ``(D_y, c)`` the canonical directions of the ``c`` strongest
canonical correlations, scaled so that each projected variable has unit variance over the
pairs; means ``μ_x``, ``μ_y`` of the pairs.

- ``d_s(x, y) = ‖(x − μ_x)ᵀ V_x − (y − μ_y)ᵀ V_y‖`` (canonical variates are centred; the
  paper's form without the means is the same for the velocity term);
- ``S1 = Σ_t d_s(x̃_t, ỹ_t)``, ``S2 = Σ_{t ≥ 1} ‖(x̃_t − x̃_{t−1})ᵀ V_x − (ỹ_t − ỹ_{t−1})ᵀ V_y‖``;
- ``S = (S1 + S2) / (2 L)``, normalised by the path length so that candidates of different
  lengths compare.

**Ridge.** Covariances are ``C = Σ_t (z_t − μ)(z_t − μ)ᵀ / L``; each auto-covariance gets
``ridge · (tr C / D) · I`` added (``tr C / D`` taken as 1 when there is no variance), so the
ridge is relative to the mean variance and the problem stays well-posed when the window has
fewer pairs than dimensions. A small ridge gives plain CCA, whose distance is invariant to
invertible affine maps of either side; a large one tends to a scaled partial-least-squares
alignment. With ``spatial="none"`` ``d_s`` is the Euclidean distance and ``S1`` equals the
DTW distance of the path.

`fit_cca` whitens and takes an SVD; `fit_cca_reference` solves the generalised symmetric
eigenproblem ``C_xy C_yy⁻¹ C_yx v = ρ² C_xx v`` with scipy, the check the tests use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.linalg

from .arrays import as_sequence

Spatial = Literal["cca", "none"]


@dataclass(frozen=True, slots=True, kw_only=True)
class CanonicalProjection:
    """Projections of a fitted CCA (module glossary)."""

    mean_x: np.ndarray        # (D_x,) float64, feature units
    mean_y: np.ndarray        # (D_y,) float64
    v_x: np.ndarray           # (D_x, c) float64
    v_y: np.ndarray           # (D_y, c) float64
    correlations: np.ndarray  # (c,) float64, descending, in [0, 1] (regularised)

    def pose_distances(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """``d_s(x_t, y_t)`` row by row: X (L, D_x), Y (L, D_y) -> (L,)."""
        return np.asarray(np.linalg.norm(
            (X - self.mean_x) @ self.v_x - (Y - self.mean_y) @ self.v_y, axis=1))

    def velocity_distances(self, dX: np.ndarray, dY: np.ndarray) -> np.ndarray:
        """The same for differences, which carry no means: dX (L, D_x), dY (L, D_y) -> (L,)."""
        return np.asarray(np.linalg.norm(dX @ self.v_x - dY @ self.v_y, axis=1))


@dataclass(frozen=True, slots=True, kw_only=True)
class MotionDistance:
    """The paper's distance between a query and a candidate along one warping path."""

    distance: float      # S = (S1 + S2) / (2 L)
    pose_term: float     # S1, summed over the L pairs
    velocity_term: float # S2, summed over the L − 1 steps
    length: int          # L


def _check_options(components: int | None, ridge: float, widths: tuple[int, int]) -> int:
    if not (isinstance(ridge, float | int) and math.isfinite(ridge) and ridge > 0):
        raise ValueError(f"`ridge` must be a finite number > 0, got {ridge!r}")
    most = min(widths)
    if components is None:
        return most
    if isinstance(components, bool) or not isinstance(components, int | np.integer):
        raise TypeError(f"`components` must be an int or None, got {type(components).__name__}")
    if not 1 <= components <= most:
        raise ValueError(f"`components` must be in [1, {most}] for widths {widths}, "
                         f"got {components}")
    return int(components)


def _pairs(X: object, Y: object) -> tuple[np.ndarray, np.ndarray]:
    Xa = as_sequence("X", X)
    Ya = as_sequence("Y", Y)
    if Xa.shape[0] != Ya.shape[0]:
        raise ValueError(f"X and Y must hold the same number of aligned pairs, got shapes "
                         f"{Xa.shape} and {Ya.shape}")
    return Xa, Ya


def _covariances(
    Xa: np.ndarray, Ya: np.ndarray, ridge: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    mean_x, mean_y = Xa.mean(axis=0), Ya.mean(axis=0)
    xc, yc = Xa - mean_x, Ya - mean_y
    pairs = Xa.shape[0]

    def regularised(centred: np.ndarray) -> np.ndarray:
        cov = centred.T @ centred / pairs
        scale = np.trace(cov) / cov.shape[0]
        return np.asarray(cov + ridge * (scale if scale > 0 else 1.0) * np.eye(cov.shape[0]))

    return mean_x, mean_y, regularised(xc), regularised(yc), xc.T @ yc / pairs


def _inverse_sqrt(cov: np.ndarray) -> np.ndarray:
    values, vectors = np.linalg.eigh(cov)
    return np.asarray((vectors / np.sqrt(values)) @ vectors.T)


def fit_cca(
    X: np.ndarray, Y: np.ndarray, *, components: int | None = None, ridge: float = 0.1,
) -> CanonicalProjection:
    """Regularised CCA of aligned pairs (module docstring).

    Parameters
    ----------
    X : (L, D_x) array_like
        Query side of the aligned pairs.
    Y : (L, D_y) array_like
        Candidate side.
    components : int or None, keyword-only
        Number ``c`` of canonical pairs kept, strongest first; None for ``min(D_x, D_y)``.
    ridge : float, keyword-only
        Ridge relative to the mean variance, > 0.

    Raises
    ------
    ValueError
        If the pair counts differ, an array is not 2-D, empty or finite, or an option is
        out of range.
    """
    Xa, Ya = _pairs(X, Y)
    count = _check_options(components, ridge, (Xa.shape[1], Ya.shape[1]))
    mean_x, mean_y, cxx, cyy, cxy = _covariances(Xa, Ya, float(ridge))
    kx, ky = _inverse_sqrt(cxx), _inverse_sqrt(cyy)
    u, sigma, wt = np.linalg.svd(kx @ cxy @ ky)
    return CanonicalProjection(mean_x=mean_x, mean_y=mean_y, v_x=kx @ u[:, :count],
                               v_y=ky @ wt[:count].T, correlations=sigma[:count])


def fit_cca_reference(
    X: np.ndarray, Y: np.ndarray, *, components: int | None = None, ridge: float = 0.1,
) -> CanonicalProjection:
    """`fit_cca` through scipy's generalised symmetric eigensolver; for tests."""
    Xa, Ya = _pairs(X, Y)
    count = _check_options(components, ridge, (Xa.shape[1], Ya.shape[1]))
    mean_x, mean_y, cxx, cyy, cxy = _covariances(Xa, Ya, float(ridge))
    solved = scipy.linalg.solve(cyy, cxy.T, assume_a="pos")
    values, vectors = scipy.linalg.eigh(cxy @ solved, cxx)   # vᵀ C_xx v = 1
    order = np.argsort(values)[::-1][:count]
    rho = np.sqrt(np.clip(values[order], 0.0, None))
    v_x = vectors[:, order]
    v_y = solved @ v_x / np.where(rho > 0, rho, 1.0)
    return CanonicalProjection(mean_x=mean_x, mean_y=mean_y, v_x=v_x, v_y=v_y,
                               correlations=rho)


def _check_path(path: object, n: int, m: int) -> np.ndarray:
    pairs = np.asarray(path)
    if pairs.ndim != 2 or pairs.shape[1] != 2 or pairs.shape[0] < 1:
        raise ValueError(f"path must be (L, 2) with L >= 1, got shape {pairs.shape}")
    if not np.issubdtype(pairs.dtype, np.integer):
        raise TypeError(f"path must hold integers, got {pairs.dtype}")
    if pairs[:, 0].min() < 0 or pairs[:, 0].max() >= n or pairs[:, 1].min() < 0 \
            or pairs[:, 1].max() >= m:
        raise ValueError(f"path indexes outside X ({n} frames) or Y ({m} frames)")
    return pairs


def motion_distance(
    X: np.ndarray, Y: np.ndarray, path: np.ndarray, *, spatial: Spatial = "cca",
    components: int | None = None, ridge: float = 0.1,
) -> MotionDistance:
    """``S = ½ (S1 + S2)`` normalised by path length, for a query and a candidate aligned
    by `path` (module docstring).

    Parameters
    ----------
    X : (n, D_x) array_like
        Query features.
    Y : (m, D_y) array_like
        Candidate features (``D_y = D_x`` when ``spatial="none"``).
    path : (L, 2) array_like of int
        Aligned pairs (query frame, candidate frame), e.g. `Alignment.path`.
    spatial : {"cca", "none"}, keyword-only
        CCA spatial alignment fitted on the pairs, or plain Euclidean distance.
    components, ridge : keyword-only
        The CCA options of `fit_cca`; unused with ``spatial="none"``.
    """
    if spatial not in ("cca", "none"):
        raise ValueError(f"`spatial` must be 'cca' or 'none', got {spatial!r}")
    Xs = as_sequence("X", X)
    Ys = as_sequence("Y", Y, width=Xs.shape[1] if spatial == "none" else None)
    pairs = _check_path(path, Xs.shape[0], Ys.shape[0])
    xa, ya = Xs[pairs[:, 0]], Ys[pairs[:, 1]]
    dx, dy = np.diff(xa, axis=0), np.diff(ya, axis=0)
    if spatial == "none":
        poses = np.linalg.norm(xa - ya, axis=1)
        velocities = np.linalg.norm(dx - dy, axis=1)
    else:
        projection = fit_cca(xa, ya, components=components, ridge=ridge)
        poses = projection.pose_distances(xa, ya)
        velocities = projection.velocity_distances(dx, dy)
    s1, s2 = float(poses.sum()), float(velocities.sum())
    length = len(pairs)
    return MotionDistance(distance=(s1 + s2) / (2 * length), pose_term=s1,
                          velocity_term=s2, length=length)
