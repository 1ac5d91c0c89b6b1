"""``torquematch bench knn --db DB [--frames N] [--sizes]``: kNN speed per feature set, k
and mode, beside brute force on the same data and the paper's Tables 1 and 2.

The database is grown to N frames by augmenting its motions (mirrored left/right,
time-warped by 0.8-1.25, with noise of 1% of each dimension's spread) **for timing only**:
the augmented database is written as a real database in a temporary folder and served by
the same code as production (`IndexCore`, and the index server process for the service
figure). The performers of ``--holdout`` (default: every tenth subject) are left out of it
and their frames are the queries (``unseen``), the real use; queries made by perturbing
augmented rows (``perturbed``) are reported beside them, labelled, because they answer much
faster and flatter any index. Per set, k in (16, 64) and mode (``exact`` and ``fast``, each
set on the structure `core.structure_for` gives it; an inverted file's ``probes`` tuned on
separate unseen queries to recall@k >= 0.97 against exact): the index build time,
single-query latency (mean, p50, p99 ms, one thread), batched throughput (all cores, the
median of five runs of the batch), brute force (faiss flat, the same queries, same run),
exactness against a float64 brute force (exact mode) or recall@k against exact (fast
mode), the paper's figure, and whether the issue's targets are met. The service figure is
the round trip of single 16NN T30 queries through an index server process
(`protocol.index_client.IndexClient`). Prints one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from nodes.index_server.core import IndexCore, structure_for
from nodes.index_server.index import FeatureIndex, recall, tune_probes
from nodes.index_server.ivf import DEFAULT_PROBES
from protocol.database import (
    SCALINGS,
    Database,
    DatabaseError,
    Motion,
    open_database,
    write_database,
)
from protocol.messages import END_EFFECTORS, FEATURE_SETS, SEMANTIC_JOINTS
from tools.arguments import positive_int

PAPER_SIZES = {"CMU": 964_231, "HDM05": 746_046, "MIDAS": 148_538}
PAPER_MS = {  # Tables 1 and 2: average ms per query, by database, k, set
    "CMU": {16: dict(C3=0.13, T5=0.15, T10=0.25, T15=2.12, T30=6.24, P15=2.23, P30=6.36,
                     J15=2.08, J30=6.18),
            64: dict(C3=0.23, T5=0.25, T10=0.49, T15=4.11, T30=23.82, P15=4.13, P30=24.12,
                     J15=4.03, J30=23.56)},
    "HDM05": {16: dict(C3=0.11, T5=0.13, T10=0.22, T15=2.08, T30=6.18, P15=2.18, P30=6.35,
                       J15=2.06, J30=6.15),
              64: dict(C3=0.21, T5=0.25, T10=0.41, T15=3.97, T30=23.32, P15=4.03, P30=24.01,
                       J15=3.89, J30=23.21)},
    "MIDAS": {16: dict(C3=0.08, T5=0.09, T10=0.18, T15=1.33, T30=3.76, P15=1.48, P30=3.78,
                       J15=1.28, J30=3.74),
              64: dict(C3=0.15, T5=0.17, T10=0.34, T15=2.16, T30=16.23, P15=2.32, P30=16.41,
                       J15=2.11, J30=16.14)},
}
KS = (16, 64)
TUNING_TARGET = 0.97
"""recall@k sought on the tuning queries, above the 0.95 asked of the timed ones: a few
hundred tuning queries leave the recall of the others a point or two lower."""
NOTE = ("database augmented (mirrored, time-warped, noisy copies of its motions) to reach "
        "the frame count: for timing only, not for retrieval quality")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--db", type=Path, required=True, help="a database (db build)")
    parser.add_argument("--frames", type=positive_int, default=PAPER_SIZES["CMU"],
                        help="augmented database size (default 964231, the paper's CMU)")
    parser.add_argument("--sizes", action="store_true",
                        help="the paper's three sizes (964231, 746046, 148538)")
    parser.add_argument("--sets", default=",".join(FEATURE_SETS),
                        help="comma-separated feature sets (default all)")
    parser.add_argument("--modes", default="exact,fast", help="exact,fast (default both)")
    parser.add_argument("--holdout", help="comma-separated subjects held out as queries "
                        "(default every tenth subject)")
    parser.add_argument("--queries", type=positive_int, default=1000,
                        help="single queries timed per set, k and mode (default 1000)")
    parser.add_argument("--check", type=positive_int, default=200,
                        help="queries checked against float64 brute force (default 200)")
    parser.add_argument("--tune", type=positive_int, default=500,
                        help="other unseen queries that tune fast mode's probes (default 500)")
    parser.add_argument("--no-service", action="store_true", help="skip the service figure")
    parser.add_argument("--scaling", choices=SCALINGS,
                        help="distance space (default: the database's)")
    parser.add_argument("--cells", type=positive_int,
                        help="inverted-file cells of fast mode (default about 4·sqrt(frames))")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep", type=Path, metavar="DIR",
                        help="write the augmented database under DIR and keep it; a later "
                        "run with the same database, size, holdout, scaling and seed reuses it")


# ------------------------------------------------------------------------ augmentation


def _mirror_permutation() -> np.ndarray:
    """Joint order of ``SEMANTIC_JOINTS`` after swapping left and right."""
    names = list(SEMANTIC_JOINTS)
    swap = {n: ("r" + n[1:] if n[0] == "l" else "l" + n[1:]) for n in names if n[0] in "lr"}
    return np.array([names.index(swap.get(n, n)) for n in names])


_PERM = _mirror_permutation()


def mirror(name: str, x: np.ndarray) -> np.ndarray:
    """Left/right mirror image of feature set ``name`` ``(T, D)``: joints swapped, the
    lateral axis flipped (positions ``y -> -y``; torques and rotation vectors, which are
    pseudovectors, ``(x, z) -> (-x, -z)``)."""
    if name == "C3":
        return x * np.array([1.0, -1.0, 1.0], dtype=x.dtype)
    joints = END_EFFECTORS if FEATURE_SETS[name] in (5, 15) else 10
    perm = _PERM[:joints] if joints == 10 else _PERM[:END_EFFECTORS]
    if name in ("T5", "T10"):
        return x[:, perm]
    triples = x.reshape(len(x), joints, 3)[:, perm]
    sign = (np.array([1.0, -1.0, 1.0]) if name[0] == "P" else np.array([-1.0, 1.0, -1.0]))
    return (triples * sign.astype(x.dtype)).reshape(len(x), -1)


def time_warp(x: np.ndarray, speed: float) -> np.ndarray:
    """``x (T, D)`` resampled at ``speed`` times the pace (linear interpolation)."""
    if len(x) < 2:
        return x.copy()
    t = np.arange(0.0, len(x) - 1 + 1e-9, speed)
    base = np.arange(len(x))
    return np.stack([np.interp(t, base, x[:, d]) for d in range(x.shape[1])],
                    axis=1).astype(x.dtype)


def augmentation_plan(motions: list[Motion], frames: int, seed: int
                      ) -> list[tuple[int, bool, float, int]]:
    """Variants ``(motion, mirrored, speed, noise seed)`` whose lengths sum to at least
    ``frames``: every motion once as it is, then warped/mirrored copies in turn."""
    rng = np.random.default_rng(seed)
    plan, total, i = [], 0, 0
    while total < frames:
        m = i % len(motions)
        first_round = i < len(motions)
        mirrored = not first_round and bool(rng.integers(2))
        speed = 1.0 if first_round else float(rng.uniform(0.8, 1.25))
        length = len(np.arange(0.0, motions[m].frames - 1 + 1e-9, speed)) if (
            motions[m].frames >= 2) else motions[m].frames
        plan.append((m, mirrored, speed, int(rng.integers(1 << 31))))
        total += length
        i += 1
    return plan


def augmented_parts(db: Database, base: list[int], plan: list[tuple[int, bool, float, int]],
                    lengths: list[int], spread: dict[str, np.ndarray]
                    ) -> Iterator[dict[str, np.ndarray]]:
    for (m, mirrored, speed, noise_seed), length in zip(plan, lengths, strict=True):
        motion = db.motions[base[m]]
        rng = np.random.default_rng(noise_seed)
        part = {}
        for name in FEATURE_SETS:
            x = np.asarray(db.features[name][motion.first_row:motion.first_row + motion.frames])
            if mirrored:
                x = mirror(name, x)
            if speed != 1.0:
                x = time_warp(x, speed)
            if noise_seed and speed != 1.0:
                x = x + (0.01 * spread[name] * rng.standard_normal(x.shape)).astype(np.float32)
            part[name] = x[:length].astype(np.float32)
        yield part


def build_augmented(db: Database, holdout: set[str], frames: int, folder: Path,
                    seed: int, scaling: str | None = None) -> Database:
    """A database of ``frames`` rows from the motions of subjects not in ``holdout``; one
    already in ``folder`` made from the same inputs is opened instead."""
    recipe = {"source": str(db.path), "source_rows": db.rows, "frames": frames, "seed": seed,
              "holdout": sorted(holdout), "scaling": scaling or db.scaling}
    if (folder / "manifest.json").is_file():
        with contextlib.suppress(DatabaseError):
            found = open_database(folder)
            if found.manifest["build"].get("augmentation_recipe") == recipe:
                return found
    base = [i for i, m in enumerate(db.motions) if m.subject not in holdout and m.frames > 0]
    plan = augmentation_plan([db.motions[i] for i in base], frames, seed)
    lengths = [len(p) for p in _lengths(db, base, plan)]
    lengths[-1] -= sum(lengths) - frames            # the last variant is cut to size
    motions, first = [], 0
    for (m, _, speed, _), length in zip(plan, lengths, strict=True):
        source = db.motions[base[m]]
        motions.append(Motion(name=f"{source.name}~{len(motions)}", file=source.file,
                              subject=source.subject, label=source.label, first_row=first,
                              frames=length, rate_hz=source.rate_hz / speed))
        first += length
    spread = {name: db.scales[name].std for name in FEATURE_SETS}
    manifest = {"build": {**db.manifest["build"], "augmented_from": str(db.path),
                          "augmentation": NOTE, "augmentation_recipe": recipe},
                "scaling": scaling or db.scaling, "software": db.manifest["software"]}
    write_database(folder, motions=motions, parts=augmented_parts(db, base, plan, lengths, spread),
                   manifest=manifest)
    return open_database(folder)


def _lengths(db: Database, base: list[int], plan: list[tuple[int, bool, float, int]]
             ) -> Iterator[np.ndarray]:
    for m, _, speed, _ in plan:
        frames = db.motions[base[m]].frames
        yield np.arange(0.0, frames - 1 + 1e-9, speed) if frames >= 2 else np.zeros(frames)


# --------------------------------------------------------------------------- measuring


def _threads(count: int) -> None:
    import faiss

    faiss.omp_set_num_threads(count)


def single_latency(index: FeatureIndex, queries: np.ndarray, k: int) -> dict[str, float]:
    """Per-query wall time of one `FeatureIndex.query` call each, ms."""
    times = np.empty(len(queries))
    for i in range(len(queries)):
        q = queries[i:i + 1]
        start = time.perf_counter()
        index.query(q, k)
        times[i] = time.perf_counter() - start
    times *= 1e3
    return {"mean_ms": float(times.mean()), "p50_ms": float(np.percentile(times, 50)),
            "p99_ms": float(np.percentile(times, 99))}


BATCH_REPEATS = 5
"""Times each batch is answered; the median is reported. One batch of a few hundred
queries takes milliseconds, as long as the time slice of a process the OS pre-empts on a
shared host, so a single timing measures the host more than the index."""


def batch_throughput(index: FeatureIndex, queries: np.ndarray, k: int) -> dict[str, float]:
    """Wall time of the whole batch in one `FeatureIndex.query` call on all cores, the
    median of `BATCH_REPEATS`."""
    times = np.empty(BATCH_REPEATS)
    for i in range(BATCH_REPEATS):
        start = time.perf_counter()
        index.query(queries, k, workers=-1)
        times[i] = time.perf_counter() - start
    elapsed = float(np.median(times))
    return {"queries_per_s": len(queries) / elapsed, "ms_per_query": 1e3 * elapsed / len(queries),
            "repeats": BATCH_REPEATS}


class BruteForce:
    """faiss flat L2 over the same points: the brute-force speed of this machine."""

    def __init__(self, points: np.ndarray) -> None:
        import faiss

        self.index = faiss.IndexFlatL2(points.shape[1])
        self.index.add(np.ascontiguousarray(points, dtype=np.float32))

    def single(self, queries: np.ndarray, k: int) -> dict[str, float]:
        _threads(1)
        times = np.empty(len(queries))
        for i in range(len(queries)):
            start = time.perf_counter()
            self.index.search(queries[i:i + 1], k)
            times[i] = time.perf_counter() - start
        times *= 1e3
        return {"mean_ms": float(times.mean()), "p50_ms": float(np.percentile(times, 50)),
                "p99_ms": float(np.percentile(times, 99))}

    def batch(self, queries: np.ndarray, k: int) -> dict[str, float]:
        _threads(os.cpu_count() or 1)
        start = time.perf_counter()
        self.index.search(queries, k)
        elapsed = time.perf_counter() - start
        _threads(1)
        return {"queries_per_s": len(queries) / elapsed,
                "ms_per_query": 1e3 * elapsed / len(queries)}


def exact_reference(points: np.ndarray, queries: np.ndarray, k: int
                    ) -> tuple[np.ndarray, np.ndarray]:
    """float64 brute force, chunked over points: distances ``(N, k)`` and point indices."""
    q = np.asarray(queries, dtype=np.float64)
    qq = (q * q).sum(1)
    best_d = np.full((len(q), 0), np.inf)
    best_i = np.zeros((len(q), 0), dtype=np.int64)
    for start in range(0, len(points), 131072):
        p = np.asarray(points[start:start + 131072], dtype=np.float64)
        d2 = qq[:, None] + (p * p).sum(1)[None, :] - 2.0 * q @ p.T
        d = np.concatenate([best_d, d2], axis=1)
        i = np.concatenate([best_i, np.broadcast_to(np.arange(start, start + len(p)),
                                                    d2.shape)], axis=1)
        take = np.argpartition(d, min(k, d.shape[1] - 1), axis=1)[:, :k]
        best_d, best_i = np.take_along_axis(d, take, 1), np.take_along_axis(i, take, 1)
    order = np.argsort(best_d, axis=1)
    return (np.sqrt(np.maximum(np.take_along_axis(best_d, order, 1), 0)),
            np.take_along_axis(best_i, order, 1))


def exactness(index: FeatureIndex, points: np.ndarray, queries: np.ndarray, k: int
              ) -> dict[str, float]:
    """Exact mode against the float64 reference: fraction of rows equal where distances
    are not tied, largest relative distance error."""
    d, rows = index.query(queries, k, workers=-1)
    ref_d, ref_i = exact_reference(points, queries, k + 1)
    ref_rows = index.rows[ref_i]
    gap = np.diff(ref_d, axis=1)
    tied = np.zeros(ref_d.shape, dtype=bool)
    close = gap <= 1e-5 * np.maximum(ref_d[:, 1:], 1e-9)
    tied[:, 1:] |= close
    tied[:, :-1] |= close
    distinct = ~tied[:, :k]
    rel = np.abs(d - ref_d[:, :k]) / np.maximum(ref_d[:, :k], 1e-9)
    return {"rows_equal_untied": float((rows[distinct] == ref_rows[:, :k][distinct]).mean()),
            "untied_fraction": float(distinct.mean()),
            "max_rel_distance_error": float(rel.max())}


def service_round_trip(folder: Path, raw_queries: np.ndarray, mode: str, probes: int,
                       cells: int | None) -> dict[str, Any]:
    """Single 16NN T30 queries through an index server process, ms per round trip."""
    from protocol.index_client import IndexClient, ServiceTimeout
    from tools.launch_engine.testing import free_bus, free_port

    endpoint = f"tcp://127.0.0.1:{free_port()}"
    process = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "run", "index_server", "--param", f"db={folder}",
         "--param", "sets=T30", "--param", f"mode={mode}", "--param", f"probes={probes}",
         "--param", f"cells={cells or 0}", "--param", f"endpoint={endpoint}",
         "--bus", free_bus()],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        start_new_session=True)
    try:
        with IndexClient([endpoint], timeout_s=2.0) as client:
            end = time.monotonic() + 900
            while True:
                try:
                    client.knn("T30", raw_queries[:1], 16, timeout_s=1.0)
                    break
                except ServiceTimeout:
                    if process.poll() is not None or time.monotonic() > end:
                        raise RuntimeError("index server did not start: "
                                           + process.stderr.read().decode()[-2000:]) from None
            times = np.empty(len(raw_queries))
            for i in range(len(raw_queries)):
                start = time.perf_counter()
                client.knn("T30", raw_queries[i:i + 1], 16)
                times[i] = time.perf_counter() - start
    finally:
        process.terminate()
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(10)
    times *= 1e3
    return {"set": "T30", "k": 16, "mode": mode, "probes": probes,
            "queries": len(raw_queries), "p50_ms": float(np.percentile(times, 50)),
            "p99_ms": float(np.percentile(times, 99)), "mean_ms": float(times.mean()),
            "target_p50_ms": 1.0}


# ------------------------------------------------------------------------------- run


def run_size(db: Database, holdout: set[str], frames: int, args: argparse.Namespace,
             folder: Path) -> dict[str, Any]:
    sets = [s.strip() for s in args.sets.split(",") if s.strip()]
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    rng = np.random.default_rng(args.seed)
    started = time.perf_counter()
    aug = build_augmented(db, holdout, frames, folder, args.seed, args.scaling)
    build_s = time.perf_counter() - started
    unseen_rows = np.flatnonzero(np.isin(np.array([m.subject for m in db.motions]),
                                         sorted(holdout))[db.row_motion])
    if len(unseen_rows) == 0:
        raise ValueError(f"the held-out subjects {sorted(holdout)} have no frames")
    wanted = args.queries + args.tune
    picks = rng.choice(unseen_rows, size=min(len(unseen_rows), wanted),
                       replace=len(unseen_rows) < wanted)
    timing_rows, tuning_rows = picks[:args.queries], picks[args.queries:]
    perturbed_rows = rng.integers(0, aug.rows, args.queries)
    paper = min(PAPER_SIZES, key=lambda n: abs(PAPER_SIZES[n] - frames))
    results: list[dict[str, Any]] = []
    probes_for: dict[tuple[str, int], int] = {}
    for name in sets:
        exact_core = IndexCore(aug, mode="exact")
        points = exact_core.points(name)
        exact, exact_build_s = _timed_build(exact_core, name)
        unseen = exact_core.scale(name, np.asarray(db.features[name])[timing_rows])
        tuning = exact_core.scale(name, np.asarray(db.features[name])[tuning_rows])
        noise = 0.01 * points.std(axis=0)
        perturbed = (points[perturbed_rows] + noise * rng.standard_normal(
            (len(perturbed_rows), points.shape[1]))).astype(np.float32)
        brute = BruteForce(points)
        fast, fast_build_s = (_timed_build(IndexCore(aug, mode="fast", cells=args.cells), name)
                              if "fast" in modes else (None, 0.0))
        for k in KS:
            probes, tuned_recall = (tune_probes(fast, exact, tuning, k, target=TUNING_TARGET)
                                    if fast is not None else (0, 0.0))
            probes_for[(name, k)] = probes
            for kind, queries in (("unseen", unseen), ("perturbed", perturbed)):
                brute_single = brute.single(queries[:min(200, len(queries))], k)
                brute_batch = brute.batch(queries, k)
                for mode in modes:
                    index = exact if mode == "exact" else fast
                    assert index is not None
                    _threads(1)
                    row: dict[str, Any] = {
                        "set": name, "k": k, "mode": mode, "queries": kind,
                        "structure": structure_for(mode, name),
                        "build_s": exact_build_s if mode == "exact" else fast_build_s,
                        "single": single_latency(index, queries, k),
                        "batch": batch_throughput(index, queries, k),
                        "brute_force_single": brute_single, "brute_force_batch": brute_batch,
                        "paper_ms": PAPER_MS[paper][k][name], "paper_db": paper,
                    }
                    if mode == "exact":
                        row["exactness"] = exactness(exact, points, queries[:args.check], k)
                    else:
                        _, truth = exact.query(queries, k, workers=-1)
                        _, got = index.query(queries, k, workers=-1)
                        row["recall"] = recall(got, truth)
                        row["probes"] = probes
                        row["tuning_recall"] = tuned_recall
                    row["speedup_single_vs_paper"] = row["paper_ms"] / row["single"]["mean_ms"]
                    row["speedup_batch_vs_paper"] = row["paper_ms"] / row["batch"]["ms_per_query"]
                    results.append(row)
                    print(f"bench knn: {frames} {name} k={k} {mode} {kind}: "
                          f"{row['single']['mean_ms']:.3f} ms (paper {row['paper_ms']})",
                          file=sys.stderr)
        del brute, fast, exact_core, exact
    out: dict[str, Any] = {"frames": aug.rows, "paper_db": paper, "augment_s": build_s,
                           "results": results}
    if not args.no_service and "T30" in sets:
        raw = np.asarray(db.features["T30"])[timing_rows[:min(1000, len(timing_rows))]]
        out["service"] = [service_round_trip(folder, raw, "exact", DEFAULT_PROBES, None)]
        if "fast" in modes:
            out["service"].append(service_round_trip(folder, raw, "fast",
                                                     probes_for[("T30", 16)], args.cells))
    out["summary"] = _summary(results, out.get("service", []))
    return out


def _timed_build(core: IndexCore, name: str) -> tuple[FeatureIndex, float]:
    """The index of set ``name`` built now (all cores), and the seconds it took."""
    _threads(os.cpu_count() or 1)
    started = time.perf_counter()
    index = core.index(name)
    elapsed = time.perf_counter() - started
    _threads(1)
    return index, elapsed


SINGLE_TARGET = {3: 3.0, 5: 3.0, 10: 3.0, 15: 10.0, 30: 10.0}
"""Issue 10: single queries at least this much faster than the paper, by dimension."""
TARGETS = {"single_speedup_geomean": 30.0, "batch_speedup_min": 10.0, "recall_min": 0.95,
           "p99_over_paper_mean_max": 1.0, "service_p50_ms": 1.0}


def _summary(results: list[dict[str, Any]], service: list[dict[str, Any]]) -> dict[str, Any]:
    """Per mode, over the unseen-performer rows: geometric mean of the speed-ups against the
    paper, the smallest of them, the worst recall, and issue 10's targets (fast mode)."""
    summary: dict[str, Any] = {}
    for mode in ("exact", "fast"):
        rows = [r for r in results if r["mode"] == mode and r["queries"] == "unseen"]
        if not rows:
            continue
        single = [r["speedup_single_vs_paper"] for r in rows]
        batch = [r["speedup_batch_vs_paper"] for r in rows]
        entry: dict[str, Any] = {
            "single_speedup_geomean": math.exp(np.mean(np.log(single))),
            "single_speedup_min": min(single),
            "batch_speedup_min": min(batch),
            "p99_over_paper_mean_max": max(r["single"]["p99_ms"] / r["paper_ms"] for r in rows),
        }
        if mode == "fast":
            entry["recall_min"] = min(r["recall"] for r in rows)
            missed = [f"{r['set']} {r['k']}NN single {r['speedup_single_vs_paper']:.1f}x"
                      for r in rows if r["speedup_single_vs_paper"]
                      < SINGLE_TARGET[FEATURE_SETS[r["set"]]]]
            missed += [f"{r['set']} {r['k']}NN batched {r['speedup_batch_vs_paper']:.1f}x"
                       for r in rows if r["speedup_batch_vs_paper"] < TARGETS["batch_speedup_min"]]
            missed += [f"{r['set']} {r['k']}NN recall {r['recall']:.3f}" for r in rows
                       if r["recall"] < TARGETS["recall_min"]]
            missed += [f"{r['set']} {r['k']}NN p99 {r['single']['p99_ms']:.3f} ms" for r in rows
                       if r["single"]["p99_ms"] > r["paper_ms"]]
            if len(rows) == 2 * len(FEATURE_SETS) and (
                    entry["single_speedup_geomean"] < TARGETS["single_speedup_geomean"]):
                missed.append(f"geometric mean {entry['single_speedup_geomean']:.1f}x")
            missed += [f"service p50 {s['p50_ms']:.3f} ms" for s in service
                       if s["mode"] == "fast" and s["p50_ms"] > TARGETS["service_p50_ms"]]
            entry["targets"] = TARGETS
            entry["targets_missed"] = missed
        else:
            entry["rows_equal_untied_min"] = min(r["exactness"]["rows_equal_untied"]
                                                 for r in rows)
        summary[mode] = entry
    return summary


