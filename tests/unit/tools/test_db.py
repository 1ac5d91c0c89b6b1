"""``torquematch db build/info`` on a few short real clips (linked from TORQUEMATCH_DATA
into a temporary folder), plus a malformed file: layout, labels, cache reuse, failure
reporting, --strict, the filter recorded, and a build killed midway."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from protocol.database import DatabaseError, open_database
from protocol.messages import FEATURE_SETS
from tools.cli import main as cli

CLIPS = (
    "bandai_bvh/dataset-1/dataset-1_dash_normal_001.bvh",
    "bandai_bvh/dataset-1/dataset-1_walk_normal_002.bvh",
    "hdm05_asfamc/bk/HDM_bk_hopBothLegs1hops_020_120.amc",
)


@pytest.fixture
def data(data_dir: Path, tmp_path: Path) -> Path:
    """A data folder of three short clips (and the HDM05 skeleton), labels for them, and a
    malformed BVH file that is labelled too."""
    folder = tmp_path / "data"
    with open(data_dir / "labels.csv", newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        rows = [r for r in reader if r["file"] in CLIPS]
        fields = reader.fieldnames
    assert len(rows) == len(CLIPS)
    for clip in CLIPS:
        (folder / clip).parent.mkdir(parents=True, exist_ok=True)
        (folder / clip).symlink_to(data_dir / clip)
    (folder / "hdm05_asfamc/bk/HDM_bk.asf").symlink_to(data_dir / "hdm05_asfamc/bk/HDM_bk.asf")
    (folder / "broken").mkdir()
    (folder / "broken/bad.bvh").write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0\n",
                                           encoding="utf-8")
    rows.append({**rows[0], "file": "broken/bad.bvh", "clip_id": "bad", "subject": "nobody"})
    with open(folder / "labels.csv", "w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    return folder


def build(data: Path, out: Path, cache: Path, *extra: str) -> int:
    return cli(["db", "build", str(data), "-o", str(out), "--cache", str(cache), "--jobs", "2",
                "--no-progress", *extra])


def test_build_writes_every_clip_reports_the_bad_one_and_reuses_the_cache(
        data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, cache = tmp_path / "db", tmp_path / "cache"
    assert build(data, out, cache) == 0
    err = capsys.readouterr().err
    assert "broken/bad.bvh" in err and "1 failed" in err and "0 from cache" in err
    db = open_database(out)
    assert [m.file for m in db.motions] == sorted(CLIPS)
    assert db.filter == "zero-phase" and db.scaling == "log"
    assert db.manifest["build"]["failed"] == 1
    assert db.manifest["failures"][0]["file"] == "broken/bad.bvh"
    assert {m.subject for m in db.motions} == {"bandai_unknown_actor", "hdm05_bk"}
    with open(data / "labels.csv", newline="", encoding="utf-8") as handle:
        labelled = {r["file"]: (r["clip_id"], r["class"]) for r in csv.DictReader(handle)}
    assert all(labelled[m.file] == (m.name, m.label) for m in db.motions)
    for name, dim in FEATURE_SETS.items():
        matrix = db.features[name]
        assert isinstance(matrix, np.memmap) and matrix.dtype == np.float32
        assert matrix.shape == (db.rows, dim) and np.all(np.isfinite(matrix))
    assert sum(m.frames for m in db.motions) == db.rows > 30
    first = {name: np.array(db.features[name]) for name in FEATURE_SETS}

    assert build(data, out, cache) == 0
    err = capsys.readouterr().err
    assert f"{len(CLIPS)} from cache, 1 computed" in err     # failures are retried
    again = open_database(out)
    for name in FEATURE_SETS:
        assert np.array_equal(np.asarray(again.features[name]), first[name])

    (data / "broken/bad.bvh").unlink()
    labels = (data / "labels.csv").read_text(encoding="utf-8").splitlines()
    (data / "labels.csv").write_text("\n".join(x for x in labels if "broken" not in x) + "\n",
                                     encoding="utf-8")
    assert build(data, out, cache) == 0
    assert "0 failed, 3 from cache, 0 computed" in capsys.readouterr().err
    stamp = (out / "manifest.json").stat().st_mtime_ns
    assert build(data, out, cache) == 0
    assert "is up to date (3 clips unchanged" in capsys.readouterr().err
    assert (out / "manifest.json").stat().st_mtime_ns == stamp

    assert cli(["db", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"motions    {len(CLIPS)}" in text and "filter     zero-phase" in text
    assert f"frames     {db.rows} at 30 Hz" in text and "failed     0 of 3 clips" in text


def test_causal_build_is_recorded_and_does_not_reuse_zero_phase_results(
        data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cache = tmp_path / "cache"
    assert build(data, tmp_path / "zp", cache) == 0
    assert build(data, tmp_path / "causal", cache, "--filter", "causal") == 0
    assert "0 from cache" in capsys.readouterr().err
    zp, causal = open_database(tmp_path / "zp"), open_database(tmp_path / "causal")
    assert causal.filter == "causal" and causal.rows == zp.rows
    assert not np.allclose(np.asarray(causal.features["T30"]), np.asarray(zp.features["T30"]))


def test_strict_stops_and_leaves_the_previous_database(
        data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, cache = tmp_path / "db", tmp_path / "cache"
    labels = tmp_path / "good.csv"
    lines = (data / "labels.csv").read_text(encoding="utf-8").splitlines()
    labels.write_text("\n".join(line for line in lines if "broken" not in line) + "\n",
                      encoding="utf-8")
    assert build(data, out, cache, "--labels", str(labels)) == 0
    before = (out / "manifest.json").read_bytes()
    assert build(data, out, cache, "--strict") == 1
    assert "broken/bad.bvh" in capsys.readouterr().err
    assert (out / "manifest.json").read_bytes() == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".db.")]


@pytest.mark.parametrize("kind", ["file", "folder"])
def test_an_output_that_is_no_database_is_refused_before_any_work(
        kind: str, data: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    out, cache = tmp_path / "notes", tmp_path / "cache"
    if kind == "file":
        out.write_text("mine", encoding="utf-8")
    else:
        out.mkdir()
        (out / "mine.txt").write_text("mine", encoding="utf-8")
    assert build(data, out, cache) == 2
    assert [r.getMessage() for r in caplog.records if r.levelname == "ERROR"] == [
        f"{out}: exists and is not a database; not replacing it"]
    assert not cache.exists() or not any(cache.iterdir())
    assert (out.read_text(encoding="utf-8") if kind == "file"
            else (out / "mine.txt").read_text(encoding="utf-8")) == "mine"


def test_a_build_killed_midway_leaves_the_previous_database_whole(
        data: Path, tmp_path: Path) -> None:
    """SIGKILL once the new database is being written beside the old one (a causal build,
    so a build that got through would change the manifest)."""
    out, cache = tmp_path / "db", tmp_path / "cache"
    assert build(data, out, cache) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    process = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "db", "build", str(data), "-o", str(out),
         "--cache", str(cache), "--jobs", "1", "--no-progress", "--filter", "causal"],
        start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        end = time.monotonic() + 60
        while not list(tmp_path.glob(".db.building-*")) and process.poll() is None:
            assert time.monotonic() < end, "the build never started writing"
            time.sleep(0.001)
        os.killpg(process.pid, signal.SIGKILL)
        process.wait(timeout=10)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(timeout=10)
    assert process.returncode == -signal.SIGKILL       # killed, not finished
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert open_database(out).filter == "zero-phase"


def test_open_database_names_the_broken_file(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "db"
    assert build(data, out, tmp_path / "cache") == 0
    np.save(out / "T30.npy", np.zeros((3, 30), dtype=np.float32))
    with pytest.raises(DatabaseError, match=r"T30\.npy: expected \(\d+, 30\) float32"):
        open_database(out)
    (out / "manifest.json").write_text("{", encoding="utf-8")
    with pytest.raises(DatabaseError, match=r"manifest\.json"):
        open_database(out)
    (out / "manifest.json").write_text("[" * 100_000 + "]" * 100_000, encoding="utf-8")
    with pytest.raises(DatabaseError, match=r"manifest\.json: nests arrays or objects too"):
        open_database(out)
    with pytest.raises(DatabaseError, match="not a database"):
        open_database(tmp_path)
    with pytest.raises(DatabaseError, match=r"T30\.npy: not a database \(a database is a folder\)"):
        open_database(out / "T30.npy")


def test_the_cache_key_follows_the_pipeline_code(tmp_path: Path, monkeypatch) -> None:
    from tools import db

    package = tmp_path / "fake_pipeline"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "dynamics.py").write_text("GRAVITY = 9.81\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(db, "PIPELINE_PACKAGES", ("fake_pipeline",))
    before = db.pipeline_fingerprint()
    assert db.pipeline_fingerprint() == before
    (package / "dynamics.py").write_text("GRAVITY = 9.80665\n")
    edited = db.pipeline_fingerprint()
    assert edited != before
    assert db.software_versions()["pipeline"] == edited


def test_clip_files_walks_any_depth_without_following_folder_links(tmp_path: Path) -> None:
    """Deeper than Python's recursion limit, with a link back to the top (a loop for any
    walk that follows it) and files that are no clips."""
    from tools.db import clip_files

    deep = tmp_path
    for _ in range(sys.getrecursionlimit() + 200):  # (mkdir(parents=True) recurses)
        deep = deep / "a"
        deep.mkdir()
    (deep / "walk.BVH").write_text("x", encoding="utf-8")
    (deep / "notes.txt").write_text("x", encoding="utf-8")
    (tmp_path / "a" / "loop").symlink_to(tmp_path, target_is_directory=True)
    (tmp_path / "top.amc").write_text("x", encoding="utf-8")
    (tmp_path / "linked.bvh").symlink_to(deep / "walk.BVH")
    try:
        found = clip_files(tmp_path)
    finally:  # bottom up: shutil.rmtree, hence pytest's clean-up, recurses
        (tmp_path / "a" / "loop").unlink()
        for file in deep.iterdir():
            file.unlink()
        while deep != tmp_path:
            deep.rmdir()
            deep = deep.parent
    assert found == sorted([f"{'a/' * (sys.getrecursionlimit() + 200)}walk.BVH", "linked.bvh",
                            "top.amc"]), [f[-40:] for f in found]


@pytest.mark.parametrize(("body", "message"), [
    (b"a.bvh,s1,c1\n", r"labels\.csv:2: expected 4 fields"),
    (b"a.bvh,s1,c1,walk,extra\n", r"labels\.csv:2: expected 4 fields"),
    (b",s1,c1,walk\n", r"labels\.csv:2: empty field 'file'"),
    (b"../../etc/a.bvh,s1,c1,walk\n", r"labels\.csv:2: file '\.\./\.\./etc/a\.bvh' is not a "
                                      r"path inside the data folder"),
    (b"/etc/a.bvh,s1,c1,walk\n", r"labels\.csv:2: file '/etc/a\.bvh' is not a path inside"),
    (b'"' + b"x" * 200_000 + b'",s1,c1,walk\n', r"labels\.csv: field larger than field limit"),
    (b"a.bvh,s\xff,c1,walk\n", r"'utf-8' codec can't decode"),
])
def test_a_bad_labels_file_is_a_value_error_naming_file_and_line(
        tmp_path: Path, body: bytes, message: str) -> None:
    from tools.db import read_labels

    labels = tmp_path / "labels.csv"
    labels.write_bytes(b"file,subject,clip_id,class\n" + body)
    with pytest.raises(ValueError, match=message):
        read_labels(labels)
