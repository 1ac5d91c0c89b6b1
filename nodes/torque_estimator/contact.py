"""Ground contact: which body points touch the ground, and the forces there.

Glossary: ``T`` frames, ``C`` contact points of the body model, ``E = 4`` edges of the
linearised friction cone, ``N = C * E`` unknowns per frame. Forces are solved in units of body
weight (``m g``); moments about the root origin in the root's frame (MuJoCo's free-joint
convention), in body weight times metres.

**Contact rule** (`contact_weights`), per frame and point, a weight in ``[0, 1]``:

- *still*: full weight below `ContactRule.still_speed`, none above `ContactRule.moving_speed`
  (point speed from the model's velocities);
- *low*: the point's skin (the point minus its surface offset) is at most
  `ContactRule.low_height` above the lowest still point within `ContactRule.near_radius`
  horizontally (the lowest supporting point nearby; on level ground, the floor), fading out
  by `ContactRule.fade_height`. Judging height against nearby *still* points, not a global
  floor, keeps a still foot on a step in contact (CMU subject 03's uneven terrain) and a
  swinging foot below it from stealing its support. The points further down a point's own
  limb count whether still or not (``below``): a knee is not on the ground while its own
  foot is half a metre lower, even in the frames where every foot point moves and the
  knee, still, would otherwise be its own lowest point (CMU BVH 10_01's kick, frames
  600-601, where the knee took the body's weight);
- *below the centre of mass*: a still hand held up in the air is not a support;
- *a seat*: a seat candidate (the pelvis) that is still counts as low, whatever lies near
  it, while its skin is at most ``seat_height`` above the lowest still point nearby (fading
  out over the next `ContactRule.fade_height` - `ContactRule.low_height`): a body at rest
  that low (`ContactRule.seat_fraction` of the leg length; standing puts the pelvis a leg
  length up) sits on something at the pelvis's height, a chair or a box, whose share the
  feet cannot explain. Where the seat rule alone holds it (not also the floor's), its
  pyramid is that of `ContactRule.seat_friction` (0: flat): a seat carries weight, not
  shear, so the moment is balanced by where the weight rests between the seat and the
  feet, not by a shear couple between them that no motion shows (like the feet's push on
  each other, below).

**Forces** (`solve_contacts`): the non-negative combination ``x`` of friction-pyramid edges
``n ± mu t`` (tangents along and across the body's heading, so the pyramid turns with the
body) at the weighted points that best explains the root wrench, by regularised
non-negative least squares::

    minimise |A x - b|^2 + sum_i rho_i x_i^2  subject to  x >= 0,
    rho_i = prior_i * (regularisation + shared_i * fade_regularisation * (1 / weight_i^2 - 1))

``rho`` keeps the split between simultaneous contacts well defined (least force), makes
points that are about to lift off or land take load smoothly, and the prior (`model`)
makes non-foot points carry load only when the feet cannot explain the motion (but for
planted palms beside planted feet, which the inverse dynamics prices like the feet).
Its two sizes have two jobs. At full weight it is small (`ContactRule.regularisation`,
1e-4), because it pulls each foot's centre of pressure towards the middle of its points,
and the moment it leaves unexplained is missing from the ankle torque (at 1e-3 the
centre of pressure moved by up to 1.9 mm: one-leg balance's torques were 10.5% off the
simulated truth, 9.2% at 1e-4, 7.2% with the heel's ring). As a point's weight falls it
grows as before (`ContactRule.fade_regularisation`, 1e-3 over ``w²``), so that a point
about to lift off still cannot carry what the others do not explain (a single small
`regularisation` let a heel at weight 0.03 take 3.1 body weights in CMU BVH 10_01's kick,
its knee torque 9.3 → 11.7 N·m/kg). ``shared_i`` is the
number of loaded points that share point i's weight (4 for a ring around a heel or a
ball, else 1), so that a ring fades as one point: priced one by one, the heel's ring gave
that kick's knee 11.2 N·m/kg.

**Two feet** (double support): the wrench fixes the total force and moment, not how they
divide between the feet. Offline, over a *handover* (`transition_shares`: a double
support of at most `TRANSITION_MAX_S` entered from one foot and left to the other, as in
gait) the estimator asks the trailing foot for a smooth share of the feet's force, falling
as a cubic of the phase from 1 to 0 (the smooth transition assumption of Ren et al. 2008
and Karatsidis et al. 2017), as three more rows of the least-squares problem
(`transition_rows`, weighted `SPLIT_WEIGHT` against the wrench's): the motion's moment
still places each foot's centre of pressure, and wins where it leaves no choice. In any
other double support (standing, a weight shift, a landing on both feet) and live (one
frame at a time: the phase's end is not known yet) the split is the least-force one under
the contact weights: a foot slowing to a stop gains load as its weight rises, one about to
lift off sheds it as its weight falls, and between two planted feet the split follows the
geometry of the moment. Forces the feet exert on each other (pushing apart) are invisible
in the motion either way; the least-force split puts none there.

The kernel (compiled with numba) solves the problem through its dual, which has only the 6
dimensions of the wrench (9 with the split rows): with the residual ``r = b - A x`` the
optimality conditions give ``x_i = max(0, a_iᵀ r) / rho_i``, and ``r`` minimises the
strictly convex, piecewise quadratic ``½|r|² + Σ_i max(0, a_iᵀ r)² / (2 rho_i) - bᵀr``;
Newton steps on that 6-vector (a 6 x 6 Cholesky each) with an exact line search reach the
exact minimiser once the set of loaded edges settles, in 2-3 steps on average on the data
whatever the number of contacts. `solve_contacts_reference` (scipy's NNLS on the stacked
system) is the slow reference the tests compare it with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy.optimize import nnls

EDGES = 4
"""Edges of the linearised friction cone (a pyramid)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class ContactRule:
    """Thresholds of the contact rule and the force solver (see the module docstring)."""

    still_speed: float = 0.25   # m/s, full weight at or below
    moving_speed: float = 0.6   # m/s, no weight at or above
    low_height: float = 0.04    # m, full weight at or below this height over the support
    fade_height: float = 0.08   # m, no weight at or above
    near_radius: float = 0.5    # m, horizontal radius of "nearby"
    friction: float = 0.8       # friction coefficient of the pyramid
    regularisation: float = 1e-4  # rho of a foot point at full weight, body-weight units
    fade_regularisation: float = 1e-3  # rho added as a point's weight w falls: (1/w² - 1)
    seat_fraction: float = 0.7  # a seat holds a still pelvis this many leg lengths up or lower
    seat_friction: float = 0.0  # friction coefficient of a seat: it carries weight, not shear

    def __post_init__(self) -> None:
        for name in ("still_speed", "low_height", "near_radius", "friction", "regularisation",
                     "fade_regularisation", "seat_fraction"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"`{name}` must be > 0, got {value}")
        if not self.moving_speed > self.still_speed:
            raise ValueError(
                f"`moving_speed` must be > `still_speed` ({self.still_speed}), "
                f"got {self.moving_speed}"
            )
        if not (math.isfinite(self.seat_friction) and self.seat_friction >= 0):
            raise ValueError(f"`seat_friction` must be >= 0, got {self.seat_friction}")
        if not self.fade_height > self.low_height:
            raise ValueError(
                f"`fade_height` must be > `low_height` ({self.low_height}), got {self.fade_height}"
            )

    def rho(self, weights: np.ndarray, shared: np.ndarray | float = 1.0) -> np.ndarray:
        """Regularisation of a point of prior 1 at contact weights ``(...)`` in (0, 1]:
        ``regularisation + shared * fade_regularisation * (1 / w² - 1)``, where ``shared``
        (broadcast against ``weights``) is how many loaded points share the weight (a ring
        around a heel or a ball: the ring fades as one point, module docstring)."""
        return np.asarray(self.regularisation + np.asarray(shared) * self.fade_regularisation
                          * (1.0 / np.square(weights) - 1.0))


