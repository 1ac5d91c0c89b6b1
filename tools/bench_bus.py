"""``torquematch bench bus``: poses per second and one-way latency of a `Node` subscriber
process (a callback per pose, the path nodes run) through a ``torquematch bus`` proxy,
beside raw pyzmq in the same run: straight PUB -> SUB, and through the same proxy.

Each of ``--rounds`` rounds measures throughput on each path in turn, then latency on all
paths interleaved. Throughput: the publisher sends as fast as it can for ``--seconds``, but
never more than `WINDOW` messages ahead of what the subscriber has received (reported
through shared memory), so the figure measures the path, not an overload that ZeroMQ ends
by dropping; ``lost`` counts what did not arrive. Latency: ``--count`` messages per path
at ``--rate`` per second, from before encoding to the callback (after decoding), on the
host-wide monotonic clock. Figures are medians over rounds; ``codec`` is `encode` and
`decode_bus` of one pose, before the processes start and (``codec_after``) after, to show
a CPU that slowed down under load. Prints one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import shutil
import subprocess
import sys
import tempfile
import time
import timeit
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from multiprocessing.connection import Connection
from multiprocessing.sharedctypes import Synchronized
from multiprocessing.synchronize import Event
from typing import Any

import numpy as np
import zmq

from protocol.bus import DEFAULT_HWM, Publisher
from protocol.codec import Header, decode_bus, encode
from protocol.endpoints import BusEndpoints
from protocol.messages import Pose
from protocol.node import Node
from protocol.process import ZmqPort
from tools.arguments import positive_float, positive_int

BUS_POSE = "/bench/pose"
BUS_LATENCY = "/bench/latency"
BUS_END = "/bench/end"
RAW_PATHS = ("raw", "raw_via_bus")
"""Plain pyzmq paths: straight PUB -> SUB, and PUB -> the same proxy -> SUB."""
STOP = -1
TARGET_POSES_PER_S = 100_000
TARGET_THROUGHPUT_RATIO = 0.4
"""The Node subscriber's poses/s over raw pyzmq's through the same proxy, at least."""
TARGET_P50_RATIO = 1.5
"""The Node subscriber's p50 latency over raw pyzmq's through the same proxy, at most."""
SOURCE = "/bench_publisher"
PROGRESS_EVERY = 64
"""The subscriber reports its count of the phase every this many messages."""
WINDOW = DEFAULT_HWM // 2 - PROGRESS_EVERY - 2 * 64
"""Messages the publisher may be ahead of the subscriber in a throughput phase: with the
subscriber's report up to `PROGRESS_EVERY` late and a `BATCH` sent past it, still under
half of any one queue on the way (`protocol.bus.DEFAULT_HWM`, the bus's too; ZeroMQ
tells a writer of room only every half queue), so nothing is dropped."""
BATCH = 64
"""Messages the publisher sends between looks at the clock and the subscriber's count."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=positive_float, default=2.0,
                        help="length of each throughput phase (default 2)")
    parser.add_argument("--count", type=positive_int, default=1500,
                        help="latency samples per path and round (default 1500)")
    parser.add_argument("--rate", type=positive_float, default=2000.0,
                        help="messages per second in the latency phase (default 2000)")
    parser.add_argument("--joints", type=positive_int, default=31,
                        help="joints of the skeleton whose poses are sent (default 31)")
    parser.add_argument("--rounds", type=positive_int, default=2,
                        help="rounds; figures are medians over them (default 2)")
    parser.add_argument("--hwm", type=positive_int, default=100_000,
                        help="high-water mark of the benchmark's own sockets (default "
                             "100000; the bus process keeps its default)")
    parser.add_argument("--transport", choices=("tcp", "ipc"), default="tcp",
                        help="loopback TCP (default) or Unix sockets in a private folder")
    parser.add_argument("--pin", action="store_true",
                        help="pin the publisher and the subscriber to CPUs of their own")


def _poses(joints: int, count: int = 64) -> list[Pose]:
    rng = np.random.default_rng(7)
    rotations = rng.normal(size=(count, joints, 4))
    rotations /= np.linalg.norm(rotations, axis=2, keepdims=True)
    return [Pose(skeleton="0123456789abcdef", clip="bench", frame=i, time_ns=0,
                 root_position=rng.normal(size=3), rotations=rotations[i])
            for i in range(count)]


def _with(pose: Pose, *, frame: int, time_ns: int) -> Pose:
    return Pose(skeleton=pose.skeleton, clip=pose.clip, frame=frame, time_ns=time_ns,
                root_position=pose.root_position, rotations=pose.rotations)


