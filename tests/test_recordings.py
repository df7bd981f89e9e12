"""Recordings (issue 12, item 6), across processes: the NXT and GPS emulators run as processes (CAN through a
can_remote server, MAVLink over UDP on 127.0.0.1), the bridge records. ``can.asc`` stamps are the frames'
receive times; ``mavlink.tlog`` is a standard tlog that holds every message in and out (read back with
pymavlink's own tlog reader); the replay of the recording is still exact."""
import collections
import json
import subprocess
import time

import numpy as np
import pytest

from evloc_drake.bridge import mavlink as _bridge_mavlink  # noqa: F401  (MAVLink 2 before pymavlink loads)
from evloc_drake.bridge._replay import load_index
from evloc_drake.bridge.can import read_asc
from evloc_drake.bridge.demo import free_port
from evloc_drake.bridge.station import load_recorded, replay_hil, run_hil
from evloc_drake.scenarios.config import Scenario

from test_hil_start_pose import DBC, PY, can_server, stop
from pymavlink import mavutil  # noqa: E402

ENC = DBC.get_message_by_name("ENCODERS")
DURATION = 3.0


def _start(args, tmp_path, name):
    p = subprocess.Popen([PY, "-m", *map(str, args)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         cwd=tmp_path)
    deadline = time.monotonic() + 30
    while "ready" not in p.stderr.readline():
        assert p.poll() is None and time.monotonic() < deadline, f"the {name} emulator did not start"
    return p


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rec")
    rec = tmp / "rec"
    p_gps, p_truth = free_port(__import__("socket").SOCK_DGRAM), free_port(__import__("socket").SOCK_DGRAM)
    sc = Scenario(global_sensor="gps", duration=DURATION)
    with can_server() as url:
        gps = _start(["evloc_drake.hil.devices.gps", "--mavlink", f"udpout:127.0.0.1:{p_gps}", "--truth",
                      f"udpin:127.0.0.1:{p_truth}", "--rate", 4, "--heading", "--summary", tmp / "gps.json"],
                     tmp, "GPS")
        nxt = _start(["evloc_drake.hil.devices.nxt", "--can", url, "--truth", f"udpout:127.0.0.1:{p_truth}",
                      "--summary", tmp / "nxt.json"], tmp, "NXT")
        try:
            res = run_hil(sc, can=url, mavlink=f"udpin:127.0.0.1:{p_gps}", duration=DURATION, record_dir=rec,
                          boot_timeout=2.5)
        finally:
            stop(nxt)
            stop(gps)
    return {"sc": sc, "rec": rec, "res": res, "nxt": json.loads((tmp / "nxt.json").read_text())}


def test_asc_stamps_are_receive_times(recording):
    """Each ENCODERS frame's stamp in can.asc, on the wall clock (the index keeps the log's t0), is within
    milliseconds after the emulator sent it (its T_MS on the emulator's clock t_wall0 + T_MS). Poll times
    (the old stamps) are on the simulator's clock: they sit on the 5 ms poll grid, and the bridge's t = 0
    is seconds after the emulator's start (it waits for the boot pose)."""
    rec = recording["rec"]
    msgs, drops = read_asc(rec / "can.asc")
    assert drops == {}
    t0 = load_index(rec / "can.asc")["t0"]
    enc = [m for m in msgs if m.is_rx and m.arbitration_id == ENC.frame_id]
    assert len(enc) >= 0.8 * DURATION * 20
    sent = np.array([recording["nxt"]["t_wall0"] + ENC.decode(m.data)["T_MS"] * 1e-3 for m in enc])
    recv = t0 + np.array([m.timestamp for m in enc])
    delay = recv - sent
    assert np.median(delay) == pytest.approx(0.0, abs=0.02)
    assert np.mean((delay > -0.002) & (delay < 0.1)) > 0.95
    on_grid = np.abs(np.array([m.timestamp for m in enc]) / 0.005 - np.round(np.array([m.timestamp for m in enc]) / 0.005))
    assert np.mean(on_grid < 2e-3) < 0.3               # receive times are not on the poll grid
    # both directions are in the log: the bridge's MOTOR_CMD and ESTIMATE_POSE frames as Tx
    tx = collections.Counter(m.arbitration_id for m in msgs if not m.is_rx)
    for name in ("MOTOR_CMD", "ESTIMATE_POSE", "ESTIMATE_COV"):
        assert tx[DBC.get_message_by_name(name).frame_id] >= 0.8 * DURATION * 20, name


def test_tlog_is_a_standard_tlog_of_every_message_in_and_out(recording):
    """pymavlink's tlog reader (8-byte big-endian us stamp + packet) reads every record; the GPS's fixes
    and its 1 Hz heartbeats (system 20) are in, and so is every outgoing ODOMETRY, LOCAL_POSITION_NED and
    HEARTBEAT of the bridge (system 1): the old tlog held only the fixes the bridge used."""
    rec = recording["rec"]
    res = recording["res"]
    log = mavutil.mavlink_connection(str(rec / "mavlink.tlog"))
    got = collections.Counter()
    stamps = []
    while (m := log.recv_match()) is not None:
        got[(m.get_type(), m.get_srcSystem())] += 1
        stamps.append(m._timestamp)
    n_cycles = int(round(DURATION / 0.05))
    assert got[("GPS_INPUT", 20)] >= 4 * DURATION - 3
    assert got[("HEARTBEAT", 20)] >= DURATION - 2
    sent = res.summary()["links"]["mavlink_status"]["tx_msgs"]
    ours = got[("ODOMETRY", 1)] + got[("LOCAL_POSITION_NED", 1)] + got[("HEARTBEAT", 1)] - 1   # - the marker
    assert sent <= ours <= sent + 3                       # (the last status sample may precede a publish)
    assert got[("ODOMETRY", 1)] >= n_cycles - 2
    assert got[("ODOMETRY", 1)] == got[("LOCAL_POSITION_NED", 1)]
    # wall-clock stamps: from the recording's start, through the run, in order (two threads write)
    t0 = load_index(rec / "mavlink.tlog")["t0"]
    s = np.array(stamps)
    assert s[0] == pytest.approx(t0, abs=1e-6) and s[-1] - t0 < DURATION + 6.0
    assert np.all(np.diff(s) > -0.005)


def test_the_replay_of_a_receive_stamped_recording_is_exact(recording):
    rec = recording["rec"]
    rep = replay_hil(recording["sc"], rec)
    live = load_recorded(rec)
    n = min(len(rep.estimate), len(live["estimate"]))
    assert n >= 0.9 * DURATION / recording["sc"].log_period
    assert np.max(np.abs(rep.estimate[:n] - live["estimate"][:n])) == 0.0
    assert rep.timing["replay_drops"] == {"can": {}, "mavlink": {}}
