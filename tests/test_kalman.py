"""kalman.py against FilterPy (KalmanFilter, ExtendedKalmanFilter, UnscentedKalmanFilter
with JulierSigmaPoints(kappa)) on random problems, several seeds, to 1e-9."""
import numpy as np
import pytest

from filterpy.kalman import (ExtendedKalmanFilter, JulierSigmaPoints, KalmanFilter,
                             UnscentedKalmanFilter)

from evloc_drake.estimation.kalman import (ekf_predict, kf_predict, kf_update, sigma_points,
                                           sigma_weights, ukf_augmented_step, ukf_step,
                                           ukf_update, valid_measurement)

SEEDS = [0, 1, 2, 7, 42]


def _spd(rng, n, scale=1.0):
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T + n * np.eye(n))


@pytest.mark.parametrize("seed", SEEDS)
def test_kf_matches_filterpy(seed):
    rng = np.random.default_rng(seed)
    n, m, p = 4, 3, 2
    A = np.eye(n) + 0.1 * rng.standard_normal((n, n))
    B = rng.standard_normal((n, p))
    H = rng.standard_normal((m, n))
    Q, R = _spd(rng, n, 0.01), _spd(rng, m, 0.1)
    kf = KalmanFilter(dim_x=n, dim_z=m, dim_u=p)
    kf.x = rng.standard_normal(n); kf.P = _spd(rng, n); kf.F = A; kf.B = B; kf.H = H
    kf.Q = Q; kf.R = R
    x, P = kf.x.copy(), kf.P.copy()
    for _ in range(20):
        u, z = rng.standard_normal(p), rng.standard_normal(m)
        kf.predict(u=u); kf.update(z)
        x, P = kf_predict(x, P, A, B, u, Q)
        x, P, nu, S = kf_update(x, P, z, H, R)
        np.testing.assert_allclose(x, kf.x, atol=1e-9, rtol=0)
        np.testing.assert_allclose(P, kf.P, atol=1e-9, rtol=0)
        np.testing.assert_allclose(nu, kf.y, atol=1e-9)
        np.testing.assert_allclose(S, kf.S, atol=1e-9)
        assert np.array_equal(P, P.T)


def _f(x, Ts=0.05):
    return np.array([x[0] + Ts * x[3] * np.cos(x[2]), x[1] + Ts * x[3] * np.sin(x[2]),
                     x[2] + Ts * x[4], x[3] + 0.1 * Ts * np.sin(x[4]), x[4]])


def _F(x, Ts=0.05):
    c, s = np.cos(x[2]), np.sin(x[2])
    F = np.eye(5)
    F[0, 2] = -Ts * x[3] * s; F[0, 3] = Ts * c
    F[1, 2] = Ts * x[3] * c; F[1, 3] = Ts * s
    F[2, 4] = Ts
    F[3, 4] = 0.1 * Ts * np.cos(x[4])
    return F


def _h(x):
    return np.array([np.hypot(x[0], x[1]), np.arctan2(x[1], x[0]), x[3], x[4]])


def _Hj(x):
    r = np.hypot(x[0], x[1])
    H = np.zeros((4, 5))
    H[0, 0], H[0, 1] = x[0] / r, x[1] / r
    H[1, 0], H[1, 1] = -x[1] / r ** 2, x[0] / r ** 2
    H[2, 3] = H[3, 4] = 1.0
    return H


class _EKF(ExtendedKalmanFilter):
    def predict_x(self, u=0):
        self.x = _f(self.x)


@pytest.mark.parametrize("seed", SEEDS)
def test_ekf_matches_filterpy(seed):
    rng = np.random.default_rng(seed)
    Q, R = _spd(rng, 5, 1e-3), _spd(rng, 4, 1e-2)
    ekf = _EKF(dim_x=5, dim_z=4)
    ekf.x = np.array([2.0, 1.0, 0.3, 0.5, 0.2]) + 0.1 * rng.standard_normal(5)
    ekf.P = _spd(rng, 5, 0.01); ekf.Q = Q; ekf.R = R
    x, P = ekf.x.copy(), ekf.P.copy()
    for _ in range(20):
        z = _h(x) + 0.05 * rng.standard_normal(4)
        ekf.F = _F(ekf.x)
        ekf.predict()
        ekf.update(z, _Hj, _h)
        x, P = ekf_predict(x, P, _f(x), _F(x), Q)
        x, P, _, _ = kf_update(x, P, z, _Hj(x), R, hx=_h(x))
        np.testing.assert_allclose(x, ekf.x, atol=1e-9, rtol=0)
        np.testing.assert_allclose(P, ekf.P, atol=1e-9, rtol=0)


@pytest.mark.parametrize("kappa", [0.0, 1.0, -2.0, 3.0])
def test_sigma_points_match_julier(kappa):
    rng = np.random.default_rng(3)
    n = 5
    x, P = rng.standard_normal(n), _spd(rng, n)
    X, W = sigma_points(x, P, kappa)
    jp = JulierSigmaPoints(n, kappa)
    np.testing.assert_allclose(X, jp.sigma_points(x, P), atol=1e-12)
    np.testing.assert_allclose(W, jp.Wm, atol=1e-15)
    assert W[0] == pytest.approx(kappa / (n + kappa))
    assert W[1] == pytest.approx(1.0 / (2 * (n + kappa)))
    assert W.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(W @ X, x, atol=1e-12)
    D = X - x
    np.testing.assert_allclose((D.T * W) @ D, P, atol=1e-10)


