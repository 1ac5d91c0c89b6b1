"""Ranking candidate motions by the paper's distance: DTW of the query against each
candidate's features, then ``S`` with CCA or plain Euclidean (`spatial`) along the path.

The alignment is ``subsequence`` (`dtw`: the whole query against the best stretch of the
candidate, the paper's and the live matcher's) or ``whole`` (`whole.whole_alignment`: clip
end to end with clip, for offline queries of whole clips against whole motions).

A *segment* is the stretch of a candidate motion that is aligned: the whole motion, or
the frames its kNN hits span widened by a margin (`segment_range`). With ``shortlist=K``
only the K candidates of least DTW cost are scored (`bounds.k_best`, whose pruning never
changes which K those are); S can order candidates differently from DTW, so a shortlist is
an approximation of ranking every candidate by S, and is reported as one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .arrays import as_sequence
from .bounds import k_best, k_best_reference
from .candidates import Candidate
from .dtw import Alignment, subsequence_dtw
from .spatial import Spatial, motion_distance
from .whole import whole_alignment, whole_dtw

Alignment_ = Literal["subsequence", "whole"]
ALIGNMENTS = ("subsequence", "whole")


@dataclass(frozen=True, slots=True, kw_only=True)
class Segment:
    """Features of a candidate motion's frames ``offset .. offset + len(features) − 1``."""

    motion: int
    offset: int               # first frame of `features` within the motion
    features: np.ndarray      # (m, D) float64, the query's feature space


@dataclass(frozen=True, slots=True, kw_only=True)
class Ranked:
    """One ranked motion."""

    motion: int
    distance: float     # S = (S1 + S2) / (2 L) (`score`'s velocity weight 1)
    dtw: float          # DTW cost of the path divided by L, feature units
    start: int          # first matched frame within the motion
    end: int            # last matched frame within the motion, inclusive
    length: int         # L, aligned pairs (`rank_plain`: n + m, its normaliser's lengths)


def segment_range(candidate: Candidate, frames: int, *, margin: int | None) -> tuple[int, int]:
    """Frames ``[start, stop)`` of a candidate motion of ``frames`` frames to align: the
    hit range widened by ``margin`` frames each side, or the whole motion when None."""
    if margin is None:
        return 0, frames
    if margin < 0:
        raise ValueError(f"`margin` must be >= 0 or None, got {margin}")
    return max(0, candidate.first - margin), min(frames, candidate.last + 1 + margin)


def align_segments(
    X: np.ndarray, segments: Sequence[Segment], *, shortlist: int | None = None,
    band: int | None = None, pruning: bool = True, alignment: Alignment_ = "subsequence",
) -> list[tuple[int, Alignment]]:
    """``(segment index, alignment)`` of the segments to score, in segment order.

    ``shortlist=None`` aligns every segment; ``shortlist=K`` keeps the K of least DTW cost,
    found with lower-bound pruning (``pruning=True``) or by aligning all (``False``, the
    reference the tests hold the pruned path to). Segments the band admits no path for
    are left out. ``alignment="whole"`` aligns end to end (no band, no shortlist: the
    bounds are those of subsequence DTW).
    """
    X = as_sequence("X", X)
    if alignment not in ALIGNMENTS:
        raise ValueError(f"`alignment` must be one of {', '.join(ALIGNMENTS)}, got {alignment!r}")
    if alignment == "whole":
        if shortlist is not None or band is not None:
            raise ValueError("`shortlist` and `band` apply to subsequence alignment only")
        return [(index, whole_alignment(X, s.features)) for index, s in enumerate(segments)]
    if shortlist is None:
        found = [(index, subsequence_dtw(X, s.features, band=band))
                 for index, s in enumerate(segments)]
        return [(index, a) for index, a in found if a is not None]
    best = (k_best if pruning else k_best_reference)(
        X, [s.features for s in segments], shortlist, band=band)
    return sorted(zip(best.indices, best.alignments, strict=True), key=lambda item: item[0])


def score(
    X: np.ndarray, segment: Segment, alignment: Alignment, *, spatial: Spatial = "cca",
    components: int | None = None, ridge: float = 0.1, velocity_weight: float = 1.0,
) -> Ranked:
    """The `Ranked` entry of one aligned segment: S along the alignment's path.

    ``velocity_weight`` ``w`` gives ``S_w = (S1 + w·S2) / ((1 + w) L)``; ``w = 1`` is the
    paper's ``S``, ``w = 0`` the pose term alone.
    """
    if not (np.isfinite(velocity_weight) and velocity_weight >= 0):
        raise ValueError(f"`velocity_weight` must be a finite number >= 0, got "
                         f"{velocity_weight!r}")
    s = motion_distance(X, segment.features, alignment.path, spatial=spatial,
                        components=components, ridge=ridge)
    distance = (s.pose_term + velocity_weight * s.velocity_term) / (
        (1.0 + velocity_weight) * s.length)
    return Ranked(motion=segment.motion, distance=distance,
                  dtw=alignment.distance / alignment.length,
                  start=segment.offset + alignment.start, end=segment.offset + alignment.end,
                  length=alignment.length)


def order(ranked: Sequence[Ranked]) -> list[Ranked]:
    """Best first: by S, then motion index."""
    return sorted(ranked, key=lambda r: (r.distance, r.motion))


def rank_segments(
    X: np.ndarray, segments: Sequence[Segment], *, spatial: Spatial = "cca",
    shortlist: int | None = None, band: int | None = None, components: int | None = None,
    ridge: float = 0.1, alignment: Alignment_ = "subsequence",
) -> list[Ranked]:
    """Align and score the segments and rank them by S, best first (module docstring).

    Parameters
    ----------
    X : (n, D) array_like
        Query features, in the database's (scaled, combined) feature space.
    segments : sequence of Segment
        Candidate stretches, features ``(m_c, D)``.
    spatial, components, ridge : keyword-only
        Options of `spatial.motion_distance`.
    shortlist, band, alignment : keyword-only
        Options of `align_segments`.
    """
    aligned = align_segments(X, segments, shortlist=shortlist, band=band, alignment=alignment)
    return order([score(X, segments[index], alignment, spatial=spatial,
                        components=components, ridge=ridge)
                  for index, alignment in aligned])


def rank_plain(X: np.ndarray, segments: Sequence[Segment]) -> list[Ranked]:
    """The segments ranked by plain whole-clip DTW (`whole.whole_dtw`, no CCA), best first;
    ``distance`` and ``dtw`` are both that distance, the range is the whole segment."""
    X = as_sequence("X", X)
    return order([Ranked(motion=s.motion, distance=d, dtw=d, start=s.offset,
                         end=s.offset + len(s.features) - 1,
                         length=len(X) + len(s.features))
                  for s in segments for d in (whole_dtw(X, s.features),)])
