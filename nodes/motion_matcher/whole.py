"""Plain whole-clip DTW, the baseline the method is measured against (no kNN, no CCA).

Both sequences are aligned end to end (path from ``(0, 0)`` to ``(n − 1, m − 1)``, steps
``(1, 1)``, ``(1, 0)``, ``(0, 1)``) on squared Euclidean costs, and the distance is
``√(min Σ ‖x_i − y_j‖²) / √(n + m)``: the convention of common DTW libraries (the square
root of the summed squares), normalised by the square root of the summed lengths so that
clips of different lengths compare.

`whole_alignment` is the same end-to-end alignment on Euclidean costs (the costs of
`dtw`), returning the path, so the paper's S can be taken along a whole-clip alignment.

`whole_dtw` and `whole_alignment` are compiled kernels; `whole_dtw_reference` and
`whole_alignment_reference` the plain Python checks.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numba
import numpy as np

from .arrays import as_sequence
from .dtw import Alignment


@numba.njit(cache=True)
def _whole(x: np.ndarray, y: np.ndarray) -> float:
    n, m, dims = x.shape[0], y.shape[0], x.shape[1]
    previous = np.full(m + 1, np.inf)
    current = np.empty(m + 1)
    previous[0] = 0.0
    for i in range(n):
        current[0] = np.inf
        for j in range(m):
            cost = 0.0
            for d in range(dims):
                diff = x[i, d] - y[j, d]
                cost += diff * diff
            best = previous[j]
            if previous[j + 1] < best:
                best = previous[j + 1]
            if current[j] < best:
                best = current[j]
            current[j + 1] = best + cost
        previous, current = current, previous
    return float(previous[m])


def whole_dtw(X: np.ndarray, Y: np.ndarray) -> float:
    """Normalised whole-clip DTW distance (module docstring) of ``X (n, D)`` and
    ``Y (m, D)``, feature units."""
    Xa = as_sequence("X", X)
    Ya = as_sequence("Y", Y, width=Xa.shape[1])
    return math.sqrt(_whole(Xa, Ya)) / math.sqrt(len(Xa) + len(Ya))


def _least_cost_reference(X: np.ndarray, Y: np.ndarray,
                          cost: Callable[[np.ndarray], float]) -> tuple[float, int]:
    """The least summed ``cost(x_i - y_j)`` over end-to-end warping paths of ``X (n, D)``
    and ``Y (m, D)``, by the textbook full table in Python, and ``n + m``; for tests."""
    Xa = as_sequence("X", X)
    Ya = as_sequence("Y", Y, width=Xa.shape[1])
    n, m = len(Xa), len(Ya)
    table = [[math.inf] * (m + 1) for _ in range(n + 1)]
    table[0][0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            table[i][j] = cost(Xa[i - 1] - Ya[j - 1]) + min(
                table[i - 1][j - 1], table[i - 1][j], table[i][j - 1])
    return table[n][m], n + m


def whole_dtw_reference(X: np.ndarray, Y: np.ndarray) -> float:
    """`whole_dtw` by the textbook full table, in Python; for tests."""
    total, lengths = _least_cost_reference(X, Y, lambda d: float((d ** 2).sum()))
    return math.sqrt(total) / math.sqrt(lengths)


@numba.njit(cache=True)
def _whole_path(x: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray]:
    n, m, dims = x.shape[0], y.shape[0], x.shape[1]
    table = np.full((n + 1, m + 1), np.inf)
    table[0, 0] = 0.0
    for i in range(n):
        for j in range(m):
            cost = 0.0
            for d in range(dims):
                diff = x[i, d] - y[j, d]
                cost += diff * diff
            best = table[i, j]                       # diagonal preferred on ties
            if table[i, j + 1] < best:
                best = table[i, j + 1]
            if table[i + 1, j] < best:
                best = table[i + 1, j]
            table[i + 1, j + 1] = best + math.sqrt(cost)
    pairs = np.empty((n + m, 2), np.int64)
    i, j, count = n, m, 0
    while i > 0 and j > 0:
        pairs[count, 0], pairs[count, 1] = i - 1, j - 1
        count += 1
        diagonal, up, left = table[i - 1, j - 1], table[i - 1, j], table[i, j - 1]
        if diagonal <= up and diagonal <= left:
            i, j = i - 1, j - 1
        elif up <= left:
            i -= 1
        else:
            j -= 1
    return float(table[n, m]), pairs[:count][::-1].copy()


def whole_alignment(X: np.ndarray, Y: np.ndarray) -> Alignment:
    """End-to-end DTW of ``X (n, D)`` and ``Y (m, D)`` on Euclidean costs: the path from
    ``(0, 0)`` to ``(n − 1, m − 1)`` of least summed cost (feature units)."""
    Xa = as_sequence("X", X)
    Ya = as_sequence("Y", Y, width=Xa.shape[1])
    distance, path = _whole_path(Xa, Ya)
    return Alignment(distance=float(distance), path=path, start=0, end=len(Ya) - 1)


def whole_alignment_reference(X: np.ndarray, Y: np.ndarray) -> float:
    """The least summed Euclidean cost of `whole_alignment`, by the Python table; for tests."""
    return _least_cost_reference(X, Y, lambda d: float(np.linalg.norm(d)))[0]