def _make_ukf(kappa, Q, R, x0, P0):
    ukf = UnscentedKalmanFilter(dim_x=5, dim_z=4, dt=0.05, hx=_h, fx=lambda x, dt: _f(x, dt),
                                points=JulierSigmaPoints(5, kappa))
    ukf.x, ukf.P, ukf.Q, ukf.R = x0.copy(), P0.copy(), Q, R
    return ukf


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("kappa", [0.0, 1.0, -2.0])
def test_ukf_matches_filterpy(seed, kappa):
    """FilterPy (this version, 2.0) re-draws the sigma points from the prior after predict,
    like the thesis (4.34): redraw=True is compared with plain FilterPy. redraw=False
    (UKF_REUSE) is compared with FilterPy whose sigmas_f are set back to the propagated
    points before update."""
    rng = np.random.default_rng(seed)
    Q, R = _spd(rng, 5, 1e-3), _spd(rng, 4, 1e-2)
    x0 = np.array([2.0, 1.0, 0.3, 0.5, 0.2]) + 0.1 * rng.standard_normal(5)
    P0 = _spd(rng, 5, 0.005)
    for redraw in (False, True):
        ukf = _make_ukf(kappa, Q, R, x0, P0)
        x, P = x0.copy(), P0.copy()
        for _ in range(15):
            z = _h(x) + 0.05 * rng.standard_normal(4)
            prev = ukf.points_fn.sigma_points(ukf.x, ukf.P)
            ukf.predict()
            if not redraw:
                ukf.sigmas_f = np.array([_f(s) for s in prev])
            ukf.update(z)
            x, P, nu, S = ukf_step(x, P, _f, _h, z, Q, R, kappa, redraw=redraw)
            np.testing.assert_allclose(x, ukf.x, atol=1e-9, rtol=0)
            np.testing.assert_allclose(P, ukf.P, atol=1e-9, rtol=0)
            np.testing.assert_allclose(S, ukf.S, atol=1e-9, rtol=0)


def test_ukf_vectorized_equals_loop():
    rng = np.random.default_rng(5)
    Q, R = _spd(rng, 5, 1e-3), _spd(rng, 4, 1e-2)
    x, P = np.array([2.0, 1.0, 0.3, 0.5, 0.2]), _spd(rng, 5, 0.005)
    z = _h(x) + 0.01
    a = ukf_step(x, P, _f, _h, z, Q, R, 1.0)
    b = ukf_step(x, P, _f, _h, z, Q, R, 1.0, vectorized=True)
    np.testing.assert_allclose(a[0], b[0], atol=1e-12)
    np.testing.assert_allclose(a[1], b[1], atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ukf_and_augmented_ukf_exact_for_linear(seed):
    """UT is exact for linear maps: UKF (additive and augmented Alg 2) == KF."""
    rng = np.random.default_rng(seed)
    n, m = 4, 3
    A = np.eye(n) + 0.1 * rng.standard_normal((n, n))
    H = rng.standard_normal((m, n))
    Q, R, P = _spd(rng, n, 0.01), _spd(rng, m, 0.1), _spd(rng, n)
    x = rng.standard_normal(n)
    z = rng.standard_normal(m)
    xk, Pk = kf_predict(x, P, A, None, None, Q)
    xk, Pk, _, _ = kf_update(xk, Pk, z, H, R)
    for kappa in (0.0, 1.0):
        xu, Pu, _, _ = ukf_step(x, P, lambda s: A @ s, lambda s: H @ s, z, Q, R, kappa)
        np.testing.assert_allclose(xu, xk, atol=1e-9); np.testing.assert_allclose(Pu, Pk, atol=1e-9)
        for redraw in (True, False):
            xa, Pa, _, _ = ukf_augmented_step(x, P, lambda s, w: A @ s + w,
                                              lambda s, v: H @ s + v, z, Q, R, kappa,
                                              redraw=redraw)
            np.testing.assert_allclose(xa, xk, atol=1e-9)
            np.testing.assert_allclose(Pa, Pk, atol=1e-9)


def test_ut_fig_4_6_reproduction():
    """Spec ch4_5 §4.1: UT mean error of y2 = 0.0024 % (thesis), linearisation 2.72 %."""
    P = np.diag([0.015 ** 2 / 3, 0.4 ** 2 / 3])
    X, W = sigma_points(np.array([1.0, np.pi / 2]), P, 0.0)
    Y = np.array([[r * np.cos(t), r * np.sin(t)] for r, t in X[1:]])
    y2 = Y[:, 1].mean()
    true = np.sin(0.4) / 0.4
    assert abs(y2 - true) / true * 100 == pytest.approx(0.00243, abs=5e-5)
    assert (1 - true) / true * 100 == pytest.approx(2.717, abs=1e-3)


def test_valid_measurement():
    assert valid_measurement([1.0, 2.0], 2)
    assert valid_measurement(np.zeros(4), 4)
    assert not valid_measurement(None, 2)
    assert not valid_measurement([1.0], 2)
    assert not valid_measurement([1.0, np.nan], 2)
    assert not valid_measurement([np.inf, 0.0], 2)
    assert not valid_measurement([[1.0, 2.0]], 2)
    assert not valid_measurement(["a", 1], 2)
    assert sigma_weights(3, 0.0)[0] == 0.0
