"""Length units (named, numeric, inferred from the skeleton's height) and frame rates."""

from __future__ import annotations

import pytest

from nodes.mocap_streamer.units import (
    UNIT_SCALES,
    infer_scale,
    rate_from_frame_time,
    unit_scale,
)


@pytest.mark.parametrize(
    ("units", "scale"),
    [
        ("m", 1.0), ("metres", 1.0), ("CM", 0.01), ("centimeters", 0.01), ("mm", 0.001),
        ("inches", 0.0254), ("in", 0.0254), ("cmu", 0.0254 / 0.45), (0.05, 0.05), ("0.02", 0.02),
        (2, 2.0),
    ],
)
def test_unit_scale(units, scale):
    assert unit_scale(units) == pytest.approx(scale)


@pytest.mark.parametrize(
    ("units", "error", "match"),
    [
        ("furlong", ValueError, "`units` must be one of m, cm, mm, in, cmu"),
        (0.0, ValueError, "`units` must be > 0 metres per file unit, got 0.0"),
        (float("inf"), ValueError, "must be > 0"),
        (True, TypeError, "`units` must be a unit name or a number"),
        ([1], TypeError, "got list"),
    ],
)
def test_unit_scale_errors(units, error, match):
    with pytest.raises(error, match=match):
        unit_scale(units)


@pytest.mark.parametrize("name", list(UNIT_SCALES))
@pytest.mark.parametrize("height_m", [1.2, 1.5, 1.7, 2.0, 2.4])
def test_units_inferred_from_height(name, height_m):
    scale = UNIT_SCALES[name]
    assert infer_scale(None, height_m / scale) == scale


def test_given_units_win_and_bad_heights_fail():
    assert infer_scale("mm", 170.0) == 0.001
    with pytest.raises(ValueError, match=r"x\.bvh: cannot infer the length unit"):
        infer_scale(None, 0.0, source="x.bvh")


@pytest.mark.parametrize(
    ("frame_time", "rate"),
    [(0.0333333, 30.0), (0.00833333, 120.0), (0.00208333, 480.0), (0.04, 25.0), (0.03, 100 / 3)],
)
def test_rate_from_frame_time(frame_time, rate):
    assert rate_from_frame_time(frame_time) == pytest.approx(rate, rel=1e-12)
