"""Candidate motions (the paper's set A): the database motions that the k nearest
database poses of the query's frames belong to, with the frame ranges they hit.

Inputs are kNN answers as global database rows ``(n, k)`` (``-1`` for a missing
neighbour), the motion of every database row and the first row of every motion, so the
same code serves a local index and a remote one.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True, kw_only=True)
class Candidate:
    """A candidate motion and what of it the query's neighbours hit."""

    motion: int      # motion index in the database
    hits: int        # neighbours (query frame, rank) that fell in the motion
    first: int       # first frame of the motion hit (frame within the motion)
    last: int        # last frame hit, inclusive
    frames: int      # query frames with at least one neighbour in the motion


def candidate_motions(
    rows: np.ndarray, row_motion: np.ndarray, first_rows: np.ndarray, *,
    exclude_motions: Iterable[int] = (), cap: int | None = None,
) -> list[Candidate]:
    """The candidate motions of a query, most hits first (then motion index).

    Parameters
    ----------
    rows : (n, k) int
        Database rows of the k nearest poses of each query frame, ``-1`` where missing.
    row_motion : (R,) int
        Motion index of every database row.
    first_rows : (M,) int
        First database row of every motion.
    exclude_motions : iterable of int, keyword-only
        Motions never returned (the query's own, when it is in the database).
    cap : int or None, keyword-only
        At most this many candidates (those with the most hits); None for all.
    """
    rows = np.asarray(rows)
    if rows.ndim != 2:
        raise ValueError(f"rows must be (n, k), got shape {rows.shape}")
    if not np.issubdtype(rows.dtype, np.integer):
        raise TypeError(f"rows must hold integers, got {rows.dtype}")
    if cap is not None and (isinstance(cap, bool) or not isinstance(cap, int) or cap < 1):
        raise ValueError(f"`cap` must be an int >= 1 or None, got {cap!r}")
    row_motion = np.asarray(row_motion)
    if rows.size and rows.max() >= len(row_motion):
        raise ValueError(f"rows index past the database ({len(row_motion)} rows)")
    query_frame = np.broadcast_to(np.arange(rows.shape[0])[:, None], rows.shape)
    valid = rows >= 0
    hit_rows, hit_frames = rows[valid].astype(np.int64), query_frame[valid]
    motions = row_motion[hit_rows].astype(np.int64)
    excluded = np.fromiter(exclude_motions, dtype=np.int64)
    keep = ~np.isin(motions, excluded)
    hit_rows, hit_frames, motions = hit_rows[keep], hit_frames[keep], motions[keep]
    frames = hit_rows - np.asarray(first_rows, dtype=np.int64)[motions]
    found: list[Candidate] = []
    for motion in np.unique(motions):
        mine = motions == motion
        found.append(Candidate(motion=int(motion), hits=int(mine.sum()),
                               first=int(frames[mine].min()), last=int(frames[mine].max()),
                               frames=int(np.unique(hit_frames[mine]).size)))
    found.sort(key=lambda c: (-c.hits, c.motion))
    return found if cap is None else found[:cap]
