"""``torquematch bench bus``: poses per second and one-way latency through the bus, beside
raw pyzmq measured in the same run.

Bus path: real `Pose` messages (``--joints`` joints) encoded and sent by
`Publisher.publish` in a publisher process, forwarded by a ``torquematch bus`` proxy
process, received and decoded by `Subscriber.receive` in a subscriber process. Raw path
(``raw_pyzmq``): the same two processes also hold a plain pyzmq PUB socket connected
straight to a SUB socket (``send_multipart``/``recv_multipart``, frames of the same
sizes, no proxy, no codec). ``raw_pyzmq_via_bus`` is the same plain pyzmq traffic through
the same proxy, which separates the cost of the proxy hop from the cost of the codec.

Each of ``--rounds`` rounds measures throughput on each path in turn (the publisher sends
flat out for ``--seconds``, each pose its own message; the rate is the subscriber's
received messages over the span between its first and last arrival), then latency on
all paths interleaved (``--count`` messages per path at ``--rate`` per second overall,
in turn, so that all see the same load on a shared machine; one-way latency on the
host-wide monotonic clock from before encoding to after decoding). Figures are medians
over rounds. Prints one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import subprocess
import sys
import time
from multiprocessing.connection import Connection
from multiprocessing.sharedctypes import Synchronized
from multiprocessing.synchronize import Event
from typing import Any

import numpy as np
import zmq

from protocol.bus import BusEndpoints, Publisher, Subscriber
from protocol.codec import encode
from protocol.messages import Pose

BUS_POSE = "/bench/pose"
BUS_LATENCY = "/bench/latency"
BUS_END = "/bench/end"
RAW_PATHS = ("raw", "raw_via_bus")
"""Plain pyzmq paths: straight PUB -> SUB, and PUB -> the same proxy -> SUB."""
STOP = -1
TARGET_POSES_PER_S = 100_000
TARGET_P50_RATIO = 2.0


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=_positive_float, default=2.0,
                        help="length of each throughput phase (default 2)")
    parser.add_argument("--count", type=_positive_int, default=1500,
                        help="latency samples per path and round (default 1500)")
    parser.add_argument("--rate", type=_positive_float, default=2000.0,
                        help="messages per second in the latency phase (default 2000)")
    parser.add_argument("--joints", type=_positive_int, default=31,
                        help="joints of the skeleton whose poses are sent (default 31)")
    parser.add_argument("--rounds", type=_positive_int, default=2,
                        help="rounds; figures are medians over them (default 2)")
    parser.add_argument("--hwm", type=_positive_int, default=100_000,
                        help="high-water mark of the benchmark's own sockets (default "
                             "100000; the bus process keeps its default)")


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


def _raw_number(frames: list[bytes]) -> int:
    return int.from_bytes(frames[1][:8], "little", signed=True)


# -------------------------------------------------------------------------- processes


def _subscriber(spec: str, hwm: int, ready: Event, done: Synchronized[int],
                out: Connection) -> None:
    """Receives both paths; counts throughput per phase, records latencies per path."""
    sub = Subscriber(BusEndpoints.parse(spec), [BUS_POSE, BUS_LATENCY, BUS_END], hwm=hwm)
    context = zmq.Context()
    raws: dict[str, zmq.Socket[Any]] = {}
    for path in RAW_PATHS:
        raws[path] = sock = context.socket(zmq.SUB)
        sock.rcvhwm = hwm
        sock.subscribe(f"/{path}/".encode())
    raws["raw"].bind("tcp://127.0.0.1:*")
    raws["raw_via_bus"].connect(BusEndpoints.parse(spec).subscribe)
    out.send(raws["raw"].last_endpoint.decode())
    poller = zmq.Poller()
    poller.register(sub.socket, zmq.POLLIN)
    for sock in raws.values():
        poller.register(sock, zmq.POLLIN)
    spans: dict[int, list[int]] = {}
    latencies: dict[str, list[int]] = {path: [] for path in ("bus", *RAW_PATHS)}
    seen: set[str] = set()

    def arrival(phase: int, now: int) -> None:
        span = spans.setdefault(phase, [0, now, now])
        span[0] += 1
        span[2] = now

    def end(phase: int) -> bool:
        done.value = phase
        return phase == STOP

    stopping = False
    while not stopping and poller.poll(20_000):
        while (got := sub.receive(0)) is not None:
            now = time.monotonic_ns()
            message = got.message
            if not isinstance(message, Pose):
                continue
            if got.topic == BUS_POSE:
                arrival(message.frame, now)
            elif got.topic == BUS_LATENCY:
                seen.add("bus")
                if message.time_ns:
                    latencies["bus"].append(now - message.time_ns)
            else:
                stopping = end(message.frame) or stopping
        for path, sock in raws.items():
            while True:
                try:
                    frames = sock.recv_multipart(zmq.NOBLOCK)
                except zmq.Again:
                    break
                now = time.monotonic_ns()
                kind = frames[0].rpartition(b"/")[2]
                if kind == b"pose":
                    arrival(_raw_number(frames), now)
                elif kind == b"latency":
                    seen.add(path)
                    stamp = _raw_number(frames)
                    if stamp:
                        latencies[path].append(now - stamp)
                else:
                    stopping = end(_raw_number(frames)) or stopping
        if len(seen) == 1 + len(RAW_PATHS):
            ready.set()
    out.send({"spans": spans, "latencies": latencies})
    sub.close()
    for sock in raws.values():
        sock.close(0)
    context.term()


def _publisher(spec: str, raw_endpoint: str, joints: int, seconds: float, count: int,
               rate: float, rounds: int, hwm: int, ready: Event, done: Synchronized[int],
               out: Connection) -> None:
    """Drives the phases: per round, throughput on each path, then interleaved latency."""
    pub = Publisher(BusEndpoints.parse(spec), source="/bench_publisher", hwm=hwm)
    context = zmq.Context()
    raws: dict[str, zmq.Socket[Any]] = {}
    for path, endpoint in zip(RAW_PATHS, (raw_endpoint, BusEndpoints.parse(spec).publish),
                              strict=True):
        raws[path] = sock = context.socket(zmq.PUB)
        sock.sndhwm = hwm
        sock.connect(endpoint)
    poses = _poses(joints)
    sample = encode(poses[0], seq=1, stamp_ns=time.time_ns(), source="/bench_publisher")
    size = len(sample[0])

    def raw_frames(path: str, kind: str, number: int) -> list[bytes]:
        return [f"/{path}/{kind}".encode(),
                number.to_bytes(8, "little", signed=True) + b"\0" * (size - 8)]

    def send_latency(path: str, stamp: int) -> None:
        if path == "bus":
            pub.publish(BUS_LATENCY, _with(poses[stamp % len(poses)], frame=0, time_ns=stamp))
        else:
            raws[path].send_multipart(raw_frames(path, "latency", stamp))

    paths_all = ("bus", *RAW_PATHS)
    while not ready.is_set():
        for path in paths_all:
            send_latency(path, 0)
        ready.wait(0.01)

    def finish(phase: int) -> None:
        end = time.monotonic() + 60
        while done.value != phase and time.monotonic() < end:
            pub.publish(BUS_END, _with(poses[0], frame=phase, time_ns=0))
            for path, sock in raws.items():
                sock.send_multipart(raw_frames(path, "end", phase))
            time.sleep(0.05)

    sent: dict[int, int] = {}
    paths: dict[int, str] = {}
    phase = 0
    period = 1.0 / rate
    for number in range(rounds):
        order = paths_all[number % 3:] + paths_all[:number % 3]
        for path in order:
            time.sleep(0.2)
            total = 0
            stop = time.monotonic() + seconds
            if path == "bus":
                batch = [_with(p, frame=phase, time_ns=0) for p in poses]
                publish = pub.publish
                while time.monotonic() < stop:
                    for pose in batch:
                        publish(BUS_POSE, pose)
                    total += len(batch)
            else:
                frames = raw_frames(path, "pose", phase)
                send = raws[path].send_multipart
                while time.monotonic() < stop:
                    for _ in range(64):
                        send(frames)
                    total += 64
            sent[phase], paths[phase] = total, path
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


# ----------------------------------------------------------------------------- driver


def _start_bus() -> tuple[subprocess.Popen[str], str]:
    bus = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "bus", "--bus",
         "tcp://127.0.0.1:*,tcp://127.0.0.1:*"],
        stdout=subprocess.PIPE, text=True,
    )
    line = bus.stdout.readline() if bus.stdout is not None else ""
    if not line:
        bus.kill()
        bus.wait(5)
        raise RuntimeError("the bus process did not start")
    bound = json.loads(line)
    return bus, f"{bound['publish']},{bound['subscribe']}"


def _measure(args: argparse.Namespace, spec: str) -> tuple[dict[str, Any], dict[str, Any]]:
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    done = ctx.Value("i", -2)
    sub_out, sub_in = ctx.Pipe(duplex=False)
    pub_out, pub_in = ctx.Pipe(duplex=False)
    sub = ctx.Process(target=_subscriber, args=(spec, args.hwm, ready, done, sub_in),
                      daemon=True)
    sub.start()
    processes = [sub]
    try:
        if not sub_out.poll(30):
            raise RuntimeError("the subscriber process did not start")
        raw_endpoint = sub_out.recv()
        pub = ctx.Process(target=_publisher, args=(
            spec, raw_endpoint, args.joints, args.seconds, args.count, args.rate, args.rounds,
            args.hwm, ready, done, pub_in), daemon=True)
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
            "latency_us": _percentiles(received["latencies"][path])}


def main(args: argparse.Namespace) -> int:
    frames = encode(_poses(args.joints)[0], seq=1, stamp_ns=time.time_ns(),
                    source="/bench_publisher")
    sizes = [len(BUS_POSE), *(len(frame) for frame in frames)]
    try:
        bus, spec = _start_bus()
        try:
            received, sent = _measure(args, spec)
        finally:
            bus.terminate()
            try:
                bus.wait(5)
            except subprocess.TimeoutExpired:
                bus.kill()
                bus.wait(5)
    except RuntimeError as exc:
        print(f"torquematch bench bus: error: {exc}", file=sys.stderr)
        return 1
    through_bus = _path_figures("bus", received, sent)
    raw = _path_figures("raw", received, sent)
    via_bus = _path_figures("raw_via_bus", received, sent)
    bus_p50 = through_bus["latency_us"].get("p50")
    raw_p50 = raw["latency_us"].get("p50")
    p50_ratio = round(bus_p50 / raw_p50, 2) if bus_p50 and raw_p50 else None
    report = {
        "joints": args.joints,
        "frame_bytes": sizes,
        "transport": "tcp loopback",
        "rounds": args.rounds,
        "bus": through_bus,
        "raw_pyzmq": raw,
        "raw_pyzmq_via_bus": via_bus,
        "throughput_ratio": round(through_bus["poses_per_s"] / raw["poses_per_s"], 2)
        if raw["poses_per_s"] else None,
        "p50_latency_ratio": p50_ratio,
        "targets": {
            "poses_per_s": TARGET_POSES_PER_S,
            "p50_latency_ratio_max": TARGET_P50_RATIO,
            "throughput_met": through_bus["poses_per_s"] >= TARGET_POSES_PER_S,
            "latency_met": p50_ratio is not None and p50_ratio <= TARGET_P50_RATIO,
        },
    }
    print(json.dumps(report, indent=2))
    return 0
