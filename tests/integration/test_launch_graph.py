"""A launch file written inline, really run: group namespace, include with arguments,
remapping and parameters reach the node process; output lines carry the node's name; Ctrl-C
stops it all, also when launch was started with SIGINT ignored."""

from __future__ import annotations

import itertools
import textwrap
from pathlib import Path

import pytest

from protocol.bus import Subscriber
from protocol.endpoints import BusEndpoints
from protocol.messages import Pose
from tools.launch_engine.testing import Command, free_bus, wait_until_gone

CLIP = "hdm05_asfamc/bd/HDM_bd_depositFloorR_001_120.amc"


@pytest.mark.parametrize("sigint_ignored", [False, True])
def test_namespace_include_remap_and_params_reach_the_node(
    tmp_path: Path, data_dir: Path, sigint_ignored: bool,
) -> None:
    (tmp_path / "parts").mkdir()
    (tmp_path / "parts" / "streamer.launch.yaml").write_text(textwrap.dedent("""\
        launch:
        - arg: {name: clip}
        - arg: {name: rate, default: "30"}
        - node:
            exec: mocap_streamer
            name: streamer
            param:
            - {name: clip, value: $(var clip)}
            - {name: rate, value: $(var rate)}
            - {name: loop, value: true}
            remap:
            - {from: /mocap/pose, to: /demo/pose}
        """))
    main = tmp_path / "main.launch.yaml"
    main.write_text(textwrap.dedent("""\
        launch:
        - arg: {name: clip}
        - group:
            namespace: demo
            children:
            - include:
                file: parts/streamer.launch.yaml
                arg: [{name: clip, value: $(var clip)}]
        """))
    bus = free_bus()
    with Subscriber(BusEndpoints.parse(bus), ["/demo/pose", "/mocap/pose"]) as poses, \
            Command("launch", str(main), f"clip:={data_dir / CLIP}", "--bus", bus,
                    sigint_ignored=sigint_ignored) as launch:
        launch.wait_for_line(r"launched 1 node\(s\)", timeout=20)
        received = [poses.receive(timeout_s=15) for _ in range(40)]
        children = launch.descendants()
        launch.interrupt()
        assert launch.wait(5) == 0, launch.stderr
    assert wait_until_gone(children, 0.5) == []
    assert all(item is not None for item in received), launch.stderr
    assert {item.topic for item in received if item is not None} == {"/demo/pose"}
    assert {item.header.source for item in received if item is not None} == {"/demo/streamer"}
    first = received[0]
    assert first is not None and isinstance(first.message, Pose)
    stamps = [item.message.time_ns for item in received if item is not None]
    steps = [b - a for a, b in itertools.pairwise(stamps) if b > a]  # a loop restarts at 0
    assert steps and all(abs(step - 1e9 / 30) <= 1 for step in steps)  # the include's rate
    assert any(line.startswith("[demo/streamer] ") for line in launch.lines("err"))
