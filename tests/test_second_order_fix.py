"""A fix after a long dead-reckoned leg: the position's second-order dependence on the heading
(models/odometry_error.heading_second_order, the lever of MotionNoiseKernel, GlobalFusion._second_order_prior)."""
import math

import numpy as np
import pytest

from evloc_drake.estimation.global_fusion import GlobalFusion, GlobalReply, MotionNoiseKernel
from evloc_drake.estimation.variants import make_filter
from evloc_drake.models.odometry_error import DifferentialOdometryError, heading_second_order
from evloc_drake.models.sensors import NO_HEADING_VAR

J = np.array(((0.0, -1.0), (1.0, 0.0)))


def _rot(a):
    c, s = math.cos(a), math.sin(a)
    return np.array(((c, -s), (s, c)))


def test_second_order_terms_hand_computed():
    # heading error sigma 0.3 rad common to a 6-m leg along x: the lever u = sigma^2 D = (0.54, 0)
    dp, T = heading_second_order((0.54, 0.0))
    # mean -sigma^2/2 D (the exact E[Rot(e) D] - D is (exp(-sigma^2/2) - 1) D = -0.264 m)
    assert dp == pytest.approx([-0.27, 0.0], abs=1e-12)
    assert math.expm1(-0.045) * 6.0 == pytest.approx(dp[0], abs=0.01)
    # covariance Var(e^2)/4 D D^T = sigma^4/2 D D^T = 0.1458 m^2 along the leg, nothing across it
    assert T.ravel() == pytest.approx([0.1458, 0.0, 0.0, 0.0], abs=1e-12)
    # exact along-leg variance of cos(e) D: ((1 + exp(-2 s^2))/2 - exp(-s^2)) D^2 = 0.133 m^2 (the
    # second-order term is 9 % above it at sigma 0.3 rad)
    s2 = 0.09
    assert 36.0 * (0.5 * (1.0 + math.exp(-2.0 * s2)) - math.exp(-s2)) == pytest.approx(T[0, 0], rel=0.1)


def _kernel(second_order=True):
    base = make_filter("KF2s4m")
    return MotionNoiseKernel(base, DifferentialOdometryError()) if second_order else base


def _one_fix_monte_carlo(second_order=True, n=1500, sigma=0.3, leg=6.0, along=0.2, r_xy=0.25, seed=3):
    """The robot left a known anchor with heading error e ~ N(0, sigma^2) and drove ``leg`` m along
    its estimated heading (0): truth = Rot(e) D + along-track error, estimate D, and the linear
    filter's prior P_pp = sigma^2 J D D^T J^T + along^2 I, P_ptheta = sigma^2 J D. One position fix
    (no heading) with white noise r_xy. Returns the posterior errors and covariances."""
    k = _kernel(second_order)
    D = np.array((leg, 0.0))
    x0, P0 = k.initial_state(np.array((leg, 0.0, 0.0, 0.0, 0.0)))
    P0 = np.array(P0, dtype=float)
    P0[:2, :2] = sigma ** 2 * np.outer(J @ D, J @ D) + along ** 2 * np.eye(2)
    P0[:2, 2] = P0[2, :2] = sigma ** 2 * (J @ D)
    P0[2, 2] = sigma ** 2
    fus = GlobalFusion(k, "kalman", "none")
    if second_order:       # the lever the steps of the leg accumulated (test_lever_accumulates_...)
        assert fus.second_order
    rng = np.random.default_rng(seed)
    errs, covs = [], []
    for _ in range(n):
        e = sigma * rng.standard_normal()
        truth = np.r_[_rot(e) @ D + along * rng.standard_normal(2), e]
        z = np.r_[truth[:2] + math.sqrt(r_xy) * rng.standard_normal(2), 0.0]
        rep = GlobalReply(z, np.array((r_xy, r_xy, NO_HEADING_VAR)), (0.0, 0.0), (0.0, 0.0), 0.0, 0.0, 1.0)
        if second_order:
            k.second_order_lever = sigma ** 2 * D
        x, P, outcome = fus.apply(np.array(x0, dtype=float), P0.copy(), rep, 1.0)
        assert outcome == "applied"
        if second_order:
            assert np.all(k.second_order_lever == 0.0)      # an applied fix starts it again
        err = truth - np.asarray(x)[:3]
        errs.append(err)
        covs.append(np.asarray(P)[:3, :3])
    return np.array(errs), np.array(covs)


