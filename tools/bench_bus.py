"""``torquematch bench bus``: poses per second and one-way latency through the bus, beside
raw pyzmq measured in the same run.

Bus: a publisher process encodes and publishes real `Pose` messages (``--joints``
joints) through a ``torquematch bus`` proxy process to a subscriber process that
receives and decodes each (the `Publisher`/`Subscriber` helpers, the full codec). Raw:
a plain pyzmq PUB socket sends frames of the same sizes straight to a SUB socket
(``send_multipart``/``recv_multipart``, no proxy, no codec).

Each round runs both variants, two phases each: throughput (the publisher sends as fast
as it can for ``--seconds``, each pose its own message; the rate is what the subscriber
received per second between its first and last message) and latency (``--count`` messages paced at
``--rate`` per second; one-way latency from before encoding to after decoding, on the
host-wide monotonic clock). Prints one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import subprocess
import sys
import time
from multiprocessing.connection import Connection
from multiprocessing.synchronize import Event
from typing import Any

import numpy as np
import zmq

from protocol.bus import BusEndpoints, Publisher, Subscriber
from protocol.codec import encode
from protocol.messages import Pose

THROUGHPUT_TOPIC = "/bench/pose"
LATENCY_TOPIC = "/bench/latency"
END_TOPIC = "/bench/end"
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
    parser.add_argument("--count", type=_positive_int, default=2000,
                        help="latency samples per round (default 2000)")
    parser.add_argument("--rate", type=_positive_float, default=2000.0,
                        help="messages per second in the latency phase (default 2000)")
    parser.add_argument("--joints", type=_positive_int, default=31,
                        help="joints of the skeleton whose poses are sent (default 31)")
    parser.add_argument("--hwm", type=_positive_int, default=100_000,
                        help="high-water mark of the benchmark's own sockets (default "
                             "100000; the bus process keeps its default)")
    parser.add_argument("--rounds", type=_positive_int, default=2,
                        help="alternating bus/raw rounds; medians are reported (default 2)")


def _poses(joints: int, count: int = 64) -> list[Pose]:
    rng = np.random.default_rng(7)
    rotations = rng.normal(size=(count, joints, 4))
    rotations /= np.linalg.norm(rotations, axis=2, keepdims=True)
    return [Pose(skeleton="0123456789abcdef", clip="bench", frame=i, time_ns=0,
                 root_position=rng.normal(size=3), rotations=rotations[i])
            for i in range(count)]


def _with_time(pose: Pose, time_ns: int) -> Pose:
    return Pose(skeleton=pose.skeleton, clip=pose.clip, frame=pose.frame, time_ns=time_ns,
                root_position=pose.root_position, rotations=pose.rotations)


def _summary(latencies_ns: list[int]) -> dict[str, float | int]:
    values = np.asarray(latencies_ns, dtype=np.float64) / 1e3
    if values.size == 0:
        return {"samples": 0}
    return {"p50": round(float(np.percentile(values, 50)), 1),
            "p99": round(float(np.percentile(values, 99)), 1),
            "max": round(float(values.max()), 1), "samples": int(values.size)}


# ------------------------------------------------------------------------ bus roles


def _bus_subscriber(spec: str, hwm: int, ready: Event, drained: Event,
                    out: Connection) -> None:
    sub = Subscriber(BusEndpoints.parse(spec), [THROUGHPUT_TOPIC, LATENCY_TOPIC, END_TOPIC],
                     hwm=hwm)
    received = 0
    first = last = 0
    latencies: list[int] = []
    ends = 0
    while ends < 2:
        got = sub.receive(10.0)
        if got is None:
            break
        now = time.monotonic_ns()
        if not ready.is_set():
            ready.set()
        if got.topic == THROUGHPUT_TOPIC:
            if received == 0:
                first = now
            received += 1
            last = now
        elif got.topic == LATENCY_TOPIC:
            message = got.message
            if isinstance(message, Pose) and message.time_ns > 0:
                latencies.append(now - message.time_ns)
        elif not drained.is_set():
            drained.set()
            ends = 1
        elif latencies:
            ends = 2
    out.send({"received": received, "span_ns": last - first, "latencies": latencies})
    sub.close()


def _bus_publisher(spec: str, joints: int, seconds: float, count: int, rate: float,
                   hwm: int, ready: Event, go: Event, drained: Event, out: Connection) -> None:
    pub = Publisher(BusEndpoints.parse(spec), source="/bench_publisher", hwm=hwm)
    poses = _poses(joints)
    while not ready.is_set():
        pub.publish(LATENCY_TOPIC, poses[0])
        ready.wait(0.01)
    go.wait(10)
    time.sleep(0.2)
    sent = 0
    end = time.monotonic() + seconds
    publish = pub.publish
    while time.monotonic() < end:
        for pose in poses:
            publish(THROUGHPUT_TOPIC, pose)
        sent += len(poses)
    while not drained.wait(0.1):
        pub.publish(END_TOPIC, poses[0])
    period = 1.0 / rate
    start = time.monotonic()
    for i in range(count):
        pause = start + i * period - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        pub.publish(LATENCY_TOPIC, _with_time(poses[i % len(poses)], time.monotonic_ns()))
    time.sleep(0.2)
    pub.publish(END_TOPIC, poses[0])
    out.send({"sent": sent})
    pub.close()


# ------------------------------------------------------------------------ raw roles


def _raw_subscriber(endpoint: str, hwm: int, ready: Event, drained: Event,
                    out: Connection) -> None:
    context = zmq.Context()
    sock = context.socket(zmq.SUB)
    sock.rcvhwm = hwm
    sock.subscribe(b"/bench")
    sock.bind(endpoint)
    out.send(sock.last_endpoint.decode())
    received = 0
    first = last = 0
    latencies: list[int] = []
    ends = 0
    while ends < 2 and sock.poll(10_000):
        frames = sock.recv_multipart()
        now = time.monotonic_ns()
        if not ready.is_set():
            ready.set()
        topic = frames[0]
        if topic == THROUGHPUT_TOPIC.encode():
            if received == 0:
                first = now
            received += 1
            last = now
        elif topic == LATENCY_TOPIC.encode():
            stamp = int.from_bytes(frames[2][:8], "little")
            if stamp:
                latencies.append(now - stamp)
        elif not drained.is_set():
            drained.set()
            ends = 1
        elif latencies:
            ends = 2
    out.send({"received": received, "span_ns": last - first, "latencies": latencies})
    sock.close(0)
    context.term()


def _raw_publisher(endpoint: str, sizes: list[int], seconds: float, count: int, rate: float,
                   hwm: int, ready: Event, go: Event, drained: Event, out: Connection) -> None:
    context = zmq.Context()
    sock = context.socket(zmq.PUB)
    sock.sndhwm = hwm
    sock.connect(endpoint)
    header, payload = b"h" * sizes[1], b"\0" * sizes[2]
    throughput = [THROUGHPUT_TOPIC.encode(), header, payload]
    while not ready.is_set():
        sock.send_multipart([LATENCY_TOPIC.encode(), header, payload])
        ready.wait(0.01)
    go.wait(10)
    time.sleep(0.2)
    sent = 0
    end = time.monotonic() + seconds
    send = sock.send_multipart
    while time.monotonic() < end:
        for _ in range(64):
            send(throughput)
        sent += 64
    while not drained.wait(0.1):
        sock.send_multipart([END_TOPIC.encode(), header, payload])
    period = 1.0 / rate
    start = time.monotonic()
    tail = payload[8:]
    for i in range(count):
        pause = start + i * period - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        stamp = time.monotonic_ns().to_bytes(8, "little")
        sock.send_multipart([LATENCY_TOPIC.encode(), header, stamp + tail])
    time.sleep(0.2)
    sock.send_multipart([END_TOPIC.encode(), header, payload])
    out.send({"sent": sent})
    sock.close()
    context.term()


# ------------------------------------------------------------------------- driver


def _run_pair(ctx: Any, sub_target: Any, sub_args: tuple[Any, ...], pub_target: Any,
              pub_args: tuple[Any, ...], *, wait_endpoint: bool,
              timeout_s: float) -> dict[str, Any]:
    """Start a subscriber and a publisher process, run both phases, collect figures."""
    ready, go, drained = ctx.Event(), ctx.Event(), ctx.Event()
    sub_out, sub_in = ctx.Pipe(duplex=False)
    pub_out, pub_in = ctx.Pipe(duplex=False)
    sub = ctx.Process(target=sub_target, args=(*sub_args, ready, drained, sub_in), daemon=True)
    sub.start()
    processes = [sub]
    try:
        if wait_endpoint:
            if not sub_out.poll(20):
                raise RuntimeError("raw subscriber did not start")
            pub_args = (sub_out.recv(), *pub_args)
        pub = ctx.Process(target=pub_target, args=(*pub_args, ready, go, drained, pub_in),
                          daemon=True)
        pub.start()
        processes.append(pub)
        if not ready.wait(20):
            raise RuntimeError("subscriber never received the warm-up messages")
        go.set()
        if not sub_out.poll(timeout_s) or not pub_out.poll(5):
            raise RuntimeError("a benchmark process did not report in time")
        result = dict(sub_out.recv())
        result.update(pub_out.recv())
        return result
    finally:
        for process in processes:
            process.join(5)
            if process.is_alive():
                process.kill()
                process.join(5)


def _figures(result: dict[str, Any]) -> dict[str, Any]:
    """Poses per second, counts and latency percentiles of one round."""
    span = result["span_ns"] / 1e9
    rate = result["received"] / span if span > 0 else 0.0
    return {"poses_per_s": round(rate), "sent": result["sent"], "received": result["received"],
            "latency_us": _summary(result["latencies"])}


def _through_bus(ctx: Any, args: argparse.Namespace, timeout_s: float) -> dict[str, Any]:
    """One bus round: a fresh ``torquematch bus`` process, publisher and subscriber."""
    bus = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "bus", "--bus",
         "tcp://127.0.0.1:*,tcp://127.0.0.1:*"],
        stdout=subprocess.PIPE, text=True,
    )
    try:
        line = bus.stdout.readline() if bus.stdout is not None else ""
        if not line:
            raise RuntimeError("the bus process did not start")
        bound = json.loads(line)
        spec = f"{bound['publish']},{bound['subscribe']}"
        return _run_pair(
            ctx, _bus_subscriber, (spec, args.hwm), _bus_publisher,
            (spec, args.joints, args.seconds, args.count, args.rate, args.hwm),
            wait_endpoint=False, timeout_s=timeout_s)
    finally:
        bus.terminate()
        try:
            bus.wait(5)
        except subprocess.TimeoutExpired:
            bus.kill()
            bus.wait(5)


def _median(rounds: list[dict[str, Any]]) -> dict[str, Any]:
    """The median over rounds of each figure (rounds alternate bus and raw, so a change
    of load on a shared machine hits both)."""
    def middle(values: list[float]) -> float:
        return round(float(np.median(values)), 1)

    latencies = [r["latency_us"] for r in rounds if r["latency_us"]["samples"]]
    return {
        "poses_per_s": round(middle([r["poses_per_s"] for r in rounds])),
        "sent": sum(r["sent"] for r in rounds),
        "received": sum(r["received"] for r in rounds),
        "latency_us": {key: middle([lat[key] for lat in latencies])
                       for key in ("p50", "p99", "max")} if latencies else {},
        "rounds": rounds,
    }


def main(args: argparse.Namespace) -> int:
    ctx = mp.get_context("spawn")
    frames = encode(_poses(args.joints)[0], seq=1, stamp_ns=time.time_ns(),
                    source="/bench_publisher")
    sizes = [len(THROUGHPUT_TOPIC), *(len(frame) for frame in frames)]
    timeout_s = args.seconds + args.count / args.rate + 30
    bus_rounds: list[dict[str, Any]] = []
    raw_rounds: list[dict[str, Any]] = []
    try:
        for _ in range(args.rounds):
            bus_rounds.append(_figures(_through_bus(ctx, args, timeout_s)))
            raw_rounds.append(_figures(_run_pair(
                ctx, _raw_subscriber, ("tcp://127.0.0.1:*", args.hwm), _raw_publisher,
                (sizes, args.seconds, args.count, args.rate, args.hwm),
                wait_endpoint=True, timeout_s=timeout_s)))
    except RuntimeError as exc:
        print(f"torquematch bench bus: error: {exc}", file=sys.stderr)
        return 1
    bus_figures, raw_figures = _median(bus_rounds), _median(raw_rounds)
    bus_p50 = bus_figures["latency_us"].get("p50")
    raw_p50 = raw_figures["latency_us"].get("p50")
    p50_ratio = round(bus_p50 / raw_p50, 2) if bus_p50 and raw_p50 else None
    report = {
        "joints": args.joints,
        "frame_bytes": sizes,
        "transport": "tcp loopback",
        "method": {
            "bus": "Publisher.publish (encode) -> torquematch bus process -> "
                   "Subscriber.receive (decode), one process each",
            "raw_pyzmq": "PUB.send_multipart -> SUB.recv_multipart, same frame sizes, "
                         "no proxy, no codec",
            "throughput": f"publisher flat out for {args.seconds} s; subscriber's "
                          "received messages / (last - first arrival)",
            "latency": f"{args.count} messages at {args.rate:g}/s, monotonic clock from "
                       "before encode to after decode",
            "rounds": f"{args.rounds}, alternating bus and raw; figures are medians",
        },
        "bus": bus_figures,
        "raw_pyzmq": raw_figures,
        "throughput_ratio": round(bus_figures["poses_per_s"] / raw_figures["poses_per_s"], 2)
        if raw_figures["poses_per_s"] else None,
        "p50_latency_ratio": p50_ratio,
        "targets": {
            "poses_per_s": TARGET_POSES_PER_S,
            "p50_latency_ratio_max": TARGET_P50_RATIO,
            "throughput_met": bus_figures["poses_per_s"] >= TARGET_POSES_PER_S,
            "latency_met": p50_ratio is not None and p50_ratio <= TARGET_P50_RATIO,
        },
    }
    print(json.dumps(report, indent=2))
    return 0
