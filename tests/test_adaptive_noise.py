"""Adaptive noise (estimation/adaptive.py) on synthetic streams with known answers."""
import math

import numpy as np
import pytest

from evloc_drake.estimation.adaptive import (AdaptiveNoiseKernel, HeadingScale, InnovationScale, RedundantChannelsR, psd_part,
                                             redundant_groups)
from evloc_drake.estimation.kalman import kf_update
from evloc_drake.estimation.variants import make_filter


def _three_sensors(sig, n, seed=0, signal=None):
    """n samples of a yaw rate (a random walk, or ``signal``) read by sensors of std ``sig``."""
    rng = np.random.default_rng(seed)
    noise = np.asarray(sig) * rng.standard_normal((n, len(sig)))
    w = np.cumsum(0.05 * rng.standard_normal(n)) if signal is None else signal
    return w[:, None] + noise


def test_grubbs_estimate_converges_to_the_true_variances_whatever_the_signal():
    sig = np.array([0.05, 0.07, 0.1])
    R0 = np.array([0.015, 0.023, 0.088])            # configured: Table 8.1's yaw-rate channels
    est = RedundantChannelsR(R0, [[0, 1, 2]], window=1200)
    for z in _three_sensors(sig, 300):
        est.update(z)
    # 300 of 1200 samples held: the mean divides by the count, not the window length (that gives 1/4)
    np.testing.assert_allclose(est.r, sig ** 2, rtol=0.35)
    for z in _three_sensors(sig, 4000, seed=1):
        est.update(z)
    np.testing.assert_allclose(est.r, sig ** 2, rtol=0.2)
    # the signal does not enter: a fast-turning robot gives the same answer
    t = np.arange(4000) * 0.05
    est1, est2 = RedundantChannelsR(R0, [[0, 1, 2]], window=1200), RedundantChannelsR(R0, [[0, 1, 2]], window=1200)
    for z1, z2 in zip(_three_sensors(sig, 4000, seed=1), _three_sensors(sig, 4000, seed=1, signal=2.0 * np.sin(t))):
        est1.update(z1)
        est2.update(z2)
    np.testing.assert_allclose(est2.r, est1.r, rtol=1e-6)


def test_grubbs_window_normalisation_and_single_channels():
    sig = [0.1, 0.1, 0.1]
    est = RedundantChannelsR([1.0, 1.0, 1.0, 0.5], [[0, 1, 2]], window=1000, min_samples=10)
    for z in _three_sensors(sig, 200):
        est.update(np.r_[z, 7.0])
    # 200 samples in a 1000 window: dividing by the window would give 0.2 x the true 0.01
    np.testing.assert_allclose(est.r[:3], 0.01, rtol=0.25)
    assert est.r[3] == 0.5                            # the single channel keeps its configured variance
    assert est.count == 200


def test_grubbs_bounds_bad_input_and_state_roundtrip():
    est = RedundantChannelsR([1.0, 1.0, 1.0], [[0, 1, 2]], window=50, min_samples=5, floor=0.1)
    for _ in range(20):
        est.update([0.0, 0.0, 0.0])                  # identical readings: variance 0, clipped to the floor
    np.testing.assert_allclose(est.r, 0.1)
    s = est.get_state()
    assert est.update([math.nan, 0.0, 0.0]) is est.r and est.skipped == 1
    est.update([1.0, -1.0, 0.0])
    est.set_state(s)
    np.testing.assert_array_equal(est.get_state(), s)
    with pytest.raises(ValueError):
        RedundantChannelsR([1.0, 1.0], [[0, 1]])      # two channels cannot separate their noises
    with pytest.raises(ValueError):
        RedundantChannelsR([0.0, 1.0, 1.0], [[0, 1, 2]])
    assert redundant_groups(make_filter("KF2s4m").H_v) == [[1, 2, 3]]


