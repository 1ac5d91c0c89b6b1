"""The live matcher's pure core: candidates kept alive across stream frames, each matched
incrementally against the stream, ranked by the match ending now.

**Formulation** (SPRING-style, `spring`; exact at ``O(m D)`` per candidate and frame).
Symbols: stream frames ``x_0 .. x_t`` (the query's features, in the database's scaled
space, counted from the last `LiveMatcher.reset`), a kNN *hit* ``(motion, f)``: a database
pose of frame ``f`` of a motion among the k nearest of ``x_t``.

- *Segment.* A candidate is a database motion with one fixed segment
  ``Q = motion[a .. e]``, cut around an *anchor* hit frame ``f``: ``a = f − W + 1`` and
  ``e = f + A`` (clipped to the motion; at least ``W`` frames long where the motion has
  them), ``W = window`` frames up to the hit and ``A = ahead`` frames past it, so that
  the stream can run on past the hit.
- *Match ending now.* `spring.SpringMatcher` keeps, after every stream frame, the least
  cost ``D(i)`` of aligning the prefix ``Q[0 .. i]`` whole to a stream stretch
  ``x_s .. x_t`` ending now (``s`` free). The candidate's match ending now is the prefix
  ``i >= max(f − a, min(W, m) − 1)`` (reaching at least the anchor, and at least ``W``
  frames long where the segment has them: short stretches match anything) of least
  ``D(i) / (i + 1 + t − s_i + 1)``:
  its cost per frame of the two stretches (the normaliser of `ranking.rank_plain`), ties
  to the shortest prefix. That is its *score*; lower is closer.
- *Admission.* A newly hit motion becomes a candidate anchored at its best-ranked hit;
  its matcher is fed the last ``H = history`` stream frames (up to ``x_t``) at once, so its
  score is at once what it would be had it been followed all along over those frames. A
  candidate is *re-anchored* (a new segment, the history replayed again) when a frame's
  hits fall in its motion but none in ``[f, f + A // 2]``: the stream has moved past the
  first half of the look-ahead, or to another part of the motion. At most `admissions`
  candidates are admitted or re-anchored per frame, most hits in the frame first (then
  best rank, then motion index); the others are proposed again by later hits.
- *Expiry.* A candidate no frame's hits reached for ``ttl`` answered frames is dropped; a
  frame without a kNN answer (index slow or down) ages nobody and admits nobody, but still
  updates every candidate. Over `capacity` candidates, the least recently hit go (then the
  fewest hits, then the highest motion index).

Per frame the work is ``Σ_c m_c D`` for the candidates' updates plus ``H m D`` per
admission, at most `admissions` of them: proportional to the candidate frames, never to
the stream's length. `live_reference` recomputes the same result from scratch (the
bookkeeping replayed in plain Python, every candidate's table rebuilt from its stream
frames); the tests hold `LiveMatcher` to it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .spring import SpringMatcher

SegmentSource = Callable[[int, int, int], np.ndarray]
"""``(motion, start, stop) -> (stop − start, D)`` float64: scaled features of frames
``start .. stop − 1`` of a database motion."""


@dataclass(frozen=True, slots=True, kw_only=True)
class LiveOptions:
    """How candidates are cut, admitted and dropped (module docstring); frames."""

    window: int = 60      # W: segment frames up to and including the anchor hit
    ahead: int = 60       # A: segment frames past the anchor
    history: int = 120    # H: stream frames replayed into a newly admitted candidate
    ttl: int = 30         # answered frames a candidate survives without a hit
    capacity: int = 64    # most candidates alive at once
    admissions: int = 8   # most candidates admitted or re-anchored per frame

    def __post_init__(self) -> None:
        for name in ("window", "history", "ttl", "capacity", "admissions"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"`{name}` must be an int >= 1, got {value!r}")
        if isinstance(self.ahead, bool) or not isinstance(self.ahead, int) or self.ahead < 0:
            raise ValueError(f"`ahead` must be an int >= 0, got {self.ahead!r}")
        if self.admissions > self.capacity:
            raise ValueError(f"`admissions` ({self.admissions}) must be <= `capacity` "
                             f"({self.capacity})")


@dataclass(frozen=True, slots=True, kw_only=True)
class LiveMatch:
    """One candidate's match ending now."""

    motion: int
    score: float         # cost per frame of the two stretches (module docstring)
    distance: float      # D(i): summed cost along the path, feature units
    first: int           # first matched database frame (the segment's start)
    last: int            # last matched database frame, inclusive
    stream_start: int    # first matched stream frame (counted from the reset)
    stream_end: int      # last matched stream frame: the current one


