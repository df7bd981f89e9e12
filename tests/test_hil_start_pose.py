"""Start pose and restarts (issue 12, item 4): the bridge starts its estimate at the brick's NXT_BOOT_POSE
or at --x0 and warns beyond 3 sigma; a restarted NXT emulator resumes from where it stopped. The
restart test runs the emulator as a process on a can_remote server (bounded time)."""
import contextlib
import json
import math
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from evloc_drake.bridge.can import load_dbc
from evloc_drake.bridge.demo import stop_process
from evloc_drake.bridge.station import build_hil, choose_start_pose
from evloc_drake.scenarios.config import Scenario
from evloc_drake.bridge.demo import free_port

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
DBC = load_dbc()
BOOT = DBC.get_message_by_name("NXT_BOOT_POSE")
SIG = (0.005, 0.005, 0.01)            # the tables' P0 pose sigmas (5 mm, 0.01 rad): 3 sigma = 15 mm, 0.03 rad


def boot_frame(x, y, th, boot=1, robot_id=0):
    return can.Message(arbitration_id=BOOT.frame_id + robot_id, is_extended_id=False,
                       data=BOOT.encode({"X": x, "Y": y, "THETA": th, "BOOT_COUNT": boot}))


def test_choose_start_pose_known_cases():
    diag = [0.25, 1.85, 0.0]
    # no boot frame: the diagram's start, with a note; --x0 wins silently
    r = choose_start_pose(diag, None, None, SIG)
    assert r["x0"] == diag and r["source"] == "diagram" and "no NXT_BOOT_POSE" in r["warnings"][0]
    r = choose_start_pose(diag, [1.0, 2.0, 0.5], None, SIG)
    assert r["x0"] == [1.0, 2.0, 0.5] and r["source"] == "x0" and r["warnings"] == []
    # a boot pose 10 mm / 0.02 rad off (inside 3 sigma): taken, no warning; theta compared wrapped
    boot = {"x": 0.26, "y": 1.85, "theta": 0.02 - 2 * math.pi, "boot_count": 1}
    r = choose_start_pose(diag, None, boot, SIG)
    assert r["source"] == "device" and r["x0"] == pytest.approx([0.26, 1.85, 0.02 - 2 * math.pi])
    assert r["offset"] == pytest.approx([0.01, 0.0, 0.02]) and r["warnings"] == []
    # 20 mm off in y (4 sigma): warned, the device's pose is used
    r = choose_start_pose(diag, None, dict(boot, x=0.25, y=1.87, theta=0.0), SIG)
    assert r["x0"] == pytest.approx([0.25, 1.87, 0.0]) and len(r["warnings"]) == 1
    assert "mismatch" in r["warnings"][0] and "0.020 m" in r["warnings"][0]
    # the robot where the last run stopped (2.35 m away) but --x0 given: warned, --x0 kept
    far = {"x": 2.0, "y": 0.3, "theta": 1.5, "boot_count": 2}
    r = choose_start_pose(diag, [0.25, 1.85, 0.0], far, SIG)
    assert r["x0"] == [0.25, 1.85, 0.0] and r["source"] == "x0"
    assert "boot 2" in r["warnings"][0] and "using --x0" in r["warnings"][0]
    assert r["offset"] == pytest.approx([1.75, -1.55, 1.5])
    # heading alone beyond 3 sigma warns
    r = choose_start_pose(diag, None, dict(boot, x=0.25, theta=0.05), SIG)
    assert len(r["warnings"]) == 1


class BootSender:
    """Plays a brick that announces its pose every 0.1 s on a virtual channel."""

    def __init__(self, ch, pose, boot=1):
        self.bus = can.Bus(interface="virtual", channel=ch)
        self.stop = threading.Event()
        self.t = threading.Thread(target=self._run, args=(pose, boot), daemon=True)
        self.t.start()

    def _run(self, pose, boot):
        while not self.stop.is_set():
            self.bus.send(boot_frame(*pose, boot=boot))
            time.sleep(0.1)

    def close(self):
        self.stop.set()
        self.t.join(2)
        self.bus.shutdown()


def _initial_pose(station):
    sim = Simulator(station.diagram)
    sim.Initialize()
    est = station.estimator
    return est.GetOutputPort("pose_velocity").Eval(est.GetMyContextFromRoot(sim.get_context()))[:3]


