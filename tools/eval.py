"""``torquematch eval --db DB --out REPORT``: retrieval quality of the method (kNN
candidates, subsequence DTW, S with and without CCA) and of plain whole-clip DTW, for each
feature specification, written as ``metrics.json`` and PNG figures.

Queries are the database's own clips (or the clips of ``--queries CSV``, in the layout of
``labels.csv``). Protocol ``loso``: a query never matches its own performer, and only
classes with at least two performers are queried; ``holdout``: only the query's own motion
is left out. A query's *gallery* is every database motion it may match; average precision
counts the gallery motions of its class that the ranking never reaches as misses.
``--nested-weights`` chooses a combination's weight by nested leave-one-subject-out
(`tools.eval_nested`).
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nodes.motion_matcher.featureset import FeatureSpec, parse_feature_spec
from nodes.motion_matcher.whole import whole_dtw
from protocol.database import Database, DatabaseError, open_database
from protocol.messages import FEATURE_SETS
from tools.arguments import non_negative_float, positive_float, positive_int
from tools.eval_figures import class_distance_figure, confusion_figure, save
from tools.query import (
    QueryOptions,
    Retrieval,
    add_retrieval_arguments,
    clip_raw_features,
    options_from,
    own_motion,
)

logger = logging.getLogger(__name__)

PROTOCOLS = ("loso", "holdout")
METHODS = ("cca", "none", "dtw", "knn-dtw")
"""``cca``/``none``: the method with S with or without CCA; ``dtw``: plain whole-clip DTW
over the whole gallery; ``knn-dtw``: the method's candidates ranked by plain whole-clip DTW
(which of the method's stages costs what)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Query:
    """One query clip: its features' source and what it may match."""

    name: str
    label: str
    subject: str
    source: str                    # first folder of the clip's path (the data source)
    motion: int | None             # its database motion, when it is one
    raw: dict[str, np.ndarray] | None   # raw feature sets of a clip outside the database
    exclude_subjects: tuple[str, ...]


@dataclass(frozen=True, slots=True, kw_only=True)
class Result:
    """One query's ranking: gallery motions scored, best first, with their distances."""

    label: str
    source: str
    ranked: tuple[int, ...]         # motion indices
    distances: tuple[float, ...]
    relevant: int                   # gallery motions of the query's class


def average_precision(labels: Sequence[str], label: str, relevant: int) -> float:
    """AP of a ranking whose motions carry ``labels``, best first, for class ``label`` with
    ``relevant`` motions of that class in the gallery (unranked ones count as misses)."""
    if relevant <= 0:
        raise ValueError(f"`relevant` must be >= 1, got {relevant}")
    hits, total = 0, 0.0
    for place, found in enumerate(labels, start=1):
        if found == label:
            hits += 1
            total += hits / place
    return total / relevant


def _scores(results: Sequence[Result], labels: Sequence[str]) -> dict[str, float | int]:
    top1 = [bool(r.ranked) and labels[r.ranked[0]] == r.label for r in results]
    top5 = [any(labels[m] == r.label for m in r.ranked[:5]) for r in results]
    aps = [average_precision([labels[m] for m in r.ranked], r.label, r.relevant)
           for r in results]
    return {"queries": len(results), "top1": float(np.mean(top1)), "top5": float(np.mean(top5)),
            "map": float(np.mean(aps))}


def summarise(results: Sequence[Result], labels: Sequence[str]) -> dict[str, object]:
    """Top-1, top-5 and mAP overall, per class and per source; ``labels`` of every motion."""
    by_class = sorted({r.label for r in results})
    by_source = sorted({r.source for r in results})
    return {**_scores(results, labels),
            "per_class": {c: _scores([r for r in results if r.label == c], labels)
                          for c in by_class},
            "per_source": {s: _scores([r for r in results if r.source == s], labels)
                           for s in by_source}}


def class_distances(results: Sequence[Result], labels: Sequence[str],
                    classes: Sequence[str]) -> np.ndarray:
    """``(C, C)`` mean distance from the queries of each class to the scored motions of
    each class, NaN where none was scored."""
    index = {c: i for i, c in enumerate(classes)}
    sums = np.zeros((len(classes), len(classes)))
    counts = np.zeros_like(sums)
    for r in results:
        row = index[r.label]
        for motion, distance in zip(r.ranked, r.distances, strict=True):
            column = index.get(labels[motion])
            if column is not None:
                sums[row, column] += distance
                counts[row, column] += 1
    with np.errstate(invalid="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


def confusion(results: Sequence[Result], labels: Sequence[str],
              classes: Sequence[str]) -> np.ndarray:
    """``(C, C)`` share of each true class's queries whose top-1 motion is of each class."""
    index = {c: i for i, c in enumerate(classes)}
    matrix = np.zeros((len(classes), len(classes)))
    totals = np.zeros(len(classes))
    for r in results:
        totals[index[r.label]] += 1
        if r.ranked and labels[r.ranked[0]] in index:
            matrix[index[r.label], index[labels[r.ranked[0]]]] += 1
    return matrix / np.maximum(totals, 1)[:, None]


def gallery(db: Database, query: Query) -> np.ndarray:
    """Motions ``query`` may match, ``(G,)`` int."""
    keep = np.ones(len(db.motions), dtype=bool)
    for subject in query.exclude_subjects:
        keep &= np.array([m.subject != subject for m in db.motions])
    if query.motion is not None:
        keep[query.motion] = False
    return np.flatnonzero(keep)


def database_queries(db: Database, protocol: str) -> list[Query]:
    """The database's clips as queries: under ``loso`` those of classes with two or more
    performers, excluding their own performer; under ``holdout`` every labelled clip."""
    performers: dict[str, set[str]] = {}
    for m in db.motions:
        performers.setdefault(m.label, set()).add(m.subject)
    queries = []
    for index, m in enumerate(db.motions):
        if not m.label or (protocol == "loso" and len(performers[m.label]) < 2):
            continue
        queries.append(Query(name=m.name, label=m.label, subject=m.subject,
                             source=m.file.split("/")[0], motion=index, raw=None,
                             exclude_subjects=(m.subject,) if protocol == "loso" else ()))
    return queries


def csv_queries(db: Database, path: Path, protocol: str) -> list[Query]:
    """The labelled clips of a CSV (``labels.csv`` layout, files relative to its folder),
    features computed with the database's parameters (slow: one estimator run a clip)."""
    from tqdm import tqdm

    from tools.db import read_labels

    rows = read_labels(path)
    known = {m.label for m in db.motions}
    queries = []
    for file, row in tqdm(sorted(rows.items()), unit="clip", desc="query features",
                          file=sys.stderr, dynamic_ncols=True):
        if not row["class"] or row["class"] not in known:
            continue
        clip = path.parent / file
        subject = row["subject"]
        queries.append(Query(
            name=row.get("clip_id") or Path(file).stem, label=row["class"], subject=subject,
            source=file.split("/")[0], motion=own_motion(clip, db),
            raw=clip_raw_features(clip, db),
            exclude_subjects=(subject,) if protocol == "loso" and subject in db.subjects
            else ()))
    return queries


def run_spec(db: Database, spec: FeatureSpec, queries: Sequence[Query], options: QueryOptions,
             methods: Sequence[str], *, velocity_weight: float = 1.0
             ) -> Iterator[tuple[str, Result]]:
    """``(method, result)`` for every query and method, query by query."""
    retrieval = Retrieval(db, spec)
    labels = [m.label for m in db.motions]
    ordered = sorted(queries, key=lambda q: q.exclude_subjects)  # one kd-tree per subject
    pairs: dict[tuple[int, int], float] = {}   # whole-clip DTW is symmetric: each pair once

    def plain(query: Query, X: np.ndarray, motion: int) -> float:
        if query.motion is None:
            return whole_dtw(X, retrieval.motion_features(motion))
        key = (min(query.motion, motion), max(query.motion, motion))
        if key not in pairs:
            pairs[key] = whole_dtw(X, retrieval.motion_features(motion))
        return pairs[key]

    for query in ordered:
        X = (retrieval.motion_features(query.motion) if query.raw is None
             else retrieval.scale(query.raw))
        allowed = gallery(db, query)
        relevant = int(sum(labels[g] == query.label for g in allowed))
        if relevant == 0:
            continue
        spatial = [m for m in methods if m in ("cca", "none")]
        if spatial:
            aligned = retrieval.align(
                X, options, exclude_subjects=query.exclude_subjects,
                exclude_motions=[] if query.motion is None else [query.motion])
            for method in spatial:
                ranked = retrieval.rank(X, aligned, spatial=method,  # type: ignore[arg-type]
                                        velocity_weight=velocity_weight)
                yield method, Result(label=query.label, source=query.source,
                                     ranked=tuple(r.motion for r in ranked),
                                     distances=tuple(r.distance for r in ranked),
                                     relevant=relevant)
        pools = {}
        if "dtw" in methods:
            pools["dtw"] = allowed
        if "knn-dtw" in methods:
            found = retrieval.candidates(
                X, options, exclude_subjects=query.exclude_subjects,
                exclude_motions=[] if query.motion is None else [query.motion])
            pools["knn-dtw"] = np.array([c.motion for c in found], dtype=np.int64)
        for method, pool in pools.items():
            distances = np.array([plain(query, X, int(g)) for g in pool])
            yield method, plain_result(query, pool, distances, relevant)


def plain_result(query: Query, pool: np.ndarray, distances: np.ndarray, relevant: int
                 ) -> Result:
    """``query``'s `Result` for motions ``pool (G,)`` at plain-DTW ``distances (G,)``:
    nearest first, ties by motion index."""
    best = np.lexsort((pool, distances))
    return Result(label=query.label, source=query.source,
                  ranked=tuple(int(g) for g in pool[best]),
                  distances=tuple(float(d) for d in distances[best]), relevant=relevant)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.]+", "_", text).strip("_")


def _figures(out: Path, key: str, method: str, protocol: str, found: Sequence[Result],
             labels: Sequence[str], classes: Sequence[str]) -> None:
    """Write the class-distance and confusion PNGs of one set's results for ``method``."""
    name = f"{_slug(key)}_{method}"
    what = {"cca": "method, CCA", "none": "method, no CCA", "dtw": "plain whole-clip DTW",
            "knn-dtw": "kNN candidates, plain DTW"}[method]
    title = f"{key} · {what} · {protocol}"
    top1 = _scores(found, labels)["top1"]
    counts = [sum(r.label == c for r in found) for c in classes]
    save(class_distance_figure(class_distances(found, labels, classes), classes,
                               title=f"class distance: {title}"),
         out / f"distance_{name}.png")
    save(confusion_figure(confusion(found, labels, classes), classes,
                          title=f"top-1 confusion: {title}\ntop-1 {top1:.3f}, "
                                f"{len(found)} queries", counts=counts),
         out / f"confusion_{name}.png")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_retrieval_arguments(parser)
    parser.add_argument("--out", type=Path, required=True, metavar="REPORT",
                        help="report folder (metrics.json and figures)")
    parser.add_argument("--queries", type=Path, metavar="CSV",
                        help="query clips in the labels.csv layout (default: the database's)")
    parser.add_argument("--protocol", choices=PROTOCOLS, default="loso")
    parser.add_argument("--features", nargs="+", metavar="SET",
                        default=list(FEATURE_SETS),
                        help="feature sets or combinations (default: the nine sets)")
    parser.add_argument("--method", nargs="+", choices=METHODS, default=None,
                        help="cca, none (the method with/without CCA), dtw (plain whole-clip "
                             "DTW), knn-dtw (the method's candidates ranked by plain DTW); "
                             "default all four (dtw and knn-dtw with --nested-weights)")
    parser.add_argument("--nested-weights", type=weight_grid, default=None, metavar="W,W,...",
                        help="choose the weight of each combination's first part from this "
                             "grid by leave-one-subject-out over the other subjects, per "
                             "held-out subject (nested LOSO; methods dtw and knn-dtw)")
    parser.add_argument("--no-figures", action="store_true", help="metrics.json only")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--stream", action="store_true",
                        help="replay every query clip through the live graph (streamer, "
                             "estimator, index server, matcher) and compare the matcher's "
                             "top label at the clip's end with the offline query's")
    parser.add_argument("--stream-features", default="T10+P15", metavar="SET",
                        help="--stream: the matcher's feature specification (default T10+P15)")
    parser.add_argument("--stream-speed", type=non_negative_float, default=4.0, metavar="X",
                        help="--stream: replay speed, times real time (default 4)")
    parser.add_argument("--stream-limit", type=positive_int, default=None, metavar="N",
                        help="--stream: at most N clips, spread evenly (default all)")


