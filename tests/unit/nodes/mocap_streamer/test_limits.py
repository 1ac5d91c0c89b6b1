"""The readers' limits: deep or wide skeletons, frame times, magnitudes, sizes, gzip bombs and
live-stream lines are refused with a `MocapFormatError` naming the file and line."""

from __future__ import annotations

import gzip
import os
import time

import numpy as np
import pytest

from nodes.mocap_streamer import MocapFormatError, load_clip, resample
from nodes.mocap_streamer.asfamc import parse_amc, parse_asf
from nodes.mocap_streamer.bvh import parse_hierarchy, parse_motion_header
from nodes.mocap_streamer.limits import (
    MAX_DEPTH,
    MAX_FILE_BYTES,
    MAX_FRAME_JOINTS,
    MAX_HEADER_BYTES,
    MAX_JOINTS,
    MAX_LINE_BYTES,
    MAX_LINES,
)
from nodes.mocap_streamer.loader import read_text
from nodes.mocap_streamer.streaming import BvhStream, StreamFrame, StreamSkeleton
from protocol.messages import SEMANTIC_JOINTS


def chain_hierarchy(depth: int) -> str:
    """A HIERARCHY whose joints form one chain ``depth`` joints long (End Site included)."""
    lines = ["HIERARCHY", "ROOT j0", "{", "OFFSET 0 0 0", "CHANNELS 2 Xposition Yposition"]
    for k in range(1, depth - 1):
        lines += [f"JOINT j{k}", "{", "OFFSET 0 1 0", "CHANNELS 1 Xrotation"]
    lines += ["End Site", "{", "OFFSET 0 1 0", "}"]
    lines += ["}"] * (depth - 1)
    return "\n".join(lines) + "\nMOTION\n"


def _line_of(text: str, needle: str) -> int:
    return next(i for i, line in enumerate(text.split("\n"), 1) if line.strip() == needle)


def test_a_1200_joint_chain_is_refused_without_recursion(tmp_path):
    hierarchy = chain_hierarchy(1200)
    text = hierarchy + "Frames: 1\nFrame Time: 0.01\n" + " ".join(["0"] * 1200) + "\n"
    path = tmp_path / "deep.bvh"
    path.write_text(text)
    assert len(text) < 64_000
    with pytest.raises(MocapFormatError) as caught:
        load_clip(path)
    assert caught.value.path == path
    assert caught.value.line == _line_of(text, f"JOINT j{MAX_DEPTH}")
    assert f"nested deeper than {MAX_DEPTH} joints" in caught.value.reason
    events = BvhStream(name="tcp://h:1").feed(text.encode())
    assert len(events) == 1 and isinstance(events[0], MocapFormatError)
    assert events[0].line == caught.value.line


def test_a_chain_at_the_depth_limit_parses():
    hierarchy, _ = parse_hierarchy(chain_hierarchy(MAX_DEPTH).split("\n"), path="x.bvh")
    assert len(hierarchy.joints) == MAX_DEPTH
    assert hierarchy.joints[-1].parent == MAX_DEPTH - 2
    with pytest.raises(MocapFormatError, match="nested deeper"):
        parse_hierarchy(chain_hierarchy(MAX_DEPTH + 1).split("\n"), path="x.bvh")


def test_too_many_joints_names_the_first_one_over():
    body = [f"JOINT k{k} {{ OFFSET 1 0 0 }}" for k in range(MAX_JOINTS + 5)]
    text = "HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\n" + "\n".join(body) + "\n}\nMOTION\n"
    with pytest.raises(MocapFormatError) as caught:
        parse_hierarchy(text.split("\n"), path="wide.bvh")
    first_over = MAX_JOINTS - 1                      # the root is joint 0
    assert caught.value.line == _line_of(text, f"JOINT k{first_over} {{ OFFSET 1 0 0 }}")
    assert f"more than {MAX_JOINTS} joints" in caught.value.reason
    hierarchy, _ = parse_hierarchy(
        text.replace("\n".join(body[first_over:]) + "\n", "").split("\n"), path="wide.bvh"
    )
    assert len(hierarchy.joints) == MAX_JOINTS


