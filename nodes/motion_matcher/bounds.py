"""Lower bounds of subsequence DTW and the k best candidates with pruning that never
changes the answer.

Symbols as in `dtw`: query ``X`` ``(n, D)``, candidate ``Y`` ``(m, D)``, cost
``c(i, j) = ‖x_i − y_j‖``. The *envelope* of a candidate is its per-dimension box
``[lower, upper]`` over all its frames (the database can store it per motion).

**Why these are lower bounds.** A path advances the query frame by at most one per step
from ``0`` to ``n − 1``, so it holds at least one pair ``(i, j_i)`` for every query frame
``i``, with distinct pairs for distinct ``i``; every cost is ``>= 0``, so
``DTW(X, Y) >= Σ_i c(i, j_i) >= Σ_i min_j c(i, j)``. Every ``y_j`` lies in the envelope,
and the distance from ``x_i`` to a box is at most its distance to any point of the box:
``min_j c(i, j) >= ‖x_i − clip(x_i, lower, upper)‖``. Hence

- `lb_keogh` ``= Σ_i ‖x_i − clip(x_i, lower, upper)‖ <= DTW``: the query against the
  candidate's envelope. (A sliding-window Keogh envelope does not bound *subsequence* DTW:
  the start is free, so any query frame may meet any candidate frame; the envelope is the
  whole candidate.) ``O(n D)`` given the envelope.
- `lb_kim` ``= min_j c(0, j) + Σ_{0<i<n−1} ‖x_i − clip(x_i, ...)‖ + min_j c(n − 1, j)``,
  exact minima for the first and last query frames: ``lb_keogh <= lb_kim <= DTW``,
  ``O(m D)``; equal to DTW when ``n = 1``.

A band only removes paths, so both bound banded DTW too. The bounds hold in floating point,
not only in exact arithmetic: per dimension ``|x − clip(x)| <= |x − y|`` survives rounding
(subtraction and squaring are monotone), squares are summed over dimensions in the kernel's
order, and the query frames are summed in path order, where adding a term ``>= 0`` never
lowers a rounded sum. So pruning on ``bound > cut-off`` never drops a true answer.

`k_best` bounds every candidate with `lb_keogh`, visits them in increasing bound order,
stops once the bound passes the cut-off (the k-th best distance so far), tries `lb_kim`,
then full DTW abandoned at the cut-off; ties are broken by candidate index, exactly as
`k_best_reference` (every candidate aligned in full) does. The bounds are bounds of the DTW
cost, not of the CCA distance S: the matcher shortlists by DTW and re-ranks by S.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np

from .arrays import as_sequence, check_band
from .dtw import Alignment, row_costs, subsequence_dtw


@numba.njit(cache=True)
def _box_distance(x: np.ndarray, i: int, lower: np.ndarray, upper: np.ndarray) -> float:
    """``‖x_i − clip(x_i, lower, upper)‖``, squares summed in dimension order."""
    total = 0.0
    for d in range(x.shape[1]):
        value = x[i, d]
        diff = 0.0
        if value < lower[d]:
            diff = value - lower[d]
        elif value > upper[d]:
            diff = value - upper[d]
        total += diff * diff
    return math.sqrt(total)


@numba.njit(cache=True)
def _lb_keogh(x: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> float:
    total = 0.0
    for i in range(x.shape[0]):
        total += _box_distance(x, i, lower, upper)
    return total


@numba.njit(cache=True)
def _lb_kim(x: np.ndarray, yt: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> float:
    n = x.shape[0]
    costs = np.empty(yt.shape[1])
    row_costs(x, 0, yt, costs)
    total: float = costs.min()
    if n == 1:
        return total
    for i in range(1, n - 1):
        total += _box_distance(x, i, lower, upper)
    row_costs(x, n - 1, yt, costs)
    last: float = costs.min()
    return total + last


def envelope(Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension box of a candidate: Y (m, D) -> lower (D,), upper (D,)."""
    Y = as_sequence("Y", Y)
    return Y.min(axis=0), Y.max(axis=0)


def _check_envelope(lower: object, upper: object, width: int) -> tuple[np.ndarray, np.ndarray]:
    low = np.ascontiguousarray(lower, dtype=np.float64)
    high = np.ascontiguousarray(upper, dtype=np.float64)
    for name, array in (("lower", low), ("upper", high)):
        if array.shape != (width,):
            raise ValueError(f"{name} must have shape ({width},), got {array.shape}")
    if not (low <= high).all():
        raise ValueError("lower must be <= upper in every dimension")
    return low, high


