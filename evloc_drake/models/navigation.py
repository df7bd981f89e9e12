"""Reference paths, look-ahead target selection, tracking laws and the wheel PID (numpy only).

Thesis §8.1.4 (Fig. 8.3, L13246-13279): the reference path (square, circle, ...) is stored on the
robot as a list of global waypoints. Every cycle the navigator finds the waypoint nearest to the
current pose estimate (D_min,ref), adds a constant *look-ahead distance* along the path to get the
target (x, y)_ob, and a tracking law (pure pursuit [42] or decentralized point) turns it into the
wheel-speed references Omega_k = [w_L w_R]_ref (differential) or [w_r w_f]_ref (Ackermann). Motor
speed PID loops then produce the PWM commands U_k. The PID error feeds the abrupt-motion guard
(|e_L,R| > 2, |e_f| > 2, L13423-13438); here that error is a wheel angular speed in rad/s.

World frame: all default paths lie in the positive quadrant with their lower-left extreme at
(0.25, 0.25) m (the zenithal camera frame of §8.1.5), so the 1 % scaling used for "error %" is taken
about the world origin. Every path is resampled uniformly by arc length (``spacing`` metres) and is
closed: the last waypoint is one spacing short of the first, so laps continue cyclically.

Default sizes give a lap of about 8 m, i.e. about one minute at 0.13 m/s (the thesis runs 30 laps of
the square in 30 min, Table 9.3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Dict, Tuple

import numpy as np

#: Lower-left corner of the default paths (m), camera frame of §8.1.5.
ORIGIN_CORNER = (0.25, 0.25)
#: Default waypoint spacing (m).
DEFAULT_SPACING = 0.01


# ----------------------------------------------------------------------------------------------
# Path generators
# ----------------------------------------------------------------------------------------------

def _resample_closed(vertices, spacing: float) -> np.ndarray:
    """Resample the closed polyline through ``vertices`` uniformly by arc length.

    The returned array starts at ``vertices[0]`` and does not repeat it at the end.
    """
    v = np.asarray(vertices, dtype=float)
    if np.allclose(v[0], v[-1]):
        v = v[:-1]
    closed = np.vstack([v, v[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    keep = seg > 1e-12
    starts = closed[:-1][keep]
    ends = closed[1:][keep]
    seg = seg[keep]
    s_nodes = np.concatenate([[0.0], np.cumsum(seg)])
    total = s_nodes[-1]
    n = max(int(round(total / spacing)), 3)
    s = np.arange(n) * (total / n)
    idx = np.clip(np.searchsorted(s_nodes, s, side="right") - 1, 0, len(seg) - 1)
    frac = ((s - s_nodes[idx]) / seg[idx])[:, None]
    return starts[idx] + frac * (ends[idx] - starts[idx])


def _default_centre(half_w: float, half_h: float, centre):
    if centre is None:
        return (ORIGIN_CORNER[0] + half_w, ORIGIN_CORNER[1] + half_h)
    return (float(centre[0]), float(centre[1]))


def square(size: float = 2.0, centre=None, spacing: float = DEFAULT_SPACING) -> np.ndarray:
    """Square of side ``size`` traversed counter-clockwise from its lower-left corner.

    Default: 2 m side, corner at (0.25, 0.25), lap 8 m (Table 9.3 / Fig. 9.5 square path).
    """
    cx, cy = _default_centre(size / 2, size / 2, centre)
    h = size / 2
    return _resample_closed([(cx - h, cy - h), (cx + h, cy - h), (cx + h, cy + h), (cx - h, cy + h)],
                            spacing)


def rectangle(size: float = 2.5, centre=None, spacing: float = DEFAULT_SPACING,
              aspect: float = 0.6) -> np.ndarray:
    """Rectangle ``size`` wide and ``aspect*size`` high, counter-clockwise from the lower-left corner.

    Default 2.5 m x 1.5 m (lap 8 m), Fig. 10.4 rectangular path.
    """
    w, hgt = size, aspect * size
    cx, cy = _default_centre(w / 2, hgt / 2, centre)
    return _resample_closed([(cx - w / 2, cy - hgt / 2), (cx + w / 2, cy - hgt / 2),
                             (cx + w / 2, cy + hgt / 2), (cx - w / 2, cy + hgt / 2)], spacing)


def double_square(size: float = 1.0, centre=None, spacing: float = DEFAULT_SPACING) -> np.ndarray:
    """Two squares of side ``size`` side by side, sharing their middle edge, traced as a figure eight.

    Start at the bottom of the shared edge: up the middle edge, the left square counter-clockwise,
    up the middle edge again, then the right square clockwise (the middle edge is used twice in the
    same direction). Lap 8*size; bounding box 2*size x size. Figs. 10.3/10.5 (Ackermann) use a
    "double square"; its exact geometry is not given in the thesis.
    """
    s = size
    cx, cy = _default_centre(s, s / 2, centre)
    x0, y0 = cx - s, cy - s / 2            # lower-left of the bounding box
    m = x0 + s                             # x of the shared edge
    verts = [(m, y0), (m, y0 + s), (x0, y0 + s), (x0, y0), (m, y0),
             (m, y0 + s), (x0 + 2 * s, y0 + s), (x0 + 2 * s, y0)]
    return _resample_closed(verts, spacing)


def double_diagonal_square(size: float = 1.0, centre=None,
                           spacing: float = DEFAULT_SPACING) -> np.ndarray:
    """Two squares of side ``size`` touching at one corner (along the diagonal), as a figure eight.

    Start at the shared corner heading -x: the lower-left square counter-clockwise, straight
    through the shared corner, then the upper-right square clockwise. Lap 8*size; bounding box
    2*size x 2*size (Fig. 9.10 "double square in diagonal").
    """
    s = size
    cx, cy = _default_centre(s, s, centre)
    x0, y0 = cx - s, cy - s
    c = (x0 + s, y0 + s)                   # shared corner
    verts = [c, (x0, y0 + s), (x0, y0), (x0 + s, y0), c,
             (x0 + s, y0 + 2 * s), (x0 + 2 * s, y0 + 2 * s), (x0 + 2 * s, y0 + s)]
    return _resample_closed(verts, spacing)


def circle(size: float = 1.0, centre=None, spacing: float = DEFAULT_SPACING) -> np.ndarray:
    """Circle of radius ``size``, counter-clockwise from its lowest point (Fig. 9.3)."""
    cx, cy = _default_centre(size, size, centre)
    n = max(int(round(2 * math.pi * size / spacing)), 8)
    a = -math.pi / 2 + 2 * math.pi * np.arange(n) / n
    return np.column_stack([cx + size * np.cos(a), cy + size * np.sin(a)])


def _sample_curve(f: Callable[[np.ndarray], np.ndarray], t0: float, t1: float,
                  spacing: float) -> np.ndarray:
    t = np.linspace(t0, t1, 20000, endpoint=False)
    return _resample_closed(f(t), spacing)


def lemniscate(size: float = 1.2, centre=None, spacing: float = DEFAULT_SPACING) -> np.ndarray:
    """Lemniscate of Bernoulli with half-width ``size`` (Fig. 9.4).

    x = a cos t / (1 + sin^2 t), y = a sin t cos t / (1 + sin^2 t); starts at the right tip.
    Bounding box 2a x 0.707a.
    """
    a = size
    cx, cy = _default_centre(a, a / (2 * math.sqrt(2)), centre)

    def f(t):
        d = 1.0 + np.sin(t) ** 2
        return np.column_stack([cx + a * np.cos(t) / d, cy + a * np.sin(t) * np.cos(t) / d])

    return _sample_curve(f, 0.0, 2 * math.pi, spacing)


def polar_rose(size: float = 1.0, centre=None, spacing: float = DEFAULT_SPACING,
               k: int = 2) -> np.ndarray:
    """Polar rose r = a cos(k*phi) (Fig. 9.4); k even gives 2k petals, k odd gives k petals.

    Starts at the tip of the petal on +x. Default a = 1 m, k = 2 (four petals, lap ~9.7 m).
    """
    a = size
    cx, cy = _default_centre(a, a, centre)
    period = math.pi if k % 2 else 2 * math.pi

    def f(t):
        r = a * np.cos(k * t)
        return np.column_stack([cx + r * np.cos(t), cy + r * np.sin(t)])

    return _sample_curve(f, 0.0, period, spacing)


def rectangular_spiral(size: float = 2.0, centre=None, spacing: float = DEFAULT_SPACING,
                       turns: int = 2, step: float = 0.35) -> np.ndarray:
    """Inward square spiral (Fig. 9.9) closed by a straight return to its start.

    Start at the lower-left corner heading +x; every edge after the first two shortens by ``step``
    (one gap per half turn), for ``turns`` full turns; then a straight segment back to the start.
    """
    cx, cy = _default_centre(size / 2, size / 2, centre)
    x, y = cx - size / 2, cy - size / 2
    verts = [(x, y)]
    length = size
    dirs = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)]
    for i in range(4 * turns):
        if i >= 3 and i % 2 == 1:
            length -= step
        if length <= step:
            break
        dx, dy = dirs[i % 4]
        x, y = x + dx * length, y + dy * length
        verts.append((x, y))
    return _resample_closed(verts, spacing)


PATHS: Dict[str, Callable[..., np.ndarray]] = {
    "square": square,
    "double_square": double_square,
    "rectangle": rectangle,
    "circle": circle,
    "lemniscate": lemniscate,
    "polar_rose": polar_rose,
    "rectangular_spiral": rectangular_spiral,
    "double_diagonal_square": double_diagonal_square,
}


def make_path(name: str, **kw) -> np.ndarray:
    """Build a registered path by name; raises ValueError listing the allowed names."""
    try:
        gen = PATHS[name]
    except KeyError:
        raise ValueError(f"unknown path {name!r}; allowed values: {sorted(PATHS)}") from None
    return gen(**kw)


def path_start_pose(path: np.ndarray) -> np.ndarray:
    """Pose [x, y, theta] on the first waypoint, heading along the path."""
    d = path[1] - path[0]
    return np.array([path[0, 0], path[0, 1], math.atan2(d[1], d[0])])


def path_spacing(path: np.ndarray) -> float:
    """Mean waypoint spacing (the generators sample uniformly)."""
    closed = np.vstack([path, path[:1]])
    return float(np.linalg.norm(np.diff(closed, axis=0), axis=1).mean())


def cross_track_error(path: np.ndarray, p) -> float:
    """Distance from point ``p`` to the nearest waypoint of ``path`` (dense paths: ~ cross-track)."""
    d = path - np.asarray(p, dtype=float)[:2]
    return float(np.sqrt(np.min(np.einsum("ij,ij->i", d, d))))


# ----------------------------------------------------------------------------------------------
# Look-ahead target
# ----------------------------------------------------------------------------------------------

def lookahead_distance(speed: float, minimum: float, lookahead_time: float) -> float:
    """Look-ahead distance ``max(minimum, lookahead_time * speed)`` (m) of the path followers.

    Pure pursuit closes the heading loop with bandwidth about 2 v / L (linearised: natural frequency
    sqrt(2) v / L, damping 0.71), so a fixed L that suits 0.14 m/s leaves too little phase margin over
    the wheel-speed PIDs' lag at twice the speed, and the robot weaves. A look-ahead proportional to
    speed keeps the bandwidth (Coulter 1992, CMU-RI-TR-92-01 §4; Snider 2009, CMU-RI-TR-09-08 §2.2,
    l_d = k v). The default 1.07 s is the shipped diagrams' 0.15 m at 0.14 m/s, so those are unchanged.
    """
    return max(float(minimum), float(lookahead_time) * float(speed))


def lookahead_target(path: np.ndarray, p, lookahead: float, last_index: int,
                     window: int | None = None, spacing: float | None = None):
    """Nearest waypoint plus a constant look-ahead distance along the path (§8.1.4).

    The nearest waypoint is searched only in ``window`` waypoints *ahead of* ``last_index`` (the
    unwrapped progress index), so progress is monotone: on self-crossing paths (figure eights)
    the robot does not jump to the other branch, and the index keeps growing lap after lap.

    Args:
        path: (N, 2) uniformly spaced closed path.
        p: current position (first two entries used).
        lookahead: look-ahead distance (m).
        last_index: progress index from the previous call (unwrapped, >= 0).
        window: forward search window in waypoints (default: 0.6 m worth, at least 8).
        spacing: waypoint spacing (default: |path[1]-path[0]|).

    Returns:
        (target (2,), index) where ``index`` >= ``last_index`` is the new unwrapped progress index
        of the nearest waypoint; the target is ``path[(index + lookahead/spacing) % N]``.
    """
    n = path.shape[0]
    if spacing is None:
        dp = path[1] - path[0]
        spacing = math.hypot(dp[0], dp[1])
    if window is None:
        window = max(int(0.6 / spacing), 8)
    window = min(window, n)
    last_index = int(last_index)
    base = last_index % n
    if base + window <= n:
        seg = path[base:base + window]
    else:
        seg = np.concatenate([path[base:], path[:base + window - n]])
    dx = seg[:, 0] - p[0]
    dy = seg[:, 1] - p[1]
    j = int(np.argmin(dx * dx + dy * dy))
    index = last_index + j
    t = path[(index + int(round(lookahead / spacing))) % n]
    return t, index


# ----------------------------------------------------------------------------------------------
# Tracking laws
# ----------------------------------------------------------------------------------------------

def _target_in_body(pose, target):
    c, s = math.cos(pose[2]), math.sin(pose[2])
    dx, dy = target[0] - pose[0], target[1] - pose[1]
    return c * dx + s * dy, -s * dx + c * dy


def pure_pursuit_differential(pose, target, v_ref: float, track: float,
                              w_max: float = 1.5) -> Tuple[float, float]:
    """Pure pursuit [42] for the differential robot -> wheel linear-speed refs (v_L, v_R).

    Curvature kappa = 2 sin(alpha)/L_d towards the target at bearing alpha and distance L_d;
    omega = v_ref*kappa (clipped to +-w_max); forward speed v = v_ref*max(cos alpha, 0) so the
    robot slows down (and turns on the spot) when the target is sideways or behind. Wheel speeds by
    the inverse of (3.13): v_L = v - omega*b/2, v_R = v + omega*b/2.
    """
    lx, ly = _target_in_body(pose, target)
    ld2 = lx * lx + ly * ly
    if ld2 < 1e-12:
        return 0.0, 0.0
    ld = math.sqrt(ld2)
    sin_a, cos_a = ly / ld, lx / ld
    w = 2.0 * v_ref * sin_a / ld
    if w > w_max:
        w = w_max
    elif w < -w_max:
        w = -w_max
    v = v_ref * cos_a if cos_a > 0.0 else 0.0
    half = 0.5 * track * w
    return v - half, v + half


def pure_pursuit_ackermann(pose, target, v_ref: float, wheelbase: float,
                           max_steer: float) -> Tuple[float, float]:
    """Pure pursuit for the Ackermann (bicycle) robot -> (v_rear, steer).

    steer = atan(2 l sin(alpha)/L_d) clipped to +-max_steer; with (3.39) omega = v tan(steer)/l.
    The speed is reduced to 40 % of v_ref when the target is behind (no reversing).
    """
    lx, ly = _target_in_body(pose, target)
    ld2 = lx * lx + ly * ly
    if ld2 < 1e-12:
        return 0.0, 0.0
    ld = math.sqrt(ld2)
    sin_a = ly / ld
    steer = math.atan(2.0 * wheelbase * sin_a / ld)
    if lx < 0.0:                       # target behind: full lock towards it
        steer = max_steer if ly >= 0.0 else -max_steer
    if steer > max_steer:
        steer = max_steer
    elif steer < -max_steer:
        steer = -max_steer
    v = v_ref * max(lx / ld, 0.4)
    return v, steer


# ----------------------------------------------------------------------------------------------
# Discrete PID with anti-windup
# ----------------------------------------------------------------------------------------------

@dataclass
class PidGains:
    """PID on wheel angular speed (rad/s) -> PWM %.

    Defaults: pole-zero-cancelling PI on the motor (3.54) G = K/(tau s + 1) plus feed-forward
    1/K, kp = 6 %/(rad/s), ki = kp/tau ~ 48 %/rad; kd = 0.
    """
    kp: float = 6.0
    ki: float = 48.0
    kd: float = 0.0
    kff: float = 1.0 / 0.1276
    u_max: float = 100.0


@dataclass
class PidState:
    """PID memory (vectorised over wheels): integral of the error and the previous error."""
    integral: np.ndarray = field(default_factory=lambda: np.zeros(2))
    prev_error: np.ndarray = field(default_factory=lambda: np.zeros(2))


def pid_step(state: PidState, ref, meas, Ts: float, gains: PidGains = PidGains()):
    """One discrete PID step, vectorised over wheels, saturated to +-u_max PWM %.

    u = kff*ref + kp*e + ki*I + kd*(e - e_prev)/Ts, with conditional integration (anti-windup):
    the integral is not advanced when the output is saturated and the error would drive it
    further into saturation.

    Returns:
        (u, new_state, e) with e = ref - meas (rad/s), the signal of the abrupt-motion guard.
    """
    ref = np.asarray(ref, dtype=float)
    e = ref - np.asarray(meas, dtype=float)
    integ = state.integral + e * Ts
    u_raw = gains.kff * ref + gains.kp * e + gains.ki * integ + gains.kd * (e - state.prev_error) / Ts
    u = np.clip(u_raw, -gains.u_max, gains.u_max)
    wind = (u != u_raw) & (np.sign(e) == np.sign(u_raw))
    integ = np.where(wind, state.integral, integ)
    u = np.clip(gains.kff * ref + gains.kp * e + gains.ki * integ
                + gains.kd * (e - state.prev_error) / Ts, -gains.u_max, gains.u_max)
    return u, PidState(integ, e.copy()), e


def pid_step_scalar(integral: float, prev_error: float, ref: float, meas: float, Ts: float,
                    gains: PidGains = PidGains()):
    """Scalar form of :func:`pid_step` (same arithmetic, no numpy; used in the hot path).

    Returns ``(u, new_integral, e)``; the caller keeps ``e`` as the next ``prev_error``.
    """
    e = ref - meas
    d = gains.kd * (e - prev_error) / Ts
    base = gains.kff * ref + gains.kp * e + d
    integ = integral + e * Ts
    u_raw = base + gains.ki * integ
    um = gains.u_max
    if (u_raw > um and e > 0.0) or (u_raw < -um and e < 0.0):
        integ = integral
        u_raw = base + gains.ki * integ
    u = um if u_raw > um else (-um if u_raw < -um else u_raw)
    return u, integ, e
