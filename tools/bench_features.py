"""``torquematch bench features``: input frames per second of the feature pipeline.

Runs the torque estimator's offline pipeline (`nodes.torque_estimator.estimate`, default
settings: canonical body, zero-phase filter, 30 Hz output) over the clips of ``labels.csv``
in the data folder (``--data``, default ``$TORQUEMATCH_DATA``), in this one process, so on
one core. ``--limit N`` takes N clips spread evenly over the list (every source is in the
sample; ``--every-frame`` evaluates every input frame, not just the output frames). Prints
one JSON object on stdout: clip and frame counts, seconds per stage (file
loading, model building, then the pipeline's own stages), input frames per second of the
pipeline (model building included, file parsing not, since that is the readers' cost) and
with loading, microseconds per input frame per stage, and the target (5,000 input
frames/s on one core). The numba kernel is compiled (or loaded from its cache) before the
clock starts.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

from tools.arguments import positive_int

logger = logging.getLogger(__name__)

TARGET_FRAMES_PER_S = 5000.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, help="the mocap folder with labels.csv "
                        "(default: $TORQUEMATCH_DATA)")
    parser.add_argument("--limit", type=positive_int,
                        help="only N clips, spread evenly over labels.csv")
    parser.add_argument("--body", choices=("canonical", "actor"), default="canonical")
    parser.add_argument("--rate", type=float, default=30.0, help="output rate, Hz (default 30)")
    parser.add_argument("--every-frame", action="store_true",
                        help="features of every input frame (output rate = each clip's rate)")


def sample(rows: list[dict[str, str]], limit: int | None) -> list[dict[str, str]]:
    """``limit`` rows spread evenly over ``rows`` (all of them without a limit)."""
    if limit is None or limit >= len(rows):
        return rows
    step = len(rows) / limit
    return [rows[int(i * step)] for i in range(limit)]


def main(args: argparse.Namespace) -> int:
    import numpy as np

    from nodes.mocap_streamer import load_clip
    from nodes.torque_estimator import BodyConfig, build_body, estimate
    from nodes.torque_estimator.dynamics import Stopwatch
    from tools.db import read_labels

    data = args.data or (Path(os.environ["TORQUEMATCH_DATA"]) if os.environ.get(
        "TORQUEMATCH_DATA") else None)
    if data is None or not (data / "labels.csv").is_file():
        print("torquematch bench features: error: give --data DIR (a folder with labels.csv) "
              "or set TORQUEMATCH_DATA", file=sys.stderr)
        return 2
    try:
        rows = sample(list(read_labels(data / "labels.csv").values()), args.limit)
    except (OSError, ValueError) as error:
        print(f"torquematch bench features: error: {error}", file=sys.stderr)
        return 2
    if not rows:
        print(f"torquematch bench features: error: {data / 'labels.csv'} lists no clip",
              file=sys.stderr)
        return 2

    config = BodyConfig(body=args.body)
    warm = load_clip(data / rows[0]["file"])
    estimate(build_body(warm.skeleton, config), warm.root_positions[:8], warm.rotations[:8],
             warm.rate_hz)

    timer = Stopwatch()
    bodies = {}
    input_frames = output_frames = 0
    for row in rows:
        timer.start()
        motion = load_clip(data / row["file"])
        timer.lap("load")
        key = motion.skeleton.fingerprint()
        if key not in bodies:
            bodies[key] = build_body(motion.skeleton, config)
        timer.lap("model")
        rate = motion.rate_hz if args.every_frame else args.rate
        track = estimate(bodies[key], motion.root_positions, motion.rotations, motion.rate_hz,
                         output_rate_hz=rate, timer=timer)
        if not all(np.isfinite(getattr(track.features, name)).all()
                   for name in ("com", "torques", "positions", "rotations", "contact_force",
                                "residual")):
            logger.warning("%s: non-finite features", row["file"])
        input_frames += track.input_frames
        output_frames += len(track.frame)
    seconds = dict(timer.seconds)
    pipeline = sum(v for k, v in seconds.items() if k != "load")
    rate = input_frames / pipeline
    report = {
        "clips": len(rows),
        "skeletons": len(bodies),
        "input_frames": input_frames,
        "output_frames": output_frames,
        "cores": 1,
        "settings": {"body": args.body, "filter": "zero-phase",
                     "output_rate_hz": "input rate" if args.every_frame else args.rate},
        "seconds": {k: round(v, 3) for k, v in seconds.items()},
        "pipeline_seconds": round(pipeline, 3),
        "input_frames_per_s": round(rate, 1),
        "input_frames_per_s_with_loading": round(input_frames / (pipeline + seconds["load"]), 1),
        "us_per_input_frame": {k: round(v / input_frames * 1e6, 2) for k, v in seconds.items()},
        "target_input_frames_per_s": TARGET_FRAMES_PER_S,
        "meets_target": rate >= TARGET_FRAMES_PER_S,
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    print(json.dumps(report, indent=2))
    return 0
