"""Inverse dynamics of a pose sequence on a `BodyModel`, with ground contact.

Stages, each a function or class shared by the offline pipeline and the live node (which
runs them one frame at a time and gets the same numbers):

1. **Segments** (`jump_starts`). A frame starts a new segment when the step from the previous
   frame is not physical: the root moves faster than `EstimatorConfig.max_root_speed` or any
   joint turns faster than `EstimatorConfig.max_joint_speed` (mocap glitches: CMU 03_02's root
   jump and arm snap, the T-pose and blending frames at the start of CMU BVH 10_01/10_03,
   HDM05's knee flip). Filtering and differences restart at a segment start instead of
   smearing the glitch into a spike. The live node also restarts at a gap in the sequence
   numbers or time stamps.
2. **Low-pass filter** (`Smoother`): Butterworth of `EstimatorConfig.order` at
   `EstimatorConfig.cutoff_hz` on the root position and the quaternion components (made
   sign-continuous first, renormalised after). Offline zero-phase (forward-backward), the
   segment extended at both ends by `PAD_S` of the quadratic fitted to its first and last
   `FIT_S` (mirror padding would flip the acceleration there); live causal, started at the
   segment's first frame in steady state (no transient).
   **Impacts** (offline only, `impact_windows`): a landing from flight is an impulse the
   low-pass filter smears into the flight before it and flattens, and a take-off into
   flight its mirror, smeared into the flight after it. Around each touch-down and take-off
   the positions, velocities and accelerations are blended towards those of the signal
   filtered at `EstimatorConfig.impact_cutoff_hz`, over a short window either side and,
   after a landing, a longer one over the support (the foot's bounce and rocking), each
   window kept only where the ground explains it; a window kept is tried again at
   `EstimatorConfig.sharp_cutoff_hz`, which it keeps where the ground explains that closely
   (`estimator.SHARP_EXPLAINED_BW`: a clean landing keeps the impact's band above 20 Hz, a
   noisy one the 20 Hz it had). Walking never flies, so its heel strikes keep the normal
   filter. **Quiet support** (offline only, `quiet_windows`): long single support, one foot
   still on the floor and the other lifted with no change of either within
   `QUIET_MARGIN_S` and no impact window, is blended towards the impact cut-off too, and on
   towards the sharp one, each where the segment's marker noise allows it
   (`quiet_support_allowed`, measured above `NOISE_BAND_HZ`) and the ground explains the
   sharper band as well as the one below (`explained_quiet`): a one-leg balance keeps the
   swing of its ground force. (A higher
   cut-off everywhere, the unfiltered signal at landings, and a higher cut-off for the
   whole-body wrench alone, hence the ground forces, were measured and rejected: marker
   noise then makes force and torque peaks that no human produces; the README has the
   figures.)
3. **Differences** (`differences`, `segment_kinematics`): ``d_i = mj_differentiatePos(q_i,
   q_{i+1}) / dt``; velocity ``(d_{i-1} + d_i) / 2`` and acceleration ``(d_i - d_{i-1}) /
   dt`` (central differences, so the live node lags one input frame). Offline, a segment's
   first and last frames take their missing neighbour from the filter's extrapolation; live,
   they use the one-sided difference and zero acceleration; a one-frame segment is at rest.
4. **Inverse dynamics** (`InverseDynamics`): `mujoco.mj_inverse` with MuJoCo's contacts
   disabled gives ``qfrc_inverse``; its 6 root components are the wrench the environment
   must supply. Ground reaction forces at the contact points (`contact`) explain it as well
   as the friction cone allows (offline, over a handover between the feet, sharing the load
   by the smooth transition ratio: `contact`; on hands and feet alone the palms priced like
   the feet: `InverseDynamics.priors`); the rest is the *residual*. A point's speed
   for the contact rule is the smaller of its two half-step speeds (``v ∓ J q̈ dt/2``),
   counting only the upward part of the vertical velocity: a foot that touches down stops
   during the next half frame and one that lifts off started in the last, and both are in
   contact. Joint torques are ``qfrc_inverse - J_cᵀ f_c`` on the ball joints' DOFs: 3D
   torques in each joint's own (child body) frame, the torque the parent segment applies to
   the joint's subtree.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np
from scipy import signal

from .contact import (
    EDGES,
    ContactRule,
    contact_weights,
    friction_edges,
    solve_contacts,
    transition_rows,
    transition_shares,
    wrench_columns,
)
from .model import GRAVITY, BodyModel


class Stopwatch:
    """Seconds spent per stage, accumulated over calls (``torquematch bench features``)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._last = time.perf_counter()

    def start(self) -> None:
        """Start timing the next stage now."""
        self._last = time.perf_counter()

    def lap(self, stage: str) -> None:
        """Charge the time since the last lap (or `start`) to ``stage``."""
        now = time.perf_counter()
        self.seconds[stage] = self.seconds.get(stage, 0.0) + now - self._last
        self._last = now


@dataclass(frozen=True, slots=True, kw_only=True)
class EstimatorConfig:
    """Filtering, segmentation and contact settings of the inverse dynamics."""

    cutoff_hz: float = 6.0        # low-pass cut-off, Hz
    impact_cutoff_hz: float = 20.0  # cut-off around touch-downs (zero-phase only), Hz
    sharp_cutoff_hz: float = 35.0  # tried next where the ground explains the impact cut-off
                                   # (not above impact_cutoff_hz: never), Hz
    impact_speed: float = 0.5     # m/s, a foot arriving faster is a touch-down (0: never)
    order: int = 2                # Butterworth order (doubled by the zero-phase filter)
    causal: bool = False          # causal filter (live) instead of zero-phase (offline)
    max_root_speed: float = 12.0  # m/s, faster root steps start a new segment
    max_joint_speed: float = 60.0  # rad/s, faster joint steps start a new segment
    ground: bool = True           # estimate ground contact (False: no floor, all residual)
    transition: bool = True       # smooth transition ratio over handovers (zero-phase only)
    planted_hands: bool = True    # on hands and feet alone the palms get the feet's prior
    take_offs: bool = True        # take-offs into flight are impacts too (zero-phase only)
    quiet: bool = True            # quiet support of a low-noise clip takes the impact
                                  # cut-off (zero-phase only)
    contact: ContactRule = field(default_factory=ContactRule)

    def __post_init__(self) -> None:
        for name in ("cutoff_hz", "impact_cutoff_hz", "sharp_cutoff_hz", "max_root_speed",
                     "max_joint_speed"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"`{name}` must be > 0, got {value}")
        if not (math.isfinite(self.impact_speed) and self.impact_speed >= 0):
            raise ValueError(f"`impact_speed` must be >= 0, got {self.impact_speed}")
        if not 1 <= self.order <= 8:
            raise ValueError(f"`order` must be in [1, 8], got {self.order}")


def heading_yaw(root_rotation: np.ndarray, heading_axes: np.ndarray) -> np.ndarray:
    """Yaw of the body frame about world Z, radians (see `features` for the definition).

    Parameters
    ----------
    root_rotation : (T, 3, 3) array_like
        Root body orientations.
    heading_axes : (3, 3) array_like
        Columns forward, left, up of the body frame in the root frame.
    """
    frame = np.einsum("tij,jk->tik", root_rotation, heading_axes)
    x = frame[:, 0, 0] + frame[:, 1, 1]
    y = frame[:, 1, 0] - frame[:, 0, 1]
    return np.asarray(np.arctan2(y, x))


