"""GPS receiver emulator: MAVLink fixes at a set rate with varying N_sat, outages and bias.

The error processes are the core's ``models.sensors.GpsModel`` (seeded N_sat, outages with no fix,
slowly varying bias, sigma growing as N_sat falls), the white noise a ``NoiseStream``. The true
position comes from the NXT emulator's LOCAL_POSITION_NED (``--truth udpin:...``) or stays at
``--x0``; the true heading from its ATTITUDE (else the course over ground, held below 1 mm/s). Fixes go out as GPS_INPUT, GPS_RAW_INT or HIL_GPS (``--msg``), in WGS-84 around the datum; GPS_INPUT
and GPS_RAW_INT carry the fix's horizontal accuracy, GPS_RAW_INT also its heading accuracy (hdg_acc).
Fault injection: ``--garbage-every N`` / ``--bad-crc-every N`` / ``--duplicate-every N`` fixes.

    python -m evloc_drake.hil.devices.gps --mavlink udpout:127.0.0.1:14550 --truth udpin:127.0.0.1:14551
"""
from __future__ import annotations

import dataclasses
import math
import os
import sys

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from evloc_drake.bridge.mavlink import GeoDatum, local_to_geodetic, ned_to_w, yaw_ned_to_theta  # noqa: E402
from evloc_drake.models.noise import NoiseStream  # noqa: E402
from evloc_drake.models.sensors import GpsConfig, GpsModel  # noqa: E402
from ._common import Pacer, Stop, base_parser, write_summary  # noqa: E402

mav = mavutil.mavlink


