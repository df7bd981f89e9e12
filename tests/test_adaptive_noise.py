"""Sage-Husa adaptation of R (estimation/adaptive.py) on synthetic streams with known noise."""
import math

import numpy as np
import pytest

from evloc_drake.estimation.adaptive import SageHusaR
from evloc_drake.estimation.kalman import kf_update


def _run(sigma_true, R0, n, adapt=True, seed=0, q=1e-4, change=None):
    """KF on a scalar random walk measured by len(sigma_true) sensors; returns (adapter, NIS mean)."""
    rng = np.random.default_rng(seed)
    m = len(sigma_true)
    H = np.ones((m, 1))
    x_true, x, P = 0.0, np.zeros(1), np.eye(1)
    ad = SageHusaR(R0, forgetting=0.995)
    R = np.diag(R0)
    nis, rs = [], []
    sig = np.array(sigma_true, float)
    for k in range(n):
        if change is not None and k == change[0]:
            sig = np.array(change[1], float)
        x_true += math.sqrt(q) * rng.standard_normal()
        P = P + q
        z = x_true + sig * rng.standard_normal(m)
        nu = z - H @ x
        HPHt = H @ P @ H.T
        if adapt:
            R = ad.R
        S = HPHt + R
        nis.append(float(nu @ np.linalg.solve(S, nu)))
        x, P, _, _ = kf_update(x, P, z, H, R)
        if adapt:
            rs.append(ad.update(nu, HPHt).copy())
    ad.r_mean = np.mean(rs[-n // 4:], axis=0) if adapt else None   # the estimate's average, last quarter
    return ad, float(np.mean(nis[n // 2:]))


def test_converges_to_the_injected_noise():
    sigma = [0.05, 0.2, 0.1]
    R0 = np.array([0.01, 0.01, 0.01]) ** 2          # the filter assumes 5-20x less noise
    ad, nis = _run(sigma, R0, 20000)
    np.testing.assert_allclose(ad.r_mean, np.square(sigma), rtol=0.1)
    assert np.all(np.abs(ad.r / np.square(sigma) - 1) < 0.4)   # one step: the window is ~200 steps
    assert nis == pytest.approx(3.0, rel=0.1)       # consistent: NIS mean = m
    _, nis_fixed = _run(sigma, R0, 20000, adapt=False)
    assert nis_fixed > 20                            # without adaptation the filter is overconfident


def test_tracks_a_change_and_is_bounded():
    ad, _ = _run([0.05, 0.05], np.array([0.05, 0.05]) ** 2, 8000, change=(4000, [0.15, 0.05]))
    np.testing.assert_allclose(ad.r_mean, [0.15 ** 2, 0.05 ** 2], rtol=0.15)
    lo = SageHusaR([1.0], floor=0.5)
    for _ in range(100):
        lo.update([0.0], [10.0])                     # raw estimate negative: clipped to the floor
    assert lo.r[0] == pytest.approx(0.5)


def test_bad_input_skipped_and_counted():
    ad = SageHusaR([1.0, 2.0])
    assert np.all(ad.update([math.nan, 0.0], [0.1, 0.1]) == [1.0, 2.0])
    assert np.all(ad.update([0.0], [0.1]) == [1.0, 2.0])
    assert ad.skipped == 2 and ad.steps == 0
    with pytest.raises(ValueError):
        SageHusaR([0.0, 1.0])
    with pytest.raises(ValueError):
        SageHusaR([1.0], forgetting=1.0)
