"""Candidate motions from kNN rows: hits, frame ranges, exclusions, the cap."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.motion_matcher.candidates import candidate_motions

# three motions: rows 0-4 (motion 0), 5-7 (motion 1), 8-11 (motion 2)
ROW_MOTION = np.array([0] * 5 + [1] * 3 + [2] * 4)
FIRST_ROWS = np.array([0, 5, 8])


def test_hits_ranges_and_order() -> None:
    rows = np.array([[1, 6, 9], [3, 9, -1], [4, 10, 11]])
    found = candidate_motions(rows, ROW_MOTION, FIRST_ROWS)
    by_motion = {c.motion: c for c in found}
    assert (by_motion[2].hits, by_motion[2].first, by_motion[2].last, by_motion[2].frames) == (
        4, 1, 3, 3)
    assert (by_motion[0].hits, by_motion[0].first, by_motion[0].last) == (3, 1, 4)
    assert (by_motion[1].hits, by_motion[1].first, by_motion[1].last) == (1, 1, 1)
    assert [c.motion for c in found] == [2, 0, 1]   # most hits first


def test_excluded_motion_never_comes_back_and_cap_keeps_most_hit() -> None:
    rows = np.array([[0, 5, 8], [1, 6, 9], [2, 9, 10]])
    found = candidate_motions(rows, ROW_MOTION, FIRST_ROWS, exclude_motions=[2], cap=1)
    assert [c.motion for c in found] == [0]
    assert all(c.motion != 2 for c in candidate_motions(rows, ROW_MOTION, FIRST_ROWS,
                                                        exclude_motions=[2]))


def test_ties_in_hits_break_by_motion_index() -> None:
    rows = np.array([[8, 0]])
    assert [c.motion for c in candidate_motions(rows, ROW_MOTION, FIRST_ROWS)] == [0, 2]


def test_no_neighbours_gives_no_candidates() -> None:
    assert candidate_motions(np.full((3, 2), -1), ROW_MOTION, FIRST_ROWS) == []


@pytest.mark.parametrize(("rows", "kwargs", "error", "message"), [
    (np.zeros(3, dtype=int), {}, ValueError, "rows must be"),
    (np.zeros((1, 2)), {}, TypeError, "integers"),
    (np.array([[12]]), {}, ValueError, "past the database"),
    (np.array([[0]]), {"cap": 0}, ValueError, "`cap`"),
])
def test_bad_input(rows: np.ndarray, kwargs: dict[str, int], error: type[Exception],
                   message: str) -> None:
    with pytest.raises(error, match=message):
        candidate_motions(rows, ROW_MOTION, FIRST_ROWS, **kwargs)
