"""End-to-end HIL across processes, on loopback only: a python-can-remote server (virtual bus), the
NXT emulator over remote CAN, the GPS emulator over MAVLink UDP, an external controller. Every
process is started here and stopped (terminate, then kill) within bounded time."""
import contextlib
import json
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from evloc_drake.bridge.can import SUB_STATUS
from evloc_drake.bridge.demo import stop_process
from evloc_drake.bridge.station import load_recorded, replay_hil, run_hil
from evloc_drake.bridge.mavlink import GPS_STATUS, MAV_LINK_STATUS
from evloc_drake.models import navigation as nav
from evloc_drake.scenarios.config import Scenario
from evloc_drake.systems.ports import FILTER_STATS
from evloc_drake.bridge.demo import free_port

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
S = {k: i for i, k in enumerate(SUB_STATUS)}
GS = {k: i for i, k in enumerate(GPS_STATUS)}
ML = {k: i for i, k in enumerate(MAV_LINK_STATUS)}




class Procs:
    """Processes of one test; all are stopped on exit, whatever happened."""

    def __init__(self):
        self.procs = []

    def start(self, *args, **kw):
        p = subprocess.Popen([PY, *map(str, args)], cwd=ROOT, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, **kw)
        self.procs.append(p)
        return p

    stop = staticmethod(stop_process)

    def close(self):
        for p in reversed(self.procs):
            self.stop(p)


@contextlib.contextmanager
def devices():
    ps = Procs()
    try:
        yield ps
    finally:
        ps.close()


def can_server(ps):
    port = free_port()
    ps.start("-m", "can_remote", "-i", "virtual", "-c", f"e2e{port}", "-H", "127.0.0.1", "-p", port)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), 0.2).close()
            return f"remote:ws://127.0.0.1:{port}/"
        except OSError:
            time.sleep(0.05)
    raise RuntimeError("can_remote server did not start")


def square_start(sc):
    n = sc.navigation
    path = nav.make_path(n.path, size=n.size, centre=(n.origin[0] + n.size / 2,
                                                     n.origin[1] + n.size / 2))
    return nav.path_start_pose(path)


def gps_scenario(duration):
    # thesis profile: the numbers below (and the README's HIL/simulation ratio) were measured with it
    sc = Scenario(name="hil_square", duration=duration, global_sensor="gps", profile="thesis")
    sc.filter.name = "KF2s4m"          # KF EBGC: Alg. 12 with the event-based global correction
    sc.filter.correction = "kalman"    # as measured (the thesis profile would give (8.2) on this robot)
    return sc


def gps_args(sc, seed):
    # the simulated GPS (models.sensors.GpsModel) reports a heading too, so the emulated receiver must:
    # without --heading the bridge never corrects theta, and the 60-s square's mean error was 0.08-0.22 m
    # (seeds 1-4) against 0.045-0.136 m with it and 0.023-0.107 m in simulation (20 seeds, mean 0.068)
    s = sc.sensors
    return ["--rate", s.gps_rate, "--sigma", s.gps_noise, "--bias", s.gps_bias,
            "--outage-every", 1.0 / s.gps_outage_rate, "--n-sat-mean", s.gps_nsat_mean,
            "--seed", seed, "--heading"]


def truth_at(truth_npy, t_wall):
    tr = np.load(truth_npy)
    return np.stack([np.interp(t_wall, tr[:, 0], tr[:, i]) for i in (1, 2, 3)], axis=1)


def test_square_60s_wall_clock_kf_ebgc_within_2x_of_simulation(tmp_path):
    from evloc_drake.scenarios.builder import run_scenario
    D = 60.0
    sc = gps_scenario(D)
    x0 = square_start(sc)
    p_gps, p_truth = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    rec = tmp_path / "rec"
    with devices() as ps:
        can_url = can_server(ps)
        ps.start("-m", "hil.devices.gps", "--mavlink", f"udpout:127.0.0.1:{p_gps}",
                 "--truth", f"udpin:127.0.0.1:{p_truth}", "--duration", D + 10,
                 *gps_args(sc, sc.seed * 7919 + 13))
        ps.start("-m", "hil.devices.nxt", "--can", can_url, "--x0", *x0,
                 "--truth", f"udpout:127.0.0.1:{p_truth}", "--duration", D + 10,
                 "--truth-log", tmp_path / "truth.npy", "--summary", tmp_path / "nxt.json")
        time.sleep(1.5)        # the emulators import numpy/cantools/pymavlink first
        res = run_hil(sc, can=can_url, mavlink=f"udpin:127.0.0.1:{p_gps}", duration=D,
                      record_dir=rec)
    truth = truth_at(tmp_path / "truth.npy", res.realtime.wall_start + res.t)
    err_hil = np.hypot(*(res.estimate[:, :2] - truth[:, :2]).T)
    sim = run_scenario(gps_scenario(D))
    err_sim = np.hypot(*(sim.estimate[:, :2] - sim.truth[:, :2]).T)
    summary = res.summary()
    print(json.dumps({"err_hil_mean": err_hil.mean(), "err_sim_mean": err_sim.mean(),
                      "realtime": summary["realtime"], "timing": summary["timing_ms"]}, indent=1))
    assert res.realtime.achieved_rate == pytest.approx(1.0, abs=0.05)
    # every missed 50 ms deadline is reported with its time; how many depends on what else the
    # 2-core machine runs (0-63 of 1200 seen), so only a gross failure of pacing fails the test
    missed = res.realtime.missed_deadlines
    assert len(missed) <= 0.25 * D / sc.Ts
    assert all(0 <= k <= D / sc.Ts + 1 and lag > 0.0 for k, lag in missed)
    gps = res.logs["gps_status"][-1]
    assert gps[GS["delivered"]] > 10                    # EBGC closed the loop over MAVLink
    assert res.logs["stats"][-1][FILTER_STATS.global_corrections] > 10   # global corrections applied
    assert res.logs["can_status"][res.t > 1.0, 3].max() == 0   # the CAN link never went silent
    assert np.all(np.isfinite(res.estimate))
    assert err_hil.mean() <= 2.0 * err_sim.mean(), (err_hil.mean(), err_sim.mean())
    # deterministic replay of the recorded run into the same diagram
    rep = replay_hil(gps_scenario(D), rec)
    live = load_recorded(rec)
    assert np.max(np.abs(rep.estimate - live["estimate"])) <= 1e-9


