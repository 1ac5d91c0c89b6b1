"""The index server's pure core: a database (or one shard of it) answering
`KnnRequest` and `SegmentRequest` messages, no ZeroMQ.

A shard ``i/n`` holds the motions whose index ``m`` has ``m % n == i``; its answers carry
global rows, so the answers of all shards merge exactly (`index.merge`).

Each feature set gets the structure that measured fastest for its mode and dimension
(`structure_for`; the figures are in the README's ``bench knn`` section). Built indexes are
kept up to a memory budget, least recently used dropped first.
"""

from __future__ import annotations

import logging
import re
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from protocol.database import SCALINGS, Database, transform
from protocol.messages import FEATURE_SETS, KnnReply, KnnRequest, SegmentReply, SegmentRequest

from .batches import CHUNK
from .index import MODES, FeatureIndex, default_structure
from .ivf import DEFAULT_PROBES

_SHARD = re.compile(r"^(\d+)/(\d+)$")
MAX_SEGMENT_FRAMES = 1 << 20
DEFAULT_MAX_INDEX_BYTES = 4 << 30
log = logging.getLogger(__name__)


def structure_for(mode: str, feature_set: str) -> str:
    """The index structure of ``feature_set`` in ``mode`` (`index.default_structure` of its
    dimension)."""
    return default_structure(mode, FEATURE_SETS[feature_set])


@dataclass(frozen=True, slots=True)
class Shard:
    """Shard ``index`` of ``count`` (``0/1`` is the whole database)."""

    index: int = 0
    count: int = 1

    def __post_init__(self) -> None:
        if not 0 <= self.index < self.count:
            raise ValueError(f"`shard` must be i/n with 0 <= i < n, got {self}")

    @classmethod
    def parse(cls, text: str) -> Shard:
        match = _SHARD.match(text.strip())
        if match is None:
            raise ValueError(f"`shard` must be i/n (e.g. 0/2), got {text!r}")
        return cls(int(match[1]), int(match[2]))

    def holds(self, motion: int) -> bool:
        return motion % self.count == self.index

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"


