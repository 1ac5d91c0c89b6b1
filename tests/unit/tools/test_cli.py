"""Bad input to any verb: one line on stderr naming what is wrong, exit status 2, no
traceback."""

from __future__ import annotations

from pathlib import Path

import pytest

from tools import cli


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["topic", "echo", "/x", "--bus", "nonsense"],
         "torquematch topic: error: --bus: bus spec 'nonsense': expected 'PUB,SUB'"),
        (["topic", "hz", "/x", "--bus", "tcp://192.0.2.1:1,tcp://192.0.2.1:2"],
         "torquematch topic: error: --bus: bus publish endpoint: tcp://192.0.2.1:1 is not a "
         "loopback or ipc endpoint"),
        (["bag", "play", "{tmp}/garbage.mcap", "--bus", "x"], "torquematch bag: error: --bus:"),
        (["bag", "info", "{tmp}/garbage.mcap"], "bag info: {tmp}/garbage.mcap is not an MCAP "
                                                 "file"),
        (["bag", "play", "{tmp}/garbage.mcap"], "bag play: {tmp}/garbage.mcap is not an MCAP "
                                                 "file"),
        (["bag", "info", "/dev/zero"], "bag info: /dev/zero is not an MCAP file"),
        (["bag", "play", "{tmp}/absent.mcap"], "bag play: {tmp}/absent.mcap does not exist"),
        (["bag", "record", "-o", "{tmp}/no/such/dir.mcap"], "bag record: cannot create"),
        (["bag", "record", "-o", "{tmp}/x.mcap", "--bus", "x"], "torquematch bag: error: --bus"),
        (["features", "{tmp}/absent.bvh", "-o", "{tmp}/o.npz"],
         "torquematch features: error: [Errno 2] No such file or directory"),
        (["features", "{tmp}/bad.bvh", "-o", "{tmp}/o.npz"],
         "torquematch features: error: {tmp}/bad.bvh:4: expected a MOTION line"),
        (["features", "{tmp}/bad.bvh"], "torquematch features: error: nothing to do"),
        (["launch", "{tmp}/absent.launch.yaml"], "error: {tmp}/absent.launch.yaml: launch: "
                                                 "cannot read"),
        (["launch", "{tmp}"], "error: {tmp}: launch: cannot read {tmp}: not a regular file"),
        (["bench", "knn", "--db", "{tmp}"], "bench knn: --db: {tmp}: not a database"),
        (["topic", "echo", "/x", "--bus", "tcp://127.0.0.1:1,tcp://127.0.0.1:2,curve={tmp}"],
         "torquematch topic: error: {tmp}/server.key: cannot read CURVE certificate"),
        (["bag", "record", "-o", "{tmp}/x.mcap", "--bus",
          "tcp://127.0.0.1:1,tcp://127.0.0.1:2,curve={tmp}"],
         "torquematch bag: error: {tmp}/server.key: cannot read CURVE certificate"),
        (["bench", "match", "--db", "{tmp}"], "bench match: --db: {tmp}: not a database"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(
    argv: list[str], expected: str, tmp_path: Path, capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("TORQUEMATCH_BUS", raising=False)
    (tmp_path / "garbage.mcap").write_bytes(b"not an mcap file at all" * 4)
    (tmp_path / "bad.bvh").write_text("HIERARCHY\nROOT x\n{\n", encoding="utf-8")
    words = [word.format(tmp=tmp_path) for word in argv]
    assert cli.main(words) == 2
    err = capsys.readouterr().err
    assert err.startswith(expected.format(tmp=tmp_path)), err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["topic", "echo", ""], "torquematch topic echo: error: argument TOPIC: expected an "
                                "absolute name like /mocap/pose of at most 4096 chars, got str "
                                "''"),
        (["topic", "hz", "pose"], "torquematch topic hz: error: argument TOPIC: expected an "
                                  "absolute name"),
        (["bag", "record", "-o", "x.mcap", "/ok", "pose"],
         "torquematch bag record: error: argument TOPIC: expected an absolute name"),
        (["bag", "play", "x.mcap", "--topic", "pose"],
         "torquematch bag play: error: argument --topic: expected an absolute name"),
    ],
)
def test_a_topic_that_is_no_topic_name_is_a_usage_error(
    argv: list[str], expected: str, capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit) as exited:
        cli.main(argv)
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert err.splitlines()[-1].startswith(expected), err
    assert "Traceback" not in err


def test_a_bad_bus_in_the_environment_is_one_line(capsys: pytest.CaptureFixture[str],
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TORQUEMATCH_BUS", "junk")
    assert cli.main(["topic", "list", "--duration", "0.1"]) == 2
    assert capsys.readouterr().err == (
        "torquematch topic: error: TORQUEMATCH_BUS: bus spec 'junk': expected 'PUB,SUB' or "
        "'PUB,SUB,curve=DIR'\n")
