"""MRCLAM loader and replay.  Synthetic files always; the real data set when it is present
(``$EVLOC_DATA`` or ``shared/data`` found walking up from the repository), else skipped."""

import math
from dataclasses import replace

import numpy as np
import pytest

from evloc_drake.data import mrclam as mc
from evloc_drake.estimation import mrclam_replay as rp
from evloc_drake.estimation import batch_correction as batch
from evloc_drake.models import relative as rel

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


def test_integrate_odometry_exact_arc_and_command_in_force():
    # command (v, w) = (0.2, 0.5) stamped at t = 1 is in force on [1, 3) (next stamp), zero before
    odo = np.array([[1.0, 0.2, 0.5], [3.0, 0.0, 0.0]])
    X = mc.integrate_odometry(odo, np.array([0.0, 1.0, 2.0, 3.0, 4.0]))
    R = 0.2 / 0.5
    assert X[1] == pytest.approx([0, 0, 0], abs=1e-12)               # nothing before the first command
    for k, tt in ((2, 1.0), (3, 2.0)):
        th = 0.5 * tt
        assert X[k] == pytest.approx([R * math.sin(th), R * (1 - math.cos(th)), th], abs=1e-12)
    assert X[4] == pytest.approx(X[3], abs=1e-12)                     # stopped
    # increments on a grid compose back to the same trajectory, whatever the start pose
    tg = np.linspace(0.5, 4.0, 15)
    d = mc.odometry_increments(odo, tg)
    x = np.array([1.0, -2.0, 0.3])
    X2 = mc.integrate_odometry(odo, tg, x)
    for k in range(1, len(tg)):
        x = rel.compose(x, d[k])
        assert x[:2] == pytest.approx(X2[k, :2], abs=1e-9)


def test_batch_rows_jacobian_and_zero_innovation():
    """Rows of an observation buffered 0.8 s ago: h matches the geometry and H is the derivative with
    respect to the current pose (own motion since then from odometry, neighbour shifted by v dt)."""
    from evloc_drake.estimation import cooperative as co
    x = np.array([0.5, 0.2, 0.4])
    odo_then, odo_now = np.array([0.0, 0.0, 0.0]), np.array([0.3, 0.05, 0.2])
    info = co.NeighbourInfo(2, np.array([2.0, 1.5, 1.0]), np.diag([0.01, 0.02, 0.003]),
                            v_global=np.array([0.1, -0.05, 0.0]), stamp=10.0)
    p_then, _ = batch.back_propagate(x, odo_then, odo_now)
    q_then = info.pose[:2] + info.v_global[:2] * (9.2 - 10.0)
    dx, dy = q_then - p_then[:2]
    rho, phi = math.hypot(dx, dy), math.atan2(dy, dx) - p_then[2]
    z, h, H, R, brows, groups = batch.batch_rows(x, info, [(9.2, rho, phi, odo_then)], 10.0, odo_now, 0.01, 4e-4, 0.1)
    assert h == pytest.approx([rho, phi], abs=1e-12) and groups == [[0, 1]] and brows == [1]
    eps = 1e-6
    for c in range(3):
        xp = x.copy(); xp[c] += eps
        hp = batch.batch_rows(xp, info, [(9.2, rho, phi, odo_then)], 10.0, odo_now, 0.01, 4e-4)[1]
        assert (hp - h) / eps == pytest.approx(H[:, c], abs=1e-4)
    assert np.all(np.linalg.eigvalsh(R) > 0)
    x2, P2, n, bad = batch.batch_update(x, np.diag([0.04, 0.04, 0.01]), [(info, [(9.2, rho, phi, odo_then)])],
                                     10.0, odo_now, 0.01, 4e-4)
    assert n == 2 and bad == 0 and x2 == pytest.approx(x, abs=1e-9)     # zero innovation
    assert P2[0, 0] < 0.04


def test_groundtruth_grid_and_gap_mask():
    gt = np.array([[0.0, 0, 0, 3.1], [0.1, 1, 0, -3.1], [2.0, 2, 0, -3.1]])
    p, ok = mc.groundtruth_on_grid(gt, np.array([0.05, 1.0, 3.0]))
    assert p[0, 0] == pytest.approx(0.5)
    assert abs(p[0, 2]) == pytest.approx(np.pi, abs=1e-9)   # interpolated across the cut, not through 0
    assert list(ok) == [True, False, False]                  # 1.9 s gap; beyond the record


