"""Tests for evloc_drake.models (thesis Ch. 3 and App. A)."""
import math

import numpy as np
import pytest

from evloc_drake.models import ackermann as ak
from evloc_drake.models import differential as df
from evloc_drake.models.motor import (motor_accel_from_velocity, motor_accel_step,
                                      motor_velocity_step)
from evloc_drake.models.noise import NoiseStream
from evloc_drake.models.params import (ACKERMANN_NXT, DIFFERENTIAL_NXT, MOTOR_TABLE_A1_LOCAL,
                                       MOTOR_TABLE_A1_MEANS, MOTOR_TABLE_A2_GLOBAL,
                                       MOTOR_TABLE_A2_MEANS, NXT_MOTOR, TS, AckermannParams,
                                       DifferentialParams, MotorParams, motor_from_tables,
                                       table_means)

RNG = np.random.default_rng(12345)


def fd_jacobian(f, x, eps=1e-6):
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = eps
        cols.append((np.asarray(f(x + d)) - np.asarray(f(x - d))) / (2 * eps))
    return np.column_stack(cols)


def random_points(n, dim, scale=1.0):
    return [RNG.uniform(-scale, scale, dim) for _ in range(n)]


# ---------------------------------------------------------------- parameters (Tables 3.1, 3.2)

def test_differential_two_particle_table31():
    p = DIFFERENTIAL_NXT
    assert p.gamma == 0.5
    assert p.R_N * 1e3 == pytest.approx(76.542, abs=1e-3)     # mm
    assert p.lam / 1e3 == pytest.approx(0.0131, abs=5e-5)     # 1/mm
    assert p.lam == pytest.approx(1.0 / math.sqrt((p.b**2 + p.c**2) / 12))
    assert p.area == pytest.approx(0.148 * 0.220)


def test_differential_three_particle_table32():
    for b, c in [(0.148, 0.220), (0.2, 0.1), (0.15, 0.15)]:
        p = DifferentialParams(b=b, c=c)
        g = (1 + (c / b) ** 2) / 6
        assert p.gamma3 == pytest.approx(g)
        assert p.delta3 == pytest.approx(1 - 2 * g)
        assert p.lambda_a == pytest.approx(0.5)
        assert p.lambda_alpha == pytest.approx(6 / (b * (1 + (c / b) ** 2)))
        assert p.lambda_alpha == pytest.approx(1 / (b * g))
        assert p.lambda_alpha_gamma == pytest.approx(1 / b)
    assert DIFFERENTIAL_NXT.gamma3 == pytest.approx(0.5349, abs=1e-4)
    assert DIFFERENTIAL_NXT.delta3 == pytest.approx(-0.0699, abs=1e-4)


def test_ackermann_342():
    p = ACKERMANN_NXT
    assert p.gamma == pytest.approx(0.30840, abs=1e-5)
    assert p.delta == pytest.approx(0.38321, abs=1e-5)
    assert p.lambda_alpha / 1e3 == pytest.approx(0.019417, abs=1e-6)
    for b, c in [(0.154, 0.167), (0.3, 0.1), (0.1, 0.5)]:
        q = AckermannParams(b=b, c=c, wheelbase=c)
        assert q.lambda_a == pytest.approx(0.5)
        assert q.lambda_alpha_gamma == pytest.approx(1 / c)
    assert p.wheelbase == p.c == 0.167


def test_param_aliases_and_frozen():
    assert DifferentialParams(body_width=0.2).b == 0.2
    assert AckermannParams(body_length=0.3).c == 0.3
    with pytest.raises(TypeError):
        DifferentialParams(b=0.1, body_width=0.2)
    with pytest.raises(TypeError):
        DifferentialParams(foo=1)
    with pytest.raises(Exception):
        DIFFERENTIAL_NXT.body_width = 1.0


# ---------------------------------------------------------------- motor (App. A, 3.54-3.57)

def test_motor_discrete_356():
    b0, a1, bv = NXT_MOTOR.discrete(0.05)
    assert b0 == pytest.approx(1.033, abs=5e-4)
    assert a1 == pytest.approx(0.6671, abs=5e-5)
    assert bv == pytest.approx(0.04248, abs=5e-5)
    assert TS == 0.05


def test_motor_tables():
    assert table_means(MOTOR_TABLE_A1_LOCAL) == pytest.approx(MOTOR_TABLE_A1_MEANS, abs=5e-5)
    assert table_means(MOTOR_TABLE_A2_GLOBAL) == pytest.approx(MOTOR_TABLE_A2_MEANS, abs=5e-5)
    m = motor_from_tables()
    assert m.K == pytest.approx(0.1276, abs=1e-4)
    assert m.tau == pytest.approx(0.1235, abs=1e-4)
    assert (NXT_MOTOR.K, NXT_MOTOR.tau) == (0.1276, 0.1235)


