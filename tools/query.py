"""``torquematch query CLIP --db DB``: the database motions most similar to a clip.

The clip's features are computed like the database's (rate, filter, body and cut-off from
its manifest); for every query frame the k nearest database poses (exact index) give the
candidate motions, which are ranked by plain whole-clip DTW (``--distance dtw``, the
default, the best measured) or aligned by subsequence DTW and scored by the paper's ``S``
with CCA or without (``--distance s``, ``--spatial``), and printed best first. The query's
own file is left out when it is in the database. `Retrieval` is the engine `tools.eval`
shares.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nodes.index_server.index import FeatureIndex
from nodes.motion_matcher.candidates import Candidate, candidate_motions
from nodes.motion_matcher.dtw import Alignment
from nodes.motion_matcher.featureset import (
    SCALINGS,
    FeatureSpec,
    parse_feature_spec,
    robust_statistics,
    robust_transform,
)
from nodes.motion_matcher.ranking import (
    ALIGNMENTS,
    Ranked,
    Segment,
    align_segments,
    order,
    rank_plain,
    score,
    segment_range,
)
from nodes.motion_matcher.spatial import Spatial
from protocol.database import Database, DatabaseError, open_database, transform
from tools.arguments import non_negative_float, positive_int

logger = logging.getLogger(__name__)

DEFAULT_FEATURES = "T10+P15"
DEFAULT_DISTANCE = "dtw"
DEFAULT_K = 16
DEFAULT_CAP = 64


@dataclass(frozen=True, slots=True, kw_only=True)
class QueryOptions:
    """How one query is answered; validated once."""

    k: int = DEFAULT_K                 # neighbours per query frame
    cap: int | None = DEFAULT_CAP      # candidate motions kept (most hits); None for all
    margin: int | None = None          # frames around the hit range; None: whole motion
    shortlist: int | None = None       # score only the K least DTW costs; None: all
    band: int | None = None            # DTW band half-width, frames
    alignment: str = "subsequence"     # subsequence | whole (`ranking.ALIGNMENTS`)

    def __post_init__(self) -> None:
        for name in ("k", "cap", "shortlist"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"`{name}` must be >= 1, got {value}")
        for name in ("margin", "band"):
            value = getattr(self, name)
            if value is not None and value < 0:
                raise ValueError(f"`{name}` must be >= 0, got {value}")
        if self.alignment not in ALIGNMENTS:
            raise ValueError(f"`alignment` must be one of {', '.join(ALIGNMENTS)}, "
                             f"got {self.alignment!r}")
        if self.alignment == "whole" and (self.band is not None or self.shortlist is not None):
            raise ValueError("--band and --shortlist apply to subsequence alignment only")


@dataclass(frozen=True, slots=True, kw_only=True)
class Aligned:
    """The candidates of one query, their segments, and the alignments of the segments
    that were scored (`segments[i]` aligned by `alignments[i]`; none when not aligned)."""

    candidates: tuple[Candidate, ...]
    segments: tuple[Segment, ...]
    alignments: tuple[Alignment, ...]


class Retrieval:
    """The offline method over a database for one feature specification.

    ``features`` is the whole database in the specification's space, ``(rows, D)``
    float64; the exact kNN index holds the same points as float32.
    """

    def __init__(self, db: Database, spec: FeatureSpec) -> None:
        for part in spec.parts:
            db.check_finite(part.name)
        self.db, self.spec = db, spec
        self._robust = {p.name: robust_statistics(db.features[p.name]) for p in spec.parts
                        if p.scaling == "robust"}
        self.features = spec.combine({p.name: self._scaled(p.name, p.scaling,
                                                           db.features[p.name])
                                      for p in spec.parts})
        motions = db.row_motion
        self.index = FeatureIndex(self.features.astype(np.float32),
                                  np.arange(db.rows, dtype=np.int64), motions,
                                  db.motion_subject[motions], mode="exact")
        self._subject = {s: i for i, s in enumerate(db.subjects)}

    def _scaled(self, name: str, scaling: str, x: np.ndarray) -> np.ndarray:
        """Raw set ``name`` ``(n, D_p)`` scaled; ``robust`` by the database's statistics
        computed at load, the others by the manifest's (`database.transform`)."""
        if scaling == "robust":
            return robust_transform(x, *self._robust[name])
        return transform(x, self.db.scales[name], scaling)

    def scale(self, raw: Mapping[str, np.ndarray]) -> np.ndarray:
        """A clip's raw feature sets (``name -> (n, D_p)``) in this space, ``(n, D)``."""
        return self.spec.combine({p.name: self._scaled(p.name, p.scaling, raw[p.name])
                                  for p in self.spec.parts})

    def motion_features(self, motion: int) -> np.ndarray:
        """Features of database motion ``motion`` in this space, ``(frames, D)``."""
        m = self.db.motions[motion]
        return self.features[m.first_row:m.first_row + m.frames]

    def subject_ids(self, subjects: Iterable[str]) -> list[int]:
        """Indices of subject names; `ValueError` naming an unknown one."""
        ids = []
        for name in subjects:
            if name not in self._subject:
                raise ValueError(f"unknown subject {name!r}; the database holds "
                                 f"{', '.join(self.db.subjects)}")
            ids.append(self._subject[name])
        return ids

    def candidates(self, X: np.ndarray, options: QueryOptions, *,
                   exclude_subjects: Sequence[str] = (),
                   exclude_motions: Sequence[int] = ()) -> list[Candidate]:
        """The candidate motions of query ``X (n, D)`` (kNN of every frame, `QueryOptions`)."""
        subjects = self.subject_ids(exclude_subjects)
        # a motion of an excluded subject is already out of the tree: asking the index to
        # drop it too would only make it search for more neighbours
        lone = [m for m in exclude_motions if self.db.motion_subject[m] not in subjects]
        _, rows = self.index.query(X.astype(np.float32), options.k,
                                   exclude_motions=lone, exclude_subjects=subjects)
        return candidate_motions(rows, self.db.row_motion, self.db.first_rows,
                                 exclude_motions=exclude_motions, cap=options.cap)

    def align(self, X: np.ndarray, options: QueryOptions, *,
              exclude_subjects: Sequence[str] = (),
              exclude_motions: Sequence[int] = (), dtw: bool = True) -> Aligned:
        """Candidates of query ``X (n, D)`` and their alignments (see `QueryOptions`);
        with ``dtw=False`` the segments only, every one, and no alignments."""
        found = self.candidates(X, options, exclude_subjects=exclude_subjects,
                                exclude_motions=exclude_motions)
        segments = []
        for candidate in found:
            start, stop = segment_range(candidate, self.db.motions[candidate.motion].frames,
                                        margin=options.margin)
            segments.append(Segment(motion=candidate.motion, offset=start,
                                    features=self.motion_features(candidate.motion)[start:stop]))
        if not segments:
            return Aligned(candidates=(), segments=(), alignments=())
        if not dtw:
            return Aligned(candidates=tuple(found), segments=tuple(segments), alignments=())
        aligned = align_segments(X, segments, shortlist=options.shortlist, band=options.band,
                                 alignment=options.alignment)  # type: ignore[arg-type]
        return Aligned(candidates=tuple(found),
                       segments=tuple(segments[i] for i, _ in aligned),
                       alignments=tuple(a for _, a in aligned))

    def rank(self, X: np.ndarray, aligned: Aligned, *, spatial: Spatial,
             velocity_weight: float = 1.0) -> list[Ranked]:
        """The aligned candidates ranked by S (`ranking.score`), best first."""
        return order([score(X, segment, alignment, spatial=spatial,
                            velocity_weight=velocity_weight)
                      for segment, alignment in zip(aligned.segments, aligned.alignments,
                                                    strict=True)])


