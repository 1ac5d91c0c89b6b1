"""The streaming matcher against from-scratch references at every frame."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nodes.motion_matcher.dtw import subsequence_dtw_reference
from nodes.motion_matcher.spring import SpringMatcher


def full_dtw(A: np.ndarray, B: np.ndarray) -> float:
    """Plain DTW with both ends anchored, Euclidean cost, no step weights."""
    table = np.full((len(A) + 1, len(B) + 1), math.inf)
    table[0, 0] = 0.0
    for i in range(1, len(A) + 1):
        for j in range(1, len(B) + 1):
            cost = float(np.linalg.norm(A[i - 1] - B[j - 1]))
            table[i, j] = cost + min(table[i - 1, j - 1], table[i - 1, j], table[i, j - 1])
    return float(table[-1, -1])


@pytest.mark.parametrize(("m", "frames", "dims", "ties"), [
    (1, 12, 3, False), (6, 1, 2, False), (5, 25, 1, False), (4, 20, 30, False),
    (8, 18, 4, True), (12, 6, 5, False),
])
def test_every_frame_equals_the_reference(m: int, frames: int, dims: int, ties: bool) -> None:
    rng = np.random.default_rng([m, frames, dims])
    if ties:
        segment = rng.integers(0, 2, (m, dims)).astype(float)
        stream = rng.integers(0, 2, (frames, dims)).astype(float)
    else:
        segment = rng.normal(size=(m, dims)).cumsum(axis=0)
        stream = rng.normal(size=(frames, dims)).cumsum(axis=0)
    matcher = SpringMatcher(segment)
    for t in range(frames):
        now = matcher.push(stream[t])
        ending_now = min(full_dtw(segment, stream[s:t + 1]) for s in range(t + 1))
        assert now.end == t and 0 <= now.start <= t
        assert now.distance == pytest.approx(ending_now, rel=1e-12)
        assert full_dtw(segment, stream[now.start:t + 1]) == pytest.approx(now.distance,
                                                                           rel=1e-12)
        offline = subsequence_dtw_reference(segment, stream[:t + 1])
        best = matcher.best
        assert offline is not None and best is not None
        assert best.distance == pytest.approx(offline.distance, rel=1e-12)
        assert full_dtw(segment, stream[best.start:best.end + 1]) == pytest.approx(
            best.distance, rel=1e-12)
    assert matcher.frames == frames


def test_finds_the_segment_in_the_stream() -> None:
    rng = np.random.default_rng(9)
    segment = rng.normal(size=(10, 4))
    stream = np.concatenate([rng.normal(size=(30, 4)) + 6, segment, rng.normal(size=(5, 4)) + 6])
    matcher = SpringMatcher(segment)
    ends = [matcher.push(frame) for frame in stream]
    assert ends[39].distance == 0.0 and (ends[39].start, ends[39].end) == (30, 39)
    assert matcher.best == ends[39]


def test_errors() -> None:
    with pytest.raises(ValueError, match=r"segment must be 2-D \(frames, D\), got shape \(3,\)"):
        SpringMatcher(np.zeros(3))
    matcher = SpringMatcher(np.zeros((4, 3)))
    assert matcher.best is None
    with pytest.raises(ValueError, match=r"frame must have shape \(3,\), got \(1, 3\)"):
        matcher.push(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="frame must be finite"):
        matcher.push(np.array([0.0, math.nan, 0.0]))
    assert matcher.frames == 0
