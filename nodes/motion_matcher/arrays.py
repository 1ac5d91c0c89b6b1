"""Boundary checks shared by the matcher's numeric core: feature sequences in, contiguous
float64 out, with errors that name the argument and its shape."""

from __future__ import annotations

import numpy as np


def as_sequence(name: str, value: object, *, width: int | None = None) -> np.ndarray:
    """`value` as a C-contiguous ``(frames, D)`` float64 array of finite values, at least one
    frame and one dimension; `width` (when given) is the required ``D``.

    Raises
    ------
    ValueError
        If the array is not 2-D, is empty, has the wrong width or holds NaN or infinity.
    """
    array = np.ascontiguousarray(value, dtype=np.float64)
    if array.ndim != 2:
        raise ValueError(f"{name} must be 2-D (frames, D), got shape {array.shape}")
    if array.shape[0] < 1 or array.shape[1] < 1:
        raise ValueError(f"{name} must have at least one frame and one dimension, "
                         f"got shape {array.shape}")
    if width is not None and array.shape[1] != width:
        raise ValueError(f"trailing dimension of {name} must be {width}, got shape {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} must be finite, got NaN or infinity")
    return array


def check_band(band: int | None) -> int:
    """The band half-width as an int, ``-1`` for no band."""
    if band is None:
        return -1
    if isinstance(band, bool) or not isinstance(band, int | np.integer):
        raise TypeError(f"`band` must be an int or None, got {type(band).__name__}")
    if band < 0:
        raise ValueError(f"`band` must be >= 0 or None, got {band}")
    return int(band)
