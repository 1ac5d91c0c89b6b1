"""The feature database on disk: a folder with a JSON manifest, the motions table and one
float32 ``.npy`` matrix per feature set, memory-mapped on load.

Layout of ``DB/``::

    manifest.json   format version, build parameters (rate, filter, body ...), feature
                    layout (set -> dimension), per-set scales, software versions, totals
    motions.csv     name, file, subject, label, first_row, frames, rate_hz (one row a motion,
                    in row order: motion m holds rows first_row .. first_row + frames - 1)
    C3.npy ... J30.npy   (rows, D) float32, the layout of `protocol.messages.feature_vector`

`write_database` builds the folder beside the target and swaps it into place, so a reader
(or a build killed midway) only ever sees a whole database.
"""

from __future__ import annotations

import contextlib
import csv
import ctypes
import ctypes.util
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocol.index_client import locate
from protocol.messages import FEATURE_SETS

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
MOTIONS = "motions.csv"
MOTION_COLUMNS = ("name", "file", "subject", "label", "first_row", "frames", "rate_hz")
FILTERS = ("zero-phase", "causal")
SCALINGS = ("raw", "standard", "log")
BUILD_NUMBERS = ("rate_hz", "mass_kg", "cutoff_hz")
"""Build parameters every database records as positive numbers (Hz, kg, Hz)."""
MAX_MANIFEST_BYTES = 16 * 1024 * 1024
MAX_MOTIONS = 10_000_000
_CHUNK_ROWS = 65536


