"""k-nearest-neighbour search over the poses of a database, exact or fast.

Glossary: a *point* is one database pose in the index's space (`database.transform` of its
features for the database's scaling); *rows* are global database rows (the row in the whole
database's matrices, also in a shard); distances are Euclidean in the index's space.
Missing neighbours (fewer than k points left) are ``inf`` distance and row ``-1``.

- ``exact``: scipy `cKDTree`; answers equal `brute_force` (ties aside). Excluding subjects
  queries a tree built without them (built once, kept for the next queries); excluding
  motions asks the tree for more neighbours until k remain, so exclusions stay exact.
- ``fast``: faiss HNSW (M 32); approximate, ``ef_search`` sets the recall (`tune_ef_search`).
  Exclusions are an id selector inside the graph search.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

MODES = ("exact", "fast")
MAX_K = 4096
MAX_QUERIES = 1 << 16
HNSW_M = 32
HNSW_EF_CONSTRUCTION = 128
DEFAULT_EF_SEARCH = 128
_COMPLEMENT_CACHE = 4


def _check_queries(queries: np.ndarray, dim: int, k: int) -> np.ndarray:
    queries = np.asarray(queries)
    if queries.ndim != 2 or queries.shape[1] != dim:
        raise ValueError(f"queries must be (N, {dim}), got {queries.shape}")
    if len(queries) > MAX_QUERIES:
        raise ValueError(f"at most {MAX_QUERIES} queries per batch, got {len(queries)}")
    if not np.all(np.isfinite(queries)):
        raise ValueError("queries hold NaN or infinite values")
    if not 1 <= k <= MAX_K:
        raise ValueError(f"`k` must be in [1, {MAX_K}], got {k}")
    return np.ascontiguousarray(queries, dtype=np.float32)


def brute_force(points: np.ndarray, rows: np.ndarray, queries: np.ndarray, k: int, *,
                keep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The slow reference: exact kNN by computing every distance in float64.

    Parameters
    ----------
    points : (M, D) array_like
    rows : (M,) int64, global row of each point
    queries : (N, D) array_like
    keep : (M,) bool, optional, points allowed in the answer

    Returns
    -------
    distances : (N, k) float32, ascending, ``inf`` where missing
    rows : (N, k) int64, ``-1`` where missing
    """
    points64 = np.asarray(points, dtype=np.float64)
    if keep is not None:
        points64, rows = points64[keep], rows[keep]
    n = len(queries)
    out_d = np.full((n, k), np.inf, dtype=np.float32)
    out_r = np.full((n, k), -1, dtype=np.int64)
    take = min(k, len(points64))
    if take == 0:
        return out_d, out_r
    for start in range(0, n, 64):
        q = np.asarray(queries[start:start + 64], dtype=np.float64)
        d2 = ((q[:, None, :] - points64[None, :, :]) ** 2).sum(axis=2)
        part = np.argpartition(d2, take - 1, axis=1)[:, :take]
        pd = np.take_along_axis(d2, part, axis=1)
        pr = rows[part]
        order = np.lexsort((pr, pd), axis=1)
        out_d[start:start + 64, :take] = np.sqrt(np.take_along_axis(pd, order, axis=1))
        out_r[start:start + 64, :take] = np.take_along_axis(pr, order, axis=1)
    return out_d, out_r


