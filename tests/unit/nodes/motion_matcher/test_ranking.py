"""Ranking by S: the pruned shortlist equals the unpruned one, every candidate is scored
without a shortlist, segment ranges, and the frames reported are motion frames."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.motion_matcher.candidates import Candidate
from nodes.motion_matcher.ranking import (
    Segment,
    align_segments,
    rank_segments,
    segment_range,
)


def segments(rng: np.random.Generator, count: int, dims: int) -> list[Segment]:
    return [Segment(motion=10 + i, offset=int(rng.integers(0, 5)),
                    features=rng.normal(size=(int(rng.integers(12, 30)), dims)).cumsum(0))
            for i in range(count)]


@pytest.mark.parametrize("seed", range(8))
def test_pruned_shortlist_equals_unpruned(seed: int) -> None:
    rng = np.random.default_rng(seed)
    segs = segments(rng, 25, 4)
    X = segs[3].features[2:12] + 0.1 * rng.normal(size=(10, 4))
    for shortlist in (1, 5, 25):
        pruned = align_segments(X, segs, shortlist=shortlist)
        plain = align_segments(X, segs, shortlist=shortlist, pruning=False)
        assert [i for i, _ in pruned] == [i for i, _ in plain]
        assert [a.distance for _, a in pruned] == [a.distance for _, a in plain]
        ranked = rank_segments(X, segs, shortlist=shortlist)
        assert len(ranked) == shortlist


def test_without_shortlist_every_segment_is_ranked_by_s() -> None:
    rng = np.random.default_rng(1)
    segs = segments(rng, 12, 3)
    X = segs[5].features[:8].copy()
    for spatial in ("cca", "none"):
        ranked = rank_segments(X, segs, spatial=spatial)
        assert sorted(r.motion for r in ranked) == [s.motion for s in segs]
        assert [r.distance for r in ranked] == sorted(r.distance for r in ranked)
    best = rank_segments(X, segs, spatial="none")[0]
    assert best.motion == 15 and best.distance == 0.0
    # the matched range is reported in motion frames: the segment's offset is added
    assert (best.start, best.end) == (segs[5].offset, segs[5].offset + 7)


def test_segment_range() -> None:
    candidate = Candidate(motion=0, hits=3, first=10, last=20, frames=3)
    assert segment_range(candidate, 100, margin=None) == (0, 100)
    assert segment_range(candidate, 100, margin=5) == (5, 26)
    assert segment_range(candidate, 22, margin=15) == (0, 22)
    with pytest.raises(ValueError, match="`margin`"):
        segment_range(candidate, 100, margin=-1)


def test_whole_alignment_ranks_every_segment_end_to_end() -> None:
    rng = np.random.default_rng(2)
    segs = segments(rng, 6, 3)
    X = segs[2].features.copy()
    ranked = rank_segments(X, segs, spatial="none", alignment="whole")
    assert ranked[0].motion == segs[2].motion and ranked[0].distance == 0.0
    assert (ranked[0].start, ranked[0].end) == (segs[2].offset,
                                                 segs[2].offset + len(X) - 1)
    with pytest.raises(ValueError, match="subsequence alignment only"):
        align_segments(X, segs, alignment="whole", shortlist=2)
    with pytest.raises(ValueError, match="`alignment`"):
        align_segments(X, segs, alignment="diagonal")  # type: ignore[arg-type]


def test_velocity_weight_one_is_the_papers_s_and_zero_the_pose_term() -> None:
    from nodes.motion_matcher.ranking import score
    from nodes.motion_matcher.spatial import motion_distance

    rng = np.random.default_rng(4)
    segs = segments(rng, 3, 3)
    X = rng.normal(size=(9, 3)).cumsum(0)
    for segment, alignment in align_segments(X, segs):
        s = motion_distance(X, segs[segment].features, alignment.path, spatial="none")
        paper = score(X, segs[segment], alignment, spatial="none")
        assert paper.distance == pytest.approx(s.distance, rel=1e-12)
        pose = score(X, segs[segment], alignment, spatial="none", velocity_weight=0.0)
        assert pose.distance == pytest.approx(s.pose_term / s.length, rel=1e-12)
    with pytest.raises(ValueError, match="velocity_weight"):
        score(X, segs[0], align_segments(X, segs)[0][1], velocity_weight=-1.0)


def test_rank_plain_is_whole_clip_dtw_over_the_segments() -> None:
    from nodes.motion_matcher.ranking import rank_plain
    from nodes.motion_matcher.whole import whole_dtw

    rng = np.random.default_rng(6)
    segs = segments(rng, 5, 2)
    X = segs[1].features.copy()
    ranked = rank_plain(X, segs)
    assert ranked[0].motion == segs[1].motion and ranked[0].distance == 0.0
    expected = sorted((whole_dtw(X, s.features), s.motion) for s in segs)
    assert [(r.distance, r.motion) for r in ranked] == expected
    assert (ranked[0].start, ranked[0].end) == (segs[1].offset,
                                                segs[1].offset + len(X) - 1)
