"""Fusion kernels (filters.py, variants.py): equivalences, robustness, boundedness."""
import math

import numpy as np
import pytest

from evloc_drake.estimation.events import area_ratio
from evloc_drake.estimation.filters import (CascadeEKF, CascadeModelsEKF, CascadeModelsKF,
                                            CascadeReducedEKF, FilterKernel, InputAssignedEKF,
                                            wrap_angle)
from evloc_drake.estimation.kalman import kf_update
from evloc_drake.estimation.qr_tables import default_qr
from evloc_drake.estimation.variants import VARIANTS, get_variant, make_filter
from evloc_drake.models import ackermann as ack
from evloc_drake.models import differential as dif
from evloc_drake.models.params import ACKERMANN_NXT, DIFFERENTIAL_NXT

TS = 0.05
DIFF_AREA = DIFFERENTIAL_NXT.area
ACK_AREA = ACKERMANN_NXT.area


# ----------------------------------------------------------------------------- simulator

def simulate(robot, steps, seed, gyro_bias=0.0, enc_scale=1.0, meas_sigma=None):
    """Synthetic run. Returns dict of arrays: truth x (steps+1, n), u_meas, z_v, z_enc, z_p.

    robot: 'differential' | 'ackermann_slip' | 'ackermann_noslip'. The truth follows the
    models' step functions driven by a smooth input plus small process noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps + 1) * TS
    v_ref = 0.15 + 0.05 * np.sin(0.2 * t)
    w_ref = 0.6 * np.sin(0.25 * t + 0.3)
    p = ACKERMANN_NXT
    la, lg = p.lambda_a, p.lambda_alpha_gamma
    if robot == "differential":
        n = 5
        x = np.array([0.0, 0.0, 0.0, 0.15, 0.0])
        f = lambda x, u: dif.global5_step(x, u, TS)  # noqa: E731
        ctrl = lambda x, k: np.array([2.0 * (v_ref[k] - x[3]), 2.0 * (w_ref[k] - x[4])])  # noqa
        rz = np.sqrt(np.diag(default_qr("KF2s4m")["R_v"]))
    elif robot == "ackermann_slip":
        n = 6
        x = np.array([0.0, 0.0, 0.0, 0.15, 0.0, 0.0])
        f = lambda x, u: ack.global6_step(x, u, TS, la, lg)  # noqa: E731
        ctrl = lambda x, k: np.array([(2.0 * (v_ref[k] - x[3]) - x[4] * x[5]) / la,  # noqa
                                      (-2.0 * x[4] + x[3] * x[5]) / la + 0.02 * np.sin(t[k]),
                                      2.0 * (w_ref[k] - x[5]) / lg])
        rz = np.sqrt(np.diag(default_qr("EKF6e4m")["R_v"]))
    else:
        n = 5
        x = np.array([0.0, 0.0, 0.0, 0.15, 0.0])
        f = lambda x, u: ack.noslip_global_step(x, u, TS, la, lg)  # noqa: E731
        ctrl = lambda x, k: np.array([2.0 * (v_ref[k] - x[3]) / la, 2.0 * (w_ref[k] - x[4]) / lg])  # noqa
        rz = np.sqrt(np.diag(default_qr("KF2e4m")["R_v"]))
    if meas_sigma is not None:
        rz = np.full_like(rz, meas_sigma)
    X = np.empty((steps + 1, n)); X[0] = x
    qn = np.r_[np.full(3, 1e-4), np.full(n - 3, 2e-3)]
    U = np.empty((steps, 3 if robot == "ackermann_slip" else 2))
    for k in range(steps):
        U[k] = ctrl(X[k], k)
        X[k + 1] = f(X[k], U[k]) + qn * rng.standard_normal(n)
    u = U
    if robot == "ackermann_slip":
        zt = X[1:, [3, 4, 5, 5]]
    else:
        zt = X[1:, [3, 4, 4, 4]]
    zt = zt.copy()
    zt[:, 0] *= enc_scale
    zt[:, 1:] += gyro_bias
    z_v = zt + rz * rng.standard_normal(zt.shape)
    u_meas = u + 0.01 * rng.standard_normal(u.shape)
    vL, vR = dif.body_to_wheels(X[1:, 3] * enc_scale, X[1:, 4] + gyro_bias, DIFFERENTIAL_NXT.wheel_track)
    z_enc = np.stack([vL, vR], 1) + 0.01 * rng.standard_normal((steps, 2))
    z_p = X[1:, :3] + np.array([0.012, 0.012, 0.003]) * rng.standard_normal((steps, 3))
    return dict(X=X, u=u_meas, z_v=z_v, z_enc=z_enc, z_p=z_p)


_ROBOT_OF = {"differential": "differential", "ackermann": None}


def _sim_model(kernel):
    name = kernel.model.name
    return name


def run(kernel, sim, ra_lim=0.5, time_based=None, check_spd=True, steps=None):
    """Run a kernel on a simulation; event-based global correction unless time-based."""
    X = sim["X"]
    N = len(sim["z_p"]) if steps is None else steps
    n0 = X.shape[1]
    x0 = np.zeros(kernel.n); x0[:n0] = X[0]
    x, P = kernel.initial_state(x0)
    area = DIFF_AREA if kernel.robot == "differential" else ACK_AREA
    tb = getattr(kernel, "time_based_global", False) if time_based is None else time_based
    errs = np.empty(N)
    n_events = 0
    for k in range(N):
        zv = sim["z_enc"][k] if kernel.uses_encoders_only else sim["z_v"][k]
        x, P = kernel.local_step(x, P, sim["u"][k], zv)
        if tb or (ra_lim is not None and area_ratio(P[:2, :2], area) > ra_lim):
            x, P = kernel.global_correct(x, P, sim["z_p"][k])
            n_events += 1
        if check_spd:
            assert np.array_equal(P, P.T) or np.allclose(P, P.T, atol=1e-15, rtol=0)
            assert np.linalg.eigvalsh(P).min() > 0.0, (kernel, k)
        errs[k] = math.hypot(x[0] - X[k + 1, 0], x[1] - X[k + 1, 1])
    return x, P, errs, n_events


# ----------------------------------------------------------------------------- (a)

@pytest.mark.parametrize("model", ["ackermann_slip", "differential"])
def test_alg5_sequential_equals_alg3(model):
    """Spec §2.10: Alg 5 read sequentially == Alg 3 (joint 8x8/7x7 update), to 1e-9."""
    sim = simulate(model, 600, seed=3)
    qr = default_qr("EKF6e7m" if model == "ackermann_slip" else "EKF5s7m")
    a3 = InputAssignedEKF(model, **qr)
    a5 = CascadeEKF(model, **qr)
    x3, P3 = a3.initial_state(np.r_[sim["X"][0]])
    x5, P5 = a5.initial_state(np.r_[sim["X"][0]])
    worst = 0.0
    for k in range(600):
        x3, P3 = a3.step(x3, P3, sim["u"][k], sim["z_v"][k], sim["z_p"][k])
        x5, P5 = a5.local_step(x5, P5, sim["u"][k], sim["z_v"][k])
        x5, P5 = a5.global_correct(x5, P5, sim["z_p"][k])
        worst = max(worst, np.abs(x3 - x5).max())
        np.testing.assert_allclose(P5, P3, atol=1e-9, rtol=0)
    assert worst < 1e-9
    # and Alg 3's own protocol path (sequential) equals its joint step too
    x, P = a3.initial_state(np.r_[sim["X"][0]])
    xs, Ps = x.copy(), P.copy()
    for k in range(50):
        x, P = a3.step(x, P, sim["u"][k], sim["z_v"][k], sim["z_p"][k])
        xs, Ps = a3.local_step(xs, Ps, sim["u"][k], sim["z_v"][k])
        xs, Ps = a3.global_correct(xs, Ps, sim["z_p"][k])
    np.testing.assert_allclose(xs, x, atol=1e-9)


def test_alg1_joint_equals_sequential():
    sim = simulate("differential", 300, seed=4)
    f = make_filter("EKF7s9m")
    x0 = np.r_[sim["X"][0], 0.0, 0.0]
    x, P = f.initial_state(x0)
    xs, Ps = x.copy(), P.copy()
    for k in range(300):
        x, P = f.step(x, P, sim["u"][k], sim["z_v"][k], sim["z_p"][k])
        xs, Ps = f.local_step(xs, Ps, sim["u"][k], sim["z_v"][k])
        xs, Ps = f.global_correct(xs, Ps, sim["z_p"][k])
    np.testing.assert_allclose(xs, x, atol=1e-9)
    np.testing.assert_allclose(Ps, P, atol=1e-9)


# ----------------------------------------------------------------------------- (b)

def test_alg6_alg7_velocity_identical_ackermann():
    """Spec §2.11 "(verified)": with A_vp = 0 and H_vp = 0 the velocity sub-estimate (x_v, P_v)
    of Alg 6 evolves independently of the pose and equals Alg 7's - also across global
    corrections (neither touches x_v/P_v). The poses differ (Alg 7 has no P_pv); Alg 5,
    whose global stage corrects x_v through K_vp, differs as well."""
    sim = simulate("ackermann_slip", 1500, seed=5)
    qr = default_qr("EKF6e4m")
    a6 = CascadeReducedEKF("ackermann_slip", **qr)
    a7 = CascadeModelsEKF("ackermann_slip", **qr)
    a5 = CascadeEKF("ackermann_slip", **qr)
    x6, P6 = a6.initial_state(sim["X"][0]); x7, P7 = a7.initial_state(sim["X"][0])
    x5, P5 = a5.initial_state(sim["X"][0])
    pose_diff = vel5_diff = 0.0
    n_ev = 0
    for k in range(1500):
        args = (sim["u"][k], sim["z_v"][k])
        x6, P6 = a6.local_step(x6, P6, *args)
        x7, P7 = a7.local_step(x7, P7, *args)
        x5, P5 = a5.local_step(x5, P5, *args)
        if k % 40 == 39:
            n_ev += 1
            x6, P6 = a6.global_correct(x6, P6, sim["z_p"][k])
            x7, P7 = a7.global_correct(x7, P7, sim["z_p"][k])
            x5, P5 = a5.global_correct(x5, P5, sim["z_p"][k])
        np.testing.assert_allclose(x6[3:], x7[3:], atol=1e-12, rtol=0)
        np.testing.assert_allclose(P6[3:, 3:], P7[3:, 3:], atol=1e-12, rtol=0)
        pose_diff = max(pose_diff, np.abs(x6[:2] - x7[:2]).max())
        vel5_diff = max(vel5_diff, np.abs(x5[3:] - x6[3:]).max())
    assert n_ev > 0
    assert pose_diff > 1e-6          # the poses are NOT identical
    assert vel5_diff > 1e-6          # Alg 5's velocities differ once z_p corrections occur


def test_alg6_alg8_velocity_identical_differential():
    """Same property for the differential robot: EKF5s4m (Alg 6) and KF2s4m (Alg 8; linear
    local model, information-form update) share x_v, P_v."""
    sim = simulate("differential", 1000, seed=6)
    a6, a8 = make_filter("EKF5s4m"), make_filter("KF2s4m")
    x6, P6 = a6.initial_state(sim["X"][0]); x8, P8 = a8.initial_state(sim["X"][0])
    for k in range(1000):
        args = (sim["u"][k], sim["z_v"][k])
        x6, P6 = a6.local_step(x6, P6, *args)
        x8, P8 = a8.local_step(x8, P8, *args)
        if k % 50 == 49:
            x6, P6 = a6.global_correct(x6, P6, sim["z_p"][k])
            x8, P8 = a8.global_correct(x8, P8, sim["z_p"][k])
        np.testing.assert_allclose(x6[3:], x8[3:], atol=1e-10, rtol=0)
        np.testing.assert_allclose(P6[3:, 3:], P8[3:, 3:], atol=1e-12, rtol=0)


@pytest.mark.parametrize("approx", [False, True])
def test_alg8_fast_path_equals_generic_kf(approx):
    """KF2s4m's float/information-form step == generic kf_update + (5.42) in numpy, for the
    exact-without-cross form and the NXT's cheap form (the KF2s4m default) that skips A_p."""
    rng = np.random.default_rng(8)
    k = make_filter("KF2s4m")
    assert k.approx_pose_cov
    k.approx_pose_cov = approx
    m = k.model
    x, P = k.initial_state(np.array([0.3, -0.2, 0.7, 0.1, 0.2]))
    for _ in range(200):
        u, z = 0.1 * rng.standard_normal(2), 0.1 * rng.standard_normal(4)
        xk, Pk = k.local_step(x, P, u, z)
        xv = m.A_v @ x[3:] + m.B_v @ u
        Pv = P[3:, 3:] + k.Q[3:, 3:]
        xv, Pv, _, _ = kf_update(xv, Pv, z, m.H_v, k.R_v)
        A_p, A_pv = dif.pose_jacobians(x[:3], xv, TS)
        Pp_prev = P[:3, :3] if approx else A_p @ P[:3, :3] @ A_p.T
        Pp = Pp_prev + A_pv @ Pv @ A_pv.T + k.Q[:3, :3]
        np.testing.assert_allclose(xk[3:], xv, atol=1e-12)
        np.testing.assert_allclose(xk[:3], dif.pose_step(x[:3], xv, TS), atol=1e-12)
        np.testing.assert_allclose(Pk[3:, 3:], Pv, atol=1e-12)
        np.testing.assert_allclose(Pk[:3, :3], Pp, atol=1e-12)
        x, P = xk, Pk