RAW_KIND = 16
"""A raw frame is ``/<path>/`` padded to 16 bytes, a kind byte, an int64, then padding."""
RAW_POSE, RAW_LATENCY, RAW_END = b"ple"


def _raw_frame(path: str, kind: int, number: int, size: int) -> bytes:
    head = f"/{path}/".encode().ljust(RAW_KIND, b"_") + bytes([kind])
    body = head + number.to_bytes(8, "little", signed=True)
    return body + b"\0" * (size - len(body))


def _raw_number(frame: bytes) -> int:
    return int.from_bytes(frame[RAW_KIND + 1:RAW_KIND + 9], "little", signed=True)


def _pin(cpus: set[int] | None) -> None:
    """Run this process (and the threads it starts from now on) on ``cpus``."""
    if cpus is not None:
        os.sched_setaffinity(0, cpus)


# -------------------------------------------------------------------------- processes


def _progress(phase: int, count: int) -> int:
    """Phase and count in one shared int64, so a count is never read for another phase."""
    return phase << 32 | count


class _Phases:
    """Per phase ``[count, first arrival ns, last arrival ns]``, reported to the publisher
    through ``progress`` every `PROGRESS_EVERY` arrivals."""

    def __init__(self, progress: Synchronized[int]) -> None:
        self.spans: dict[int, list[int]] = {}
        self._progress = progress

    def arrived(self, phase: int, now: int) -> None:
        span = self.spans.get(phase)
        if span is None:
            span = self.spans[phase] = [0, now, now]
        span[0] += 1
        span[2] = now
        if not span[0] % PROGRESS_EVERY:
            self._progress.value = _progress(phase, span[0])


def _node_subscriber(spec: str, cpus: set[int] | None, ready: Event,
                     done: Synchronized[int], progress: Synchronized[int],
                     out: Connection) -> None:
    """A real `Node` on a `ZmqPort`, run by `Node.spin`: one callback per pose."""
    _pin(cpus)
    phases = _Phases(progress)
    latencies: list[int] = []
    clock = time.monotonic_ns

    class BenchSubscriber(Node):
        NAME = "bench_subscriber"

        def setup(self) -> None:
            self.subscribe(Pose, BUS_POSE, self.on_pose)
            self.subscribe(Pose, BUS_LATENCY, self.on_latency)
            self.subscribe(Pose, BUS_END, self.on_end)

        def on_pose(self, pose: Pose, header: Header) -> None:
            phases.arrived(pose.frame, clock())

        def on_latency(self, pose: Pose, header: Header) -> None:
            now = clock()
            ready.set()
            if pose.time_ns:
                latencies.append(now - pose.time_ns)

        def on_end(self, pose: Pose, header: Header) -> None:
            done.value = pose.frame
            if pose.frame == STOP:
                self.request_stop()

    port = ZmqPort(BusEndpoints.parse(spec), source="/bench_subscriber")
    node = BenchSubscriber(port=port)
    out.send("started")
    node.spin()
    c = node.counters
    out.send({"spans": phases.spans, "latencies": latencies,
              "counters": {"received": c.received, "malformed": c.malformed,
                           "rejected": c.rejected, "errors": c.errors,
                           "dropped": c.dropped}})


def _raw_subscriber(spec: str, raw_endpoint: str, hwm: int, cpus: set[int] | None,
                    ready: Event, done: Synchronized[int], progress: Synchronized[int],
                    out: Connection) -> None:
    """Plain pyzmq SUB sockets for both raw paths: ``recv`` and a look at a few bytes."""
    _pin(cpus)
    endpoints = BusEndpoints.parse(spec)
    context = zmq.Context()
    raws: dict[str, zmq.Socket[Any]] = {}
    for path in RAW_PATHS:
        raws[path] = sock = context.socket(zmq.SUB)
        sock.rcvhwm = hwm
        sock.subscribe(f"/{path}/".encode())
    raws["raw"].bind(raw_endpoint)
    raws["raw_via_bus"].connect(endpoints.subscribe)
    bound = raws["raw"].last_endpoint
    out.send(bound.decode() if isinstance(bound, bytes) else str(bound))
    poller = zmq.Poller()
    for sock in raws.values():
        poller.register(sock, zmq.POLLIN)
    phases = _Phases(progress)
    latencies: dict[str, list[int]] = {path: [] for path in RAW_PATHS}
    seen: set[str] = set()
    clock = time.monotonic_ns
    paths = {sock: path for path, sock in raws.items()}
    stopping = False
    while not stopping:
        readable = poller.poll(20_000)
        if not readable:
            break
        for sock, _ in readable:        # only these: an empty socket costs a zmq.Again
            path = paths[sock]
            recv = sock.recv
            while True:
                try:
                    body = recv(zmq.NOBLOCK)
                except zmq.Again:
                    break
                now = clock()
                kind = body[RAW_KIND]
                if kind == RAW_POSE:
                    phases.arrived(_raw_number(body), now)
                elif kind == RAW_LATENCY:
                    seen.add(path)
                    stamp = _raw_number(body)
                    if stamp:
                        latencies[path].append(now - stamp)
                else:
                    done.value = phase = _raw_number(body)
                    stopping = stopping or phase == STOP
        if len(seen) == len(RAW_PATHS):
            ready.set()
    out.send({"spans": phases.spans, "latencies": latencies})
    for sock in raws.values():
        sock.close(0)
    context.term()


