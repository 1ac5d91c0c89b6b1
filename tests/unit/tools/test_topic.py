"""``topic`` helpers without a bus: field selection, rendering, CSV, rate statistics."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.messages import Match, Pose
from tools.topic import FieldError, RateMeter, csv_line, render, select_field


def _pose(joints: int = 3) -> Pose:
    rotations = np.zeros((joints, 4))
    rotations[:, 0] = 1.0
    return Pose(skeleton="abcd", clip="02_01", frame=7, time_ns=58_333_333,
                root_position=np.array([0.5, -1.25, 0.9]), rotations=rotations)


def test_select_field_walks_attributes_and_indices() -> None:
    pose = _pose()
    assert select_field(pose, "frame") == 7
    assert select_field(pose, "root_position.1") == -1.25
    np.testing.assert_array_equal(select_field(pose, "rotations.2"), [1.0, 0.0, 0.0, 0.0])


@pytest.mark.parametrize(
    ("path", "match"),
    [
        ("frames", "Pose has no field 'frames'; it has: skeleton, clip, frame"),
        ("root_position.3", "'3' is not an index of a sequence of length 3"),
        ("root_position.x", "'x' is not an index"),
        ("frame.0", "'0' cannot be taken from a int"),
    ],
)
def test_select_field_errors_name_what_exists(path: str, match: str) -> None:
    with pytest.raises(FieldError, match=match):
        select_field(_pose(), path)


def test_render_small_arrays_in_full_and_large_ones_summarised() -> None:
    text = render(_pose(joints=5), full=False)
    lines = text.splitlines()
    assert lines[:4] == ["skeleton: abcd", "clip: 02_01", "frame: 7", "time_ns: 58333333"]
    assert lines[4] == "root_position: [0.5, -1.25, 0.9]"
    assert lines[5] == "rotations: <array (5, 4) float64: 1.0, 0.0, 0.0, ..., min 0.0, max 1.0>"
    full = render(_pose(joints=5), full=True).splitlines()
    assert full[5] == "rotations: [" + ", ".join(["[1.0, 0.0, 0.0, 0.0]"] * 5) + "]"


def test_render_long_tuples_and_strings_that_need_quotes() -> None:
    match = Match(clip="live: take 1", frame=3, time_ns=0,
                  motions=tuple(f"m{i}" for i in range(10)), labels=("a",) * 10,
                  subjects=("s",) * 10,
                  scores=np.arange(10, dtype=np.float32), spans=np.zeros((10, 2), np.int32))
    lines = render(match, full=False).splitlines()
    assert lines[0] == "clip: 'live: take 1'"
    assert lines[5] == "motions: [m0, m1, m2, ... (10 items)]"


def test_csv_line_flattens_fields_in_order() -> None:
    assert csv_line(_pose(joints=1)) == "abcd,02_01,7,58333333,0.5,-1.25,0.9,1.0,0.0,0.0,0.0"
    assert csv_line(select_field(_pose(), "root_position")) == "0.5,-1.25,0.9"


def test_rate_meter_statistics() -> None:
    meter = RateMeter(window=100)
    assert meter.stats() is None
    for i in range(121):
        meter.add(10.0 + i / 120 + (0.001 if i % 2 else 0.0))
    stats = meter.stats()
    assert stats is not None
    assert stats.window == 100
    assert stats.rate_hz == pytest.approx(120.0, rel=1e-3)
    assert stats.min_s == pytest.approx(1 / 120 - 0.001)
    assert stats.max_s == pytest.approx(1 / 120 + 0.001)
    assert stats.std_s == pytest.approx(0.001)
    assert str(stats).startswith("average rate: 120.")


def test_rate_meter_rejects_an_empty_window() -> None:
    with pytest.raises(ValueError, match="`window` must be >= 1, got 0"):
        RateMeter(window=0)
