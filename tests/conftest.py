"""Shared fixtures: the real mocap folder, found through ``TORQUEMATCH_DATA``.

Where the folder is absent, tests that need it skip with the reason; when
``TORQUEMATCH_REQUIRE_DATA=1`` (as ``.ci/run`` sets) its absence fails them instead.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

import pytest


def find_data_dir() -> Path:
    """The shared mocap folder, or a skip (a failure when required) saying why not; for a
    campaign's workers too (`tests.campaign`), which have no fixtures."""
    value = os.environ.get("TORQUEMATCH_DATA", "")
    path = Path(value) if value else None
    if path is not None and (path / "labels.csv").is_file():
        return path
    reason = (
        f"TORQUEMATCH_DATA={value!r} holds no labels.csv"
        if value
        else "TORQUEMATCH_DATA is not set; point it at the shared mocap folder"
    )
    if os.environ.get("TORQUEMATCH_REQUIRE_DATA") == "1":
        pytest.fail(f"real mocap data required: {reason}", pytrace=False)
    pytest.skip(reason)


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The shared mocap folder (with labels.csv and manifest.csv)."""
    return find_data_dir()


def read_labelled_clips(data_dir: Path) -> list[dict[str, str]]:
    """Rows of labels.csv: one per motion clip (file, subject, clip_id, class, ...)."""
    with open(data_dir / "labels.csv", newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


@pytest.fixture(scope="session")
def labelled_clips(data_dir: Path) -> list[dict[str, str]]:
    """Rows of labels.csv (`read_labelled_clips`)."""
    return read_labelled_clips(data_dir)
