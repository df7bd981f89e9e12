"""Cooperative updates: TCLA (Alg. 13), ECLA (Alg. 14), covariance intersection, events, NEES."""

import math

import numpy as np
import pytest

from evloc_drake.estimation import cooperative as co
from evloc_drake.models import relative as rel


def test_pose_correct_scalar_hand_case_and_wrap():
    x = np.zeros(3)
    P = np.eye(3)
    x1, P1, st, nis = co.pose_correct(x, P, np.array([2.0, 0.0, 0.0]), np.eye(3), np.eye(3))
    assert st == co.OK
    assert x1 == pytest.approx([1.0, 0.0, 0.0])
    assert P1 == pytest.approx(0.5 * np.eye(3))
    assert nis == pytest.approx(4.0 / 2.0)
    # angle innovation across the +-pi cut: 3.1 -> -3.1 is +0.083, not -6.2
    x = np.array([0.0, 0.0, 3.1])
    x2, _, _, _ = co.pose_correct(x, np.eye(3), np.array([0.0, 0.0, -3.1]), np.eye(3), np.eye(3))
    d = rel.wrap(2 * np.pi - 6.2)
    assert rel.wrap(x2[2] - 3.1) == pytest.approx(0.5 * d)


def test_pose_correct_block_only_keeps_velocity_block():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((5, 5))
    P = A @ A.T + np.eye(5)
    x = np.arange(5.0)
    H = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    xb, Pb, st, _ = co.pose_correct(x, P, np.array([1.0, 2.0]), H, 0.1 * np.eye(2), block_only=True)
    assert st == co.OK
    assert xb[3:] == pytest.approx(x[3:])
    assert Pb[3:, :] == pytest.approx(P[3:, :])
    xf, Pf, _, _ = co.pose_correct(x, P, np.array([1.0, 2.0]), H, 0.1 * np.eye(2))
    assert not np.allclose(xf[3:], x[3:])  # full EKF moves the correlated velocities
    assert np.trace(Pf[:3, :3]) == pytest.approx(np.trace(Pb[:3, :3]))  # same pose-block update


def test_refusals_leave_state_untouched():
    x, P = np.zeros(3), np.eye(3)
    x1, P1, st, _ = co.pose_correct(x, P, np.array([np.nan, 0, 0]), np.eye(3), np.eye(3))
    assert st == co.REFUSED_NAN and x1 is x and P1 is P
    x1, P1, st, _ = co.pose_correct(x, 0 * P, np.zeros(3), np.eye(3), -np.eye(3))
    assert st == co.REFUSED_SINGULAR and x1 is x
    bad = co.NeighbourInfo(2, np.array([1.0, np.nan, 0.0]), np.eye(3))
    x1, _, st, n = co.tcla_update(x, P, [bad], {2: co.Detection(2, 1.0, 0.0)}, 0.01, 0.01)
    assert st == co.REFUSED_NAN and n == 0 and x1 is x
    x1, _, st, _ = co.tcla_update(x, P, [], {}, 0.01, 0.01)
    assert st == co.REFUSED_NONE


def test_tcla_single_neighbour_matches_manual_ekf():
    p1 = np.array([0.2, -0.1, 0.3])
    p2 = np.array([2.0, 1.0, -1.0])
    P1 = np.diag([0.04, 0.09, 0.01])
    P2 = np.diag([0.01, 0.02, 0.005])
    rho, phi = 2.1, 0.2
    info = co.NeighbourInfo(7, p2, P2)
    x, P, st, m = co.tcla_update(p1.copy(), P1.copy(), [info], {7: co.Detection(7, rho, phi)}, 1e-3, 4e-4)
    assert st == co.OK and m == 2
    dx, dy = p2[:2] - p1[:2]
    q = dx * dx + dy * dy
    h = np.array([math.sqrt(q), math.atan2(dy, dx) - p1[2]])
    H = np.array([[-dx / math.sqrt(q), -dy / math.sqrt(q), 0], [dy / q, -dx / q, -1]])
    G = -H[:, :3].copy(); G[:, 2] = 0
    R = np.diag([1e-3, 4e-4]) + G @ P2 @ G.T
    S = H @ P1 @ H.T + R
    K = P1 @ H.T @ np.linalg.inv(S)
    assert x == pytest.approx(p1 + K @ (np.array([rho, phi]) - h), abs=1e-12)
    assert P == pytest.approx(P1 - K @ H @ P1, abs=1e-12)


