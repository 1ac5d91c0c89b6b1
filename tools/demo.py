"""``torquematch demo``: the main job in one command.

Starts ``launch/demo.launch.yaml`` (bus, mocap streamer, torque estimator) on a real clip
of ``$TORQUEMATCH_DATA`` (default: CMU 01_01, forward jumps on a playground, 23 s),
replayed in real time, and follows the graph from outside like any other subscriber:
once a second it prints the pose and feature rates, the vertical ground reaction force
in body weights, the ankle torques and the residual root force the contacts could not
explain. When the clip has played and its features are out (neither a pose nor a feature
frame for `IDLE_END_S`) it stops the graph and prints a summary. While it runs, the graph
is on the default bus (unless that is taken), so ``torquematch topic hz /mocap/pose`` or
``topic echo /features`` in another terminal see it too.

The live lines go to stdout; the graph's own log lines go to stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocol.bus import Subscriber
from protocol.codec import ProtocolError
from protocol.endpoints import BusEndpoints
from protocol.messages import SEMANTIC_JOINTS, Features, Pose
from tools.arguments import positive_float
from tools.data import DataError, data_dir
from tools.launch_engine.testing import free_bus

DEFAULT_CLIP = "cmu_asfamc/01/01_01.amc"
LAUNCH_FILE = Path(__file__).resolve().parent.parent / "launch" / "demo.launch.yaml"
STARTUP_TIMEOUT_S = 60.0
"""How long to wait for the first pose (the estimator's first model build included)."""
IDLE_END_S = 2.0
"""The clip is over when neither a pose nor a feature frame has arrived for this long."""
STOP_TIMEOUT_S = 5.0
GRAVITY = 9.81
ANKLES = (SEMANTIC_JOINTS.index("lankle"), SEMANTIC_JOINTS.index("rankle"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--clip", type=Path,
                        help=f"clip to replay (default: $TORQUEMATCH_DATA/{DEFAULT_CLIP})")
    parser.add_argument("--speed", type=positive_float, default=1.0,
                        help="times real time (default 1)")
    parser.add_argument("--loop", action="store_true",
                        help="replay the clip until Ctrl-C")
    parser.add_argument("--bus", metavar="PUB,SUB",
                        help="bus endpoints (default: $TORQUEMATCH_BUS, else loopback; "
                             "free loopback ports if those are taken)")


@dataclass
class Tally:
    """What the demo has seen of the graph so far."""

    poses: int = 0
    features: int = 0
    last_message_s: float = 0.0
    vertical_bw: list[float] = field(default_factory=list)
    ankle_torques: list[tuple[float, float]] = field(default_factory=list)
    residual_bw: list[float] = field(default_factory=list)

    def add(self, features: Features) -> None:
        self.features += 1
        self.vertical_bw.append(float(features.contact_force[2]) / GRAVITY)
        torques = np.linalg.norm(features.torques[list(ANKLES)], axis=1)
        self.ankle_torques.append((float(torques[0]), float(torques[1])))
        self.residual_bw.append(float(np.linalg.norm(features.residual[:3])) / GRAVITY)


def _clip_path(args: argparse.Namespace) -> Path:
    if args.clip is not None:
        if not args.clip.is_file():
            raise DataError(f"--clip {args.clip}: no such file")
        return args.clip
    clip = data_dir() / DEFAULT_CLIP
    if not clip.is_file():
        raise DataError(f"{clip}: the default demo clip is missing from the data folder")
    return clip


def _bus(args: argparse.Namespace) -> BusEndpoints:
    if args.bus:
        return BusEndpoints.parse(args.bus)
    endpoints = BusEndpoints.from_environment()
    if _taken(endpoints):
        chosen = BusEndpoints.parse(free_bus())
        print(f"demo: the bus {endpoints} is in use; using {chosen}", file=sys.stderr)
        return chosen
    return endpoints


def _taken(endpoints: BusEndpoints) -> bool:
    """Whether something already listens on a tcp endpoint of ``endpoints``."""
    import socket

    for endpoint in (endpoints.publish, endpoints.subscribe):
        if not endpoint.startswith("tcp://"):
            continue
        host, _, port = endpoint.removeprefix("tcp://").rpartition(":")
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=0.2):
                return True
        except OSError:
            continue
    return False


def _row(elapsed_s: float, tally: Tally, since: tuple[int, int], span_s: float) -> str:
    poses_hz = (tally.poses - since[0]) / span_s
    features_hz = (tally.features - since[1]) / span_s
    recent = slice(since[1], None)
    if tally.features > since[1]:
        vertical = max(tally.vertical_bw[recent])
        left, right = np.max(np.array(tally.ankle_torques[recent]), axis=0)
        residual = float(np.median(tally.residual_bw[recent])) * 100
        physics = f"{vertical:8.2f} {left:8.2f} {right:8.2f} {residual:9.1f}"
    else:
        physics = f"{'-':>8} {'-':>8} {'-':>8} {'-':>9}"
    return f"{elapsed_s:6.1f} {poses_hz:8.1f} {features_hz:9.1f} {physics}"


HEADER = (f"{'t (s)':>6} {'poses/s':>8} {'feats/s':>9} {'GRF (BW)':>8} {'|T| lank':>8} "
          f"{'|T| rank':>8} {'resid %BW':>9}")
UNITS = "        GRF: peak vertical ground reaction force; |T|: peak ankle torque, N·m/kg"


def _follow(sub: Subscriber, graph: subprocess.Popen[bytes], loop: bool) -> Tally:
    """Receive poses and features until the clip is over (or Ctrl-C); print a row every
    second once poses flow."""
    tally = Tally()
    start = last_row = time.monotonic()
    since = (0, 0)
    with contextlib.suppress(KeyboardInterrupt):
        while True:
            now = time.monotonic()
            if graph.poll() is not None:
                raise RuntimeError(f"the graph stopped (exit {graph.returncode}); "
                                   "see its log above")
            if tally.poses == 0:
                if now - start > STARTUP_TIMEOUT_S:
                    raise RuntimeError(
                        f"no pose on /mocap/pose within {STARTUP_TIMEOUT_S:.0f} s")
                last_row = now
            elif not loop and now - tally.last_message_s > IDLE_END_S:
                break
            elif now - last_row >= 1.0:
                print(_row(now - start, tally, since, now - last_row), flush=True)
                last_row, since = now, (tally.poses, tally.features)
            try:
                received = sub.receive(0.1)
            except ProtocolError:
                continue
            if received is None:
                continue
            if isinstance(received.message, Pose):
                tally.poses += 1
                tally.last_message_s = time.monotonic()
            elif isinstance(received.message, Features):
                tally.add(received.message)
                tally.last_message_s = time.monotonic()
    return tally


def _stop(graph: subprocess.Popen[bytes]) -> None:
    if graph.poll() is None:
        os.killpg(graph.pid, signal.SIGINT)
        try:
            graph.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            os.killpg(graph.pid, signal.SIGKILL)
            graph.wait(STOP_TIMEOUT_S)


def _summary(clip: Path, tally: Tally) -> dict[str, object]:
    vertical = np.array(tally.vertical_bw)
    ankles = np.array(tally.ankle_torques).reshape(-1, 2)
    residual = np.array(tally.residual_bw)
    return {
        "clip": str(clip),
        "poses": tally.poses,
        "feature_frames": tally.features,
        "peak_vertical_grf_bw": round(float(vertical.max()), 3) if vertical.size else None,
        "peak_ankle_torque_nm_per_kg": (
            [round(float(v), 3) for v in ankles.max(axis=0)] if ankles.size else None),
        "median_residual_force_bw": round(float(np.median(residual)), 4) if residual.size
        else None,
    }


def main(args: argparse.Namespace) -> int:
    try:
        clip = _clip_path(args)
        endpoints = _bus(args)
    except (DataError, ValueError) as error:
        print(f"torquematch demo: {error}", file=sys.stderr)
        return 2
    command = [sys.executable, "-m", "tools.cli", "launch", str(LAUNCH_FILE),
               f"clip:={clip}", f"speed:={args.speed}", f"loop:={str(args.loop).lower()}",
               "--bus", str(endpoints)]
    print(f"demo: replaying {clip} through streamer -> torque estimator on {endpoints}\n"
          f"      (try `torquematch topic hz /mocap/pose` in another terminal; Ctrl-C stops)",
          file=sys.stderr)
    with Subscriber(endpoints, ["/mocap/pose", "/features"]) as sub:
        graph = subprocess.Popen(command, stdout=sys.stderr, start_new_session=True)
        try:
            print(HEADER + "\n" + UNITS, flush=True)
            tally = _follow(sub, graph, args.loop)
        except RuntimeError as error:
            print(f"torquematch demo: {error}", file=sys.stderr)
            return 1
        finally:
            _stop(graph)
    print(json.dumps(_summary(clip, tally), indent=2))
    return 0
