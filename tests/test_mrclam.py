"""MRCLAM loader and replay.  Synthetic files always; the real data set when it is present
(``$EVLOC_DATA`` or ``shared/data`` found walking up from the repository), else skipped."""

import math
from dataclasses import replace

import numpy as np
import pytest

from evloc_drake.data import mrclam as mc

HEAD = "# UTIAS Multi-Robot Cooperative Localization and Mapping Dataset\n# comment\n"


def _write_synthetic(tmp_path, bad=False):
    """Five robots, robot k drives a straight line at 0.1 m/s along +x from (0, k); every robot
    sees its neighbour k+1 (at range 1, bearing +pi/2) every 0.5 s."""
    (tmp_path / "Barcodes.dat").write_text(HEAD + "".join(f"{s} {b}\n" for s, b in
                                                         [(1, 5), (2, 14), (3, 41), (4, 32), (5, 23), (6, 63)]))
    (tmp_path / "Landmark_Groundtruth.dat").write_text(HEAD + "6 0.5 -4.0 0.0001 0.0002\n")
    bc = {1: 5, 2: 14, 3: 41, 4: 32, 5: 23}
    T0 = 1000.0
    for k in range(1, 6):
        t = np.arange(0.0, 60.0, 0.01)
        gt = "".join(f"{T0 + ti:.3f} {0.1 * max(ti - 20, 0):.6f} {float(k):.6f} 0.0\n" for ti in t)
        (tmp_path / f"Robot{k}_Groundtruth.dat").write_text(HEAD + gt)
        to = np.arange(18.0, 60.0, 1 / 67)
        odo = "".join(f"{T0 + ti:.3f} {0.1 if ti >= 20 else 0.0:.3f} 0.000\n" for ti in to)
        if bad:
            odo += "garbage line here\n1 2\n"
        (tmp_path / f"Robot{k}_Odometry.dat").write_text(HEAD + odo)
        ms = ""
        if k < 5:
            ms = "".join(f"{T0 + ti:.3f} {bc[k + 1]} 1.000 {math.pi / 2:.4f}\n" for ti in np.arange(20.0, 60.0, 0.5))
        ms += f"{T0 + 30.0:.3f} 63 5.0 0.1\n"    # a landmark
        ms += f"{T0 + 31.0:.3f} 99 5.0 0.1\n"    # unknown barcode
        (tmp_path / f"Robot{k}_Measurement.dat").write_text(HEAD + ms)
    return tmp_path


def test_loader_maps_barcodes_counts_bad_lines(tmp_path):
    d = mc.load_mrclam(_write_synthetic(tmp_path, bad=True))
    assert sorted(d.robots) == [1, 2, 3, 4, 5]
    assert d.barcodes[2] == 14 and d.landmarks.shape == (1, 5)
    m1 = d.robots[1].measurements
    assert set(m1[:, 1].astype(int)) == {2, 6}           # robot 2 and landmark 6; barcode 99 dropped
    assert d.bad_lines["Robot1_Odometry.dat"] == 2
    assert d.bad_lines["Robot1_Measurement.dat:unknown_barcode"] == 1
    assert d.t0 == pytest.approx(1000.0)
    with pytest.raises(FileNotFoundError):
        mc.load_mrclam(tmp_path / "nope")


def test_step_average_velocity_is_exact_integral():
    odo = np.array([[0.0, 1.0, 0.0], [0.03, 3.0, 0.5], [0.1, 0.0, 0.0]])
    tg = np.array([-0.05, 0.0, 0.05, 0.1])
    v = mc.step_average_velocity(odo, tg)
    assert v[1, 0] == pytest.approx(0.0)              # before the first command
    assert v[2, 0] == pytest.approx((0.03 * 1 + 0.02 * 3) / 0.05)
    assert v[3, 0] == pytest.approx(3.0) and v[3, 1] == pytest.approx(0.5)