def test_tcla_monte_carlo_consistency_and_mutual_rows():
    """Prior N(x_true, P1); neighbour pose from N(p2, P2); noisy (rho, phi) both ways.  A consistent
    stacked update has mean NEES ~ 3 and its covariance lower than the prior."""
    rng = np.random.default_rng(11)
    p1 = np.array([0.0, 0.0, 0.4])
    p2 = np.array([2.5, 1.0, 2.0])
    P1 = np.diag([0.02, 0.02, 0.004])
    P2 = np.diag([0.002, 0.002, 0.001])
    vr, vp = 0.01**2, 0.01**2
    L1, L2 = np.linalg.cholesky(P1), np.linalg.cholesky(P2)
    ne = []
    for _ in range(3000):
        xhat = p1 + L1 @ rng.standard_normal(3)
        p2hat = p2 + L2 @ rng.standard_normal(3)
        r12, f12 = rel.range_bearing(p1, p2)
        r21, f21 = rel.range_bearing(p2, p1)
        e = rng.standard_normal(4) * math.sqrt(vr)
        info = co.NeighbourInfo(2, p2hat, P2, rho_nb=r21 + e[2], phi_nb=f21 + e[3])
        det = {2: co.Detection(2, r12 + e[0], f12 + e[1])}
        x, P, st, m = co.tcla_update(xhat, P1.copy(), [info], det, vr, vp)
        assert st == co.OK and m == 4
        ne.append(co.nees(co.pose_error(x, p1), P))
    assert np.trace(P) < 0.2 * np.trace(P1)
    assert np.mean(ne) == pytest.approx(3.0, rel=0.12)


def test_ecla_case1_kf_is_information_sum():
    P = np.diag([0.05, 0.04, 0.02])
    x = np.array([0.1, 0.0, 0.05])
    p1 = np.zeros(3)
    p2 = np.array([1.5, 0.5, 1.0])
    r12, f12 = rel.range_bearing(p1, p2)
    _, f21 = rel.range_bearing(p2, p1)
    info = co.NeighbourInfo(3, p2, np.diag([1e-3, 1e-3, 1e-3]), rho_nb=r12, phi_nb=f21)
    meas = co.relative_measurements(x, [info], {3: co.Detection(3, r12, f12)}, 1e-4, 1e-4)
    assert len(meas) == 1 and meas[0].case == rel.CASE_MUTUAL
    assert meas[0].z == pytest.approx(p1, abs=1e-12)  # exact measurement gives the true pose
    x1, P1, n, nb = co.ecla_update(x, P, meas)
    assert (n, nb) == (1, 0)
    Pexp = np.linalg.inv(np.linalg.inv(P) + np.linalg.inv(meas[0].R))
    assert P1 == pytest.approx(Pexp, abs=1e-12)
    assert co.CooperativeTrigger(co.TriggerConfig()).ra(P1) < co.CooperativeTrigger(co.TriggerConfig()).ra(P)


def test_case_selection_from_available_measurements():
    p2 = np.array([1.0, 0.0, np.pi])
    infos = [co.NeighbourInfo(2, p2, 1e-3 * np.eye(3), rho_nb=1.0, phi_nb=0.0),    # sees us
             co.NeighbourInfo(3, p2, 1e-3 * np.eye(3)),                            # does not
             co.NeighbourInfo(4, p2, 1e-3 * np.eye(3), rho_nb=1.0, phi_nb=0.0),
             co.NeighbourInfo(5, p2, 1e-3 * np.eye(3))]                            # nothing at all
    dets = {2: co.Detection(2, 1.0, 0.0), 3: co.Detection(3, 1.0, 0.0)}
    meas = co.relative_measurements(np.zeros(3), infos, dets, 1e-4, 1e-4)
    assert [(m.neighbour, m.case) for m in meas] == [(2, 1), (3, 2), (4, 3)]
    for m in meas:
        assert m.z[:2] == pytest.approx([0.0, 0.0], abs=1e-12)