def clip_raw_features(clip: Path, db: Database) -> dict[str, np.ndarray]:
    """Every feature set of ``clip`` computed with the database's build parameters."""
    from tools.db import Params, clip_features, load_cached

    build = db.manifest["build"]
    params = Params(float(build["rate_hz"]), str(build["filter"]), float(build["mass_kg"]),
                    str(build["body"]), float(build["cutoff_hz"]))
    with tempfile.TemporaryDirectory(prefix="torquematch-query-") as folder:
        out = Path(folder) / "features.npz"
        clip_features(clip, params, out)
        return load_cached(out)


def own_motion(clip: Path, db: Database) -> int | None:
    """The database motion made from file ``clip``, if any (by resolved path)."""
    data_dir = db.manifest["build"].get("data_dir")
    if not data_dir:
        return None
    target = clip.resolve()
    for index, motion in enumerate(db.motions):
        if (Path(data_dir) / motion.file).resolve() == target:
            return index
    return None


def feature_spec_type(text: str) -> FeatureSpec:
    """argparse type: a feature specification (`featureset` grammar)."""
    try:
        return parse_feature_spec(text, offline=True)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def add_retrieval_arguments(parser: argparse.ArgumentParser) -> None:
    """Options shared by ``query`` and ``eval``."""
    parser.add_argument("--db", type=Path, required=True, metavar="DB")
    parser.add_argument("-k", type=positive_int, default=DEFAULT_K,
                        help=f"nearest poses per query frame (default {DEFAULT_K})")
    parser.add_argument("--cap", type=positive_int, default=DEFAULT_CAP,
                        help=f"candidate motions kept, most hits first (default {DEFAULT_CAP})")
    parser.add_argument("--margin", type=int, default=None, metavar="FRAMES",
                        help="align the hit range widened by FRAMES (default: whole motion)")
    parser.add_argument("--shortlist", type=positive_int, default=None, metavar="K",
                        help="score only the K candidates of least DTW cost (approximate)")
    parser.add_argument("--band", type=int, default=None, metavar="FRAMES",
                        help="DTW band half-width around the path's own diagonal "
                             "(default: unconstrained)")
    parser.add_argument("--alignment", choices=ALIGNMENTS, default="subsequence",
                        help="DTW of the query against the best stretch of each candidate "
                             "(subsequence, default) or clip end to end (whole)")
    parser.add_argument("--velocity-weight", type=non_negative_float, default=1.0,
                        metavar="W", help="S = (S1 + W·S2) / ((1 + W) L); 1 is the paper's "
                                          "(default), 0 the pose term alone")
    parser.add_argument("--scaling", choices=SCALINGS, default=None,
                        help="scaling of the parts that name none (default: log for "
                             "torques, standard otherwise)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("clip", type=Path, metavar="CLIP")
    add_retrieval_arguments(parser)
    parser.add_argument("--features", default=DEFAULT_FEATURES, metavar="SET",
                        help=f"feature set or combination, e.g. T30, T10+P15, T10:log*0.5+P15 "
                             f"(default {DEFAULT_FEATURES})")
    parser.add_argument("--top", type=positive_int, default=10, help="motions printed")
    parser.add_argument("--exclude-subject", action="append", default=[], metavar="S",
                        help="leave out a performer (repeatable)")
    parser.add_argument("--spatial", choices=("cca", "none"), default="cca",
                        help="CCA spatial alignment or plain Euclidean (default cca)")
    parser.add_argument("--distance", choices=("s", "dtw"), default=DEFAULT_DISTANCE,
                        help="rank the candidates by the paper's S (after DTW, with "
                             "--spatial) or by plain whole-clip DTW (default "
                             f"{DEFAULT_DISTANCE}; see the README's measurements)")


def options_from(args: argparse.Namespace) -> QueryOptions:
    """`QueryOptions` of parsed ``query``/``eval`` arguments (ValueError on a bad value)."""
    return QueryOptions(k=args.k, cap=args.cap, margin=args.margin, shortlist=args.shortlist,
                        band=args.band, alignment=args.alignment)


def main(args: argparse.Namespace) -> int:
    try:
        spec = parse_feature_spec(args.features, scaling=args.scaling, offline=True)
        options = options_from(args)
    except ValueError as error:
        logger.error("--features/options: %s", error)
        return 2
    if not args.clip.is_file():
        logger.error("%s: no such clip file", args.clip)
        return 2
    try:
        db = open_database(args.db)
        retrieval = Retrieval(db, spec)
    except DatabaseError as error:
        logger.error("--db: %s", error)
        return 2
    try:
        raw = clip_raw_features(args.clip, db)
    except Exception as error:  # a reader or estimator error names the clip
        logger.error("%s: %s: %s", args.clip, type(error).__name__, error)
        return 2
    own = own_motion(args.clip, db)
    X = retrieval.scale(raw)
    try:
        aligned = retrieval.align(X, options, exclude_subjects=args.exclude_subject,
                                  exclude_motions=[] if own is None else [own],
                                  dtw=args.distance == "s")
    except ValueError as error:
        logger.error("--exclude-subject: %s", error)
        return 2
    if args.distance == "dtw":
        ranked = rank_plain(X, aligned.segments)
    else:
        ranked = retrieval.rank(X, aligned, spatial=args.spatial,
                                velocity_weight=args.velocity_weight)
    note = f", own motion {db.motions[own].name} left out" if own is not None else ""
    how = f"S, spatial {args.spatial}" if args.distance == "s" else "plain whole-clip DTW"
    print(f"# {args.clip}: {len(X)} frames, {spec}, k={options.k}, "
          f"{len(aligned.candidates)} candidates ranked by {how}{note}", file=sys.stderr)
    column = "S" if args.distance == "s" else "DTW"
    print(f"{'rank':>4}  {'motion':<32} {'label':<16} {'subject':<22} {column:>9}  frames")
    for place, r in enumerate(ranked[:args.top], start=1):
        m = db.motions[r.motion]
        print(f"{place:>4}  {m.name:<32} {m.label:<16} {m.subject:<22} {r.distance:>9.4f}  "
              f"{r.start}-{r.end}")
    return 0
