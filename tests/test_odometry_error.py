"""Odometry error model (models/odometry_error.py) against a Monte Carlo of the same error model."""
import math

import numpy as np
import pytest

from evloc_drake.models.odometry_error import (AckermannOdometryError, ConsiderOdometry,
                                               DifferentialOdometryError, encoder_speed_variance,
                                               step_noise)

N_RUNS = 4000


def _square_wheels(n_side=60, n_turn=20, track=0.148, ds=0.007):
    """Measured (ds_L, ds_R) per step: straight, 90 deg turn in place + forward arc, twice."""
    steps = []
    for _ in range(2):
        steps += [(ds, ds)] * n_side
        dth = (math.pi / 2) / n_turn
        steps += [(ds - 0.5 * track * dth, ds + 0.5 * track * dth)] * n_turn
    return np.array(steps)


def _propagate(model, motions, theta0=0.0, corrections=None, R=None):
    co = ConsiderOdometry(model)
    P, S, th = np.zeros((3, 3)), co.zero_sensitivity(), theta0
    for k, m in enumerate(motions):
        P, S = co.step(P, S, th, m)
        th += model.arc(m)[1]
        if corrections and k in corrections:
            K = P @ np.linalg.inv(P + R)
            P = (np.eye(3) - K) @ P
            S = co.corrected(S, K)
    return P, co, S


def _mc_differential(model, motions, seed=1, corrections=None, R=None):
    rng = np.random.default_rng(seed)
    b = model.track
    er = rng.normal(0, model.sigma_radius, N_RUNS)
    eb = rng.normal(0, model.sigma_track, N_RUNS)
    b_true = b / (1 + eb)
    est = np.zeros((N_RUNS, 3))
    tru = np.zeros((N_RUNS, 3))
    for k, (dl, dr) in enumerate(motions):
        # the robot's odometry from the measured wheel distances and its assumed track
        ds, dth = 0.5 * (dl + dr), (dr - dl) / b
        m = est[:, 2] + 0.5 * dth
        est = est + np.column_stack([ds * np.cos(m), ds * np.sin(m), np.full(N_RUNS, dth)])
        # the truth: calibration error and per-wheel noise of variance k |ds|
        tl = dl / (1 + er) + rng.normal(0, 1, N_RUNS) * math.sqrt(model.k_wheel * abs(dl))
        trr = dr / (1 + er) + rng.normal(0, 1, N_RUNS) * math.sqrt(model.k_wheel * abs(dr))
        tds, tdth = 0.5 * (tl + trr), (trr - tl) / b_true
        m = tru[:, 2] + 0.5 * tdth
        tru = tru + np.column_stack([tds * np.cos(m), tds * np.sin(m), tdth])
        if corrections and k in corrections:
            # exact pose fix with noise R, gain from the model's covariance at this step
            Pk = corrections[k]
            K = Pk @ np.linalg.inv(Pk + R)
            z = tru + rng.multivariate_normal(np.zeros(3), R, N_RUNS)
            est = est + (z - est) @ K.T
    err = tru - est
    return np.cov(err.T)


def _rel(A, B):
    return np.linalg.norm(A - B) / np.linalg.norm(B)


def test_differential_covariance_matches_monte_carlo():
    model = DifferentialOdometryError()
    motions = _square_wheels()
    P, co, S = _propagate(model, motions)
    C = _mc_differential(model, motions)
    assert _rel(P, C) < 0.06
    np.testing.assert_allclose(np.diag(P), np.diag(C), rtol=0.08)
    # the calibration errors dominate: a white-only model is far too confident (the test can fail)
    P_white = P - co.systematic_part(S)
    assert np.trace(P_white[:2, :2]) < 0.5 * np.trace(C[:2, :2])
    # magnitude: ~1.5 m of travel with 1 % radius and 2 % track errors -> cm-level position std
    assert 0.005 < math.sqrt(P[0, 0] + P[1, 1]) < 0.2