def test_groundtruth_grid_and_gap_mask():
    gt = np.array([[0.0, 0, 0, 3.1], [0.1, 1, 0, -3.1], [2.0, 2, 0, -3.1]])
    p, ok = mc.groundtruth_on_grid(gt, np.array([0.05, 1.0, 3.0]))
    assert p[0, 0] == pytest.approx(0.5)
    assert abs(p[0, 2]) == pytest.approx(np.pi, abs=1e-9)   # interpolated across the cut, not through 0
    assert list(ok) == [True, False, False]                  # 1.9 s gap; beyond the record


def test_synthetic_replay_methods(tmp_path):
    d = mc.load_mrclam(_write_synthetic(tmp_path))
    base = mc.ReplayConfig(t_start=19.0, advanced=(1,), global_rate=2.0, global_sigma=(0.01, 0.01, 0.005))
    dr = mc.replay(d, replace(base, method="dr"))
    # straight line with exact odometry: dead reckoning is exact, no messages
    assert dr.group_rmse() < 1e-6 and dr.messages() == 0
    tc = mc.replay(d, replace(base, method="tcla"))
    ec = mc.replay(d, replace(base, method="ecla", ra_lim=2.0))
    # TCLA: one request + one reply per detection, both counted at sender and receiver
    n_det = 4 * 80
    assert tc.log.unique_sent == 2 * n_det and tc.messages() == 4 * n_det
    assert tc.log.total_bytes == 2 * n_det * 79
    assert ec.messages() < tc.messages()
    assert tc.group_rmse() < 0.05 and ec.group_rmse() < 0.05
    assert sum(tc.validator_counts.values()) == tc.log.unique_sent   # every message validated
    assert tc.refused["not_a_robot"] == 5
    with pytest.raises(ValueError):
        mc.replay(d, replace(base, method="nope"))


def test_synthetic_ecla_bounds_covariance_that_dr_lets_grow(tmp_path):
    d = mc.load_mrclam(_write_synthetic(tmp_path))
    base = mc.ReplayConfig(t_start=19.0, global_rate=2.0)
    dr = mc.replay(d, replace(base, method="dr"))
    ec = mc.replay(d, replace(base, method="ecla", ra_lim=2.0))
    assert dr.mean_trace() > 2 * ec.mean_trace()
    # R_A of robot 2 at the end stays near the limit (event cycle), far below dead reckoning's
    from evloc_drake.estimation import events
    ra_ec = events.area_ratio(ec.P[-1, 1, :2, :2], mc.CREATE_AREA)
    ra_dr = events.area_ratio(dr.P[-1, 1, :2, :2], mc.CREATE_AREA)
    assert ra_ec < 2.0 * 1.5 < ra_dr


DATA = mc.find_data_dir()
real = pytest.mark.skipif(DATA is None, reason="MRCLAM_Dataset6 not found (set EVLOC_DATA or place shared/data beside the repo)")


@pytest.fixture(scope="module")
def dataset():
    return mc.load_mrclam(DATA)


@real
def test_real_loader(dataset):
    r = dataset.robots
    assert len(r[1].odometry) > 60000 and len(r[3].measurements) > 5000
    # robot-to-robot detections exist for everyone
    for i in mc.ROBOT_IDS:
        subj = r[i].measurements[:, 1]
        assert ((subj >= 1) & (subj <= 5)).sum() > 300


@real
def test_real_replay_dr_vs_tcla_vs_ecla_first_300s(dataset):
    base = mc.ReplayConfig(duration=300.0)
    dr = mc.replay(dataset, replace(base, method="dr"))
    tc = mc.replay(dataset, replace(base, method="tcla"))
    ec = mc.replay(dataset, replace(base, method="ecla", ecla_model="rb", best_only=False, ra_lim=4.0))
    assert dr.group_rmse() > 0.5
    assert tc.group_rmse() < dr.group_rmse() / 3
    assert ec.group_rmse() < dr.group_rmse() / 2
    assert ec.messages() < 0.3 * tc.messages()
