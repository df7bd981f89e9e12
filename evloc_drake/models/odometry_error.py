"""Odometry error model of the NXT robots: the pose covariance that grows with distance and turning.

A step's motion is an arc: distance ``ds`` and heading change ``dth`` measured by the encoders;
the pose advances by (3.11) ``x += ds cos(theta + dth/2)``, ``y += ds sin(theta + dth/2)``,
``theta += dth``. Two kinds of error (Borenstein & Feng 1996; Chong & Kleeman 1997, "Accurate
odometry and error modelling for a mobile robot", ICRA):

* **non-systematic** (slip, floor, backlash): independent per step, each wheel's distance variance
  proportional to the distance it rolls, ``k_wheel |ds_wheel|`` (Chong & Kleeman's model); for the
  Ackermann robot a white steering-angle noise ``sigma_steer`` as well;
* **systematic** (calibration, the [121] method is never perfect): the relative errors of the wheel
  radius ``eps_r`` and of the track / wheelbase ``eps_b``, and for the Ackermann robot a
  steering offset ``phi_0``. They are constant over a run, so their effect on the pose is fully
  correlated between steps: the error grows with distance, not with its square root. They are
  carried as *consider* parameters (Schmidt-Kalman filter, Schmidt 1966): the pose's sensitivity
  ``S = d pose / d c`` to the calibration vector ``c ~ N(0, diag(sigma_c^2))`` is propagated, and
  the pose covariance is ``P = P_white + S Sigma_c S^T``.

The encoder quantisation (one count = 2 pi r / 360 = 0.49 mm of wheel travel) does *not*
accumulate in the pose: the count is a floor of the total wheel angle, so its errors telescope
over steps (the pose error it causes stays below one count). It is a velocity measurement noise,
``encoder_speed_variance`` = (q / Ts)^2 / 6 (the difference of two uniform rounding errors), not a
process noise.

The accelerometers do not telescope. The local KF predicts its velocity with them, ``x_v += B_v u``
(3.23)/(3.52), and corrects it with the encoders, gyro and compass: in steady state its corrected velocity
is ``(I - K H)`` times the accelerometer-integrated prediction plus ``K z`` (5.45), so the input's white
noise and bias reach the velocity with the DC gain ``G_u = (K H)^-1 (I - K H) B_v`` (:func:`local_input_gains`;
about 3.5 Ts for the differential speed with Table 8.1's Q_v and R_v_enc) and then the pose, step after step.
The measurements' DC gains sum to one (their shares, :func:`fused_yaw_weights`); the input's is what the
encoder error model alone leaves out. :func:`accelerometer_terms` gives its white ``(ds, dth)`` covariance
per step and the column of a residual accelerometer bias (a consider parameter).

:func:`step_noise` gives, for one step, the pose Jacobian ``A``, the white increment covariance
``Q_white`` and the calibration sensitivity ``J_c``; :class:`ConsiderOdometry` propagates
``(P, S)`` and returns the step's process noise ``Q = P_k - A P_{k-1} A^T`` that a filter adds.
Numbers (not in the thesis): the defaults below are priors for a LEGO wheel on a lab floor
(k_wheel 1e-5 m: 3 mm of wheel-travel std per metre rolled) and the library's default calibration
errors (radius 1 %, track 2 %, ``RobotConfig``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["WHEEL_SLIP_PRIOR", "DifferentialOdometryError", "AckermannOdometryError", "arc_jacobians", "step_noise", "fused_yaw_weights",
           "ConsiderOdometry", "encoder_speed_variance", "heading_second_order", "local_input_gains",
           "decoupled_input_gain", "decoupled_accelerometer_terms", "accelerometer_terms",
           "accelerometer_input_statistics"]


#: the filter's prior of the non-systematic wheel slip k_wheel [m]: wheel-distance variance per metre rolled
#: (3 mm std per metre: a LEGO rubber tyre on a lab floor); the consistency benchmark's robots slip by it
WHEEL_SLIP_PRIOR = 1e-5


def encoder_speed_variance(wheel_radius: float, Ts: float, counts_per_rev: int = 360) -> float:
    """Variance of one wheel's speed from a count difference: (q/Ts)^2/6 with q = 2 pi r / cpr."""
    q = 2.0 * math.pi * wheel_radius / counts_per_rev
    return (q / Ts) ** 2 / 6.0


