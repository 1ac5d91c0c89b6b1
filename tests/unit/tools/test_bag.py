"""``bag`` helpers without a bus: the playback schedule, and ``info`` on real bag files."""

from __future__ import annotations

import argparse
import re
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


def test_a_stamp_that_jumps_is_not_waited_for_and_timing_goes_on_from_before_it() -> None:
    pacer = Pacer(rate=1.0, start_ns=0)
    ms = 10**6
    flipped = 20 * ms + 2**40  # bit 40 of one log_time: 18 minutes later
    dues, jumps = [], []
    for stamp in (0, 10 * ms, flipped, 30 * ms, 40 * ms):
        dues.append(pacer.due(stamp))
        jumps.append(pacer.jump_ns)
    assert dues == [0, 10 * ms, 10 * ms, 30 * ms, 40 * ms]
    assert jumps == [0, 0, flipped - 10 * ms, 0, 0]
    backwards = Pacer(rate=1.0, start_ns=0)
    assert [backwards.due(t) for t in (2**41, 2**41 + ms, 5 * ms, 2**41 + 2 * ms)] == [
        0, ms, ms, 2 * ms]


def test_a_pause_in_the_recording_is_skipped_once_then_timing_goes_on() -> None:
    pacer = Pacer(rate=2.0, start_ns=0)
    s = 10**9
    dues = [pacer.due(t) for t in (0, s, 100 * s, 101 * s, 102 * s)]
    assert dues == [0, s // 2, s // 2, s, 3 * s // 2]


def _bag(path: Path, count: int) -> None:
    with BagWriter(path, chunk_bytes=1024) as writer:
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
    assert re.search(r"checksums: CRC-32 on every chunk \(\d+\)", out)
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
