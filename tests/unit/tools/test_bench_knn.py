"""The augmentation of ``bench knn``: mirroring is an involution that swaps left and right,
time warping keeps the ends, the plan reaches the asked size, and held-out subjects stay
out of the augmented database."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from protocol.messages import FEATURE_SETS
from tests.unit.nodes.index_server.conftest import write_synthetic
from tools.bench_knn import augmentation_plan, build_augmented, mirror, time_warp


@pytest.mark.parametrize("name", list(FEATURE_SETS))
def test_mirror_twice_is_the_identity_and_swaps_left_and_right(name: str) -> None:
    x = np.random.default_rng(1).normal(size=(7, FEATURE_SETS[name])).astype(np.float32)
    once = mirror(name, x)
    assert not np.array_equal(once, x)
    np.testing.assert_array_equal(mirror(name, once), x)
    if name in ("T5", "T10"):
        np.testing.assert_array_equal(once[:, 0], x[:, 1])      # lwrist <- rwrist
        np.testing.assert_array_equal(once[:, 4], x[:, 4])      # head stays
    if name == "P30":
        np.testing.assert_array_equal(once[:, 0:3], x[:, 3:6] * [1, -1, 1])


def test_time_warp_keeps_the_first_frame_and_the_pace() -> None:
    x = np.arange(20, dtype=np.float32)[:, None] * [1.0, 2.0]
    slow = time_warp(x.astype(np.float32), 0.5)
    assert len(slow) == 39 and slow[0, 0] == 0 and slow[-1, 0] == 19
    np.testing.assert_allclose(np.diff(slow[:, 1]), 1.0)


def test_augmented_database_has_the_size_and_leaves_out_the_held_out(tmp_path: Path) -> None:
    synthetic_db = write_synthetic(tmp_path / "db", [60, 90, 45, 120, 80, 70])
    plan = augmentation_plan(list(synthetic_db.motions), 10_000, seed=0)
    assert len(plan) > len(synthetic_db.motions)
    aug = build_augmented(synthetic_db, {"s1"}, 10_000, tmp_path / "aug", seed=0)
    assert aug.rows == 10_000
    assert "s1" not in aug.subjects and set(aug.subjects) == {"s0", "s2", "s3"}
    assert "augment" in aug.manifest["build"]["augmentation"]
