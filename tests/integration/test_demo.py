"""``torquematch demo`` end to end: a real clip through bus, streamer and estimator
processes, followed from outside; every pose arrives, features at 30 Hz, nothing left
running."""

from __future__ import annotations

import json
from pathlib import Path

from tools.launch_engine.testing import Command, free_bus, wait_until_gone

CLIP = "cmu_asfamc/02/02_01.amc"
"""A level walk: 343 frames at 120 Hz."""


def test_demo_streams_a_clip_and_reports(data_dir: Path) -> None:
    with Command("demo", "--clip", str(data_dir / CLIP), "--speed", "2",
                 "--bus", free_bus()) as demo:
        demo.wait_for_line(r"launched 2 node", timeout=60)
        started = demo.descendants()
        assert len(started) >= 4                 # launcher, bus, streamer, estimator
        assert demo.wait(120) == 0, demo.stderr
    summary = json.loads(demo.stdout[demo.stdout.index("{"):])
    assert summary["poses"] == 343
    assert abs(summary["feature_frames"] - 343 / 4) <= 1
    assert 1.0 <= summary["peak_vertical_grf_bw"] <= 1.8
    assert summary["median_residual_force_bw"] < 0.1
    rows = [line for line in demo.lines("out") if line[:6].strip().replace(".", "").isdigit()]
    assert rows, demo.stdout
    assert "stopped in" in demo.stderr
    assert wait_until_gone(started, 2.0) == []


def test_demo_without_data_says_what_to_set(tmp_path: Path) -> None:
    with Command("demo", env={"TORQUEMATCH_DATA": str(tmp_path)}) as demo:
        assert demo.wait(30) == 2
    assert "TORQUEMATCH_DATA" in demo.stderr and "labels.csv" in demo.stderr