@dataclass(slots=True)
class _Candidate:
    motion: int
    offset: int           # a: first frame of the segment within the motion
    anchor: int           # f: the hit the segment was cut around
    matcher: SpringMatcher
    replayed_from: int    # stream frame the matcher's first frame is
    last_hit: int         # stream frame of the last hit
    misses: int           # answered frames since the last hit
    hits: int             # hits since admission


def segment_range(anchor: int, frames: int, options: LiveOptions) -> tuple[int, int]:
    """Frames ``[start, stop)`` of the segment of a motion of ``frames`` frames anchored at
    hit frame ``anchor``."""
    return (max(0, anchor - options.window + 1),
            min(frames, max(anchor + options.ahead + 1, options.window)))


def group_hits(motions: np.ndarray, frames: np.ndarray) -> dict[int, list[int]]:
    """Hit frames per motion in rank order, from the located hits of one stream frame
    ``motions (k,)``, ``frames (k,)`` (``-1`` for a missing neighbour, skipped)."""
    grouped: dict[int, list[int]] = {}
    for motion, frame in zip(motions.tolist(), frames.tolist(), strict=True):
        if motion >= 0:
            grouped.setdefault(motion, []).append(frame)
    return grouped


def proposals(grouped: dict[int, list[int]], anchors: dict[int, int], options: LiveOptions
              ) -> list[tuple[int, int]]:
    """``(motion, new anchor)`` to admit or re-anchor this frame, in priority order, at most
    `LiveOptions.admissions`; `anchors` holds the live candidates' anchors."""
    half = options.ahead // 2
    wanted = []
    for rank, (motion, found) in enumerate(grouped.items()):
        anchor = anchors.get(motion)
        if anchor is not None and any(anchor <= f <= anchor + half for f in found):
            continue
        wanted.append((-len(found), rank, motion, found[0]))
    wanted.sort()
    return [(motion, frame) for _, _, motion, frame in wanted[:options.admissions]]


def first_prefix(anchor: int, frames: int, options: LiveOptions) -> int:
    """The shortest prefix ``i`` of a segment of ``frames`` frames whose anchor is its
    frame ``anchor`` that may be a match (module docstring)."""
    return max(anchor, min(options.window, frames) - 1)


def best_prefix(distances: np.ndarray, starts: np.ndarray, first_prefix: int, frames: int
                ) -> tuple[int, float, float]:
    """``(i, score, distance)`` of the prefix ``i >= first_prefix`` of least score
    ``D(i) / (i + 1 + frames − s_i)`` (``frames`` pushed so far), the shortest on ties;
    score ``inf`` when none is finite."""
    lengths = np.arange(1, len(distances) + 1) + (frames - starts)
    scores = distances[first_prefix:] / lengths[first_prefix:]
    i = int(np.argmin(scores))
    return first_prefix + i, float(scores[i]), float(distances[first_prefix + i])