def _publisher(spec: str, raw_endpoint: str, joints: int, seconds: float, count: int,
               rate: float, rounds: int, hwm: int, cpus: set[int] | None,
               ready: list[Event], done: list[Synchronized[int]],
               progress: Synchronized[int], out: Connection) -> None:
    """Drives the phases: per round, throughput on each path, then interleaved latency."""
    _pin(cpus)
    endpoints = BusEndpoints.parse(spec)
    pub = Publisher(endpoints, source=SOURCE, hwm=hwm)
    context = zmq.Context()
    raws: dict[str, zmq.Socket[Any]] = {}
    for path, endpoint in zip(RAW_PATHS, (raw_endpoint, endpoints.publish), strict=True):
        raws[path] = sock = context.socket(zmq.PUB)
        sock.sndhwm = hwm
        sock.connect(endpoint)
    poses = _poses(joints)
    size = len(encode(poses[0], seq=1, stamp_ns=time.time_ns(), source=SOURCE,
                      topic=BUS_POSE)[0])

    def send_raw(path: str, kind: int, number: int) -> None:
        raws[path].send(_raw_frame(path, kind, number, size))

    def send_latency(path: str, stamp: int) -> None:
        if path == "node":
            pub.publish(BUS_LATENCY, _with(poses[stamp % len(poses)], frame=0, time_ns=stamp))
        else:
            send_raw(path, RAW_LATENCY, stamp)

    paths_all = ("node", *RAW_PATHS)
    end = time.monotonic() + 60
    while not all(event.is_set() for event in ready) and time.monotonic() < end:
        for path in paths_all:
            send_latency(path, 0)
        time.sleep(0.01)

    def finish(phase: int) -> None:
        end = time.monotonic() + 60
        while any(value.value != phase for value in done) and time.monotonic() < end:
            pub.publish(BUS_END, _with(poses[0], frame=phase, time_ns=0))
            for path in raws:
                send_raw(path, RAW_END, phase)
            time.sleep(0.05)

    sent: dict[int, int] = {}
    paths: dict[int, str] = {}
    phase = 0
    period = 1.0 / rate
    for number in range(rounds):
        order = paths_all[number % 3:] + paths_all[:number % 3]
        for path in order:
            time.sleep(0.2)
            sent[phase], paths[phase] = _flat_out(path, phase, seconds, poses, pub, raws,
                                                  size, progress), path
            finish(phase)
            phase += 1
        start = time.monotonic()
        for i in range(len(order) * count):
            pause = start + i * period - time.monotonic()
            if pause > 0:
                time.sleep(pause)
            send_latency(order[i % len(order)], time.monotonic_ns())
        finish(phase)
        phase += 1
    finish(STOP)
    out.send({"sent": sent, "paths": paths})
    pub.close()
    for sock in raws.values():
        sock.close()
    context.term()


def _flat_out(path: str, phase: int, seconds: float, poses: list[Pose], pub: Publisher,
              raws: dict[str, zmq.Socket[Any]], size: int,
              progress: Synchronized[int]) -> int:
    """Send as fast as possible on ``path`` for ``seconds``, at most `WINDOW` messages
    ahead of the subscriber; the number sent (raw frames are ``size`` bytes)."""
    send_batch = _sender(path, phase, poses, pub, raws, size)
    total = 0
    stop = time.monotonic() + seconds
    while time.monotonic() < stop:
        reported = progress.value
        received = reported & 0xFFFFFFFF if reported >> 32 == phase else 0
        if total - received > WINDOW:
            time.sleep(0.0002)
            continue
        send_batch()
        total += BATCH
    return total