def test_select_best_and_discard():
    mk = lambda s, case, rho, nb: rel.RelativeMeasurement(case, np.zeros(2), s * np.eye(2), rel.H_XY, nb, rho)
    ms = [mk(0.3, 2, 1.0, 1), mk(0.1, 2, 4.0, 2), mk(0.1, 1, 2.0, 3), mk(5.0, 2, 0.5, 4)]
    kept, nd = co.select_measurements(ms, best_only=True)
    assert nd == 0 and [m.neighbour for m in kept] == [3]  # tie on score -> Case 1 first
    kept, nd = co.select_measurements(ms, best_only=False, max_range=3.0, max_score=1.0)
    assert nd == 2 and [m.neighbour for m in kept] == [3, 1]


def test_ci_fusing_with_itself_does_not_shrink():
    P = np.array([[0.04, 0.01, 0.0], [0.01, 0.03, 0.0], [0.0, 0.0, 0.01]])
    x = np.array([1.0, 2.0, 0.3])
    x1, P1, st, w = co.ci_correct(x, P, x.copy(), np.eye(3), P.copy())
    assert st == co.OK
    assert np.linalg.det(P1) == pytest.approx(np.linalg.det(P), rel=1e-6)
    _, Pk, _, _ = co.pose_correct(x, P, x.copy(), np.eye(3), P.copy())
    assert Pk == pytest.approx(0.5 * P)  # the Kalman update double-counts


def test_ci_stays_consistent_with_fully_correlated_measurement_kf_does_not():
    """Measurement error = our own error (neighbour built it from our information): KF is
    overconfident (NEES >> 3), CI is not (NEES <= 3)."""
    rng = np.random.default_rng(5)
    P = np.diag([0.04, 0.02, 0.01])
    R = np.diag([0.05, 0.03, 0.012])
    L = np.linalg.cholesky(P)
    nk, nc = [], []
    for _ in range(2000):
        e = L @ rng.standard_normal(3)
        x = e.copy()                  # truth = 0
        z = 0.9 * e + 0.01 * rng.standard_normal(3)
        xk, Pk, _, _ = co.pose_correct(x, P, z, np.eye(3), R)
        xc, Pc, _, _ = co.ci_correct(x, P, z, np.eye(3), R)
        nk.append(co.nees(xk, Pk))
        nc.append(co.nees(xc, Pc))
    assert np.mean(nk) > 4.5
    assert np.mean(nc) < 3.3


def test_ci_partial_observation_reduces_position_only_information():
    P = np.diag([1.0, 1.0, 0.1])
    x = np.zeros(3)
    x1, P1, st, w = co.ci_correct(x, P, np.array([0.5, -0.5]), rel.H_XY, 0.01 * np.eye(2))
    assert st == co.OK and 0 < w < 1
    assert P1[0, 0] < 0.05 and P1[1, 1] < 0.05
    assert x1[:2] == pytest.approx([0.5, -0.5], abs=0.05)


def test_ecla_sequential_two_neighbours_beats_one():
    P = np.diag([0.2, 0.2, 0.05])
    x = np.zeros(3)
    ms = [rel.RelativeMeasurement(2, np.zeros(2), 0.1 * np.eye(2), rel.H_XY, 1, 1.0),
          rel.RelativeMeasurement(2, np.zeros(2), 0.1 * np.eye(2), rel.H_XY, 2, 1.0)]
    _, P1, n1, _ = co.ecla_update(x, P, ms[:1])
    _, P2, n2, _ = co.ecla_update(x, P, ms)
    assert (n1, n2) == (1, 2)
    assert P1[0, 0] == pytest.approx(1 / (1 / 0.2 + 1 / 0.1))
    assert P2[0, 0] == pytest.approx(1 / (1 / 0.2 + 2 / 0.1))


def test_ecla_rb_variant_matches_tcla_for_one_neighbour_pose_block():
    p1 = np.array([0.2, -0.1, 0.3])
    P1 = np.diag([0.04, 0.09, 0.01])
    info = co.NeighbourInfo(7, np.array([2.0, 1.0, -1.0]), np.diag([0.01, 0.02, 0.005]))
    det = {7: co.Detection(7, 2.1, 0.2)}
    xt, Pt, _, _ = co.tcla_update(p1.copy(), P1.copy(), [info], det, 1e-3, 4e-4)
    xe, Pe, n, _ = co.ecla_rb_update(p1.copy(), P1.copy(), [info], det, 1e-3, 4e-4)
    assert n == 1
    assert xe == pytest.approx(xt, abs=1e-12) and Pe == pytest.approx(Pt, abs=1e-12)