def local_input_gains(Q_v, R_v, H_v, B_v, tol: float = 1e-14, max_iter: int = 100000) -> np.ndarray:
    """``G_u`` (nv x nu): the DC gain of the local KF's input ``u`` into its corrected velocity x_v.

    The local KF of the cascades (5.45) is ``x^-_k = x^+_{k-1} + B_v u_k``, ``x^+_k = (I - K H) x^-_k + K z_k``
    (A_v = I). Its steady-state gain follows from the Riccati recursion ``P^- = P^+ + Q_v``,
    ``P^+ = (P^-^-1 + H^T R^-1 H)^-1`` (iterated to convergence). A constant input error ``du`` then moves
    x^+ by ``(K H)^-1 (I - K H) B_v du``, and a white one moves the integrated x^+ by the same gain per step
    at frequencies well below the filter's bandwidth, which the pose integrates. ``I - K H = P^+ (P^-)^-1``
    and ``K H = P^+ H^T R^-1 H`` in the information form.

    Decoupled channels (Q_v, B_v and ``J = H^T R^-1 H`` diagonal, as KF2s4m/KF2e4m with a diagonal R_v) have
    the closed form ``P^-_i = (Q_i + sqrt(Q_i^2 + 4 Q_i / J_i)) / 2``, ``G_ii = B_ii / (P^-_i J_i)`` (the
    adaptive R_v recomputes it every step); otherwise the recursion is iterated."""
    Q = np.atleast_2d(np.asarray(Q_v, dtype=float))
    R = np.asarray(R_v, dtype=float)
    R = np.diag(R) if R.ndim == 1 else R
    H = np.asarray(H_v, dtype=float)
    B = np.asarray(B_v, dtype=float)
    J = H.T @ np.linalg.solve(R, H)
    diag = lambda M: not np.any(M - np.diag(np.diag(M)))    # noqa: E731
    q, j = np.diag(Q), np.diag(J)
    if diag(Q) and diag(J) and diag(B) and np.all(q > 0.0) and np.all(j > 0.0):
        return np.diag([decoupled_input_gain(qi, ji, bi) for qi, ji, bi in zip(q.tolist(), j.tolist(),
                                                                                np.diag(B).tolist())])
    P = Q.copy()
    for _ in range(max_iter):
        Pn = np.linalg.inv(np.linalg.inv(P + Q) + J)
        if np.max(np.abs(Pn - P)) <= tol * max(1.0, float(np.max(np.abs(Pn)))):
            P = Pn
            break
        P = Pn
    KH = P @ J
    I_KH = P @ np.linalg.inv(P + Q)
    return np.linalg.solve(KH, I_KH @ B)


def decoupled_input_gain(q: float, j: float, b: float) -> float:
    """One decoupled channel's ``G_ii`` of :func:`local_input_gains` (floats): ``P^- = (q + sqrt(q^2 +
    4 q / j)) / 2``, ``G = b / (P^- j)``, with ``q = Q_ii``, ``j = (H^T R^-1 H)_ii``, ``b = B_ii``."""
    pm = 0.5 * (q + math.sqrt(q * q + 4.0 * q / j))
    return b / (pm * j)


def decoupled_accelerometer_terms(h_rows, r, q, b, sigma_u, b_u, Ts: float):
    """:func:`accelerometer_terms` of :func:`local_input_gains` for decoupled channels, in floats (the
    adaptive R_v recomputes it every step): ``h_rows`` the rows of H_v, ``r`` the diagonal of R_v, ``q``,
    ``b``, ``sigma_u`` the diagonals of Q_v, B_v and Sigma_u, ``b_u`` the bias response."""
    G = [decoupled_input_gain(q[i], sum(h[i] * h[i] / ri for h, ri in zip(h_rows, r)), b[i]) for i in range(2)]
    white = (Ts * Ts * G[0] * G[0] * sigma_u[0], 0.0, Ts * Ts * G[1] * G[1] * sigma_u[1])
    return white, (-Ts * G[0] * b_u[0], -Ts * G[1] * b_u[1])