def _sender(path: str, phase: int, poses: list[Pose], pub: Publisher,
            raws: dict[str, zmq.Socket[Any]], size: int) -> Callable[[], None]:
    """A function that sends `BATCH` throughput messages of ``phase`` on ``path``."""
    if path == "node":
        batch = [_with(poses[i % len(poses)], frame=phase, time_ns=0) for i in range(BATCH)]
        publish = pub.publish

        def send_poses() -> None:
            for pose in batch:
                publish(BUS_POSE, pose)

        return send_poses
    body = _raw_frame(path, RAW_POSE, phase, size)
    send = raws[path].send

    def send_frames() -> None:
        for _ in range(BATCH):
            send(body)

    return send_frames


# ----------------------------------------------------------------------------- driver


@contextmanager
def _bus(transport: str) -> Iterator[tuple[str, str]]:
    """A ``torquematch bus`` process; yields its spec and the raw path's endpoint."""
    folder = tempfile.mkdtemp(prefix="torquematch-bench-") if transport == "ipc" else None
    if folder is None:
        requested, raw = "tcp://127.0.0.1:*,tcp://127.0.0.1:*", "tcp://127.0.0.1:*"
    else:
        requested, raw = f"ipc://{folder}/pub,ipc://{folder}/sub", f"ipc://{folder}/raw"
    bus = subprocess.Popen([sys.executable, "-m", "tools.cli", "bus", "--bus", requested],
                           stdout=subprocess.PIPE, text=True)
    try:
        line = bus.stdout.readline() if bus.stdout is not None else ""
        if not line:
            raise RuntimeError("the bus process did not start")
        bound = json.loads(line)
        yield f"{bound['publish']},{bound['subscribe']}", raw
    finally:
        bus.terminate()
        try:
            bus.wait(5)
        except subprocess.TimeoutExpired:
            bus.kill()
            bus.wait(5)
        if folder is not None:
            shutil.rmtree(folder, ignore_errors=True)


def _placement(pin: bool) -> dict[str, set[int] | None]:
    """CPUs of the publisher and the subscriber (None: wherever the scheduler likes)."""
    available = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if not pin or len(available) < 2:
        return {"publisher": None, "subscriber": None}
    return {"publisher": {available[0]}, "subscriber": {available[1]}}


def _measure(args: argparse.Namespace, spec: str, raw_endpoint: str,
             cpus: dict[str, set[int] | None]) -> tuple[dict[str, Any], dict[str, Any],
                                                        dict[str, Any]]:
    """Run the three processes; the node subscriber's, the raw subscriber's and the
    publisher's reports."""
    ctx = mp.get_context("spawn")
    ready = [ctx.Event(), ctx.Event()]
    done = [ctx.Value("i", -2), ctx.Value("i", -2)]
    progress = ctx.RawValue("q", -1)
    node_out, node_in = ctx.Pipe(duplex=False)
    raw_out, raw_in = ctx.Pipe(duplex=False)
    pub_out, pub_in = ctx.Pipe(duplex=False)
    processes = [
        ctx.Process(target=_node_subscriber, args=(spec, cpus["subscriber"], ready[0],
                                                   done[0], progress, node_in), daemon=True),
        ctx.Process(target=_raw_subscriber, args=(spec, raw_endpoint, args.hwm,
                                                  cpus["subscriber"], ready[1], done[1],
                                                  progress, raw_in), daemon=True),
    ]
    try:
        for process in processes:
            process.start()
        if not node_out.poll(30) or not raw_out.poll(30):
            raise RuntimeError("a subscriber process did not start")
        node_out.recv()
        bound_raw = raw_out.recv()
        pub = ctx.Process(target=_publisher, args=(
            spec, bound_raw, args.joints, args.seconds, args.count, args.rate, args.rounds,
            args.hwm, cpus["publisher"], ready, done, progress, pub_in), daemon=True)
        processes.append(pub)
        pub.start()
        budget = args.rounds * (3 * args.seconds + 3 * args.count / args.rate + 10) + 30
        if not pub_out.poll(budget) or not node_out.poll(30) or not raw_out.poll(30):
            raise RuntimeError("a benchmark process did not finish in time")
        return node_out.recv(), raw_out.recv(), pub_out.recv()
    finally:
        for process in processes:
            process.join(5)
            if process.is_alive():
                process.kill()
                process.join(5)