def test_synthetic_replay_methods(tmp_path):
    d = mc.load_mrclam(_write_synthetic(tmp_path))
    base = rp.ReplayConfig(t_start=19.0, advanced=(1,), global_rate=2.0, global_sigma=(0.01, 0.01, 0.005))
    dr = rp.replay(d, replace(base, method="dr"))
    # straight line with exact odometry: dead reckoning is exact, no messages
    assert dr.group_rmse() < 1e-6 and dr.messages() == 0
    per, pooled = mc.dead_reckoning_rmse(d)
    assert pooled < 2e-3      # Vicon ramps at 0.1 m/s from t=20 s, the 67 Hz commands step at 20 s
    tc = rp.replay(d, replace(base, method="tcla"))
    ec = rp.replay(d, replace(base, method="ecla", ra_lim=2.0))
    # TCLA: one request + one reply per detection, both counted at sender and receiver
    n_det = 4 * 80
    assert tc.log.unique_sent == 2 * n_det and tc.messages() == 4 * n_det
    assert tc.log.total_bytes == 2 * n_det * 79
    assert ec.messages() < tc.messages()
    assert tc.group_rmse() < 0.05 and ec.group_rmse() < 0.05
    assert sum(tc.validator_counts.values()) == tc.log.unique_sent   # every message validated
    assert tc.refused["not_a_robot"] == 5
    # ECLA accounting: request + reply per exchange and one message per altruistic push, each counted
    # by its sender and its receiver
    assert ec.messages() == 2 * ec.log.unique_sent
    for b in (False, True):
        cfg = replace(base, method="ecla", ra_lim=2.0, keep_log=True, altruistic="all" if b else "off")
        r = rp.replay(d, cfg)
        kinds = [e.kind for e in r.log.entries if e.direction == "tx"]
        from evloc_drake.estimation import messages as mg
        assert kinds.count(mg.REQUEST) == kinds.count(mg.REPLY) > 0
        assert (kinds.count(mg.PUSH) > 0) == b
    with pytest.raises(ValueError):
        rp.replay(d, replace(base, method="nope"))


def test_synthetic_ecla_bounds_covariance_that_dr_lets_grow(tmp_path):
    d = mc.load_mrclam(_write_synthetic(tmp_path))
    base = rp.ReplayConfig(t_start=19.0, global_rate=2.0)
    dr = rp.replay(d, replace(base, method="dr"))
    ec = rp.replay(d, replace(base, method="ecla", ra_lim=2.0))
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
    base = rp.ReplayConfig(duration=300.0)
    dr = rp.replay(dataset, replace(base, method="dr"))
    tc = rp.replay(dataset, replace(base, method="tcla"))
    ec = rp.replay(dataset, replace(base, method="ecla", ecla_model="rb", best_only=False, ra_lim=4.0))
    assert dr.group_rmse() > 0.5
    assert tc.group_rmse() < dr.group_rmse() / 3
    assert ec.group_rmse() < dr.group_rmse() / 2
    assert ec.messages() < 0.3 * tc.messages()


@real
def test_real_dead_reckoning_about_2_6_m(dataset):
    per, pooled = mc.dead_reckoning_rmse(dataset, robots=(2, 3, 4, 5))
    assert 2.3 < np.mean(list(per.values())) < 2.9 and 2.4 < pooled < 3.0


@real
def test_real_full_run_issue_targets(dataset):
    """Issue 3's MRCLAM targets on the whole common span: TCLA and ECLA (batched, pushes, R_A,lim = 8)
    cut dead reckoning's RMSE >= 5x; ECLA uses <= 10 % of TCLA's messages with RMSE <= 1.5x TCLA's."""
    base = rp.ReplayConfig()
    _, dr = mc.dead_reckoning_rmse(dataset, robots=(2, 3, 4, 5))
    tc = rp.replay(dataset, replace(base, method="tcla"))
    ec = rp.replay(dataset, replace(base, method="ecla", ra_lim=8.0))
    assert tc.group_rmse() < dr / 5 and ec.group_rmse() < dr / 5
    assert ec.messages() <= 0.10 * tc.messages()
    assert ec.group_rmse() <= 1.5 * tc.group_rmse()


