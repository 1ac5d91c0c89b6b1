"""``torquematch bench bus``: poses per second and one-way latency through the bus, beside
raw pyzmq measured in the same run, and the codec's cost per pose.

Bus path: real `Pose` messages (``--joints`` joints) encoded and sent by
`Publisher.publish` in a publisher process, forwarded by a ``torquematch bus`` proxy
process, received (every frame's "more" flag checked) and decoded (every field checked)
by `Subscriber.receive` in a subscriber process. Raw paths: the same two processes also
hold plain pyzmq PUB and SUB sockets that send and receive one frame of the size of the
bus's (a pose is one bus frame, topic inside) with the fastest plain calls, ``send`` and
``recv`` (no codec, no checks): ``raw_pyzmq`` straight from PUB to SUB,
``raw_pyzmq_via_bus`` through the same proxy, which tells the cost of the proxy hop from
the cost of the codec and checks.

Each of ``--rounds`` rounds measures throughput on each path in turn, then latency on
all paths interleaved. Throughput: the publisher sends as fast as it can for
``--seconds``, each pose its own message, but never more than `WINDOW` messages ahead
of what the subscriber has received (it reports its count through shared memory every
`PROGRESS_EVERY` messages): the rate is the subscriber's received messages over the
span between its first and last arrival, and ``sent - received`` counts the messages
lost. Without that window a publisher that is faster than the subscriber only fills
queues until ZeroMQ drops, and on a small machine the CPU it spends on messages that
are then dropped is taken from the subscriber, so the figure would measure the
overload, not the bus. Latency: ``--count`` messages per path at ``--rate`` per second
overall, in turn, so that all see the same load on a shared machine; one-way latency
on the host-wide monotonic clock from before encoding to after decoding. Figures are
medians over rounds. ``codec`` is `protocol.codec.encode` and `decode_bus` of one pose, in
this process, best of several runs, measured before the processes start and again
(``codec_after``) when they are done: a machine whose CPUs slow down under sustained
load (shared or throttled virtual machines do, by up to half) shows it there, and the
rates of the same run are to be read at that speed.

Options that were measured (2-core machine, 31-joint poses) and are not the default:
``--transport ipc`` puts the bus on Unix sockets in a private temporary folder instead
of loopback TCP (same throughput within noise, a few per cent more CPU per message, so
the bus keeps its loopback TCP default); ``--pin`` pins the publisher and the subscriber
to CPUs of their own, the proxy going anywhere (slower, by a fifth to a quarter: each
process's ZeroMQ I/O thread is then pinned to its core too and competes with it).
Prints one JSON object on stdout.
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

from protocol.bus import Publisher, Subscriber
from protocol.codec import decode_bus, encode
from protocol.endpoints import BusEndpoints
from protocol.messages import Pose
from tools.arguments import positive_float, positive_int

BUS_POSE = "/bench/pose"
BUS_LATENCY = "/bench/latency"
BUS_END = "/bench/end"
RAW_PATHS = ("raw", "raw_via_bus")
"""Plain pyzmq paths: straight PUB -> SUB, and PUB -> the same proxy -> SUB."""
STOP = -1
TARGET_POSES_PER_S = 100_000
TARGET_P50_RATIO = 2.0
SOURCE = "/bench_publisher"
WINDOW = 4096
"""Messages the publisher may be ahead of the subscriber in a throughput phase: well
under any queue on the way (the proxy's high-water mark is 10000), so nothing is
dropped, and enough that the publisher never waits while the subscriber has work
(2048 and 8192 measured the same rates)."""
PROGRESS_EVERY = 256
"""The subscriber reports its count of the phase every this many messages."""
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


def _subscriber(spec: str, raw_endpoint: str, hwm: int, cpus: set[int] | None,
                ready: Event, done: Synchronized[int], progress: Synchronized[int],
                out: Connection) -> None:
    """Receives all paths; counts throughput per phase, records latencies per path."""
    _pin(cpus)
    endpoints = BusEndpoints.parse(spec)
    sub = Subscriber(endpoints, [BUS_POSE, BUS_LATENCY, BUS_END], hwm=hwm)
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
    poller.register(sub.socket, zmq.POLLIN)
    for sock in raws.values():
        poller.register(sock, zmq.POLLIN)
    spans: dict[int, list[int]] = {}
    latencies: dict[str, list[int]] = {path: [] for path in ("bus", *RAW_PATHS)}
    seen: set[str] = set()
    clock = time.monotonic_ns

    def end(phase: int) -> bool:
        done.value = phase
        return phase == STOP

    stopping = False
    receive = sub.receive
    paths = {sock: path for path, sock in raws.items()}
    while not stopping:
        readable = poller.poll(20_000)
        if not readable:
            break
        for sock, _ in readable:        # only these: an empty socket costs a zmq.Again
            if sock is sub.socket:
                while (got := receive(0)) is not None:
                    now = clock()
                    topic, _, message = got
                    if type(message) is not Pose:
                        continue
                    if topic == BUS_POSE:
                        span = spans.get(message.frame)
                        if span is None:
                            span = spans[message.frame] = [0, now, now]
                        span[0] += 1
                        span[2] = now
                        if not span[0] % PROGRESS_EVERY:
                            progress.value = _progress(message.frame, span[0])
                    elif topic == BUS_LATENCY:
                        seen.add("bus")
                        if message.time_ns:
                            latencies["bus"].append(now - message.time_ns)
                    else:
                        stopping = end(message.frame) or stopping
                continue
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
                    phase = _raw_number(body)
                    span = spans.get(phase)
                    if span is None:
                        span = spans[phase] = [0, now, now]
                    span[0] += 1
                    span[2] = now
                    if not span[0] % PROGRESS_EVERY:
                        progress.value = _progress(phase, span[0])
                elif kind == RAW_LATENCY:
                    seen.add(path)
                    stamp = _raw_number(body)
                    if stamp:
                        latencies[path].append(now - stamp)
                else:
                    stopping = end(_raw_number(body)) or stopping
        if len(seen) == 1 + len(RAW_PATHS):
            ready.set()
    out.send({"spans": spans, "latencies": latencies})
    sub.close()
    for sock in raws.values():
        sock.close(0)
    context.term()


def _publisher(spec: str, raw_endpoint: str, joints: int, seconds: float, count: int,
               rate: float, rounds: int, hwm: int, cpus: set[int] | None, ready: Event,
               done: Synchronized[int], progress: Synchronized[int],
               out: Connection) -> None:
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
        if path == "bus":
            pub.publish(BUS_LATENCY, _with(poses[stamp % len(poses)], frame=0, time_ns=stamp))
        else:
            send_raw(path, RAW_LATENCY, stamp)

    paths_all = ("bus", *RAW_PATHS)
    while not ready.is_set():
        for path in paths_all:
            send_latency(path, 0)
        ready.wait(0.01)

    def finish(phase: int) -> None:
        end = time.monotonic() + 60
        while done.value != phase and time.monotonic() < end:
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
    if path == "bus":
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
             cpus: dict[str, set[int] | None]) -> tuple[dict[str, Any], dict[str, Any]]:
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    done = ctx.Value("i", -2)
    progress = ctx.RawValue("q", -1)
    sub_out, sub_in = ctx.Pipe(duplex=False)
    pub_out, pub_in = ctx.Pipe(duplex=False)
    sub = ctx.Process(target=_subscriber, args=(spec, raw_endpoint, args.hwm,
                                                cpus["subscriber"], ready, done, progress,
                                                sub_in), daemon=True)
    sub.start()
    processes = [sub]
    try:
        if not sub_out.poll(30):
            raise RuntimeError("the subscriber process did not start")
        bound_raw = sub_out.recv()
        pub = ctx.Process(target=_publisher, args=(
            spec, bound_raw, args.joints, args.seconds, args.count, args.rate, args.rounds,
            args.hwm, cpus["publisher"], ready, done, progress, pub_in), daemon=True)
        pub.start()
        processes.append(pub)
        budget = args.rounds * (3 * args.seconds + 3 * args.count / args.rate + 10) + 30
        if not pub_out.poll(budget) or not sub_out.poll(30):
            raise RuntimeError("a benchmark process did not finish in time")
        return sub_out.recv(), pub_out.recv()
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


def _path_figures(path: str, received: dict[str, Any], sent: dict[str, Any]) -> dict[str, Any]:
    rates, sent_total, received_total = [], 0, 0
    for phase, name in sent["paths"].items():
        if name != path:
            continue
        count, first, last = received["spans"].get(phase, [0, 0, 0])
        rates.append(count / ((last - first) / 1e9) if last > first else 0.0)
        sent_total += sent["sent"][phase]
        received_total += count
    return {"poses_per_s": round(float(np.median(rates))) if rates else 0,
            "poses_per_s_rounds": [round(r) for r in rates],
            "sent": sent_total, "received": received_total,
            "lost": sent_total - received_total,
            "latency_us": _percentiles(received["latencies"][path])}


def main(args: argparse.Namespace) -> int:
    frames = encode(_poses(args.joints)[0], seq=1, stamp_ns=time.time_ns(), source=SOURCE,
                    topic=BUS_POSE)
    sizes = [len(frame) for frame in frames]
    cpus = _placement(args.pin)
    codec_before = _codec_costs(args.joints)
    try:
        with _bus(args.transport) as (spec, raw_endpoint):
            received, sent = _measure(args, spec, raw_endpoint, cpus)
    except RuntimeError as exc:
        print(f"torquematch bench bus: error: {exc}", file=sys.stderr)
        return 1
    through_bus = _path_figures("bus", received, sent)
    raw = _path_figures("raw", received, sent)
    via_bus = _path_figures("raw_via_bus", received, sent)
    bus_p50 = through_bus["latency_us"].get("p50")
    raw_p50 = raw["latency_us"].get("p50")
    via_p50 = via_bus["latency_us"].get("p50")
    p50_ratio = round(bus_p50 / raw_p50, 2) if bus_p50 and raw_p50 else None
    report = {
        "joints": args.joints,
        "frame_bytes": sizes,
        "transport": "tcp loopback" if args.transport == "tcp" else "ipc",
        "cpus": {**{name: sorted(value) if value is not None else "any"
                    for name, value in cpus.items()}, "proxy": "any"},
        "rounds": args.rounds,
        "codec": codec_before,
        "codec_after": _codec_costs(args.joints),
        "bus": through_bus,
        "raw_pyzmq": raw,
        "raw_pyzmq_via_bus": via_bus,
        "throughput_ratio": round(through_bus["poses_per_s"] / raw["poses_per_s"], 2)
        if raw["poses_per_s"] else None,
        "p50_latency_ratio": p50_ratio,
        "p50_latency_ratio_via_bus": round(bus_p50 / via_p50, 2) if bus_p50 and via_p50
        else None,
        "targets": {
            "poses_per_s": TARGET_POSES_PER_S,
            "p50_latency_ratio_max": TARGET_P50_RATIO,
            "throughput_met": through_bus["poses_per_s"] >= TARGET_POSES_PER_S,
            "latency_met": p50_ratio is not None and p50_ratio <= TARGET_P50_RATIO,
        },
    }
    print(json.dumps(report, indent=2))
    return 0