TRANSITION_MAX_S = 0.5
"""Longest double support, s, taken as a handover from one foot to the other (gait's double
support lasts 0.1-0.3 s; a longer one is standing, whose split the moment decides)."""

SPLIT_WEIGHT = 1.0
"""Weight of the split rows against the wrench rows (both in body weights)."""


def transition_shares(loaded: np.ndarray, times_s: np.ndarray, *,
                      max_s: float = TRANSITION_MAX_S) -> tuple[np.ndarray, np.ndarray]:
    """The smooth transition ratio over each handover of the load between the feet.

    A handover is a double support (both feet loaded) entered from single support on one
    foot (the trailing foot) and left to single support on the other, lasting at most
    ``max_s`` from the last frame on the trailing foot to the first on the leading one. Over
    it the trailing foot's share of the feet's force falls as the cubic ``1 - 3u² + 2u³``
    of the phase ``u`` in [0, 1] (smooth at both ends; the smooth transition assumption of
    Ren et al. 2008 and Karatsidis et al. 2017).

    Parameters
    ----------
    loaded : (T, 2) array_like of bool
        The left and right foot carry load (some point has a contact weight) per frame.
    times_s : (T,) array_like
        Frame times, s, increasing.

    Returns
    -------
    trailing : (T,) ndarray of int64
        0 (left) or 1 (right) in a handover, -1 elsewhere.
    share : (T,) ndarray
        The trailing foot's share of the feet's force in a handover (NaN elsewhere).
    """
    loaded = np.asarray(loaded, dtype=bool)
    times_s = np.asarray(times_s, dtype=np.float64)
    frames = len(loaded)
    trailing = np.full(frames, -1, dtype=np.int64)
    share = np.full(frames, np.nan)
    both = np.asarray(loaded.all(axis=1))
    starts = np.flatnonzero(both & ~np.concatenate([[True], both[:-1]]))
    for a in starts:
        b = a
        while b < frames and both[b]:
            b += 1
        if a == 0 or b == frames:
            continue
        before, after = loaded[a - 1], loaded[b]
        if before.sum() != 1 or after.sum() != 1 or (before == after).all():
            continue
        span = times_s[b] - times_s[a - 1]
        if not 0.0 < span <= max_s:
            continue
        u = (times_s[a:b] - times_s[a - 1]) / span
        trailing[a:b] = int(np.flatnonzero(before)[0])
        share[a:b] = 1.0 - 3.0 * u**2 + 2.0 * u**3
    return trailing, share