def accelerometer_input_statistics(kind: str, axis_variance: float, gamma: float = 0.5, lam: float = 0.0):
    """``(Sigma_u, b_u)``: the white covariance (2x2) of the local KF's input per sample for a white noise of
    ``axis_variance`` [(m/s^2)^2] on every accelerometer axis, and the input's response to a residual bias
    common to the axes (per m/s^2 of it).

    Differential (3.22): ``u = (gamma (a_R + a_L), lam gamma (a_R - a_L))``: ``Sigma_u = 2 axis_variance
    diag(gamma^2, lam^2 gamma^2)``, ``b_u = (2 gamma, 0)``. Ackermann no slip: ``u = (u1, u3) =
    (a_fx + a_rx, a_fy - a_ry)`` (L3313-3323; B_v holds lambda_a, lambda_alpha_gamma): ``Sigma_u = 2
    axis_variance I``, ``b_u = (2, 0)``. A bias common to the axes cancels in the difference channel."""
    v = float(axis_variance)
    if kind == "differential":
        return np.diag((2.0 * v * gamma * gamma, 2.0 * v * (lam * gamma) ** 2)), np.array((2.0 * gamma, 0.0))
    return np.diag((2.0 * v, 2.0 * v)), np.array((2.0, 0.0))


def accelerometer_terms(G_u, Sigma_u, b_u, Ts: float):
    """``((w00, w01, w11), (c_ds, c_dth))``: the white covariance of one step's ``(ds, dth)`` from the
    accelerometers, ``Ts^2 G_u Sigma_u G_u^T`` (the step integrates the velocity over Ts), and the step's
    sensitivity to the common bias, ``-Ts G_u b_u`` (the estimate runs ahead of the truth by it)."""
    G = np.asarray(G_u, dtype=float)
    W = Ts * Ts * G @ np.asarray(Sigma_u, dtype=float) @ G.T
    c = -Ts * G @ np.asarray(b_u, dtype=float)
    return (float(W[0, 0]), float(0.5 * (W[0, 1] + W[1, 0])), float(W[1, 1])), (float(c[0]), float(c[1]))


def heading_second_order(lever):
    """``(dp, T)``: the second-order moments of the dead-reckoned position that the linear covariance
    propagation leaves out, from the lever ``u = sum_k Var(e_k) d_k`` (2) of the steps since the last fix.

    The position integrates the heading nonlinearly: ``p = p_0 + sum_k Rot(e_k) d_k`` for the steps
    ``d_k`` (world frame, at the estimated heading) and the heading errors ``e_k``; to second order
    ``Rot(e) d = d + e J d - (e^2 / 2) d`` (J the 90-degree rotation). The linear filter keeps the
    first-order term. The second-order term (the second-order EKF's ``1/2 tr(f_xx P)`` of each step,
    Bar-Shalom, Li & Kirubarajan 2001, §10.3.2, summed over the steps) has

    * the mean ``E[p - p^] = -1/2 sum_k Var(e_k) d_k = dp = -u/2`` (exact to second order);
    * the covariance ``1/4 sum_jk Cov(e_j^2, e_k^2) d_j d_k^T = 1/2 sum_jk Cov(e_j, e_k)^2 d_j d_k^T``
      (Gaussian errors), approximated by ``T = 1/2 u u^T``: exact for a heading error common to the steps
      (an initial heading error, a gyro bias, a calibration error), up to 3/2 of the true term for a
      random-walk heading on a straight leg, but below it (1.3-4x in trace, review) for a random-walk heading
      on a path that turns back on itself (square, out-and-back), where the steps' terms cancel in u. The per-step terms alone
      (``1/2 sum_k Var(e_k)^2 d_k d_k^T``) would miss the steps' cross terms, which dominate.

    They lie along the displacement, where the linear P only holds the along-track odometry error: at
    sigma_theta 0.3 rad over a 6-m leg (u = 0.54 m rad^2) T is 0.15 m^2 against the linear 0.04 m^2.
    Negligible when the heading is known well between fixes (a camera fix with heading every few seconds)."""
    u = np.asarray(lever, dtype=float).reshape(2)
    return -0.5 * u, 0.5 * np.outer(u, u)