def test_consider_correction_matches_monte_carlo():
    """After Kalman pose fixes, S+ = (I - K) S keeps the covariance right (S = 0 would not)."""
    model = DifferentialOdometryError()
    motions = _square_wheels()
    R = np.diag([1e-4, 1e-4, 2e-3])           # fixes about as uncertain as the pose: K ~ 0.5
    ks = (59, 109)
    # the gains the propagated model would use at the fix steps
    co = ConsiderOdometry(model)
    P, S, th, Pfix = np.zeros((3, 3)), co.zero_sensitivity(), 0.0, {}
    for k, m in enumerate(motions):
        P, S = co.step(P, S, th, m)
        th += model.arc(m)[1]
        if k in ks:
            Pfix[k] = P.copy()
            K = P @ np.linalg.inv(P + R)
            P = (np.eye(3) - K) @ P
            S = co.corrected(S, K)
    C = _mc_differential(model, motions, corrections=Pfix, R=R)
    assert _rel(P, C) < 0.08
    # dropping the consider update (S = 0 after each fix) under-predicts the growth after it
    co2 = ConsiderOdometry(model)
    P2, S2, th = np.zeros((3, 3)), co2.zero_sensitivity(), 0.0
    for k, m in enumerate(motions):
        P2, S2 = co2.step(P2, S2, th, m)
        th += model.arc(m)[1]
        if k in ks:
            K = P2 @ np.linalg.inv(P2 + R)
            P2 = (np.eye(3) - K) @ P2
            S2 = np.zeros_like(S2)
    assert _rel(P2, C) > 0.15


def test_ackermann_covariance_matches_monte_carlo():
    model = AckermannOdometryError(lateral_offset_sigma=0.05)
    rng = np.random.default_rng(2)
    steps = [(0.007, 0.0)] * 80 + [(0.007, 0.35)] * 60 + [(0.007, -0.2)] * 60
    P, co, S = _propagate(model, steps)
    l = model.wheelbase
    er = rng.normal(0, model.sigma_radius, N_RUNS)
    el = rng.normal(0, model.sigma_wheelbase, N_RUNS)
    p0 = rng.normal(0, model.sigma_steer_offset, N_RUNS)
    lat = rng.normal(0, model.lateral_offset_sigma, N_RUNS)       # sideways motion lat * dth in turns
    est, tru = np.zeros((N_RUNS, 3)), np.zeros((N_RUNS, 3))
    for ds, phi in steps:
        dth = ds * math.tan(phi) / l
        m = est[:, 2] + 0.5 * dth
        est = est + np.column_stack([ds * np.cos(m), ds * np.sin(m), np.full(N_RUNS, dth)])
        tds = ds / (1 + er) + rng.normal(0, 1, N_RUNS) * math.sqrt(model.k_wheel * ds)
        tphi = phi + p0 + rng.normal(0, model.sigma_steer, N_RUNS)
        tdth = tds * np.tan(tphi) / (l / (1 + el))
        m = tru[:, 2] + 0.5 * tdth
        tru = tru + np.column_stack([tds * np.cos(m) - lat * tdth * np.sin(m), tds * np.sin(m) + lat * tdth * np.cos(m),
                                     tdth])
    C = np.cov((tru - est).T)
    assert _rel(P, C) < 0.06
    np.testing.assert_allclose(np.diag(P), np.diag(C), rtol=0.08)


def test_ackermann_tyre_side_slip_and_understeer_match_monte_carlo():
    """The tyre terms of the bicycle model (systems/plants.py AckermannSlip): the tracked point moves
    sideways by -k_slip v^2 dth and the robot turns by dth_kin / (1 + k_us v^2); both coefficients drawn
    from the model's priors. Weaving at 0.4 m/s (v^2 = 0.16), as the robot does at speed."""
    model = AckermannOdometryError(sigma_radius=0.0, sigma_wheelbase=0.0, sigma_steer_offset=0.0, sigma_steer=0.0,
                                   k_wheel=0.0, sigma_side_slip=0.3, sigma_understeer=0.5)
    ds = 0.02                                     # v = ds / Ts = 0.4 m/s
    steps = ([(ds, 0.35)] * 30 + [(ds, -0.35)] * 30) * 3 + [(ds, 0.3)] * 60
    P, _, _ = _propagate(model, steps)
    rng = np.random.default_rng(4)
    k_slip = rng.normal(0, model.sigma_side_slip, N_RUNS)
    k_us = rng.normal(0, model.sigma_understeer, N_RUNS)
    l, v2 = model.wheelbase, (ds / model.Ts) ** 2
    est, tru = np.zeros((N_RUNS, 3)), np.zeros((N_RUNS, 3))
    for d, phi in steps:
        dth = d * math.tan(phi) / l
        m = est[:, 2] + 0.5 * dth
        est = est + np.column_stack([d * np.cos(m), d * np.sin(m), np.full(N_RUNS, dth)])
        tdth = dth / (1.0 + k_us * v2)
        lat = -k_slip * v2 * tdth                 # sideways displacement of the tracked point this step
        m = tru[:, 2] + 0.5 * tdth
        tru = tru + np.column_stack([d * np.cos(m) - lat * np.sin(m), d * np.sin(m) + lat * np.cos(m), tdth])
    C = np.cov((tru - est).T)
    assert C[2, 2] > 1e-3 and C[0, 0] + C[1, 1] > 1e-4        # both terms are visible at this speed
    assert _rel(P, C) < 0.06
    np.testing.assert_allclose(np.diag(P), np.diag(C), rtol=0.08)
    # neither term at standstill or on a straight line: they grow with speed and steering
    P_straight, _, _ = _propagate(model, [(ds, 0.0)] * 200)
    assert np.abs(P_straight).max() == 0.0