def test_trigger_events():
    cfg = co.TriggerConfig(ra_lim=1.0, robot_area=1.0)
    tr = co.CooperativeTrigger(cfg)
    # 9 pi sqrt(det) = R_A;  det for sigma^2 = 0.05 -> 9 pi 0.05 = 1.41 > 1
    big = np.diag([0.05, 0.05, 0.01])
    small = np.diag([0.01, 0.01, 0.01])   # 0.283 < 1
    assert tr.check(big, [])[0] == 0          # N_D = 0: stays armed, no request
    r, ra = tr.check(big, [2])
    assert r == co.EV_AREA and ra == pytest.approx(9 * np.pi * 0.05)
    assert tr.check(small, [2])[0] == 0
    tr4 = co.CooperativeTrigger(co.TriggerConfig(ra_lim=1.0, robot_area=1.0, new_neighbour=True))
    assert tr4.check(small, [2])[0] == co.EV_NEW_NEIGHBOUR
    tr4.contacted([2])
    assert tr4.check(small, [2])[0] == 0          # contacted once while it stays in range
    assert tr4.check(small, [3])[0] == co.EV_NEW_NEIGHBOUR  # 2 left, 3 is new
    tr4.contacted([3])
    assert tr4.check(small, [2, 3])[0] == co.EV_NEW_NEIGHBOUR  # 2 came back
    tr5 = co.CooperativeTrigger(co.TriggerConfig(ra_lim=1.0, robot_area=1.0, nd_min=3))
    assert tr5.check(small, [1, 2])[0] == 0 and tr5.check(small, [1, 2, 4])[0] == co.EV_ND_MIN
    tr7 = co.CooperativeTrigger(co.TriggerConfig(ra_lim=1.0, robot_area=1.0, travel_distance=1.0))
    assert tr7.check(small, [1], pose=[0, 0, 0])[0] == 0
    assert tr7.check(small, [1], pose=[0.6, 0, 0])[0] == 0
    assert tr7.check(small, [1], pose=[0.6, 0.5, 0])[0] == co.EV_DISTANCE
    tr7.contacted([1])
    assert tr7.check(small, [1], pose=[0.7, 0.5, 0])[0] == 0


def test_nees_hand_values():
    assert co.nees([1.0, 2.0], np.diag([1.0, 4.0])) == pytest.approx(2.0)
    assert math.isnan(co.nees([1.0, 0.0], np.zeros((2, 2))))
    assert math.isnan(co.nees([np.nan, 0.0], np.eye(2)))


def test_odometry_ekf_predict_and_refusal():
    f = co.OdometryEKF()
    x, P = np.zeros(3), 1e-6 * np.eye(3)
    for _ in range(100):
        x, P = f.predict(x, P, 0.5, 0.0, 0.02)
    assert x == pytest.approx([1.0, 0.0, 0.0], abs=1e-12)
    # along-track variance = sigma_v^2 T + q T + P0 = 0.06^2 * 2 + 1e-5 * 2 + 1e-6
    assert P[0, 0] == pytest.approx(0.0072 + 2e-5 + 1e-6, rel=1e-9)
    assert P[1, 1] > 1e-5 and P[2, 2] > 1e-6
    x2, P2 = f.predict(x, P, math.nan, 0.0, 0.02)
    assert x2 is x and P2 is P


def test_odometry_ekf_monte_carlo_covariance():
    """The (5.42) propagation matches the spread of poses driven with the modelled velocity noise."""
    f = co.OdometryEKF(a_v=0.1, b_v=0.01, a_w=0.1, b_w=0.02, q_p=(0, 0, 0))
    dt, n, M = 0.05, 100, 4000
    v, w = 0.3, 0.2
    rng = np.random.default_rng(2)
    x, P = np.zeros(3), np.zeros((3, 3))
    for _ in range(n):
        x, P = f.predict(x, P, v, w, dt)
    sv, sw = 0.1 * v + 0.01, 0.1 * w + 0.02
    X = np.zeros((M, 3))
    for _ in range(n):
        vv = v + sv / math.sqrt(dt) * rng.standard_normal(M)
        ww = w + sw / math.sqrt(dt) * rng.standard_normal(M)
        mid = X[:, 2] + 0.5 * dt * ww
        X[:, 0] += dt * vv * np.cos(mid)
        X[:, 1] += dt * vv * np.sin(mid)
        X[:, 2] += dt * ww
    S = np.cov(X.T)
    assert S == pytest.approx(P, rel=0.1, abs=2e-4)


