"""Fuzzing the readers: mutated BVH and ASF/AMC text (byte flips, truncation, huge and
non-finite numbers, deep nesting, duplicated sections, stray keywords and characters) through
`load_clip` (plain and ``.gz``) and, for BVH, the live stream parser.

Every case either loads, giving finite arrays within the limits, or raises `MocapFormatError`;
nothing else escapes, and each case ends within `CASE_BUDGET_S`. Every other BVH case is
also fed to `BvhStream`, which must return events and never raise. The seeds are the synthetic
files of ``conftest.py`` and, where the data folder is set, real files cut to a few frames.
The default run tries `QUICK_CASES` cases; the slow one `SLOW_CASES`, split over the cores
(`tests.campaign`).
"""

from __future__ import annotations

import gzip
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from nodes.mocap_streamer import MocapFormatError, load_clip
from nodes.mocap_streamer.limits import MAX_DEPTH, MAX_JOINTS
from nodes.mocap_streamer.streaming import BvhStream, StreamFrame, StreamSkeleton
from tests.campaign import in_workers, peak_kib, totals
from tests.conftest import find_data_dir

from .conftest import ASF_TEXT, amc_text, amc_values, bvh_text, bvh_values

Seed = tuple[str, bytes, bytes | None]
"""A seed's name, its BVH text (or ASF) and, for ASF/AMC, its AMC."""

QUICK_CASES = 300
SLOW_CASES = 10_000
CASE_BUDGET_S = 5.0
FRAMES = 4
"""Frames kept from each real seed file."""

REAL_BVH = (
    "cmu_bvh/10/10_01.bvh",
    "mhad_bvh/s01/skl_s01_a01_r01.bvh",
    "accad_bvh/Female1/Female1_D6_CartWheel.bvh",
    "bandai_bvh/dataset-1/dataset-1_bow_active_001.bvh",
)
REAL_ASFAMC = (
    ("cmu_asfamc/01/01.asf", "cmu_asfamc/01/01_01.amc"),
    ("hdm05_asfamc/bd/HDM_bd.asf", "hdm05_asfamc/bd/HDM_bd_depositFloorR_001_120.amc"),
)
NUMBERS = (b"1e308", b"-1e309", b"nan", b"inf", b"-inf", b"1e-300", b"9" * 400, b"0", b"-0",
           b"1e6", b"1e7", b"0x10", b"1_0", b"\xc2\xb2", b"", b"4e-5", b"2")
KEYWORDS = (b"{", b"}", b"JOINT x", b"End Site", b"ROOT r", b"MOTION", b"HIERARCHY",
            b"Frames: 3", b"Frames: 99999999999999999999", b"Frame Time: 1e-300",
            b"CHANNELS 7 Xrotation", b"OFFSET 1 2", b":bonedata", b":hierarchy", b"begin",
            b"end", b"dof rx rx", b"root", b":units", b"length 0", b"1", b"2", b"\x00",
            b"\xef\xbb\xbf", b"\xfc", b"\r", b"#", b":RADIANS")


def _cut_bvh(text: bytes) -> bytes:
    lines = text.split(b"\n")
    motion = next(i for i, line in enumerate(lines) if line.strip().upper() == b"MOTION")
    return b"\n".join(
        [*lines[:motion + 1], b"Frames: %d" % FRAMES, lines[motion + 2],
         *lines[motion + 3:motion + 3 + FRAMES]]
    ) + b"\n"


def _cut_amc(text: bytes) -> bytes:
    lines = text.split(b"\n")
    starts = [i for i, line in enumerate(lines) if line.strip().isdigit()]
    return b"\n".join(lines[:starts[FRAMES]]) + b"\n"


# ------------------------------------------------------------------------- mutations

Mutation = Callable[[bytes, np.random.Generator], bytes]


def flip_bytes(data: bytes, rng: np.random.Generator) -> bytes:
    out = bytearray(data)
    for _ in range(rng.integers(1, 9)):
        out[rng.integers(len(out))] = int(rng.integers(256))
    return bytes(out)


def truncate(data: bytes, rng: np.random.Generator) -> bytes:
    return data[: rng.integers(len(data))]


def huge_number(data: bytes, rng: np.random.Generator) -> bytes:
    words = data.split(b" ")
    numeric = [i for i, w in enumerate(words) if w.strip().lstrip(b"-").replace(b".", b"")
               .isdigit()]
    if not numeric:
        return data
    for _ in range(rng.integers(1, 4)):
        words[numeric[rng.integers(len(numeric))]] = NUMBERS[rng.integers(len(NUMBERS))]
    return b" ".join(words)


def perturb_numbers(data: bytes, rng: np.random.Generator) -> bytes:
    words = data.split(b" ")
    for _ in range(rng.integers(1, 30)):
        k = int(rng.integers(len(words)))
        if words[k].replace(b".", b"").replace(b"-", b"").isdigit():
            words[k] = b"%.4f" % rng.uniform(-500.0, 500.0)
    return b" ".join(words)


