"""``torquematch db build DATA_DIR -o DB`` and ``torquematch db info DB``.

``build`` runs every clip (the files of ``labels.csv`` when there is one, else every BVH/AMC
file, ``.gz`` too) through the mocap readers and the torque estimator's offline pipeline in
worker processes, caches each clip's features under a key of its file content (and its
ASF's) and the build parameters, and writes the database (`protocol.database`).
A clip that fails is reported with its file and error and skipped (``--strict`` stops).
``info`` prints a summary of a database.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import csv
import hashlib
import json
import logging
import multiprocessing
import os
import platform
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from protocol.database import (
    FILTERS,
    SCALINGS,
    DatabaseError,
    Motion,
    check_replaceable,
    folder_bytes,
    open_database,
    write_database,
)
from protocol.messages import FEATURE_SETS
from tools.arguments import positive_float, positive_int

logger = logging.getLogger(__name__)

CACHE_VERSION = 1
"""Bump when the per-clip cache layout or the pipeline's meaning changes."""
CLIP_SUFFIXES = (".bvh", ".amc", ".bvh.gz", ".amc.gz")
MAX_CLIPS = 1_000_000
"""Most clips a build takes: rows of a labels file, or clip files found in a folder."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="db_verb", metavar="VERB", required=True)
    build = verbs.add_parser("build", help="build a feature database from a mocap folder")
    build.add_argument("data_dir", type=Path, metavar="DATA_DIR")
    build.add_argument("-o", "--output", type=Path, required=True, metavar="DB")
    build.add_argument("--labels", type=Path, metavar="CSV",
                       help="labels (file, subject, clip_id, class); default DATA_DIR/labels.csv")
    build.add_argument("--rate", type=positive_float, default=30.0,
                       help="database frame rate, Hz (default 30)")
    build.add_argument("--jobs", type=positive_int, default=os.cpu_count() or 1,
                       help="worker processes (default: all cores)")
    build.add_argument("--filter", choices=FILTERS, default="zero-phase",
                       help="zero-phase (offline, default) or causal (what the live node sees)")
    build.add_argument("--scaling", choices=SCALINGS, default="log",
                       help="distance space of the index: raw, standard (per-dimension z) or "
                            "log (sign(x)·log1p(|x|/median|x|), then z; the default)")
    build.add_argument("--mass", type=positive_float, default=70.0, help="body mass, kg")
    build.add_argument("--body", choices=("canonical", "actor"), default="canonical")
    build.add_argument("--cutoff", type=positive_float, default=6.0, help="low-pass, Hz")
    build.add_argument("--cache", type=Path, metavar="DIR",
                       help="per-clip cache (default $XDG_CACHE_HOME/torquematch/features)")
    build.add_argument("--strict", action="store_true", help="stop at the first failing clip")
    build.add_argument("--no-progress", action="store_true", help="no progress bar")
    info = verbs.add_parser("info", help="summarise a database")
    info.add_argument("db", type=Path, metavar="DB")


@dataclass(frozen=True, slots=True)
class Clip:
    """A clip to build: its path relative to the data folder and its labels."""

    file: str
    name: str
    subject: str
    label: str


@dataclass(frozen=True, slots=True)
class Params:
    """Build parameters; every one of them is part of the cache key."""

    rate_hz: float
    filter: str
    mass_kg: float
    body: str
    cutoff_hz: float

    def as_dict(self) -> dict[str, Any]:
        return {"rate_hz": self.rate_hz, "filter": self.filter, "mass_kg": self.mass_kg,
                "body": self.body, "cutoff_hz": self.cutoff_hz}


def read_labels(path: Path) -> dict[str, dict[str, str]]:
    """``file -> row`` of a labels CSV (needs columns file, subject, clip_id, class).

    Raises
    ------
    OSError
        If it cannot be read.
    ValueError
        Naming the file and line: not UTF-8, not CSV, a column or field missing, a file
        outside the data folder, more than `MAX_CLIPS` rows.
    """
    try:
        return _read_labels(path)
    except csv.Error as error:
        raise ValueError(f"{path}: {error}") from error


def _read_labels(path: Path) -> dict[str, dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        missing = {"file", "subject", "clip_id", "class"} - set(reader.fieldnames or ())
        if missing:
            raise ValueError(f"{path}: missing column(s) {', '.join(sorted(missing))}")
        rows: dict[str, dict[str, str]] = {}
        for line, row in enumerate(reader, start=2):
            if len(rows) >= MAX_CLIPS:
                raise ValueError(f"{path}: more than {MAX_CLIPS} rows")
            if None in row or None in row.values():
                raise ValueError(f"{path}:{line}: expected {len(reader.fieldnames or ())} fields")
            file = row["file"]
            if not file:
                raise ValueError(f"{path}:{line}: empty field 'file'")
            if Path(file).is_absolute() or ".." in Path(file).parts:
                raise ValueError(f"{path}:{line}: file {file!r} is not a path inside the data "
                                 f"folder")
            rows[file] = row
    return rows


def clip_files(data_dir: Path) -> list[str]:
    """The clip files under ``data_dir`` as sorted POSIX paths relative to it.

    An explicit walk (no recursion, so any depth), not into symbolic links to folders (no
    loops); a folder that cannot be read is logged and skipped.

    Raises
    ------
    ValueError
        Past `MAX_CLIPS` clip files.
    """
    found: list[str] = []
    pending = [data_dir]
    while pending:
        folder = pending.pop()
        try:
            with os.scandir(folder) as entries:
                for entry in entries:
                    if entry.is_dir(follow_symlinks=False):
                        pending.append(Path(entry.path))
                    elif entry.name.lower().endswith(CLIP_SUFFIXES) and entry.is_file():
                        if len(found) == MAX_CLIPS:
                            raise ValueError(f"{data_dir}: more than {MAX_CLIPS} clip files")
                        found.append(Path(entry.path).relative_to(data_dir).as_posix())
        except OSError as error:
            logger.warning("%s: skipped, cannot be read (%s)", folder, error.strerror or error)
    return sorted(found)


def find_clips(data_dir: Path, labels: dict[str, dict[str, str]] | None) -> list[Clip]:
    """The clips to build, sorted by file: the labelled files, or every clip file
    (`clip_files`)."""
    files = sorted(labels) if labels is not None else clip_files(data_dir)
    clips, names = [], set()
    for file in files:
        row = (labels or {}).get(file, {})
        stem = Path(file).name.split(".")[0]
        name = row.get("clip_id") or stem
        if name in names:
            name = file
        names.add(name)
        subject = row.get("subject") or Path(file).parent.name
        clips.append(Clip(file, name, subject, row.get("class", "")))
    return clips


PIPELINE_PACKAGES = ("nodes.mocap_streamer", "nodes.torque_estimator")
"""The packages whose code turns a clip into features: their source is part of the cache key."""


def pipeline_fingerprint() -> str:
    """Hex sha256 (first 16 digits) of the feature pipeline's source files, so that a cached
    clip computed by other code (an edited estimator, another checkout) is never reused."""
    import importlib

    digest = hashlib.sha256()
    for name in PIPELINE_PACKAGES:
        folder = Path(importlib.import_module(name).__file__ or "").parent
        for path in sorted(folder.glob("*.py")):
            digest.update(f"{name}/{path.name}".encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:16]


def software_versions() -> dict[str, str]:
    versions = {"python": platform.python_version(), "pipeline": pipeline_fingerprint()}
    for package in ("torquematch", "numpy", "scipy", "mujoco"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = "unknown"
    return versions


def cache_key(data_dir: Path, clip: Clip, params: Params, versions: dict[str, str]) -> str:
    """Hex sha256 of the clip's bytes, its ASF's (for AMC), the parameters and versions."""
    from nodes.mocap_streamer import MocapFormatError, find_asf

    digest = hashlib.sha256()
    digest.update(json.dumps([CACHE_VERSION, params.as_dict(), versions],
                             sort_keys=True).encode())
    path = data_dir / clip.file
    files = [path]
    if ".amc" in path.name.lower():
        with contextlib.suppress(MocapFormatError):  # the worker reports it
            files.append(find_asf(path))
    for file in files:
        digest.update(file.name.encode() + b"\0")
        with open(file, "rb") as handle:
            for block in iter(lambda h=handle: h.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


def clip_features(path: Path, params: Params, out: Path) -> int:
    """Run one clip through readers and estimator; write its float32 sets to ``out`` (npz,
    via a temporary file); returns its frame count. Runs in a worker process."""
    from nodes.mocap_streamer import load_clip
    from nodes.torque_estimator import BodyConfig, EstimatorConfig, build_body, estimate
    from nodes.torque_estimator.features import feature_matrix

    motion = load_clip(path)
    body = build_body(motion.skeleton, BodyConfig(mass_kg=params.mass_kg, body=params.body))
    config = EstimatorConfig(cutoff_hz=params.cutoff_hz, causal=params.filter == "causal")
    track = estimate(body, motion.root_positions, motion.rotations, motion.rate_hz,
                     config=config, output_rate_hz=params.rate_hz)
    arrays = {name: feature_matrix(track.features, name).astype(np.float32)
              for name in FEATURE_SETS}
    temp = out.with_name(f"{out.name}.{os.getpid()}.tmp")
    with open(temp, "wb") as handle:
        np.savez(handle, **arrays)
    os.replace(temp, out)
    return len(track.frame)


def _worker(path: str, params: Params, out: str) -> tuple[int, str]:
    """``(frames, "")``, or ``(0, error)`` for a clip that fails: the error travels as text
    because not every exception class survives pickling back to the parent."""
    try:
        return clip_features(Path(path), params, Path(out)), ""
    except Exception as error:  # a clip's failure is reported, not fatal
        return 0, f"{type(error).__name__}: {error}"


def load_cached(path: Path) -> dict[str, np.ndarray]:
    """The feature sets of one cached clip (no pickle), checked for layout."""
    with np.load(path, allow_pickle=False) as npz:
        arrays = {name: npz[name] for name in FEATURE_SETS}
    frames = len(arrays["C3"])
    for name, dim in FEATURE_SETS.items():
        if arrays[name].dtype != np.float32 or arrays[name].shape != (frames, dim):
            raise ValueError(f"{path}: {name} is {arrays[name].shape} {arrays[name].dtype}")
    return arrays


def cached_frames(path: Path) -> int | None:
    """Frames of a cached clip, or None when the entry is missing or unreadable."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            return int(npz["C3"].shape[0])
    except (OSError, ValueError, KeyError):
        return None