# ----------------------------------------------------------------------------- (c)

_SIM_OF = {"differential": "differential", "ackermann_slip": "ackermann_slip",
           "ackermann_noslip": "ackermann_noslip"}


@pytest.mark.parametrize("name", list(VARIANTS))
def test_every_variant_runs_bounded(name):
    kern = make_filter(name)
    assert isinstance(kern, FilterKernel)
    assert kern.uses_encoders_only == get_variant(name).uses_encoders_only
    sim = simulate(kern.model.name, 2000, seed=11)
    # R_A,lim = 0.5 (the thesis's Table 9.3 level; 0.05 corrects nearly every step)
    x, P, errs, n_ev = run(kern, sim, ra_lim=0.5)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(P))
    assert n_ev > 0
    if get_variant(name).time_based_global:
        assert n_ev == len(errs)                    # time-based: corrected at every step
        assert errs.max() < 0.1, (name, errs.max())
        return
    assert n_ev < 0.5 * len(errs), (name, n_ev)      # event-based: the event fires, but not every step
    _, _, e_loc, _ = run(make_filter(name), sim, ra_lim=None, check_spd=False)
    # bounded, and better than the same filter without global corrections over the second half
    assert errs.max() < 0.35, (name, errs.max())
    half = len(errs) // 2
    assert errs[half:].mean() < 0.8 * e_loc[half:].mean(), (name, errs[half:].mean(), e_loc[half:].mean())