def _random_walk(q_true, q, r_true, r, n=1500, seed=0, window=400):
    """KF on a 2-D random walk (x, y independent) with a direct fix after 1..20 steps (as an event
    trigger gives them); the model's growth ``q`` per step is scaled by the estimator's alpha, the
    fix covariance ``r`` by its beta."""
    rng = np.random.default_rng(seed)
    sc = InnovationScale(window=window, min_fixes=20)
    xt, x, P = np.zeros(2), np.zeros(2), np.eye(2) * 1e-2
    for _ in range(n):
        m = int(rng.integers(1, 21))
        xt = xt + math.sqrt(m * q_true) * rng.standard_normal(2)
        P0 = P + m * q * np.eye(2)                     # the model alone
        Pm = P0 + (sc.alpha - 1.0) * m * q * np.eye(2)  # with the adaptive growth
        z = xt + math.sqrt(r_true) * rng.standard_normal(2)
        R = r * np.eye(2)
        sc.observe(z - x, P0, m * q, R)
        x, P, _, _ = kf_update(x, Pm, z, np.eye(2), sc.beta * R)
    return sc


@pytest.mark.parametrize("seed", [0])
def test_innovation_scale_learns_the_missing_process_noise(seed):
    # the truth wanders 10x faster than the model says: alpha -> 10 (10 grid points a decade)
    sc = _random_walk(q_true=1e-4, q=1e-5, r_true=1e-4, r=1e-4, seed=seed)
    assert sc.alpha == pytest.approx(10.0, rel=0.3)
    assert sc.beta < 1.6
    assert sc.mean_nis(sc.alpha, sc.beta) == pytest.approx(2.0, rel=0.2)
    # the fix is 10x noisier than assumed: beta -> 10 (alpha can take a little of it)
    sc = _random_walk(q_true=1e-5, q=1e-5, r_true=1e-3, r=1e-4, seed=seed)
    assert 6.0 <= sc.beta <= 12.6
    assert sc.alpha <= 3.2
    # the model is right: both stay at 1
    sc = _random_walk(q_true=1e-5, q=1e-5, r_true=1e-4, r=1e-4, seed=seed)
    assert sc.alpha <= 1.3 and sc.beta <= 1.3


def test_innovation_scale_prior_decides_what_the_window_cannot():
    # R dwarfs P: the innovations say nothing about alpha, which stays at 1 (no query storm)
    sc = InnovationScale(window=15, min_fixes=3)
    rng = np.random.default_rng(3)
    for _ in range(60):
        sc.observe(1.5 * rng.standard_normal(2), np.eye(2) * 1e-3, 1e-4, np.eye(2) * 2.25)
    assert sc.alpha < 1.6
    assert sc.beta < 1.6
    # bad input is skipped and counted; scales never below 1
    a = sc.alpha
    assert sc.observe([math.nan, 0.0], np.eye(2), 0.1, np.eye(2)) == (a, sc.beta) and sc.skipped == 1
    sc2 = InnovationScale(window=5, min_fixes=1)
    for _ in range(5):
        sc2.observe([0.0, 0.0], np.eye(2), 0.5, np.eye(2))
    assert sc2.alpha == 1.0 and sc2.beta == 1.0
    s = sc.get_state()
    sc.observe([1.0, 1.0], np.eye(2), 0.1, np.eye(2))
    sc.set_state(s)
    np.testing.assert_array_equal(sc.get_state(), s)


def test_psd_part():
    D = np.array([[1.0, 0.0], [0.0, -2.0]])
    np.testing.assert_allclose(psd_part(D), [[1.0, 0.0], [0.0, 0.0]], atol=1e-12)
    A = np.array([[2.0, 1.0], [1.0, 2.0]])
    np.testing.assert_allclose(psd_part(A), A, atol=1e-12)