def test_innovation_gate_refuses_outliers_in_every_update():
    x, P = np.zeros(3), 0.01 * np.eye(3)
    # 1 m off with sigma ~0.14 m: nis = 1/0.02 = 50 per row >> gate 4
    x1, P1, st, nis = co.pose_correct(x, P, np.array([1.0, 0.0]), rel.H_XY, 0.01 * np.eye(2), gate=4.0)
    assert st == co.REFUSED_GATE and x1 is x and nis == pytest.approx(50.0)
    x1, _, st, _ = co.pose_correct(x, P, np.array([0.1, 0.0]), rel.H_XY, 0.01 * np.eye(2), gate=4.0)
    assert st == co.OK and x1[0] == pytest.approx(0.05)
    m_bad = rel.RelativeMeasurement(2, np.array([1.0, 0.0]), 0.01 * np.eye(2), rel.H_XY, 1, 1.0)
    _, _, n, nb = co.ecla_update(x, P, [m_bad], gate=4.0)
    assert (n, nb) == (0, 1)
    _, _, n, nb = co.ecla_update(x, P, [m_bad], fusion="ci", gate=4.0)
    assert (n, nb) == (0, 1)
    info = co.NeighbourInfo(2, np.array([2.0, 0.0, 0.0]), 1e-4 * np.eye(3))
    x1, _, st, _ = co.tcla_update(x, P, [info], {2: co.Detection(2, 3.0, 0.0)}, 1e-3, 1e-4, gate=4.0)
    assert st == co.REFUSED_GATE and x1 is x
    _, _, n, nb = co.ecla_rb_update(x, P, [info], {2: co.Detection(2, 3.0, 0.0)}, 1e-3, 1e-4, gate=4.0)
    assert (n, nb) == (0, 1)


def test_tcla_iterated_update_is_consistent_where_the_single_ekf_step_is_not():
    # one G_RL robot with a 0.5 m prior meets an advanced neighbour (P = 0) 1.4 m away: the single EKF
    # step linearises (7.1) at the prior mean and comes out grossly overconfident; relinearising
    # (iterations > 1) brings the mean NEES back to the state dimension (3)
    rng = np.random.default_rng(0)
    sr, sp = 0.05, 0.02
    x_true = np.array([5.0, 5.0, 0.3])
    p2 = np.array([6.0, 6.0, -0.5])
    P0 = np.diag([0.25, 0.25, 0.05])
    r12, f12 = rel.range_bearing(x_true, p2)
    r21, f21 = rel.range_bearing(p2, x_true)
    out = {1: [], 5: []}
    for _ in range(300):
        x = x_true + rng.multivariate_normal(np.zeros(3), P0)
        info = co.NeighbourInfo(1, p2, np.zeros((3, 3)), rho_nb=r21 + sr * rng.normal(),
                                phi_nb=f21 + sp * rng.normal())
        det = {1: co.Detection(1, r12 + sr * rng.normal(), f12 + sp * rng.normal())}
        for it in out:
            xn, Pn, st, n = co.tcla_update(x, P0, [info], det, sr ** 2, sp ** 2, iterations=it)
            assert st == co.OK and n == 4
            out[it].append(co.nees(co.pose_error(xn, x_true), Pn))
    assert np.mean(out[1]) > 50.0            # the thesis EKF step: ~190x too confident
    assert np.mean(out[5]) < 3.0 * 1.3       # 300 runs: chi2(900)/300 is 3 +- 0.25
    # iterations=1 is exactly the single EKF step
    xa, Pa, _, _ = co.tcla_update(x, P0, [info], det, sr ** 2, sp ** 2)
    xb, Pb, _, _ = co.tcla_update(x, P0, [info], det, sr ** 2, sp ** 2, iterations=1)
    np.testing.assert_array_equal(xa, xb)
    np.testing.assert_array_equal(Pa, Pb)
