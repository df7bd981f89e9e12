"""Consistency of the default profile end to end (issue #9's matrix, benchmarks/consistency.py)."""
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from evloc_drake.scenarios.builder import run_scenario
from evloc_drake.scenarios.config import Scenario, apply_overrides

_spec = importlib.util.spec_from_file_location("consistency_bench",
                                               Path(__file__).resolve().parents[1] / "benchmarks" / "consistency.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def _cell(path, speed, robot, sensor, duration, seed, extra=()):
    sets = bench.cell_overrides(path, speed, 1.0, robot, sensor, duration, seed) + list(extra)
    return run_scenario(apply_overrides(Scenario(), sets))


def test_camera_fix_heading_is_consistent_at_the_assumed_noise():
    """Double square, 0.14 m/s, x1, KF2s4m EBGC, seeds 1-3: the 1-D heading NEES over the run (1 is
    consistent) is 0.96 with the default profile's R_theta (the camera's 1e-4 rad^2), 1.47 with Table 8.1's
    1e-5, under which each fix left the heading with a third of its true error sigma."""
    nees = []
    for seed in (1, 2, 3):
        r = _cell("double_square", 0.14, "differential", "camera", 200.0, seed)
        e = np.arctan2(np.sin(r.truth[:, 2] - r.estimate[:, 2]), np.cos(r.truth[:, 2] - r.estimate[:, 2]))
        nees.append(float(np.mean(e ** 2 / r.pose_cov[:, 2, 2])))
    assert 0.6 <= float(np.mean(nees)) <= 1.25, nees


def test_gps_straight_leg_grows_a_cross_track_covariance():
    """20 m GPS square, local KF2s4m: the first 14 m are one straight leg. The heading uncertainty must
    reach the cross-track position (KF2s4m's NXT form skipped A_p P_p A_p^T: NEES 303, 0 queries)."""
    nees = []
    for seed in (1, 2, 3):
        r = _cell("square", 0.14, "differential", "gps", 100.0, seed, ["trigger.kind=none"])
        P = r.pose_cov[-1]
        dist = 0.14 * 100.0
        # cross-track variance at least (heading std at the start of the leg's second half x half the leg)^2
        s_th_mid = math.sqrt(r.pose_cov[len(r.t) // 2, 2, 2])
        assert P[1, 1] > (s_th_mid * 0.5 * dist) ** 2
        nees.append(r.metrics.mean_nees)
    # Monte Carlo mean over three robots (calibration drawn per seed); 2 is consistent. The goal's [0.5, 4]:
    # 0.62 with the accelerometers' share of the velocity in the motion noise (0.72 without; seed 1 is 0.24)
    assert 0.5 < np.mean(nees) < 3.5, nees


@pytest.mark.parametrize("robot", ["differential", "ackermann"])
def test_ebgc_at_0p28_mps_consistent_and_accurate(robot):
    r = _cell("square", 0.28, robot, "camera", 120.0, 1)
    m = r.metrics
    assert 0.5 <= m.mean_nees <= 4.0
    assert m.rmse <= 0.06
    assert m.global_queries >= 5


def test_goal_check_and_monte_carlo_summary():
    runs = [dict(rmse=0.02, nees=0.3, band=0.9, queries=10), dict(rmse=0.04, nees=3.1, band=0.8, queries=14)]
    row = bench.summarise("square/0.14/1.0/differential/camera EBGC", runs)
    assert row["nees"] == pytest.approx(1.7) and row["rmse"] == pytest.approx(0.03)
    assert (row["nees_min"], row["nees_max"], row["queries"], row["seeds"]) == (0.3, 3.1, 12.0, 2)
    assert bench.goal_failures(row) == []
    assert len(bench.goal_failures(dict(row, nees=4.2))) == 1
    assert len(bench.goal_failures(dict(row, rmse=0.07))) == 1
    assert bench.goal_failures(dict(row, label="square/0.14/1.0/differential/gps EBGC", rmse=0.2)) == []
    assert bench.goal_failures(dict(row, label="square/0.14/3.0/differential/camera EBGC", nees=6.0)) == []
    assert len(bench.goal_failures(dict(row, label="square/0.14/3.0/differential/camera EBGC adaptive",
                                        nees=6.0))) == 1
    assert len(bench.goal_failures(dict(row, nees=float("nan")))) == 1
    assert len(bench.rows_of(bench.quick_cells())) == 40
    assert len(bench.rows_of(bench.quick_cells(), adaptive_everywhere=True)) == 18 * 4


def _gps_periodic_nees(robot, seeds, extra=()):
    """Mean NEES over seeds of a 0.28 m/s run on the 20 m GPS square with a fix every second (many fixes,
    all sharing the GPS model's slowly varying bias)."""
    nees = []
    for seed in seeds:
        sets = [s for s in bench.cell_overrides("square", 0.28, 1.0, robot, "gps", 200.0, seed)
                if not s.startswith("trigger.ra_lim")]
        r = run_scenario(apply_overrides(Scenario(), sets + ["trigger.kind=periodic", "trigger.period=1.0"]
                                         + list(extra)))
        assert r.metrics.global_queries > 150
        nees.append(r.metrics.mean_nees)
    return float(np.mean(nees))


def test_gps_bias_in_the_fix_covariance_keeps_nees_at_0p28_mps():
    """The bias is common to successive fixes; fused as white noise they average it away and the filter
    becomes overconfident (NEES 13 over these seeds). As a consider state of the fix (the default) the
    covariance keeps it (NEES 1.8)."""
    seeds = (1, 2, 3)
    assert 0.5 <= _gps_periodic_nees("differential", seeds) <= 4.0
    assert _gps_periodic_nees("differential", seeds, ["filter.fix_bias=none"]) > 8.0


def test_ackermann_local_at_0p28_mps_covers_the_tyre_slip():
    """At 0.28 m/s with a fixed 0.15 m look-ahead (``navigation.lookahead_time=0``) the Ackermann robot weaves
    (|w| up to 1 rad/s) and its rear tyre's side slip (-k v^2 w) moves it sideways; without the tyre terms in
    the odometry error model the local NEES was 5.2 here. (With the look-ahead scaled to the speed it does not
    weave, and the tyre terms matter less.)"""
    nees = [_cell("square", 0.28, "ackermann", "gps", 200.0, seed,
                  ["trigger.kind=none", "navigation.lookahead_time=0"]).metrics.mean_nees
            for seed in (1, 2, 3)]
    assert 0.5 <= np.mean(nees) <= 4.0, nees


def _adaptive_x3_nees(extra=()):
    nees = []
    for seed in (1, 2, 3):
        sets = bench.cell_overrides("square", 0.14, 3.0, "differential", "camera", 200.0, seed)
        r = run_scenario(apply_overrides(Scenario(), sets + ["filter.adaptive_noise=true"] + list(extra)))
        nees.append(r.metrics.mean_nees)
    return float(np.mean(nees))


def test_adaptive_noise_at_x3_estimates_the_gyro_and_the_camera_heading():
    """x3 sensor noise, square, 0.14 m/s. The local filter's motion noise needs the gyro's white noise
    (GyroWhiteNoise: 5.43 with the prior's 0.02 rad/s, the true one being 0.06). EBGC with Table 8.1's camera
    heading R_theta = 1e-5 (90x below the x3 camera's) also needs the fix's heading variance scaled:
    HeadingScale gives 2.46, 4.36 without it (the default profile's R_theta = 1e-4 leaves it little to do:
    2.36 against 2.69)."""
    local = _adaptive_x3_nees(["trigger.kind=none"])
    assert 1.0 <= local <= 3.5, local
    ebgc = _adaptive_x3_nees(["filter.R_p=[1.5e-4,1.5e-4,1e-5]"])
    assert 1.0 <= ebgc <= 3.5, ebgc