def default_cache() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "torquematch" / "features"


def _pool_context() -> multiprocessing.context.BaseContext:
    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")


def _built_from(path: Path, inputs: str) -> bool:
    """Whether ``path`` is a readable database built from exactly ``inputs`` (the digest of
    the clips' cache keys, labels and scaling)."""
    try:
        return bool(open_database(path).manifest["build"].get("inputs") == inputs)
    except DatabaseError:
        return False


def build(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    data_dir: Path = args.data_dir
    if not data_dir.is_dir():
        logger.error("%s: not a folder", data_dir)
        return 2
    labels_path = args.labels or (data_dir / "labels.csv")
    try:
        labels = read_labels(labels_path) if labels_path.is_file() else None
    except (OSError, ValueError) as error:
        logger.error("%s", error)
        return 2
    if args.labels is not None and labels is None:
        logger.error("%s: no such labels file", args.labels)
        return 2
    try:
        check_replaceable(args.output)
    except DatabaseError as error:
        logger.error("%s", error)
        return 2
    try:
        clips = find_clips(data_dir, labels)
    except ValueError as error:
        logger.error("%s", error)
        return 2
    if not clips:
        logger.error("%s: no clips found", data_dir)
        return 1
    params = Params(args.rate, args.filter, args.mass, args.body, args.cutoff)
    versions = software_versions()
    cache: Path = args.cache or default_cache()
    cache.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    frames: dict[int, int] = {}
    failures: list[tuple[str, str]] = []
    todo: dict[int, Path] = {}
    entry_of: dict[int, Path] = {}
    for i, clip in enumerate(clips):
        try:
            entry_of[i] = cache / f"{cache_key(data_dir, clip, params, versions)}.npz"
        except OSError as error:
            failures.append((clip.file, f"{type(error).__name__}: {error}"))
            continue
        count = cached_frames(entry_of[i])
        if count is None:
            todo[i] = entry_of[i]
        else:
            frames[i] = count
    reused = len(frames)
    inputs = hashlib.sha256(json.dumps(
        [args.scaling, [(c.file, c.name, c.subject, c.label, entry_of[i].stem)
                        for i, c in enumerate(clips) if i in entry_of]]).encode()).hexdigest()
    if not todo and not failures and _built_from(args.output, inputs):
        print(f"db build: {args.output} is up to date ({len(clips)} clips unchanged, "
              f"{time.perf_counter() - started:.1f} s)", file=sys.stderr)
        return 0
    bar = tqdm(total=len(clips), initial=reused, unit="clip", disable=args.no_progress,
               file=sys.stderr, dynamic_ncols=True)
    done_frames, compute_start = 0, time.perf_counter()
    stopped = False
    if todo:
        with concurrent.futures.ProcessPoolExecutor(
                max_workers=min(args.jobs, len(todo)), mp_context=_pool_context()) as pool:
            # largest files first, so that no long clip starts last while a worker idles
            order = sorted(todo, key=lambda i: -(data_dir / clips[i].file).stat().st_size)
            futures = {pool.submit(_worker, str(data_dir / clips[i].file), params,
                                   str(todo[i])): i for i in order}
            for future in concurrent.futures.as_completed(futures):
                i = futures[future]
                try:
                    count, error = future.result()
                except concurrent.futures.process.BrokenProcessPool as broken:
                    count, error = 0, f"worker process died: {broken}"
                if not error:
                    frames[i] = count
                    done_frames += count
                else:
                    failures.append((clips[i].file, error))
                    bar.write(f"error: {clips[i].file}: {error}", file=sys.stderr)
                    if args.strict:
                        stopped = True
                        for other in futures:
                            other.cancel()
                        break
                bar.update(1)
                rate = done_frames / max(time.perf_counter() - compute_start, 1e-9)
                bar.set_postfix_str(f"{rate:,.0f} frames/s", refresh=False)
    bar.close()
    if args.strict and failures and not stopped:
        stopped = True
    if stopped:
        logger.error("stopped at the first failing clip (--strict); %s left unchanged",
                     args.output)
        return 1
    built = [i for i in range(len(clips)) if i in frames]
    motions, first = [], 0
    for i in built:
        clip = clips[i]
        motions.append(Motion(name=clip.name, file=clip.file, subject=clip.subject,
                              label=clip.label, first_row=first, frames=frames[i],
                              rate_hz=params.rate_hz))
        first += frames[i]
    entries = [entry_of[i] for i in built]

    def parts() -> Iterator[dict[str, np.ndarray]]:
        for entry in entries:
            yield load_cached(entry)

    manifest = {"build": {**params.as_dict(), "data_dir": str(data_dir.resolve()),
                          "labels": str(labels_path) if labels is not None else "",
                          "clips": len(clips), "failed": len(failures), "inputs": inputs},
                "scaling": args.scaling, "software": versions,
                "failures": [{"file": f, "error": e} for f, e in failures]}
    try:
        write_database(args.output, motions=motions, parts=parts(), manifest=manifest)
    except DatabaseError as error:
        logger.error("%s", error)
        return 1
    except (OSError, ValueError) as error:
        logger.error("%s: %s", args.output, error)
        return 1
    elapsed = time.perf_counter() - started
    print(f"db build: {len(motions)} motions, {first} frames at {params.rate_hz:g} Hz, "
          f"{len(failures)} failed, {reused} from cache, {len(todo)} computed with "
          f"{args.jobs} job(s) in {elapsed:.1f} s -> {args.output}", file=sys.stderr)
    for file, error in failures:
        print(f"  failed: {file}: {error}", file=sys.stderr)
    return 1 if failures and not motions else 0


def info(args: argparse.Namespace) -> int:
    try:
        db = open_database(args.db)
    except DatabaseError as error:
        logger.error("%s", error)
        return 1
    labels: dict[str, int] = {}
    for motion in db.motions:
        labels[motion.label or "(none)"] = labels.get(motion.label or "(none)", 0) + 1
    build_params = db.manifest["build"]
    lines = [
        f"database   {db.path}",
        f"motions    {len(db.motions)}",
        f"frames     {db.rows} at {build_params['rate_hz']:g} Hz",
        f"subjects   {len(db.subjects)}: {', '.join(db.subjects)}",
        f"labels     {len(labels)}: " + ", ".join(f"{k} {v}" for k, v in sorted(labels.items())),
        "sets       " + ", ".join(f"{k} ({v})" for k, v in FEATURE_SETS.items()),
        f"filter     {db.filter}",
        f"scaling    {db.scaling}",
        f"body       {build_params['body']}, {build_params['mass_kg']:g} kg, cut-off "
        f"{build_params['cutoff_hz']:g} Hz",
        f"failed     {build_params.get('failed', 0)} of {build_params.get('clips', '?')} clips",
        f"size       {folder_bytes(db.path) / 1e6:.1f} MB",
        "software   " + ", ".join(f"{k} {v}" for k, v in db.manifest.get("software", {}).items()),
    ]
    print("\n".join(lines))
    return 0


def main(args: argparse.Namespace) -> int:
    return build(args) if args.db_verb == "build" else info(args)