@pytest.mark.parametrize("given_x0", [None, [0.5, 0.5, 0.0]])
def test_station_starts_at_the_boot_pose_or_x0(given_x0):
    sc = Scenario(global_sensor="none")
    ch = f"evloc_boot_{time.monotonic_ns()}"
    sender = BootSender(ch, (1.234, -0.5, 0.75), boot=3)
    try:
        with build_hil(sc, can=can.Bus(interface="virtual", channel=ch), x0=given_x0,
                       boot_timeout=2.0) as station:
            st = station.start
            pose = _initial_pose(station)
    finally:
        sender.close()
    assert st["boot"] == pytest.approx({"x": 1.234, "y": -0.5, "theta": 0.75, "boot_count": 3})
    want = [1.234, -0.5, 0.75] if given_x0 is None else given_x0
    assert pose == pytest.approx(want, abs=1e-9)
    assert st["source"] == ("device" if given_x0 is None else "x0")
    assert len(st["warnings"]) == 1 and "mismatch" in st["warnings"][0]    # off the diagram's / --x0's start




@contextlib.contextmanager
def can_server():
    port = free_port()
    p = subprocess.Popen([PY, "-m", "can_remote", "-i", "virtual", "-c", f"boot{port}", "-H", "127.0.0.1",
                          "-p", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 15
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), 0.2).close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise RuntimeError("can_remote did not start")
                time.sleep(0.05)
        yield f"remote:ws://127.0.0.1:{port}/"
    finally:
        stop(p)


stop = stop_process