def arc_jacobians(theta: float, ds: float, dth: float):
    """``(A, G)`` of the (3.11) pose increment: ``A = d pose_k / d pose_{k-1}`` (3x3) and
    ``G = d pose_k / d (ds, dth)`` (3x2)."""
    m = theta + 0.5 * dth
    c, s = math.cos(m), math.sin(m)
    A = np.array(((1.0, 0.0, -ds * s), (0.0, 1.0, ds * c), (0.0, 0.0, 1.0)))
    G = np.array(((c, -0.5 * ds * s), (s, 0.5 * ds * c), (0.0, 1.0)))
    return A, G


@dataclass(frozen=True)
class DifferentialOdometryError:
    """Differential drive. Motion = measured wheel distances ``(ds_L, ds_R)`` of one step.

    ``k_wheel`` [m]: wheel-distance variance per metre rolled (non-systematic);
    ``sigma_radius``, ``sigma_track``: 1-sigma relative calibration errors of the (common) wheel
    radius and of the track, as the simulated robot has them (``EncoderConfig``: the robot converts
    counts with r (1 + eps_r) and b (1 + eps_b)). Calibration vector ``c = (eps_r, eps_b, b_g)``.

    For a filter that fuses the encoder yaw rate with other yaw-rate sensors, ``heading_weight`` is
    the encoder's share of the fused yaw rate (1: pure odometry) and ``gyro_weight`` the gyro's, whose
    residual bias ``b_g ~ N(0, gyro_bias_sigma^2)`` turns the heading by ``gyro_weight b_g Ts`` per
    step (:func:`fused_yaw_weights`). With ``gyro_bias_sigma = 0`` that column is zero.

    The white heading increment is the fused yaw rate's: the encoder's wheel noise enters with
    ``heading_weight^2`` (the gyro sees the true turn, so a wheel's slip reaches the fused heading only
    through the encoder's share), the gyro's white rate noise ``gyro_noise_sigma`` [rad/s per sample]
    with ``(gyro_weight gyro_noise_sigma Ts)^2``. The compass's yaw rate is a difference of absolute
    readings: its noise telescopes like the encoder counts and adds nothing.

    The accelerometers' share (:func:`accelerometer_terms`): ``accel_white`` ``(w00, w01, w11)`` is added to
    the step's white ``(ds, dth)`` covariance, ``accel_bias_column`` is the step's sensitivity to a residual
    accelerometer bias ``b_a ~ N(0, accel_bias_sigma^2)``, the last calibration parameter (zero: no column)."""
    track: float = 0.148
    k_wheel: float = 1e-5
    sigma_radius: float = 0.01
    sigma_track: float = 0.02
    heading_weight: float = 1.0
    gyro_weight: float = 0.0
    gyro_bias_sigma: float = 0.0
    gyro_noise_sigma: float = 0.0
    Ts: float = 0.05
    accel_white: tuple = (0.0, 0.0, 0.0)
    accel_bias_column: tuple = (0.0, 0.0)
    accel_bias_sigma: float = 0.0

    @property
    def sigma_c(self) -> np.ndarray:
        return np.array((self.sigma_radius, self.sigma_track, self.gyro_bias_sigma, self.accel_bias_sigma))

    def arc(self, motion):
        ds_L, ds_R = float(motion[0]), float(motion[1])
        return 0.5 * (ds_L + ds_R), (ds_R - ds_L) / self.track

    def white(self, motion) -> np.ndarray:
        """2x2 covariance of the measured ``(ds, dth)`` from independent wheel noise."""
        w00, w01, w11 = self.white_floats(float(motion[0]), float(motion[1]))
        return np.array(((w00, w01), (w01, w11)))

    def white_floats(self, ds_L, ds_R):
        """:meth:`white` as ``(w00, w01, w11)`` floats (hot path)."""
        k, b, w = self.k_wheel, self.track, self.heading_weight
        vl, vr = k * abs(ds_L), k * abs(ds_R)
        g = self.gyro_weight * self.gyro_noise_sigma * self.Ts
        a00, a01, a11 = self.accel_white
        return 0.25 * (vl + vr) + a00, w * 0.5 * (vr - vl) / b + a01, w * w * (vl + vr) / (b * b) + g * g + a11

    def encoder_yaw_rate_variance(self, motion, wheel_speed_variance: float = 0.0) -> float:
        """Variance [(rad/s)^2] of the encoders' yaw rate against the true one in a step of ``motion``,
        what does not come from the gyro: each wheel's slip ``k_wheel |ds_wheel|`` (the gyro sees the
        slip's turn, the encoders do not) and ``wheel_speed_variance``, the speed variance of each wheel's
        count rounding in the combination of step means used (``models.sensors.step_means_rounding_variance``).
        Weights as one encoder alone (``heading_weight`` 1)."""
        vl, vr = self.k_wheel * abs(float(motion[0])), self.k_wheel * abs(float(motion[1]))
        b2 = self.track * self.track
        return (vl + vr) / (b2 * self.Ts * self.Ts) + 2.0 * wheel_speed_variance / b2

    def calibration_floats(self, ds, dth):
        """:meth:`calibration` rows as two tuples (hot path)."""
        w = self.heading_weight
        c0, c1 = self.accel_bias_column
        return (-ds, 0.0, 0.0, c0), (-w * dth, w * dth, self.gyro_weight * self.Ts, c1)

    def calibration(self, motion) -> np.ndarray:
        """2 x 4 ``d (ds, dth)_true / d c``: true ds = ds_meas / (1 + eps_r),
        true dth = dth_meas (1 + eps_b) / (1 + eps_r), linearised at c = 0; the gyro bias; the accelerometer
        bias (``accel_bias_column``)."""
        return np.array(self.calibration_floats(*self.arc(motion)))