class IndexCore:
    """Answers kNN and segment requests over ``db`` (its shard ``shard``).

    Feature-set indexes are built on first use (or all at once by `build_all`) and kept
    while their memory (`FeatureIndex.nbytes`) stays within ``max_index_bytes``; beyond
    it the least recently used are dropped (and rebuilt when asked for again).
    ``scaling`` overrides the database's own (None keeps it); ``probes`` and ``cells``
    configure the inverted files of fast mode; a request's batch of queries runs on
    ``workers`` threads (-1: all cores; a single query always on the calling thread).
    """

    def __init__(self, db: Database, *, shard: Shard = Shard(), mode: str = "exact",
                 scaling: str | None = None, probes: int = DEFAULT_PROBES,
                 cells: int | None = None, workers: int = -1,
                 max_index_bytes: int = DEFAULT_MAX_INDEX_BYTES) -> None:
        if mode not in MODES:
            raise ValueError(f"`mode` must be one of {', '.join(MODES)}, got {mode!r}")
        scaling = db.scaling if scaling is None else scaling
        if scaling not in SCALINGS:
            raise ValueError(f"`scaling` must be one of {', '.join(SCALINGS)}, got {scaling!r}")
        if max_index_bytes <= 0:
            raise ValueError(f"`max_index_bytes` must be > 0, got {max_index_bytes}")
        self.db, self.shard, self.mode, self.scaling = db, shard, mode, scaling
        if workers == 0 or workers < -1:
            raise ValueError(f"`workers` must be -1 (all cores) or >= 1, got {workers}")
        self.probes, self.cells, self.workers = probes, cells, workers
        self.max_index_bytes = max_index_bytes
        held = np.array([shard.holds(m) for m in range(len(db.motions))], dtype=bool)
        self.held_motions = held
        self.rows = np.flatnonzero(held[db.row_motion]).astype(np.int64) if db.rows else (
            np.zeros(0, dtype=np.int64))
        self._subject_index = {s: i for i, s in enumerate(db.subjects)}
        self._indexes: OrderedDict[str, FeatureIndex] = OrderedDict()

    def index(self, feature_set: str) -> FeatureIndex:
        """The index of ``feature_set`` (built now if needed).

        Raises `ValueError` for an unknown set, or one whose index alone needs more than
        ``max_index_bytes``.
        """
        if feature_set not in FEATURE_SETS:
            raise ValueError(f"unknown feature set {feature_set!r}; known: "
                             f"{', '.join(FEATURE_SETS)}")
        found = self._indexes.get(feature_set)
        if found is not None:
            self._indexes.move_to_end(feature_set)
            return found
        self.db.check_finite(feature_set)
        points = self.points(feature_set)
        motions = self.db.row_motion[self.rows]
        found = FeatureIndex(points, self.rows, motions, self.db.motion_subject[motions],
                             mode=self.mode, structure=structure_for(self.mode, feature_set),
                             probes=self.probes, cells=self.cells)
        if found.nbytes > self.max_index_bytes:
            raise ValueError(f"the {feature_set} index needs {found.nbytes} bytes, more than "
                             f"the limit of {self.max_index_bytes} (`max_index_bytes`)")
        self._indexes[feature_set] = found
        while self.index_bytes > self.max_index_bytes:
            dropped, _ = self._indexes.popitem(last=False)
            log.info("dropped the %s index to stay within %d bytes", dropped,
                     self.max_index_bytes)
        return found

    @property
    def built(self) -> tuple[str, ...]:
        """The feature sets whose index is held, least recently used first."""
        return tuple(self._indexes)

    @property
    def index_bytes(self) -> int:
        """Memory of the indexes held, bytes."""
        return sum(index.nbytes for index in self._indexes.values())

    def points(self, feature_set: str) -> np.ndarray:
        """This shard's points of ``feature_set`` in the index's space, ``(M, D)`` float32."""
        return transform(np.asarray(self.db.features[feature_set][self.rows]),
                         self.db.scales[feature_set], self.scaling)

    def build_all(self, feature_sets: tuple[str, ...] = tuple(FEATURE_SETS)) -> None:
        """Build the indexes of ``feature_sets`` and answer one query on each, with and
        without an exclusion, and a batch (on ``workers`` threads), so that their compiled
        kernels are loaded (or compiled, on a fresh checkout: seconds) before the first
        request, not during it."""
        for name in feature_sets:
            index = self.index(name)
            if not self.rows.size:
                continue
            first = self.rows[:1]
            probe = self.scale(name, np.asarray(self.db.features[name][first]))
            index.query(probe, 1)
            index.query(probe, 1, exclude_subjects=[
                int(self.db.motion_subject[self.db.row_motion[first[0]]])])
            if self.workers != 1:
                index.query(np.repeat(probe, 2 * CHUNK, axis=0), 1, workers=self.workers)

    def scale(self, feature_set: str, features: np.ndarray) -> np.ndarray:
        """Raw features ``(N, D)`` in this index's space (float32)."""
        return transform(features, self.db.scales[feature_set], self.scaling)

    def knn(self, request: KnnRequest) -> KnnReply:
        """The answer to ``request``; `ValueError` naming the field for a request that
        cannot be answered (the server turns it into an error reply)."""
        if request.filter and request.filter != self.db.filter:
            raise ValueError(f"KnnRequest.filter: queries made with the {request.filter} "
                             f"filter, the database was built {self.db.filter}; features "
                             f"from two filters do not compare")
        index = self.index(request.feature_set)
        queries = np.asarray(request.queries)
        if queries.ndim != 2 or queries.shape[1] != index.dim:
            raise ValueError(f"KnnRequest.queries: expected (N, {index.dim}), got "
                             f"{queries.shape}")
        motions = np.asarray(request.exclude_motions)
        if motions.size and (motions.min() < 0 or motions.max() >= len(self.db.motions)):
            raise ValueError(f"KnnRequest.exclude_motions: motion ids must be in "
                             f"[0, {len(self.db.motions)})")
        subjects = []
        for name in request.exclude_subjects:
            if name not in self._subject_index:
                raise ValueError(f"KnnRequest.exclude_subjects: unknown subject {name!r}")
            subjects.append(self._subject_index[name])
        distances, rows = index.query(self.scale(request.feature_set, queries), request.k,
                                      exclude_motions=motions.tolist(),
                                      exclude_subjects=subjects, workers=self.workers)
        return KnnReply(request_id=request.request_id, distances=distances, rows=rows,
                        error="")

    def segment(self, request: SegmentRequest) -> SegmentReply:
        """Raw features of a motion's frame range (this shard's motions only)."""
        if request.feature_set not in FEATURE_SETS:
            raise ValueError(f"SegmentRequest.feature_set: unknown {request.feature_set!r}")
        if not 0 <= request.motion < len(self.db.motions):
            raise ValueError(f"SegmentRequest.motion: {request.motion} not in "
                             f"[0, {len(self.db.motions)})")
        if not self.held_motions[request.motion]:
            raise ValueError(f"SegmentRequest.motion: motion {request.motion} is not in shard "
                             f"{self.shard}")
        motion = self.db.motions[request.motion]
        if not 0 <= request.start <= request.stop <= motion.frames:
            raise ValueError(f"SegmentRequest.start/stop: {request.start}..{request.stop} "
                             f"outside 0..{motion.frames} of motion {motion.name!r}")
        if request.stop - request.start > MAX_SEGMENT_FRAMES:
            raise ValueError(f"SegmentRequest: at most {MAX_SEGMENT_FRAMES} frames")
        first = motion.first_row + request.start
        features = np.array(self.db.features[request.feature_set][
            first:motion.first_row + request.stop], dtype=np.float32)
        return SegmentReply(request_id=request.request_id, motion=request.motion,
                            start=request.start, features=features, error="")