def quaternion_columns(body: BodyModel) -> np.ndarray:
    """``(Q, 4)`` qpos columns of every quaternion (root first, then ball joints)."""
    starts = np.concatenate([[3], body.ball_qpos])
    return starts[:, None] + np.arange(4)


def jump_starts(qpos: np.ndarray, body: BodyModel, rate_hz: float, config: EstimatorConfig
                ) -> np.ndarray:
    """Which frames start a new segment because the step into them is not physical.

    Parameters
    ----------
    qpos : (T, nq) array_like
        Unfiltered qpos.

    Returns
    -------
    (T,) ndarray of bool
        ``True`` at frame 0 and after every jump.
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    starts = np.zeros(len(qpos), dtype=bool)
    if len(qpos) == 0:
        return starts
    starts[0] = True
    if len(qpos) == 1:
        return starts
    step = np.linalg.norm(np.diff(qpos[:, 0:3], axis=0), axis=1) * rate_hz
    quats = qpos[:, quaternion_columns(body)]
    dots = np.abs(np.einsum("tqk,tqk->tq", quats[1:], quats[:-1]))
    angles = 2.0 * np.arccos(np.minimum(dots, 1.0)).max(axis=1) * rate_hz
    starts[1:] = (step > config.max_root_speed) | (angles > config.max_joint_speed)
    return starts


def segment_bounds(starts: np.ndarray) -> list[tuple[int, int]]:
    """``[(begin, end), ...]`` half-open frame ranges of the segments ``starts`` marks."""
    begins = np.flatnonzero(starts).tolist()
    return list(zip(begins, [*begins[1:], len(starts)][: len(begins)], strict=True))


def continuous_signs(quats: np.ndarray, previous: np.ndarray | None = None) -> np.ndarray:
    """Quaternions ``(T, Q, 4)`` with signs flipped so each is on its predecessor's side.

    ``previous`` ``(Q, 4)`` is the (already continuous) quaternion before the first frame.
    """
    quats = np.array(quats, dtype=np.float64)
    if len(quats) == 0:
        return quats
    dots = np.einsum("tqk,tqk->tq", quats[1:], quats[:-1])
    flips = np.concatenate([np.ones((1, quats.shape[1])), np.where(dots < 0.0, -1.0, 1.0)])
    if previous is not None:
        flips[0] = np.where(np.einsum("qk,qk->q", quats[0], previous) < 0.0, -1.0, 1.0)
    return quats * np.cumprod(flips, axis=0)[:, :, None]


PAD_S = 0.5
"""Seconds of extrapolated signal added at each end of a segment for zero-phase filtering."""

FIT_S = 0.1
"""Seconds at each end of a segment the extrapolation's quadratic is fitted to."""


def _extrapolate(tail: np.ndarray, count: int) -> np.ndarray:
    """``count`` frames continuing ``tail (n, D)`` (last row = the edge) by a least-squares
    quadratic (a line for two frames, a constant for one), so that filtering keeps the
    segment's velocity and acceleration at its edges."""
    frames = len(tail)
    degree = min(2, frames - 1)
    t = np.arange(frames, dtype=np.float64) - (frames - 1)
    basis = np.vander(t, degree + 1)
    coefficients = np.linalg.lstsq(basis, tail, rcond=None)[0]
    ahead = np.vander(np.arange(1, count + 1, dtype=np.float64), degree + 1)
    return np.asarray(ahead @ coefficients)


IMPACT_LEAD_S = 0.1
"""Seconds of flight kept at the impact cut-off before a touch-down and after a take-off."""

IMPACT_CORE_S = 0.1
"""Seconds of support in an impact's core window, after a touch-down or before a take-off."""

IMPACT_TAIL_S = 0.4
"""Seconds of support kept at the impact cut-off after a touch-down, the core's and its
extension's."""

IMPACT_LOOK_S = 0.02
"""Seconds before and after a frame over which a foot's arrival and stop are measured."""

FLIGHT_S = 0.05
"""Seconds without a planted foot before a touch-down (after a take-off) that make it a
landing from flight (a take-off into flight)."""

IMPACT_RAMP_S = 0.05
"""Seconds of the raised-cosine ramp from the impact cut-off back to the normal one."""

SHARP_EDGE_S = 0.1
"""Seconds at either end of a segment where no window takes the sharp cut-off: there one
side of the impact is the filter's extrapolation, and the sharper band amplifies that guess
(HDM05's hops, cut mid-landing: one edge peak 6.1 → 8.0 N·m/kg at 35 Hz, 0.7 inside)."""


def _filtfilt(sos: np.ndarray | None, signal_: np.ndarray) -> np.ndarray:
    """Zero-phase filtering along frames (unfiltered without sections)."""
    if sos is None:
        return signal_.copy()
    return np.asarray(signal.sosfiltfilt(sos, signal_, axis=0, padlen=0))