class DatabaseError(ValueError):
    """A database folder that is missing, malformed or inconsistent; names file and field."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Motion:
    """One row of the motions table."""

    name: str
    file: str           # source file, relative to the data folder
    subject: str
    label: str          # class label, "" when unknown
    first_row: int      # first row of the motion in every feature matrix
    frames: int         # rows of the motion
    rate_hz: float


@dataclass(frozen=True, slots=True, kw_only=True)
class SetScale:
    """Per-dimension statistics of one feature set, float64 ``(D,)`` each.

    ``mean``/``std`` of the raw values; ``median_abs`` the median of ``|x|``; ``log_mean`` /
    ``log_std`` of ``sign(x)·log1p(|x|/median_abs)``. A zero spread is stored as 1.
    """

    mean: np.ndarray
    std: np.ndarray
    median_abs: np.ndarray
    log_mean: np.ndarray
    log_std: np.ndarray

    def to_json(self) -> dict[str, list[float]]:
        return {k: [float(v) for v in getattr(self, k)] for k in SetScale.__slots__}

    @classmethod
    def from_json(cls, data: object, dim: int, where: str) -> SetScale:
        if not isinstance(data, dict):
            raise DatabaseError(f"{where}: expected an object")
        values = {}
        for key in cls.__slots__:
            try:
                array = np.asarray(data.get(key), dtype=np.float64) if key in data else None
            except (TypeError, ValueError):
                array = None
            if array is None or array.shape != (dim,) or not np.all(np.isfinite(array)):
                raise DatabaseError(f"{where}.{key}: expected {dim} finite numbers")
            values[key] = array
        return cls(**values)


def transform(x: np.ndarray, scale: SetScale, scaling: str) -> np.ndarray:
    """Features ``x (N, D)`` in the index's space for ``scaling``, float32 ``(N, D)``.

    ``raw``: unchanged; ``standard``: ``(x - mean) / std``; ``log``: ``y = sign(x)·log1p(|x| /
    median_abs)`` then ``(y - log_mean) / log_std`` (tames heavy-tailed torques).
    """
    if scaling == "raw":
        return np.ascontiguousarray(x, dtype=np.float32)
    x64 = np.asarray(x, dtype=np.float64)
    if scaling == "standard":
        z: np.ndarray = (x64 - scale.mean) / scale.std
        return z.astype(np.float32)
    if scaling == "log":
        y = np.sign(x64) * np.log1p(np.abs(x64) / scale.median_abs)
        zlog: np.ndarray = (y - scale.log_mean) / scale.log_std
        return zlog.astype(np.float32)
    raise ValueError(f"unknown scaling {scaling!r}; known: {', '.join(SCALINGS)}")


def compute_scale(matrix: np.ndarray) -> SetScale:
    """`SetScale` of a ``(rows, D)`` matrix, read in chunks (memory-mapped input is fine)."""
    rows, dim = matrix.shape
    if rows == 0:
        ones, zeros = np.ones(dim), np.zeros(dim)
        return SetScale(mean=zeros, std=ones, median_abs=ones, log_mean=zeros, log_std=ones)
    median_abs = np.median(np.abs(np.asarray(matrix, dtype=np.float32)), axis=0).astype(
        np.float64)
    median_abs[~(median_abs > 0)] = 1.0
    sums = np.zeros((4, dim))
    for start in range(0, rows, _CHUNK_ROWS):
        x = np.asarray(matrix[start:start + _CHUNK_ROWS], dtype=np.float64)
        y = np.sign(x) * np.log1p(np.abs(x) / median_abs)
        sums += (x.sum(0), (x * x).sum(0), y.sum(0), (y * y).sum(0))
    mean, log_mean = sums[0] / rows, sums[2] / rows
    std = np.sqrt(np.maximum(sums[1] / rows - mean**2, 0.0))
    log_std = np.sqrt(np.maximum(sums[3] / rows - log_mean**2, 0.0))
    std[~(std > 0)] = 1.0
    log_std[~(log_std > 0)] = 1.0
    return SetScale(mean=mean, std=std, median_abs=median_abs, log_mean=log_mean,
                    log_std=log_std)


class Database:
    """An opened database: manifest, motions and memory-mapped feature matrices.

    ``features[name]`` is a read-only ``(rows, FEATURE_SETS[name])`` float32 memmap.
    """

    def __init__(self, path: Path, manifest: dict[str, Any], motions: tuple[Motion, ...],
                 features: dict[str, np.ndarray], scales: dict[str, SetScale]) -> None:
        self.path = path
        self.manifest = manifest
        self.motions = motions
        self.features = features
        self.scales = scales
        self.first_rows = np.array([m.first_row for m in motions], dtype=np.int64)
        self.frames = np.array([m.frames for m in motions], dtype=np.int64)
        self.row_motion = np.repeat(np.arange(len(motions), dtype=np.int32),
                                    [m.frames for m in motions])
        subjects = sorted({m.subject for m in motions})
        self.subjects = tuple(subjects)
        index = {s: i for i, s in enumerate(subjects)}
        self.motion_subject = np.array([index[m.subject] for m in motions], dtype=np.int32)
        self._finite: set[str] = set()   # sets `check_finite` has passed

    @property
    def rows(self) -> int:
        return len(self.row_motion)

    @property
    def filter(self) -> str:
        return str(self.manifest["build"]["filter"])

    @property
    def scaling(self) -> str:
        return str(self.manifest["scaling"])

    def check_finite(self, name: str) -> None:
        """Raise `DatabaseError` naming the file and the first row if feature set ``name``
        holds a NaN or an infinity (a damaged matrix: its scales may still be finite).
        Reads the whole matrix, in chunks, once (the indexes read it anyway)."""
        if name in self._finite:
            return
        matrix = self.features[name]
        for start in range(0, self.rows, _CHUNK_ROWS):
            finite = np.isfinite(matrix[start:start + _CHUNK_ROWS]).all(axis=1)
            if not finite.all():
                row = start + int(np.argmin(finite))
                motion = self.motions[int(self.row_motion[row])]
                raise DatabaseError(f"{self.path / name}.npy: row {row} (motion {motion.name}) "
                                    f"holds a non-finite value")
        self._finite.add(name)

    def locate(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Motion index and frame within the motion of database ``rows`` (any shape, int);
        ``-1`` rows (missing neighbours) give ``-1`` for both."""
        return locate(rows, self.first_rows, self.frames)


