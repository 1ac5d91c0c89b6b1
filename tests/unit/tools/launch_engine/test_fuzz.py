"""Launch files mutated at random (from the repository's own, the README's example and the
alias and size cases): each resolves, or is refused with ``LaunchError`` lines of the
documented form, within a time bound; nothing else escapes. A few hundred cases by default,
``FUZZ_SLOW_CASES`` in the slow run (split over the cores, `tests.campaign`)."""

from __future__ import annotations

import random
import re
import shutil
import time
from pathlib import Path

import pytest

from tests.campaign import in_workers, peak_kib, totals
from tools.launch_engine import LaunchError, load
from tools.launch_engine.limits import MAX_FILE_BYTES

ROOT = Path(__file__).resolve().parents[4]
PACKAGES = {"mocap_streamer", "torque_estimator", "index_server", "motion_matcher"}
FAST_CASES = 300
FUZZ_SLOW_CASES = 10_000
CASE_SECONDS = 5.0
PROBLEM = re.compile(r"\S.*?(:\d+)?: \S.*?: .+", re.DOTALL)
"""``file[:line]: entity[: attribute 'x']: message``."""

_ALIASES = "launch:\n- node: &n {exec: mocap_streamer}\n- node: *n\n"
_RECURSIVE = "launch: &a\n- group: {children: *a}\n"
_DEEP = "launch:\n- node: {exec: mocap_streamer, x: " + "[" * 200 + "]" * 200 + "}\n"
_TOKENS = ["&a ", "*a", "[", "]", "{", "}", ": ", "- ", "\n", "\n  ", "\t",
           "!!python/name:os.system ", "!!binary ", "$(var clip)", "$(env HOME)", "$(", ")",
           "'", '"', "#", "%YAML 1.1\n",
           "---\n", "...\n", "<<: ", "? ", "|\n", ">\n", "1e999", "0x", "~", "\x00", "\u2028",
           "\ufeff", "9" * 5000, "- include: {file: /dev/zero}\n",
           "- include: {file: demo.launch.yaml}\n", "- group: {children: []}\n"]


def _seeds() -> list[bytes]:
    files = sorted((ROOT / "launch").glob("*.launch.yaml"))
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    example = readme.split("The dialect:\n\n```yaml\n", 1)[1].split("```", 1)[0]
    texts = [path.read_text(encoding="utf-8") for path in files]
    texts += [example, _ALIASES, _RECURSIVE, _DEEP]
    return [text.encode("utf-8") for text in texts]


def _arguments(data: bytes) -> dict[str, str]:
    """Values for the required arguments of the launch files here that ``data`` declares
    (an argument a file does not declare is refused)."""
    given = {"clip": "a.amc", "db": "/db"}
    return {name: value for name, value in given.items()
            if re.search(rb"name: " + name.encode() + rb"\b", data)}


def _mutate(data: bytes, rng: random.Random) -> bytes:
    out = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        kind = rng.randrange(6)
        at = rng.randrange(len(out) + 1)
        if kind == 0 and out:
            out[min(at, len(out) - 1)] ^= 1 << rng.randrange(8)
        elif kind == 1:
            out[at:at] = rng.choice(_TOKENS).encode("utf-8")
        elif kind == 2:
            del out[at:at + rng.randint(1, 40)]
        elif kind == 3:
            lines = bytes(out).split(b"\n")
            line = rng.choice(lines)
            lines.insert(rng.randrange(len(lines) + 1), line * rng.randint(1, 3))
            out = bytearray(b"\n".join(lines))
        elif kind == 4:
            out = out[:at]
        else:
            end = min(len(out), at + rng.randint(1, 200))
            out[at:at] = out[at:end] * rng.randint(1, 50)
    return bytes(out[:MAX_FILE_BYTES + 100])


def cases(first: int, last: int, tmp_path: Path) -> dict[str, int]:
    """Cases ``first .. last - 1`` (each seeded by its number), checked one by one: how many
    resolved, how many were refused, and the peak memory's growth, KiB."""
    for path in (ROOT / "launch").glob("*.launch.yaml"):
        shutil.copy(path, tmp_path / path.name)
    seeds = _seeds()
    environ = {"HOME": "/home/x"}
    target = tmp_path / "case.launch.yaml"
    start_kib = peak_kib()
    resolved = refused = 0
    for case in range(first, last):
        rng = random.Random(case)
        data = _mutate(rng.choice(seeds), rng)
        target.write_bytes(data)
        started = time.monotonic()
        try:
            load(target, arguments=_arguments(data), environ=environ, packages=PACKAGES)
            resolved += 1
        except LaunchError as error:
            refused += 1
            for problem in error.problems:
                assert PROBLEM.fullmatch(str(problem)), (case, str(problem))
        took = time.monotonic() - started
        assert took < CASE_SECONDS, f"case {case} took {took:.1f} s"
    grown_kib = peak_kib() - start_kib
    return {"resolved": resolved, "refused": refused, "grown_kib": grown_kib}


def _check(reports: list[dict[str, int]], count: int) -> None:
    counts = totals(reports)
    assert counts["resolved"] > count // 20 and counts["refused"] > count // 4, counts


def test_mutated_launch_files_resolve_or_are_refused_cleanly(tmp_path: Path) -> None:
    _check([cases(0, FAST_CASES, tmp_path)], FAST_CASES)


@pytest.mark.slow
def test_mutated_launch_files_many(tmp_path: Path) -> None:
    """`FUZZ_SLOW_CASES` cases, split over the cores (`tests.campaign`)."""
    _check(in_workers(__name__, "cases", FUZZ_SLOW_CASES, tmp_path), FUZZ_SLOW_CASES)
