"""Launch files that would cost unbounded memory or time, or that the README's dialect
allows: each refused with file:line, or accepted, and every problem of an entity listed."""

from __future__ import annotations

import os
import textwrap
import time
from pathlib import Path

import pytest

from tools import cli
from tools.launch_engine import LaunchError, load, loads
from tools.launch_engine.limits import (
    MAX_FILE_BYTES,
    MAX_INCLUDE_DEPTH,
    MAX_INCLUDES,
    MAX_NODES,
    MAX_VALUE_CHARS,
    MAX_YAML_DEPTH,
)

PACKAGES = {"mocap_streamer", "torque_estimator", "index_server", "motion_matcher"}
ROOT = Path(__file__).resolve().parents[4]


def _problems(text: str, **kwargs: object) -> list[str]:
    kwargs.setdefault("packages", PACKAGES)
    kwargs.setdefault("environ", {})
    with pytest.raises(LaunchError) as caught:
        loads(textwrap.dedent(text), file="t.launch.yaml", **kwargs)  # type: ignore[arg-type]
    return [str(problem) for problem in caught.value.problems]


def _alias_bomb(levels: int) -> str:
    lines = ["launch:", "- node:", "    exec: mocap_streamer",
             "    a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
    lines += [f"    a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("launch: &a\n- group: {children: *a}\n",
         "t.launch.yaml:1: launch: defines the anchor '&a'; anchors and aliases are not allowed"),
        ("launch:\n- node: {exec: *x}\n", "t.launch.yaml:2: launch: uses the alias '*x'"),
        ("launch:\n- node: {exec: &e mocap_streamer}\n", "t.launch.yaml:2: launch: defines the "
                                                         "anchor '&e'"),
        (_alias_bomb(9), "t.launch.yaml:4: launch: defines the anchor '&a0'"),
        ("launch:\n- node: {exec: mocap_streamer, x: " + "[" * 10_000 + "]" * 10_000 + "}\n",
         f"t.launch.yaml:2: launch: nests collections deeper than {MAX_YAML_DEPTH} levels"),
    ],
)
def test_anchors_aliases_and_deep_nesting_are_refused_with_the_line(text: str,
                                                                     expected: str) -> None:
    started = time.monotonic()
    (problem,) = _problems(text)
    assert problem.startswith(expected)
    assert time.monotonic() - started < 2.0