class LiveMatcher:
    """The streaming candidates and their matches (module docstring).

    Parameters
    ----------
    segments : SegmentSource
        Scaled database features of a motion's frame range.
    motion_frames : (M,) int
        Frames of every database motion.
    options : LiveOptions
    """

    def __init__(self, segments: SegmentSource, motion_frames: np.ndarray,
                 options: LiveOptions) -> None:
        self._segments = segments
        self._motion_frames = np.asarray(motion_frames, dtype=np.int64)
        self.options = options
        self._width: int | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the stream and every candidate (a new clip or a break in the stream)."""
        self._history: list[np.ndarray] = []
        self._candidates: dict[int, _Candidate] = {}
        self.frames = 0
        self.admitted = 0
        """Candidates admitted or re-anchored since the reset."""

    @property
    def candidates(self) -> int:
        return len(self._candidates)

    def push(self, frame: np.ndarray, hits: tuple[np.ndarray, np.ndarray] | None) -> None:
        """Stream frame ``x_t`` ``(D,)`` and its located kNN hits ``(motions (k,), frames
        (k,))`` in rank order (-1 for a missing one), or None when the index gave no
        answer for it."""
        row = np.ascontiguousarray(frame, dtype=np.float64)
        if row.ndim != 1 or (self._width is not None and row.shape[0] != self._width):
            raise ValueError(f"frame must have shape ({self._width or 'D'},), got {row.shape}")
        if not np.isfinite(row).all():
            raise ValueError("frame must be finite, got NaN or infinity")
        self._width = row.shape[0]
        t = self.frames
        self._history.append(row)
        if len(self._history) > self.options.history:
            del self._history[0]
        for candidate in self._candidates.values():
            candidate.matcher.push(row)
        self.frames += 1
        if hits is None:
            return
        grouped = group_hits(np.asarray(hits[0]), np.asarray(hits[1]))
        for motion, found in grouped.items():
            hit = self._candidates.get(motion)
            if hit is not None:
                hit.last_hit, hit.misses = t, 0
                hit.hits += len(found)
        anchors = {m: c.anchor for m, c in self._candidates.items()}
        for motion, anchor in proposals(grouped, anchors, self.options):
            self._admit(motion, anchor, len(grouped[motion]), t)
        for motion in [m for m, c in self._candidates.items() if c.last_hit != t]:
            candidate = self._candidates[motion]
            candidate.misses += 1
            if candidate.misses >= self.options.ttl:
                del self._candidates[motion]
        if len(self._candidates) > self.options.capacity:
            keep = sorted(self._candidates.values(),
                          key=lambda c: (-c.last_hit, -c.hits, c.motion))
            self._candidates = {c.motion: c for c in keep[:self.options.capacity]}

    def _admit(self, motion: int, anchor: int, hits: int, t: int) -> None:
        start, stop = segment_range(anchor, int(self._motion_frames[motion]), self.options)
        matcher = SpringMatcher(self._segments(motion, start, stop))
        replay = np.stack(self._history)
        matcher.extend(replay)
        previous = self._candidates.get(motion)
        self._candidates[motion] = _Candidate(
            motion=motion, offset=start, anchor=anchor, matcher=matcher,
            replayed_from=t + 1 - len(replay), last_hit=t, misses=0,
            hits=previous.hits if previous is not None else hits)
        self.admitted += 1

    def matches(self) -> list[LiveMatch]:
        """Every candidate's match ending now, best first (score, then motion index)."""
        found = []
        for c in self._candidates.values():
            distances, starts = c.matcher.column
            i, score, distance = best_prefix(distances, starts,
                                             first_prefix(c.anchor - c.offset, len(distances),
                                                          self.options), c.matcher.frames)
            found.append(LiveMatch(motion=c.motion, score=score, distance=distance,
                                   first=c.offset, last=c.offset + i,
                                   stream_start=c.replayed_from + int(starts[i]),
                                   stream_end=self.frames - 1))
        found.sort(key=lambda m: (m.score, m.motion))
        return found

    def top(self, count: int) -> list[LiveMatch]:
        """The ``count`` best candidates: one per motion, so ``count`` distinct motions."""
        return self.matches()[:count]


