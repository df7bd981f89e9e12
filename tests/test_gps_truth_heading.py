"""The GPS emulator's heading is the robot's true heading (the NXT emulator's ATTITUDE on the truth link), as
the simulated GPS's is, not the course over ground, which differs from it whenever the robot turns in place
(the course is held below 1 mm/s) or slips sideways (the Ackermann robot). Across processes: the GPS
emulator runs as a process, this test plays the NXT's truth link."""
import math
import os
import subprocess
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

import pytest  # noqa: E402

from evloc_drake.bridge import mavlink as bm  # noqa: E402
from evloc_drake.bridge.demo import free_port  # noqa: E402

from pymavlink import mavutil  # noqa: E402


def _gps_heading(send_attitude: bool, tmp_path) -> list:
    import socket
    p_out, p_truth = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{p_out}")
    gps = subprocess.Popen([sys.executable, "-m", "evloc_drake.hil.devices.gps", "--mavlink",
                            f"udpout:127.0.0.1:{p_out}", "--truth", f"udpin:127.0.0.1:{p_truth}", "--rate", "10",
                            "--heading", "--msg", "GPS_RAW_INT", "--duration", "4", "--bias", "0"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 30
        while "ready" not in gps.stderr.readline():
            assert gps.poll() is None and time.monotonic() < deadline
        tx = mavutil.mavlink_connection(f"udpout:127.0.0.1:{p_truth}", source_system=250)
        thetas = []
        end = time.monotonic() + 2.5
        k = 0
        while time.monotonic() < end:
            # moving east (course over ground 0) while heading north (theta = pi/2): a robot that side-slips,
            # or one that turned in place after its last forward motion
            tx.mav.local_position_ned_send(k * 50, 0.0, 0.01 * k, 0.0, 0.0, 0.1, 0.0)
            if send_attitude:
                tx.mav.attitude_send(k * 50, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)       # yaw 0: facing north
            k += 1
            while (m := rx.recv_match(type="GPS_RAW_INT", blocking=False)) is not None:
                if m.fix_type >= 3 and m.yaw:
                    thetas.append(bm.yaw_ned_to_theta(math.radians(m.yaw / 100.0), bm.DEFAULT_DATUM))
            time.sleep(0.05)
        tx.close()
    finally:
        gps.terminate()
        gps.wait(5)
        rx.close()
    return thetas[5:]


def test_gps_heading_is_the_true_heading(tmp_path):
    th = _gps_heading(True, tmp_path)
    assert len(th) >= 10
    assert max(abs(math.remainder(t - math.pi / 2, 2 * math.pi)) for t in th) < 0.2   # hdg noise ~2.4 deg


def test_without_attitude_the_course_over_ground_is_the_fallback(tmp_path):
    th = _gps_heading(False, tmp_path)
    assert len(th) >= 10
    assert max(abs(math.remainder(t, 2 * math.pi)) for t in th) < 0.2
