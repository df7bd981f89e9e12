"""Relative sensing (7.1)-(7.9): hand-computed two-robot cases, closed forms, Monte Carlo."""

import numpy as np
import pytest

from evloc_drake.models import relative as rel


def test_wrap_interval():
    a = np.array([np.pi, -np.pi, 3 * np.pi, 0.1, -0.1 - 4 * np.pi])
    w = rel.wrap(a)
    assert np.allclose(w, [np.pi, np.pi, np.pi, 0.1, -0.1])


def test_range_bearing_hand_case():
    # R1 at origin facing +y; R2 at (1, 1): range sqrt2, world bearing 45deg, relative -45deg
    rho, phi = rel.range_bearing([0.0, 0.0, np.pi / 2], [1.0, 1.0, 0.0])
    assert rho == pytest.approx(np.sqrt(2))
    assert phi == pytest.approx(-np.pi / 4)
    # neighbour straight ahead -> phi = 0
    _, phi = rel.range_bearing([2.0, 3.0, 0.7], [2.0 + np.cos(0.7), 3.0 + np.sin(0.7), -1.0])
    assert phi == pytest.approx(0.0, abs=1e-12)


def test_bearing_sign_counterexample_of_spec():
    """Spec §2.4: R1 (0,0,0), R2 (1,0,pi/2): phi12 = 0, phi21 = +pi/2, true psi = 0."""
    p1, p2 = np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0, np.pi / 2])
    rho12, phi12 = rel.range_bearing(p1, p2)
    rho21, phi21 = rel.range_bearing(p2, p1)
    assert (rho12, phi12) == pytest.approx((1.0, 0.0))
    assert phi21 == pytest.approx(np.pi / 2)
    z = rel.case1_pose(p2, rho12, phi12, phi21)
    assert z == pytest.approx([0.0, 0.0, 0.0], abs=1e-12)
    # the printed convention puts R1 at (2, 0) facing pi: wrong, which is why it is not the default
    zt = rel.case1_pose(p2, rho12, phi12, phi21, thesis_bearing_convention=True)
    assert zt == pytest.approx([2.0, 0.0, np.pi], abs=1e-12)


@pytest.mark.parametrize("p1,p2", [
    ([1.0, 2.0, 0.3], [4.0, 6.0, -2.0]),      # range 5 (3-4-5)
    ([-3.0, 0.5, 3.0], [-3.5, -1.0, 1.2]),
    ([0.0, 0.0, -np.pi / 2], [0.0, -2.0, np.pi]),  # neighbour straight ahead
])
def test_three_cases_recover_true_pose(p1, p2):
    p1, p2 = np.array(p1), np.array(p2)
    rho12, phi12 = rel.range_bearing(p1, p2)
    rho21, phi21 = rel.range_bearing(p2, p1)
    assert rho12 == pytest.approx(rho21)
    z1 = rel.case1_pose(p2, rho12, phi12, phi21)
    assert z1[:2] == pytest.approx(p1[:2], abs=1e-12)
    assert rel.wrap(z1[2] - p1[2]) == pytest.approx(0.0, abs=1e-12)
    assert rel.case2_position(p2, rho12, phi12, p1[2]) == pytest.approx(p1[:2], abs=1e-12)
    assert rel.case3_position(p2, rho21, phi21) == pytest.approx(p1[:2], abs=1e-12)


def test_3_4_5_numbers():
    # hand-computed: R1 (1,2,0.3), R2 (4,6,-2): d = (3,4), psi = atan2(4,3) = 0.927295
    rho12, phi12 = rel.range_bearing([1, 2, 0.3], [4, 6, -2.0])
    assert rho12 == pytest.approx(5.0)
    assert phi12 == pytest.approx(0.927295218 - 0.3)
    rho21, phi21 = rel.range_bearing([4, 6, -2.0], [1, 2, 0.3])
    # direction R2->R1 = atan2(-4,-3) = -2.214297; minus theta2 (-2) -> -0.214297
    assert phi21 == pytest.approx(-2.214297436 + 2.0)


def test_detection_cases_one_way():
    assert rel.detection_case(2.0, 3.0, 3.0) == rel.CASE_MUTUAL
    assert rel.detection_case(2.0, 3.0, 1.0) == rel.CASE_OWN_ONLY
    assert rel.detection_case(2.0, 1.0, 3.0) == rel.CASE_NEIGHBOUR_ONLY
    assert rel.detection_case(4.0, 3.0, 3.0) == rel.NO_DETECTION
    assert rel.detection_case(3.0, 3.0, 2.9) == rel.CASE_OWN_ONLY  # inclusive radius