def transition_rows(edges: np.ndarray, foot: np.ndarray, trailing: np.ndarray,
                    share: np.ndarray, *, weight: float = SPLIT_WEIGHT) -> np.ndarray:
    """Rows that ask the trailing foot for ``share`` of the feet's force (`solve_contacts`).

    ``weight * ((1 - share) F_trailing - share F_leading) = 0``, one row per world
    component of the force.

    Parameters
    ----------
    edges : (T, 4, 3) array_like
        Friction pyramid edges of each frame (`friction_edges`).
    foot : (P,) array_like of int
        Foot of each point of the problem: 0 left, 1 right, -1 not a foot.
    trailing, share : (T,) array_like
        From `transition_shares`.

    Returns
    -------
    (T, 3, P * 4) ndarray
        Zero in frames without a handover.
    """
    foot = np.asarray(foot, dtype=np.int64)
    trailing = np.asarray(trailing, dtype=np.int64)
    share = np.nan_to_num(np.asarray(share, dtype=np.float64))
    active = trailing >= 0
    on_trailing = (foot[None, :] == trailing[:, None]) & active[:, None]       # (T, P)
    on_leading = (foot[None, :] == 1 - trailing[:, None]) & active[:, None] & (foot >= 0)
    scale = weight * (on_trailing * (1.0 - share)[:, None] - on_leading * share[:, None])
    rows = scale[:, None, :, None] * np.asarray(edges).transpose(0, 2, 1)[:, :, None, :]
    return np.asarray(rows.reshape(len(trailing), 3, -1))


