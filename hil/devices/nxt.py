"""NXT brick emulator: differential-drive physics, sensors on CAN at 20 Hz, PWM from CAN.

Physics and sensor errors come from ``evloc_drake.models`` (the same kernels the simulation uses):
motor (3.54), wheel kinematics (3.13) and the arc step (3.10); encoders, gyro, compass and
accelerometers from ``models.sensors``. Frames follow ``hil/nxt.dbc`` with ids base + robot id.
A MOTOR_CMD older than ``--cmd-timeout`` stops the motors, as the brick's firmware would.

Optional: ``--truth URL`` sends the true pose as MAVLink LOCAL_POSITION_NED (sysid 250) to the GPS
emulator, which needs the robot's position; ``--camera`` answers GLOBAL_POSE_REQUEST like the
overhead camera server (true pose + noise, T_CAM = 50 ms); ``--truth-log`` writes the true pose.
Fault injection for tests: ``--bad-every N`` sends a wrong-DLC, an unknown-id, an out-of-range,
a duplicated and an out-of-order (late) frame every N cycles; ``--silence START DUR`` stops all traffic for DUR s from START.

    python -m evloc_drake.hil.devices.nxt --can remote:ws://127.0.0.1:54701/ --duration 60
"""
from __future__ import annotations

import math
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

import can  # noqa: E402
import numpy as np  # noqa: E402

from evloc_drake.bridge.can import load_dbc  # noqa: E402
from evloc_drake.models import differential as D  # noqa: E402
from evloc_drake.models import motor as M  # noqa: E402
from evloc_drake.models import sensors as S  # noqa: E402
from evloc_drake.models.noise import NoiseStream  # noqa: E402
from evloc_drake.models.params import DIFFERENTIAL_NXT, NXT_MOTOR  # noqa: E402
from ._common import Pacer, Stop, base_parser, frame, open_can, write_summary  # noqa: E402

G = 9.80665