def _prefix_column(segment: list[list[float]], stream: list[list[float]]
                   ) -> tuple[list[float], list[int]]:
    """Plain-Python SPRING table of ``segment`` against the whole of ``stream``, rebuilt
    from scratch: the last column's costs and starts (same tie-breaking as `spring`)."""
    def cost(a: list[float], b: list[float]) -> float:
        total = 0.0
        for u, v in zip(a, b, strict=True):
            total += (u - v) * (u - v)
        return math.sqrt(total)

    m = len(segment)
    previous, previous_start = [math.inf] * m, [-1] * m
    for t, x in enumerate(stream):
        current, current_start = [0.0] * m, [0] * m
        current[0], current_start[0] = cost(x, segment[0]), t
        for i in range(1, m):
            options = [(previous[i - 1], previous_start[i - 1]),
                       (current[i - 1], current_start[i - 1]),
                       (previous[i], previous_start[i])]
            best, start = options[0]
            for value, origin in options[1:]:
                if value < best:
                    best, start = value, origin
            current[i], current_start[i] = best + cost(x, segment[i]), start
        previous, previous_start = current, current_start
    return previous, previous_start


def live_reference(stream: np.ndarray, hits: Sequence[tuple[np.ndarray, np.ndarray] | None],
                   segments: SegmentSource, motion_frames: np.ndarray,
                   options: LiveOptions) -> list[LiveMatch]:
    """`LiveMatcher.matches` after the last of ``stream (T, D)``, recomputed from scratch:
    the admission rules replayed over every frame's ``hits`` with no DTW, then each
    surviving candidate's table rebuilt in plain Python from its stream frames. Slow; for
    tests."""
    frames = np.asarray(motion_frames, dtype=np.int64)
    alive: dict[int, dict[str, int]] = {}   # motion -> anchor, since, last_hit, misses, hits
    for t, found in enumerate(hits):
        if found is None:
            continue
        grouped = group_hits(np.asarray(found[0]), np.asarray(found[1]))
        for motion, frames_hit in grouped.items():
            if motion in alive:
                alive[motion].update(last_hit=t, misses=0,
                                     hits=alive[motion]["hits"] + len(frames_hit))
        chosen = proposals(grouped, {m: c["anchor"] for m, c in alive.items()}, options)
        for motion, anchor in chosen:
            count = alive[motion]["hits"] if motion in alive else len(grouped[motion])
            alive[motion] = dict(anchor=anchor, since=max(0, t + 1 - options.history),
                                 last_hit=t, misses=0, hits=count)
        for motion in list(alive):
            if alive[motion]["last_hit"] != t:
                alive[motion]["misses"] += 1
                if alive[motion]["misses"] >= options.ttl:
                    del alive[motion]
        if len(alive) > options.capacity:
            ranked = sorted(alive, key=lambda m: (-alive[m]["last_hit"], -alive[m]["hits"], m))
            alive = {m: alive[m] for m in ranked[:options.capacity]}
    last = len(stream) - 1
    result = []
    for motion, c in alive.items():
        start, stop = segment_range(c["anchor"], int(frames[motion]), options)
        segment = np.asarray(segments(motion, start, stop), dtype=np.float64).tolist()
        own = np.asarray(stream[c["since"]:], dtype=np.float64).tolist()
        costs, starts = _prefix_column(segment, own)
        best: tuple[float, int] | None = None
        for i in range(first_prefix(c["anchor"] - start, len(segment), options),
                       len(segment)):
            score = costs[i] / (i + 1 + len(own) - starts[i])
            if best is None or score < best[0]:
                best = (score, i)
        assert best is not None
        score, i = best
        result.append(LiveMatch(motion=motion, score=score, distance=costs[i], first=start,
                                last=start + i, stream_start=c["since"] + starts[i],
                                stream_end=last))
    result.sort(key=lambda m: (m.score, m.motion))
    return result