def _pwm_run(pwm_seq, Ts=TS, motor=NXT_MOTOR):
    """Velocity and (3.57) acceleration sequences from rest; w[k], a[k] use pwm[k-1], pwm[k]."""
    w = [0.0]
    a = [0.0]
    for k in range(1, len(pwm_seq)):
        w.append(motor_velocity_step(w[-1], pwm_seq[k - 1], Ts, motor))
        a.append(motor_accel_step(a[-1], pwm_seq[k], pwm_seq[k - 1], Ts, motor))
    return np.array(w), np.array(a)


def test_motor_step_response_steady_state():
    w = 0.0
    for _ in range(200):  # 10 s >> tau
        w = motor_velocity_step(w, 90.0, TS, NXT_MOTOR)
    assert w == pytest.approx(0.1276 * 90, rel=1e-6)
    # exact ZOH: after one period w = K V (1 - exp(-Ts/tau))
    assert motor_velocity_step(0.0, 90.0, TS) == pytest.approx(0.1276 * 90 * (1 - math.exp(-0.05 / 0.1235)))


def test_motor_accel_vs_velocity_relation():
    # PWM sequence starting at rest: zero, step to 90, then a few changes
    pwm = np.array([0.0] + [90.0] * 15 + [40.0] * 10 + [-70.0] * 10)
    w, a = _pwm_run(pwm)
    K, tau = NXT_MOTOR.K, NXT_MOTOR.tau
    _, a1, _ = NXT_MOTOR.discrete(TS)
    # (3.57)'s a_k is the continuous acceleration right after V_k is applied: (K V_k - w_k)/tau
    np.testing.assert_allclose(a, (K * pwm - w) / tau, atol=1e-10)
    np.testing.assert_allclose(a, motor_accel_from_velocity(w, pwm), atol=1e-10)
    # ... and the finite difference of the velocity model lags it one step, scaled tau(1-a1)/Ts
    fd = np.diff(w) / TS
    np.testing.assert_allclose(fd, a[:-1] * tau * (1 - a1) / TS, atol=1e-10)
    assert not np.allclose(fd, a[1:])
    # hand check of the printed difference equation for the first step
    assert a[1] == pytest.approx(1.033 * 90, rel=5e-4)
    assert a[2] == pytest.approx(0.6671 * a[1], rel=1e-4)
    # acceleration integrates to the velocity in steady state: it decays to 0
    assert abs(a[15]) < 0.01 * abs(a[1])


def test_motor_vectorised_over_wheels():
    w = motor_velocity_step(np.zeros(2), [20.0, 90.0], TS)
    a = motor_accel_step(np.zeros(2), np.array([20.0, 90.0]), np.zeros(2), TS)
    assert w.shape == a.shape == (2,)
    assert w[1] == pytest.approx(motor_velocity_step(0.0, 90.0, TS))
    assert a[0] == pytest.approx(motor_accel_step(0.0, 20.0, 0.0, TS))
    m = MotorParams(K=0.1, tau=0.2)
    assert m.discrete(0.1)[1] == pytest.approx(math.exp(-0.5))


# ---------------------------------------------------------------- differential kinematics

def _integrate_31(pose, v, w, T, n=20000):
    """RK4 of (3.1) with constant v, w."""
    def f(s):
        return np.array([v * math.cos(s[2]), v * math.sin(s[2]), w])
    s = np.array(pose, dtype=float)
    h = T / n
    for _ in range(n):
        k1 = f(s)
        k2 = f(s + 0.5 * h * k1)
        k3 = f(s + 0.5 * h * k2)
        k4 = f(s + h * k3)
        s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


def test_arc_step_exact():
    for pose, v, w, T in [([0.1, -0.2, 0.3], 0.2, 1.5, 0.05), ([1.0, 2.0, -2.0], -0.3, -4.0, 1.0)]:
        ref = _integrate_31(pose, v, w, T, n=2000)
        np.testing.assert_allclose(df.arc_step(pose, v, w, T), ref, atol=1e-11)


def test_arc_step_small_w_limit():
    pose = np.array([0.3, -0.1, 1.2])
    for w in [0.0, 1e-12, -1e-9, 1e-7]:
        np.testing.assert_allclose(df.arc_step(pose, 0.25, w, TS),
                                   df.half_angle_step(pose, 0.25, w, TS), atol=1e-12)
    # continuity across the series / closed-form switch at 0.5 Ts w = 1e-3
    w0 = 1e-3 / (0.5 * TS)
    np.testing.assert_allclose(df.arc_step(pose, 0.25, w0 * (1 - 1e-12), TS),
                               df.arc_step(pose, 0.25, w0 * (1 + 1e-12), TS), atol=1e-14)