def test_unknown_variant():
    with pytest.raises(ValueError, match="KF2s4m"):
        make_filter("KF9z9m")


# ----------------------------------------------------------------------------- (d)

@pytest.mark.parametrize("name", list(VARIANTS))
def test_invalid_zv_is_skipped(name):
    kern = make_filter(name)
    x, P = kern.initial_state(np.r_[0.1, 0.2, 0.3, 0.1, 0.05, np.zeros(kern.n - 5)])
    u = np.full(kern.u_dim, 0.05)
    ref = kern.local_step(x, P, u, np.full(kern.zv_dim, np.nan))
    for bad in ([np.nan] * kern.zv_dim, [np.inf] + [0.0] * (kern.zv_dim - 1),
                [0.0] * (kern.zv_dim + 1), [0.0], None, np.full((2, kern.zv_dim), 0.0)):
        xn, Pn = kern.local_step(x, P, u, bad)
        assert np.all(np.isfinite(xn)) and np.all(np.isfinite(Pn))
        np.testing.assert_array_equal(xn, ref[0]); np.testing.assert_array_equal(Pn, ref[1])
    # predict-only result must be what a prediction gives (x,P not corrupted: P grows)
    assert np.trace(ref[1][:3, :3]) >= np.trace(P[:3, :3])
    for bad in ([np.nan, 0.0, 0.0], [0.0, 0.0]):      # a rejected z_p leaves (x, P) as they were
        xg, Pg = kern.global_correct(x, P, bad)
        np.testing.assert_array_equal(xg, x); np.testing.assert_array_equal(Pg, P)
    # NaN input u does not corrupt either
    xn, Pn = kern.local_step(x, P, np.full(kern.u_dim, np.nan), np.zeros(kern.zv_dim))
    assert np.all(np.isfinite(xn)) and np.all(np.isfinite(Pn))
    # a valid z_v is used (the result is not the prediction), and the kernel kept no record of the
    # rejections: the same valid call before and after gives the same result
    xv, Pv = kern.local_step(x, P, u, np.zeros(kern.zv_dim))
    assert not np.array_equal(Pv, ref[1])
    xv2, Pv2 = kern.local_step(x, P, u, np.zeros(kern.zv_dim))
    np.testing.assert_array_equal(xv, xv2); np.testing.assert_array_equal(Pv, Pv2)
    assert not any(a.startswith("last_") for a in vars(kern))