def test_a_joint_name_used_twice(synthetic):
    text = synthetic.bvh_hierarchy.replace("JOINT RightArm", "JOINT LeftArm") + "MOTION\n"
    with pytest.raises(MocapFormatError) as caught:
        parse_hierarchy(text.split("\n"), path="twice.bvh")
    assert caught.value.line == text.split("\n").index("      JOINT LeftArm", 40) + 1
    assert "joint name 'LeftArm' is used twice (first on line" in caught.value.reason


def test_joint_names_must_be_printable(synthetic):
    text = synthetic.bvh_hierarchy.replace("JOINT Spine", "JOINT Sp\x00ine") + "MOTION\n"
    with pytest.raises(MocapFormatError, match=r"printable joint name, got 'Sp\\x00ine'") as caught:
        parse_hierarchy(text.split("\n"), path="n.bvh")
    assert caught.value.line == 6
    asf = synthetic.asf_text.replace("name lfemur", "name lfe\x7fmur")
    with pytest.raises(MocapFormatError, match=r"printable bone name, got 'lfe\\x7fmur'"):
        parse_asf(asf, path="n.asf")


def test_end_joint_names_do_not_collide(synthetic):
    text = synthetic.bvh_hierarchy.replace("JOINT RightArm", "JOINT Head_end") + "MOTION\n"
    with pytest.raises(MocapFormatError, match="joint name 'Head_end' is used twice"):
        parse_hierarchy(text.split("\n"), path="e.bvh")
    asf = synthetic.asf_text.replace("name rwrist", "name lwrist_end")
    asf = asf.replace("rradius rwrist", "rradius lwrist_end")
    with pytest.raises(MocapFormatError) as caught:
        parse_asf(asf, path="e.asf")
    assert caught.value.line == _line_of(asf, "name lwrist_end") - 2
    assert "bone name lwrist_end is also the end joint of the leaf bone 'lwrist'" in str(
        caught.value
    )


@pytest.mark.parametrize("frame_time", ["1e-300", "0", "-0.01", "nan", "inf", "2", "1e-5"])
def test_frame_time_out_of_range(frame_time):
    lines = ["Frames: 2", f"Frame Time: {frame_time}"]
    with pytest.raises(MocapFormatError) as caught:
        parse_motion_header(lines, 0, path="t.bvh")
    assert caught.value.line == 2
    assert caught.value.reason == (
        f"expected a frame time from 0.0001 to 1 s, got {frame_time!r}"
    )


@pytest.mark.parametrize("frame_time", ["0.0001", "1", "0.00208333"])
def test_frame_time_in_range(frame_time):
    header = parse_motion_header(["Frames: 2", f"Frame Time: {frame_time}"], 0, path="t.bvh")
    assert header.frame_time == float(frame_time)


@pytest.mark.parametrize("count", ["²", "١", "9" * 5000, "-1", "2.0"])
def test_frame_count_must_be_plain_digits(count):
    with pytest.raises(MocapFormatError, match="expected 'Frames: <count>'") as caught:
        parse_motion_header([f"Frames: {count}", "Frame Time: 0.01"], 0, path="t.bvh")
    assert caught.value.line == 1


def test_frame_time_1e_300_is_refused_by_load_clip(synthetic):
    path = synthetic.write("tiny.bvh", synthetic.bvh_text(synthetic.bvh_values(3),
                                                          frame_time="1e-300"))
    with pytest.raises(MocapFormatError, match=r"tiny\.bvh:\d+: expected a frame time from"):
        load_clip(path)


@pytest.mark.parametrize("offset", ["1e7", "nan", "-inf"])
def test_huge_or_non_finite_offsets(synthetic, offset):
    text = synthetic.bvh_text(synthetic.bvh_values(2))
    text = text.replace("OFFSET 0 10 0", f"OFFSET 0 {offset} 0")
    with pytest.raises(MocapFormatError) as caught:
        load_clip(synthetic.write("o.bvh", text))
    assert caught.value.line == 8
    assert "the OFFSET of Spine of magnitude at most 1e+06" in caught.value.reason