def test_adaptive_kernel_learns_a_noisier_gyro_and_leaves_speed_alone():
    base = make_filter("KF2s4m")
    R_cfg = np.diag(base.R_v).copy()
    k = AdaptiveNoiseKernel(base, window=400)
    rng = np.random.default_rng(0)
    sig = np.array([0.01, 0.05, 0.08, 0.12])          # true: encoders, gyro, compass (rad/s)
    x, P = k.initial_state(np.zeros(5))
    v, w = 0.14, 0.0
    for i in range(2000):
        w = 0.8 * math.sin(0.02 * i)
        z = np.array([v, w, w, w]) + sig * rng.standard_normal(4)
        x, P = k.local_step(x, P, np.zeros(2), z)
    np.testing.assert_allclose(k.adapter.r[1:], sig[1:] ** 2, rtol=0.3)
    assert k.adapter.r[0] == R_cfg[0]
    np.testing.assert_allclose(np.diag(base.R_v), k.adapter.r, rtol=1e-12)   # the kernel uses it
    assert abs(x[4] - w) < 0.1
    with pytest.raises(ValueError):
        AdaptiveNoiseKernel(make_filter("EKF5s4m"))


def test_adaptive_kernel_scales_the_pose_growth_and_the_fix_covariance():
    base = make_filter("KF2s4m")
    ref = make_filter("KF2s4m")
    k = AdaptiveNoiseKernel(base)
    k.adapter.scale.alpha, k.adapter.scale.beta = 4.0, 3.0
    k.adapter.heading.beta = 2.0
    x, P = k.initial_state(np.zeros(5))
    xr, Pr = ref.initial_state(np.zeros(5))
    z = np.array([0.14, 0.1, 0.1, 0.1])
    x1, P1 = k.local_step(x, P, np.zeros(2), z)
    xr1, Pr1 = ref.local_step(xr, Pr, np.zeros(2), z)
    np.testing.assert_allclose(x1, xr1, atol=1e-12)
    D = psd_part(Pr1[:3, :3] - Pr[:3, :3])
    g = 0.5 * (D[0, 0] + D[1, 1])
    np.testing.assert_allclose(P1[:2, :2] - Pr1[:2, :2], 3.0 * g * np.eye(2), rtol=1e-9, atol=1e-15)
    assert P1[2, 2] - Pr1[2, 2] == pytest.approx(3.0 * D[2, 2])
    assert np.all(np.linalg.eigvalsh(P1[:3, :3]) > 0)
    R = np.diag([1e-4, 1e-4, 1e-5])
    out = k.note_global_innovation(np.zeros(3), np.zeros(3), P1[:3, :3], R)
    np.testing.assert_allclose(out, np.diag([3e-4, 3e-4, 2e-5]))      # xy by beta, the heading by beta_th
    assert k.adapter.scale.g_acc == 0.0 and k.adapter.scale.count == 1
    assert k.adapter.heading.g_acc == 0.0 and k.adapter.heading.count == 1
    # a fix without a heading (GPS) leaves the heading scale alone
    k.note_global_innovation(np.zeros(3), np.zeros(3), P1[:3, :3], np.diag([1e-4, 1e-4, 1e6]))
    assert k.adapter.heading.count == 1


@pytest.mark.parametrize("true_scale", [1.0, 9.0])
def test_heading_scale_recovers_a_noisier_camera_heading(true_scale):
    """Heading innovations nu = e_prior + v with e_prior ~ N(0, p0), v ~ N(0, s r): beta_th near s (the x3
    camera's 0.03 rad against its configured 0.01 is s = 9) over a window of 15 fixes, prior p0 = 2 r."""
    rng = np.random.default_rng(5)
    est = []
    for rep in range(40):
        hs = HeadingScale(window=15)
        r, p0 = 1e-4, 2e-4
        for _ in range(15):
            nu = rng.normal(0.0, math.sqrt(p0)) + rng.normal(0.0, math.sqrt(true_scale * r))
            hs.observe(nu, p0, 0.0, r)
        est.append(hs.beta)
    med = float(np.median(est))
    assert med == pytest.approx(true_scale, rel=0.35)
    assert HeadingScale().observe(math.nan, 1.0, 0.0, 1.0) == 1.0


