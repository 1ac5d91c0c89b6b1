"""Plain whole-clip DTW, the baseline the method is measured against (no kNN, no CCA).

Both sequences are aligned end to end (path from ``(0, 0)`` to ``(n − 1, m − 1)``, steps
``(1, 1)``, ``(1, 0)``, ``(0, 1)``) on squared Euclidean costs, and the distance is
``√(min Σ ‖x_i − y_j‖²) / √(n + m)``: the convention of common DTW libraries (the square
root of the summed squares), normalised by the square root of the summed lengths so that
clips of different lengths compare.

`whole_dtw` is the compiled kernel; `whole_dtw_reference` the plain Python check.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .arrays import as_sequence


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


def whole_dtw_reference(X: np.ndarray, Y: np.ndarray) -> float:
    """`whole_dtw` by the textbook full table, in Python; for tests."""
    Xa = as_sequence("X", X)
    Ya = as_sequence("Y", Y, width=Xa.shape[1])
    n, m = len(Xa), len(Ya)
    table = [[math.inf] * (m + 1) for _ in range(n + 1)]
    table[0][0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            cost = float(((Xa[i - 1] - Ya[j - 1]) ** 2).sum())
            table[i][j] = cost + min(table[i - 1][j - 1], table[i - 1][j], table[i][j - 1])
    return math.sqrt(table[n][m]) / math.sqrt(n + m)