def test_global_correct_wraps_angle_and_simplified():
    k = make_filter("KF2s4m")
    x, P = k.initial_state(np.array([1.0, 1.0, math.pi - 0.01, 0.0, 0.0]))
    xn, _ = k.global_correct(x, P, [1.0, 1.0, -math.pi + 0.01])
    assert abs(wrap_angle(xn[2] - (math.pi + 0.0))) < 0.02     # stays near +-pi, not 0
    P2 = P.copy(); P2[:3, :3] *= 50
    xs, Ps = k.global_correct_simplified(x, P2, [1.2, 0.9, 0.1])
    np.testing.assert_allclose(xs[:3], [1.2, 0.9, 0.1])
    np.testing.assert_allclose(Ps[:3, :3], k.P0[:3, :3])
    np.testing.assert_array_equal(xs[3:], x[3:])
    f6 = make_filter("EKF5s4m")
    x6, P6 = f6.initial_state(np.zeros(5))
    x6, P6 = f6.local_step(x6, P6, [0.1, 0.1], [0.1, 0.0, 0.0, 0.0])
    _, Ps6 = f6.global_correct_simplified(x6, P6, [0.0, 0.0, 0.0], np.eye(3) * 1e-4)
    assert np.all(Ps6[:3, 3:] == 0.0) and np.linalg.eigvalsh(Ps6).min() > 0