def _load_manifest(path: Path) -> dict[str, Any]:
    file = path / MANIFEST
    try:
        size = file.stat().st_size
        if size > MAX_MANIFEST_BYTES:
            raise DatabaseError(f"{file}: {size} bytes, more than {MAX_MANIFEST_BYTES}")
        manifest = json.loads(file.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise DatabaseError(f"{path}: not a database (no {MANIFEST})") from exc
    except NotADirectoryError as exc:
        raise DatabaseError(f"{path}: not a database (a database is a folder)") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatabaseError(f"{file}: {exc}") from exc
    except RecursionError as exc:
        raise DatabaseError(f"{file}: nests arrays or objects too deeply") from exc
    if not isinstance(manifest, dict):
        raise DatabaseError(f"{file}: expected a JSON object")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise DatabaseError(f"{file}: format_version {manifest.get('format_version')!r}, "
                            f"this software reads {FORMAT_VERSION}")
    for key in ("build", "features", "scales", "scaling", "rows"):
        if key not in manifest:
            raise DatabaseError(f"{file}: missing field {key!r}")
    if manifest["scaling"] not in SCALINGS:
        raise DatabaseError(f"{file}: scaling {manifest['scaling']!r} not one of "
                            f"{', '.join(SCALINGS)}")
    build = manifest["build"]
    if not isinstance(build, dict) or build.get("filter") not in FILTERS:
        raise DatabaseError(f"{file}: build.filter must be one of {', '.join(FILTERS)}")
    for key in BUILD_NUMBERS:
        value = build.get(key)
        if (not isinstance(value, int | float) or isinstance(value, bool)
                or not (math.isfinite(value) and value > 0)):
            raise DatabaseError(f"{file}: build.{key} must be a positive number, got {value!r}")
    if not isinstance(build.get("body"), str) or not isinstance(build.get("data_dir", ""), str):
        raise DatabaseError(f"{file}: build.body and build.data_dir must be strings")
    for key in ("scales", "software"):
        if not isinstance(manifest.get(key, {}), dict):
            raise DatabaseError(f"{file}: {key} must be an object")
    if manifest["features"] != FEATURE_SETS:
        raise DatabaseError(f"{file}: features {manifest['features']!r} differ from this "
                            f"software's layout {FEATURE_SETS!r}")
    return manifest


def _load_motions(path: Path) -> tuple[Motion, ...]:
    file = path / MOTIONS
    motions: list[Motion] = []
    try:
        with open(file, newline="", encoding="utf-8") as handle:
            reader = csv.DictReader(handle)
            if tuple(reader.fieldnames or ()) != MOTION_COLUMNS:
                raise DatabaseError(f"{file}: columns {reader.fieldnames}, expected "
                                    f"{', '.join(MOTION_COLUMNS)}")
            for line, row in enumerate(reader, start=2):
                if len(motions) >= MAX_MOTIONS:
                    raise DatabaseError(f"{file}: more than {MAX_MOTIONS} motions")
                if None in row or None in row.values():
                    raise DatabaseError(f"{file}:{line}: expected {len(MOTION_COLUMNS)} fields")
                try:
                    motion = Motion(name=row["name"], file=row["file"], subject=row["subject"],
                                    label=row["label"], first_row=int(row["first_row"]),
                                    frames=int(row["frames"]), rate_hz=float(row["rate_hz"]))
                except (TypeError, ValueError) as exc:
                    raise DatabaseError(f"{file}:{line}: {exc}") from exc
                expected = motions[-1].first_row + motions[-1].frames if motions else 0
                if motion.first_row != expected or motion.frames < 0:
                    raise DatabaseError(f"{file}:{line}: first_row {motion.first_row} / frames "
                                        f"{motion.frames}, expected first_row {expected}")
                if not (math.isfinite(motion.rate_hz) and motion.rate_hz > 0):
                    raise DatabaseError(f"{file}:{line}: rate_hz must be a positive number, got "
                                        f"{row['rate_hz']!r}")
                motions.append(motion)
    except FileNotFoundError as exc:
        raise DatabaseError(f"{path}: no {MOTIONS}") from exc
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DatabaseError(f"{file}: {exc}") from exc
    return tuple(motions)


def open_database(path: Path | str) -> Database:
    """Open the database folder ``path`` (matrices memory-mapped read-only, no pickle).

    Raises
    ------
    DatabaseError
        Missing files, a format version this software does not read, or sizes that
        disagree between the manifest, the motions table and the matrices.
    """
    path = Path(path)
    manifest = _load_manifest(path)
    motions = _load_motions(path)
    rows = sum(m.frames for m in motions)
    if manifest["rows"] != rows:
        raise DatabaseError(f"{path / MANIFEST}: rows {manifest['rows']} but {MOTIONS} "
                            f"holds {rows}")
    features, scales = {}, {}
    for name, dim in FEATURE_SETS.items():
        file = path / f"{name}.npy"
        try:
            matrix = np.load(file, mmap_mode="r", allow_pickle=False)
        except Exception as exc:  # numpy's header parser raises many kinds (tokenize too)
            raise DatabaseError(f"{file}: not a readable .npy matrix ({exc})") from exc
        if matrix.dtype != np.float32 or matrix.shape != (rows, dim):
            raise DatabaseError(f"{file}: expected ({rows}, {dim}) float32, got "
                                f"{matrix.shape} {matrix.dtype}")
        features[name] = matrix
        scales[name] = SetScale.from_json(manifest["scales"].get(name), dim,
                                          f"{path / MANIFEST}: scales.{name}")
    return Database(path, manifest, motions, features, scales)


def write_database(target: Path, *, motions: Sequence[Motion],
                   parts: Iterable[Mapping[str, np.ndarray]], manifest: Mapping[str, Any]) -> None:
    """Write a database to ``target`` from per-motion feature ``parts`` (one mapping set ->
    ``(frames, D)`` array per motion, in ``motions`` order, read once each, so memory stays
    one motion's worth), then swap it into place.

    ``manifest`` holds the build parameters; format version, layout, rows and scales are
    added here. The folder is written beside ``target`` and renamed over it (an atomic
    exchange where the OS offers one), so ``target`` is always a whole database or absent.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    rows = sum(m.frames for m in motions)
    temp = Path(tempfile.mkdtemp(prefix=f".{target.name}.building-", dir=target.parent))
    try:
        matrices = {name: np.lib.format.open_memmap(temp / f"{name}.npy", mode="w+",
                                                    dtype=np.float32, shape=(rows, dim))
                    for name, dim in FEATURE_SETS.items()}
        for motion, part in zip(motions, parts, strict=True):
            for name, dim in FEATURE_SETS.items():
                block = np.asarray(part[name])
                if block.shape != (motion.frames, dim):
                    raise ValueError(f"{motion.file}: {name} is {block.shape}, expected "
                                     f"({motion.frames}, {dim})")
                matrices[name][motion.first_row:motion.first_row + motion.frames] = block
        scales = {}
        for name, matrix in matrices.items():
            matrix.flush()
            scales[name] = compute_scale(matrix).to_json()
        del matrices
        full = dict(manifest)
        full.update(format_version=FORMAT_VERSION, features=dict(FEATURE_SETS), rows=rows,
                    motions=len(motions), scales=scales)
        (temp / MANIFEST).write_text(json.dumps(full, indent=1), encoding="utf-8")
        with open(temp / MOTIONS, "w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(MOTION_COLUMNS)
            for m in motions:
                writer.writerow([m.name, m.file, m.subject, m.label, m.first_row, m.frames,
                                 repr(m.rate_hz)])
        for file in temp.iterdir():
            with open(file, "rb") as handle:
                os.fsync(handle.fileno())
        _swap_into_place(temp, target)
    finally:
        shutil.rmtree(temp, ignore_errors=True)


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux ``renameat2(RENAME_EXCHANGE)``); False if unsupported."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    libc = ctypes.CDLL(name, use_errno=True)
    renameat2 = getattr(libc, "renameat2", None)
    if renameat2 is None:
        return False
    result = renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    return bool(result == 0)


def check_replaceable(target: Path) -> None:
    """Raise `DatabaseError` unless ``target`` is absent or a database (which a build may
    replace): a build checks this before its work, and again when it swaps."""
    if target.exists() and not (target.is_dir() and (target / MANIFEST).is_file()):
        raise DatabaseError(f"{target}: exists and is not a database; not replacing it")


def _swap_into_place(temp: Path, target: Path) -> None:
    """Put folder ``temp`` at ``target``; the old ``target`` ends up at ``temp`` (removed by
    the caller)."""
    if not target.exists():
        os.rename(temp, target)
        temp.mkdir()
        return
    check_replaceable(target)
    if _exchange(temp, target):
        return
    old = target.with_name(f".{target.name}.old-{os.getpid()}")
    os.rename(target, old)
    os.rename(temp, target)
    with contextlib.suppress(OSError):
        os.rename(old, temp)


def folder_bytes(path: Path) -> int:
    """Total size of the files directly in ``path``, bytes."""
    return sum(f.stat().st_size for f in Path(path).iterdir() if f.is_file())