def test_a_recursive_alias_exits_2_with_one_line(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "rec.launch.yaml"
    path.write_text("launch: &a\n- group: {children: *a}\n", encoding="utf-8")
    assert cli.main(["launch", str(path), "--check"]) == 2
    assert capsys.readouterr().err == (f"error: {path}:1: launch: defines the anchor '&a'; "
                                       "anchors and aliases are not allowed in launch files\n")


def test_a_file_over_the_size_limit_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "big.launch.yaml"
    path.write_text("launch:\n" + "# padding\n" * (MAX_FILE_BYTES // 10), encoding="utf-8")
    with pytest.raises(LaunchError, match=f"larger than {MAX_FILE_BYTES} bytes"):
        load(path, packages=PACKAGES, environ={})
    assert _problems("launch: []\n#" + "x" * MAX_FILE_BYTES) == [
        f"t.launch.yaml: launch: is {MAX_FILE_BYTES + 12} bytes; a launch file has at most "
        f"{MAX_FILE_BYTES}"
    ]


@pytest.mark.parametrize(("target", "reason"), [
    ("/dev/zero", "not a regular file"), ("fifo", "not a regular file"),
    ("folder", "not a regular file"), ("latin1.launch.yaml", "not UTF-8 text")])
def test_includes_of_what_is_not_a_small_text_file_are_refused(tmp_path: Path, target: str,
                                                               reason: str) -> None:
    os.mkfifo(tmp_path / "fifo")
    (tmp_path / "folder").mkdir()
    (tmp_path / "latin1.launch.yaml").write_bytes(b"launch: [] # caf\xe9\n")
    main = tmp_path / "main.launch.yaml"
    main.write_text(f"launch:\n- include: {{file: {target}}}\n", encoding="utf-8")
    with pytest.raises(LaunchError) as caught:
        load(main, packages=PACKAGES, environ={})
    (problem,) = (str(p) for p in caught.value.problems)
    assert problem.startswith(f"{main}:2: include '{target}': attribute 'file': cannot read ")
    assert problem.split("cannot read ", 1)[1].split(": ", 1)[1].startswith(reason), problem


def test_more_nodes_than_the_limit_are_refused_at_the_first_one_past_it() -> None:
    text = "launch:\n" + "".join(f"- node: {{exec: mocap_streamer, name: n{i}}}\n"
                                 for i in range(MAX_NODES + 50))
    assert _problems(text) == [
        f"t.launch.yaml:{MAX_NODES + 2}: node 'n{MAX_NODES}': is node number {MAX_NODES + 1}; "
        f"a launch graph has at most {MAX_NODES} nodes"
    ]


def test_include_depth_and_include_count_are_limited(tmp_path: Path) -> None:
    for i in range(MAX_INCLUDE_DEPTH + 2):
        (tmp_path / f"d{i}.yaml").write_text(f"launch:\n- include: {{file: d{i + 1}.yaml}}\n",
                                             encoding="utf-8")
    with pytest.raises(LaunchError) as caught:
        load(tmp_path / "d0.yaml", packages=PACKAGES, environ={})
    (problem,) = (str(p) for p in caught.value.problems)
    assert problem.startswith(f"{tmp_path / f'd{MAX_INCLUDE_DEPTH}.yaml'}:2: include ")
    assert problem.endswith(f"is nested {MAX_INCLUDE_DEPTH + 1} includes deep; the limit is "
                            f"{MAX_INCLUDE_DEPTH}")
    # ten includes of a file that includes another ten times, six levels: a million
    for i in range(6):
        (tmp_path / f"f{i}.yaml").write_text(
            "launch:\n" + f"- include: {{file: f{i + 1}.yaml}}\n" * 10, encoding="utf-8")
    (tmp_path / "f6.yaml").write_text("launch: []\n", encoding="utf-8")
    started = time.monotonic()
    with pytest.raises(LaunchError) as caught:
        load(tmp_path / "f0.yaml", packages=PACKAGES, environ={})
    assert time.monotonic() - started < 5.0
    assert str(caught.value.problems[-1]).endswith(
        f"is include number {MAX_INCLUDES + 1}; a launch description resolves at most "
        f"{MAX_INCLUDES} includes")


def test_substitutions_cannot_grow_a_value_past_the_limit() -> None:
    lines = ["launch:", "- arg: {name: a0, default: xxxxxxxxxxxxxxxx}"]
    lines += [f'- arg: {{name: a{i}, default: "$(var a{i - 1})$(var a{i - 1})"}}'
              for i in range(1, 40)]
    problems = _problems("\n".join(lines) + "\n")
    assert problems[0] == (f"t.launch.yaml:15: arg 'a13': attribute 'default': is "
                           f"{16 * 2 ** 13} characters once substituted; the limit is "
                           f"{MAX_VALUE_CHARS}")


def test_every_problem_of_a_node_is_reported() -> None:
    problems = _problems("""\
        launch:
        - node: {exec: nope, name: "a b", respawn: maybe, respawn_delay: -1}
        """)
    assert [p.split("attribute ")[1].split(":")[0] for p in problems] == [
        "'exec'", "'name'", "'respawn'", "'respawn_delay'"]
    problems = _problems("""\
        launch:
        - node:
            exec: [1]
            name: {a: 1}
            colour: red
            size: 3
            param: [{name: "x y", value: [1], extra: 1}]
        """)
    assert [p.split(": ", 1)[1] for p in problems] == [
        "node: attribute 'exec': must be a single value (a string, number or boolean)",
        "param 'x y': attribute 'name': must be a parameter name (letters, digits, '_'), "
        "got 'x y'",
        "param 'x y': attribute 'value': must be a single value (a string, number or boolean)",
        "param 'x y': attribute 'extra': is not known; param takes name, value",
        "node: attribute 'name': must be a single value (a string, number or boolean)",
        "node: attribute 'colour': is not known; node takes exec, name, namespace, param, remap, "
        "respawn, respawn_delay, if, unless",
        "node: attribute 'size': is not known; node takes exec, name, namespace, param, remap, "
        "respawn, respawn_delay, if, unless",
    ]


@pytest.mark.parametrize(
    ("value", "message"),
    [("1" * 5000, "cannot be read: Exceeds the limit"), ("2001-13-45", "cannot be read: month"),
     ("2001-01-01", "must be a string, number or boolean, got date")],
)
def test_scalars_python_cannot_build_are_errors(value: str, message: str) -> None:
    (problem,) = _problems(f"launch:\n- node: {{exec: {value}}}\n")
    assert problem.startswith("t.launch.yaml:2: node")
    assert message in problem


def test_the_readme_example_is_valid_and_group_children_follow_ros2() -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    example = readme.split("The dialect:\n\n```yaml\n", 1)[1].split("```", 1)[0]
    graph = loads(example, file=str(ROOT / "launch" / "example.launch.yaml"),
                  arguments={"clip": "a.amc"}, environ={"HOME": "/h"}, packages=PACKAGES)
    studio, replayed, *matching = graph.nodes
    assert studio.full_name == "/studio/streamer"
    assert replayed.full_name == "/b/streamer"
    assert [node.full_name for node in matching] == ["/b/estimator", "/b/index", "/b/matcher"]
    assert ("clip", "/h/clips/walk.bvh") in replayed.params
    (problem,) = _problems("""\
        launch:
        - group:
            launch:
            - node: {exec: mocap_streamer}
        """)
    assert problem == ("t.launch.yaml:3: group: attribute 'launch': a group's actions go under "
                       "'children:' (ROS 2's YAML dialect), not 'launch:'")


def test_forwarding_false_hides_outer_arguments_except_those_kept() -> None:
    text = """\
        launch:
        - arg: {{name: a, default: outer}}
        - group:
            forwarding: {forwarding}
            keep: [{{name: k, value: "$(var a)-kept"}}]
            children:
            - node: {{exec: mocap_streamer, param: [{{name: k, value: $(var k)}},
                                                     {{name: a, value: $(var a)}}]}}
        """
    kwargs = {"packages": PACKAGES, "environ": {}}
    (node,) = loads(textwrap.dedent(text.format(forwarding="true")), **kwargs).nodes  # type: ignore[arg-type]
    assert node.params == (("k", "outer-kept"), ("a", "outer"))
    (problem,) = _problems(text.format(forwarding="false"))
    assert "uses $(var a) but no argument 'a' is declared" in problem
    (problem,) = _problems("launch:\n- group: {scoped: false, forwarding: false, children: []}\n")
    assert problem == ("t.launch.yaml:2: group: attribute 'forwarding': applies to scoped groups "
                       "only; remove it or set scoped: true")