def _scalar_heading_filter(true_scale, note=True, reps=30, fixes=40, r=1e-5, g=1e-3):
    """A 1-D heading filter fed by HeadingScale: the heading walks by N(0, g) between fixes, the fix has
    variance true_scale * r, and the prior at each fix (about 1e-3) dwarfs r, as with the default camera
    heading r = 1e-5 (Table 8.1). Median beta_th after ``fixes`` fixes, over ``reps`` runs."""
    rng = np.random.default_rng(7)
    est = []
    for _ in range(reps):
        hs = HeadingScale(window=15)
        th = x = 0.0
        P = 1e-4
        for _ in range(fixes):
            th += rng.normal(0.0, math.sqrt(g))
            P += g
            nu = th + rng.normal(0.0, math.sqrt(true_scale * r)) - x
            k = P / (P + hs.observe(nu, P, g, r) * r)
            x += k * nu
            P *= 1.0 - k
            if note:
                hs.note_correction(k * nu)
        est.append(hs.beta)
    return float(np.median(est))


@pytest.mark.parametrize("true_scale, lo, hi", [(1.0, 1.0, 1.3), (30.0, 8.0, 40.0), (90.0, 40.0, 100.0)])
def test_heading_scale_sees_the_posterior_a_noisier_camera_leaves(true_scale, lo, hi):
    """Where the prior dwarfs r, only the posterior tells a 30x or 90x noisier camera heading (each fix's
    heading error carried to the next innovation): 12.6 and 79 with the re-run filter (medians); the
    innovations' variance alone (no correction replayed) leaves beta_th at 1 in both."""
    assert lo <= _scalar_heading_filter(true_scale) <= hi
    if true_scale > 1.0:
        assert _scalar_heading_filter(true_scale, note=False) < 1.3


def test_a_fix_without_heading_does_not_take_the_last_ones_correction():
    """A heading fix the gate refused (no correction noted), then a fix without a heading fused: its heading
    move (through the covariance) is not the refused fix's."""
    k = AdaptiveNoiseKernel(make_filter("KF2s4m"))
    P = np.diag([1e-3, 1e-3, 1e-3])
    k.note_global_innovation(np.array([0.0, 0.0, 1.0]), np.zeros(3), P, np.diag([1e-4, 1e-4, 1e-4]))
    assert k.adapter.heading.pending
    k.note_global_innovation(np.array([0.01, 0.0, 0.0]), np.zeros(3), P, np.diag([1e-4, 1e-4, 1e6]))
    k.note_global_correction(np.zeros(3), np.array([0.005, 0.0, 0.003]))
    assert k.adapter.heading._buf[0, 5] == 0.0 and k.adapter.heading.count == 1


def test_heading_scale_objective_is_the_rerun_filter_in_time_order():
    """Window 4 after 6 fixes (the ring has wrapped), one fix gated, one a pose reset: the objective against
    the recursion written out by hand for the last four fixes, oldest first."""
    hs = HeadingScale(window=4, min_fixes=1)
    fixes = [(0.02, 2e-3, 1e-3, 1e-5, 0.019), (-0.01, 1.5e-3, 1e-3, 2e-5, -0.009), (0.03, 1.2e-3, 8e-4, 1e-5, None),
             (0.015, 1.9e-3, 9e-4, 1e-5, "reset"), (0.025, 1.3e-3, 6e-4, 2e-5, 0.02),
             (-0.02, 1.1e-3, 7e-4, 3e-5, None)]
    for nu, p0, g, r, dth in fixes:
        hs.observe(nu, p0, g, r, alpha=1.5)
        if dth == "reset":
            hs.note_correction(nu, reset=True)
        elif dth is not None:
            hs.note_correction(dth)
    beta, alpha = 7.0, 1.5
    total, delta, post = 0.0, 0.0, None
    for j, (nu, p0, g, r, dth) in enumerate(fixes[2:]):
        p = p0 + (alpha - 1.0) * g if j == 0 else post + alpha * g
        s_j = p + beta * r
        nu_h = nu - delta
        total += math.log(s_j) + min(hs.nis_cap, nu_h ** 2 / s_j)
        if dth == "reset":
            post, delta = beta * r, 0.0
        elif dth is not None:
            k = p / s_j
            post, delta = (1.0 - k) * p, delta + k * nu_h - dth
        else:
            post = p
    expected = total / 4 + math.log(beta) ** 2 / (2.0 * math.log(10.0) ** 2 * 4)
    assert hs.objective(beta, alpha) == pytest.approx(expected, rel=1e-12)


