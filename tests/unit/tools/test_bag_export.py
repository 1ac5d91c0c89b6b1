"""``bag export --foxglove``: a bag of synthetic traffic to a Foxglove MCAP file, read back
with ``mcap`` and decoded with the Foxglove protobuf schemas it carries."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from nodes.foxglove_bridge.testing import humanoid, protobuf_class, random_pose
from nodes.mocap_streamer import forward_kinematics
from protocol.bagfile import BagMessage, BagWriter
from protocol.codec import encode
from protocol.messages import Features, Match, Message, Status
from tools.cli import main as cli

POSES, FEATURES, MATCHES = 24, 6, 3
T0 = 1_700_000_000 * 10**9


def _write(writer: BagWriter, topic: str, msg: Message, seq: int, t: int) -> None:
    frames = encode(msg, seq=seq, stamp_ns=t, source="/test")
    writer.write(BagMessage(topic=topic, message_type=msg.TYPE, version=msg.VERSION,
                            frames=tuple(bytes(f) for f in frames), log_time_ns=t + 1000,
                            publish_time_ns=t, sequence=seq))


def _bag(path: Path) -> list:
    skeleton = humanoid()
    rng = np.random.default_rng(2)
    poses = [random_pose(skeleton, rng, frame=k, yaw=0.1 * k) for k in range(POSES)]
    with BagWriter(path) as writer:
        _write(writer, "/mocap/skeleton", skeleton, 0, T0)
        for k, pose in enumerate(poses):
            t = T0 + (k + 1) * 8_333_333
            _write(writer, "/mocap/pose", pose, k, t)
            if k % 4 == 3:
                _write(writer, "/features", Features(
                    skeleton=pose.skeleton, clip="test", frame=k // 4, time_ns=pose.time_ns,
                    com=np.zeros(3), torques=np.full((10, 3), 0.5), positions=np.zeros((10, 3)),
                    rotations=np.zeros((10, 3)), contact_force=np.array([0.0, 0.0, 9.81 * 1.5]),
                    residual=np.zeros(6)), k // 4, t + 10**6)
            if k % 8 == 7:
                _write(writer, "/matches", Match(
                    clip="test", frame=k // 4, time_ns=pose.time_ns, pose_stamp_ns=t,
                    features_stamp_ns=t + 10**6, motions=("a", "b"), labels=("x", "y"),
                    subjects=("s", "t"), scores=np.array([0.25, 0.5], np.float32),
                    spans=np.array([[0, 3], [1, 4]], np.int32)), k // 8, t + 3 * 10**6)
        _write(writer, "/status", Status(node="/n", pid=1, uptime_s=1.0, received=0, sent=0,
                                         dropped=0, malformed=0, state="running", detail=""),
               0, T0 + 10**9)
        writer.write(BagMessage(topic="/mocap/pose", message_type="Pose", version=1,
                                frames=(b"\x93garbage",), log_time_ns=T0 + 2 * 10**9,
                                publish_time_ns=T0, sequence=99))
    return poses


def _read(path: Path) -> dict[str, list]:
    topics: dict[str, list] = {}
    classes: dict[int, type] = {}
    with open(path, "rb") as handle:
        for schema, channel, message in make_reader(handle).iter_messages():
            if channel.message_encoding == "protobuf":
                if schema.id not in classes:
                    classes[schema.id] = protobuf_class(schema.name, schema.data)
                decoded = classes[schema.id].FromString(message.data)
            else:
                assert channel.message_encoding == "json"
                decoded = json.loads(message.data)
            topics.setdefault(channel.topic, []).append((message.log_time, decoded))
    return topics


def test_the_export_holds_one_scene_per_pose_and_plots_per_features_and_match(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag, out = tmp_path / "session.mcap", tmp_path / "session.foxglove.mcap"
    poses = _bag(bag)
    assert cli(["bag", "export", str(bag), "--foxglove", "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert "malformed, skipped" in err
    topics = _read(out)
    counts = {topic: len(items) for topic, items in topics.items()}
    assert counts == {"/viewer/scene": POSES, "/viewer/tf": POSES, "/viewer/grf": FEATURES,
                      "/viewer/torques": FEATURES, "/viewer/match": MATCHES,
                      "/viewer/latency": MATCHES}
    skeleton = humanoid()
    for k, (log_time, update) in enumerate(topics["/viewer/scene"]):
        assert log_time == T0 + (k + 1) * 8_333_333 + 1000  # the bag message's log time
        performer = next(e for e in update.entities if e.id == "performer")
        got = np.array([[s.pose.position.x, s.pose.position.y, s.pose.position.z]
                        for s in performer.spheres])
        expected, _ = forward_kinematics(skeleton, poses[k].root_position[None],
                                         poses[k].rotations[None])
        np.testing.assert_allclose(got, expected[0], atol=1e-3)
    assert all(m["vertical_bw"] == pytest.approx(1.5) for _, m in topics["/viewer/grf"])
    assert all(m["match_ms"] == pytest.approx(3.0) for _, m in topics["/viewer/latency"])
    assert [m["d1"] for _, m in topics["/viewer/match"]] == [0.25] * MATCHES


def test_bag_info_describes_the_export(tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    bag, out = tmp_path / "session.mcap", tmp_path / "out.mcap"
    _bag(bag)
    assert cli(["bag", "export", str(bag), "--foxglove", "-o", str(out)]) == 0
    capsys.readouterr()
    assert cli(["bag", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"messages:  {2 * POSES + 2 * FEATURES + 2 * MATCHES}" in text
    assert "not a torquematch bag" in text
    for line in (f"/viewer/scene  {POSES:>7} msgs  [foxglove.SceneUpdate protobuf]",
                 f"/viewer/grf  {FEATURES:>7} msgs  [torquematch.GroundForce json]"):
        assert " ".join(line.split()) in " ".join(text.split())


def test_an_existing_output_needs_force_and_a_format_is_required(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag, out = tmp_path / "session.mcap", tmp_path / "out.mcap"
    _bag(bag)
    out.write_bytes(b"keep")
    assert cli(["bag", "export", str(bag), "--foxglove", "-o", str(out)]) == 2
    assert "exists; use --force" in capsys.readouterr().err
    assert out.read_bytes() == b"keep"
    assert cli(["bag", "export", str(bag), "--foxglove", "-o", str(out), "--force"]) == 0
    with pytest.raises(SystemExit) as exited:
        cli(["bag", "export", str(bag), "-o", str(out)])
    assert exited.value.code == 2
    assert "--foxglove" in capsys.readouterr().err


def test_a_file_that_is_not_a_bag_is_refused(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    notbag = tmp_path / "x.mcap"
    notbag.write_bytes(b"not an mcap file at all")
    assert cli(["bag", "export", str(notbag), "--foxglove", "-o", str(tmp_path / "o.mcap")]) == 2
    assert "x.mcap is not an MCAP file" in capsys.readouterr().err


def test_a_cut_bag_exports_what_it_holds_and_exits_1(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag, out = tmp_path / "session.mcap", tmp_path / "out.mcap"
    _bag(bag)
    data = bag.read_bytes()
    bag.write_bytes(data[: len(data) * 2 // 3])
    assert cli(["bag", "export", str(bag), "--foxglove", "-o", str(out)]) == 1
    assert "exported the messages before it" in capsys.readouterr().err
    assert out.is_file()


def test_with_a_database_the_export_shows_the_match_figure(
        tmp_path: Path, data_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from nodes.mocap_streamer import load_clip, resample
    from protocol.database import Motion, write_database
    from protocol.messages import FEATURE_SETS

    clip = "cmu_asfamc/01/01_01.amc"
    frames = resample(load_clip(data_dir / clip), 30.0).frames
    motions = [Motion(name=name, file=clip, subject=f"subject_{name}", label=f"label_{name}",
                      first_row=i * frames, frames=frames, rate_hz=30.0)
               for i, name in enumerate(("a", "b"))]
    write_database(tmp_path / "db", motions=motions, parts=[
        {n: np.zeros((frames, d), np.float32) for n, d in FEATURE_SETS.items()}] * 2,
        manifest={"build": {"rate_hz": 30.0, "filter": "causal", "mass_kg": 70.0,
                            "body": "canonical", "cutoff_hz": 6.0, "data_dir": str(data_dir)},
                  "scaling": "standard", "software": {}})
    bag, out = tmp_path / "session.mcap", tmp_path / "out.mcap"
    _bag(bag)
    assert cli(["bag", "export", str(bag), "--foxglove", "-o", str(out), "--db",
                str(tmp_path / "db")]) == 0
    scenes = [update for _, update in _read(out)["/viewer/scene"]]
    first_match = 7  # the first Match follows pose 7
    for k, update in enumerate(scenes):
        ids = [e.id for e in update.entities]
        if k <= first_match:
            assert ids == ["performer"] and [d.id for d in update.deletions] == ["match"]
        else:
            assert ids == ["performer", "match"]
            label = update.entities[1].texts[0].text
            assert label.startswith("label_a · subject_a · S 0.25 · a #"), label
            assert len(update.entities[1].spheres) == 38  # the CMU skeleton, end sites too


def test_an_unreadable_database_is_refused_before_writing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag, out = tmp_path / "session.mcap", tmp_path / "out.mcap"
    _bag(bag)
    assert cli(["bag", "export", str(bag), "--foxglove", "-o", str(out), "--db",
                str(tmp_path / "no-db")]) == 2
    assert f"--db {tmp_path / 'no-db'}" in capsys.readouterr().err
    assert not out.exists()