def main(args: argparse.Namespace) -> int:
    try:
        db = open_database(args.db)
    except DatabaseError as error:
        print(f"bench knn: --db: {error}", file=sys.stderr)
        return 2
    if args.holdout:
        holdout = {s.strip() for s in args.holdout.split(",") if s.strip()}
        unknown = holdout - set(db.subjects)
        if unknown:
            print(f"bench knn: unknown subject(s) {', '.join(sorted(unknown))}",
                  file=sys.stderr)
            return 2
    else:
        holdout = set(db.subjects[::10])
    sizes = sorted(PAPER_SIZES.values(), reverse=True) if args.sizes else [args.frames]
    report: dict[str, Any] = {
        "note": NOTE, "cells": args.cells, "db": str(args.db),
        "db_frames": db.rows,
        "scaling": args.scaling or db.scaling,
        "filter": db.filter, "holdout_subjects": sorted(holdout),
        "queries": {"unseen": "frames of the held-out subjects, not in the database",
                    "perturbed": "augmented database rows plus 1% noise (flatters any index)"},
        "cpu_count": os.cpu_count(), "load_average": list(os.getloadavg()),
        "command": " ".join(sys.argv), "sizes": [],
    }
    keep = args.keep
    for frames in sizes:
        parent = keep if keep is not None else Path(tempfile.mkdtemp(prefix="bench-knn-"))
        parent.mkdir(parents=True, exist_ok=True)
        try:
            report["sizes"].append(run_size(db, holdout, frames, args, parent / f"aug-{frames}"))
        finally:
            if keep is None:
                shutil.rmtree(parent, ignore_errors=True)
    json.dump(report, sys.stdout, indent=1)
    print()
    return 0
