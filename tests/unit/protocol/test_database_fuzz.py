"""Damaged databases: every mutation of the manifest, the motions table or a matrix's
header is refused with `DatabaseError` naming the file, or opens as a database whose
build parameters the tools can use; no other exception escapes `open_database`."""

from __future__ import annotations

import json
import random
import shutil
from pathlib import Path

import numpy as np
import pytest

from protocol.database import (
    BUILD_NUMBERS,
    MANIFEST,
    MOTIONS,
    Database,
    DatabaseError,
    open_database,
)
from tests.unit.nodes.index_server.conftest import synthetic_db

__all__ = ["synthetic_db"]  # the session fixture, imported for this module

CASES = 600
ODD_VALUES = [None, True, 0, -1, 1e308, float("nan"), "x", "", [], {}, [1, [2]], {"a": 1},
              2**70, "zero-phase", "log"]
ODD_BYTES = [b",", b"\n", b'"', b"-1", b"nan", b"\xff\xfe", b"1e999", b"\r", b"\x00"]


def _mutated_json(value: object, rng: random.Random) -> object:
    """``value`` with one member deleted or replaced, at a random depth."""
    if isinstance(value, dict | list) and value and rng.random() < 0.8:
        key = rng.choice(list(value)) if isinstance(value, dict) else rng.randrange(len(value))
        roll = rng.random()
        if roll < 0.15:
            del value[key]
        elif roll < 0.5:
            value[key] = rng.choice(ODD_VALUES)
        else:
            value[key] = _mutated_json(value[key], rng)
        return value
    return rng.choice(ODD_VALUES)


def _mutated_bytes(data: bytes, rng: random.Random, edits: int) -> bytes:
    """``data`` with ``edits`` random byte flips, deletions and insertions."""
    out = bytearray(data)
    for _ in range(edits):
        at, roll = rng.randrange(len(out)), rng.random()
        if roll < 0.4:
            out[at] = rng.randrange(256)
        elif roll < 0.6:
            del out[at:at + rng.randint(1, 50)]
        elif roll < 0.8:
            out[at:at] = rng.randbytes(rng.randint(1, 20))
        else:
            out[at:at] = rng.choice(ODD_BYTES)
    return bytes(out)


def _damage(source: Path, target: Path, case: int) -> str:
    """A copy of database ``source`` at ``target`` with one file damaged; which one."""
    rng = random.Random(case)
    shutil.copytree(source, target)
    kind = rng.choice(["manifest", "manifest bytes", "motions", "matrix header"])
    if kind == "manifest":
        manifest = json.loads((source / MANIFEST).read_text(encoding="utf-8"))
        (target / MANIFEST).write_text(json.dumps(_mutated_json(manifest, rng)),
                                       encoding="utf-8")
    elif kind == "manifest bytes":
        (target / MANIFEST).write_bytes(
            _mutated_bytes((source / MANIFEST).read_bytes(), rng, rng.randint(1, 8)))
    elif kind == "motions":
        (target / MOTIONS).write_bytes(
            _mutated_bytes((source / MOTIONS).read_bytes(), rng, rng.randint(1, 8)))
    else:
        matrix = (source / "T10.npy").read_bytes()
        (target / "T10.npy").write_bytes(_mutated_bytes(matrix[:128], rng, 2) + matrix[128:])
    return kind


def _usable(db: Database) -> None:
    """What the tools read of an opened database works."""
    build = db.manifest["build"]
    assert all(float(build[key]) > 0 for key in BUILD_NUMBERS)
    assert isinstance(build["body"], str) and db.filter and db.scaling and db.subjects
    assert all(np.isfinite(m.rate_hz) and m.rate_hz > 0 for m in db.motions)
    for matrix in db.features.values():
        assert matrix.shape[0] == db.rows
        matrix[-1:].sum()


@pytest.mark.filterwarnings("ignore:Reading `.npy` or `.npz` file required additional header")
def test_damaged_databases_are_refused_or_usable(synthetic_db: Database,
                                                 tmp_path: Path) -> None:
    outcomes: dict[str, int] = {}
    for case in range(CASES):
        target = tmp_path / f"case-{case}"
        kind = _damage(synthetic_db.path, target, case)
        try:
            db = open_database(target)
        except DatabaseError as error:
            assert str(target) in str(error), error
            outcome = "refused"
        else:
            _usable(db)
            outcome = "opened"
        outcomes[f"{kind} {outcome}"] = outcomes.get(f"{kind} {outcome}", 0) + 1
        shutil.rmtree(target)
    assert all(outcomes.get(f"{kind} refused", 0) > 20 for kind in (
        "manifest", "manifest bytes", "motions", "matrix header")), outcomes
    assert sum(outcomes.values()) == CASES