def start_nxt(url, tmp_path, name, *extra):
    p = subprocess.Popen([PY, "-m", "evloc_drake.hil.devices.nxt", "--can", url, "--state", tmp_path / "nxt_state.json",
                          "--summary", tmp_path / f"{name}.json", "--truth-log", tmp_path / f"{name}.npy",
                          *map(str, extra)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         cwd=tmp_path)
    deadline = time.monotonic() + 30
    while "ready" not in p.stderr.readline():      # the emulator's first line
        assert p.poll() is None and time.monotonic() < deadline, "the NXT emulator did not start"
    return p


def boot_frames(bus, seconds):
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        m = bus.recv(0.05)
        if m is not None and m.arbitration_id == BOOT.frame_id:
            out.append(BOOT.decode(m.data))
    return out


def test_restarted_emulator_resumes_from_its_last_pose_and_the_bridge_starts_there(tmp_path):
    motor = DBC.get_message_by_name("MOTOR_CMD")
    with can_server() as url:
        bus = can.Bus(interface="remote", channel=url.partition(":")[2])
        try:
            nxt = start_nxt(url, tmp_path, "run1", "--x0", 0.5, 0.5, 0.0)
            try:
                first = boot_frames(bus, 1.2)      # idle: it announces its pose every second
                assert first and first[0]["X"] == pytest.approx(0.5) and first[0]["BOOT_COUNT"] == 1
                for i in range(40):                # 2 s of PWM 60 / 40: forward and turning right
                    bus.send(can.Message(arbitration_id=motor.frame_id, is_extended_id=False, data=motor.encode(
                        {"PWM_L": 60, "PWM_R": 40, "PWM_AUX": 0, "MODE": 1, "T_MS": 50 * i})))
                    time.sleep(0.05)
                time.sleep(0.8)                    # the command times out: the robot stops
            finally:
                stop(nxt)
            s1 = json.loads((tmp_path / "run1.json").read_text())
            saved = json.loads((tmp_path / "nxt_state.json").read_text())
            last = np.array(s1["final_pose"])
            assert np.hypot(*(last[:2] - 0.5)) > 0.15          # it drove about 0.2 m
            assert saved["pose"] == pytest.approx(last.tolist()) and saved["boot_count"] == 1
            # the restart ignores --x0: it is where it stopped, boot count 2
            while bus.recv(0.0) is not None:       # the first run's last frames
                pass
            nxt = start_nxt(url, tmp_path, "run2", "--x0", 0.25, 0.25, 0.0)
            try:
                again = boot_frames(bus, 1.2)
                assert again, "no NXT_BOOT_POSE after the restart"
                assert [again[0]["X"], again[0]["Y"]] == pytest.approx(last[:2], abs=1.5e-3)
                assert again[0]["BOOT_COUNT"] == 2
                sc = Scenario(global_sensor="none")
                with build_hil(sc, can=url, boot_timeout=2.5) as station:        # the bridge starts there
                    st = station.start
                with build_hil(sc, can=url, boot_timeout=2.5, x0=[0.25, 0.25, 0.0]) as station:
                    st_x0 = station.start
            finally:
                stop(nxt)
        finally:
            bus.shutdown()
    s2 = json.loads((tmp_path / "run2.json").read_text())
    assert s2["resumed"] and s2["start_pose"] == pytest.approx(last.tolist()) and s2["boot_count"] == 2
    truth2 = np.load(tmp_path / "run2.npy")
    assert truth2[0, 1:3] == pytest.approx(last[:2], abs=1e-9)          # no jump back to --x0
    assert st["source"] == "device" and st["x0"][:2] == pytest.approx(last[:2], abs=1.5e-3)
    assert any("mismatch" in w for w in st["warnings"])               # not at the diagram's start
    assert st_x0["source"] == "x0" and "using --x0" in st_x0["warnings"][0]


def test_replay_starts_where_the_recording_did(tmp_path):
    """The recording keeps the start pose (start_pose.json): the replay of a run that started at the brick's
    boot pose reproduces it exactly, not from the diagram's start."""
    from evloc_drake.bridge.station import load_recorded, replay_hil, run_hil
    sc = Scenario(global_sensor="none")
    ch = f"evloc_boot_rec_{time.monotonic_ns()}"
    sender = BootSender(ch, (1.0, 1.5, 0.3), boot=2)
    try:
        res = run_hil(sc, can=can.Bus(interface="virtual", channel=ch), duration=0.6, record_dir=tmp_path,
                      boot_timeout=2.0)
    finally:
        sender.close()
    assert res.start["source"] == "device"
    assert json.loads((tmp_path / "start_pose.json").read_text())["x0"] == pytest.approx([1.0, 1.5, 0.3])
    rep = replay_hil(sc, tmp_path)
    live = load_recorded(tmp_path)
    assert rep.estimate[0, :3] == pytest.approx([1.0, 1.5, 0.3], abs=1e-6)
    n = min(len(rep.estimate), len(live["estimate"]))
    assert np.max(np.abs(rep.estimate[:n] - live["estimate"][:n])) == 0.0


def test_replay_with_the_live_view_draws_the_replayed_estimate_and_stays_exact(tmp_path, monkeypatch):
    """``evloc hil replay --meshcat``: the replay opens the view (a view records nothing, so it is opened as
    in a live run), draws the replayed estimate (its last drawn body is the replay's final estimate) and
    the replay still reproduces the recording exactly (difference 0.0). Without the flag no view is made."""
    import argparse
    import sys as _sys

    from evloc_drake.bridge import hil_cli
    from evloc_drake.bridge.station import run_hil
    from evloc_drake.systems import meshcat_view as mv
    _sys.path.insert(0, str(Path(__file__).parent))
    from test_meshcat import FakeMeshcat
    sc = Scenario(global_sensor="none")
    ch = f"evloc_mc_rec_{time.monotonic_ns()}"
    sender = BootSender(ch, (1.0, 1.5, 0.3), boot=2)
    try:
        run_hil(sc, can=can.Bus(interface="virtual", channel=ch), duration=0.6, record_dir=tmp_path,
                boot_timeout=2.0)
    finally:
        sender.close()
    fakes = []

    class UrlFake(FakeMeshcat):
        def web_url(self):
            return "http://127.0.0.1:7000"

    def start(port=None):
        fakes.append(UrlFake())
        return fakes[-1]
    monkeypatch.setattr(mv, "start_meshcat", start)
    monkeypatch.setattr(mv, "set_top_view", lambda *a, **kw: None)
    ns = argparse.Namespace(action="replay", file=None, set=[], record=str(tmp_path), can_log=None,
                            mavlink_log=None, duration=None, out=str(tmp_path / "o"), robot_id=0,
                            setpoints=False, meshcat=True, meshcat_port=None, realtime=0.0)
    assert hil_cli.main(ns) == 0
    s = json.loads((tmp_path / "o" / "hil_replay_summary.json").read_text())
    assert s["max_abs_diff_vs_recorded"] == 0.0
    assert len(fakes) == 1
    X = fakes[0].transforms["/evloc/robot0/estimate/body"]
    np.testing.assert_allclose(X[:2, 3], s["final_estimate"][:2], atol=0.02)   # drawn every 0.1 s
    assert X[:2, 3] == pytest.approx([1.0, 1.5], abs=0.05)
    ns.meshcat = False
    assert hil_cli.main(ns) == 0 and len(fakes) == 1