@dataclass(frozen=True)
class AckermannOdometryError:
    """Car-like robot. Motion = ``(ds, phi)``: rear-wheel distance of one step and steering angle;
    ``dth = ds tan(phi) / l`` (3.39).

    ``k_wheel`` [m]: rear-wheel distance variance per metre; ``sigma_steer`` [rad]: white steering
    noise per step; ``sigma_radius``, ``sigma_wheelbase``: relative calibration errors;
    ``sigma_steer_offset`` [rad]: constant steering offset. ``c = (eps_r, eps_l, phi_0, b_g, c_lat, k_slip,
    k_us, b_a)``; the accelerometers' terms (``accel_white``, ``accel_bias_column``, ``accel_bias_sigma``)
    as for the differential robot; ``heading_weight``, ``gyro_weight``, ``gyro_bias_sigma`` as for the differential robot.

    ``lateral_offset_sigma`` [m]: the no-slip model (3.52) moves the tracked point along the heading,
    but the body centre of a car-like robot also moves sideways by ``l_r dth`` in a turn (l_r: rear
    axle to the tracked point; kinematic bicycle) plus the tyres' side slip. That lateral offset is a
    further consider parameter with this 1-sigma (the rear-axle distance is a natural prior).

    The tyres (linear bicycle model, :class:`~evloc_drake.systems.plants.AckermannSlip`): the rear tyre's side
    slip moves the tracked point sideways by ``-k_slip v^2 w`` (its slip angle grows with the lateral
    acceleration v w), and understeer turns the robot slower than the steering says,
    ``w = w_kin / (1 + k_us v^2)``. Both grow with speed and steering; their coefficients are constant
    for a robot and unknown to the filter, so they are consider parameters too: ``sigma_side_slip``
    [s^2/m] (pose sensitivity ``-v^2 dth`` along the body y axis) and ``sigma_understeer`` [s^2/m^2]
    (heading sensitivity ``-heading_weight v^2 dth``: only the encoder's share of the fused yaw rate
    comes from the steering angle), with ``v = ds / Ts``.
    The white heading increment is weighted as for the differential robot: the encoder/steering part
    by ``heading_weight^2``, plus ``(gyro_weight gyro_noise_sigma Ts)^2``."""
    wheelbase: float = 0.167
    k_wheel: float = 1e-5
    sigma_steer: float = 0.005
    sigma_radius: float = 0.01
    sigma_wheelbase: float = 0.02
    sigma_steer_offset: float = 0.01
    heading_weight: float = 1.0
    gyro_weight: float = 0.0
    gyro_bias_sigma: float = 0.0
    gyro_noise_sigma: float = 0.0
    lateral_offset_sigma: float = 0.0
    sigma_side_slip: float = 0.0
    sigma_understeer: float = 0.0
    Ts: float = 0.05
    accel_white: tuple = (0.0, 0.0, 0.0)
    accel_bias_column: tuple = (0.0, 0.0)
    accel_bias_sigma: float = 0.0

    @property
    def sigma_c(self) -> np.ndarray:
        return np.array((self.sigma_radius, self.sigma_wheelbase, self.sigma_steer_offset, self.gyro_bias_sigma,
                         self.lateral_offset_sigma, self.sigma_side_slip, self.sigma_understeer,
                         self.accel_bias_sigma))

    def speed_squared(self, ds: float) -> float:
        v = ds / self.Ts
        return v * v

    def pose_sensitivity(self, theta: float, motion) -> np.ndarray:
        """3 x n_c direct pose-increment sensitivities along the body y axis at the midpoint heading: the
        lateral offset ``dth``, the side slip ``-v^2 dth``; zero for the other parameters."""
        ds, dth = self.arc(motion)
        m = theta + 0.5 * dth
        J = np.zeros((3, 8))
        J[0, 4], J[1, 4] = -math.sin(m) * dth, math.cos(m) * dth
        k = -self.speed_squared(ds) * dth
        J[0, 5], J[1, 5] = -math.sin(m) * k, math.cos(m) * k
        return J

    def arc(self, motion):
        ds, phi = float(motion[0]), float(motion[1])
        return ds, ds * math.tan(phi) / self.wheelbase

    def _dth_dphi(self, ds, phi):
        c = math.cos(phi)
        return ds / (self.wheelbase * c * c)

    def white_floats(self, ds, phi):
        vs = self.k_wheel * abs(ds)
        w = self.heading_weight
        g = math.tan(phi) / self.wheelbase          # d dth / d ds
        h = self._dth_dphi(ds, phi)                 # d dth / d phi
        gn = self.gyro_weight * self.gyro_noise_sigma * self.Ts
        a00, a01, a11 = self.accel_white
        return vs + a00, w * g * vs + a01, w * w * (g * g * vs + h * h * self.sigma_steer ** 2) + gn * gn + a11

    def encoder_yaw_rate_variance(self, motion, wheel_speed_variance: float = 0.0) -> float:
        """As :meth:`DifferentialOdometryError.encoder_yaw_rate_variance` for (3.39)'s ``w = v tan(phi) / l``:
        the rear wheel's slip and the steering noise, and the rear wheel's count rounding
        (``wheel_speed_variance``) through ``tan(phi) / l``."""
        ds, phi = float(motion[0]), float(motion[1])
        g = math.tan(phi) / self.wheelbase
        h = self._dth_dphi(ds, phi)
        white = g * g * self.k_wheel * abs(ds) + h * h * self.sigma_steer ** 2
        return white / (self.Ts * self.Ts) + g * g * wheel_speed_variance

    def calibration_floats(self, ds, dth, phi):
        w = self.heading_weight
        c0, c1 = self.accel_bias_column
        return ((-ds, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, c0),
                (-w * dth, w * dth, w * self._dth_dphi(ds, phi), self.gyro_weight * self.Ts, 0.0, 0.0,
                 -w * self.speed_squared(ds) * dth, c1))

    def white(self, motion) -> np.ndarray:
        """2x2 covariance of the fused ``(ds, dth)``'s independent errors."""
        w00, w01, w11 = self.white_floats(float(motion[0]), float(motion[1]))
        return np.array(((w00, w01), (w01, w11)))

    def calibration(self, motion) -> np.ndarray:
        """``d (ds, dth)_true / d c``: ds_true = ds/(1+eps_r), l_true = l/(1+eps_l) ... linearised:
        d ds = -ds eps_r; d dth = dth (eps_l - eps_r) + (d dth / d phi) phi_0 - v^2 dth k_us (the
        encoder-share weights as in :meth:`calibration_floats`)."""
        ds, phi = float(motion[0]), float(motion[1])
        return np.array(self.calibration_floats(ds, ds * math.tan(phi) / self.wheelbase, phi))