def lb_keogh(X: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> float:
    """Lower bound of (banded or not) subsequence DTW from the candidate's envelope.

    X : (n, D) query; lower, upper : (D,) the candidate's `envelope`.
    """
    X = as_sequence("X", X)
    low, high = _check_envelope(lower, upper, X.shape[1])
    return float(_lb_keogh(X, low, high))


def lb_kim(X: np.ndarray, Y: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> float:
    """Tighter lower bound: exact first and last query frames, envelope in between.

    X : (n, D) query; Y : (m, D) candidate; lower, upper : (D,) its `envelope`.
    """
    X = as_sequence("X", X)
    Y = as_sequence("Y", Y, width=X.shape[1])
    low, high = _check_envelope(lower, upper, X.shape[1])
    return float(_lb_kim(X, np.ascontiguousarray(Y.T), low, high))


@dataclass(frozen=True, slots=True, kw_only=True)
class KBest:
    """The k best candidates by DTW distance, and how much work the bounds saved."""

    indices: tuple[int, ...]             # candidate indices, best first
    alignments: tuple[Alignment, ...]    # their alignments, same order
    aligned: int = 0       # candidates aligned in full
    abandoned: int = 0     # DTW started and abandoned at the cut-off
    pruned_kim: int = 0    # cut by lb_kim
    pruned_keogh: int = 0  # never looked at past lb_keogh


def _check_k(k: int) -> None:
    if isinstance(k, bool) or not isinstance(k, int | np.integer):
        raise TypeError(f"`k` must be an int, got {type(k).__name__}")
    if k < 1:
        raise ValueError(f"`k` must be >= 1, got {k}")


def _checked(X: np.ndarray, candidates: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Candidates as checked arrays of the query's width."""
    return [as_sequence(f"candidates[{index}]", Y, width=X.shape[1])
            for index, Y in enumerate(candidates)]


def k_best(
    X: np.ndarray, candidates: Sequence[np.ndarray], k: int, *, band: int | None = None,
    envelopes: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
) -> KBest:
    """The `k` candidates of least subsequence DTW distance to the query (module docstring).

    Parameters
    ----------
    X : (n, D) array_like
        Query features.
    candidates : sequence of (m_c, D) array_like
        Candidate features, lengths may differ.
    k : int
        How many to keep, >= 1; fewer come back when fewer candidates admit a path.
    band : int or None, keyword-only
        The band of `subsequence_dtw`.
    envelopes : sequence of (lower (D,), upper (D,)), keyword-only
        Precomputed `envelope` of each candidate; computed here when None.

    Returns
    -------
    KBest
        Ordered by distance, then candidate index.
    """
    X = as_sequence("X", X)
    r = check_band(band)
    _check_k(k)
    arrays = _checked(X, candidates)
    if envelopes is None:
        boxes = [envelope(Y) for Y in arrays]
    elif len(envelopes) != len(arrays):
        raise ValueError(f"envelopes must have one entry per candidate ({len(arrays)}), "
                         f"got {len(envelopes)}")
    else:
        boxes = [_check_envelope(low, high, X.shape[1]) for low, high in envelopes]
    n = X.shape[0]
    bounds = sorted(
        (float(_lb_keogh(X, *boxes[index])), index) for index, Y in enumerate(arrays)
        if r < 0 or len(Y) >= n - r
    )
    worst: list[tuple[float, int, Alignment]] = []   # max-heap of (−distance, −index)
    counts = {"aligned": 0, "abandoned": 0, "pruned_kim": 0, "pruned_keogh": 0}
    for position, (bound, index) in enumerate(bounds):
        cutoff = -worst[0][0] if len(worst) == k else math.inf
        if bound > cutoff:
            counts["pruned_keogh"] = len(bounds) - position
            break
        Y = arrays[index]
        if _lb_kim(X, np.ascontiguousarray(Y.T), *boxes[index]) > cutoff:
            counts["pruned_kim"] += 1
            continue
        alignment = subsequence_dtw(X, Y, band=band, abandon_above=cutoff)
        if alignment is None:
            counts["abandoned"] += 1
            continue
        counts["aligned"] += 1
        entry = (-alignment.distance, -index, alignment)
        if len(worst) < k:
            heapq.heappush(worst, entry)
        elif (alignment.distance, index) < (-worst[0][0], -worst[0][1]):
            heapq.heapreplace(worst, entry)
    best = sorted(worst, key=lambda item: (-item[0], -item[1]))
    return KBest(indices=tuple(-item[1] for item in best),
                 alignments=tuple(item[2] for item in best), **counts)


def k_best_reference(
    X: np.ndarray, candidates: Sequence[np.ndarray], k: int, *, band: int | None = None,
) -> KBest:
    """`k_best` by aligning every candidate in full and sorting; for tests."""
    X = as_sequence("X", X)
    check_band(band)
    _check_k(k)
    found = []
    for index, Y in enumerate(_checked(X, candidates)):
        alignment = subsequence_dtw(X, Y, band=band)
        if alignment is not None:
            found.append((alignment.distance, index, alignment))
    found.sort(key=lambda item: (item[0], item[1]))
    return KBest(indices=tuple(item[1] for item in found[:k]),
                 alignments=tuple(item[2] for item in found[:k]), aligned=len(found))