def _codec_costs(joints: int, *, number: int = 20_000, repeat: int = 5) -> dict[str, float]:
    """µs per pose of `encode` and of `decode_bus` (the bus's calls), best of ``repeat``
    runs of ``number``."""
    pose = _poses(joints, 1)[0]
    frames = encode(pose, seq=1, stamp_ns=time.time_ns(), source=SOURCE, topic=BUS_POSE)
    encoding = min(timeit.repeat(
        lambda: encode(pose, seq=1, stamp_ns=2, source=SOURCE, topic=BUS_POSE),
        number=number, repeat=repeat))
    decoding = min(timeit.repeat(lambda: decode_bus(frames), number=number, repeat=repeat))
    return {"encode_us": round(encoding / number * 1e6, 2),
            "decode_us": round(decoding / number * 1e6, 2)}


def _percentiles(values_ns: list[int]) -> dict[str, float | int]:
    values = np.asarray(values_ns, dtype=np.float64) / 1e3
    if values.size == 0:
        return {"samples": 0}
    return {"p50": round(float(np.percentile(values, 50)), 1),
            "p99": round(float(np.percentile(values, 99)), 1),
            "samples": int(values.size)}


def _path_figures(path: str, spans: dict[int, list[int]], latencies: list[int],
                  sent: dict[str, Any]) -> dict[str, Any]:
    rates, sent_total, received_total = [], 0, 0
    for phase, name in sent["paths"].items():
        if name != path:
            continue
        count, first, last = spans.get(phase, [0, 0, 0])
        rates.append(count / ((last - first) / 1e9) if last > first else 0.0)
        sent_total += sent["sent"][phase]
        received_total += count
    return {"poses_per_s": round(float(np.median(rates))) if rates else 0,
            "poses_per_s_rounds": [round(r) for r in rates],
            "sent": sent_total, "received": received_total,
            "lost": sent_total - received_total,
            "latency_us": _percentiles(latencies)}


def _ratio(a: float | int | None, b: float | int | None) -> float | None:
    return round(a / b, 2) if a and b else None


def main(args: argparse.Namespace) -> int:
    frames = encode(_poses(args.joints)[0], seq=1, stamp_ns=time.time_ns(), source=SOURCE,
                    topic=BUS_POSE)
    sizes = [len(frame) for frame in frames]
    cpus = _placement(args.pin)
    codec_before = _codec_costs(args.joints)
    try:
        with _bus(args.transport) as (spec, raw_endpoint):
            node_report, raw_report, sent = _measure(args, spec, raw_endpoint, cpus)
    except RuntimeError as exc:
        print(f"torquematch bench bus: error: {exc}", file=sys.stderr)
        return 1
    node = _path_figures("node", node_report["spans"], node_report["latencies"], sent)
    raw = _path_figures("raw", raw_report["spans"], raw_report["latencies"]["raw"], sent)
    via_bus = _path_figures("raw_via_bus", raw_report["spans"],
                            raw_report["latencies"]["raw_via_bus"], sent)
    throughput_ratio = _ratio(node["poses_per_s"], via_bus["poses_per_s"])
    p50_ratio = _ratio(node["latency_us"].get("p50"), via_bus["latency_us"].get("p50"))
    report = {
        "joints": args.joints,
        "frame_bytes": sizes,
        "transport": "tcp loopback" if args.transport == "tcp" else "ipc",
        "cpus": {**{name: sorted(value) if value is not None else "any"
                    for name, value in cpus.items()}, "proxy": "any"},
        "rounds": args.rounds,
        "codec": codec_before,
        "codec_after": _codec_costs(args.joints),
        "node": {**node, "counters": node_report["counters"]},
        "raw_pyzmq": raw,
        "raw_pyzmq_via_bus": via_bus,
        "throughput_ratio_via_bus": throughput_ratio,
        "p50_latency_ratio_via_bus": p50_ratio,
        "throughput_ratio_direct": _ratio(node["poses_per_s"], raw["poses_per_s"]),
        "p50_latency_ratio_direct": _ratio(node["latency_us"].get("p50"),
                                           raw["latency_us"].get("p50")),
        "targets": {
            "poses_per_s": TARGET_POSES_PER_S,
            "throughput_ratio_via_bus_min": TARGET_THROUGHPUT_RATIO,
            "p50_latency_ratio_via_bus_max": TARGET_P50_RATIO,
            "throughput_met": node["poses_per_s"] >= TARGET_POSES_PER_S
            and throughput_ratio is not None and throughput_ratio >= TARGET_THROUGHPUT_RATIO,
            "latency_met": p50_ratio is not None and p50_ratio <= TARGET_P50_RATIO,
            "nothing_lost": all(f["lost"] == 0 for f in (node, raw, via_bus)),
        },
    }
    print(json.dumps(report, indent=2))
    return 0
