import numpy as np
import pytest
from scipy import stats

from evloc_drake.analysis import metrics


def test_iae_hand_computed():
    t = np.array([0.0, 1.0, 2.0, 4.0])
    e = np.array([0.0, 2.0, -2.0, 1.0])
    # trapezoids of |e|: 1 + 2 + 3
    assert metrics.iae(t, e) == pytest.approx(6.0)


def test_one_percent_scaling_has_error_percent_one():
    t = np.linspace(0, 60, 1201)
    p = np.c_[1.0 + np.cos(t / 10), 1.5 + np.sin(t / 10)]
    scaled = 1.01 * p
    ex, ey, mean = metrics.error_percent(t, p, scaled)
    assert ex == pytest.approx(1.0) and ey == pytest.approx(1.0) and mean == pytest.approx(1.0)
    ex, ey, mean = metrics.error_percent(t, p, 1.05 * p)
    assert mean == pytest.approx(5.0)


def test_improvement_matches_table_9_3():
    rows = [metrics.RunMetrics("odometry", 9.541e5, 6.750e5, 0, 0, 0, 0, 0, 0, 0),
            metrics.RunMetrics("KF", 2.949e5, 4.376e5, 0, 0, 0, 0, 0, 0, 0),
            metrics.RunMetrics("KF EBGC", 6.221e4, 5.342e4, 0, 0, 0, 0, 0, 0, 0)]
    metrics.add_improvement(rows, "odometry")
    assert rows[1].improvement_pct == pytest.approx(238.9, abs=0.1)
    assert rows[2].improvement_pct == pytest.approx(1398.8, abs=0.5)


def test_spearman_matches_scipy():
    rng = np.random.default_rng(3)
    a = rng.normal(size=20)
    b = a + rng.normal(size=20)
    b[3] = b[4]  # a tie
    assert metrics.spearman_rho(a, b) == pytest.approx(stats.spearmanr(a, b).statistic, abs=1e-12)


def test_nees_of_consistent_gaussian_is_dimension():
    rng = np.random.default_rng(0)
    P = np.array([[0.04, 0.01], [0.01, 0.02]])
    L = np.linalg.cholesky(P)
    e = rng.normal(size=(20000, 2)) @ L.T
    v = metrics.nees(e, np.broadcast_to(P, (20000, 2, 2)))
    assert np.mean(v) == pytest.approx(2.0, rel=0.03)


def test_run_metrics_and_table():
    t = np.linspace(0, 10, 101)
    p = np.c_[t, np.ones_like(t)]
    est = p + np.array([0.1, 0.0])
    m = metrics.run_metrics("a", t, p, est, global_queries=3, link_bytes=96)
    assert m.iae_x == pytest.approx(1.0) and m.iae_y == pytest.approx(0.0)
    assert m.rmse == pytest.approx(0.1) and m.max_error == pytest.approx(0.1)
    text = metrics.format_table([m])
    assert "queries" in text and "a" in text.splitlines()[2]


def test_lap_means():
    t = np.arange(0, 120, 1.0)
    e = np.where(t < 60, 1.0, 3.0)
    assert np.allclose(metrics.lap_mean_errors(t, None, e, 60.0), [1.0, 3.0])


def test_nees_band_fraction_of_consistent_and_overconfident_filters():
    rng = np.random.default_rng(3)
    P = np.array([[4e-4, 1e-4], [1e-4, 2e-4]])
    e = rng.multivariate_normal([0, 0], P, 20000)
    v = metrics.nees(e, np.broadcast_to(P, (20000, 2, 2)))
    assert metrics.nees_in_band(v) == pytest.approx(0.95, abs=0.006)
    assert metrics.nees_in_band(v * 9.0) < 0.6           # covariance 9x too small
    lo, hi = metrics.NEES_BAND_95_2D
    assert lo == pytest.approx(0.050636, abs=1e-5) and hi == pytest.approx(7.377759, abs=1e-5)
    assert np.isnan(metrics.nees_in_band([np.nan]))
