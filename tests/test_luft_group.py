"""The group filter with the Luft fusion on a hand-made record (known geometry)."""

import math

import numpy as np
import pytest

from evloc_drake.estimation import luft_group as lg
from evloc_drake.estimation import messages as mg
from evloc_drake.models import group as gm


def _record(K=400, seed=0, sigma_rho=0.05, sigma_phi=0.02, drift=0.1):
    """Three robots driving along +x at 0.1 m/s on lines y = 0, 1, 2; robot 0 advanced; each robot sees
    the others within D_r = 1.5 m (so 0-1 and 1-2, not 0-2); odometry reads 10 % fast (a drift the
    filters do not know of, ``drift``) plus the white noise of the filters' model."""
    rng = np.random.default_rng(seed)
    Ts = 0.05
    N = 3
    t = np.arange(K) * Ts
    X = np.zeros((K, N, 5))
    for i in range(N):
        X[:, i, 0] = 0.1 * t
        X[:, i, 1] = float(i)
        X[:, i, 3] = 0.1
    noise = dict(a_v=0.1, b_v=0.01, a_w=0.1, b_w=0.01, q_p=(1e-6, 1e-6, 1e-6), sigma_rho=sigma_rho,
                 sigma_phi=sigma_phi, P0=(1e-4, 1e-4, 1e-4))
    sv, sw = gm.velocity_noise_std(X[:, :, 3], X[:, :, 4], noise["a_v"], noise["b_v"], noise["a_w"],
                                   noise["b_w"], Ts)
    odo = np.zeros((K, N, 2))
    odo[:, :, 0] = X[:, :, 3] * (1.0 + drift) + sv * rng.standard_normal((K, N))
    odo[:, :, 1] = sw * rng.standard_normal((K, N))
    rho = np.full((K, N, N), np.nan)
    phi = np.full((K, N, N), np.nan)
    for i in range(N):
        for j in range(N):
            if abs(i - j) == 1:
                rho[:, i, j] = 1.0 + sigma_rho * rng.standard_normal(K)
                phi[:, i, j] = math.copysign(math.pi / 2, j - i) + sigma_phi * rng.standard_normal(K)
    return lg.GroupRecord(Ts, X, odo, rho, phi, np.array([True, False, False]), np.full(N, 1.5), 3.0, noise)


def test_tcla_message_count_bytes_and_accuracy():
    rec = _record()
    r = lg.run(rec, lg.LuftGroupConfig(method="tcla"))
    # pairs (0,1), (1,0), (1,2), (2,1) every step; robot 0 (advanced) does not initiate: 3 exchanges per step
    assert r.log.total_messages == 4 * 3 * 400
    assert r.log.total_bytes == 2 * 3 * 400 * (mg.WIRE_SIZE + 44 + 24)   # factor fields + dependent cov
    g = r.group()
    assert g["rmse"] < 0.05                            # dead reckoning: ramp to 0.2 m (RMSE ~0.12)
    assert r.counts["factor_mismatch"] == 0 and r.counts["nan"] == 0
    np.testing.assert_allclose(r.est[:, 0], rec.X[:, 0, :3])   # the advanced robot holds its true pose


def test_ecla_asks_only_when_uncertain():
    rec = _record()
    tc = lg.run(rec, lg.LuftGroupConfig(method="tcla")).group()
    ec = lg.run(rec, lg.LuftGroupConfig(method="ecla", ra_lim=1.0, robot_area=0.05)).group()
    assert 0 < ec["messages"] < 0.3 * tc["messages"]
    assert ec["rmse"] < 0.1


def test_nees_two_robot_chain_is_consistent_over_seeds():
    """With white sensors and the filter's own noise model (no drift), the mean NEES over 6 seeds of a
    one-neighbour chain (50 s, the first seconds included, when the exact initial pose is inside P0) is near 2 (the pairwise updates are exact for the pair, the approximation of
    the third robot's cross terms is the only source of error)."""
    vals = []
    for s in range(6):      # seeds 0-5: 1.72 (1.30-2.25 each); seeds 6-11: 1.76; all 12: 1.74
        rec = _record(K=1000, seed=s, drift=0.0)     # every noise as the filters model it
        vals.append(lg.run(rec, lg.LuftGroupConfig(method="tcla")).group()["nees"])
    print("chain NEES over 6 seeds", np.mean(vals))
    assert 1.4 < float(np.mean(vals)) < 2.6


def test_bad_config_refused():
    with pytest.raises(ValueError, match="unknown method"):
        lg.run(_record(K=10), lg.LuftGroupConfig(method="both"))


@pytest.mark.parametrize("third_party", ["bound", "luft"])
def test_audit_expected_nees_is_two_when_the_fusion_is_exact(third_party):
    """Two limited robots and an advanced one (zero error): no third party with an error, so the
    pairwise updates are exact and the audited covariance equals the filter's: expected NEES 2 at every
    step (to rounding), with either treatment of the third-party terms.  The second-order noise term only
    adds to the filter's covariance: expected NEES <= 2 with it."""
    r = lg.run(_record(K=200), lg.LuftGroupConfig(method="tcla", third_party=third_party, second_order=False),
               audit=True)
    e = r.expected[:, 1:]
    assert np.abs(e - 2.0).max() < 1e-6
    assert r.group()["expected_nees"] == pytest.approx(2.0, abs=1e-6)
    r = lg.run(_record(K=200), lg.LuftGroupConfig(method="tcla", third_party=third_party), audit=True)
    assert r.expected[:, 1:].max() < 2.0 + 1e-6