# ----------------------------------------------------------------------------- (e)

def test_ebgc_bounds_error_where_local_only_drifts():
    """Biased gyro/compass/encoder rates + 3 % encoder scale error: the local-only KF2s4m
    drifts, the event-based global correction (Alg 12, R_A,lim = 0.1) keeps it bounded."""
    sim = simulate("differential", 3000, seed=12, gyro_bias=0.02, enc_scale=1.03)
    _, _, e_loc, _ = run(make_filter("KF2s4m"), sim, ra_lim=None, check_spd=False)
    _, _, e_eb, n_ev = run(make_filter("KF2s4m"), sim, ra_lim=0.1, check_spd=False)
    assert e_loc[-500:].mean() > 0.3
    assert e_eb.max() < 0.1
    assert e_eb[-500:].mean() < 0.1 * e_loc[-500:].mean()
    assert 0 < n_ev < 3000 / 2        # genuinely event-based: far fewer than time-based


# ----------------------------------------------------------------------------- (f)

def test_long_run_periodic_steady_state_and_riccati():
    """24 h is 1.728e6 steps; instead: (1) the local velocity KF converges to the DARE fixed
    point, so P_v is constant; (2) with a periodic global correction every N steps the pose
    covariance is periodic and bounded (the cycle repeats to 1e-12); (3) 100 000 steps of
    KF2s4m (~1.4 h of robot time) stay finite and bounded."""
    from scipy.linalg import solve_discrete_are
    k = make_filter("KF2s4m")
    H, R, Qv = k.H_v, k.R_v, k.Q[3:, 3:]
    Pm = solve_discrete_are(np.eye(2), H.T, Qv, R)             # a-priori fixed point
    S = H @ Pm @ H.T + R
    Pplus = Pm - Pm @ H.T @ np.linalg.solve(S, H @ Pm)
    x, P = k.initial_state(np.zeros(5))
    z0, u0, zp = np.zeros(4), np.zeros(2), np.zeros(3)
    N = 100_000
    period = 40
    hist = []
    for i in range(N):
        x, P = k.local_step(x, P, u0, z0)
        if i % period == period - 1:
            x, P = k.global_correct(x, P, zp)
        if i >= N - 2 * period:
            hist.append(P[:3, :3].copy())
    np.testing.assert_allclose(P[3:, 3:], Pplus, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(hist[0], hist[period], rtol=1e-9, atol=1e-15)
    assert np.all(np.isfinite(x)) and np.abs(x[:2]).max() < 1e-9
    assert max(h[0, 0] for h in hist) < 1e-3


def test_alg6_literal_cross_can_be_indefinite_default_is_psd():
    """What truly holds for (5.34): keeping P_pv while shrinking P_p can break PSD when the
    pose/velocity correlation is strong; the default (Joseph cross update) cannot."""
    P = np.block([[np.eye(3), 0.9 * np.eye(3)], [0.9 * np.eye(3), np.eye(3)]])
    x = np.zeros(6)
    lit = CascadeReducedEKF("ackermann_slip", R_p=np.full(3, 0.01), literal_cross=True)
    dfl = CascadeReducedEKF("ackermann_slip", R_p=np.full(3, 0.01))
    _, Pl = lit.global_correct(x, P, np.zeros(3))
    _, Pd = dfl.global_correct(x, P, np.zeros(3))
    assert np.linalg.eigvalsh(Pl).min() < 0
    assert np.linalg.eigvalsh(Pd).min() > 0
    np.testing.assert_array_equal(Pl[3:, 3:], Pd[3:, 3:])
    np.testing.assert_array_equal(Pl[:3, :3], Pd[:3, :3])