def test_half_angle_and_euler():
    pose = [1.0, 2.0, 0.5]
    v, w = 0.2, 0.8
    x = df.half_angle_step(pose, v, w, TS)
    assert x[0] == pytest.approx(1.0 + TS * v * math.cos(0.5 + 0.5 * TS * w))
    assert x[2] == pytest.approx(0.5 + TS * w)
    e = df.euler_step(np.array(pose), v, w, TS)
    assert e[1] == pytest.approx(2.0 + TS * v * math.sin(0.5))
    np.testing.assert_allclose(df.pose_step(pose, [v, w], TS), x)


def test_wheels_body_roundtrip_and_sign():
    track = DIFFERENTIAL_NXT.wheel_track
    v, w = df.wheels_to_body(0.10, 0.12, track)
    assert w > 0 and v == pytest.approx(0.11)
    assert w == pytest.approx(0.02 / track)
    vl, vr = df.body_to_wheels(v, w, track)
    assert (vl, vr) == pytest.approx((0.10, 0.12))
    arr = df.wheels_to_body(np.array([0.1, -0.2]), np.array([0.3, 0.1]), track)
    back = df.body_to_wheels(*arr, track)
    np.testing.assert_allclose(back[0], [0.1, -0.2])
    np.testing.assert_allclose(back[1], [0.3, 0.1])


def test_particle_accelerations():
    p = DIFFERENTIAL_NXT
    a, al = df.accel_two_particle(0.1, 0.3, p.gamma, p.lam)
    assert a == pytest.approx(0.2)
    assert al == pytest.approx(0.2 / (2 * p.R_N))
    a3, al3 = df.accel_three_particle(0.1, 0.3, p.lambda_a, p.lambda_alpha_gamma)
    assert a3 == pytest.approx(0.2)
    assert al3 == pytest.approx(0.2 / p.b)
    # with track = b the three-particle alpha equals the kinematic (3.13) map
    assert al3 == pytest.approx(df.wheels_to_body(0.1, 0.3, p.b)[1])


def test_local_linear_and_global5():
    A, B = df.local_linear_matrices(TS)
    np.testing.assert_array_equal(A, np.eye(2))
    np.testing.assert_array_equal(B, TS * np.eye(2))
    x = [0.1, 0.2, 0.3, 0.4, 0.5]
    u = [1.0, -2.0]
    y = df.global5_step(x, u, TS)
    np.testing.assert_allclose(y[:3], df.half_angle_step(x[:3], 0.4, 0.5, TS))
    np.testing.assert_allclose(y[3:], A @ [0.4, 0.5] + B @ u)


def test_global5_jacobian_fd():
    for x in random_points(6, 5, 3.0):
        u = RNG.normal(size=2)
        J = df.global5_jacobian(x, u, TS)
        np.testing.assert_allclose(J, fd_jacobian(lambda z: df.global5_step(z, u, TS), x), atol=1e-6)


def test_pose_jacobians_fd():
    for z in random_points(6, 5, 3.0):
        pose, vel = z[:3], z[3:]
        A_p, A_pv = df.pose_jacobians(pose, vel, TS)
        assert A_p.shape == (3, 3) and A_pv.shape == (3, 2)
        np.testing.assert_allclose(A_p, fd_jacobian(lambda p: df.pose_step(p, vel, TS), pose), atol=1e-6)
        np.testing.assert_allclose(A_pv, fd_jacobian(lambda q: df.pose_step(pose, q, TS), vel), atol=1e-6)


# ---------------------------------------------------------------- Ackermann

def test_ackermann_kinematics_and_accels():
    pose = [1.0, -1.0, 0.4]
    vel = [0.3, 0.05, 0.2]
    y = ak.kinematics_step(pose, vel, TS)
    c, s = math.cos(0.4), math.sin(0.4)
    np.testing.assert_allclose(y, [1.0 + TS * (0.3 * c - 0.05 * s), -1.0 + TS * (0.3 * s + 0.05 * c),
                                   0.4 + TS * 0.2])
    assert ak.body_accelerations(1.0, 2.0, 0.3, 0.05, 0.2) == pytest.approx((1.0 - 0.01, 2.0 + 0.06))
    assert ak.yaw_rate(0.3, 0.2, 0.167) == pytest.approx(0.3 * math.tan(0.2) / 0.167)
    np.testing.assert_allclose(ak.yaw_rate(0.3, np.array([0.0, 0.2]), 0.167),
                               [0.0, 0.3 * math.tan(0.2) / 0.167])


