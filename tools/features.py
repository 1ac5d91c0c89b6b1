"""``torquematch features CLIP -o OUT.npz``: physics-based features of one mocap clip.

Reads the clip (BVH or ASF/AMC, ``.gz`` too) with the mocap streamer's readers, builds the
body model of its skeleton and runs the torque estimator's offline pipeline (zero-phase
filter by default, ``--causal`` for the live node's numbers). ``OUT.npz`` holds one array per
feature set plus contact forces, residuals and frame times (`estimator.track_arrays` lists
them), and the settings used (``skeleton``, ``clip``, ``rate_hz``, ``input_rate_hz``,
``mass_kg``, ``body``, ``sex``, ``filter``, ``cutoff_hz``, ``impact_cutoff_hz``,
``sharp_cutoff_hz``, ``segments``, ``skipped``, ``implausible``: frames no ground explains,
also a warning on stderr); load it with ``np.load(OUT, allow_pickle=False)``.
``--dump-model M.xml`` writes the MJCF of the body. A one-line summary goes to stderr; an
unreadable clip or a bad option is one line there too, with exit status 2.

``--report`` checks the estimator against simulated truth instead (`simulation.report`): the
actor body of CLIP's skeleton is simulated in MuJoCo tracking the clip (free fall, one-leg
balance, drops from 4 and 10 cm, a hop, a weight shift on two feet, sitting on a box, a
crouch on hands and feet), and the estimator, given only the recorded poses at
120 Hz and at 30 Hz, is compared with the simulated torques and ground forces; one JSON
object on stdout (about a minute on one core).
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from tools.arguments import positive_float
from tools.errors import CommandError

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("clip", type=Path, metavar="CLIP", help="a .bvh or .amc clip (.gz too)")
    parser.add_argument("-o", "--output", type=Path, metavar="OUT.npz",
                        help="where to write the features")
    parser.add_argument("--rate", type=positive_float, default=30.0,
                        help="output frame rate in Hz (default 30)")
    parser.add_argument("--mass", type=positive_float, default=70.0,
                        help="total body mass in kg (default 70)")
    parser.add_argument("--body", choices=("canonical", "actor"), default="canonical",
                        help="the same body for every actor (default) or the actor's bones")
    parser.add_argument("--sex", choices=("male", "female"), default="male",
                        help="de Leva table (default male)")
    parser.add_argument("--cutoff", type=positive_float, default=6.0,
                        help="low-pass cut-off in Hz (default 6)")
    parser.add_argument("--impact-cutoff", type=positive_float, default=20.0,
                        help="cut-off in Hz around landings and take-offs (default 20; at or "
                             "below --cutoff: no impact filtering)")
    parser.add_argument("--sharp-cutoff", type=positive_float, default=35.0,
                        help="cut-off in Hz tried next around the landings and take-offs the "
                             "ground explains at --impact-cutoff, kept where it explains it "
                             "closely (default 35; at or below --impact-cutoff: not tried)")
    parser.add_argument("--causal", action="store_true",
                        help="causal filter, as the live node (default zero-phase)")
    parser.add_argument("--no-ground", action="store_true",
                        help="no ground contact: the whole root wrench is residual")
    parser.add_argument("--dump-model", type=Path, metavar="M.xml",
                        help="write the MJCF of the body model")
    parser.add_argument("--units", help="clip units (m cm mm in cmu, or metres per unit)")
    parser.add_argument("--joint-map", metavar="MAP",
                        help="semantic joints for unknown skeletons, e.g. lwrist=LeftHand,...")
    parser.add_argument("--report", action="store_true",
                        help="print the estimator's errors against simulated truth on CLIP's "
                             "body (JSON) instead of writing features")


def _write(path: Path, data: bytes) -> None:
    try:
        path.write_bytes(data)
    except OSError as error:
        raise CommandError(f"cannot write {path}: {error}") from error


def _report(motion: Any, args: argparse.Namespace, config: Any) -> None:
    """The ground-truth figures on the actor body of the clip's skeleton (module docstring)."""
    from nodes.torque_estimator import BodyConfig, build_body
    from nodes.torque_estimator.model import qpos_from_poses
    from nodes.torque_estimator.simulation import RATE, interpolate, report, smooth_reference

    body = build_body(motion.skeleton, BodyConfig(mass_kg=args.mass, sex=args.sex, body="actor"))
    qpos = qpos_from_poses(body, motion.root_positions, motion.rotations)
    if len(qpos) < 2:
        raise CommandError(f"{args.clip}: --report needs a clip of at least 2 frames")
    smooth = smooth_reference(body, qpos, motion.rate_hz)
    reference = np.stack([interpolate(body, smooth, t, motion.rate_hz)
                          for t in np.arange(round(motion.duration_s * RATE) + 1) / RATE])
    figures = report(body, reference, config=dataclasses.replace(config, max_root_speed=100.0))
    print(json.dumps({"clip": motion.name, "body": "actor", "mass_kg": args.mass,
                      "scenarios": figures}, indent=2))