# --- bad input (issue 10): dropped and counted by reason, or a documented error with file and line ---

def test_implausible_odometry_is_dropped_and_counted(tmp_path):
    d = _write_synthetic(tmp_path)
    f = d / "Robot2_Odometry.dat"
    lines = f.read_text().splitlines(True)
    t_bad = float(lines[500].split()[0]) + 1e-4
    # v = 1e300 (the fuzz case), a turn rate beyond the Create's 3.9 rad/s, and a valid line (kept)
    lines[500:500] = [f"{t_bad:.4f} 1e300 0.0\n", f"{t_bad:.4f} 0.1 100.0\n", f"{t_bad:.4f} 0.1 0.0\n"]
    f.write_text("".join(lines))
    data = mc.load_mrclam(d)
    assert data.bad_lines["Robot2_Odometry.dat:implausible"] == 2
    assert data.bad_lines["Robot2_Odometry.dat"] == 2
    assert len(data.robots[2].odometry) == len(data.robots[1].odometry) + 1
    assert np.all(np.abs(data.robots[2].odometry[:, 1]) <= mc.CREATE_MAX_SPEED)
    per, _ = mc.dead_reckoning_rmse(data)
    assert per[2] < 2e-3          # as without the bad lines (1.8e298 m when v = 1e300 was kept)


def test_unicode_digits_and_underscores_are_not_numbers(tmp_path):
    d = _write_synthetic(tmp_path)
    f = d / "Robot3_Odometry.dat"
    text = f.read_text()
    # float() accepts both of these; the files are ASCII decimal numbers
    f.write_text(text + "1_060.0 0.1 0.0\n" + "\u0661\u0660\u0666\u0660.0 0.1 0.0\n")
    data = mc.load_mrclam(d)
    assert data.bad_lines["Robot3_Odometry.dat:not_a_number"] == 2
    assert data.robots[3].odometry[:, 0].max() < 1060.0


def test_non_utf8_file_names_file_and_line(tmp_path):
    d = _write_synthetic(tmp_path)
    f = d / "Robot4_Measurement.dat"
    f.write_bytes(f.read_bytes() + b"1030.000 14 1.0 0.5\n1031.0 14 \xff\xfe 0.5\n")
    n = f.read_bytes().count(b"\n")
    with pytest.raises(mc.MrclamFormatError, match=rf"Robot4_Measurement\.dat, line {n}: not UTF-8") as e:
        mc.load_mrclam(d)
    assert e.value.line == n and e.value.path == f


def test_truncated_groundtruth_is_a_clear_error_or_counted(tmp_path):
    d = _write_synthetic(tmp_path)
    f = d / "Robot2_Groundtruth.dat"
    lines = f.read_text().splitlines(True)
    # cut mid-line inside the record: the partial last line is dropped and counted, the replay runs
    f.write_text("".join(lines[:4000]) + lines[4000][:7])
    data = mc.load_mrclam(d)
    assert data.bad_lines["Robot2_Groundtruth.dat:columns"] == 1
    r = rp.replay(data, rp.ReplayConfig(method="tcla", t_start=19.0))
    assert r.t[-1] == pytest.approx(39.95, abs=0.06)       # ends with robot 2's ground truth
    # cut before the robot's odometry starts: an error naming the file, not an IndexError in the replay
    f.write_text("".join(lines[:1500]) + lines[1500][:7])
    with pytest.raises(mc.MrclamFormatError, match=r"Robot2_Groundtruth\.dat: the ground truth .* does not "
                                                   r"overlap the odometry"):
        mc.load_mrclam(d)


def test_empty_replay_span_is_a_clear_error(tmp_path):
    data = mc.load_mrclam(_write_synthetic(tmp_path))
    with pytest.raises(ValueError, match="the replay span is empty"):
        rp.ReplayCore(data, rp.ReplayConfig(t_start=1e4))