class Smoother:
    """The low-pass filter of one rate (see the module docstring)."""

    def __init__(self, body: BodyModel, rate_hz: float, config: EstimatorConfig) -> None:
        self.body = body
        self.columns = quaternion_columns(body)
        self.causal = config.causal
        self.rate_hz = float(rate_hz)
        self.config = config
        nyquist = 0.5 * rate_hz
        self.sos: np.ndarray | None = None
        self.impact_sos: np.ndarray | None = None
        self.sharp_sos: np.ndarray | None = None
        self.pad = max(round(PAD_S * rate_hz), 3 * (2 * config.order + 1))
        self.fit = max(3, round(FIT_S * rate_hz))
        if config.cutoff_hz < 0.95 * nyquist:
            self.sos = signal.butter(config.order, config.cutoff_hz, fs=rate_hz, output="sos")
            self.steady = signal.sosfilt_zi(self.sos)
        if config.impact_cutoff_hz < 0.95 * nyquist:
            self.impact_sos = signal.butter(config.order, config.impact_cutoff_hz, fs=rate_hz,
                                            output="sos")
            if config.sharp_cutoff_hz > config.impact_cutoff_hz:
                self.sharp_sos = (signal.butter(config.order, config.sharp_cutoff_hz,
                                                fs=rate_hz, output="sos")
                                  if config.sharp_cutoff_hz < 0.95 * nyquist else None)
        self.sharpens = self.impact_sos is not None and (
            config.sharp_cutoff_hz > config.impact_cutoff_hz)
        self.impacts = config.impact_speed > 0.0 and not config.causal and (
            config.impact_cutoff_hz > config.cutoff_hz)
        self.quiets = config.quiet and not config.causal and (
            config.impact_cutoff_hz > config.cutoff_hz)

    def normalise(self, qpos: np.ndarray) -> np.ndarray:
        """Quaternions of ``qpos (n, nq)`` made unit, in place."""
        quats = qpos[:, self.columns]
        quats /= np.linalg.norm(quats, axis=2, keepdims=True)
        qpos[:, self.columns] = quats
        return qpos

    def segment(self, qpos: np.ndarray, *, margin: int = 0, impact: bool = False,
                sharp: bool = False) -> np.ndarray:
        """A whole segment ``(n, nq)`` filtered (zero-phase or causal, as configured).

        ``margin`` > 0 (zero-phase only) adds that many frames of the filtered extrapolation
        before and after: ``(n + 2 margin, nq)``, so that the edge frames get central
        differences like every other frame instead of inventing a stop there. ``impact``
        (zero-phase only) filters at `EstimatorConfig.impact_cutoff_hz` instead, and with
        ``sharp`` at `EstimatorConfig.sharp_cutoff_hz` (`sharpens` must hold).
        """
        if sharp and not (impact and self.sharpens):
            raise ValueError("`sharp` needs `impact` and a sharp cut-off above the impact one")
        sos = self.sharp_sos if sharp else self.impact_sos if impact else self.sos
        qpos = np.array(qpos, dtype=np.float64)
        qpos[:, self.columns] = continuous_signs(qpos[:, self.columns])
        if margin:
            if self.causal:
                raise ValueError("`margin` needs the zero-phase filter")
            if not 0 < margin <= self.pad:
                raise ValueError(f"`margin` must be in [0, {self.pad}], got {margin}")
            before = _extrapolate(qpos[: self.fit][::-1], self.pad)[::-1]
            after = _extrapolate(qpos[-self.fit :], self.pad)
            extended = np.concatenate([before, qpos, after])
            filtered = _filtfilt(sos, extended)
            return self.normalise(filtered[self.pad - margin : self.pad + len(qpos) + margin])
        if impact and self.causal:
            raise ValueError("`impact` needs the zero-phase filter")
        if sos is None or len(qpos) < 2:
            return self.normalise(qpos)
        if self.causal:
            state = self.steady[:, :, None] * qpos[0][None, None, :]
            filtered = signal.sosfilt(self.sos, qpos, axis=0, zi=state)[0]
            return self.normalise(filtered)
        return self.segment(qpos, margin=1, impact=impact, sharp=sharp)[1:-1]

    def start(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Causal filter: the first frame ``(nq,)`` of a segment and the filter state."""
        qpos = np.array(qpos, dtype=np.float64)
        state = None if self.sos is None else self.steady[:, :, None] * qpos[None, None, :]
        return self.normalise(qpos[None])[0], state

    def step(self, qpos: np.ndarray, raw_previous: np.ndarray, state: np.ndarray | None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Causal filter: the next frame; returns (filtered, sign-continuous raw, state)."""
        qpos = np.array(qpos, dtype=np.float64)
        previous = raw_previous[self.columns]
        qpos[self.columns] = continuous_signs(qpos[self.columns][None], previous)[0]
        raw = qpos.copy()
        if state is None or self.sos is None:
            return self.normalise(qpos[None])[0], raw, state
        filtered, state = signal.sosfilt(self.sos, qpos[None], axis=0, zi=state)
        return self.normalise(filtered)[0], raw, state


def foot_points(body: BodyModel, qpos: np.ndarray) -> np.ndarray:
    """``(n, 2, P, 3)`` skin positions (the points minus their surface offsets below them) of
    the foot contact points (heel, ball, ring, toe), left and right, of ``qpos (n, nq)``."""
    data = mujoco.MjData(body.model)
    feet = np.array([np.flatnonzero([c.name.startswith(side) and c.prior == 1.0
                                     for c in body.contacts]) for side in ("l_", "r_")])
    sites = body.contact_site[feet]
    points = np.empty((len(qpos), *sites.shape, 3))
    for t in range(len(qpos)):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(body.model, data)
        points[t] = data.site_xpos[sites]
    points[..., 2] -= body.contact_surface[feet]
    return points


def foot_speeds(points: np.ndarray, rate_hz: float) -> np.ndarray:
    """``(n - look, 2, P)`` m/s: each foot point's speed over the ``look`` frames of
    `IMPACT_LOOK_S` from each frame, of ``points (n, 2, P, 3)`` (`foot_points`)."""
    look = max(1, round(IMPACT_LOOK_S * rate_hz))
    return np.asarray(np.linalg.norm(points[look:] - points[:-look], axis=3) * (rate_hz / look))


def impact_events(body: BodyModel, qpos: np.ndarray, rate_hz: float, config: EstimatorConfig,
                  *, points: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The touch-downs and take-offs of ``qpos (n, nq)`` (filtered at the impact cut-off;
    ``points``, if given, its `foot_points`):
    ``(landings, take_offs)``, each ``(E, 2)`` int64, the first and last frame of each run of
    consecutive frames that qualify (at high rates several do).

    A touch-down is a landing from flight: a foot's lowest point comes down faster than
    `EstimatorConfig.impact_speed` over the `IMPACT_LOOK_S` before the frame and stops (above
    ``-impact_speed / 2``) over those after it, and over the `FLIGHT_S` before that arrival
    no foot was planted (every point of both feet moving faster than
    `ContactRule.still_speed`). A take-off is its mirror (`EstimatorConfig.take_offs`): a
    foot's lowest point not rising (below ``impact_speed / 4``) before the frame, leaving
    upwards faster than ``impact_speed / 2`` after it (a body that leaves the floor at
    ``v`` flies ``2 v / g``: half the landing's speed already gives a `FLIGHT_S` flight),
    and no foot planted over the `FLIGHT_S` after that departure. Walking and standing
    always have a planted foot, so their heel strikes and toe-offs are neither.
    """
    none = np.zeros((0, 2), dtype=np.int64)
    frames = len(qpos)
    look = max(1, round(IMPACT_LOOK_S * rate_hz))
    flight = max(1, round(FLIGHT_S * rate_hz))
    if frames < 2 * look + flight + 1:
        return none, none
    points = foot_points(body, qpos) if points is None else points
    heights = points[..., 2].min(axis=2)                                # (n, 2)
    speed = (heights[look:] - heights[:-look]) * (rate_hz / look)       # (n - look, 2)
    before, after = speed[: frames - 2 * look], speed[look:]            # frames look..n-look
    fast = config.impact_speed
    touch = np.zeros(frames, dtype=bool)
    touch[look : frames - look] = ((before < -fast) & (after > -0.5 * fast)).any(axis=1)
    leave = np.zeros(frames, dtype=bool)
    if config.take_offs:
        rise = 0.5 * fast
        leave[look : frames - look] = ((before < 0.5 * rise) & (after > rise)).any(axis=1)
    planted = (foot_speeds(points, rate_hz) < config.contact.still_speed).any(axis=(1, 2))
    # planted[k]: some point still over frames k..k+look; idle[k]: none planted in the
    # windows starting in [k, k + flight]. Flight before frame t's arrival (which starts at
    # t - look) is idle[t - 2 look - flight]; after its departure (ending at t + look),
    # idle[t + look]
    idle = np.convolve(planted.astype(np.float64), np.ones(flight + 1), mode="valid") == 0
    airborne = np.zeros(frames, dtype=bool)
    airborne[2 * look + flight :] = idle[: frames - 2 * look - flight]
    departs = np.zeros(frames, dtype=bool)
    departs[: len(idle) - look] = idle[look:]
    return runs(touch & airborne), runs(leave & departs)


def runs(flags: np.ndarray) -> np.ndarray:
    """``(R, 2)`` int64 first and last index of each run of ``True`` in ``flags (n,)``."""
    inside = np.concatenate([[False], flags, [False]])
    edges = np.flatnonzero(inside[1:] != inside[:-1])
    return np.stack([edges[0::2], edges[1::2] - 1], axis=1).astype(np.int64)


@dataclass(frozen=True)
class ImpactWindows:
    """The impact windows of a segment (`impact_windows`), each over its own span of frames:
    window ``w`` weighs frames ``start[w] .. start[w] + L - 1`` by ``weights[w]`` (0 outside
    it), so memory grows with the windows, not with windows times the segment's length."""

    frames: int             # frames of the segment
    start: np.ndarray       # (W,) int64, first frame of each window's span (may be < 0)
    weights: np.ndarray     # (W, L) in [0, 1], each window's weight over its span
    core: np.ndarray        # (W,) int64, -1 for a core, else the index of the extension's core

    def __len__(self) -> int:
        return len(self.start)

    def inside(self, w: int) -> np.ndarray:
        """Frames (int64, ascending, within the segment) where window ``w`` weighs > 0."""
        frames = int(self.start[w]) + np.flatnonzero(self.weights[w] > 0.0)
        return np.asarray(frames[(frames >= 0) & (frames < self.frames)])

    def keep(self, chosen: np.ndarray) -> np.ndarray:
        """``(frames,)`` weight of the impact-filtered signal: the largest of the ``chosen
        (W,) bool`` windows' weights at each frame."""
        keep = np.zeros(self.frames)
        span = self.weights.shape[1]
        for w in np.flatnonzero(chosen):
            first = int(self.start[w])
            begin, end = max(first, 0), min(first + span, self.frames)
            if begin < end:
                np.maximum(keep[begin:end], self.weights[w, begin - first:end - first],
                           out=keep[begin:end])
        return keep

    def trimmed(self, margin: int) -> ImpactWindows:
        """The windows of the segment less ``margin`` frames at each end."""
        return ImpactWindows(self.frames - 2 * margin, self.start - margin, self.weights,
                             self.core)


def impact_windows(body: BodyModel, qpos: np.ndarray, rate_hz: float,
                   config: EstimatorConfig, *, points: np.ndarray | None = None
                   ) -> ImpactWindows:
    """The windows of the impact-filtered signal around the impacts of ``qpos (n, nq)``
    (`impact_events`; ``points``, if given, its `foot_points`).

    Each impact has a *core* window (``core`` -1): weight 1 from `IMPACT_LEAD_S` before a
    touch-down to `IMPACT_CORE_S` after it, or from `IMPACT_CORE_S` before a take-off to
    `IMPACT_LEAD_S` after it, and a raised cosine over `IMPACT_RAMP_S` down to 0 outside.
    A landing's core has an *extension* (``core`` the index of its core) that carries it
    on over the support to `IMPACT_TAIL_S` after the touch-down: the foot's bounce and
    rocking after the impact.
    """
    landings, take_offs = impact_events(body, qpos, rate_hz, config, points=points)
    begin = np.concatenate([landings[:, 0] / rate_hz - IMPACT_LEAD_S,
                            take_offs[:, 0] / rate_hz - IMPACT_CORE_S])
    end = np.concatenate([landings[:, 1] / rate_hz + IMPACT_CORE_S,
                          take_offs[:, 1] / rate_hz + IMPACT_LEAD_S])
    core = np.full(len(begin), -1, dtype=np.int64)
    if IMPACT_TAIL_S > IMPACT_CORE_S:
        begin = np.concatenate([begin, landings[:, 1] / rate_hz + IMPACT_CORE_S])
        end = np.concatenate([end, landings[:, 1] / rate_hz + IMPACT_TAIL_S])
        core = np.concatenate([core, np.arange(len(landings))])
    return _windows(len(qpos), begin, end, core, rate_hz)


def _windows(frames: int, begin: np.ndarray, end: np.ndarray, core: np.ndarray,
             rate_hz: float) -> ImpactWindows:
    """Windows of weight 1 from ``begin`` to ``end (W,)`` (seconds) and a raised cosine over
    `IMPACT_RAMP_S` down to 0 outside, over a segment of ``frames``."""
    first = np.floor((begin - IMPACT_RAMP_S) * rate_hz).astype(np.int64)
    span = int(np.ceil((end - begin).max(initial=0.0) * rate_hz + 2 * IMPACT_RAMP_S * rate_hz)) + 2
    times = (first[:, None] + np.arange(span)[None, :]) / rate_hz           # (W, L)
    gap = np.maximum(np.maximum(begin[:, None] - times, times - end[:, None]), 0.0)
    ramp = np.clip(gap / IMPACT_RAMP_S, 0.0, 1.0)
    return ImpactWindows(frames, first, np.asarray(0.5 * (1.0 + np.cos(np.pi * ramp))), core)


QUIET_MARGIN_S = 0.25
"""Seconds from the nearest change of support (a foot set down or lifted, still or moving:
a heel strike, a toe-off) within which a frame is not quiet support."""

NOISE_BAND_HZ = 30.0
"""Lower edge, Hz, of the band in which a segment's marker noise is measured (no human
motion there: the root's power above it is noise)."""

QUIET_NOISE_BW = 0.01
"""Standard deviation, body weights, of the vertical force that the root's marker noise may
add at a cut-off for quiet support to take it (`quiet_support_allowed`)."""

NOISE_BLOCK_S = 0.25
"""Seconds per block over which the high band's RMS is taken (`high_band_noise`)."""


def high_band_noise(root: np.ndarray, rate_hz: float) -> float | None:
    """RMS, m, of the root positions ``(n, 3)`` above `NOISE_BAND_HZ` (4th-order Butterworth
    high-pass, zero-phase, a tenth of a second at each end left out): the median over
    `NOISE_BLOCK_S` blocks of each block's RMS, mean over the axes, so that an impact's own
    high band (a landing's few blocks) does not count as noise. None if the rate has no
    such band or the segment is under half a second."""
    edge = round(0.1 * rate_hz)
    block = round(NOISE_BLOCK_S * rate_hz)
    if rate_hz < 2.6 * NOISE_BAND_HZ or len(root) < 5 * edge:
        return None
    sos = signal.butter(4, NOISE_BAND_HZ, btype="high", fs=rate_hz, output="sos")
    high = signal.sosfiltfilt(sos, root, axis=0)[edge:-edge]
    blocks = high[: len(high) // block * block].reshape(-1, block, 3) if len(high) >= block \
        else high[None]
    return float(np.median(np.sqrt(np.mean(blocks**2, axis=1)).mean(axis=1)))


def quiet_support_allowed(root: np.ndarray, rate_hz: float, cutoff_hz: float) -> bool:
    """Whether the root positions' ``(n, 3)`` marker noise allows ``cutoff_hz`` in quiet
    support: taken as white at the level measured above `NOISE_BAND_HZ`, noise of RMS ``σ``
    over a band ``B`` Hz wide gives an acceleration of RMS ``σ (2π)² √(f⁵ / 5B)`` below
    ``f``, which must stay under `QUIET_NOISE_BW` g. (At 120 Hz that is 0.017 mm at 20 Hz
    and 0.0042 at 35 Hz: the simulations carry 0.00003-0.01 (the hop 0.024), ACCAD's 120 Hz
    clips 0.0014-0.0077, HDM05's 0.0067-0.15, CMU's 0.067-0.34; at 480 Hz and 20 Hz it is
    0.045 mm, and MHAD's carry 0.046-0.35.)"""
    return _noise_allows(high_band_noise(root, rate_hz), rate_hz, cutoff_hz)


def _noise_allows(noise: float | None, rate_hz: float, cutoff_hz: float) -> bool:
    """`quiet_support_allowed` of a measured `high_band_noise`."""
    if noise is None:
        return False
    band = 0.5 * rate_hz - NOISE_BAND_HZ
    acceleration = noise * (2.0 * math.pi) ** 2 * math.sqrt(cutoff_hz**5 / (5.0 * band))
    return acceleration <= QUIET_NOISE_BW * GRAVITY


def quiet_windows(body: BodyModel, qpos: np.ndarray, rate_hz: float, config: EstimatorConfig,
                  busy: np.ndarray, *, points: np.ndarray | None = None) -> ImpactWindows:
    """Windows of quiet support in ``qpos (n, nq)`` (filtered at the impact cut-off;
    ``points``, if given, its `foot_points`): runs of
    frames of single support, one foot supporting (some point still, under
    `ContactRule.still_speed`, and its lowest point less than `ContactRule.fade_height`
    above the other foot's) and the other not, with no change of either foot's support
    within `QUIET_MARGIN_S` and no frame of ``busy (n,) bool`` (the impacts' windows). Each
    window has weight 1 over its run less `IMPACT_RAMP_S` at each end, where a raised
    cosine takes it to 0. One-leg balance is quiet throughout; a walk, whose feet change
    every 0.1-0.5 s, is not between strides. Double support (a squat, standing) is not:
    two planted feet explain almost any vertical force, so the ground's verdict
    (`explained_quiet`) cannot judge the sharper band there: HDM05's fast squats took up to
    0.42 BW and 0.64 N·m/kg more peak from it, ACCAD's crouch 0.94 N·m/kg."""
    frames = len(qpos)
    look = max(1, round(IMPACT_LOOK_S * rate_hz))
    margin = round(QUIET_MARGIN_S * rate_hz)
    if frames < 2 * margin + look + 1:
        return _windows(frames, np.zeros(0), np.zeros(0), np.zeros(0, dtype=np.int64), rate_hz)
    points = foot_points(body, qpos) if points is None else points
    moving = foot_speeds(points, rate_hz)
    still = np.zeros((frames, 2), dtype=bool)
    still[look // 2 : look // 2 + len(moving)] = (moving < config.contact.still_speed).any(axis=2)
    still[: look // 2] = still[look // 2]
    still[look // 2 + len(moving) :] = still[look // 2 + len(moving) - 1]
    lowest = points[..., 2].min(axis=2)                                 # (n, 2)
    lifted = lowest - lowest.min(axis=1, keepdims=True) >= config.contact.fade_height
    support = still & ~lifted
    change = np.zeros(frames)
    change[1:] = (support[1:] != support[:-1]).any(axis=1)
    near = np.convolve(change, np.ones(2 * margin + 1), mode="same") > 0
    spans = runs((support.sum(axis=1) == 1) & ~near & ~busy)
    # the ramps inside the run: no weight on a busy or changing frame
    begin, end = spans[:, 0] / rate_hz + IMPACT_RAMP_S, spans[:, 1] / rate_hz - IMPACT_RAMP_S
    kept = end > begin
    return _windows(frames, begin[kept], end[kept], np.full(int(kept.sum()), -1, dtype=np.int64),
                    rate_hz)


def segment_kinematics(
    smoother: Smoother, qpos: np.ndarray, *,
    explained: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
    explained_sharp: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
    residual: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Filtered ``qpos``, velocities and accelerations of one segment ``(n, nq)``.

    Zero-phase: central differences at every frame, the edges included (the filter's
    extrapolation supplies their neighbours), and around touch-downs and take-offs
    (`impact_windows`) the three blended towards those of the signal filtered at the impact
    cut-off, so that impacts keep their peaks and are not smeared into the flight beside
    them. Blending the derivatives, not the positions, adds no acceleration of its own.
    ``explained(qpos, qvel, qacc) -> (m,) bool``, when given, says which frames' motion the
    ground can explain: a window keeps its sharpened kinematics only if every frame of it is
    explained (`explained_impacts`), and otherwise the normal filter (a clean landing is
    sharpened; one whose sharpening brings out marker noise, e.g. the 480 Hz MHAD jumps, is
    not); a window kept, but for those within `SHARP_EDGE_S` of an end (and a landing's core
    whose extension is), is then blended on towards the signal filtered at the sharp
    cut-off, which it keeps where ``explained_sharp`` (by default ``explained``), a stricter
    verdict, holds at every frame of it. Then quiet support (`quiet_windows`), in a segment
    whose noise allows it (`quiet_support_allowed`), is blended towards the impact cut-off,
    and on towards the sharp one where the noise allows that too, each where
    ``residual(qpos, qvel, qacc) -> (m,)`` (body weights), when given, says the ground
    explains it as well as the band below (`explained_quiet`). Causal: the live node's
    one-sided edges (`differences`).
    """
    model, rate_hz = smoother.body.model, smoother.rate_hz
    if smoother.causal:
        filtered = smoother.segment(qpos)
        return (filtered, *differences(model, filtered, rate_hz))
    extended = smoother.segment(qpos, margin=1)
    qvel, qacc = differences(model, extended, rate_hz)
    out = [extended[1:-1], qvel[1:-1], qacc[1:-1]]
    if not (smoother.impacts or smoother.quiets):
        return out[0], out[1], out[2]
    at_impact = smoother.segment(qpos, margin=1, impact=True)
    points = foot_points(smoother.body, at_impact)          # for impacts and quiet support
    blended = out
    busy = np.zeros(len(qpos), dtype=bool)
    if smoother.impacts:
        blended, busy = _impacts(smoother, qpos, out, at_impact, points, explained,
                                 explained_sharp)
    if smoother.quiets:
        blended = _quiet(smoother, qpos, blended, at_impact, points, busy, residual)
    return blended[0], blended[1], blended[2]


def _quiet(
    smoother: Smoother, qpos: np.ndarray, base: list[np.ndarray], at_impact: np.ndarray,
    points: np.ndarray, busy: np.ndarray,
    residual: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None,
) -> list[np.ndarray]:
    """``base``'s ``[qpos, qvel, qacc]`` blended over the quiet support windows
    (`segment_kinematics`): towards the impact cut-off where the segment's noise allows it
    and the ground answers it (`explained_quiet`), then, in the windows kept, on towards the
    sharp cut-off where the noise allows that too and the ground answers it. Unlike an
    impact's, a quiet window takes the sharp band up to the segment's ends: no impact lies
    there to be cut, and the verdict judges the edge frames like every other."""
    body, rate_hz, config = smoother.body, smoother.rate_hz, smoother.config
    noise = high_band_noise(qpos[:, :3], rate_hz)
    if not _noise_allows(noise, rate_hz, config.impact_cutoff_hz):
        return base
    windows = quiet_windows(body, at_impact[1:-1], rate_hz, config, busy, points=points[1:-1])
    blended, kept = _quiet_level(smoother, windows, base, at_impact, residual,
                                 np.ones(len(windows), dtype=bool))
    if not (kept.any() and smoother.sharpens
            and _noise_allows(noise, rate_hz, config.sharp_cutoff_hz)):
        return blended
    sharp = smoother.segment(qpos, margin=1, impact=True, sharp=True)
    return _quiet_level(smoother, windows, blended, sharp, residual, kept)[0]


def _quiet_level(
    smoother: Smoother, windows: ImpactWindows, base: list[np.ndarray], extended: np.ndarray,
    residual: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None,
    among: np.ndarray,
) -> tuple[list[np.ndarray], np.ndarray]:
    """``base`` blended over those of ``among (W,) bool`` of the quiet ``windows`` towards
    ``extended`` (filtered otherwise, a frame of margin at each end) that the ground answers
    (`explained_quiet`, every one without ``residual``), and ``(W,) bool`` which."""
    blend = _blending(smoother, windows, base, extended)
    chosen = among.copy()
    if residual is not None and chosen.any():
        chosen = explained_quiet(windows, base, blend(chosen), residual, among=chosen)
    return blend(chosen), chosen


QUIET_RESIDUAL_BW = 0.02
"""Body weights by which a sharper band may raise a frame's residual root force over the band
below for its quiet support window to keep it (`explained_quiet`)."""


def explained_quiet(windows: ImpactWindows, base: list[np.ndarray], blended: list[np.ndarray],
                    residual: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray], *,
                    among: np.ndarray | None = None) -> np.ndarray:
    """``(W,)`` bool: the quiet support windows (`quiet_windows`) that keep a sharper band:
    those where at no frame the ground explains the sharper kinematics (``blended`` over the
    windows tried) worse than those of the band below (``base``) by over `QUIET_RESIDUAL_BW`.
    Quiet support has no impact that the sharper band would be the ground's answer to, so a
    band the ground does not answer is the recording's, not the body's (HDM05's single-frame
    spikes and 12 Hz wobbles: a kick's 1.2 BW stance jumping to 2.1 for one frame).
    ``residual(qpos, qvel, qacc) -> (m,)`` is the residual root force in body weights; only
    the windows of ``among (W,) bool``, if given, are judged (the others are not kept). The
    windows do not overlap, so each is judged alone."""
    tried = np.ones(len(windows), dtype=bool) if among is None else among
    inside = [windows.inside(w) if tried[w] else np.zeros(0, dtype=np.int64)
              for w in range(len(windows))]
    frames = np.unique(np.concatenate(inside or [np.zeros(0, dtype=np.int64)]))
    if not frames.size:
        return np.zeros(len(windows), dtype=bool)
    raised = np.zeros(windows.frames)
    raised[frames] = (residual(*(values[frames] for values in blended))
                      - residual(*(values[frames] for values in base)))
    return np.array([frames_w.size > 0 and bool((raised[frames_w] <= QUIET_RESIDUAL_BW).all())
                     for frames_w in inside], dtype=bool)


def _impacts(
    smoother: Smoother, qpos: np.ndarray, out: list[np.ndarray], at_impact: np.ndarray,
    points: np.ndarray,
    explained: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None,
    explained_sharp: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None,
) -> tuple[list[np.ndarray], np.ndarray]:
    """``out``'s ``[qpos, qvel, qacc]`` blended over the impact windows (`segment_kinematics`;
    ``points`` the `foot_points` of ``at_impact``), and ``(n,) bool`` the frames any impact
    window weighs, kept or not."""
    rate_hz = smoother.rate_hz
    windows = impact_windows(smoother.body, at_impact, rate_hz, smoother.config,
                             points=points).trimmed(1)
    inside = [windows.inside(w) for w in range(len(windows))]
    busy = windows.keep(np.ones(len(windows), dtype=bool)) > 0.0
    if not any(frames.size for frames in inside):
        return out, busy
    blend = _blending(smoother, windows, out, at_impact)
    accepted = (np.ones(len(windows), dtype=bool) if explained is None else
                explained_impacts(windows, blend, explained))
    blended = blend(accepted)
    edge = round(SHARP_EDGE_S * rate_hz)
    inner = np.array([frames.size > 0 and frames[0] >= edge and frames[-1] < len(qpos) - edge
                      for frames in inside], dtype=bool)
    # a landing takes the sharp band whole or not at all: its core not without its extension
    extension = windows.core >= 0
    inner[windows.core[extension][~inner[extension]]] = False
    if explained is not None and smoother.sharpens and (accepted & inner).any():
        sharper = _blending(smoother, windows, blended,
                            smoother.segment(qpos, margin=1, impact=True, sharp=True))
        blended = sharper(explained_impacts(windows, sharper, explained_sharp or explained,
                                            among=accepted & inner))
    return blended, busy


def _blending(smoother: Smoother, windows: ImpactWindows, base: list[np.ndarray],
              extended: np.ndarray) -> Callable[[np.ndarray], list[np.ndarray]]:
    """``blend(chosen (W,) bool)``: ``base``'s ``[qpos, qvel, qacc]`` of a segment blended over
    the chosen windows towards those of ``extended`` (the segment filtered otherwise, with a
    frame of margin at each end)."""
    velocity, acceleration = differences(smoother.body.model, extended, smoother.rate_hz)
    targets = (extended[1:-1], velocity[1:-1], acceleration[1:-1])

    def blend(chosen: np.ndarray) -> list[np.ndarray]:
        keep = windows.keep(chosen)
        blended = [values + keep[:, None] * (target - values)
                   for values, target in zip(base, targets, strict=True)]
        blended[0] = smoother.normalise(blended[0])
        return blended

    return blend


def explained_impacts(
    windows: ImpactWindows, blend: Callable[[np.ndarray], list[np.ndarray]],
    explained: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray], *,
    among: np.ndarray | None = None,
) -> np.ndarray:
    """``(W,)`` bool: the impact windows that keep their sharpened kinematics.

    ``windows`` are the segment's (`impact_windows`), ``blend(chosen (W,) bool)`` the
    segment's ``[qpos, qvel, qacc]`` blended over the chosen windows, and ``explained`` the
    ground's verdict per frame (`segment_kinematics`). Every window (of ``among (W,) bool``,
    if given) starts accepted; each one with a frame unexplained falls back (to the normal
    filter, or the level below: an extension with its core), and the rest are checked again
    without them, until every accepted window is explained. Judged per window, not per
    overlapping run of windows, so one noisy landing of a series does not cost the others
    theirs, and a landing whose aftermath the ground does not explain keeps its core. The
    verdict is per frame and depends on that frame's blend alone, so after the first round
    only the frames of the windows that fell, where the blend changed, are judged again.
    """
    inside = [windows.inside(w) for w in range(len(windows))]
    accepted = np.array([frames.size > 0 for frames in inside], dtype=bool)
    if among is not None:
        accepted &= among

    def frames_of(chosen: np.ndarray) -> np.ndarray:
        return np.unique(np.concatenate([inside[w] for w in np.flatnonzero(chosen)]
                                        or [np.zeros(0, dtype=np.int64)]))

    fine = np.ones(windows.frames, dtype=bool)
    judged = frames_of(accepted)
    while judged.size:
        blended = blend(accepted)
        fine[judged] = explained(*(values[judged] for values in blended))
        failed = np.array([accepted[w] and not fine[inside[w]].all()
                           for w in range(len(windows))], dtype=bool)
        failed |= accepted & (windows.core >= 0) & failed[np.maximum(windows.core, 0)]
        if not failed.any():
            break
        accepted &= ~failed
        judged = np.intersect1d(frames_of(failed), frames_of(accepted))
    return accepted


def differences(model: mujoco.MjModel, qpos: np.ndarray, rate_hz: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """Velocities and accelerations ``(n, nv)`` of one filtered segment ``(n, nq)``."""
    frames = len(qpos)
    steps = np.zeros((max(frames - 1, 0), model.nv))
    dt = 1.0 / rate_hz
    for i in range(frames - 1):
        mujoco.mj_differentiatePos(model, steps[i], dt, qpos[i], qpos[i + 1])
    return central(steps, frames, rate_hz)


def central(steps: np.ndarray, frames: int, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Velocities and accelerations from the ``frames - 1`` one-step velocities ``steps``."""
    nv = steps.shape[1]
    qvel = np.zeros((frames, nv))
    qacc = np.zeros((frames, nv))
    if frames >= 2:
        qvel[0] = steps[0]
        qvel[-1] = steps[-1]
    if frames >= 3:
        qvel[1:-1] = 0.5 * (steps[:-1] + steps[1:])
        qacc[1:-1] = (steps[1:] - steps[:-1]) * rate_hz
    return qvel, qacc


@dataclass(frozen=True, slots=True, kw_only=True)
class FrameDynamics:
    """Inverse dynamics of ``T`` frames (world frame, SI units, not divided by mass)."""

    qfrc: np.ndarray            # (T, nv) qfrc_inverse
    root_position: np.ndarray   # (T, 3) root body origin, m
    root_rotation: np.ndarray   # (T, 3, 3) root body orientation
    ball_rotation: np.ndarray   # (T, K, 3, 3) ball joint frames (child bodies)
    semantic_position: np.ndarray  # (T, 10, 3) semantic joints, m
    com: np.ndarray             # (T, 3) whole-body centre of mass, m
    points: np.ndarray          # (T, C, 3) contact points, m
    point_velocity: np.ndarray  # (T, C, 3) m/s
    weights: np.ndarray         # (T, C) contact weights in [0, 1]
    forces: np.ndarray          # (T, C, 3) ground reaction force at each point, N
    residual: np.ndarray        # (T, 6) root force (N, world) and moment (N·m, world, about
                                # the root origin) the contacts do not explain
    torques: np.ndarray         # (T, K, 3) ball joint torques, N·m, joint frames


def leg_length(body: BodyModel) -> float:
    """Mean hip-to-knee plus knee-to-ankle length of the body's two legs, m."""
    data = mujoco.MjData(body.model)
    mujoco.mj_kinematics(body.model, data)
    names = body.skeleton.joint_names
    anatomy = body.anatomy

    def at(joint: int) -> np.ndarray:
        return np.asarray(data.xpos[body.model.body(names[joint]).id])

    return float(np.mean([
        np.linalg.norm(at(anatomy.knee[side]) - at(anatomy.hip[side]))
        + np.linalg.norm(at(anatomy.ankle[side]) - at(anatomy.knee[side])) for side in (0, 1)
    ]))


class InverseDynamics:
    """`mj_inverse` plus ground contact for a body, frame by frame (module docstring, 4)."""

    def __init__(self, body: BodyModel, config: EstimatorConfig, *, rate_hz: float) -> None:
        self.body = body
        self.config = config
        self.half_step = 0.5 / rate_hz
        self.model = body.model
        self.data = mujoco.MjData(body.model)
        self.weight = body.mass_kg * GRAVITY
        self.in_subtree = body.contact_in_subtree.astype(np.float64)
        self.ball_columns = body.ball_dof[:, None] + np.arange(3)
        self.leaders = np.unique(body.contact_leader)
        self.follow = np.searchsorted(self.leaders, body.contact_leader)
        self.below = body.contact_below[np.ix_(self.leaders, self.leaders)]
        self.seat_height = np.array([config.contact.seat_fraction * leg_length(body)
                                     if c.name == "pelvis" else 0.0 for c in body.contacts])
        self.foot = np.array([("l_", "r_").index(c.name[:2]) if c.prior == 1.0 else -1
                              for c in body.contacts], dtype=np.int64)
        self.palm = np.array([c.name in ("l_palm", "r_palm") for c in body.contacts])
        led = body.contact_leader != np.arange(len(body.contacts))
        # a point whose weight others share (the ball, its ring around it) carries no force
        # of its own: the ring represents any force at its centre
        self.loaded = ~np.isin(np.arange(len(body.contacts)), body.contact_leader[led])
        # how many loaded points share each point's weight: a ring fades as one point
        self.shared = np.maximum(np.bincount(body.contact_leader[self.loaded],
                                             minlength=len(body.contacts)), 1
                                 )[body.contact_leader].astype(np.float64)

    def _seat_without_shear(self, columns: np.ndarray, points: np.ndarray,
                            root_position: np.ndarray, root_rotation: np.ndarray,
                            yaw: np.ndarray, seated: np.ndarray, seats: np.ndarray) -> None:
        """Give a point held by the seat rule alone (``seated (T, U)``: its weight beyond
        the floor's; ``seats (U,)``: the seat candidates among the used points) the
        friction pyramid of `ContactRule.seat_friction` in ``columns (T, 6, U * EDGES)``,
        in place: a seat carries the body's weight, and a shear couple between the seat and
        the feet, which no motion shows, would balance the moment in its place."""
        for k in np.flatnonzero(seats & seated.any(axis=0)):
            block = slice(k * EDGES, (k + 1) * EDGES)
            flat = wrench_columns(points[:, k:k + 1], root_position, root_rotation,
                                  friction_edges(self.config.contact.seat_friction, yaw))
            columns[:, :, block] = np.where(seated[:, k, None, None], flat, columns[:, :, block])

    def priors(self, loading: np.ndarray, on_floor: np.ndarray) -> np.ndarray:
        """``(T, C)`` prior of every point per frame, from the contact weights ``(T, C)``
        of the points that carry load and of every point without the seat rule.

        On hands and feet alone (a palm planted on the floor, its contact weight: still, as
        low as the still points near it; a foot planted; no other point on the floor) a palm
        is a support like the feet, not a last resort: the motion's moment fixes the hands'
        share only up to where each foot's centre of pressure lies, and a palm priced above
        the feet loses that share to the toes. Lying or kneeling, the trunk, knees or elbows
        are on the floor too and the palm keeps the other points' prior (with the feet's, a
        body lying flat put half its weight on the palms). A seat does not count: a crouch
        on hands and feet holds the pelvis as still and low as a seat. The palm's prior goes
        from the other points' to the feet's geometrically with the smallest of its weight,
        the planted foot's and one minus the other points' on the floor, so it changes
        smoothly as any of them lands or lifts.
        """
        prior = np.broadcast_to(self.body.contact_prior, loading.shape).copy()
        if self.config.planted_hands and self.palm.any():
            others = (self.foot < 0) & ~self.palm
            planted = np.minimum(loading[:, self.palm], np.minimum(
                loading[:, self.foot >= 0].max(axis=1, initial=0.0),
                1.0 - on_floor[:, others].max(axis=1, initial=0.0))[:, None])
            foot = float(self.body.contact_prior[self.foot >= 0].min(initial=1.0))
            prior[:, self.palm] = (prior[:, self.palm] ** (1.0 - planted)
                                   * foot ** planted)
        return prior

    def run(self, qpos: np.ndarray, qvel: np.ndarray, qacc: np.ndarray, *,
            times_s: np.ndarray | None = None, timer: Stopwatch | None = None
            ) -> FrameDynamics:
        """Inverse dynamics of ``T`` frames: ``qpos (T, nq)``, ``qvel``/``qacc (T, nv)``.

        ``times_s (T,)``, for consecutive frames of one clip, splits the feet's load over
        each handover by the smooth transition ratio (`contact.transition_shares`, if
        `EstimatorConfig.transition`); without it every frame stands alone (the live node).
        """
        model, data, body = self.model, self.data, self.body
        frames = len(qpos)
        qfrc = np.empty((frames, model.nv))
        xpos = np.empty((frames, model.nbody, 3))
        xmat = np.empty((frames, model.nbody, 9))
        sites = np.empty((frames, model.nsite, 3))
        cvel = np.empty((frames, model.nbody, 6))
        cacc = np.empty((frames, model.nbody, 6))
        com = np.empty((frames, 3))
        for t in range(frames):
            data.qpos[:] = qpos[t]
            data.qvel[:] = qvel[t]
            data.qacc[:] = qacc[t]
            mujoco.mj_inverse(model, data)
            qfrc[t] = data.qfrc_inverse
            xpos[t] = data.xpos
            xmat[t] = data.xmat
            sites[t] = data.site_xpos
            cvel[t] = data.cvel
            com[t] = data.subtree_com[1]
            data.qvel[:] = qacc[t]          # cvel is linear in qvel: this gives J q̈
            mujoco.mj_comVel(model, data)
            cacc[t] = data.cvel
        if timer is not None:
            timer.lap("mj_inverse")
        root_position = xpos[:, 1]
        root_rotation = xmat[:, 1].reshape(frames, 3, 3)
        points = sites[:, body.contact_site]
        arm = points - com[:, None, :]
        spin = cvel[:, body.contact_body]
        velocity = spin[:, :, 3:] + np.cross(spin[:, :, :3], arm)
        change = cacc[:, body.contact_body]
        change = self.half_step * (change[:, :, 3:] + np.cross(change[:, :, :3], arm))
        count = len(body.contacts)
        if self.config.ground and count:
            lead = self.leaders
            # still in either half step: a touch-down stops the point during the next half
            # frame, a lift-off starts it in the last; both frames are in contact. Coming
            # down is not leaving: only the upward part of the vertical velocity counts
            halves = velocity[:, lead, None, :] + change[:, lead, None, :] * np.array(
                [-1.0, 1.0])[None, None, :, None]
            halves[..., 2] = np.maximum(halves[..., 2], 0.0)
            speeds = np.linalg.norm(halves, axis=3).min(axis=2)
            rule = (points[:, lead, 2] - body.contact_surface[lead], speeds,
                    points[:, lead, :2], com[:, 2], self.config.contact)
            weights = contact_weights(*rule, seat_height=self.seat_height[lead],
                                      below=self.below)[:, self.follow]
            on_floor = contact_weights(*rule, below=self.below)[:, self.follow]
        else:
            weights = on_floor = np.zeros((frames, count))
        loading = weights * self.loaded
        # only points in contact in some frame take part (the others' unknowns are left out
        # anyway), so the work follows the contacts, not the body's candidate points
        used = np.flatnonzero((loading > 0.0).any(axis=0))
        yaw = heading_yaw(root_rotation, body.heading_axes)
        edges_of = friction_edges(self.config.contact.friction, yaw)
        columns = wrench_columns(points[:, used], root_position, root_rotation, edges_of)
        self._seat_without_shear(columns, points[:, used], root_position, root_rotation, yaw,
                                 (weights > on_floor)[:, used], self.seat_height[used] > 0.0)
        with np.errstate(divide="ignore"):
            rho = np.where(
                loading[:, used] > 0.0,
                self.priors(loading, on_floor)[:, used]
                * self.config.contact.rho(loading[:, used], self.shared[used]),
                np.inf,
            )
        if timer is not None:
            timer.lap("contact_rule")
        target = qfrc[:, :6] / self.weight
        problem = columns
        if times_s is not None and self.config.transition and len(used):
            feet = np.stack([(loading[:, self.foot == side] > 0.0).any(axis=1)
                             for side in (0, 1)], axis=1)
            trailing, share = transition_shares(feet, times_s)
            if (trailing >= 0).any():
                problem = np.concatenate(
                    [columns, transition_rows(edges_of, self.foot[used], trailing, share)],
                    axis=1)
                target = np.concatenate([target, np.zeros((frames, 3))], axis=1)
        edges = solve_contacts(problem, target, np.repeat(rho, EDGES, axis=1))
        if timer is not None:
            timer.lap("contact_solve")
        forces = np.zeros((frames, count, 3))
        forces[:, used] = self.weight * (edges.reshape(frames, len(used), EDGES) @ edges_of)
        explained = self.weight * (columns @ edges[:, :, None])[:, :, 0]
        residual = qfrc[:, :6] - explained
        residual[:, 3:6] = (root_rotation @ residual[:, 3:6, None])[:, :, 0]
        ball_position = xpos[:, body.ball_body]
        ball_rotation = xmat[:, body.ball_body].reshape(frames, -1, 3, 3)
        mask = self.in_subtree[:, used]
        moments = mask @ np.cross(points[:, used], forces[:, used])
        totals = mask @ forces[:, used]
        world = moments - np.cross(ball_position, totals)
        local = (world[:, :, None, :] @ ball_rotation)[:, :, 0, :]
        torques = qfrc[:, self.ball_columns] - local
        if timer is not None:
            timer.lap("torques")
        return FrameDynamics(
            qfrc=qfrc,
            root_position=root_position,
            root_rotation=root_rotation,
            ball_rotation=ball_rotation,
            semantic_position=sites[:, body.semantic_site],
            com=com,
            points=points,
            point_velocity=velocity,
            weights=weights,
            forces=forces,
            residual=residual,
            torques=torques,
        )