def respace(data: bytes, rng: np.random.Generator) -> bytes:
    spaces = (b"\t", b"   ", b" \t ")
    data = data.replace(b" ", spaces[rng.integers(len(spaces))])
    return data.replace(b"\n", b"\r\n") if rng.random() < 0.5 else data


def duplicate_lines(data: bytes, rng: np.random.Generator) -> bytes:
    lines = data.split(b"\n")
    start = int(rng.integers(len(lines)))
    stop = min(len(lines), start + int(rng.integers(1, 60)))
    at = int(rng.integers(len(lines)))
    return b"\n".join(lines[:at] + lines[start:stop] * int(rng.integers(1, 4)) + lines[at:])


def delete_lines(data: bytes, rng: np.random.Generator) -> bytes:
    lines = data.split(b"\n")
    start = int(rng.integers(len(lines)))
    return b"\n".join(lines[:start] + lines[start + int(rng.integers(1, 8)):])


def stray_keyword(data: bytes, rng: np.random.Generator) -> bytes:
    lines = data.split(b"\n")
    for _ in range(rng.integers(1, 4)):
        at = int(rng.integers(len(lines) + 1))
        lines.insert(at, KEYWORDS[rng.integers(len(KEYWORDS))])
    return b"\n".join(lines)


def deep_nesting(data: bytes, rng: np.random.Generator) -> bytes:
    depth = int(rng.choice([MAX_DEPTH - 8, MAX_DEPTH, MAX_DEPTH + 1, 1200]))
    if b"HIERARCHY" in data:
        at = data.find(b"JOINT")
        if at < 0:
            return data
        chain = b"".join(b"JOINT d%d\n{\nOFFSET 0 1 0\nCHANNELS 1 Xrotation\n" % k
                         for k in range(depth))
        return data[:at] + chain + b"}\n" * depth + data[at:]
    bones = b"".join(b"begin\nname d%d\ndirection 0 1 0\nlength 1\naxis 0 0 0 XYZ\nend\n" % k
                     for k in range(depth))
    links = b"".join(b"%s d%d\n" % (b"root" if k == 0 else b"d%d" % (k - 1), k)
                     for k in range(depth))
    return _insert_after(_insert_after(data, b":bonedata", bones), b":hierarchy", links, b"begin")


def _insert_after(data: bytes, *marks_and_text: bytes) -> bytes:
    """``data`` with the last argument inserted after the line holding the marks in turn."""
    *marks, text = marks_and_text
    at = 0
    for mark in marks:
        at = data.find(mark, at)
        if at < 0:
            return data
    end = data.find(b"\n", at)
    return data if end < 0 else data[:end + 1] + text + data[end + 1:]


