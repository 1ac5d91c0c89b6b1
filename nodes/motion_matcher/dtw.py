"""Subsequence dynamic time warping: the query aligned whole to the best-matching stretch
of a candidate (the paper's temporal alignment, with a free start and end in the candidate).

Glossary: query ``X`` ``(n, D)``, candidate ``Y`` ``(m, D)``, local cost
``c(i, j) = ‖x_i − y_j‖`` (Euclidean, in feature units). A *path* is a sequence of pairs
``(i, j)`` from ``(0, s)`` to ``(n − 1, e)`` with steps ``(1, 1)``, ``(1, 0)`` or ``(0, 1)``;
its cost is the sum of ``c`` over its pairs (no step weights), and the distance is the least
cost over all paths and all ``0 <= s <= e < m``. ``Y[s:e + 1]`` is the matched range.

**Band.** A Sakoe-Chiba band anchored at the path's own start: with half-width ``r`` every
pair satisfies ``|(j − s) − i| <= r``, i.e. the query runs along the diagonal of the matched
range starting at ``s`` and strays at most ``r`` frames from it. So the matched range has
``n − r`` to ``n + r`` frames and no stretch of the query is squeezed onto one candidate
frame (or the reverse) by more than ``r``. (A band around ``i = j`` would tie the match
to the start of the candidate, which defeats the free start.) Because ``s`` is part of the
constraint, the banded recurrence carries the offset ``k = j − s − i`` in ``[−r, r]``: a
diagonal step keeps ``k``, a step in ``j`` raises it, a step in ``i`` lowers it, so the
banded kernel costs ``2r + 1`` times the unbanded one per cell; it bounds the warping, it
is not a speed-up.

Ties: the kernel prefers the diagonal step, then the step in ``i``, then the step in ``j``,
and the earliest end (then smallest offset); the reference enumerates starts and may pick
another path of the same cost.

`subsequence_dtw` is the compiled kernel (numba); `subsequence_dtw_reference` is the plain
Python reference the tests hold it to: one anchored-start, open-end DTW per start ``s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .arrays import as_sequence, check_band

# back-pointers: the path starts here; it came from (i − 1, j − 1), (i − 1, j), (i, j − 1)
_START, _DIAGONAL, _UP, _RIGHT = 0, 1, 2, 3


@dataclass(frozen=True, slots=True, kw_only=True)
class Alignment:
    """The optimal warping path of a query against a candidate."""

    distance: float        # sum of Euclidean costs along the path, feature units
    path: np.ndarray       # (L, 2) int64, pairs (query frame i, candidate frame j)
    start: int             # first candidate frame of the matched range
    end: int               # last candidate frame of the matched range (inclusive)

    @property
    def length(self) -> int:
        """Number of aligned pairs ``L``."""
        return int(self.path.shape[0])


@numba.njit(cache=True)
def row_costs(x: np.ndarray, i: int, yt: np.ndarray, out: np.ndarray) -> None:
    """``out[j] = ‖x_i − y_j‖`` for every candidate frame, `yt` the candidate transposed
    ``(D, m)``. Each square is summed over dimensions in order (the lower bounds rely on that
    order); the loop over ``j`` innermost is what vectorises."""
    m = yt.shape[1]
    out[:] = 0.0
    for d in range(x.shape[1]):
        value = x[i, d]
        for j in range(m):
            diff = value - yt[d, j]
            out[j] += diff * diff
    for j in range(m):
        out[j] = math.sqrt(out[j])


@numba.njit(cache=True)
def _unbanded(
    x: np.ndarray, yt: np.ndarray, abandon_above: float, steps: np.ndarray,
) -> tuple[float, int]:
    """Fill `steps` (n, m) with back-pointers; the distance and end column, or ``inf`` and
    -1 when every path costs more than `abandon_above`."""
    n, m = x.shape[0], yt.shape[1]
    previous = np.empty(m)
    current = np.empty(m)
    costs = np.empty(m)
    lowest = math.inf
    row_costs(x, 0, yt, previous)
    for j in range(m):
        steps[0, j] = _START
        lowest = min(lowest, previous[j])
    if lowest > abandon_above:
        return math.inf, -1
    for i in range(1, n):
        lowest = math.inf
        row_costs(x, i, yt, costs)
        for j in range(m):
            best = previous[j]
            step = _UP
            if j > 0:
                if previous[j - 1] <= best:
                    best = previous[j - 1]
                    step = _DIAGONAL
                if current[j - 1] < best:
                    best = current[j - 1]
                    step = _RIGHT
            current[j] = best + costs[j]
            steps[i, j] = step
            lowest = min(lowest, current[j])
        if lowest > abandon_above:
            return math.inf, -1
        previous, current = current, previous
    end = 0
    for j in range(1, m):
        if previous[j] < previous[end]:
            end = j
    return previous[end], end


@numba.njit(cache=True)
def _unbanded_path(steps: np.ndarray, end: int) -> np.ndarray:
    n = steps.shape[0]
    pairs = np.empty((n + steps.shape[1], 2), np.int64)
    i, j, count = n - 1, end, 0
    while True:
        pairs[count, 0] = i
        pairs[count, 1] = j
        count += 1
        step = steps[i, j]
        if step == _START:
            break
        if step == _DIAGONAL:
            i -= 1
            j -= 1
        elif step == _UP:
            i -= 1
        else:
            j -= 1
    return pairs[:count][::-1].copy()


@numba.njit(cache=True)
def _banded(
    x: np.ndarray, yt: np.ndarray, band: int, abandon_above: float, steps: np.ndarray,
) -> tuple[float, int, int]:
    """The banded recurrence over ``(i, j, k)``, ``k = j − s − i`` stored at ``k + band``;
    fills `steps` (n, m, 2 band + 1); the distance, end column and end offset index, or
    ``inf`` when every path costs more than `abandon_above`."""
    n, m = x.shape[0], yt.shape[1]
    width = 2 * band + 1
    previous = np.full((m, width), math.inf)
    current = np.full((m, width), math.inf)
    costs = np.empty(m)
    lowest = math.inf
    row_costs(x, 0, yt, costs)
    for j in range(m):
        cost = costs[j]
        previous[j, band] = cost
        steps[0, j, band] = _START
        lowest = min(lowest, cost)
        for k in range(band + 1, width):   # steps in j along the first query frame
            if j > 0 and previous[j - 1, k - 1] < math.inf:
                previous[j, k] = previous[j - 1, k - 1] + cost
                steps[0, j, k] = _RIGHT
    if lowest > abandon_above:
        return math.inf, -1, -1
    for i in range(1, n):
        lowest = math.inf
        row_costs(x, i, yt, costs)
        for j in range(m):
            cost = costs[j]
            for k in range(width):
                best = math.inf
                step = _START
                if j > 0 and previous[j - 1, k] < math.inf:
                    best = previous[j - 1, k]
                    step = _DIAGONAL
                if k + 1 < width and previous[j, k + 1] < best:
                    best = previous[j, k + 1]
                    step = _UP
                if j > 0 and k > 0 and current[j - 1, k - 1] < best:
                    best = current[j - 1, k - 1]
                    step = _RIGHT
                if step == _START:
                    current[j, k] = math.inf
                else:
                    current[j, k] = best + cost
                    lowest = min(lowest, current[j, k])
                steps[i, j, k] = step
        if lowest > abandon_above:
            return math.inf, -1, -1
        previous, current = current, previous
    end, offset = 0, 0
    for j in range(m):
        for k in range(width):
            if previous[j, k] < previous[end, offset]:
                end, offset = j, k
    return previous[end, offset], end, offset


@numba.njit(cache=True)
def _banded_path(steps: np.ndarray, end: int, offset: int) -> np.ndarray:
    n = steps.shape[0]
    pairs = np.empty((n + steps.shape[1], 2), np.int64)
    i, j, k, count = n - 1, end, offset, 0
    while True:
        pairs[count, 0] = i
        pairs[count, 1] = j
        count += 1
        step = steps[i, j, k]
        if step == _START:
            break
        if step == _DIAGONAL:
            i -= 1
            j -= 1
        elif step == _UP:
            i -= 1
            k += 1
        else:
            j -= 1
            k -= 1
    return pairs[:count][::-1].copy()


def _alignment(distance: float, path: np.ndarray) -> Alignment:
    return Alignment(distance=float(distance), path=path,
                     start=int(path[0, 1]), end=int(path[-1, 1]))


def subsequence_dtw(
    X: np.ndarray, Y: np.ndarray, *, band: int | None = None,
    abandon_above: float = math.inf,
) -> Alignment | None:
    """Align the whole query to its best-matching stretch of the candidate (module docstring).

    Parameters
    ----------
    X : (n, D) array_like
        Query features.
    Y : (m, D) array_like
        Candidate features.
    band : int or None, keyword-only
        Half-width ``r`` of the start-anchored band, frames; None for unconstrained warping.
    abandon_above : float, keyword-only
        Early abandoning: give up as soon as every partial path costs more than this.

    Returns
    -------
    Alignment or None
        None when abandoned, or when the band admits no path (``m < n − r``).

    Raises
    ------
    ValueError
        If the arrays are not 2-D, are empty, differ in ``D``, or are not finite.
    """
    X = as_sequence("X", X)
    Y = as_sequence("Y", Y, width=X.shape[1])
    r = check_band(band)
    threshold = float(abandon_above)
    yt = np.ascontiguousarray(Y.T)
    if r < 0:
        steps = np.empty(X.shape[:1] + Y.shape[:1], np.int8)
        distance, end = _unbanded(X, yt, threshold, steps)
        if not math.isfinite(distance):
            return None
        return _alignment(distance, _unbanded_path(steps, end))
    steps = np.empty((X.shape[0], Y.shape[0], 2 * r + 1), np.int8)
    distance, end, offset = _banded(X, yt, r, threshold, steps)
    if not math.isfinite(distance):
        return None
    return _alignment(distance, _banded_path(steps, end, offset))


def subsequence_dtw_reference(
    X: np.ndarray, Y: np.ndarray, *, band: int | None = None,
) -> Alignment | None:
    """Plain-Python reference of `subsequence_dtw`: for every start ``s``, DTW of the query
    against ``Y[s:]`` anchored at ``(0, s)`` with an open end, band cells
    ``|(j − s) − i| <= r`` only. Slow (``O(n m² D)``); for tests."""
    X = as_sequence("X", X)
    Y = as_sequence("Y", Y, width=X.shape[1])
    r = check_band(band)
    n, m = X.shape[0], Y.shape[0]
    x, y = X.tolist(), Y.tolist()

    def cost(i: int, j: int) -> float:
        total = 0.0
        for a, b in zip(x[i], y[j], strict=True):
            total += (a - b) * (a - b)
        return math.sqrt(total)

    best: tuple[float, list[tuple[int, int]]] | None = None
    for s in range(m):
        width = m - s
        table = [[math.inf] * width for _ in range(n)]
        for i in range(n):
            for jj in range(width):
                if r >= 0 and abs(jj - i) > r:
                    continue
                if i == 0 and jj == 0:
                    table[0][0] = cost(0, s)
                    continue
                before = min(
                    table[i - 1][jj - 1] if i > 0 and jj > 0 else math.inf,
                    table[i - 1][jj] if i > 0 else math.inf,
                    table[i][jj - 1] if jj > 0 else math.inf,
                )
                if before < math.inf:
                    table[i][jj] = before + cost(i, s + jj)
        for jj in range(width):
            if table[n - 1][jj] < math.inf and (best is None or table[n - 1][jj] < best[0]):
                best = (table[n - 1][jj], _backtrack(table, n - 1, jj, s))
    if best is None:
        return None
    return _alignment(best[0], np.array(best[1], dtype=np.int64))


def _backtrack(table: list[list[float]], i: int, jj: int, s: int) -> list[tuple[int, int]]:
    pairs = [(i, s + jj)]
    while (i, jj) != (0, 0):
        options = []
        if i > 0 and jj > 0:
            options.append((table[i - 1][jj - 1], i - 1, jj - 1))
        if i > 0:
            options.append((table[i - 1][jj], i - 1, jj))
        if jj > 0:
            options.append((table[i][jj - 1], i, jj - 1))
        _, i, jj = min(options)
        pairs.append((i, s + jj))
    return pairs[::-1]