def main(argv=None) -> int:
    p = base_parser(__doc__, prog="python -m evloc_drake.hil.devices.gps")
    p.add_argument("--mavlink", required=True, help="where fixes go (udpout:/tcp:/udpin:/tcpin:)")
    p.add_argument("--truth", default=None, help="MAVLink URL where the true pose arrives")
    p.add_argument("--x0", type=float, nargs=2, default=(0.0, 0.0), help="position [m] while no --truth arrives")
    p.add_argument("--datum", type=float, nargs=3, default=(41.3851, 2.1734, 12.0),
                   metavar=("LAT", "LON", "ALT"), help="WGS-84 origin of the local frame")
    p.add_argument("--rate", type=float, default=4.0, help="fix rate [Hz]")
    p.add_argument("--msg", choices=("GPS_INPUT", "GPS_RAW_INT", "HIL_GPS"), default="GPS_INPUT", help="MAVLink message the fixes go out as")
    p.add_argument("--sysid", type=int, default=20, help="MAVLink system id of the receiver")
    p.add_argument("--seed", type=int, default=1, help="seed of N_sat, outages, bias and noise")
    p.add_argument("--sigma", type=float, default=None, help="sigma_xy at the reference N_sat [m] (None: GpsConfig's)")
    p.add_argument("--bias", type=float, default=None, help="bias amplitude [m] (None: GpsConfig's)")
    p.add_argument("--outage-every", type=float, default=None, help="mean gap between outages [s] (None: GpsConfig's)")
    p.add_argument("--n-sat-mean", type=float, default=None, help="mean number of satellites (None: GpsConfig's)")
    p.add_argument("--heading", action="store_true", help="send the (noisy) heading too")
    p.add_argument("--garbage-every", type=int, default=0, help="write garbage bytes after every N-th fix (0: never)")
    p.add_argument("--bad-crc-every", type=int, default=0, help="corrupt the CRC of every N-th fix (0: never)")
    p.add_argument("--duplicate-every", type=int, default=0, help="send every N-th fix twice (0: never)")
    a = p.parse_args(argv)

    cfg = GpsConfig(rate=a.rate)
    over = {k: v for k, v in (("sigma_xy_ref", a.sigma), ("bias_amp", a.bias),
                             ("outage_every", a.outage_every), ("n_sat_mean", a.n_sat_mean))
            if v is not None}
    cfg = dataclasses.replace(cfg, **over)
    model = GpsModel(cfg, a.seed)
    noise = NoiseStream(a.seed, 3)
    datum = GeoDatum(*a.datum)
    out = mavutil.mavlink_connection(a.mavlink, source_system=a.sysid,
                                     source_component=mav.MAV_COMP_ID_GPS)
    truth = mavutil.mavlink_connection(a.truth, source_system=a.sysid) if a.truth else None
    stop = Stop()
    print(f"gps: ready ({a.msg} at {a.rate:g} Hz to {a.mavlink})", file=sys.stderr, flush=True)
    pose = [a.x0[0], a.x0[1], 0.0]
    has_attitude = False
    pace = Pacer(1.0 / a.rate)
    t = 0.0
    j = 0
    counts = {"fixes": 0, "no_fix": 0, "garbage": 0, "bad_crc": 0, "duplicates": 0, "truth": 0}
    try:
        while not stop.flag and (a.duration <= 0 or t < a.duration):
            if truth is not None:
                while (m := truth.recv_match(type=["LOCAL_POSITION_NED", "ATTITUDE"], blocking=False)) is not None:
                    if m.get_type() == "ATTITUDE":     # the true heading (the NXT emulator sends it)
                        pose[2] = yaw_ned_to_theta(m.yaw, datum)
                        has_attitude = True
                        continue
                    pose[0], pose[1] = ned_to_w(m.x, m.y, datum)
                    v = math.hypot(m.vx, m.vy)
                    if v > 1e-3 and not has_attitude:
                        pose[2] = math.atan2(m.vx, m.vy)   # course over ground (a truth source without ATTITUDE)
                    counts["truth"] += 1
            t_fix = j / a.rate
            f = model.fix(pose, t_fix, noise.normal(j))
            n_sat = int(f[3])
            valid = f[4] > 0.5
            sxy = math.sqrt(f[5])
            if valid:
                lat, lon, alt = local_to_geodetic(f[0], f[1], 0.0, datum)
                fix_type = 3
            else:
                lat, lon, alt, fix_type = 0.0, 0.0, 0.0, 1
                counts["no_fix"] += 1
            la, lo = int(round(lat * 1e7)), int(round(lon * 1e7))
            hdop = sxy / 1.5
            yaw_cd = 0
            if a.heading and valid:
                yaw = (math.pi / 2 - f[2]) % (2 * math.pi)
                yaw_cd = int(round(math.degrees(yaw) * 100)) or 36000
            t_us = int(t_fix * 1e6) + 1_000_000
            if a.msg == "GPS_INPUT":
                msg = out.mav.gps_input_encode(t_us, 0, 0, 0, 0, fix_type, la, lo, alt, hdop, hdop,
                                               0, 0, 0, 0, sxy, sxy, n_sat, yaw=yaw_cd)
            elif a.msg == "GPS_RAW_INT":
                # h_acc [mm] and hdg_acc [degE5]: the fix's own 1-sigma accuracies (GpsModel.sigmas)
                hdg_acc = int(round(math.degrees(math.sqrt(f[7])) * 1e5)) if yaw_cd else 0
                msg = out.mav.gps_raw_int_encode(t_us, fix_type, la, lo, int(alt * 1000),
                                                 int(hdop * 100), 65535, 0, 65535, n_sat,
                                                 h_acc=int(sxy * 1000), yaw=yaw_cd, hdg_acc=hdg_acc)
            else:
                msg = out.mav.hil_gps_encode(t_us, fix_type, la, lo, int(alt * 1000),
                                             int(hdop * 100), 65535, 0, 0, 0, 0, 65535, n_sat,
                                             yaw=yaw_cd)
            buf = msg.pack(out.mav)
            out.mav.seq = (out.mav.seq + 1) % 256
            j += 1
            if a.bad_crc_every and j % a.bad_crc_every == 0:
                bad = bytearray(buf)
                bad[-1] ^= 0xA5
                out.write(bytes(bad))
                counts["bad_crc"] += 1
            else:
                out.write(buf)
                counts["fixes"] += 1
                if a.duplicate_every and j % a.duplicate_every == 0:
                    out.write(buf)
                    counts["duplicates"] += 1
            if a.garbage_every and j % a.garbage_every == 0:
                out.write(b"\x11\x22garbage\x00\xff")
                counts["garbage"] += 1
            if j % max(1, int(a.rate)) == 0:
                out.mav.heartbeat_send(mav.MAV_TYPE_GPS, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                       mav.MAV_STATE_ACTIVE)
            t = pace.wait()
    finally:
        out.close()
        if truth is not None:
            truth.close()
        write_summary(a.summary, dict(counts, device="gps", missed_ticks=pace.missed))
    return 0


if __name__ == "__main__":
    sys.exit(main())