def test_noise_grows_with_distance_and_turning_not_time():
    model = DifferentialOdometryError()
    co = ConsiderOdometry(model)
    S = co.zero_sensitivity()
    Q0, _, _ = co.process_noise(S, 0.3, (0.0, 0.0))
    np.testing.assert_array_equal(Q0, np.zeros((3, 3)))          # standing still: no growth
    Q1, _, _ = co.process_noise(S, 0.3, (0.007, 0.007))
    Q2, _, _ = co.process_noise(S, 0.3, (0.014, 0.014))
    assert Q2[0, 0] + Q2[1, 1] > 1.9 * (Q1[0, 0] + Q1[1, 1])
    Qt, _, _ = co.process_noise(S, 0.3, (-0.005, 0.005))          # turning in place
    dth = 0.01 / 0.148
    white = 1e-5 * 0.01 / 0.148 ** 2                                # (k 0.005 + k 0.005) / b^2
    np.testing.assert_allclose(Qt[2, 2], white + dth ** 2 * (0.01 ** 2 + 0.02 ** 2), rtol=1e-12)
    _, Qw, _ = step_noise(model, 0.0, (0.01, 0.01))
    # straight 1 cm: ds variance k * 1 cm / 2 (two wheels averaged), heading 2 k ds / b^2, lateral
    # (ds/2)^2 times the heading variance (the midpoint heading of (3.11))
    vth = 2 * 1e-5 * 0.01 / 0.148 ** 2
    np.testing.assert_allclose(np.diag(Qw), [0.5 * 1e-5 * 0.01, 0.005 ** 2 * vth, vth],
                               rtol=1e-12, atol=1e-15)


def test_encoder_quantisation_is_a_speed_noise_not_a_pose_drift():
    r, Ts, cpr = 0.028, 0.05, 360
    rng = np.random.default_rng(0)
    angle = np.cumsum(rng.uniform(4.0, 6.0, 20001)) * Ts                   # wheel angle [rad]
    counts = np.floor(angle * cpr / (2 * math.pi))
    speed = np.diff(counts) * (2 * math.pi / cpr) * r / Ts
    true_speed = np.diff(angle) * r / Ts
    q = 2 * math.pi * r / cpr
    assert np.var(speed - true_speed) == pytest.approx(encoder_speed_variance(r, Ts, cpr), rel=0.05)
    # summed over 20 000 steps the distance error stays within one count
    assert abs(np.sum(speed - true_speed) * Ts) <= q + 1e-12


def test_fused_yaw_weights_and_gyro_bias_column():
    from evloc_drake.models.odometry_error import fused_yaw_weights
    w_enc, w_gyr = fused_yaw_weights([0.004, 0.015, 0.023, 0.088])      # KF2s4m's R_v
    inv = np.array([1 / 0.015, 1 / 0.023, 1 / 0.088])
    assert w_enc == pytest.approx(inv[0] / inv.sum()) and w_gyr == pytest.approx(inv[1] / inv.sum())
    # straight line, no wheel noise: the heading variance is (w_g sigma_bg N Ts)^2 exactly
    model = DifferentialOdometryError(k_wheel=0.0, sigma_radius=0.0, sigma_track=0.0, heading_weight=w_enc,
                                      gyro_weight=w_gyr, gyro_bias_sigma=0.001)
    P, co, S = _propagate(model, [(0.007, 0.007)] * 400)
    assert P[2, 2] == pytest.approx((w_gyr * 0.001 * 400 * 0.05) ** 2, rel=1e-9)
    # standing still, the gyro bias still turns the heading (a time-based error, as it should be)
    P0, _, _ = _propagate(model, [(0.0, 0.0)] * 400)
    assert P0[2, 2] == pytest.approx(P[2, 2], rel=1e-9) and P0[0, 0] == 0.0