def test_case1_closed_form_matches_spec_acceptance_numbers():
    """Spec §E: rho 2.3, phi12 0.4, theta1 1.1, r = 0.01..0.06."""
    r = np.array([0.01, 0.02, 0.03, 0.04, 0.05, 0.06])
    psi = 0.4 + 1.1
    R = rel.case1_cov_thesis(psi, 2.3, r)
    assert R[0, 0] == pytest.approx(0.27338, abs=1e-5)
    assert R[0, 1] == pytest.approx(-0.01584, abs=1e-5)
    assert R[0, 2] == pytest.approx(-0.11471, abs=1e-5)
    assert R[1, 1] == pytest.approx(0.06112, abs=1e-5)
    assert R[1, 2] == pytest.approx(0.00813, abs=1e-5)
    assert R[2, 2] == pytest.approx(0.14, abs=1e-12)
    J = rel.case1_jacobian(psi, 2.3, "thesis")
    assert J @ np.diag(r) @ J.T == pytest.approx(R, abs=1e-12)


@pytest.mark.parametrize("psi,rho", [(0.3, 1.7), (-2.5, 4.0), (np.pi, 0.5)])
def test_case2_case3_closed_forms_equal_jacobian_products(psi, rho):
    r4 = np.array([0.02, 0.03, 0.004, 0.001])
    J2 = rel.case2_jacobian(psi, rho)
    assert rel.case2_cov_thesis(psi, rho, r4) == pytest.approx(J2 @ np.diag(r4) @ J2.T, abs=1e-12)
    r5 = np.array([0.02, 0.03, 0.01, 0.004, 0.001])
    J3 = rel.case3_jacobian(psi, rho)
    assert rel.case3_cov_thesis(psi, rho, r5) == pytest.approx(J3 @ np.diag(r5) @ J3.T, abs=1e-12)
    # the printed-convention Jacobian (phi21 column sign flipped) gives the same R
    J3t = J3.copy()
    J3t[:, 4] *= -1
    assert J3t @ np.diag(r5) @ J3t.T == pytest.approx(J3 @ np.diag(r5) @ J3.T, abs=1e-12)


def test_case1_jacobian_matches_finite_differences():
    """The 'consistent' Case-1 Jacobian is the derivative of case1_pose as computed."""
    u0 = np.array([4.0, 6.0, -2.0, 5.0, 0.627295, 0.0])
    u0[5] = rel.range_bearing([4, 6, -2.0], [1, 2, 0.3])[1]

    def f(u):
        return rel.case1_pose(u[:3], u[3], u[4], u[5])

    eps = 1e-6
    Jn = np.column_stack([(f(u0 + eps * e) - f(u0 - eps * e)) / (2 * eps) for e in np.eye(6)])
    psi = f(u0)[2] + u0[4]
    assert rel.case1_jacobian(psi, u0[3], "consistent") == pytest.approx(Jn, abs=1e-6)


def _monte_carlo(case, n=40000, seed=7, full=True):
    rng = np.random.default_rng(seed)
    p1 = np.array([1.0, 2.0, 0.3])
    p2 = np.array([3.5, 1.0, 2.2])
    A = np.array([[0.03, 0.01, 0.0], [0.0, 0.02, 0.005], [0.0, 0.0, 0.02]])
    P2 = A @ A.T  # full covariance with cross terms
    s_rho, s_phi = 0.03, 0.02
    rho12, phi12 = rel.range_bearing(p1, p2)
    rho21, phi21 = rel.range_bearing(p2, p1)
    m = rel.relative_pose_measurement(case, p2, P2, rho12=rho12, phi12=phi12, rho21=rho21,
                                      phi21=phi21, theta1_hat=p1[2], var_rho12=s_rho**2,
                                      var_phi12=s_phi**2, var_rho21=s_rho**2, var_phi21=s_phi**2,
                                      full_neighbour_cov=full)
    L = np.linalg.cholesky(P2)
    zs = []
    for _ in range(n):
        q2 = p2 + L @ rng.standard_normal(3)
        e = rng.standard_normal(4)
        if case == 1:
            z = rel.case1_pose(q2, rho12 + s_rho * e[0], phi12 + s_phi * e[1], phi21 + s_phi * e[3])
        elif case == 2:
            z = rel.case2_position(q2, rho12 + s_rho * e[0], phi12 + s_phi * e[1], p1[2])
        else:
            z = rel.case3_position(q2, rho21 + s_rho * e[2], phi21 + s_phi * e[3])
        zs.append(z)
    zs = np.array(zs)
    d = zs - m.z
    if case == 1:
        d[:, 2] = rel.wrap(d[:, 2])
    return m, d


@pytest.mark.parametrize("case", [1, 2, 3])
def test_monte_carlo_propagated_covariance(case):
    m, d = _monte_carlo(case)
    S = d.T @ d / len(d)
    assert np.abs(d.mean(axis=0)).max() < 0.01  # unbiased to first order
    # relative error of every entry against sqrt(Rii Rjj): MC std error ~ 1/sqrt(n) = 0.5 %
    scale = np.sqrt(np.outer(np.diag(m.R), np.diag(m.R)))
    assert np.abs(S - m.R).max() / scale.max() < 0.04
    assert np.abs((S - m.R) / scale).max() < 0.06