def main(args: argparse.Namespace) -> int:
    from nodes.mocap_streamer import MocapFormatError, load_clip
    from nodes.mocap_streamer.semantic import parse_joint_map
    from nodes.torque_estimator import BodyConfig, EstimatorConfig, build_body, estimate
    from nodes.torque_estimator.estimator import IMPLAUSIBLE_BW, track_arrays

    if args.output is None and args.dump_model is None and not args.report:
        raise CommandError("nothing to do: give -o OUT.npz, --dump-model M.xml or --report")
    try:
        joint_map = parse_joint_map(args.joint_map) if args.joint_map else None
        motion = load_clip(args.clip, units=args.units, joint_map=joint_map)
    except (OSError, MocapFormatError, ValueError) as error:
        raise CommandError(str(error)) from error
    try:
        body = build_body(motion.skeleton, BodyConfig(mass_kg=args.mass, sex=args.sex,
                                                      body=args.body))
        config = EstimatorConfig(cutoff_hz=args.cutoff, impact_cutoff_hz=args.impact_cutoff,
                                 sharp_cutoff_hz=args.sharp_cutoff, causal=args.causal,
                                 ground=not args.no_ground)
        track = (None if args.output is None else
                 estimate(body, motion.root_positions, motion.rotations, motion.rate_hz,
                          config=config, output_rate_hz=args.rate))
    except ValueError as error:
        raise CommandError(f"{args.clip}: {error}") from error
    if args.dump_model is not None:
        _write(args.dump_model, body.xml.encode("utf-8"))
    if args.report:
        _report(motion, args, config)
    if track is None:
        return 0
    arrays: dict[str, Any] = dict(track_arrays(track, body))
    arrays.update(
        skeleton=np.array(motion.skeleton.fingerprint()), clip=np.array(motion.name),
        rate_hz=np.array(args.rate), input_rate_hz=np.array(motion.rate_hz),
        mass_kg=np.array(args.mass), body=np.array(args.body), sex=np.array(args.sex),
        filter=np.array("causal" if args.causal else "zero-phase"),
        cutoff_hz=np.array(args.cutoff), impact_cutoff_hz=np.array(config.impact_cutoff_hz),
        sharp_cutoff_hz=np.array(config.sharp_cutoff_hz),
        segments=np.array(track.segments), skipped=np.array(track.skipped),
        implausible=np.array(track.implausible),
    )
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    _write(args.output, buffer.getvalue())
    logger.info(
        "%s: %d input frames at %g Hz -> %d output frames at %g Hz (%d segments, %d skipped) "
        "-> %s", motion.name, track.input_frames, motion.rate_hz, len(track.frame), args.rate,
        track.segments, track.skipped, args.output,
    )
    if track.implausible:
        logger.warning(
            "%s: %d output frames need more than %g body weights that no ground contact "
            "explains: a glitch in the clip; their torques are not physical", motion.name,
            track.implausible, IMPLAUSIBLE_BW,
        )
    return 0