@pytest.mark.parametrize("model, motions", [
    (DifferentialOdometryError(heading_weight=0.55, gyro_weight=0.36, gyro_bias_sigma=0.001),
     [(0.007, 0.007), (0.0, 0.01), (-0.003, 0.008), (0.01, 0.004)] * 5),
    (AckermannOdometryError(heading_weight=0.25, gyro_weight=0.7, gyro_bias_sigma=0.001, lateral_offset_sigma=0.08,
                            sigma_side_slip=0.3, sigma_understeer=0.5),
     [(0.007, 0.0), (0.007, 0.3), (0.005, -0.2), (-0.004, 0.1)] * 5),
])
def test_float_hot_path_equals_matrix_form(model, motions):
    co = ConsiderOdometry(model)
    S = co.zero_sensitivity()
    Sf = [list(r) for r in S]
    th = 0.4
    for m in motions:
        Q, S, _ = co.process_noise(S, th, m)
        q, Sf = co.process_noise_floats(Sf, th, m)
        np.testing.assert_allclose([Q[0, 0], Q[0, 1], Q[0, 2], Q[1, 1], Q[1, 2], Q[2, 2]], q, rtol=1e-10, atol=1e-18)
        np.testing.assert_allclose(np.array(Sf), S, rtol=1e-12, atol=1e-18)
        th += model.arc(m)[1]


def test_white_heading_noise_is_the_fused_yaw_rates():
    """The fused yaw rate takes the encoder's slip with its share w_e and the gyro's white noise with w_g
    (the gyro sees the true turn): Monte Carlo of the fused heading against the model's heading variance."""
    w_e, w_g, sg, Ts, k, b = 0.55, 0.36, 0.02, 0.05, 1e-5, 0.148
    model = DifferentialOdometryError(track=b, k_wheel=k, sigma_radius=0.0, sigma_track=0.0, heading_weight=w_e,
                                      gyro_weight=w_g, gyro_noise_sigma=sg, Ts=Ts)
    steps = [(0.007, 0.007)] * 100 + [(0.004, 0.010)] * 100
    P, _, _ = _propagate(model, steps)
    rng = np.random.default_rng(3)
    err = np.zeros(N_RUNS)
    for dl, dr in steps:
        slip_l = rng.standard_normal(N_RUNS) * math.sqrt(k * abs(dl))
        slip_r = rng.standard_normal(N_RUNS) * math.sqrt(k * abs(dr))
        # true turn = wheel turn + slip; fused = w_e encoder (no slip) + w_g (true + noise) + w_c true
        true_turn = (dr - dl) / b + (slip_r - slip_l) / b
        fused = w_e * (dr - dl) / b + w_g * (true_turn + sg * Ts * rng.standard_normal(N_RUNS)) \
            + (1 - w_e - w_g) * true_turn
        err += fused - true_turn
    assert P[2, 2] == pytest.approx(np.var(err), rel=0.08)
    # magnitude by hand: 200 steps of 2 k ds / b^2 (ds 7 mm per wheel on average) weighted w_e^2, plus gyro
    by_hand = 200 * (w_e ** 2 * k * 0.014 / b ** 2 + (w_g * sg * Ts) ** 2)
    assert P[2, 2] == pytest.approx(by_hand, rel=1e-9)
    # the unweighted encoder noise (the old model) is 3.3x too large
    assert model.white((0.007, 0.007))[1, 1] < 0.35 * (k * 0.014 / b ** 2)


def test_ackermann_white_heading_weighted():
    m = AckermannOdometryError(k_wheel=1e-5, sigma_steer=0.005, heading_weight=0.25, gyro_weight=0.7,
                               gyro_noise_sigma=0.02, Ts=0.05)
    full = AckermannOdometryError(k_wheel=1e-5, sigma_steer=0.005)
    W, F = m.white((0.007, 0.3)), full.white((0.007, 0.3))
    assert W[0, 0] == F[0, 0]
    assert W[0, 1] == pytest.approx(0.25 * F[0, 1], rel=1e-12)
    assert W[1, 1] == pytest.approx(0.25 ** 2 * F[1, 1] + (0.7 * 0.02 * 0.05) ** 2, rel=1e-12)
