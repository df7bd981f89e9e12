"""24 simulated hours of the NXT's filter: the covariance stays symmetric positive definite.

The kernel runs 1 728 000 steps (24 h at 50 ms) on synthetic local data with event-based global
corrections (R_A > 0.5) and rare NaN measurements; P_p is checked every 1000 steps and after every
correction. The full diagram's 24-h run is `python benchmarks/sim_speed.py --hours 24`.
"""
import math

import numpy as np
import pytest

from evloc_drake.estimation.events import area_ratio
from evloc_drake.estimation.variants import make_filter
from evloc_drake.models import params as P


def _spd(M):
    return np.allclose(M, M.T, atol=0.0) and np.linalg.eigvalsh(M).min() > 0.0


@pytest.mark.parametrize("name, hours", [("KF2s4m", 24.0), ("EKF5s4m", 2.0), ("KF2e4m", 2.0)])
def test_covariance_spd_over_long_run(name, hours):
    params = P.ACKERMANN_NXT if name.endswith("e4m") else P.DIFFERENTIAL_NXT
    k = make_filter(name, params)
    steps = int(hours * 3600 / 0.05)
    rng = np.random.default_rng(24)
    block = 5000
    noise = rng.standard_normal((block, 4)) * np.sqrt(np.diag(k.R_v))
    un = 0.05 * rng.standard_normal((block, k.u_dim))
    x, Pm = k.initial_state(np.zeros(k.n))
    corrections = 0
    for i in range(steps):
        j = i % block
        t = i * 0.05
        w = 0.3 * math.sin(0.05 * t)
        z = np.array([0.13, w, w, w]) + noise[j]
        if i % 9973 == 0:
            z[1] = np.nan
        x, Pm = k.local_step(x, Pm, un[j], z)
        Pp = k.pose_covariance(Pm)
        if area_ratio(Pp[:2, :2], params.area) > 0.5:
            x, Pm = k.global_correct(x, Pm, np.array([x[0] + 0.01, x[1] - 0.01, x[2]]))
            corrections += 1
            assert _spd(k.pose_covariance(Pm))
        if i % 1000 == 0:
            assert _spd(k.pose_covariance(Pm)), (name, i)
            assert np.all(np.isfinite(x))
    assert _spd(Pm[:3, :3]) and corrections > steps / 2000
