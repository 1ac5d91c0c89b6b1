"""``bag`` helpers without a bus: the playback schedule, and ``info`` on real bag files."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from protocol.bagfile import BagMessage, BagWriter
from tools import bag
from tools.bag import Pacer


def test_pacer_keeps_recorded_intervals_scaled_by_rate() -> None:
    pacer = Pacer(rate=2.0, start_ns=1_000)
    dues = [pacer.due(t) for t in (5_000_000, 5_000_000, 7_000_000, 15_000_000)]
    assert dues == [1_000, 1_000, 1_001_000, 5_001_000]
    assert pacer.last_due_ns == 5_001_000


def test_pacer_never_schedules_before_the_start() -> None:
    pacer = Pacer(rate=1.0, start_ns=0)
    pacer.due(100)
    assert pacer.due(50) == 0


def _bag(path: Path, count: int) -> None:
    with BagWriter(path) as writer:
        for i in range(count):
            writer.write(BagMessage(topic="/mocap/pose", message_type="Pose", version=1,
                                    frames=(b"h", b"p" * 100), log_time_ns=10**18 + i * 10**7,
                                    publish_time_ns=10**18, sequence=i))


def test_info_of_a_whole_and_of_a_cut_bag(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "a.mcap"
    _bag(path, 101)
    assert bag.main(argparse.Namespace(bag_verb="info", file=str(path))) == 0
    out = capsys.readouterr().out
    assert "complete:  yes" in out
    assert "duration:  1.000 s" in out
    assert "messages:  101" in out
    assert "/mocap/pose      101 msgs  [Pose v1], 100.00/s" in out
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:5000])
    assert bag.main(argparse.Namespace(bag_verb="info", file=str(cut))) == 0
    out = capsys.readouterr().out
    assert "complete:  no: bag ends early at byte" in out


def test_info_of_something_else(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "x.mcap"
    path.write_text("not a bag")
    assert bag.main(argparse.Namespace(bag_verb="info", file=str(path))) == 2
    assert "is not an MCAP file" in capsys.readouterr().err
