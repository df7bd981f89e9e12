"""A group of N differential NXT robots in a walled square arena, vectorised across robots (numpy only).

Thesis ch. 11 / §8.3 simulator (condition 17 of §7.1.1): each robot moves with the differential model
(3.24) driven by the 3-particle accelerations (3.34), which come from the wheel-acceleration motor model
(3.57) fed with the PWM of each wheel:

    a_w,k = (K/tau)(V_k - V_{k-1}) + exp(-Ts/tau) a_w,k-1        (3.57), per wheel [rad/s^2]
    a = lambda_a (a_R + a_L),  alpha = (lambda_alpha gamma)(a_R - a_L)   (3.34), a_{R,L} = r a_w [m/s^2]
    x_{k+1} = f(x_k, [a, alpha]_k)                                (3.24)

(The linear wheel acceleration is ``r a_w``; the thesis leaves the wheel radius implicit.)  Integrated
this way, a held PWM V gives the steady wheel speed ``G_ss V`` with ``G_ss = Ts (K/tau)/(1 - exp(-Ts/tau))``
(0.155 rad/s per % at 50 ms, see :func:`wheel_speed_gain`); the PWM controllers below use it as
feed-forward plus a proportional correction on the true wheel speed.

Behaviours (the thesis gives no numbers; our choices are documented where they are defined):

- ``linear`` -- linear cyclic trajectory following (§11.1): each robot drives a straight line from its
  start to its goal and back, forever; heading controller ``w = k_h wrap(bearing - theta)`` and
  ``v = v_ref max(0, cos e)^2`` (turns on the spot at the ends).
- ``braitenberg`` -- constant forward speed and Braitenberg avoidance (§11.2, refs [150, 102]): five
  virtual proximity rays at 0, +-25, +-60 deg with range ``sensor_range`` see the walls and the other
  robots (circles of radius ``body_radius``); each ray's activation ``1 - d/range`` turns the robot
  away from its side, the front ray turns it towards the freer side (left on a tie).  When the way
  ahead is blocked (front rays closer than 0.35 range) the robot commits to one turning direction at
  ``w_max`` until it is free, and it slows down only when an obstacle is right ahead; an optional
  Ornstein-Uhlenbeck "wander" term (seeded) makes trajectories differ between seeds.

The mission uses the *true* pose (the simulator's navigation is not the object of study, and TCLA and
ECLA runs of one scenario then follow identical trajectories, so their comparison is paired).  The
walls are physical: a robot is kept inside ``[r_b, L - r_b]^2`` and every contact is counted.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from evloc_drake.models.params import DIFFERENTIAL_NXT, NXT_MOTOR, TS, DifferentialParams, MotorParams

TWO_PI = 2.0 * math.pi

#: Braitenberg proximity rays: angles (rad, CCW from the heading)
BRAITENBERG_ANGLES = np.radians([60.0, 25.0, 0.0, -25.0, -60.0])
#: side weights: a left ray (positive angle) turns right (negative w); the front ray is handled apart
_SIDE_W = np.array([-0.6, -1.0, 0.0, 1.0, 0.6])


def group_noise_stream(seed: int, n_robots: int):
    """GroupPlant's noise stream: per step [v, w] per robot, (rho, phi) per pair, wander per robot. The
    HIL arena and bridges draw the same stream so a run over the bridge is paired with the simulation."""
    from evloc_drake.models.noise import NoiseStream
    N = int(n_robots)
    return NoiseStream(int(seed) * 1000 + 17, 2 * N + 2 * N * N + N)


def wrap(a):
    """Angles to (-pi, pi] (vectorised; pi - ((pi - a) mod 2 pi))."""
    return math.pi - np.mod(math.pi - a, TWO_PI)


def wheel_speed_gain(Ts: float = TS, motor: MotorParams = NXT_MOTOR) -> float:
    """Steady wheel speed per % PWM of (3.57) integrated by (3.24): ``Ts b0 / (1 - a1)`` [rad/s/%]."""
    b0, a1, _ = motor.discrete(Ts)
    return Ts * b0 / (1.0 - a1)


def group_step(X, A_w, V, V_prev, Ts=TS, params: DifferentialParams = DIFFERENTIAL_NXT,
               motor: MotorParams = NXT_MOTOR):
    """One step of N robots.  ``X`` (N, 5) = [x, y, theta, v, w] at k; ``A_w`` (N, 2) wheel angular
    accelerations [left, right] at k-1; ``V``/``V_prev`` (N, 2) PWM at k and k-1.

    Returns ``(X_{k+1}, A_w,k, u_k)`` with ``u_k`` (N, 2) = [a, alpha] used by (3.24).  For N = 1 this is
    exactly ``differential.global5_step(x, u, Ts)`` with ``u`` from ``motor_accel_step`` and
    ``accel_three_particle`` (tested).
    """
    b0, a1, _ = motor.discrete(Ts)
    A_new = b0 * (V - V_prev) + a1 * A_w                    # (3.57)
    r = params.wheel_radius
    aL = r * A_new[:, 0]
    aR = r * A_new[:, 1]
    a = params.lambda_a * (aR + aL)                          # (3.34)
    alpha = params.lambda_alpha_gamma * (aR - aL)
    th = X[:, 2]
    v = X[:, 3]
    w = X[:, 4]
    mid = th + 0.5 * Ts * w
    Xn = np.empty_like(X)
    Xn[:, 0] = X[:, 0] + Ts * v * np.cos(mid)                # (3.24)
    Xn[:, 1] = X[:, 1] + Ts * v * np.sin(mid)
    Xn[:, 2] = th + Ts * w
    Xn[:, 3] = v + Ts * a
    Xn[:, 4] = w + Ts * alpha
    u = np.empty((X.shape[0], 2))
    u[:, 0] = a
    u[:, 1] = alpha
    return Xn, A_new, u


def wheel_speeds(X, params: DifferentialParams = DIFFERENTIAL_NXT):
    """True wheel angular speeds (N, 2) [left, right] from the body velocities (3.13)."""
    half = 0.5 * params.wheel_track * X[:, 4]
    r = params.wheel_radius
    out = np.empty((X.shape[0], 2))
    out[:, 0] = (X[:, 3] - half) / r
    out[:, 1] = (X[:, 3] + half) / r
    return out


def pwm_for(v_des, w_des, X, Ts=TS, params: DifferentialParams = DIFFERENTIAL_NXT,
            motor: MotorParams = NXT_MOTOR, kp: float = 0.5):
    """PWM (N, 2) that drives the body velocities towards (v_des, w_des): feed-forward ``w_wheel/G_ss``
    plus ``kp`` times the wheel-speed error, saturated to +-100 %."""
    half = 0.5 * params.wheel_track * w_des
    r = params.wheel_radius
    des = np.empty((len(v_des), 2))
    des[:, 0] = (v_des - half) / r
    des[:, 1] = (v_des + half) / r
    g = wheel_speed_gain(Ts, motor)
    V = (des + kp * (des - wheel_speeds(X, params))) / g
    return np.clip(V, -100.0, 100.0)


# ---------------------------------------------------------------------------------------------------
# behaviours
# ---------------------------------------------------------------------------------------------------

@dataclass
class LinearBehaviour:
    """Linear cyclic trajectory following: start -> goal -> start -> ...  (N, 2) arrays of points."""

    start: np.ndarray
    goal: np.ndarray
    speed: np.ndarray            # (N,) m/s
    k_heading: float = 2.0       # 1/s
    w_max: float = 1.2           # rad/s
    tolerance: float = 0.15      # m: the target switches when this close

    def command(self, X, to_goal):
        """(v_des, w_des, to_goal_next) for the current true states and target flags (N,) bool."""
        tgt = np.where(to_goal[:, None], self.goal, self.start)
        d = tgt - X[:, :2]
        dist = np.hypot(d[:, 0], d[:, 1])
        arrived = dist < self.tolerance
        to_goal = np.where(arrived, ~to_goal, to_goal)
        tgt = np.where(to_goal[:, None], self.goal, self.start)
        d = tgt - X[:, :2]
        e = wrap(np.arctan2(d[:, 1], d[:, 0]) - X[:, 2])
        w = np.clip(self.k_heading * e, -self.w_max, self.w_max)
        c = np.maximum(0.0, np.cos(e))
        v = self.speed * c * c
        return v, w, to_goal


def ray_distances(X, arena: float, body_radius: float, sensor_range: float, angles=BRAITENBERG_ANGLES):
    """Distance (N, S) along each proximity ray to the nearest wall or other robot, capped at the range.

    Walls: the square [0, arena]^2.  Robots: circles of ``body_radius`` around the other robots' centres.
    """
    N = X.shape[0]
    ang = X[:, 2:3] + angles[None, :]                      # (N, S)
    c = np.cos(ang)
    s = np.sin(ang)
    x = X[:, 0:1]
    y = X[:, 1:2]
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 1e-12, (arena - x) / c, np.where(c < -1e-12, -x / c, np.inf))
        ty = np.where(s > 1e-12, (arena - y) / s, np.where(s < -1e-12, -y / s, np.inf))
    d = np.minimum(np.minimum(tx, ty), sensor_range)
    if N > 1:
        # ray p + t u hits circle |q - p - t u| = rb at t = proj - sqrt(rb^2 - perp^2); only pairs
        # closer than range + rb can be seen, so the (pair, ray) work is done for those alone
        dx = X[None, :, 0] - X[:, None, 0]                  # (N, N): other j relative to i
        dy = X[None, :, 1] - X[:, None, 1]
        q2 = dx * dx + dy * dy
        lim = sensor_range + body_radius
        ii, jj = np.nonzero(q2 < lim * lim)
        keep = ii != jj
        ii, jj = ii[keep], jj[keep]
        if len(ii):
            cx = c[ii]                                       # (M, S)
            sx = s[ii]
            pdx = dx[ii, jj][:, None]
            pdy = dy[ii, jj][:, None]
            proj = cx * pdx + sx * pdy
            perp2 = q2[ii, jj][:, None] - proj * proj
            hit = (perp2 < body_radius * body_radius) & (proj > 0.0)
            t = np.where(hit, np.maximum(proj - np.sqrt(np.maximum(body_radius * body_radius - perp2, 0.0)), 0.0),
                         np.inf)
            np.minimum.at(d, ii, t)
    return d


@dataclass
class BraitenbergBehaviour:
    """Constant forward speed + Braitenberg avoidance of walls and robots (see the module docstring)."""

    arena: float
    speed: np.ndarray            # (N,) m/s
    sensor_range: float = 1.0    # m
    gain: float = 2.5            # rad/s per unit activation
    w_max: float = 1.5           # rad/s
    body_radius: float = 0.15    # m (the NXT body 0.148 x 0.220 m fits in a 0.133 m circle)
    wander_sigma: float = 0.0    # rad/s, stationary std of the OU wander term
    wander_tau: float = 5.0      # s

    def command(self, X, wander, turn_mem):
        """(v, w, turn_mem) from the true states; ``turn_mem`` (N,) in {-1, 0, +1} is the committed
        turning direction while the way ahead is blocked (avoids the classic Braitenberg corner trap,
        where a robot pointing into a corner oscillates between left and right)."""
        d = ray_distances(X, self.arena, self.body_radius, self.sensor_range)
        act = np.clip(1.0 - d / self.sensor_range, 0.0, 1.0)
        side = act @ _SIDE_W
        d_front = d[:, 1:4].min(axis=1) - self.body_radius
        blocked = d_front < 0.35 * self.sensor_range
        new_dir = np.where(side >= 0.0, 1.0, -1.0)                   # left on a tie
        turn_mem = np.where(blocked, np.where(turn_mem == 0.0, new_dir, turn_mem), 0.0)
        w = np.where(blocked, turn_mem * self.w_max, self.gain * (side + 1.5 * act[:, 2] * new_dir) + wander)
        w = np.clip(w, -self.w_max, self.w_max)
        # constant speed, slowed down only when an obstacle is right ahead (it can then turn on the spot)
        v = self.speed * np.clip(d_front / (0.2 * self.sensor_range), 0.0, 1.0)
        return v, w, turn_mem


def clamp_to_arena(X, arena: float, body_radius: float):
    """Walls are physical: keep centres in [rb, L - rb]^2.  Returns (X, contacts (N,) bool)."""
    lo = body_radius
    hi = arena - body_radius
    xy = X[:, :2]
    out = (xy < lo) | (xy > hi)
    contacts = out.any(axis=1)
    if contacts.any():
        X = X.copy()
        X[:, :2] = np.clip(xy, lo, hi)
    return X, contacts


# ---------------------------------------------------------------------------------------------------
# sensors (truth -> measurements)
# ---------------------------------------------------------------------------------------------------

def velocity_noise_std(v, w, a_v, b_v, a_w, b_w, Ts):
    """Per-sample std of the measured (v, w) that matches ``OdometryEKF``'s model: the densities
    ``a |v| + b`` per sqrt(s) scaled to a step average (divided by sqrt(Ts))."""
    k = 1.0 / math.sqrt(Ts)
    return (a_v * np.abs(v) + b_v) * k, (a_w * np.abs(w) + b_w) * k


def relative_detections(P3, detection_range, sigma_rho, sigma_phi, noise=None):
    """Range/bearing (7.1) of every robot j seen from every robot i within i's D_r.

    ``P3`` (N, 3) true poses, ``detection_range`` (N,), ``noise`` (2, N, N) standard normals or None.
    Returns ``(rho, phi)`` (N, N) with NaN where j is not detected by i (and on the diagonal).
    """
    dx = P3[None, :, 0] - P3[:, None, 0]
    dy = P3[None, :, 1] - P3[:, None, 1]
    rho = np.hypot(dx, dy)
    phi = np.arctan2(dy, dx) - P3[:, None, 2]
    if noise is not None:
        rho = np.abs(rho + sigma_rho * noise[0])
        phi = phi + sigma_phi * noise[1]
    phi = wrap(phi)
    # the sensor reports what it measures: detected iff the measured range is within D_r
    seen = rho <= detection_range[:, None]
    np.fill_diagonal(seen, False)
    rho[~seen] = np.nan
    phi[~seen] = np.nan
    return rho, phi


def area_ratios(P, robot_area):
    """R_A (6.7) of a stack of pose covariances (N, 3, 3): ``9 pi sqrt(det P_xy) / A_Ri``."""
    det = P[:, 0, 0] * P[:, 1, 1] - P[:, 0, 1] * P[:, 1, 0]
    return 9.0 * math.pi * np.sqrt(np.maximum(det, 0.0)) / robot_area


def pose_transition_matrices(x, vw, Ts):
    """``A_p`` of :func:`~evloc_drake.models.differential.pose_jacobians` for a stack of poses ``x`` (N, 3)
    and measured speeds and turn rates ``vw`` (N, 2): the same arithmetic, vectorised (the one
    :func:`odometry_predict` applies by row operations)."""
    mid = x[:, 2] + 0.5 * Ts * vw[:, 1]
    tv = Ts * vw[:, 0]
    F = np.repeat(np.eye(3)[None], len(x), axis=0)
    F[:, 0, 2] = -tv * np.sin(mid)
    F[:, 1, 2] = tv * np.cos(mid)
    return F


def odometry_predict(x, P, v, w, Ts, a_v, b_v, a_w, b_w, q_p):
    """Vectorised :class:`evloc_drake.estimation.cooperative.OdometryEKF.predict` for N robots.

    ``x`` (N, 3), ``P`` (N, 3, 3), measured ``v, w`` (N,).  Mean (3.11), covariance (5.42)
    ``A_p P A_p^T + A_pv Sigma_v A_pv^T + Q_p Ts``.  Equal, robot by robot, to the scalar one (tested).
    """
    th = x[:, 2]
    mid = th + 0.5 * Ts * w
    c = np.cos(mid)
    s = np.sin(mid)
    tv = Ts * v
    h = 0.5 * Ts * tv
    xn = np.empty_like(x)
    xn[:, 0] = x[:, 0] + tv * c
    xn[:, 1] = x[:, 1] + tv * s
    xn[:, 2] = wrap(th + Ts * w)
    # A_p = I + a e0 e2^T + b e1 e2^T with a = -Ts v s, b = Ts v c: A P A^T by row/column operations
    a = (-tv * s)[:, None]
    b = (tv * c)[:, None]
    M = P.copy()
    M[:, 0, :] += a * P[:, 2, :]
    M[:, 1, :] += b * P[:, 2, :]
    Pn = M.copy()
    Pn[:, :, 0] += a * M[:, :, 2]
    Pn[:, :, 1] += b * M[:, :, 2]
    # A_pv Sigma_v A_pv^T = sv^2/Ts b0 b0^T + sw^2/Ts b1 b1^T (b0, b1 = columns of A_pv)
    sv = a_v * np.abs(v) + b_v
    sw = a_w * np.abs(w) + b_w
    N = x.shape[0]
    c0 = np.zeros((N, 3))
    c0[:, 0] = Ts * c
    c0[:, 1] = Ts * s
    c1 = np.empty((N, 3))
    c1[:, 0] = -h * s
    c1[:, 1] = h * c
    c1[:, 2] = Ts
    Pn += (sv * sv / Ts)[:, None, None] * (c0[:, :, None] * c0[:, None, :])
    Pn += (sw * sw / Ts)[:, None, None] * (c1[:, :, None] * c1[:, None, :])
    Pn[:, 0, 0] += q_p[0] * Ts
    Pn[:, 1, 1] += q_p[1] * Ts
    Pn[:, 2, 2] += q_p[2] * Ts
    return xn, 0.5 * (Pn + Pn.transpose(0, 2, 1))