def friction_edges(friction: float, yaw: np.ndarray | None = None) -> np.ndarray:
    """Edges ``n ± mu t`` of the friction pyramid, ``n = +Z``: ``(4, 3)``, or ``(T, 4, 3)``
    with the tangents ``t`` turned by each frame's ``yaw`` (the body's heading, so that the
    pyramid, which is not round, turns with the body and the forces do not depend on which
    way the motion faces)."""
    edges = np.array([
        [friction, 0.0, 1.0], [-friction, 0.0, 1.0], [0.0, friction, 1.0], [0.0, -friction, 1.0],
    ])
    if yaw is None:
        return edges
    cos, sin = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    turned = np.empty((len(yaw), EDGES, 3))
    turned[:, :, 0] = cos * edges[:, 0] - sin * edges[:, 1]
    turned[:, :, 1] = sin * edges[:, 0] + cos * edges[:, 1]
    turned[:, :, 2] = 1.0
    return turned


def contact_weights(
    heights: np.ndarray, speeds: np.ndarray, horizontal: np.ndarray, com_height: np.ndarray,
    rule: ContactRule, *, seat_height: np.ndarray | None = None,
    below: np.ndarray | None = None,
) -> np.ndarray:
    """Contact weight of every point in every frame (the rule of the module docstring).

    Parameters
    ----------
    heights : (T, C) array_like
        Height of each point's skin above the world origin (point z minus surface offset), m.
    speeds : (T, C) array_like
        Point speeds, m/s.
    horizontal : (T, C, 2) array_like
        Horizontal point positions, m.
    com_height : (T,) array_like
        Height of the body's centre of mass, m.
    seat_height : (C,) array_like, optional
        Per point, the highest skin above the support at which a still point rests on a
        seat, m (0 for points that never sit; none by default).
    below : (C, C) array_like of bool, optional
        ``below[i, j]``: point j lies further down point i's limb (`BodyModel.contact_below`),
        so that it counts in i's support whether still or not (none by default).

    Returns
    -------
    (T, C) ndarray
        Weights in ``[0, 1]``; 0 means no contact.
    """
    heights = np.asarray(heights, dtype=np.float64)
    speeds = np.asarray(speeds, dtype=np.float64)
    still = np.clip(
        (rule.moving_speed - speeds) / (rule.moving_speed - rule.still_speed), 0.0, 1.0
    )
    gap = horizontal[:, :, None, :] - horizontal[:, None, :, :]
    near = gap[..., 0] ** 2 + gap[..., 1] ** 2 <= rule.near_radius**2
    supports = (still > 0.0)[:, None, :]
    if below is not None:
        supports = supports | np.asarray(below, dtype=bool)[None]
    support = np.where(near & supports, heights[:, None, :], np.inf)
    lowest = np.minimum(support.min(axis=2), heights)
    above = heights - lowest
    fade = rule.fade_height - rule.low_height
    low = np.clip((rule.fade_height - above) / fade, 0.0, 1.0)
    if seat_height is not None:
        seat = np.asarray(seat_height, dtype=np.float64)[None, :]
        low = np.where(seat > 0.0, np.maximum(low, np.clip((seat + fade - above) / fade,
                                                          0.0, 1.0)), low)
    below_com = heights < np.asarray(com_height, dtype=np.float64)[:, None]
    return np.asarray(still * low * below_com, dtype=np.float64)


def wrench_columns(
    points: np.ndarray, root_position: np.ndarray, root_rotation: np.ndarray,
    edges: np.ndarray,
) -> np.ndarray:
    """Root wrench of a unit force along each pyramid edge at each point.

    Parameters
    ----------
    points : (T, C, 3) array_like
        World positions of the contact points, m.
    root_position : (T, 3) array_like
        World position of the root body's origin, m.
    root_rotation : (T, 3, 3) array_like
        Root body orientation (body to world).
    edges : (T, 4, 3) array_like
        Friction pyramid edges of each frame (`friction_edges`).

    Returns
    -------
    (T, 6, C * 4) ndarray
        Columns ``[d; R^T ((p - x_root) x d)]``, point-major then edge.
    """
    frames, count = points.shape[:2]
    arm = points - root_position[:, None, :]
    moment = np.cross(arm[:, :, None, :], edges[:, None, :, :])
    local = (moment.reshape(frames, count * EDGES, 3) @ root_rotation).reshape(
        frames, count, EDGES, 3)
    columns = np.empty((frames, 6, count, EDGES))
    columns[:, 0:3] = np.broadcast_to(edges.transpose(0, 2, 1)[:, :, None, :],
                                      (frames, 3, count, EDGES))
    columns[:, 3:6] = local.transpose(0, 3, 1, 2)
    return columns.reshape(frames, 6, count * EDGES)


