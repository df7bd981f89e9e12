"""Sensor equations of the NXT robots and of the global sensors (numpy only, no Drake).

Every function here is pure: the caller passes the standard-normal samples (from
``NoiseStream(seed, dim).normal(k)``), so a measurement is a deterministic function of the true
signal, the configuration and the step index. Preprocessing follows §8.1.3 (L13162-13241).

Defaults (not in the thesis, which gives no sensor noise specs; chosen so that the measurement
spread is of the order of the R values of Table 8.1):

=============  =====================================================================
encoders       360 counts/rev (L13068), speed = Δcount/Ts * 2π/360 * r_assumed;
               calibration error 0 (assumed radius/track = true ones)
gyroscope      sigma 0.02 rad/s, residual bias 0.005 rad/s, no bias random walk
compass        1° resolution, sigma 0.5°, hard/soft-iron distortion 3° (1θ) + 1.5° (2θ),
               clockwise reading, 90° when the robot faces +x
accelerometer  sigma 0.05 m/s², residual bias 0.01 m/s², resolution 9.80665/200 m/s²
camera         30 fps (L13343), sigma 5 mm / 0.01 rad, T_cam = 50 ms ± 10 ms (L13350)
GPS            4 Hz, N_sat 9 ± 2.5 (smooth), outages every ~3 min for 3-12 s,
               sigma_xy = 0.5 m * 8/N_sat, bias 0.5 m varying over ~10 min
=============  =====================================================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence, Tuple

import numpy as np

from .params import ENCODER_COUNTS_PER_REV

#: R_tt [rad^2] from which a global fix carries no heading (a GPS without yaw, the CAN/MAVLink "no heading"):
#: the global fusion leaves theta alone
NO_HEADING_VAR = 1.0e6

_TWO_PI = 2.0 * math.pi
_DEG = math.pi / 180.0

ACKERMANN_STEER_GEAR = 0.2
"""Steering angle per radian of the Ackermann front motor (not in the thesis: "two extra gears"
on the front motor output increase the steering range, L13121-13127). The robot integrates the
front encoder to get phi = gear * motor angle (§8.1.3)."""


# ----------------------------------------------------------------------------------------------
# Encoders
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class EncoderConfig:
    """Motor encoders (§8.1.3). ``radius_error``/``track_error`` are relative calibration errors:
    the robot converts counts with r_assumed = r_true (1 + radius_error) and b_assumed =
    b_true (1 + track_error) (the [121] calibration is never perfect). For the Ackermann robot
    ``track_error`` is unused and ``steer_gear`` is the front-motor-to-steering ratio assumed by
    the robot (None: the true one)."""
    counts_per_rev: int = ENCODER_COUNTS_PER_REV
    radius_error: float = 0.0
    track_error: float = 0.0
    steer_gear: float | None = None


def encoder_counts(angle: float, counts_per_rev: int = ENCODER_COUNTS_PER_REV) -> int:
    """Integer counter of a wheel (motor shaft) rotated by ``angle`` rad: floor(angle*cpr/2π)."""
    return math.floor(angle * counts_per_rev / _TWO_PI + 1e-9)


def encoder_speed(dcount: float, radius: float, Ts: float,
                  counts_per_rev: int = ENCODER_COUNTS_PER_REV) -> float:
    """Linear wheel speed from a count difference over one period (§8.1.3):
    v = Δcount * (2π/cpr) * r / Ts [m/s]."""
    return dcount * (_TWO_PI / counts_per_rev) * radius / Ts


def encoders_to_body(dcount_L: float, dcount_R: float, radius: float, track: float, Ts: float,
                     counts_per_rev: int = ENCODER_COUNTS_PER_REV):
    """(v_L, v_R, v_enc, w_enc) from count differences with (3.13)."""
    k = (_TWO_PI / counts_per_rev) * radius / Ts
    vL, vR = dcount_L * k, dcount_R * k
    return vL, vR, 0.5 * (vL + vR), (vR - vL) / track


def step_means_rounding_variance(weights, wheel_radius: float, Ts: float,
                                 counts_per_rev: int = ENCODER_COUNTS_PER_REV) -> float:
    """Variance [(m/s)^2] of one wheel's speed formed as ``sum_j weights[j] m_j`` over consecutive step means
    ``m_j = (c_j - c_{j-1}) q / Ts`` (q = 2 pi r / cpr; :func:`encoder_speed`), from the counter's rounding
    alone: the floor of the wheel angle leaves an error u_j ~ U(0, 1) count at each reading, independent
    between readings while the wheel turns by a count or more per step. The combination weighs reading
    c_j by ``weights[j] - weights[j+1]`` (0 outside), so its variance is ``(q/Ts)^2 / 12`` times the sum of
    those squares: ``(q/Ts)^2 / 6`` for one step mean, ``(q/Ts)^2 / 24`` for the mean of two,
    ``(65/72) (q/Ts)^2 / 12`` for :data:`BOUNDARY_WEIGHTS`. At rest the rounding errors are constant and telescope to zero."""
    w = np.concatenate(([0.0], np.asarray(weights, dtype=float).reshape(-1), [0.0]))
    q = _TWO_PI * wheel_radius / counts_per_rev
    return float((q / Ts) ** 2 / 12.0 * np.sum(np.diff(w) ** 2))


#: weights of :func:`step_means_at_boundary` on the step means (m_{k-1}, m_k, m_{k+1}, m_{k+2})
BOUNDARY_WEIGHTS = (-1.0 / 12.0, 7.0 / 12.0, 7.0 / 12.0, -1.0 / 12.0)


def step_means_at_boundary(m_km1: float, m_k: float, m_kp1: float, m_kp2: float) -> float:
    """A rate at the sampling instant t_k from the four step means around it.

    The encoders (and the compass) give the mean rate of each step, ``m_k = (1/Ts) int_{t_{k-1}}^{t_k} w``
    (a count or reading difference over Ts), while the gyro samples the rate at t_k (``gyro_measure``
    of the state at the step's instant). The two differ by the sampling gap ``w(t_k) - m_k``, about
    ``(Ts/2) w'``: a lag, not noise, whose sum over steps telescopes (the right Riemann sum minus the
    integral), but whose variance per sample (0.137 rad/s on the x1 square against a gyro noise of
    0.02) dwarfs the gyro's white noise. ``(-m_{k-1} + 7 m_k + 7 m_{k+1} - m_{k+2}) / 12`` is exact
    for a rate cubic in time (the step means are cell averages; the weights are the fourth-order
    interpolation of their integral's derivative at the cell boundary)."""
    a, b, c, d = BOUNDARY_WEIGHTS
    return a * m_km1 + b * m_k + c * m_kp1 + d * m_kp2


# ----------------------------------------------------------------------------------------------
# Gyroscope
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class GyroConfig:
    """Rate gyro: w_gyr = (1 + scale_error) w + bias_k + sigma n_k. The bias is the residual
    after the static calibration of §8.1.3; ``bias_rw`` (rad/s/sqrt(s)) adds a random walk."""
    sigma: float = 0.02
    bias: float = 0.005
    bias_rw: float = 0.0
    scale_error: float = 0.0


def gyro_measure(w: float, bias: float, n: float, cfg: GyroConfig) -> float:
    """One gyro sample (rad/s)."""
    return (1.0 + cfg.scale_error) * w + bias + cfg.sigma * n


def gyro_bias_step(bias: float, n: float, Ts: float, cfg: GyroConfig) -> float:
    """Random-walk bias: b_k = b_{k-1} + bias_rw sqrt(Ts) n_k."""
    return bias + cfg.bias_rw * math.sqrt(Ts) * n


# ----------------------------------------------------------------------------------------------
# Compass
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class CompassConfig:
    """Magnetic compass giving 0-360° (§8.1.3).

    reading = wrap360(offset_deg + s*deg(theta) + d(theta) + sigma_deg n), quantised to
    ``resolution_deg``, with s = -1 for a clockwise (navigation) compass and the heading-dependent
    distortion d(theta) = A1 sin(theta + p1) + A2 sin(2 theta + p2) (hard/soft iron).
    """
    sigma_deg: float = 0.5
    resolution_deg: float = 1.0
    distortion_deg: Tuple[float, float] = (3.0, 1.5)
    distortion_phase: Tuple[float, float] = (0.3, 1.1)
    offset_deg: float = 90.0
    clockwise: bool = True


def compass_reading(theta: float, n: float, cfg: CompassConfig) -> float:
    """Compass output in [0, 360) degrees for a robot heading ``theta`` (rad, CCW from +x)."""
    s = -1.0 if cfg.clockwise else 1.0
    d = (cfg.distortion_deg[0] * math.sin(theta + cfg.distortion_phase[0])
         + cfg.distortion_deg[1] * math.sin(2.0 * theta + cfg.distortion_phase[1]))
    r = cfg.offset_deg + s * theta / _DEG + d + cfg.sigma_deg * n
    if cfg.resolution_deg > 0.0:
        r = cfg.resolution_deg * math.floor(r / cfg.resolution_deg + 0.5)
    return r % 360.0


def compass_delta(prev_deg: float, cur_deg: float) -> float:
    """Difference cur - prev of two 0-360° readings, taking the 0/360 crossing into account
    (the shorter way round, in (-180, 180]) (§8.1.3)."""
    d = cur_deg - prev_deg
    if d > 180.0:
        d -= 360.0
    elif d <= -180.0:
        d += 360.0
    return d


def compass_unwrap(readings_deg: Sequence[float]) -> np.ndarray:
    """Continuous theta_comp (deg) by accumulating differences from the first reading (§8.1.3)."""
    r = np.asarray(readings_deg, dtype=float)
    out = np.empty_like(r)
    if r.size:
        out[0] = r[0]
        for i in range(1, r.size):
            out[i] = out[i - 1] + compass_delta(r[i - 1], r[i])
    return out


def compass_rate(prev_deg: float, cur_deg: float, Ts: float, cfg: CompassConfig) -> float:
    """w_comp = Δtheta_comp/Ts in rad/s, CCW positive (the sign of a clockwise compass flipped)."""
    s = -1.0 if cfg.clockwise else 1.0
    return s * compass_delta(prev_deg, cur_deg) * _DEG / Ts


# ----------------------------------------------------------------------------------------------
# Accelerometers
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class AccelConfig:
    """Accelerometers over the wheels (differential) or over the axle centres (Ackermann):
    a_meas = quantise(a + bias + sigma n). ``bias`` is one value for every axis or a tuple per axis
    (differential: (L, R); Ackermann: (f_x, f_y, r_x, r_y))."""
    sigma: float = 0.05
    bias: Tuple[float, ...] = (0.01, -0.01, 0.01, -0.01)
    resolution: float = 9.80665 / 200.0


def accel_measure(a: float, bias: float, n: float, cfg: AccelConfig) -> float:
    """One accelerometer axis (m/s^2)."""
    m = a + bias + cfg.sigma * n
    if cfg.resolution > 0.0:
        m = cfg.resolution * math.floor(m / cfg.resolution + 0.5)
    return m


def accel_bias(cfg: AccelConfig, i: int) -> float:
    b = cfg.bias
    if isinstance(b, (int, float)):
        return float(b)
    return float(b[i % len(b)])


def ackermann_inputs(a_fx: float, a_fy: float, a_rx: float, a_ry: float):
    """u1 = a_fx + a_rx, u2 = a_fy + a_ry, u3 = a_fy - a_ry (L3313-3323)."""
    return a_fx + a_rx, a_fy + a_ry, a_fy - a_ry


def axle_accelerations(ax: float, ay: float, w: float, dw: float, lf: float, lr: float):
    """True body-frame accelerations (a_fx, a_fy, a_rx, a_ry) at the axle centres, from the
    centre-of-mass acceleration (3.38) and the rigid-body terms (−w² r, dw × r)."""
    w2 = w * w
    return ax - w2 * lf, ay + dw * lf, ax + w2 * lr, ay - dw * lr


# ----------------------------------------------------------------------------------------------
# Overhead camera
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class CameraConfig:
    """Zenithal camera + Camera Server (§8.1.5): 640x480 at 30 fps, pose L_GM and T_cam."""
    fps: float = 30.0
    sigma_xy: float = 0.005
    sigma_theta: float = 0.01
    t_cam_mean: float = 0.05
    t_cam_jitter: float = 0.01
    t_cam_min: float = 0.02


CAMERA_FRAME_SIZE = 6
"""Camera frame vector: [x, y, theta, T_cam, frame_index, t_frame]."""


def camera_frame_index(t: float, fps: float) -> int:
    """Frame k = floor(t * fps) (robust to float round-off at exact multiples)."""
    return int(math.floor(t * fps + 1e-9))


def camera_frame(pose, t: float, n, cfg: CameraConfig) -> np.ndarray:
    """[x, y, theta, T_cam, k, t_frame] with n = 4 standard normals (x, y, theta, T_cam jitter)."""
    k = camera_frame_index(t, cfg.fps)
    t_cam = max(cfg.t_cam_min, cfg.t_cam_mean + cfg.t_cam_jitter * n[3])
    return np.array((pose[0] + cfg.sigma_xy * n[0], pose[1] + cfg.sigma_xy * n[1],
                     pose[2] + cfg.sigma_theta * n[2], t_cam, float(k), k / cfg.fps))


# ----------------------------------------------------------------------------------------------
# GPS
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class GpsConfig:
    """Local-frame GPS fix (IG-500N used as a plain GPS, §8.2).

    N_sat(t) = round(n_sat_mean + n_sat_amp * s(t)) with s a smooth seeded process in [-1, 1]
    (sum of sinusoids), clipped to [0, n_sat_max]; during seeded outages (Poisson, mean gap
    ``outage_every`` s, duration uniform in ``outage_duration``) N_sat falls to 0..3 and there is no
    fix (N_sat < n_sat_min_fix). sigma_xy = sigma_xy_ref * n_ref/N_sat, sigma_theta likewise;
    a slowly varying bias of amplitude ``bias_amp`` (m) with periods around ``bias_period`` s.
    """
    rate: float = 4.0
    n_sat_mean: float = 9.0
    n_sat_amp: float = 2.5
    n_sat_period: float = 240.0
    n_sat_max: int = 12
    n_sat_min_fix: int = 4
    outage_every: float = 180.0
    outage_duration: Tuple[float, float] = (3.0, 12.0)
    sigma_xy_ref: float = 0.5
    sigma_theta_ref: float = 0.05
    n_ref: float = 8.0
    bias_amp: float = 0.5
    bias_period: float = 600.0
    horizon: float = 4 * 3600.0


def gps_bias_statistics(cfg: GpsConfig = GpsConfig(), n_quad: int = 24) -> Tuple[float, float]:
    """``(variance, correlation_time)`` of one axis of :class:`GpsModel`'s bias process, as a prior: the
    expectation over the model's own seeded draws, not one realisation.

    Each axis is ``bias_amp * sum_k a_k sin(w_k t + p_k)`` with ``a = u / sum(u)``, ``u_k ~ U(0.5, 1)``,
    ``w_k = 2 pi / (bias_period s_k)``, ``s_k ~ U(0.5, 1.5)``, ``p_k ~ U(0, 2 pi)``. With random phases
    the variance is ``bias_amp^2 E[sum a_k^2] / 2`` and the normalised autocorrelation
    ``rho(tau) = E_s[cos(2 pi tau / (bias_period s))]`` (a and s are drawn independently). The correlation
    time is the lag where ``rho`` falls to 1/e: a first-order Gauss-Markov process with it and the same
    variance is what a filter carries (:class:`~evloc_drake.estimation.global_fusion.CorrelatedFixError`).
    Both come from midpoint quadrature (``n_quad`` nodes per draw): deterministic."""
    if cfg.bias_amp <= 0.0:
        return 0.0, 0.0
    k = GpsModel._K
    nodes = (np.arange(n_quad) + 0.5) / n_quad
    u = 0.5 + 0.5 * nodes                                    # U(0.5, 1) nodes
    grid = np.stack(np.meshgrid(*([u] * k), indexing="ij"), axis=-1).reshape(-1, k)
    a = grid / grid.sum(axis=1, keepdims=True)
    variance = cfg.bias_amp ** 2 * float(np.mean(np.sum(a * a, axis=1))) / 2.0
    periods = cfg.bias_period * (0.5 + nodes)                # U(0.5, 1.5) nodes

    def rho(tau):
        return float(np.mean(np.cos(_TWO_PI * tau / periods)))

    lo, hi = 0.0, 0.25 * cfg.bias_period                    # rho(0) = 1 > 1/e > rho(T/4) (about -0.1)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if rho(mid) > math.exp(-1.0) else (lo, mid)
    return variance, 0.5 * (lo + hi)


GPS_FIX_SIZE = 9
"""GPS fix vector: [x, y, theta, n_sat, valid, R_xx, R_yy, R_tt, t_fix]."""


class GpsModel:
    """Seeded, context-free GPS error processes. All randomness is drawn once at construction from
    ``numpy.random.default_rng([seed, 7])`` (sinusoid phases/periods, outage schedule); evaluation at
    any time is a pure function. The per-fix white noise comes from the caller (NoiseStream)."""

    _K = 3

    def __init__(self, cfg: GpsConfig = GpsConfig(), seed: int = 0):
        self.cfg = cfg
        rng = np.random.default_rng([int(seed), 7])
        k = self._K
        # N_sat smooth process: periods spread around n_sat_period
        self._ns_w = _TWO_PI / (cfg.n_sat_period * rng.uniform(0.5, 1.5, k))
        self._ns_p = rng.uniform(0.0, _TWO_PI, k)
        self._ns_a = rng.uniform(0.5, 1.0, k)
        self._ns_a /= self._ns_a.sum()
        # bias processes (x and y)
        self._b_w = _TWO_PI / (cfg.bias_period * rng.uniform(0.5, 1.5, (2, k)))
        self._b_p = rng.uniform(0.0, _TWO_PI, (2, k))
        self._b_a = rng.uniform(0.5, 1.0, (2, k))
        self._b_a /= self._b_a.sum(axis=1, keepdims=True)
        # outage schedule
        starts, ends, levels = [], [], []
        t = 0.0
        if cfg.outage_every > 0.0:
            while True:
                t += rng.exponential(cfg.outage_every)
                if t > cfg.horizon:
                    break
                d = rng.uniform(*cfg.outage_duration)
                starts.append(t)
                ends.append(t + d)
                levels.append(int(rng.integers(0, cfg.n_sat_min_fix)))
                t += d
        self.outage_starts = np.array(starts)
        self.outage_ends = np.array(ends)
        self._outage_levels = levels

    def _outage(self, t: float):
        i = int(np.searchsorted(self.outage_starts, t, side="right")) - 1
        if i >= 0 and t < self.outage_ends[i]:
            return self._outage_levels[i]
        return None

    def n_sat(self, t: float) -> int:
        """Visible satellites at time t."""
        lvl = self._outage(t)
        if lvl is not None:
            return lvl
        s = float(np.dot(self._ns_a, np.sin(self._ns_w * t + self._ns_p)))
        n = int(round(self.cfg.n_sat_mean + self.cfg.n_sat_amp * s))
        return max(0, min(self.cfg.n_sat_max, n))

    def bias(self, t: float) -> np.ndarray:
        """Slowly varying position bias (2,) in metres."""
        return self.cfg.bias_amp * np.sum(self._b_a * np.sin(self._b_w * t + self._b_p), axis=1)

    def sigmas(self, n_sat: int):
        """(sigma_xy, sigma_theta) growing as N_sat falls (inverse proportional)."""
        n = max(int(n_sat), 1)
        f = self.cfg.n_ref / n
        return self.cfg.sigma_xy_ref * f, self.cfg.sigma_theta_ref * f

    def fix_index(self, t: float) -> int:
        return int(math.floor(t * self.cfg.rate + 1e-9))

    def fix(self, pose, t: float, n) -> np.ndarray:
        """Fix vector [x, y, theta, n_sat, valid, R_xx, R_yy, R_tt, t_fix] for the epoch containing
        t; ``n`` are 3 standard normals. With N_sat < n_sat_min_fix: valid = 0 and the position
        entries are NaN."""
        j = self.fix_index(t)
        t_fix = j / self.cfg.rate
        ns = self.n_sat(t_fix)
        sxy, sth = self.sigmas(ns)
        R = (sxy * sxy, sxy * sxy, sth * sth)
        if ns < self.cfg.n_sat_min_fix:
            return np.array((math.nan, math.nan, math.nan, float(ns), 0.0) + R + (t_fix,))
        b = self.bias(t_fix)
        return np.array((pose[0] + b[0] + sxy * n[0], pose[1] + b[1] + sxy * n[1],
                         pose[2] + sth * n[2], float(ns), 1.0) + R + (t_fix,))
