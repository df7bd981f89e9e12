"""The second-order noise term of the Luft pair update (fusion_luft.range_bearing_second_order)."""
import math

import numpy as np
import pytest

from evloc_drake.estimation import fusion_luft as fl
from evloc_drake.estimation import luft_group as lg
from evloc_drake.models import relative as rel


def _h(d):
    """Range and (unwrapped) world bearing of the relative position d."""
    return np.array([math.hypot(d[0], d[1]), math.atan2(d[1], d[0])])


@pytest.mark.parametrize("d", [(1.0, 0.0), (0.7, -1.1), (-0.4, 0.3)])
def test_hessians_match_finite_differences(d):
    d = np.array(d)
    Hs = fl.range_bearing_hessians(d)
    eps = 1e-4
    for k in range(2):
        num = np.zeros((2, 2))
        for a in range(2):
            for b in range(2):
                ea, eb = eps * np.eye(2)[a], eps * np.eye(2)[b]
                num[a, b] = (_h(d + ea + eb)[k] - _h(d + ea - eb)[k] - _h(d - ea + eb)[k]
                             + _h(d - ea - eb)[k]) / (4 * eps * eps)
        assert np.allclose(Hs[k], num, atol=1e-5)


def test_second_order_known_answer_isotropic():
    # P_rel = s^2 I at range r: range bias s^2/(2r), extra range variance s^4/(2 r^2), bearing bias 0,
    # extra bearing variance s^4/r^4, no cross term (hand-computed from the Hessians)
    r, s2 = 1.5, 0.09
    bias, Rx = fl.range_bearing_second_order((0.3, -0.2, 1.0), (0.3 + r * math.cos(0.4), -0.2 + r * math.sin(0.4), 0.0),
                                             s2 * np.eye(2))
    assert bias == pytest.approx([s2 / (2 * r), 0.0], abs=1e-12)
    assert Rx == pytest.approx(np.array([[s2 ** 2 / (2 * r * r), 0.0], [0.0, s2 ** 2 / r ** 4]]), abs=1e-12)


def test_second_order_matches_monte_carlo_of_the_model():
    # the mean and covariance of h(d + e) - h(d) - H e, e ~ N(0, P_rel) small: bias and R_extra
    rng = np.random.default_rng(3)
    d = np.array([0.9, 0.5])
    P = np.array([[0.010, 0.004], [0.004, 0.006]])
    e = rng.multivariate_normal(np.zeros(2), P, size=200_000)
    _, H1, H2 = rel.own_rb_model(np.zeros(3), np.array([d[0], d[1], 0.0]))
    res = np.array([_h(d + ei) for ei in e]) - _h(d) - e @ H2[:, :2].T
    bias, Rx = fl.range_bearing_second_order(np.zeros(3), np.array([d[0], d[1], 0.0]), P)
    assert np.mean(res, axis=0) == pytest.approx(bias, rel=0.05)
    # third-order terms are ~|e|^3: 10 % on the covariance
    assert np.cov(res.T) == pytest.approx(Rx, rel=0.1, abs=2e-7)


def test_relative_position_cov():
    Pii = np.diag([0.2, 0.3, 0.1])
    Pjj = np.diag([0.05, 0.04, 0.01])
    C = np.zeros((3, 3))
    C[0, 0], C[0, 1] = 0.02, 0.01
    assert fl.relative_position_cov(Pii, Pjj, C) == pytest.approx(np.array([[0.21, -0.01], [-0.01, 0.34]]))


def _one_update(rng, P0, second_order):
    """A robot with prior P0 fuses one range/bearing of an exactly known robot 1 m ahead (iterated EKF).
    Returns its pose NEES."""
    truth = np.array([-1.0, 0.0, 0.0])
    a = fl.LuftRobot(1, truth + rng.multivariate_normal(np.zeros(3), P0), P0.copy())
    b = fl.LuftRobot(0, np.zeros(3), np.zeros((3, 3)))
    h, _, _ = rel.own_rb_model(truth, np.zeros(3))
    lin = lg.observer_rows(h[0] + 0.05 * rng.standard_normal(), h[1] + 0.02 * rng.standard_normal(), 0.05 ** 2,
                           0.02 ** 2)
    a.receive(b.outgoing(1), b.pose(), b.pose_cov(), lin(a.x, b.pose()), relinearize=lin, iterations=5,
              second_order=lg.observer_second_order if second_order else None)
    e = a.x - truth
    e[2] = rel.wrap(e[2])
    return float(e @ np.linalg.solve(a.P, e))


def test_second_order_cures_the_overconfident_close_range_update():
    # prior sd 0.5 m / 0.3 rad, 1 m range: the first-order (iterated) update is overconfident (pose NEES
    # ~5 where 3 is consistent); with the second-order noise it is not (~1.7)
    P0 = np.diag([0.25, 0.25, 0.09])
    first = np.mean([_one_update(np.random.default_rng(s), P0, False) for s in range(600)])
    second = np.mean([_one_update(np.random.default_rng(s), P0, True) for s in range(600)])
    assert first > 4.0
    assert 1.0 < second < 3.3


def test_zero_second_order_terms_change_nothing():
    rng = np.random.default_rng(0)
    outs = []
    for so in (None, lambda *a: (np.zeros(2), np.zeros((2, 2)))):
        a = fl.LuftRobot(1, np.array([-1.0, 0.1, 0.05]), np.diag([0.2, 0.2, 0.05]))
        b = fl.LuftRobot(0, np.zeros(3), np.diag([0.01, 0.01, 0.001]))
        lin = lg.observer_rows(1.02, 0.01, 0.0025, 0.0004)
        a.receive(b.outgoing(1), b.pose(), b.pose_cov(), lin(a.x, b.pose()), relinearize=lin, iterations=5,
                  second_order=so)
        outs.append((a.x.copy(), a.P.copy()))
    assert np.array_equal(outs[0][0], outs[1][0]) and np.array_equal(outs[0][1], outs[1][1])
    del rng


def test_second_order_noise_is_the_joint_update_with_inflated_R():
    Pii, Pjj = np.diag([0.2, 0.15, 0.05]), np.diag([0.05, 0.04, 0.01])
    xi, xj = np.array([-1.0, 0.1, 0.05]), np.array([0.0, 0.0, 0.3])
    rows = lg.observer_rows(1.02, 0.01, 0.0025, 0.0004)(xi, xj)
    _, Rx = lg.observer_second_order(xi, xj, Pii, Pjj, np.zeros((3, 3)))
    assert Rx[0, 0] > 0.0 and Rx[1, 1] > 0.0
    a = fl.LuftRobot(1, xi, Pii)
    b = fl.LuftRobot(0, xj, Pjj)
    a.receive(b.outgoing(1), b.pose(), b.pose_cov(), rows, second_order=lg.observer_second_order)
    J = fl.joint_update(Pii, Pjj, np.zeros((3, 3)), rows[0], rows[1], rows[2], rows[3] + Rx)
    assert a.P == pytest.approx(J["Pii"], abs=1e-12)
    assert a.x == pytest.approx(xi + J["Ki"] @ rows[0], abs=1e-12)
    # the audit's record keeps the sensor's noise: the second-order term is the filter's, not the error's
    assert a.last_gain[3] == pytest.approx(rows[3], abs=1e-15)