def _nees(errs, covs, idx):
    return float(np.mean([e[idx] @ np.linalg.solve(P[np.ix_(idx, idx)], e[idx]) for e, P in zip(errs, covs)]))


def test_one_fix_from_a_heading_uncertain_prior_is_consistent():
    errs, covs = _one_fix_monte_carlo(True)
    nees_xy = _nees(errs, covs, [0, 1])
    nees_th = _nees(errs, covs, [2])
    # 1500 draws: the mean 2-D NEES is 2 within about +-0.15 (the 95 % band of a consistent filter)
    assert 1.8 < nees_xy < 2.25, nees_xy
    assert 0.8 < nees_th < 1.3, nees_th
    # the posterior is unbiased along the leg (the second-order mean -sigma^2/2 D = -0.27 m is removed)
    assert abs(np.mean(errs[:, 0])) < 0.03


def test_without_the_second_order_terms_the_fix_is_overconfident():
    # the linear prior (the thesis profile's kernel: no motion-noise wrapper) misses 0.15 m^2 along the
    # leg and a 0.27 m mean: the fix's along-leg gain is too small and the posterior NEES is 6.4 (1.94 with them)
    assert GlobalFusion(_kernel(False), "kalman", "none").second_order is False
    errs, covs = _one_fix_monte_carlo(False, n=400)
    assert _nees(errs, covs, [0, 1]) > 5.0
    assert np.mean(errs[:, 0]) < -0.12


def test_lever_accumulates_the_heading_variance_times_the_step():
    # 120 steps of 0.05 s at 1 m/s straight along x from a heading variance of 0.09 (it grows a little with
    # the gyro noise and the calibration terms)
    k = _kernel(True)
    x, P = k.initial_state(np.array((0.0, 0.0, 0.0, 1.0, 0.0)))
    P = np.array(P, dtype=float)
    P[2, 2] = 0.09
    z_v = np.array((1.0, 0.0, 0.0, 0.0))
    u_expected = np.zeros(2)
    for _ in range(120):
        var0, x0 = float(P[2, 2]), np.array(x[:2], dtype=float)
        x, P = k.local_step(x, P, np.zeros(2), z_v)
        u_expected += var0 * (np.asarray(x[:2]) - x0)
    assert np.asarray(x)[0] == pytest.approx(6.0, rel=0.02)
    assert k.second_order_lever == pytest.approx(u_expected, rel=1e-9, abs=1e-12)
    assert 0.09 * 6.0 < k.second_order_lever[0] < 0.1 * 6.0 and abs(k.second_order_lever[1]) < 1e-6
    # it is part of the filter's state vector: stored and loaded with S
    flat = k.state_vector()
    assert flat.size == k.S.size + 2 and flat[-2:] == pytest.approx(k.second_order_lever)
    k2 = _kernel(True)
    k2.load_S(flat)
    assert k2.second_order_lever == pytest.approx(k.second_order_lever)
    out = np.zeros_like(flat)
    k2.store_S(out)
    assert out == pytest.approx(flat)
    # a gated fix leaves it, an applied one zeroes it
    fus = GlobalFusion(k, "kalman", "none")
    far = GlobalReply(np.array((0.0, 5.0, 0.0)), np.array((1e-4, 1e-4, NO_HEADING_VAR)), (0.0, 0.0), (0.0, 0.0),
                      0.0, 0.0, 1.0)
    from evloc_drake.estimation.gating import InnovationGate
    fus.gate = InnovationGate()
    u0 = k.second_order_lever
    _, _, outcome = fus.apply(x, P, far, 7.0)
    assert outcome == "gated" and k.second_order_lever == pytest.approx(u0)
    near = GlobalReply(np.r_[np.asarray(x)[:2], 0.0], np.array((0.01, 0.01, NO_HEADING_VAR)), (0.0, 0.0),
                       (0.0, 0.0), 0.0, 0.0, 1.0)
    _, _, outcome = fus.apply(x, P, near, 7.0)
    assert outcome == "applied" and np.all(k.second_order_lever == 0.0)