def main(argv=None) -> int:
    p = base_parser(__doc__, prog="python -m evloc_drake.hil.devices.nxt")
    p.add_argument("--can", required=True, help="INTERFACE:CHANNEL, e.g. remote:ws://127.0.0.1:54701/")
    p.add_argument("--robot-id", type=int, default=0, help="CAN id offset of this brick (base id + k)")
    p.add_argument("--rate", type=float, default=20.0, help="sensor rate [Hz]")
    p.add_argument("--substeps", type=int, default=5,
                   help="physics steps per sensor period (commands apply at the next one)")
    p.add_argument("--x0", type=float, nargs=3, default=(0.25, 0.25, 0.0), help="start pose x y theta [m, m, rad]")
    p.add_argument("--seed", type=int, default=1, help="seed of the sensor noise")
    p.add_argument("--boot-count", type=int, default=1, help="BOOT_COUNT in NXT_HEARTBEAT (a restart increments it)")
    p.add_argument("--cmd-timeout", type=float, default=0.5, help="stop the motors when MOTOR_CMD is older than this [s]")
    p.add_argument("--truth", default=None, help="MAVLink URL for the true pose (GPS emulator)")
    p.add_argument("--truth-log", default=None, help="write t_wall, x, y, theta here (.npy)")
    p.add_argument("--camera", action="store_true", help="answer GLOBAL_POSE_REQUEST")
    p.add_argument("--bad-every", type=int, default=0, help="inject bad frames every N sensor cycles (0: never)")
    p.add_argument("--silence", type=float, nargs=2, default=None, metavar=("START", "DUR"), help="stop all traffic for DUR s from START s (None: never)")
    a = p.parse_args(argv)

    db = load_dbc()
    bus = open_can(a.can)
    stop = Stop()
    rid = a.robot_id
    par, mot = DIFFERENTIAL_NXT, NXT_MOTOR
    Ts = 1.0 / a.rate
    gyro_cfg, comp_cfg, acc_cfg = S.GyroConfig(), S.CompassConfig(), S.AccelConfig()
    noise = NoiseStream(a.seed, 6)
    truth_conn = None
    if a.truth:
        from pymavlink import mavutil
        truth_conn = mavutil.mavlink_connection(a.truth, source_system=250)

    pose = np.array(a.x0, float)
    w_wheels = np.zeros(2)          # motor shaft speeds [rad/s]
    angles = np.zeros(2)
    pwm = np.zeros(2)
    t_cmd = -1e9
    n_cmd = n_req = 0
    pending = []                    # camera replies: (t_due, frames)
    log = []
    h = Ts / a.substeps
    pace = Pacer(h)
    t_wall0 = time.time()
    t = 0.0
    k = 0
    sub = 0
    hb_seq = 0
    sent = 0
    try:
        while not stop.flag and (a.duration <= 0 or t < a.duration):
            # commands and requests addressed to this brick
            while (m := bus.recv(0.0)) is not None:
                if m.arbitration_id == 0x80 + rid and len(m.data) == 6:
                    d = db.get_message_by_name("MOTOR_CMD").decode(m.data, decode_choices=False)
                    on = d["MODE"] == 1
                    pwm[:] = (d["PWM_L"], d["PWM_R"]) if on else (0.0, 0.0)
                    t_cmd = t
                    n_cmd += 1
                elif a.camera and m.arbitration_id == 0xC0 + rid and len(m.data) == 4:
                    seq = db.get_message_by_name("GLOBAL_POSE_REQUEST").decode(m.data)["REQ_SEQ"]
                    n = noise.normal(10_000_000 + n_req)
                    n_req += 1
                    th = math.atan2(math.sin(pose[2] + 0.005 * n[2]), math.cos(pose[2] + 0.005 * n[2]))
                    pending.append((t + 0.05, [
                        frame(db, "GLOBAL_POSE_REPLY", rid, {"X": pose[0] + 0.01 * n[0],
                                                             "Y": pose[1] + 0.01 * n[1],
                                                             "THETA": th, "REPLY_SEQ": seq}),
                        frame(db, "GLOBAL_POSE_REPLY_META", rid, {
                            "REPLY_SEQ": seq, "N_SAT": 0, "T_CAM": 0.05, "SIGMA_XY": 0.01,
                            "SIGMA_THETA": 0.005})]))
            if t - t_cmd > a.cmd_timeout:
                pwm[:] = 0.0
            # physics over one sub-step: motor (3.54), wheels (3.13), arc step (3.10)
            w_prev = w_wheels.copy()
            w_wheels = np.asarray(M.motor_velocity_step(w_wheels, pwm, h, mot), float)
            v_m, w_m = D.wheels_to_body(*(0.5 * (w_prev + w_wheels) * par.wheel_radius),
                                        par.wheel_track)
            pose = np.asarray(D.arc_step(pose, v_m, w_m, h), float)
            v, w = D.wheels_to_body(*(w_wheels * par.wheel_radius), par.wheel_track)
            angles += 0.5 * (w_prev + w_wheels) * h
            acc = (w_wheels - w_prev) * par.wheel_radius / h
            t = pace.wait()
            sub += 1
            log.append((time.time(), pose[0], pose[1], pose[2]))
            if sub % a.substeps:
                continue
            k += 1
            if truth_conn is not None:
                truth_conn.mav.local_position_ned_send(int(t * 1000) & 0xFFFFFFFF, pose[1], pose[0],
                                                       0.0, v * math.sin(pose[2]),
                                                       v * math.cos(pose[2]), 0.0)
            silent = a.silence is not None and a.silence[0] <= t < a.silence[0] + a.silence[1]
            if silent:
                continue
            n = noise.normal(k)
            ms = int(round(t * 1000)) % 65536
            cl = S.encoder_counts(angles[0])
            cr = S.encoder_counts(angles[1])
            frames = [
                frame(db, "ENCODERS", rid, {"ENC_L": cl, "ENC_R": cr, "T_MS": ms}),
                frame(db, "GYRO", rid, {"RATE": S.gyro_measure(w, gyro_cfg.bias, n[0], gyro_cfg),
                                        "T_MS": ms}),
                frame(db, "COMPASS", rid, {"HEADING": S.compass_reading(pose[2], n[1], comp_cfg),
                                           "T_MS": ms}),
                frame(db, "ACCEL_1", rid, {"AX": S.accel_measure(acc[0], S.accel_bias(acc_cfg, 0),
                                                                 n[2], acc_cfg),
                                           "AY": 0.0, "AZ": G, "T_MS": ms}),
                frame(db, "ACCEL_2", rid, {"AX": S.accel_measure(acc[1], S.accel_bias(acc_cfg, 1),
                                                                 n[3], acc_cfg),
                                           "AY": 0.0, "AZ": G, "T_MS": ms}),
            ]
            if k % int(round(a.rate)) == 0:
                frames.append(frame(db, "NXT_HEARTBEAT", rid, {
                    "UPTIME_MS": int(t * 1000), "BOOT_COUNT": a.boot_count % 256, "STATE": 1,
                    "SEQ": hb_seq % 256, "ERRORS": 0}))
                hb_seq += 1
            if a.bad_every and k % a.bad_every == 0:
                frames += [can.Message(arbitration_id=0x120 + rid, is_extended_id=False,
                                       data=b"\x01\x02\x03"),
                           can.Message(arbitration_id=0x3A0 + rid, is_extended_id=False,
                                       data=b"\x00" * 8),
                           can.Message(arbitration_id=0x130 + rid, is_extended_id=False,
                                       data=bytes([0xFF, 0xFF]) + (ms + 1).to_bytes(2, "little")),
                           frames[1],                                   # duplicated stamp
                           frame(db, "GYRO", rid, {"RATE": 0.0, "T_MS": (ms - 100) % 65536})]
            while pending and pending[0][0] <= t:
                frames += pending.pop(0)[1]
            for f in frames:
                try:
                    bus.send(f)
                    sent += 1
                except can.CanError as exc:
                    print(f"nxt: send failed: {exc}", file=sys.stderr)
    finally:
        bus.shutdown()
        if truth_conn is not None:
            truth_conn.close()
        if a.truth_log:
            np.save(a.truth_log, np.asarray(log))
        write_summary(a.summary, {"device": "nxt", "robot_id": rid, "cycles": k, "frames_sent": sent,
                                  "commands": n_cmd, "requests": n_req, "missed_ticks": pace.missed,
                                  "t_wall0": t_wall0, "final_pose": pose.tolist()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