def test_monte_carlo_shows_printed_case1_form_misses_neighbour_heading():
    """(7.7) as printed ignores sigma_theta2 in the (x, y) block; with a large theta2 variance the
    sample covariance of (7.2) is far larger than the printed R, but matches the consistent one."""
    rng = np.random.default_rng(3)
    p1, p2 = np.array([0.0, 0.0, 0.0]), np.array([3.0, 0.0, 1.0])
    P2 = np.diag([1e-4, 1e-4, 0.01])
    rho12, phi12 = rel.range_bearing(p1, p2)
    _, phi21 = rel.range_bearing(p2, p1)
    kw = dict(rho12=rho12, phi12=phi12, phi21=phi21, var_rho12=1e-6, var_phi12=1e-6, var_phi21=1e-6)
    m_th = rel.relative_pose_measurement(1, p2, P2, covariance="thesis", **kw)
    m_co = rel.relative_pose_measurement(1, p2, P2, covariance="consistent", **kw)
    q = p2 + np.sqrt(np.diag(P2)) * rng.standard_normal((20000, 3))
    ys = np.array([rel.case1_pose(qq, rho12, phi12, phi21)[1] for qq in q])
    var_y = ys.var()
    assert var_y == pytest.approx(m_co.R[1, 1], rel=0.05)   # 3^2 * 0.01 + 1e-4 = 0.0901
    assert m_th.R[1, 1] < 0.1 * var_y


def test_relative_measurement_shapes_and_score():
    p2 = np.array([1.0, 1.0, 0.0])
    P2 = np.diag([0.01, 0.02, 0.03])
    m1 = rel.relative_pose_measurement(1, p2, P2, rho12=1.0, phi12=0.1, phi21=0.2,
                                       var_rho12=1e-3, var_phi12=1e-3, var_phi21=1e-3)
    assert m1.z.shape == (3,) and m1.R.shape == (3, 3) and m1.H.shape == (3, 3)
    m2 = rel.relative_pose_measurement(2, p2, P2, rho12=1.0, phi12=0.1, theta1_hat=0.0,
                                       var_rho12=1e-3, var_phi12=1e-3)
    assert m2.z.shape == (2,) and m2.R.shape == (2, 2) and m2.H.shape == (2, 3)
    assert np.all(np.linalg.eigvalsh(m2.R) > 0)
    assert m2.score == pytest.approx(m2.R[0, 0] + m2.R[1, 1])
    with pytest.raises(ValueError):
        rel.relative_pose_measurement(0, p2, P2)


def test_rb_model_jacobians_finite_difference():
    p1 = np.array([0.4, -0.3, 0.8])
    p2 = np.array([2.0, 1.5, -0.4])
    h, H1, H2 = rel.own_rb_model(p1, p2)
    assert h == pytest.approx(rel.range_bearing(p1, p2))
    eps = 1e-6
    for k in range(3):
        e = np.eye(3)[k] * eps
        d1 = (rel.own_rb_model(p1 + e, p2)[0] - rel.own_rb_model(p1 - e, p2)[0]) / (2 * eps)
        d2 = (rel.own_rb_model(p1, p2 + e)[0] - rel.own_rb_model(p1, p2 - e)[0]) / (2 * eps)
        assert H1[:, k] == pytest.approx(d1, abs=1e-6)
        assert H2[:, k] == pytest.approx(d2, abs=1e-6)
    hn, G1, G2 = rel.neighbour_rb_model(p1, p2)
    assert hn == pytest.approx(rel.range_bearing(p2, p1))
    for k in range(3):
        e = np.eye(3)[k] * eps
        d1 = (rel.neighbour_rb_model(p1 + e, p2)[0] - rel.neighbour_rb_model(p1 - e, p2)[0]) / (2 * eps)
        assert G1[:, k] == pytest.approx(d1, abs=1e-6)


def test_case2_own_heading_variance_term():
    """theta1 enters (7.3) like phi12: R grows by var_theta1 rho^2 U_phi (consistent form only)."""
    p2 = np.array([2.0, 0.0, 0.0])
    kw = dict(rho12=2.0, phi12=0.0, theta1_hat=0.0, var_rho12=1e-4, var_phi12=1e-4)
    m0 = rel.relative_pose_measurement(2, p2, np.zeros((3, 3)), **kw)
    m1 = rel.relative_pose_measurement(2, p2, np.zeros((3, 3)), var_theta1=0.01, **kw)
    mt = rel.relative_pose_measurement(2, p2, np.zeros((3, 3)), var_theta1=0.01, covariance="thesis", **kw)
    assert m1.R[1, 1] - m0.R[1, 1] == pytest.approx(0.01 * 4.0)   # psi = 0: U_phi = [[0,0],[0,1]]
    assert m1.R[0, 0] == pytest.approx(m0.R[0, 0])
    assert mt.R == pytest.approx(m0.R)