def test_files_beyond_the_size_limit(tmp_path):
    big = tmp_path / "big.bvh"
    with open(big, "wb") as handle:
        handle.truncate(MAX_FILE_BYTES + 1)
    with pytest.raises(MocapFormatError, match=r"big\.bvh: the file holds more than 32 MiB"):
        load_clip(big)
    bomb = tmp_path / "bomb.bvh.gz"
    with gzip.open(bomb, "wb", compresslevel=1) as handle:
        block = b"0 " * (1 << 19)
        for _ in range(MAX_FILE_BYTES // len(block) + 1):
            handle.write(block)
    assert bomb.stat().st_size < 1 << 20
    with pytest.raises(MocapFormatError, match=r"bomb\.bvh\.gz: the file decompresses to more"):
        load_clip(bomb)


def test_only_regular_files_are_read(tmp_path):
    fifo = tmp_path / "pipe.bvh"
    os.mkfifo(fifo)
    with pytest.raises(MocapFormatError, match=r"pipe\.bvh: expected a regular file"):
        load_clip(fifo)                                   # would block for a writer
    with pytest.raises(MocapFormatError, match="/dev/zero: expected a regular file"):
        read_text("/dev/zero", encoding="latin-1")
    with pytest.raises(OSError):
        load_clip(tmp_path / "absent.bvh")


def test_a_file_at_the_size_limit_is_read(synthetic, tmp_path):
    text = synthetic.bvh_text(synthetic.bvh_values(2))
    path = tmp_path / "padded.bvh.gz"
    with gzip.open(path, "wb", compresslevel=1) as handle:
        handle.write(text.encode())
        handle.write(b" " * (MAX_FILE_BYTES - len(text)))
    assert load_clip(path).frames == 2


def test_files_beyond_the_line_limit(synthetic):
    text = synthetic.bvh_text(synthetic.bvh_values(2))
    path = synthetic.write("lines.bvh", text + "\n" * (MAX_LINES - text.count("\n") + 1))
    with pytest.raises(MocapFormatError, match=f"lines.bvh: the file has more than {MAX_LINES}"):
        load_clip(path)
    path.write_text(text + "\n" * (MAX_LINES - text.count("\n")))
    assert load_clip(path).frames == 2


# ------------------------------------------------------------------------- ASF / AMC


def _asf(bones: int, hierarchy: list[str]) -> str:
    data = "\n".join(
        f"begin\nname b{k}\ndirection 0 1 0\nlength 1\naxis 0 0 0 XYZ\ndof rx\nend"
        for k in range(bones)
    )
    return (
        f":units\nlength 0.45\n:root\norder TX TY TZ RX RY RZ\n:bonedata\n{data}\n"
        ":hierarchy\nbegin\n" + "\n".join(hierarchy) + "\nend\n"
    )


def _asf_chain(bones: int) -> str:
    return _asf(bones, [f"{'root' if k == 0 else f'b{k - 1}'} b{k}" for k in range(bones)])


def _asf_star(bones: int) -> str:
    return _asf(bones, ["root " + " ".join(f"b{k}" for k in range(bones))])


def test_a_deep_asf_chain_is_refused():
    parse_asf(_asf_chain(MAX_DEPTH - 2), path="ok.asf")    # root + bones + end joint
    text = _asf_chain(MAX_DEPTH - 1)
    with pytest.raises(MocapFormatError) as caught:
        parse_asf(text, path="deep.asf")
    last = f"b{MAX_DEPTH - 2}"
    assert caught.value.line == _line_of(text, f"name {last}") - 1
    assert f"bone {last!r} lies deeper than {MAX_DEPTH} joints" in caught.value.reason
    with pytest.raises(MocapFormatError, match=f"more than {MAX_JOINTS} bones"):
        parse_asf(_asf_chain(MAX_JOINTS + 1), path="wide.asf")


def test_leaf_bones_count_their_end_joints():
    half = (MAX_JOINTS - 1) // 2                           # root + bones + an end joint each
    assert len(parse_asf(_asf_star(half), path="ok.asf").bones) == half
    with pytest.raises(MocapFormatError, match=f"has {2 * half + 3} joints, more than"):
        parse_asf(_asf_star(half + 1), path="star.asf")


@pytest.mark.parametrize(
    ("old", "new", "reason"),
    [
        ("length 0.45", "length 1e-300", "expected a length unit from 0.001 to 1000"),
        ("length 0.45", "length 2e3", "expected a length unit from 0.001 to 1000"),
        ("length 0.45", "length inf", "expected finite numbers of magnitude at most 1e+06"),
        ("length 7.5", "length nan", "expected finite numbers of magnitude at most 1e+06 for "
                                     "the length of lfemur"),
        ("direction 0.34202 -0.939693 0", "direction 0.34202 inf 0", "the direction of lfemur"),
        ("axis 0 0 20  XYZ", "axis 0 1e9 20  XYZ", "the axis of lfemur"),
        ("orientation 0 0 0", "orientation 0 nan 0", "the root orientation"),
        ("dof rx ry rz\n    limits", "dof rx rx rz\n    limits", "expected rotation dofs"),
    ],
)
def test_asf_numbers_and_lists_are_checked(synthetic, old, new, reason):
    text = synthetic.asf_text.replace(old, new, 1)
    assert text != synthetic.asf_text
    with pytest.raises(MocapFormatError) as caught:
        parse_asf(text, path="s.asf")
    assert caught.value.line == _line_of(text, new.split("\n")[0])
    assert reason in caught.value.reason


@pytest.mark.parametrize("value", ["nan", "inf", "1e300", "-2e6"])
def test_amc_angles_must_be_finite_and_bounded(synthetic, value):
    asf = parse_asf(synthetic.asf_text, path="s.asf")
    text = synthetic.amc_text(synthetic.amc_values(3))
    lines = text.split("\n")
    index = next(i for i, line in enumerate(lines) if line.startswith("lfemur")) + 17
    assert lines[index].startswith("lfemur")
    words = lines[index].split()
    words[2] = value
    lines[index] = " ".join(words)
    with pytest.raises(MocapFormatError) as caught:
        parse_amc("\n".join(lines), asf, path="s.amc")
    assert caught.value.line == index + 1
    assert caught.value.reason == (
        f"expected a finite number of magnitude at most 1e+06 for lfemur ry, got {value!r}"
    )


@pytest.mark.parametrize("number", ["²", "9" * 5000])
def test_amc_frame_numbers_are_plain_digits(synthetic, number):
    asf = parse_asf(synthetic.asf_text, path="s.asf")
    text = synthetic.amc_text(synthetic.amc_values(2)).replace("\n1\n", f"\n{number}\n", 1)
    with pytest.raises(MocapFormatError, match="expected a frame number") as caught:
        parse_amc(text, asf, path="s.amc")
    assert caught.value.line == 3


@pytest.mark.parametrize("rate", ["0", "99999"])
def test_amc_rate_from_the_name_is_checked(synthetic, rate):
    synthetic.write("HDM_xx.asf", synthetic.asf_text)
    amc_text = synthetic.amc_text(synthetic.amc_values(2))
    amc = synthetic.write(f"HDM_xx_walk_001_{rate}.amc", amc_text)
    if rate == "0":
        assert load_clip(amc).rate_hz == 120.0               # no rate in the name: the default
        return
    with pytest.raises(MocapFormatError, match=r"99999 Hz, is outside 1 to 10000 Hz"):
        load_clip(amc)
    assert load_clip(amc, rate_hz=120.0).rate_hz == 120.0
    with pytest.raises(ValueError, match=r"`rate_hz` must be from 1 to 10000 Hz, got 0\.5"):
        load_clip(amc, rate_hz=0.5)


# ------------------------------------------------------------------------- live stream


def test_an_overlong_stream_line_is_dropped_to_its_end(synthetic):
    values = synthetic.bvh_values(2)
    text = synthetic.bvh_text(values)
    stream = BvhStream(name="tcp://h:1")
    events = stream.feed(text.encode())
    assert sum(isinstance(e, StreamFrame) for e in events) == 2
    events = []
    for _ in range(MAX_LINE_BYTES // 65536 + 2):
        events += stream.feed(b"1" * 65536)
    row = " ".join(f"{v:.6f}" for v in values[0])
    events += stream.feed(b"1 2 3\n" + row.encode() + b"\n")
    errors = [e for e in events if isinstance(e, MocapFormatError)]
    assert len(errors) == 1
    line = text.count("\n") + 1
    assert errors[0].line == line
    assert f"expected a line of at most {MAX_LINE_BYTES} bytes" in errors[0].reason
    frames = [e for e in events if isinstance(e, StreamFrame)]
    assert [f.index for f in frames] == [2]
    assert stream.line_number == line + 1


def test_a_stream_hierarchy_beyond_the_byte_limit_is_dropped(synthetic):
    stream = BvhStream(name="tcp://h:1")
    padding = ("  " + "x" * 1000 + "\n") * (MAX_HEADER_BYTES // 1000)
    events = stream.feed(b"HIERARCHY\n" + padding.encode())
    assert len(events) == 1 and isinstance(events[0], MocapFormatError)
    assert f"HIERARCHY of at most {MAX_HEADER_BYTES} bytes" in events[0].reason
    assert stream.header == []
    text = synthetic.bvh_text(synthetic.bvh_values(1))
    events = stream.feed(text.encode())
    assert len(events) == 3 and "skipped" in str(events[0])     # the rest of the padding
    assert isinstance(events[1], StreamSkeleton) and isinstance(events[2], StreamFrame)


def test_a_stream_frame_time_out_of_range_is_reported(synthetic):
    text = synthetic.bvh_text(synthetic.bvh_values(1), frame_time="1e-300")
    events = BvhStream(name="tcp://h:1").feed(text.encode())
    assert len(events) == 1 and isinstance(events[0], MocapFormatError)
    assert "expected a frame time from 0.0001 to 1 s" in events[0].reason


def test_stream_values_beyond_the_magnitude_limit(synthetic):
    values = synthetic.bvh_values(2)
    values[1, 4] = 1e300
    text = synthetic.bvh_text(values)
    events = BvhStream(name="tcp://h:1").feed(text.encode())
    errors = [e for e in events if isinstance(e, MocapFormatError)]
    assert len(errors) == 1 and "magnitude at most 1e+06" in errors[0].reason
    assert np.isfinite([e.rotations for e in events if isinstance(e, StreamFrame)]).all()


def test_a_line_trickled_byte_by_byte_costs_linear_time(synthetic):
    stream = BvhStream(name="tcp://h:1")
    stream.feed(synthetic.bvh_text(synthetic.bvh_values(1)).encode())
    began = time.monotonic()
    events = []
    for _ in range(MAX_LINE_BYTES // 2):
        events += stream.feed(b"7")
    assert time.monotonic() - began < 10.0         # quadratic, it took minutes
    assert events == []
    events = stream.feed(b"\n")
    assert len(events) == 1 and "expected 45 values" in events[0].reason


def test_frames_times_joints_is_bounded(synthetic):
    sites = "".join(f"JOINT s{k} {{ OFFSET 1 0 0 }}\n" for k in range(199))
    hierarchy = synthetic.bvh_hierarchy.replace("  JOINT LeftUpLeg", sites + "  JOINT LeftUpLeg", 1)
    frames = MAX_FRAME_JOINTS // 220 + 1                     # 199 + 21 joints, end sites too
    text = hierarchy + f"MOTION\nFrames: {frames}\nFrame Time: 0.01\n"
    row = " ".join(["0"] * synthetic.bvh_channels) + "\n"
    path = synthetic.write("long.bvh", text + row * frames)
    with pytest.raises(MocapFormatError) as caught:
        load_clip(path)
    assert caught.value.line == text.count("\n") - 1
    assert caught.value.reason == (
        f"{frames} frames of 220 joints are more than {MAX_FRAME_JOINTS} frame-joints (the limit)"
    )
    motion = load_clip(synthetic.write("short.bvh", synthetic.bvh_text(synthetic.bvh_values(31))))
    with pytest.raises(ValueError, match=r"`rate_hz` 1e\+06 makes 1000001 frames of 21 joints"):
        resample(motion, 1e6)
    assert resample(motion, 1e4).frames == 10_001


def test_amc_frames_times_joints_is_bounded(tmp_path):
    bones = 120                                           # no dofs: 1 + 120 + 120 end joints
    asf = tmp_path / "star.asf"
    asf.write_text(_asf_star(bones).replace("dof rx\n", ""))
    frames = MAX_FRAME_JOINTS // 241 + 1
    amc = tmp_path / "star_01.amc"
    amc.write_text("".join(f"{k + 1}\nroot 0 17 0 0 0 0\n" for k in range(frames)))
    joint_map = {name: f"b{k}" for k, name in enumerate(SEMANTIC_JOINTS)}
    with pytest.raises(MocapFormatError) as caught:
        load_clip(amc, joint_map=joint_map)
    assert caught.value.path == amc
    assert caught.value.reason == (
        f"{frames} frames of 241 joints are more than {MAX_FRAME_JOINTS} frame-joints (the limit)"
    )
    amc.write_text("".join(f"{k + 1}\nroot 0 17 0 0 0 0\n" for k in range(frames - 1)))
    assert load_clip(amc, joint_map=joint_map).frames == frames - 1