def test_heading_scale_replays_only_the_fix_it_observed():
    hs = HeadingScale(window=4)
    hs.note_correction(0.1)                  # nothing observed yet: ignored
    assert hs.count == 0 and not hs.pending
    hs.observe(0.01, 1e-3, 1e-3, 1e-5)
    hs.note_correction(2.0 * math.pi + 0.01)  # wrapped
    assert hs._buf[0, 4] == pytest.approx(0.01) and hs._buf[0, 5] == 1.0
    hs.note_correction(0.5)                  # the same fix twice: ignored
    assert hs._buf[0, 4] == pytest.approx(0.01)
    hs.pending = 1.0
    hs.observe(math.nan, 1e-3, 1e-3, 1e-5)   # skipped: the next correction is not its
    assert not hs.pending
    hs.note_correction(0.3)
    assert hs.count == 1 and hs.skipped == 1
    hs.observe(0.02, 1e-3, 1e-3, 1e-5)
    hs.note_correction(math.inf)
    assert hs.skipped == 2 and hs._buf[1, 5] == 0.0
    hs.observe(0.03, 1e-3, 1e-3, 1e-5)
    v = hs.get_state()
    hs2 = HeadingScale(window=4)
    hs2.set_state(v)
    assert hs2.pending == 1.0 and hs2.count == 3
    assert hs2.objective(3.0) == pytest.approx(hs.objective(3.0))


def test_adaptive_noise_in_a_diagram():
    # end to end (builder -> filter LeafSystem state -> fusion hooks): a 3x noisier robot, 40 s
    from evloc_drake.scenarios.builder import make_kernel, run_scenario
    from evloc_drake.scenarios.config import Scenario, apply_overrides
    sets = ["duration=40", "seed=1", "profile=default", "filter.adaptive_noise=true", "sensors.gyro_noise=0.06",
            "sensors.compass_noise=0.026", "sensors.camera_noise_xy=0.015"]
    sc = apply_overrides(Scenario(), sets)
    k, _ = make_kernel(sc)
    assert isinstance(k, AdaptiveNoiseKernel)         # outermost: its scale covers the motion noise
    r = run_scenario(sc)
    m = r.metrics
    assert m.global_queries > 0 and math.isfinite(m.mean_nees) and 0.05 < m.mean_nees < 10.0
    assert np.all(np.linalg.eigvalsh(r.pose_cov[:, :2, :2]) > 0)


def test_innovation_scale_waits_for_min_fixes_and_the_prior_splits_a_ridge():
    # 2 fixes far outside the model: the scales stay at 1 until the 3rd (min_fixes)
    sc = InnovationScale(window=15, min_fixes=3)
    for _ in range(2):
        sc.observe([3.0, 3.0], np.eye(2) * 0.1, 0.1, np.eye(2) * 0.1)
        assert (sc.alpha, sc.beta) == (1.0, 1.0)
    sc.observe([3.0, 3.0], np.eye(2) * 0.1, 0.1, np.eye(2) * 0.1)
    assert sc.alpha > 3.0 or sc.beta > 3.0
    # P0 = 0, g = 1, R = I: S = (alpha - 1 + beta) I, and NIS 2 at S = 4 I. The likelihood is flat along
    # alpha + beta = 5; the log-normal prior picks its symmetric point alpha = beta = 2.5 (grid 10^0.4;
    # the likelihood alone picks the grid pair nearest the ridge, (1, 10^0.6))
    sc = InnovationScale(window=15, min_fixes=3)
    for _ in range(15):
        sc.observe([2.0, 2.0], np.zeros((2, 2)), 1.0, np.eye(2))
    assert sc.alpha == pytest.approx(10 ** 0.4, rel=1e-9) and sc.beta == pytest.approx(10 ** 0.4, rel=1e-9)


