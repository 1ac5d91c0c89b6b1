"""Length units of mocap files and frame rates: given, read from the file, or inferred.

A ``units`` option is a name of `UNIT_SCALES` (``m``, ``cm``, ``mm``, ``in``, ``cmu``, with
aliases such as ``metres`` or ``inches``) or a positive number of metres per file unit.
ASF files state their unit (``:units length 0.45`` -> metres = value * 0.0254 / 0.45, the CMU
unit); BVH files do not, so `infer_scale` picks the unit that makes the skeleton's standing
height (`motion.standing_height`) most plausible for a human: the candidate whose height is
closest, in ratio, to `TYPICAL_HEIGHT_M`. Neighbouring candidates are at least a factor 2.2
apart (inch and CMU unit), so a skeleton between 1.15 and 2.5 m tall gets the right unit.
"""

from __future__ import annotations

import math
from pathlib import Path

from .errors import MocapFormatError

UNIT_SCALES: dict[str, float] = {
    "m": 1.0,
    "cm": 0.01,
    "mm": 0.001,
    "in": 0.0254,
    "cmu": 0.0254 / 0.45,
}
"""Metres per file unit of each named unit (``cmu``: CMU/Acclaim ASF units, 1/0.45 inch)."""

_ALIASES = {
    "metre": "m", "metres": "m", "meter": "m", "meters": "m",
    "centimetre": "cm", "centimetres": "cm", "centimeter": "cm", "centimeters": "cm",
    "millimetre": "mm", "millimetres": "mm", "millimeter": "mm", "millimeters": "mm",
    "inch": "in", "inches": "in",
}
_INFERRED = ("m", "cm", "mm", "in", "cmu")

TYPICAL_HEIGHT_M = 1.7
"""The human height unit inference aims for, metres."""


def unit_scale(units: str | float) -> float:
    """Metres per file unit for a ``units`` option (a unit name or a positive number).

    Raises
    ------
    ValueError
        For an unknown name or a number that is not finite and positive.
    TypeError
        For anything else.
    """
    if isinstance(units, bool):
        raise TypeError(f"`units` must be a unit name or a number, got {units!r}")
    if isinstance(units, int | float):
        if not (math.isfinite(units) and units > 0):
            raise ValueError(f"`units` must be > 0 metres per file unit, got {units}")
        return float(units)
    if not isinstance(units, str):
        raise TypeError(f"`units` must be a unit name or a number, got {type(units).__name__}")
    key = units.strip().lower()
    key = _ALIASES.get(key, key)
    if key in UNIT_SCALES:
        return UNIT_SCALES[key]
    try:
        return unit_scale(float(key))
    except ValueError:
        raise ValueError(
            f"`units` must be one of {', '.join(UNIT_SCALES)} or metres per unit, got {units!r}"
        ) from None


def infer_scale(
    units: str | float | None, height: float, *, source: Path | str = "<skeleton>"
) -> float:
    """Metres per file unit: from ``units`` when given, else inferred from ``height``.

    ``height`` is the skeleton's `motion.standing_height` in file units.

    Raises
    ------
    ValueError
        For a bad ``units``.
    MocapFormatError
        When ``units`` is None and ``height`` is not positive.
    """
    if units is not None:
        return unit_scale(units)
    if not (math.isfinite(height) and height > 0):
        raise MocapFormatError(
            source, None,
            f"cannot infer the length unit of a skeleton of height {height}; "
            "pass units (e.g. units='cm')",
        )
    return min(
        (UNIT_SCALES[name] for name in _INFERRED),
        key=lambda scale: abs(math.log(height * scale / TYPICAL_HEIGHT_M)),
    )


def rate_from_frame_time(frame_time: float) -> float:
    """Frame rate, Hz, of a BVH ``Frame Time``; snapped to an integer within 1e-4 relative.

    ``0.0333333`` s gives 30 Hz, ``0.00208333`` s 480 Hz (files round the frame time).
    """
    rate = 1.0 / frame_time
    nearest = round(rate)
    return float(nearest) if nearest > 0 and abs(rate - nearest) <= 1e-4 * rate else rate