def test_second_order_terms_vanish_for_a_fix_with_a_small_lever():
    # a camera fixed every few seconds: u ~ 1e-4 m rad^2, the terms are ~1e-8 m^2, the update unchanged
    k = _kernel(True)
    k.second_order_lever = (1e-4, -5e-5)
    x0, P0 = k.initial_state(np.array((1.0, 0.5, 0.3, 0.1, 0.0)))
    P0 = np.array(P0, dtype=float)
    P0[:3, :3] = np.array(((4e-4, 0.0, -1e-4), (0.0, 4e-4, 1e-4), (-1e-4, 1e-4, 1e-3)))
    rep = GlobalReply(np.array((1.01, 0.49, 0.31)), np.array((2.5e-5, 2.5e-5, 1e-4)), (0.0, 0.0), (0.0, 0.0),
                      0.0, 0.0, 1.0)
    a = GlobalFusion(k, "kalman", "none")
    b = GlobalFusion(k, "kalman", "none")
    b.second_order = False
    xa, Pa, _ = a.apply(np.array(x0, float), P0.copy(), rep, 1.0)
    xb, Pb, _ = b.apply(np.array(x0, float), P0.copy(), rep, 1.0)
    assert np.max(np.abs(np.asarray(xa) - np.asarray(xb))) < 1e-5
    assert np.max(np.abs(np.asarray(Pa) - np.asarray(Pb))) < 1e-7


def test_lever_through_the_adaptive_wrapper():
    # filter.adaptive_noise wraps the motion kernel: the lever must be the inner kernel's, read and set
    from evloc_drake.estimation.adaptive import AdaptiveNoiseKernel
    inner = _kernel(True)
    k = AdaptiveNoiseKernel(inner)
    x, P = k.initial_state(np.array((0.0, 0.0, 0.0, 1.0, 0.0)))
    P = np.array(P, dtype=float)
    P[2, 2] = 0.09
    for _ in range(40):
        x, P = k.local_step(x, P, np.zeros(2), np.array((1.0, 0.0, 0.0, 0.0)))
    assert inner.second_order_lever[0] > 0.09 * 1.9
    fus = GlobalFusion(k, "kalman", "none")
    assert fus.second_order
    rep = GlobalReply(np.r_[np.asarray(x)[:2], 0.0], np.array((0.01, 0.01, NO_HEADING_VAR)), (0.0, 0.0), (0.0, 0.0),
                      0.0, 0.0, 1.0)
    x, P, outcome = fus.apply(x, P, rep, 2.0)
    assert outcome == "applied"
    assert np.all(inner.second_order_lever == 0.0) and np.all(k.second_order_lever == 0.0)
    x, P = k.local_step(x, P, np.zeros(2), np.array((1.0, 0.0, 0.0, 0.0)))
    assert k.second_order_lever == pytest.approx(inner.second_order_lever) and inner.second_order_lever[0] > 0.0


def test_a_failed_history_correction_keeps_the_lever():
    """With the history, the lever is rewound to the capture entry and zeroed for the replay; a correction
    that comes out non-finite (``history_correction_failed``) leaves x, P and the lever as they were
    (review finding: the lever was lost)."""
    from evloc_drake.estimation.history import DelayedFusionHistory
    k = _kernel(True)
    x, P = k.initial_state(np.array((0.0, 0.0, 0.0, 0.3, 0.0)))
    P = np.array(P, dtype=float)
    P[2, 2] = 0.05
    hist = DelayedFusionHistory(k, capacity=40, Ts=0.05)
    fus = GlobalFusion(k, "kalman", "history", history=hist)
    z_v = np.array((0.3, 0.0, 0.0, 0.0))
    for n in range(30):
        x, P = k.local_step(x, P, np.zeros(2), z_v)
        hist.push(0.05 * (n + 1), x, P, np.zeros(2), z_v)
    u0 = k.second_order_lever
    assert u0[0] > 0.01
    rep = GlobalReply(np.r_[np.asarray(x)[:2], 0.0], np.array((0.01, 0.01, NO_HEADING_VAR)), (0.0, 0.0),
                      (0.0, 0.0), 0.1, 0.1, 1.5, t_capture=1.4)
    real = fus._correct_at

    def non_finite(*a, **kw):
        out = real(*a, **kw)
        return None if out is None else (np.full_like(out[0], np.nan), out[1])
    fus._correct_at = non_finite
    x1, P1, outcome = fus.apply(np.array(x, dtype=float), P.copy(), rep, 1.5)
    assert outcome == "history_correction_failed"
    assert np.array_equal(x1, x) and k.second_order_lever == pytest.approx(u0, rel=1e-12)
