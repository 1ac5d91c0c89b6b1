"""Streaming subsequence DTW (SPRING, Sakurai, Faloutsos and Yamamuro 2007): a fixed
database segment matched against the live stream, exactly, at ``O(m D)`` per frame.

**The live formulation.** Offline, the query clip is aligned whole to a free stretch of a
candidate (`dtw`). Live, the roles swap: each candidate *segment* ``Q`` ``(m, D)`` (the
database frames around a candidate's kNN hits, fixed when the candidate is admitted) is
aligned whole, and the stream ``x_0, x_1, ...`` is the long series with a free start. After
frame ``t`` the match *ending now* is ``min_s DTW(Q, x_{s..t})`` with the whole segment
aligned and ``s`` free, and the *best so far* is the least such distance over every end
``t' <= t``, which is `subsequence_dtw` with the segment as the query and ``x_{0..t}`` as the
candidate. Both come from one column of the accumulated cost (``m`` values, with the stream
frame where each cell's best path starts), updated by the same recurrence and tie-breaking
as the offline kernel. The start is free, not a sliding window: a window whose start moves
needs recomputation (a path's start can leave the window while a worse, younger one was
discarded); long matches are penalised anyway, each extra stream frame adding its cost. The
node keeps one `SpringMatcher` per live candidate and ranks candidates by the match ending
now, normalised by its length; `column` gives that match for every prefix of the segment
at once, which `live` uses to let the stream run on past a candidate's hit, and `extend`
replays a stretch of stream into a new candidate in one compiled call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .arrays import as_sequence
from .dtw import row_costs


@dataclass(frozen=True, slots=True, kw_only=True)
class SpringMatch:
    """A stretch of the stream aligned to the whole segment."""

    distance: float  # sum of Euclidean costs along the path, feature units
    start: int       # first stream frame (counted from the first push, 0-based)
    end: int         # last stream frame (inclusive)


@numba.njit(cache=True)
def _spring_step(
    segment_t: np.ndarray, frame: np.ndarray, previous: np.ndarray, previous_start: np.ndarray,
    current: np.ndarray, current_start: np.ndarray, t: int,
) -> None:
    """One stream frame: the column ``current`` from ``previous`` (``inf`` before the first
    frame); ties prefer the diagonal, then the step in the segment, as in `dtw`."""
    m = segment_t.shape[1]
    row_costs(frame, 0, segment_t, current)
    current_start[0] = t
    for i in range(1, m):
        best = previous[i - 1]
        start = previous_start[i - 1]
        if current[i - 1] < best:
            best = current[i - 1]
            start = current_start[i - 1]
        if previous[i] < best:
            best = previous[i]
            start = previous_start[i]
        current[i] += best
        current_start[i] = start


@numba.njit(cache=True)
def _spring_run(
    segment_t: np.ndarray, frames: np.ndarray, previous: np.ndarray,
    previous_start: np.ndarray, current: np.ndarray, current_start: np.ndarray, t0: int,
    ends: np.ndarray, starts: np.ndarray,
) -> None:
    """`_spring_step` for every row of `frames` (stream frames ``t0, t0 + 1, ...``),
    alternating the two columns; the last cell of each column goes to `ends`/`starts`. The
    newest column is in `current` when the row count is odd, else in `previous`."""
    a, a_start, b, b_start = previous, previous_start, current, current_start
    for n in range(frames.shape[0]):
        _spring_step(segment_t, frames[n:n + 1], a, a_start, b, b_start, t0 + n)
        ends[n] = b[-1]
        starts[n] = b_start[-1]
        a, a_start, b, b_start = b, b_start, a, a_start


class SpringMatcher:
    """Exact streaming match of one fixed segment against the stream (module docstring).

    Parameters
    ----------
    segment : (m, D) array_like
        The candidate's database features, aligned whole.
    """

    def __init__(self, segment: np.ndarray) -> None:
        self._segment = as_sequence("segment", segment)
        self._segment_t = np.ascontiguousarray(self._segment.T)
        m = self._segment.shape[0]
        self._previous = np.full(m, math.inf)
        self._current = np.empty(m)
        self._previous_start = np.full(m, -1, np.int64)
        self._current_start = np.empty(m, np.int64)
        self._frames = 0
        self._best: SpringMatch | None = None

    @property
    def frames(self) -> int:
        """Stream frames pushed so far."""
        return self._frames

    @property
    def best(self) -> SpringMatch | None:
        """The least-distance match over every end so far (earliest end on ties); None
        before the first frame."""
        return self._best

    @property
    def column(self) -> tuple[np.ndarray, np.ndarray]:
        """After the last frame: for every segment frame ``i`` the least cost of aligning the
        segment's prefix ``0 .. i`` whole to a stream stretch ending at that frame ``(m,)``
        (``inf`` before the first frame), and the stream frame where that stretch starts
        ``(m,)`` int64; read-only views, valid until the next push."""
        distances, starts = self._previous.view(), self._previous_start.view()
        distances.flags.writeable = False
        starts.flags.writeable = False
        return distances, starts

    def extend(self, frames: np.ndarray) -> SpringMatch | None:
        """Push every row of `frames` ``(n, D)`` in order, in one compiled call; the match
        ending at the last of them (None for ``n = 0``). Same results as `push` row by row."""
        width = self._segment.shape[1]
        rows = np.ascontiguousarray(frames, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] != width:
            raise ValueError(f"frames must have shape (n, {width}), got {rows.shape}")
        if not np.isfinite(rows).all():
            raise ValueError("frames must be finite, got NaN or infinity")
        if len(rows) == 0:
            return None
        ends = np.empty(len(rows))
        starts = np.empty(len(rows), np.int64)
        _spring_run(self._segment_t, rows, self._previous, self._previous_start,
                    self._current, self._current_start, self._frames, ends, starts)
        if len(rows) % 2:
            self._previous, self._current = self._current, self._previous
            self._previous_start, self._current_start = self._current_start, self._previous_start
        best = int(np.argmin(ends))   # earliest end on ties, as `push` keeps
        if self._best is None or ends[best] < self._best.distance:
            self._best = SpringMatch(distance=float(ends[best]), start=int(starts[best]),
                                     end=self._frames + best)
        self._frames += len(rows)
        return SpringMatch(distance=float(ends[-1]), start=int(starts[-1]), end=self._frames - 1)

    def push(self, frame: np.ndarray) -> SpringMatch:
        """Add stream frame `frame` ``(D,)``; the best match ending at this frame."""
        width = self._segment.shape[1]
        row = np.ascontiguousarray(frame, dtype=np.float64)
        if row.shape != (width,):
            raise ValueError(f"frame must have shape ({width},), got {row.shape}")
        if not np.isfinite(row).all():
            raise ValueError("frame must be finite, got NaN or infinity")
        _spring_step(self._segment_t, row.reshape(1, width), self._previous,
                     self._previous_start, self._current, self._current_start, self._frames)
        now = SpringMatch(distance=float(self._current[-1]),
                          start=int(self._current_start[-1]), end=self._frames)
        if self._best is None or now.distance < self._best.distance:
            self._best = now
        self._previous, self._current = self._current, self._previous
        self._previous_start, self._current_start = self._current_start, self._previous_start
        self._frames += 1
        return now