def test_ackermann_pose_jacobians_slip_fd():
    for z in random_points(6, 6, 3.0):
        pose, vel = z[:3], z[3:]
        A_p, A_pv = ak.pose_jacobians_slip(pose, vel, TS)
        np.testing.assert_allclose(A_p, fd_jacobian(lambda p: ak.kinematics_step(p, vel, TS), pose), atol=1e-6)
        np.testing.assert_allclose(A_pv, fd_jacobian(lambda q: ak.kinematics_step(pose, q, TS), vel), atol=1e-6)


def test_slip_local_jacobian_fd_and_global6():
    p = ACKERMANN_NXT
    la, lag = p.lambda_a, p.lambda_alpha_gamma
    for z in random_points(6, 6, 3.0):
        u = RNG.normal(size=3)
        xv = z[3:]
        np.testing.assert_allclose(
            ak.slip_local_jacobian(xv, TS),
            fd_jacobian(lambda q: ak.slip_local_step(q, u, TS, la, lag), xv), atol=1e-6)
        np.testing.assert_allclose(
            ak.global6_jacobian(z, u, TS),
            fd_jacobian(lambda q: ak.global6_step(q, u, TS, la, lag), z), atol=1e-6)
        # global6 = [kinematics (3.36); local slip (3.50)]
        y = ak.global6_step(z, u, TS, la, lag)
        np.testing.assert_allclose(y[:3], ak.kinematics_step(z[:3], z[3:], TS))
        np.testing.assert_allclose(y[3:], ak.slip_local_step(xv, u, TS, la, lag))
        # (5.12) blocks = (5.40) blocks
        J = ak.global6_jacobian(z, u, TS)
        A_p, A_pv = ak.pose_jacobians_slip(z[:3], z[3:], TS)
        np.testing.assert_allclose(J[:3, :3], A_p)
        np.testing.assert_allclose(J[:3, 3:], A_pv)
        np.testing.assert_array_equal(J[3:, :3], 0.0)


def test_noslip_models():
    p = ACKERMANN_NXT
    la, lag = p.lambda_a, p.lambda_alpha_gamma
    A, B = ak.noslip_local_matrices(TS, la, lag)
    np.testing.assert_array_equal(A, np.eye(2))
    np.testing.assert_allclose(B, TS * np.diag([la, lag]))
    for z in random_points(6, 5, 3.0):
        u = RNG.normal(size=2)
        y = ak.noslip_global_step(z, u, TS, la, lag)
        np.testing.assert_allclose(y[3:], A @ z[3:] + B @ u)
        np.testing.assert_allclose(y[:3], ak.kinematics_step(z[:3], [z[3], 0.0, z[4]], TS))
        np.testing.assert_allclose(
            ak.noslip_global_jacobian(z, u, TS),
            fd_jacobian(lambda q: ak.noslip_global_step(q, u, TS, la, lag), z), atol=1e-6)


# ---------------------------------------------------------------- noise

def test_noise_stream_deterministic():
    a = NoiseStream(7, 3, block=16)
    b = NoiseStream(7, 3, block=16)
    ks = [0, 5, 15, 16, 100, 3, 40, 1000, 0]
    va = [a.normal(k) for k in ks]
    vb = [b.normal(k) for k in reversed(ks)][::-1]
    for x, y in zip(va, vb):
        assert x.shape == (3,)
        np.testing.assert_array_equal(x, y)
    # matches the documented generator
    np.testing.assert_array_equal(a.normal(20), np.random.default_rng([7, 1]).standard_normal((16, 3))[4])
    # cache bounded; returned vectors are copies
    assert len(a._normal) <= 2
    v = a.normal(3)
    v[:] = 0
    assert np.any(a.normal(3) != 0)
    assert a.normal(np.int64(5)).shape == (3,)
    with pytest.raises(ValueError):
        a.normal(-1)


def test_noise_stream_seeds_and_stats():
    s1 = NoiseStream(1, 2)
    s2 = NoiseStream(2, 2)
    x1 = np.array([s1.normal(k) for k in range(5000)])
    x2 = np.array([s2.normal(k) for k in range(5000)])
    assert not np.allclose(x1, x2)
    assert abs(np.corrcoef(x1[:, 0], x2[:, 0])[0, 1]) < 0.05
    assert np.abs(x1.mean(axis=0)).max() < 0.05
    np.testing.assert_allclose(x1.std(axis=0), 1.0, atol=0.05)
    u = np.array([s1.uniform(k) for k in range(2000)])
    assert u.min() >= 0.0 and u.max() < 1.0 and abs(u.mean() - 0.5) < 0.03
    np.testing.assert_array_equal(s1.uniform(10), NoiseStream(1, 2).uniform(10))
