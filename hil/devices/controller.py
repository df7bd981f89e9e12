"""External controller emulator: sends SET_POSITION_TARGET_LOCAL_NED set-points and records the
ODOMETRY it receives (a companion computer or ground station driving the robot over MAVLink).

``--mode velocity --v V --w W``: body-frame velocity set-points (forward speed, yaw rate CCW);
``--mode waypoints --points x1 y1 x2 y2 ...``: position set-points in W, switching to the next
point when the received ODOMETRY is within ``--radius``. ``--record FILE.npy`` stores
[t_wall, time_usec, x_W, y_W, theta_W, var_x, var_y, var_theta] per ODOMETRY.

    python -m evloc_drake.hil.devices.controller --mavlink udpout:127.0.0.1:14550 --mode velocity --v 0.1
"""
from __future__ import annotations

import math
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from evloc_drake.bridge.mavlink import GeoDatum, ned_to_w, w_to_ned, yaw_ned_to_theta  # noqa: E402
from ._common import Stop, base_parser, write_summary  # noqa: E402

mav = mavutil.mavlink
POS_ONLY = 0b110111111000
VEL_RATE = 0b010111000111


def main(argv=None) -> int:
    p = base_parser(__doc__, prog="python -m evloc_drake.hil.devices.controller")
    p.add_argument("--mavlink", required=True, help="MAVLink URL the set-points go to and the ODOMETRY comes from, e.g. udpout:127.0.0.1:14550")
    p.add_argument("--mode", choices=("velocity", "waypoints"), default="velocity", help="velocity: body-frame (--v, --w); waypoints: position set-points (--points)")
    p.add_argument("--v", type=float, default=0.1, help="forward speed set-point [m/s] (velocity mode)")
    p.add_argument("--w", type=float, default=0.0, help="yaw rate set-point, CCW [rad/s] (velocity mode)")
    p.add_argument("--points", type=float, nargs="*", default=(), help="waypoints x1 y1 x2 y2 ... in W [m] (waypoints mode)")
    p.add_argument("--radius", type=float, default=0.1, help="switch to the next waypoint within this distance [m]")
    p.add_argument("--rate", type=float, default=10.0, help="set-point rate [Hz]")
    p.add_argument("--target-system", type=int, default=1, help="MAVLink system id of the bridge")
    p.add_argument("--record", default=None, help="store the received ODOMETRY here (.npy)")
    a = p.parse_args(argv)

    conn = mavutil.mavlink_connection(a.mavlink, source_system=190,
                                      source_component=mav.MAV_COMP_ID_ONBOARD_COMPUTER)
    datum = GeoDatum(0.0, 0.0)
    stop = Stop()
    pts = np.asarray(a.points, float).reshape(-1, 2) if a.points else np.zeros((0, 2))
    i_pt = 0
    rows = []
    t0 = time.monotonic()
    t_next = 0.0
    t_hb = 0.0
    n_sp = 0
    try:
        while not stop.flag and (a.duration <= 0 or time.monotonic() - t0 < a.duration):
            now = time.monotonic() - t0
            if now >= t_hb:
                conn.mav.heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                        0, 0, mav.MAV_STATE_ACTIVE)
                t_hb += 1.0
            if now >= t_next:
                ms = int(now * 1000)
                if a.mode == "velocity":
                    conn.mav.set_position_target_local_ned_send(
                        ms, a.target_system, 1, mav.MAV_FRAME_BODY_NED, VEL_RATE, 0, 0, 0,
                        a.v, 0, 0, 0, 0, 0, 0, -a.w)
                elif len(pts):
                    n, e = w_to_ned(pts[i_pt, 0], pts[i_pt, 1], datum)
                    conn.mav.set_position_target_local_ned_send(
                        ms, a.target_system, 1, mav.MAV_FRAME_LOCAL_NED, POS_ONLY, n, e, 0,
                        0, 0, 0, 0, 0, 0, 0, 0)
                n_sp += 1
                t_next += 1.0 / a.rate
            m = conn.recv_match(type="ODOMETRY", blocking=True, timeout=0.01)
            if m is not None:
                x, y = ned_to_w(m.x, m.y, datum)
                yaw = 2.0 * math.atan2(m.q[3], m.q[0])
                c = m.pose_covariance
                rows.append((time.time(), m.time_usec, x, y, yaw_ned_to_theta(yaw, datum),
                             c[6], c[0], c[20]))
                if a.mode == "waypoints" and len(pts) and \
                        math.hypot(x - pts[i_pt, 0], y - pts[i_pt, 1]) < a.radius:
                    i_pt = (i_pt + 1) % len(pts)
    finally:
        conn.close()
        arr = np.asarray(rows) if rows else np.zeros((0, 8))
        if a.record:
            np.save(a.record, arr)
        rate = 0.0
        if len(arr) > 2:
            rate = (len(arr) - 1) / (arr[-1, 0] - arr[0, 0])
        write_summary(a.summary, {"device": "controller", "setpoints": n_sp, "odometry": len(arr),
                                  "odometry_rate_hz": rate,
                                  "first_pose": arr[0, 2:5].tolist() if len(arr) else None,
                                  "last_pose": arr[-1, 2:5].tolist() if len(arr) else None})
    return 0


if __name__ == "__main__":
    sys.exit(main())