def weight_grid(text: str) -> tuple[float, ...]:
    """argparse type: comma-separated distinct weights, each a finite number > 0."""
    weights = tuple(positive_float(part) for part in text.split(","))
    if len(set(weights)) != len(weights):
        raise argparse.ArgumentTypeError(f"weights must be distinct, got {text}")
    return weights


def main(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from tools.eval_nested import NESTED_METHODS, nested_summary, nested_weights

    grid = args.nested_weights
    methods = args.method or list(NESTED_METHODS if grid else METHODS)
    try:
        specs = [parse_feature_spec(text, scaling=args.scaling, offline=True)
                 for text in args.features]
        options = options_from(args)
    except ValueError as error:
        logger.error("--features/options: %s", error)
        return 2
    if grid:
        problem = (
            "needs the database's clips as queries (no --queries)" if args.queries is not None
            else "needs --protocol loso" if args.protocol != "loso"
            else f"ranks by plain DTW: --method {' '.join(NESTED_METHODS)}"
            if set(methods) - set(NESTED_METHODS)
            else "needs combinations such as T10+P15 (one set's weight changes no ranking)"
            if any(len(spec.parts) < 2 for spec in specs) else None)
        if problem:
            logger.error("--nested-weights %s", problem)
            return 2
    try:
        db = open_database(args.db)
        for name in {part.name for spec in specs for part in spec.parts}:
            db.check_finite(name)
    except DatabaseError as error:
        logger.error("--db: %s", error)
        return 2
    if args.queries is not None and not args.queries.is_file():
        logger.error("--queries: %s: no such file", args.queries)
        return 2
    try:
        queries = (database_queries(db, args.protocol) if args.queries is None
                   else csv_queries(db, args.queries, args.protocol))
    except (OSError, ValueError) as error:
        logger.error("--queries: %s", error)
        return 2
    if not queries:
        logger.error("no query has a class that the database can match under %s",
                     args.protocol)
        return 2
    if args.stream:
        from tools import eval_stream

        try:
            stream_spec = parse_feature_spec(args.stream_features, scaling=args.scaling)
        except ValueError as error:
            logger.error("--stream-features: %s", error)
            return 2
        try:
            for part in stream_spec.parts:
                db.check_finite(part.name)
        except DatabaseError as error:
            logger.error("--db: %s", error)
            return 2
        return eval_stream.main(args, db, [stream_spec], queries, options)
    args.out.mkdir(parents=True, exist_ok=True)
    labels = [m.label for m in db.motions]
    classes = sorted({q.label for q in queries})
    report: dict[str, object] = {
        "db": str(db.path), "protocol": args.protocol, "queries": len(queries),
        "options": {"k": options.k, "cap": options.cap, "margin": options.margin,
                    "shortlist": options.shortlist, "band": options.band,
                    "alignment": options.alignment, "velocity_weight": args.velocity_weight,
                    "nested_weights": list(grid) if grid else None},
        "sets": {}}
    sets: dict[str, object] = {}
    passes = len(grid) if grid else 1
    bar = tqdm(total=len(specs) * len(queries) * passes, unit="query",
               disable=args.no_progress, file=sys.stderr, dynamic_ncols=True)
    for spec in specs:
        started = time.perf_counter()
        bar.set_description(str(spec))
        key = str(spec)
        if grid:
            run = nested_weights(db, spec, queries, options, methods, grid,
                                 progress=bar.update)
            results = run.results
            key = f"{spec.with_weight(1)} nested {spec.parts[0].name} weight " + "/".join(
                f"{w:g}" for w in grid)
        else:
            results = {m: [] for m in methods}
            for method, result in run_spec(db, spec, queries, options, methods,
                                           velocity_weight=args.velocity_weight):
                results[method].append(result)
                if method == methods[-1]:
                    bar.update(1)
        entry: dict[str, object] = {"seconds": round(time.perf_counter() - started, 1)}
        for method, found in results.items():
            entry[method] = summarise(found, labels)
            if grid:
                entry[method].update(nested_summary(run, method, labels))  # type: ignore[attr-defined]
            if not args.no_figures:
                _figures(args.out, key, method, args.protocol, found, labels, classes)
        sets[key] = entry
        bar.write(f"{key}: " + ", ".join(
            f"{m} top-1 {entry[m]['top1']:.3f}" for m in results  # type: ignore[index]
        ), file=sys.stderr)
        report["sets"] = sets
        (args.out / "metrics.json").write_text(json.dumps(report, indent=1), encoding="utf-8")
    bar.close()
    print(json.dumps({spec: {m: v[m]["top1"] for m in methods}  # type: ignore[index]
                      for spec, v in sets.items()}, indent=1))
    return 0