@numba.njit(cache=True)
def _line_slope(
    a: np.ndarray, target: np.ndarray, rho: np.ndarray, r: np.ndarray, d: np.ndarray,
    s: np.ndarray, q: np.ndarray, t: float,
) -> tuple[float, float]:
    """Derivative and curvature of the dual objective along ``r + t d``."""
    rows, n = a.shape
    value = 0.0
    curvature = 0.0
    for k in range(rows):
        value += (r[k] + t * d[k] - target[k]) * d[k]
        curvature += d[k] * d[k]
    for i in range(n):
        u = s[i] + t * q[i]
        if u > 0.0:
            value += u * q[i] / rho[i]
            curvature += q[i] * q[i] / rho[i]
    return value, curvature


@numba.njit(cache=True)
def _dual_newton(a: np.ndarray, target: np.ndarray, rho: np.ndarray, x: np.ndarray) -> None:
    """min |Ax - b|² + Σ rho x², x >= 0 through its 6-dimensional dual (module docstring):
    Newton steps with an exact line search on the piecewise quadratic objective."""
    rows, n = a.shape
    r = target.copy()
    s = np.zeros(n)
    q = np.zeros(n)
    gradient = np.zeros(rows)
    hessian = np.zeros((rows, rows))
    d = np.zeros(rows)
    size_b = 0.0
    for k in range(rows):
        size_b = max(size_b, abs(target[k]))
    for _ in range(60):
        for k in range(rows):
            gradient[k] = r[k] - target[k]
            for c in range(rows):
                hessian[k, c] = 1.0 if k == c else 0.0
        size_terms = 0.0
        for i in range(n):
            total = 0.0
            for k in range(rows):
                total += a[k, i] * r[k]
            s[i] = total
            if total > 0.0:
                w = 1.0 / rho[i]
                for k in range(rows):
                    term = a[k, i] * total * w
                    gradient[k] += term
                    size_terms = max(size_terms, abs(term))
                    scaled = a[k, i] * w
                    for c in range(k + 1):
                        hessian[k, c] += scaled * a[c, i]
        size = 0.0
        for k in range(rows):
            size = max(size, abs(gradient[k]))
        if size <= 1e-12 * (1.0 + size_b + size_terms):
            break
        for k in range(rows):
            for c in range(k + 1):
                total = hessian[k, c]
                for m in range(c):
                    total -= hessian[k, m] * hessian[c, m]
                if k == c:
                    hessian[k, k] = math.sqrt(total)
                else:
                    hessian[k, c] = total / hessian[c, c]
        for k in range(rows):
            total = -gradient[k]
            for m in range(k):
                total -= hessian[k, m] * d[m]
            d[k] = total / hessian[k, k]
        for k in range(rows - 1, -1, -1):
            total = d[k]
            for m in range(k + 1, rows):
                total -= hessian[m, k] * d[m]
            d[k] = total / hessian[k, k]
        for i in range(n):
            total = 0.0
            for k in range(rows):
                total += a[k, i] * d[k]
            q[i] = total
        t = 1.0
        value, curvature = _line_slope(a, target, rho, r, d, s, q, 1.0)
        if value > 0.0:
            low, high = 0.0, 1.0
            for _ in range(60):
                value, curvature = _line_slope(a, target, rho, r, d, s, q, t)
                if abs(value) <= 1e-14 * (1.0 + curvature):
                    break
                if value > 0.0:
                    high = t
                else:
                    low = t
                guess = t - value / curvature
                t = guess if low < guess < high else 0.5 * (low + high)
        for k in range(rows):
            r[k] += t * d[k]
    for i in range(n):
        total = 0.0
        for k in range(rows):
            total += a[k, i] * r[k]
        x[i] = total / rho[i] if total > 0.0 else 0.0


