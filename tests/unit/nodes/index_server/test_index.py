"""Exact mode against the brute-force reference, fast mode's recall, exclusions, shards."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.index_server.batches import CHUNK
from nodes.index_server.core import IndexCore, Shard
from nodes.index_server.index import FeatureIndex, brute_force, recall, tune_probes
from protocol.database import Database, DatabaseError, open_database
from protocol.index_client import merge
from protocol.messages import FEATURE_SETS, KnnRequest
from tests.unit.nodes.index_server.conftest import assert_same_answer, write_synthetic

QUERIES = 1000


def queries_for(db: Database, name: str, seed: int) -> np.ndarray:
    """Raw queries: half perturbed database frames, half frames blended between motions."""
    rng = np.random.default_rng(seed)
    x = np.asarray(db.features[name], dtype=np.float64)
    a = x[rng.integers(0, len(x), QUERIES)]
    b = x[rng.integers(0, len(x), QUERIES)]
    near = a + 0.02 * x.std(axis=0) * rng.normal(size=a.shape)
    blend = 0.5 * (a + b)
    return np.where(np.arange(QUERIES)[:, None] % 2 == 0, near, blend).astype(np.float32)


def reference(core: IndexCore, name: str, raw: np.ndarray, k: int, *,
              motions: tuple[int, ...] = (), subjects: tuple[str, ...] = ()
              ) -> tuple[np.ndarray, np.ndarray]:
    """Brute force over the whole database (all shards) with the same exclusions, ``k + 1``
    neighbours."""
    db = core.db
    points = core.scale(name, np.asarray(db.features[name]))
    row_motion = db.row_motion
    keep = ~np.isin(row_motion, motions)
    keep &= ~np.isin(np.array(db.subjects)[db.motion_subject[row_motion]], subjects)
    return brute_force(points, np.arange(db.rows), core.scale(name, raw), k + 1,
                       keep=keep)


def request(name: str, raw: np.ndarray, k: int, *, motions: tuple[int, ...] = (),
            subjects: tuple[str, ...] = ()) -> KnnRequest:
    return KnnRequest(request_id=1, feature_set=name, k=k, queries=raw, deadline_ns=0,
                      exclude_motions=np.array(motions, dtype=np.int32),
                      exclude_subjects=subjects)


@pytest.mark.parametrize("name", list(FEATURE_SETS))
def test_exact_equals_brute_force_one_index_and_two_shards(synthetic_db: Database,
                                                            name: str) -> None:
    one = IndexCore(synthetic_db, mode="exact")
    shards = [IndexCore(synthetic_db, shard=Shard(i, 2), mode="exact") for i in range(2)]
    raw = queries_for(synthetic_db, name, seed=len(name) * 31 + FEATURE_SETS[name])
    own_motion = int(synthetic_db.row_motion[17])
    for motions, subjects in (((), ()), ((own_motion, 5), ()), ((), ("s1",)),
                              ((2,), ("s0", "s3"))):
        widest = reference(one, name, raw, 64, motions=motions, subjects=subjects)
        for k in (16, 64):
            want = widest[0][:, :k + 1], widest[1][:, :k + 1]
            msg = request(name, raw, k, motions=motions, subjects=subjects)
            reply = one.knn(msg)
            assert_same_answer((reply.distances, reply.rows), want)
            parts = [s.knn(msg) for s in shards]
            assert_same_answer(merge([(p.distances, p.rows) for p in parts], k), want)


def test_exclusions_leave_out_what_they_name(synthetic_db: Database) -> None:
    core = IndexCore(synthetic_db)
    raw = np.asarray(synthetic_db.features["T30"][:200])   # frames of motion 0 (subject s0)
    reply = core.knn(request("T30", raw, 16, subjects=("s0",)))
    motions, _ = synthetic_db.locate(reply.rows)
    assert not np.isin(motions, [m for m in range(23) if m % 4 == 0]).any()
    reply = core.knn(request("T30", raw, 16, motions=(0,)))
    motions, _ = synthetic_db.locate(reply.rows)
    assert (motions != 0).all()
    plain = core.knn(request("T30", raw[:40], 1))
    assert np.array_equal(plain.rows[:, 0], np.arange(40))     # a database frame finds itself
    assert np.all(plain.distances[:, 0] == 0)


def test_fewer_points_than_k_pads_with_inf_and_minus_one(synthetic_db: Database) -> None:
    points = np.asarray(synthetic_db.features["C3"][:5])
    index = FeatureIndex(points, np.arange(100, 105), np.zeros(5, np.int32),
                         np.zeros(5, np.int32))
    d, r = index.query(points[:2], 8)
    assert np.all(np.isfinite(d[:, :5])) and np.all(np.isinf(d[:, 5:]))
    assert set(r[0, :5]) == set(range(100, 105)) and np.all(r[:, 5:] == -1)
    d, r = index.query(points[:2], 3, exclude_subjects=[0])
    assert np.all(np.isinf(d)) and np.all(r == -1)


@pytest.mark.parametrize("bad, message", [
    (np.zeros((3, 29), np.float32), r"\(N, 30\)"),
    (np.full((2, 30), np.nan, np.float32), "NaN"),
])
def test_bad_queries_are_value_errors_naming_the_problem(synthetic_db: Database,
                                                         bad: np.ndarray, message: str) -> None:
    core = IndexCore(synthetic_db)
    with pytest.raises(ValueError, match=message):
        core.knn(request("T30", bad, 16))


@pytest.mark.parametrize("mode", ["exact", "fast"])
def test_a_non_finite_database_row_is_refused_naming_file_and_row(tmp_path, mode: str) -> None:
    db = write_synthetic(tmp_path / "db", [50, 60])
    matrix = np.load(db.path / "T30.npy", mmap_mode="r+")
    matrix[57, 3] = np.inf                            # a damaged row; the scales stay finite
    matrix.flush()
    core = IndexCore(open_database(db.path), mode=mode)
    with pytest.raises(DatabaseError, match=rf"{db.path}/T30\.npy: row 57 \(motion m001\) "
                                            r"holds a non-finite value"):
        core.index("T30")
    assert core.index("T10").dim == 10


def test_bad_requests_name_the_field(synthetic_db: Database) -> None:
    core = IndexCore(synthetic_db)
    raw = np.zeros((1, 30), np.float32)
    with pytest.raises(ValueError, match="exclude_subjects: unknown subject 'nobody'"):
        core.knn(request("T30", raw, 4, subjects=("nobody",)))
    with pytest.raises(ValueError, match="exclude_motions"):
        core.knn(request("T30", raw, 4, motions=(99,)))
    with pytest.raises(ValueError, match=r"`k` must be in \[1, 4096\]"):
        core.knn(request("T30", raw, 5000))
    with pytest.raises(ValueError, match="causal filter, the database was built zero-phase"):
        core.knn(KnnRequest(request_id=1, feature_set="T30", k=4, queries=raw, deadline_ns=0,
                            filter="causal"))


def test_fast_mode_reaches_the_recall_target_and_honours_exclusions(
        synthetic_db: Database) -> None:
    exact = IndexCore(synthetic_db, mode="exact")
    fast = IndexCore(synthetic_db, mode="fast")
    raw = queries_for(synthetic_db, "T30", seed=3)
    scaled = exact.scale("T30", raw)
    probes, measured = tune_probes(fast.index("T30"), exact.index("T30"), scaled, 16)
    assert measured >= 0.95, (probes, measured)
    assert probes < fast.index("T30")._search.cells     # not an exhaustive scan
    _, truth = exact.index("T30").query(scaled, 16)
    _, rows = fast.index("T30").query(scaled, 16)
    assert recall(rows, truth) == pytest.approx(measured)
    reply = fast.knn(request("T30", raw, 16, subjects=("s2",), motions=(0,)))
    motions, _ = synthetic_db.locate(reply.rows)
    assert not np.isin(motions, [0, *range(2, 23, 4)]).any()


def test_recall_counts_found_exact_neighbours() -> None:
    exact = np.array([[1, 2, 3, 4], [5, 6, -1, -1]])
    assert recall(np.array([[4, 3, 9, 8], [6, 5, -1, -1]]), exact) == pytest.approx(4 / 6)


def test_shard_parse() -> None:
    assert Shard.parse("1/3") == Shard(1, 3) and Shard(1, 3).holds(4)
    for bad in ("3/3", "a/2", "1"):
        with pytest.raises(ValueError, match="shard"):
            Shard.parse(bad)


def test_built_indexes_stay_within_the_memory_limit(synthetic_db: Database) -> None:
    one = IndexCore(synthetic_db).index("T30").nbytes     # the 30-D sets are all this size
    core = IndexCore(synthetic_db, max_index_bytes=int(2.5 * one))
    first = core.index("T30")
    core.index("P30")
    assert core.built == ("T30", "P30") and core.index("T30") is first   # kept, not rebuilt
    core.index("J30")                       # three do not fit: the least recently used goes
    assert core.built == ("T30", "J30") and core.index_bytes <= core.max_index_bytes
    core.index("C3")                        # a small one fits beside them
    assert core.built == ("T30", "J30", "C3")
    core.index("P30")
    assert core.built == ("J30", "C3", "P30")
    assert core.index("T30") is not first and core.built == ("C3", "P30", "T30")   # rebuilt
    with pytest.raises(ValueError, match=r"T30 index needs \d+ bytes, more than the limit"):
        IndexCore(synthetic_db, max_index_bytes=one // 2).index("T30")
    with pytest.raises(ValueError, match="max_index_bytes"):
        IndexCore(synthetic_db, max_index_bytes=0)


def test_fast_mode_is_exact_where_it_uses_a_kd_tree(synthetic_db: Database) -> None:
    exact, fast = IndexCore(synthetic_db, mode="exact"), IndexCore(synthetic_db, mode="fast")
    for name in ("C3", "T5"):
        raw = queries_for(synthetic_db, name, seed=5)
        assert fast.index(name).structure == "kdtree" and not fast.index(name).approximate
        want = reference(exact, name, raw, 16, subjects=("s1",))
        reply = fast.knn(request(name, raw, 16, subjects=("s1",)))
        assert_same_answer((reply.distances, reply.rows), want)


def test_build_all_answers_a_query_on_each_index_before_the_first_request(
        synthetic_db: Database, monkeypatch: pytest.MonkeyPatch) -> None:
    from nodes.index_server.index import FeatureIndex

    asked: list[tuple[int, bool, int]] = []
    query = FeatureIndex.query

    def counting(self, queries, k, **options):  # type: ignore[no-untyped-def]
        asked.append((self.dim, bool(options.get("exclude_subjects")), len(queries)))
        return query(self, queries, k, **options)

    monkeypatch.setattr(FeatureIndex, "query", counting)
    core = IndexCore(synthetic_db, mode="fast")
    core.build_all(("C3", "T30"))
    batch = 2 * CHUNK                                 # the multi-threaded kernel's smallest
    assert sorted(asked) == [(3, False, 1), (3, False, batch), (3, True, 1),
                             (30, False, 1), (30, False, batch), (30, True, 1)]
    asked.clear()
    IndexCore(synthetic_db, mode="fast", workers=1).build_all(("C3",))
    assert sorted(asked) == [(3, False, 1), (3, True, 1)]