def test_external_controller_gets_odometry_and_moves_the_robot(tmp_path):
    D = 8.0
    sc = Scenario(name="hil_setpoints", duration=D, global_sensor="none")
    sc.trigger.kind = "none"
    p_mav = free_port(socket.SOCK_DGRAM)
    with devices() as ps:
        can_url = can_server(ps)
        nxt = ps.start("-m", "hil.devices.nxt", "--can", can_url, "--duration", D + 6,
                       "--summary", tmp_path / "nxt.json")
        ctl = ps.start("-m", "hil.devices.controller", "--mavlink", f"udpout:127.0.0.1:{p_mav}",
                       "--mode", "velocity", "--v", 0.12, "--w", 0.3, "--duration", D + 1,
                       "--summary", tmp_path / "ctl.json", "--record", tmp_path / "odo.npy")
        res = run_hil(sc, can=can_url, mavlink=f"udpin:127.0.0.1:{p_mav}", duration=D,
                      setpoints=True)
        ctl.wait(10)
        Procs.stop(nxt)
    c = json.loads((tmp_path / "ctl.json").read_text())
    n = json.loads((tmp_path / "nxt.json").read_text())
    assert c["odometry"] >= 0.8 * 20 * (D - 1)                 # ODOMETRY at the estimator rate
    assert 17.0 <= c["odometry_rate_hz"] <= 23.0
    moved = math.hypot(n["final_pose"][0] - 0.25, n["final_pose"][1] - 0.25)
    assert moved > 0.4                                        # the set-points drove the robot
    assert abs(n["final_pose"][2]) > 1.0                      # ... turning counter-clockwise
    odo = np.load(tmp_path / "odo.npy")
    assert math.hypot(*(odo[-1, 2:4] - odo[0, 2:4])) > 0.3      # and the controller saw it move
    assert res.logs["pwm"][:, 0].max() > 10


def test_bad_wire_input_counted_watchdog_restart_estimator_goes_on(tmp_path):
    D = 12.0
    sc = gps_scenario(D)
    p_gps = free_port(socket.SOCK_DGRAM)
    with devices() as ps:
        can_url = can_server(ps)
        ps.start("-m", "hil.devices.gps", "--mavlink", f"udpout:127.0.0.1:{p_gps}",
                 "--duration", D + 6, "--garbage-every", 3, "--bad-crc-every", 4,
                 "--duplicate-every", 5, "--outage-every", 2.0, "--seed", 3)
        nxt = ps.start("-m", "hil.devices.nxt", "--can", can_url, "--duration", D + 6,
                       "--bad-every", 10, "--silence", 3.0, 1.5, "--summary", tmp_path / "n1.json")

        def restart(k, t):     # the brick reboots at t = 7 s
            nonlocal nxt
            if k == int(7.0 / sc.Ts):
                Procs.stop(nxt)
                nxt = ps.start("-m", "hil.devices.nxt", "--can", can_url, "--duration", D,
                               "--boot-count", 2)
        res = run_hil(sc, can=can_url, mavlink=f"udpin:127.0.0.1:{p_gps}", duration=D,
                      on_cycle=restart)
    L = res.logs
    can_st = L["can_status"]
    gyro, compass = L["gyro_status"][-1], L["compass_status"][-1]
    assert can_st[-1][1] > 0                                   # unknown ids
    assert gyro[S["wrong_dlc"]] > 0 and gyro[S["duplicate"]] > 0
    assert gyro[S["out_of_order"]] > 0
    assert compass[S["out_of_range"]] > 0
    mav = L["mavlink_status"][-1]
    assert mav[ML["garbage_bytes"]] > 0 and mav[ML["bad_crc"]] > 0
    gps = L["gps_status"][-1]
    assert gps[GS["duplicate"]] > 0 and gps[GS["no_fix"]] > 0
    assert L["encoders_status"][-1][S["restarts"]] >= 1         # the rebooted brick re-synced
    # the silence (3 s after the brick started) is flagged within 1 s, and the link comes back
    t_quiet = json.loads((tmp_path / "n1.json").read_text())["t_wall0"] + 3.0 \
        - res.realtime.wall_start
    silent = (can_st[:, 3] > 0) & (res.t > t_quiet)
    assert silent.any()
    t_flag = res.t[np.argmax(silent)]
    assert 0.0 < t_flag - t_quiet <= 1.0
    assert can_st[-1][5] >= 1 and not silent[-1]
    assert np.all(np.isfinite(res.estimate))                   # the estimator went on
    assert L["stats"][-1][0] >= 0.95 * D / sc.Ts