class FeatureIndex:
    """kNN over the points of one feature set (of a database or of a shard).

    Parameters
    ----------
    points : (M, D) float32, the index's space
    rows : (M,) int64, global rows of the points
    motions : (M,) int32, motion index of each point
    subjects : (M,) int32, subject index of each point
    mode : "exact" or "fast"
    ef_search : HNSW search breadth (fast mode)
    ef_construction : HNSW build breadth (fast mode)
    """

    def __init__(self, points: np.ndarray, rows: np.ndarray, motions: np.ndarray,
                 subjects: np.ndarray, *, mode: str = "exact",
                 ef_search: int = DEFAULT_EF_SEARCH,
                 ef_construction: int = HNSW_EF_CONSTRUCTION) -> None:
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; known: {', '.join(MODES)}")
        points = np.ascontiguousarray(points, dtype=np.float32)
        if points.ndim != 2 or not (len(rows) == len(motions) == len(subjects) == len(points)):
            raise ValueError(f"points (M, D) and rows, motions, subjects (M,) must agree, got "
                             f"{points.shape}, {len(rows)}, {len(motions)}, {len(subjects)}")
        self.points = points
        self.dim = points.shape[1]
        self.rows = np.asarray(rows, dtype=np.int64)
        self.motions = np.asarray(motions, dtype=np.int32)
        self.subjects = np.asarray(subjects, dtype=np.int32)
        self.mode = mode
        self.ef_search = ef_search
        self.ef_construction = ef_construction
        self._complements: OrderedDict[frozenset[int], tuple[Any, np.ndarray]] = OrderedDict()
        self._tree: Any = None
        self._hnsw: Any = None
        self._params: Any = None
        if mode == "exact":
            self._tree = self._kdtree(np.arange(len(points)))
        else:
            import faiss

            self._hnsw = self._build_hnsw()
            self._params = faiss.SearchParametersHNSW()

    def __len__(self) -> int:
        return len(self.points)

    def _kdtree(self, which: np.ndarray) -> Any:
        return cKDTree(self.points[which], leafsize=16, balanced_tree=False,
                       compact_nodes=False) if len(which) else None

    def _build_hnsw(self) -> Any:
        import faiss

        index = faiss.IndexHNSWFlat(self.dim, HNSW_M)
        index.hnsw.efConstruction = self.ef_construction
        if len(self.points):
            index.add(self.points)
        return index

    def query(self, queries: np.ndarray, k: int, *, exclude_motions: Iterable[int] = (),
              exclude_subjects: Iterable[int] = (), workers: int = 1
              ) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` nearest points of each query, nearest first.

        Parameters
        ----------
        queries : (N, D) array_like, the index's space
        exclude_motions, exclude_subjects : motion / subject indices left out of the answer
        workers : threads for a batch (exact mode; -1: all cores)

        Returns
        -------
        distances : (N, k) float32, ``inf`` where missing
        rows : (N, k) int64 global rows, ``-1`` where missing
        """
        queries = _check_queries(queries, self.dim, k)
        motions = frozenset(int(m) for m in exclude_motions)
        subjects = frozenset(int(s) for s in exclude_subjects)
        if self.mode == "fast":
            return self._query_fast(queries, k, motions, subjects)
        tree, local = self._tree, None
        if subjects:
            tree, local = self._complement(subjects)
        if tree is None:
            return _empty(len(queries), k)
        if not motions:
            return self._from_tree(tree, local, queries, k, workers)
        return self._excluding(tree, local, queries, k, motions, workers)

    def _complement(self, subjects: frozenset[int]) -> tuple[Any, np.ndarray]:
        cached = self._complements.get(subjects)
        if cached is None:
            which = np.flatnonzero(~np.isin(self.subjects, list(subjects)))
            cached = (self._kdtree(which), which)
            self._complements[subjects] = cached
            while len(self._complements) > _COMPLEMENT_CACHE:
                self._complements.popitem(last=False)
        else:
            self._complements.move_to_end(subjects)
        return cached

    def _tree_query(self, tree: Any, local: np.ndarray | None, queries: np.ndarray, k: int,
                    workers: int) -> tuple[np.ndarray, np.ndarray]:
        """Raw tree answer: distances (N, k) float64 and point indices (N, k), -1 missing."""
        size = tree.n
        d, i = tree.query(queries, k=k, workers=workers)
        d, i = np.asarray(d).reshape(len(queries), k), np.asarray(i).reshape(len(queries), k)
        missing = i >= size
        i = np.where(missing, -1, i)
        if local is not None:
            i = np.where(missing, -1, local[np.maximum(i, 0)])
        return d, i

    def _from_tree(self, tree: Any, local: np.ndarray | None, queries: np.ndarray, k: int,
                   workers: int) -> tuple[np.ndarray, np.ndarray]:
        if local is None and k <= tree.n:      # the common case, without the bookkeeping
            d, i = tree.query(queries, k=k, workers=workers)
            shape = (len(queries), k)
            return (np.asarray(d, dtype=np.float32).reshape(shape),
                    self.rows[np.asarray(i).reshape(shape)])
        d, i = self._tree_query(tree, local, queries, k, workers)
        rows = np.where(i < 0, -1, self.rows[np.maximum(i, 0)])
        return d.astype(np.float32), rows

    def _excluding(self, tree: Any, local: np.ndarray | None, queries: np.ndarray, k: int,
                   motions: frozenset[int], workers: int) -> tuple[np.ndarray, np.ndarray]:
        """Ask for more neighbours until ``k`` outside ``motions`` remain (exact)."""
        excluded = np.isin(self.motions, list(motions))
        out_d = np.full((len(queries), k), np.inf, dtype=np.float32)
        out_r = np.full((len(queries), k), -1, dtype=np.int64)
        pending = np.arange(len(queries))
        ask = min(tree.n, k + 16)
        while len(pending):
            d, i = self._tree_query(tree, local, queries[pending], ask, workers)
            ok = (i >= 0) & ~excluded[np.maximum(i, 0)]
            enough = (ok.sum(axis=1) >= k) | (ask >= tree.n)
            for row in np.flatnonzero(enough):
                take = np.flatnonzero(ok[row])[:k]
                out_d[pending[row], :len(take)] = d[row, take]
                out_r[pending[row], :len(take)] = self.rows[i[row, take]]
            pending = pending[~enough]
            ask = min(tree.n, ask * 4)
        return out_d, out_r

    def _query_fast(self, queries: np.ndarray, k: int, motions: frozenset[int],
                    subjects: frozenset[int]) -> tuple[np.ndarray, np.ndarray]:
        import faiss

        if len(self.points) == 0:
            return _empty(len(queries), k)
        excluding = bool(motions or subjects)
        params = faiss.SearchParametersHNSW() if excluding else self._params
        params.efSearch = max(self.ef_search, k)
        if excluding:
            excluded = np.isin(self.motions, list(motions)) | np.isin(self.subjects,
                                                                       list(subjects))
            bitmap = np.packbits(~excluded, bitorder="little")
            selector = faiss.IDSelectorBitmap(len(excluded), faiss.swig_ptr(bitmap))
            params.sel = selector
        d2, i = self._hnsw.search(queries, k, params=params)
        missing = i < 0
        if not missing.any():
            return np.sqrt(np.maximum(d2, 0.0)).astype(np.float32), self.rows[i]
        rows = np.where(missing, -1, self.rows[np.maximum(i, 0)])
        distances = np.where(missing, np.inf, np.sqrt(np.maximum(d2, 0.0)))
        return distances.astype(np.float32), rows.astype(np.int64)


def _empty(n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    return (np.full((n, k), np.inf, dtype=np.float32), np.full((n, k), -1, dtype=np.int64))


def recall(approx_rows: np.ndarray, exact_rows: np.ndarray) -> float:
    """Mean fraction of the exact neighbours (rows ``(N, k)``, -1 missing) found by the
    approximate answer."""
    hits = total = 0
    for a, e in zip(approx_rows, exact_rows, strict=True):
        e = e[e >= 0]
        hits += np.isin(e, a).sum()
        total += len(e)
    return float(hits / total) if total else 1.0


def tune_ef_search(index: FeatureIndex, exact: FeatureIndex, queries: np.ndarray, k: int, *,
                   target: float = 0.95, choices: Sequence[int] = (16, 32, 64, 128, 256, 512,
                                                                    1024)) -> tuple[int, float]:
    """The smallest ``ef_search`` of ``choices`` whose recall@k against ``exact`` on
    ``queries (N, D)`` reaches ``target`` (else the largest), and that recall."""
    _, truth = exact.query(queries, k, workers=-1)
    measured = 0.0
    for ef in choices:
        index.ef_search = ef
        _, rows = index.query(queries, k)
        measured = recall(rows, truth)
        if measured >= target:
            return ef, measured
    return index.ef_search, measured
