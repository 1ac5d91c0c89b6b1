"""Mocap streamer: mocap file readers, resampling and kinematics (the pure core), and the node.

The core (everything but ``node.py``; no ZeroMQ) is what tools and the other engineers use::

    from nodes.mocap_streamer import load_clip, resample, forward_kinematics

    motion = load_clip("cmu_asfamc/02/02_01.amc")     # or .bvh, .amc.gz, .bvh.gz
    motion.skeleton              # protocol.messages.Skeleton (offsets m, rest rotations wxyz,
                                 # semantic (10,) indices of SEMANTIC_JOINTS)
    motion.root_positions        # (T, 3) float64, metres, Z-up world
    motion.rotations             # (T, J, 4) float64, wxyz, local joint rotations
    motion.rate_hz, motion.name, motion.source, motion.frames, motion.pose(k)
    motion30 = resample(motion, 30.0)                  # SLERP, exact at source sample times
    positions, world_rotations = forward_kinematics(
        motion.skeleton, motion.root_positions, motion.rotations)  # (T, J, 3), (T, J, 4)

API
---
``load_clip(path, *, units=None, joint_map=None, skeleton=None, rate_hz=None) -> Motion``
    BVH or ASF/AMC, plain or ``.gz``. ``units``: ``"m" "cm" "mm" "in" "cmu"`` or metres per
    unit (default: the ASF's, or inferred from a BVH skeleton's size). ``joint_map``: semantic
    joint -> joint name for skeletons the rules do not resolve. ``skeleton``: the ASF of an
    AMC (default: the one beside it, e.g. ``02.asf``, ``HDM_bd.asf``). ``rate_hz``: an AMC's
    rate (default: from an HDM05 name, else 120 Hz).
``load_clips(paths, ...) -> list[LoadResult]``
    A batch; a bad file is reported in its result (``.error``) and the rest still load.
``Motion``
    Frozen; read-only arrays; ``slice(start, stop)``, ``pose(frame) -> Pose``,
    ``time_ns(frame)``, ``duration_s``.
``resample(motion, rate_hz) -> Motion``
    Rotation interpolation along the shortest arc, root positions linearly.
``forward_kinematics(skeleton, root_positions, rotations) -> (positions, world_rotations)``
    Vectorised over frames, in the conventions of ``protocol/messages.py``.
``standing_height(skeleton) -> float``
    Metres, from bone lengths (ankle up to head, plus the skull's end site).
``MocapFormatError(ValueError)``
    ``.path``, ``.line`` (1-based or None), ``.reason``; ``str()`` is ``"file:line: reason"``.
    ``JointMapError`` (a subclass) has ``.missing``, the unresolved semantic joints.
``limits``
    What the readers accept (file size and lines, joints, depth, frame time, magnitudes,
    live-stream lines); beyond it a `MocapFormatError` names the file and line.
``resolve_semantic(names, parents, *, joint_map=None)``, ``KNOWN_MAPS``
    The semantic joint map (see ``semantic.py`` for the rules).
``Y_UP_TO_Z_UP``
    The root rest rotation every reader uses: source +Z (facing) -> world +X, source +Y (up)
    -> world +Z, source +X (the performer's left) -> world +Y.

Semantic joints (``skeleton.semantic``) are joints, i.e. pivots: for CMU/HDM05 ASF,
``lwrist`` is the joint ``lwrist`` (the start of the wrist bone, the end of ``lradius``),
``lankle`` is ``lfoot``, ``lelbow`` ``lradius``, ``lknee`` ``ltibia``, ``chest`` ``thorax``; for
BVH the joint of that name (``LeftHand``, ``LeftFoot``, ``LeftForeArm``, ``LeftLeg``, the
spine joint the arms branch from).

The node (``node.py``, ``torquematch run mocap_streamer``) streams a file, a bag, a live
BVH broadcast over TCP or another publisher's poses, each a `Source` of ``sources.py``;
``streaming.py`` holds their pure parts (playback schedule, incremental BVH parser,
reconnecting TCP client, pose validation).

Conventions of the readers: joints are ordered parents first with the root at 0; BVH ``End
Site`` blocks and the ends of ASF leaf bones are leaf joints ``<name>_end`` with identity
rotation; ASF joints are world-aligned (joint ``j`` at the start of bone ``j``, rest
orientations identity, ``q = C M C^-1``); all rest rotations are identity except the root's
(`Y_UP_TO_Z_UP`). See ``bvh.py`` and ``asfamc.py`` for each format's details.
"""

from .errors import JointMapError, MocapFormatError
from .loader import LoadResult, find_asf, load_clip, load_clips
from .motion import Y_UP_TO_Z_UP, Motion, forward_kinematics, resample, standing_height
from .semantic import KNOWN_MAPS, resolve_semantic

__all__ = [
    "KNOWN_MAPS",
    "Y_UP_TO_Z_UP",
    "JointMapError",
    "LoadResult",
    "MocapFormatError",
    "Motion",
    "find_asf",
    "forward_kinematics",
    "load_clip",
    "load_clips",
    "resample",
    "resolve_semantic",
    "standing_height",
]