def wide_hierarchy(data: bytes, rng: np.random.Generator) -> bytes:
    count = int(rng.choice([MAX_JOINTS // 2, MAX_JOINTS, 4 * MAX_JOINTS]))
    at = data.find(b"JOINT")
    if at < 0:
        return data
    return data[:at] + b"".join(b"JOINT w%d { OFFSET 1 0 0 }\n" % k for k in range(count)) + \
        data[at:]


MUTATIONS: tuple[Mutation, ...] = (
    flip_bytes, truncate, huge_number, perturb_numbers, respace, duplicate_lines, delete_lines,
    stray_keyword, deep_nesting, wide_hierarchy,
)


def mutate(data: bytes, rng: np.random.Generator) -> bytes:
    """One or two mutations, chosen at random."""
    for _ in range(rng.integers(1, 3)):
        data = MUTATIONS[rng.integers(len(MUTATIONS))](data, rng)
    return data


# ------------------------------------------------------------------------- the checks


def _write(path: Path, data: bytes, rng: np.random.Generator) -> Path:
    if rng.random() < 0.15:
        path = path.with_name(path.name + ".gz")
        data = gzip.compress(data, compresslevel=1)
        if rng.random() < 0.3:
            data = flip_bytes(data, rng)
    path.write_bytes(data)
    return path


def _check_motion(motion) -> None:
    assert np.isfinite(motion.rotations).all() and np.isfinite(motion.root_positions).all()
    assert len(motion.skeleton.joint_names) <= MAX_JOINTS
    assert int(motion.skeleton.depths().max()) < MAX_DEPTH


def _load(path: Path, **options) -> str:
    try:
        _check_motion(load_clip(path, **options))
    except MocapFormatError as error:
        assert str(error).startswith(str(error.path))
        return "refused"
    return "loaded"


def _stream(data: bytes, rng: np.random.Generator) -> None:
    stream = BvhStream(name="tcp://fuzz:1")
    chunk = int(rng.choice([7 if len(data) < 1 << 14 else 509, 4096, 1 << 16]))
    for start in range(0, len(data), chunk):
        for event in stream.feed(data[start:start + chunk]):
            assert isinstance(event, StreamSkeleton | StreamFrame | MocapFormatError)
            if isinstance(event, StreamFrame):
                assert np.isfinite(event.rotations).all()


def run_cases(seeds: list[Seed], cases: range, folder: Path) -> dict[str, int]:
    """Cases ``cases`` (each seeded by its number) of mutated seeds; returns counts of
    outcomes per format."""
    outcomes = dict.fromkeys(
        (f"{kind} {result}" for kind in ("bvh", "asfamc") for result in ("loaded", "refused")), 0)
    for case in cases:
        rng = np.random.default_rng(case)
        name, first, second = seeds[case % len(seeds)]
        began = time.monotonic()
        case_dir = folder / f"c{case % 64}"
        case_dir.mkdir(exist_ok=True)
        if second is None:
            data = mutate(first, rng)
            result = _load(_write(case_dir / "clip.bvh", data, rng))
            if case % 2:
                _stream(data, rng)
        else:
            asf, amc = first, second
            if rng.random() < 0.5:
                asf = mutate(asf, rng)
            if rng.random() < 0.7 or asf == first:
                amc = mutate(amc, rng)
            asf_path = _write(case_dir / "skel.asf", asf, rng)
            result = _load(_write(case_dir / "clip.amc", amc, rng), skeleton=asf_path)
        for path in case_dir.iterdir():
            path.unlink()
        spent = time.monotonic() - began
        assert spent < CASE_BUDGET_S, f"case {case} ({name}) took {spent:.1f} s"
        key = f"{'bvh' if second is None else 'asfamc'} {result}"
        outcomes[key] += 1
    return outcomes


def make_synthetic_seeds() -> list[Seed]:
    """The synthetic BVH and ASF/AMC of ``conftest.py``, `FRAMES` frames each."""
    return [
        ("synthetic.bvh", bvh_text(bvh_values(FRAMES)).encode(), None),
        ("synthetic.asf", ASF_TEXT.encode(), amc_text(amc_values(FRAMES)).encode()),
    ]


def read_real_seeds(data_dir: Path) -> list[Seed]:
    """`REAL_BVH` and `REAL_ASFAMC` of the data folder, cut to `FRAMES` frames."""
    seeds: list[Seed] = [
        (name, _cut_bvh((data_dir / name).read_bytes()), None) for name in REAL_BVH
    ]
    seeds += [
        (asf, (data_dir / asf).read_bytes(), _cut_amc((data_dir / amc).read_bytes()))
        for asf, amc in REAL_ASFAMC
    ]
    return seeds


def slow_cases(first: int, last: int, folder: Path) -> dict[str, int]:
    """Cases ``first .. last - 1`` of the slow campaign, over every seed: the outcomes'
    counts and the peak memory's growth, KiB."""
    seeds = make_synthetic_seeds() + read_real_seeds(find_data_dir())
    start_kib = peak_kib()
    outcomes = run_cases(seeds, range(first, last), folder)
    return {**outcomes, "grown_kib": peak_kib() - start_kib}


@pytest.fixture
def synthetic_seeds() -> list[Seed]:
    return make_synthetic_seeds()


@pytest.fixture(scope="module")
def real_seeds(data_dir: Path) -> list[Seed]:
    return read_real_seeds(data_dir)


def test_the_seeds_load(synthetic_seeds, real_seeds, tmp_path):
    for name, first, second in synthetic_seeds + real_seeds:
        if second is None:
            path = tmp_path / "seed.bvh"
            path.write_bytes(first)
            assert load_clip(path).frames == FRAMES, name
        else:
            (tmp_path / "seed.asf").write_bytes(first)
            path = tmp_path / "seed.amc"
            path.write_bytes(second)
            assert load_clip(path, skeleton=tmp_path / "seed.asf").frames == FRAMES, name


def test_fuzz_synthetic_quick(synthetic_seeds, tmp_path):
    outcomes = run_cases(synthetic_seeds, range(QUICK_CASES), tmp_path)
    assert sum(outcomes.values()) == QUICK_CASES
    assert all(outcomes.values()), outcomes


def test_fuzz_real_quick(real_seeds, tmp_path):
    outcomes = run_cases(real_seeds, range(QUICK_CASES), tmp_path)
    assert sum(outcomes.values()) == QUICK_CASES


@pytest.mark.slow
def test_fuzz_slow(data_dir, tmp_path):
    """`SLOW_CASES` cases, split over the cores (`tests.campaign`); ``data_dir`` skips (or
    fails) here, before the workers, when the data folder is missing."""
    outcomes = totals(in_workers(__name__, "slow_cases", SLOW_CASES, tmp_path))
    assert sum(outcomes.values()) == SLOW_CASES
    assert all(count > 100 for count in outcomes.values()), outcomes
