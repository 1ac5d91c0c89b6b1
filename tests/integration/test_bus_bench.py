"""``torquematch bench bus`` runs its processes (a `Node` subscriber among them) and prints
the figures as JSON (a smoke test with tiny phases; the figures themselves are for people
to read, not asserted)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


@pytest.mark.parametrize("options", [[], ["--transport", "ipc", "--pin"]])
def test_bench_bus_prints_json_figures(options: list[str]) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "tools.cli", "bench", "bus", "--seconds", "0.2", "--count",
         "50", "--rate", "500", "--rounds", "1", "--joints", "5", *options],
        capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert report["joints"] == 5 and report["rounds"] == 1
    assert report["transport"] == ("ipc" if options else "tcp loopback")
    [size] = report["frame_bytes"]          # one frame a pose: topic, envelope, arrays
    assert size > len("/bench/pose") + (5 * 4 + 3) * 8
    for codec in (report["codec"], report["codec_after"]):
        assert 0 < codec["encode_us"] < 1000 and 0 < codec["decode_us"] < 1000
    for path in ("node", "raw_pyzmq", "raw_pyzmq_via_bus"):
        figures = report[path]
        assert figures["poses_per_s"] > 0 and figures["received"] > 0
        assert figures["lost"] == figures["sent"] - figures["received"] >= 0
        assert figures["latency_us"]["samples"] == 50
        assert 0 < figures["latency_us"]["p50"] <= figures["latency_us"]["p99"]
    counters = report["node"]["counters"]           # a real Node's callbacks got them
    assert counters["received"] >= report["node"]["received"] + 50
    assert counters["malformed"] == counters["errors"] == counters["rejected"] == 0
    assert report["p50_latency_ratio_via_bus"] > 0 and report["throughput_ratio_via_bus"] > 0
    assert set(report["targets"]) == {"poses_per_s", "throughput_ratio_via_bus_min",
                                      "p50_latency_ratio_via_bus_max", "throughput_met",
                                      "latency_met", "nothing_lost"}