def fused_yaw_weights(R_v, yaw_rows=(1, 2, 3), encoder_row=1, gyro_row=2):
    """Shares ``(encoder, gyro)`` of the fused yaw rate for measurement variances ``R_v`` (diagonal or
    vector): inverse-variance weights over the yaw-rate rows of z_v (``[v_enc, w_enc, w_gyr, w_comp]``
    for KF2s4m/KF2e4m), what a Kalman filter with little yaw-rate process noise converges to."""
    r = np.asarray(R_v, dtype=float)
    r = np.diag(r) if r.ndim == 2 else r
    inv = {i: 1.0 / r[i] for i in yaw_rows}
    tot = sum(inv.values())
    return float(inv[encoder_row] / tot), float(inv[gyro_row] / tot)     # floats: the hot path's arithmetic


def step_noise(model, theta: float, motion):
    """One step of the odometry error model at heading ``theta`` (before the step).

    Returns ``(A, Q_white, J_c)``: the pose Jacobian, the 3x3 covariance of the step's independent
    errors ``G W G^T`` and the 3 x n_c sensitivity of the pose increment to the calibration
    vector ``G C``."""
    ds, dth = model.arc(motion)
    A, G = arc_jacobians(theta, ds, dth)
    Qw = G @ model.white(motion) @ G.T
    Jc = G @ model.calibration(motion)
    extra = getattr(model, "pose_sensitivity", None)
    if extra is not None:
        Jc = Jc + extra(theta, motion)
    return A, 0.5 * (Qw + Qw.T), Jc