@numba.njit(cache=True)
def _solve_batch(columns: np.ndarray, target: np.ndarray, rho: np.ndarray, out: np.ndarray) -> None:
    frames, rows, unknowns = columns.shape
    used = np.zeros(unknowns, dtype=np.int64)
    for t in range(frames):
        out[t, :] = 0.0
        count = 0
        for i in range(unknowns):
            if math.isfinite(rho[t, i]):
                used[count] = i
                count += 1
        if count == 0:
            continue
        a = np.empty((rows, count))
        weights = np.empty(count)
        for k in range(count):
            weights[k] = rho[t, used[k]]
            for r in range(rows):
                a[r, k] = columns[t, r, used[k]]
        x = np.zeros(count)
        _dual_newton(a, target[t], weights, x)
        for k in range(count):
            out[t, used[k]] = x[k]


def _check(columns: np.ndarray, target: np.ndarray, rho: np.ndarray) -> tuple[np.ndarray, ...]:
    columns = np.ascontiguousarray(columns, dtype=np.float64)
    target = np.ascontiguousarray(target, dtype=np.float64)
    rho = np.ascontiguousarray(rho, dtype=np.float64)
    if columns.ndim != 3 or columns.shape[1] not in (6, 9):
        raise ValueError(f"`columns` must have shape (T, 6, N) or (T, 9, N), got {columns.shape}")
    frames, rows, unknowns = columns.shape
    if target.shape != (frames, rows):
        raise ValueError(f"`target` must have shape ({frames}, {rows}), got {target.shape}")
    if rho.shape != (frames, unknowns):
        raise ValueError(f"`rho` must have shape ({frames}, {unknowns}), got {rho.shape}")
    if np.any(rho <= 0.0):
        raise ValueError("`rho` must be > 0 (inf for an unknown that is not used)")
    return columns, target, rho


def solve_contacts(columns: np.ndarray, target: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Regularised non-negative least squares per frame (see the module docstring).

    Parameters
    ----------
    columns : (T, 6, N) or (T, 9, N) array_like
        Root wrench of each unknown (`wrench_columns`), optionally followed by the three rows
        of a split between the feet (`transition_rows`).
    target : (T, 6) or (T, 9) array_like
        Root wrench to explain, body weights (and body weights x m for moments), and zeros
        for the split's rows.
    rho : (T, N) array_like
        Regularisation of each unknown, > 0; ``inf`` leaves the unknown out (zero).

    Returns
    -------
    (T, N) ndarray
        Edge magnitudes, >= 0.

    Raises
    ------
    ValueError
        If the shapes disagree or ``rho`` is not positive.
    """
    columns, target, rho = _check(columns, target, rho)
    out = np.zeros(rho.shape)
    _solve_batch(columns, target, rho, out)
    return out


def compile_kernels() -> None:
    """Compile the numba kernels (or load them from numba's cache) by solving one tiny
    problem, so that the first real frame does not wait for the compiler (seconds on a
    fresh clone)."""
    solve_contacts(np.ones((1, 6, 1)), np.ones((1, 6)), np.ones((1, 1)))


def solve_contacts_reference(
    columns: np.ndarray, target: np.ndarray, rho: np.ndarray
) -> np.ndarray:
    """`solve_contacts` by scipy's NNLS on ``[A; sqrt(rho) I] x = [b; 0]`` (slow reference)."""
    columns, target, rho = _check(columns, target, rho)
    out = np.zeros(rho.shape)
    for t in range(columns.shape[0]):
        index = np.flatnonzero(np.isfinite(rho[t]))
        if index.size == 0:
            continue
        stacked = np.vstack([columns[t][:, index], np.diag(np.sqrt(rho[t, index]))])
        rhs = np.concatenate([target[t], np.zeros(index.size)])
        out[t, index] = nnls(stacked, rhs, maxiter=50 * index.size)[0]
    return out
