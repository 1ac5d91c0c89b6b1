"""Where the tools find real mocap: the folder named by ``TORQUEMATCH_DATA``."""

from __future__ import annotations

import os
from pathlib import Path

DATA_VARIABLE = "TORQUEMATCH_DATA"


class DataError(ValueError):
    """The mocap data folder is missing or incomplete."""


def data_dir() -> Path:
    """The mocap folder from ``$TORQUEMATCH_DATA`` (it must hold ``labels.csv``)."""
    value = os.environ.get(DATA_VARIABLE, "")
    if not value:
        raise DataError(f"{DATA_VARIABLE} is not set; point it at a mocap folder (for this "
                        "repository's checkout, ../shared/data; `make demo` sets it)")
    path = Path(value)
    if not (path / "labels.csv").is_file():
        raise DataError(f"{DATA_VARIABLE}={value}: no labels.csv there")
    return path