def test_innovation_scale_caps_an_outlier():
    # 14 fixes at their expected NIS (2) and one kidnapping-sized outlier: the cap (50) keeps the scales at 1
    sc = InnovationScale(window=15, min_fixes=3)
    for i in range(15):
        sc.observe([100.0, 100.0] if i == 7 else [1.0, 1.0], 0.5 * np.eye(2), 0.1, 0.5 * np.eye(2))
    assert (sc.alpha, sc.beta) == (1.0, 1.0)
    assert sc.mean_nis() == pytest.approx((14 * 2.0 + 50.0) / 15, rel=1e-12)


def test_adaptive_kernel_reports_the_model_prior_and_growth_to_the_scale():
    # the fix enters InnovationScale with the prior *without* the adaptive growth (the plain kernel's
    # P) and the model's growth g since the last fix (sum over the steps)
    base, ref = make_filter("KF2s4m"), make_filter("KF2s4m")
    k = AdaptiveNoiseKernel(base)
    k.adapter.scale.alpha = 4.0
    x, P = k.initial_state(np.zeros(5))
    xr, Pr = ref.initial_state(np.zeros(5))
    z = np.array([0.14, 0.1, 0.1, 0.1])
    g_sum = 0.0
    for _ in range(3):
        Pr0 = Pr
        x, P = k.local_step(x, P, np.zeros(2), z)
        xr, Pr = ref.local_step(xr, Pr, np.zeros(2), z)
        D = psd_part(Pr[:3, :3] - Pr0[:3, :3])
        g_sum += 0.5 * (D[0, 0] + D[1, 1])
    sc = k.adapter.scale
    assert sc.g_acc == pytest.approx(g_sum, rel=1e-9) and g_sum > 0
    assert sc.infl_acc == pytest.approx(3.0 * g_sum, rel=1e-9)
    k.note_global_innovation(np.array([0.01, 0.0, 0.0]), x[:3], P[:3, :3], np.diag([1e-4, 1e-4, 1e-5]))
    row = sc._buf[0]                                   # nu0, nu1, P0 (xx, xy, yy), g, R (xx, xy, yy)
    np.testing.assert_allclose(row[2:5], [Pr[0, 0], Pr[0, 1], Pr[1, 1]], rtol=1e-9, atol=1e-15)
    assert row[5] == pytest.approx(g_sum, rel=1e-9)
    np.testing.assert_allclose(row[:2], [0.01 - x[0], -x[1]], rtol=1e-12)


def test_motion_noise_follows_the_adapted_yaw_rate_shares():
    """A 10x noisier gyro: the Grubbs R_v of the gyro channel grows, the local KF weighs the encoders more,
    and the odometry error model's shares follow (fused_yaw_weights of the adapted R_v); the gyro's white
    noise stays the prior."""
    from evloc_drake.models import odometry_error as odo
    from evloc_drake.scenarios.builder import make_kernel
    from evloc_drake.scenarios.config import Scenario, apply_overrides
    k, _ = make_kernel(apply_overrides(Scenario(), ["profile=default", "filter.adaptive_noise=true"]))
    motion = k.wrapped
    em0 = motion.error_model
    x, P = k.initial_state(np.array([0.0, 0.0, 0.0, 0.1, 0.2]))
    rng = np.random.default_rng(4)
    for _ in range(200):
        n = rng.standard_normal(4)
        z = np.array([0.1 + 0.01 * n[0], 0.2 + 0.02 * n[1], 0.2 + 0.2 * n[2], 0.2 + 0.03 * n[3]])
        x, P = k.local_step(x, P, np.zeros(2), z)
    r = k.adapter.r
    assert r[2] == pytest.approx(0.04, rel=0.3) and r[1] == pytest.approx(4e-4, rel=0.4)
    w_enc, w_gyr = odo.fused_yaw_weights(r)
    em = motion.error_model
    assert (em.heading_weight, em.gyro_weight) == pytest.approx((w_enc, w_gyr), rel=1e-12)
    assert em.heading_weight > 0.7 > em0.heading_weight and em.gyro_weight < 0.01 < em0.gyro_weight
    assert em.gyro_noise_sigma == em0.gyro_noise_sigma and motion.consider.model is em