class ConsiderOdometry:
    """Pose covariance of odometry with the calibration errors as consider parameters.

    State: ``P`` (3x3, the *total* pose covariance, what a filter holds) and ``S`` (3 x n_c, the
    pose's sensitivity to the calibration vector). :meth:`step` advances both and returns the
    process noise ``Q`` the filter adds on top of ``A P A^T`` this step (it grows with the distance
    travelled and with the turning since the last correction). After a Kalman correction with pose
    gain ``K`` (x+ = x + K (z - x) on the pose), :meth:`corrected` gives ``S+ = (I - K) S``; after a
    reset of the pose to a fix (eq. (8.2)), ``S = 0``.
    """

    def __init__(self, model):
        self.model = model
        self.Sigma_c = np.diag(np.asarray(model.sigma_c, dtype=float) ** 2)
        self.n_c = self.Sigma_c.shape[0]
        self._sig2 = [float(v) for v in np.diag(self.Sigma_c)]
        self._differential = isinstance(model, DifferentialOdometryError)
        self._no_lateral = (None,) * self.n_c

    def zero_sensitivity(self) -> np.ndarray:
        return np.zeros((3, self.n_c))

    def process_noise_floats(self, S, theta: float, motion):
        """:meth:`process_noise` in plain floats (the filter's hot path; equal to it to round-off).

        ``S``: 3 rows of n_c floats. Returns ``((q00, q01, q02, q11, q12, q22), S_next rows)``."""
        mdl = self.model
        a, b = float(motion[0]), float(motion[1])
        ds, dth = mdl.arc((a, b))
        m = theta + 0.5 * dth
        c, s = math.cos(m), math.sin(m)
        hs, hc = 0.5 * ds * s, 0.5 * ds * c
        w00, w01, w11 = mdl.white_floats(a, b)
        # G = [[c, -hs], [s, hc], [0, 1]]; Qw = G W G^T
        r00, r01 = c * w00 - hs * w01, c * w01 - hs * w11
        r10, r11 = s * w00 + hc * w01, s * w01 + hc * w11
        q0, q1, q2 = r00 * c - r01 * hs, r00 * s + r01 * hc, r01
        q3, q4, q5 = r10 * s + r11 * hc, r11, w11
        if self._differential:
            C0, C1 = mdl.calibration_floats(ds, dth)
            lats = self._no_lateral
        else:                     # direct sensitivities along body y: lateral offset (4), side slip (5)
            C0, C1 = mdl.calibration_floats(ds, dth, b)
            k = -mdl.speed_squared(ds) * dth
            lats = (None, None, None, None, (-s * dth, c * dth), (-s * k, c * k), None, None)
        a02, a12 = -2.0 * hs, 2.0 * hc            # A = [[1, 0, -ds s], [0, 1, ds c], [0, 0, 1]]
        S0, S1, S2 = S
        n0, n1, n2 = [], [], []
        for v, p0, p1, as2, c0, c1, lat in zip(self._sig2, S0, S1, S2, C0, C1, lats):
            as0 = p0 + a02 * as2
            as1 = p1 + a12 * as2
            j0 = c * c0 - hs * c1
            j1 = s * c0 + hc * c1
            if lat is not None:
                j0 += lat[0]
                j1 += lat[1]
            s0, s1, s2 = as0 + j0, as1 + j1, as2 + c1
            if v:
                q0 += v * (s0 * s0 - as0 * as0)
                q1 += v * (s0 * s1 - as0 * as1)
                q2 += v * (s0 * s2 - as0 * as2)
                q3 += v * (s1 * s1 - as1 * as1)
                q4 += v * (s1 * s2 - as1 * as2)
                q5 += v * (s2 * s2 - as2 * as2)
            n0.append(s0)
            n1.append(s1)
            n2.append(s2)
        return (q0, q1, q2, q3, q4, q5), [n0, n1, n2]

    def rewound(self, S_next, theta: float, motion):
        """The sensitivity one step earlier: ``S`` with ``process_noise_floats(S, theta, motion)`` giving
        ``S_next``, i.e. ``S = A^-1 (S_next - J_c)`` (A is the unit upper-triangular pose Jacobian, always
        invertible). A delayed fix fused at its capture instant needs ``S`` there (history replay)."""
        _, J = self.process_noise_floats(self._zero_rows(), theta, motion)
        ds, dth = self.model.arc((float(motion[0]), float(motion[1])))
        m = theta + 0.5 * dth
        a02, a12 = -ds * math.sin(m), ds * math.cos(m)
        s2 = [a - b for a, b in zip(S_next[2], J[2])]
        s0 = [a - b - a02 * c for a, b, c in zip(S_next[0], J[0], s2)]
        s1 = [a - b - a12 * c for a, b, c in zip(S_next[1], J[1], s2)]
        return [s0, s1, s2]

    def _zero_rows(self):
        return [[0.0] * self.n_c for _ in range(3)]

    def process_noise(self, S, theta: float, motion):
        """``(Q, S_next, A)`` for one step: ``Q = Q_white + S' Sigma S'^T - (A S) Sigma (A S)^T``
        with ``S' = A S + J_c`` (so ``A P A^T + Q`` is the consider-filter covariance)."""
        A, Qw, Jc = step_noise(self.model, theta, motion)
        AS = A @ S
        Sn = AS + Jc
        Q = Qw + Sn @ self.Sigma_c @ Sn.T - AS @ self.Sigma_c @ AS.T
        return 0.5 * (Q + Q.T), Sn, A

    def step(self, P, S, theta: float, motion):
        """``(P_next, S_next)`` after one step of the given motion."""
        Q, Sn, A = self.process_noise(S, theta, motion)
        Pn = A @ P @ A.T + Q
        return 0.5 * (Pn + Pn.T), Sn

    @staticmethod
    def corrected(S, K_p) -> np.ndarray:
        """Sensitivity after a pose correction with gain ``K_p`` (3x3): ``(I - K_p) S``."""
        return S - np.asarray(K_p) @ S

    def systematic_part(self, S) -> np.ndarray:
        """``S Sigma_c S^T``: the part of P due to the calibration errors."""
        return S @ self.Sigma_c @ S.T
