"""The accelerometers' share of the local KF's velocity in the odometry error model (models/odometry_error.py).

The local KF of KF2s4m predicts [v, w] with the accelerometers (3.23) and corrects them with the encoders,
gyro and compass (5.45); in steady state the input's error reaches the velocity with the DC gain
G_u = (K H)^-1 (I - K H) B_v (local_input_gains), and the pose integrates it. With every measurement exact,
the pose error comes from the accelerometers alone: a Monte Carlo over robots (a common residual bias drawn
per robot, white noise per axis) against the covariance the motion noise model predicts.
"""
import math

import numpy as np
import pytest

from evloc_drake.estimation.global_fusion import MotionNoiseKernel
from evloc_drake.estimation.qr_tables import default_qr
from evloc_drake.estimation.variants import make_filter
from evloc_drake.models import odometry_error as odo
from evloc_drake.models.params import DIFFERENTIAL_NXT

TS = 0.05
SIGMA_AXIS, SIGMA_BIAS = 0.05, 0.003        # per-axis white noise and common bias [m/s^2]
V, N_STEPS, N_RUNS = 0.1, 300, 400


def _kernel():
    qr = default_qr("KF2s4m")
    Q = np.array(qr["Q"], float)
    Q[:3, :3] = 0.0                          # no time-based pose floor: the pose error is the input's alone
    P0 = np.zeros((5, 5))
    return make_filter("KF2s4m", DIFFERENTIAL_NXT, TS, dict(qr, Q=Q, P0=P0)), P0


def test_steady_state_gain_matches_the_scalar_riccati_solution():
    k, _ = _kernel()
    G = odo.local_input_gains(np.asarray(k.Q)[3:, 3:], k.R_v, k.H_v, k.B_v)
    # the speed channel alone: P^- = (Q + sqrt(Q^2 + 4 Q R)) / 2, K = P^- / (P^- + R), G = Ts (1 - K) / K
    q, r = float(k.Q[3, 3]), float(k.R_v[0, 0])
    pm = 0.5 * (q + math.sqrt(q * q + 4.0 * q * r))
    K = pm / (pm + r)
    assert G[0, 0] == pytest.approx(TS * (1.0 - K) / K, rel=1e-9)
    assert G[0, 0] == pytest.approx(0.1766, abs=2e-4)          # about 3.5 Ts with Table 8.1's Q_v, R_v_enc
    assert abs(G[0, 1]) < 1e-12 and abs(G[1, 0]) < 1e-12


def _monte_carlo(seed=3):
    """The kernel's pose error after N_STEPS on a straight line, per robot (x along track, theta)."""
    k, P0 = _kernel()
    p = DIFFERENTIAL_NXT
    gam, lam = p.gamma, p.lam
    rng = np.random.default_rng(seed)
    errors = np.empty((N_RUNS, 2))
    z = [V, 0.0, 0.0, 0.0]                   # every measurement exact
    for m in range(N_RUNS):
        b = SIGMA_BIAS * rng.standard_normal()
        n = SIGMA_AXIS * rng.standard_normal((N_STEPS, 2))
        x = np.array((0.0, 0.0, 0.0, V, 0.0))
        P = P0
        for j in range(N_STEPS):
            aL, aR = b + n[j, 0], b + n[j, 1]            # the true acceleration is 0
            u = (gam * (aR + aL), lam * gam * (aR - aL))  # (3.22)
            x, P = k.local_step(x, P, u, z)
        errors[m] = (x[0] - V * TS * N_STEPS, x[2])
    return errors


def _model_covariance(accelerometers=True, bias=True):
    k, P0 = _kernel()
    em = odo.DifferentialOdometryError(k_wheel=0.0, sigma_radius=0.0, sigma_track=0.0, Ts=TS,
                                       accel_bias_sigma=SIGMA_BIAS if bias else 0.0)
    acc = odo.accelerometer_input_statistics("differential", SIGMA_AXIS ** 2, DIFFERENTIAL_NXT.gamma,
                                             DIFFERENTIAL_NXT.lam) if accelerometers else None
    mk = MotionNoiseKernel(k, em, accelerometers=acc)
    x, P = np.array((0.0, 0.0, 0.0, V, 0.0)), P0
    for _ in range(N_STEPS):
        x, P = mk.local_step(x, P, (0.0, 0.0), [V, 0.0, 0.0, 0.0])
    return np.asarray(P)


@pytest.fixture(scope="module")
def errors():
    return _monte_carlo()


def test_distance_and_heading_variance_match_the_model(errors):
    P = _model_covariance()
    var_x, var_th = np.var(errors[:, 0]), np.var(errors[:, 1])
    # 400 robots: the variance estimates are within about 2 x 7 % of the truth
    assert var_x == pytest.approx(P[0, 0], rel=0.2)
    assert var_th == pytest.approx(P[2, 2], rel=0.2)
    # magnitudes (N Ts G sigma terms, by hand): along track 2.9e-5 m^2 white + 6.3e-5 m^2 bias; heading 1.2e-4 rad^2
    assert P[0, 0] == pytest.approx(9.2e-5, rel=0.1)
    assert P[2, 2] == pytest.approx(1.15e-4, rel=0.1)


def test_without_the_terms_the_model_misses_most_of_the_error(errors):
    var_x = np.var(errors[:, 0])
    assert _model_covariance(accelerometers=False, bias=False)[0, 0] < 0.01 * var_x
    assert _model_covariance(bias=False)[0, 0] < 0.5 * var_x       # the white part alone: a third


def test_closed_form_equals_the_riccati_iteration_and_the_adapted_path():
    k, _ = _kernel()
    Q = np.asarray(k.Q)[3:, 3:]
    G = odo.local_input_gains(Q, k.R_v, k.H_v, k.B_v)
    R = np.asarray(k.R_v).copy()
    R[0, 1] = R[1, 0] = 1e-12                  # not diagonal: the iterated recursion
    assert np.allclose(odo.local_input_gains(Q, R, k.H_v, k.B_v), G, rtol=1e-6, atol=1e-9)
    # the wrapper's float path (used when the adaptive R_v changes) equals the numpy one
    acc = odo.accelerometer_input_statistics("differential", SIGMA_AXIS ** 2, DIFFERENTIAL_NXT.gamma,
                                             DIFFERENTIAL_NXT.lam)
    mk = MotionNoiseKernel(k, odo.DifferentialOdometryError(Ts=TS, accel_bias_sigma=SIGMA_BIAS), accelerometers=acc)
    r = np.array((0.002, 0.06, 0.06, 0.3))
    em = mk._with_accelerometers(mk.error_model, np.diag(r))
    white, column = odo.accelerometer_terms(odo.local_input_gains(Q, np.diag(r), k.H_v, k.B_v), acc[0], acc[1], TS)
    assert np.allclose(em.accel_white, white, rtol=1e-9, atol=0.0) and np.allclose(em.accel_bias_column, column)
    assert em.accel_white[2] > 1.5 * mk.error_model.accel_white[2]     # less weight on the yaw-rate sensors
