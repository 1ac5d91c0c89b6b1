"""A fuzz campaign's cases split over worker processes, one per core.

``in_workers("tests.unit.x.test_y", "cases", 10_000, tmp_path)`` runs ``cases(first, last,
directory) -> dict`` of that module over contiguous ranges of case numbers, each range in
a fresh Python process with a directory of its own, and returns the workers' reports (JSON
on their last line of output). A case that fails fails its worker, and the test with the
worker's standard error. Each case is seeded by its number, so a split runs exactly the
cases one process would. A worker reports its peak memory's growth (`peak_kib` before and
after) as ``grown_kib``; `totals` sums the reports' counts, checking that growth.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
MAX_GROWN_KIB = 200 * 1024
"""Largest growth of a campaign's peak memory, KiB, in any one process."""
WORKER = ("import json, sys\n"
          "from importlib import import_module\n"
          "from pathlib import Path\n"
          "cases = getattr(import_module(sys.argv[1]), sys.argv[2])\n"
          "print(json.dumps(cases(int(sys.argv[3]), int(sys.argv[4]), Path(sys.argv[5]))))")


def in_workers(module: str, function: str, cases: int, directory: Path, *,
               workers: int | None = None, timeout_s: float = 600.0) -> list[dict[str, Any]]:
    """The reports of ``module.function`` over cases ``0 .. cases - 1`` (module docstring)."""
    count = max(1, min(workers or os.cpu_count() or 1, cases))
    bounds = [cases * k // count for k in range(count + 1)]
    running = []
    try:
        for k in range(count):
            folder = directory / f"worker-{k}"
            folder.mkdir()
            running.append(subprocess.Popen(
                [sys.executable, "-c", WORKER, module, function, str(bounds[k]),
                 str(bounds[k + 1]), str(folder)],
                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        reports = []
        for k, worker in enumerate(running):
            out, err = worker.communicate(timeout=timeout_s)
            assert worker.returncode == 0, (
                f"cases {bounds[k]}-{bounds[k + 1] - 1} failed:\n{err[-4000:]}")
            reports.append(json.loads(out.splitlines()[-1]))
        return reports
    finally:
        for worker in running:
            if worker.poll() is None:
                worker.kill()
                worker.communicate(timeout=10)


def peak_kib() -> int:
    """This process's peak resident memory so far, KiB (a worker reports its growth over
    the campaign as ``grown_kib``, which `totals` checks)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def totals(reports: list[dict[str, int]]) -> dict[str, int]:
    """The reports' counts summed, once each one's peak memory (``grown_kib``) is checked
    against `MAX_GROWN_KIB`."""
    for report in reports:
        assert report["grown_kib"] < MAX_GROWN_KIB, f"peak memory grew by {report['grown_kib']} KiB"
    return {key: sum(report[key] for report in reports) for key in reports[0]
            if key != "grown_kib"}
