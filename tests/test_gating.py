"""Chi-square innovation gate and kidnap recovery (estimation/gating.py)."""
import math

import numpy as np
import pytest

from evloc_drake.estimation.gating import (ACCEPT, REINIT, REJECT, InnovationGate, KidnapWarning,
                                           chi2_quantile, mahalanobis2)


def test_chi2_quantiles_and_mahalanobis():
    assert chi2_quantile(2, 0.95) == pytest.approx(5.991465, abs=1e-5)
    assert chi2_quantile(3, 0.95) == pytest.approx(7.814728, abs=1e-5)
    assert chi2_quantile(1, 0.997) == pytest.approx(8.807468, abs=1e-4)
    assert mahalanobis2([1.0, 2.0], np.diag([1.0, 4.0])) == pytest.approx(2.0)
    assert mahalanobis2([1.0, 0.0], np.zeros((2, 2))) == math.inf
    with pytest.raises(ValueError):
        chi2_quantile(0, 0.9)


def test_gate_rejects_the_expected_fraction_of_consistent_fixes():
    rng = np.random.default_rng(4)
    P = np.diag([4e-4, 2e-4, 1e-3])
    R = np.diag([1e-4, 1e-4, 1e-4])
    g = InnovationGate(prob=0.95, recover_after=0)
    L = np.linalg.cholesky(P + R)
    n = 20000
    for _ in range(n):
        z = L @ rng.standard_normal(3)
        g.check(z, np.zeros(3), P, R)
    assert g.rejected / n == pytest.approx(0.05, abs=0.006)
    assert g.reinit == 0


def test_theta_is_wrapped_when_gated():
    g = InnovationGate(components=(2,), prob=0.95, recover_after=0)
    P, R = np.eye(3) * 1e-3, np.eye(3) * 1e-3
    assert g.check([0, 0, math.pi - 0.01], [0, 0, -math.pi + 0.01], P, R) == ACCEPT


def test_kidnap_is_recovered_after_k_agreeing_fixes():
    rng = np.random.default_rng(1)
    P = np.diag([1e-3, 1e-3, 1e-3])
    R = np.diag([2.5e-5, 2.5e-5, 1e-4])
    g = InnovationGate(recover_after=3)
    est = np.array([1.0, 1.0, 0.0])
    verdicts = []
    with pytest.warns(KidnapWarning, match="kidnap"):
        for k in range(3):
            est = est + [0.007, 0.0, 0.0]              # the estimate moves with the robot ...
            truth = est + [0.0, 1.0, 0.0]              # ... which was carried 1 m sideways
            z = truth + 0.005 * rng.standard_normal(3)
            verdicts.append(g.check(z, est, P, R, t=10.0 + k))
    assert verdicts == [REJECT, REJECT, REINIT]
    assert g.counts() == {"gate_accepted": 0, "gate_rejected": 3, "gate_reinit": 1}
    x, Pn = g.reinitialise(np.r_[est, 0.14, 0.0], np.eye(5), z, R)
    np.testing.assert_allclose(x[:3], z)
    np.testing.assert_allclose(Pn[:3, :3], R)
    assert Pn[0, 3] == 0.0 and Pn[3, 3] == 1.0


def test_scattered_outliers_never_reinitialise():
    rng = np.random.default_rng(2)
    P, R = np.eye(3) * 1e-3, np.eye(3) * 2.5e-5
    g = InnovationGate(recover_after=3, warn=False)
    for _ in range(200):
        a = rng.uniform(-math.pi, math.pi)
        z = np.array([math.cos(a), math.sin(a), 0.0]) * rng.uniform(0.3, 2.0)
        assert g.check(z, np.zeros(3), P, R) == REJECT
    assert g.reinit == 0


def test_an_accepted_fix_breaks_the_run():
    P, R = np.eye(3) * 1e-3, np.eye(3) * 2.5e-5
    g = InnovationGate(recover_after=3, warn=False)
    far, near = [0.0, 1.0, 0.0], [0.001, 0.0, 0.0]
    seq = [g.check(z, np.zeros(3), P, R) for z in (far, far, near, far, far)]
    assert seq == [REJECT, REJECT, ACCEPT, REJECT, REJECT]
    assert g.check(far, np.zeros(3), P, R) == REINIT


def test_non_finite_is_rejected_not_raised():
    g = InnovationGate(recover_after=2, warn=False)
    P, R = np.eye(3), np.eye(3)
    assert g.check([math.nan, 0, 0], np.zeros(3), P, R) == REJECT
    assert g.check([0, 0, 0], np.zeros(3), np.full((3, 3), math.nan), R) == REJECT
    assert g.reinit == 0
    with pytest.raises(ValueError):
        InnovationGate(components=(3,))
    with pytest.raises(ValueError):
        InnovationGate(threshold=-1.0)


def test_gate_run_state_round_trips():
    P, R = np.eye(3) * 1e-3, np.eye(3) * 2.5e-5
    far = [0.0, 1.0, 0.0]
    a = InnovationGate(recover_after=3, warn=False)
    a.check(far, np.zeros(3), P, R)
    a.check(far, np.zeros(3), P, R)
    b = InnovationGate(recover_after=3, warn=False)
    b.set_state(a.get_state())
    assert b.check(far, np.zeros(3), P, R) == REINIT
    assert a.get_state().shape == (a.state_size,) and InnovationGate().get_state()[0] == 0
