"""NXT brick emulator: differential or Ackermann physics, sensors on CAN at 20 Hz, PWM from CAN.

Physics and sensor errors come from ``evloc_drake`` (the same code the simulation uses): for the
differential robot the motor (3.54), wheel kinematics (3.13) and the arc step (3.10) of
``evloc_drake.models``; for the Ackermann robot (``--kind ackermann``) the simulation's own
``AckermannPlant`` stepped once per period; for a robot of a group (``--kind group``) the model
``GroupPlant`` steps ((3.57) and (3.24) of ``models.group.group_step``, once per period, with its walls
``--walls``); encoders, gyro, compass and accelerometers from ``models.sensors``. Frames follow ``hil/nxt.dbc`` with ids base + robot id: ENCODERS (differential) or
ENCODERS_ACK (Ackermann: rear count, steering-motor count, 0 = straight), GYRO, COMPASS, ACCEL_1 /
ACCEL_2 (left / right wheel, or front / rear axle with AY), NXT_HEARTBEAT. MOTOR_CMD drives the motors
(Ackermann: PWM_L the rear motor, PWM_AUX the steering); one older than ``--cmd-timeout`` stops them,
as the brick's firmware would.

Start pose and restarts: NXT_BOOT_POSE carries the brick's pose at boot and then every second while no
MOTOR_CMD drives it, so the bridge starts its estimate there. With ``--state FILE`` the brick saves its
pose and boot count every second and at exit, and a restart resumes from the saved pose (``--x0`` is
then ignored) with the boot count incremented, as a real robot stays where it stopped.

Optional: ``--truth URL`` sends the true pose as MAVLink LOCAL_POSITION_NED and ATTITUDE (sysid 250)
to the GPS emulator, which needs the robot's position and takes its heading from ATTITUDE, or to the arena of ``evloc hil demo`` with
several robots (:mod:`evloc_drake.bridge.coop_world`); ``--camera`` answers GLOBAL_POSE_REQUEST like the
overhead camera server (true pose + noise, T_CAM = 50 ms); ``--truth-log`` writes the true pose.
Fault injection for tests: ``--bad-every N`` sends a wrong-DLC, an unknown-id, an out-of-range,
a duplicated and an out-of-order (late) frame every N cycles; ``--silence START DUR`` cuts the link both
ways for DUR s from START: no frame goes out, every frame coming in (MOTOR_CMD, camera requests) is lost, so
the firmware's ``--cmd-timeout`` stops the motors, as with an unplugged cable (a camera reply falling due in
the cut is lost too).
Lock-step (``--go FILE``, used by ``evloc hil demo`` with several robots): the brick waits for the shared
start time t_go written to FILE, then at t_go + (k - GO_LEAD) Ts takes the MOTOR_CMD it holds, steps to
sample k and sends it, so the bridges' command of cycle k - 1 (sent at t_go + (k - 1) Ts, computed from
sample k - 1) drives the step from k - 1 to k, as ``GroupPlant`` applies the behaviour's PWM of step k - 1;
a step whose command is not of its cycle (T_MS) is counted in the summary (``late_commands``).
"ready" on stderr means the bus is open and the first frames go out (with ``--go``: at the start).

    python -m evloc_drake.hil.devices.nxt --can remote:ws://127.0.0.1:54701/ --duration 60
"""
from __future__ import annotations

import json
import math
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

import can  # noqa: E402
import numpy as np  # noqa: E402

from evloc_drake.bridge.can import load_dbc  # noqa: E402
from evloc_drake.models import differential as D  # noqa: E402
from evloc_drake.models import group as gm  # noqa: E402
from evloc_drake.models import motor as M  # noqa: E402
from evloc_drake.models import sensors as S  # noqa: E402
from evloc_drake.models.noise import NoiseStream  # noqa: E402
from evloc_drake.models.params import ACKERMANN_NXT, DIFFERENTIAL_NXT, NXT_MOTOR  # noqa: E402
from ._common import Pacer, Stop, base_parser, frame, open_can, write_summary  # noqa: E402

G = 9.80665


class Differential:
    """The differential brick: motor (3.54), wheels (3.13), arc step (3.10), stepped every ``h``."""

    kind = "differential"

    def __init__(self, pose):
        self.par, self.mot = DIFFERENTIAL_NXT, NXT_MOTOR
        self.pose = np.array(pose, float)
        self.w_wheels = np.zeros(2)          # motor shaft speeds [rad/s]
        self.angles = np.zeros(2)
        self.acc = np.zeros(2)
        self.v = self.w = 0.0

    def step(self, pwm_l, pwm_r, _aux, h):
        par = self.par
        w_prev = self.w_wheels.copy()
        self.w_wheels = np.asarray(M.motor_velocity_step(self.w_wheels, np.array((pwm_l, pwm_r)), h,
                                                         self.mot), float)
        v_m, w_m = D.wheels_to_body(*(0.5 * (w_prev + self.w_wheels) * par.wheel_radius), par.wheel_track)
        self.pose = np.asarray(D.arc_step(self.pose, v_m, w_m, h), float)
        self.v, self.w = D.wheels_to_body(*(self.w_wheels * par.wheel_radius), par.wheel_track)
        self.angles += 0.5 * (w_prev + self.w_wheels) * h
        self.acc = (self.w_wheels - w_prev) * par.wheel_radius / h

    def frames(self, db, rid, ms, n, cfg):
        gyro_cfg, comp_cfg, acc_cfg = cfg
        return [
            frame(db, "ENCODERS", rid, {"ENC_L": S.encoder_counts(self.angles[0]),
                                        "ENC_R": S.encoder_counts(self.angles[1]), "T_MS": ms}),
            frame(db, "GYRO", rid, {"RATE": S.gyro_measure(self.w, gyro_cfg.bias, n[0], gyro_cfg), "T_MS": ms}),
            frame(db, "COMPASS", rid, {"HEADING": S.compass_reading(self.pose[2], n[1], comp_cfg), "T_MS": ms}),
            frame(db, "ACCEL_1", rid, {"AX": S.accel_measure(self.acc[0], S.accel_bias(acc_cfg, 0), n[2], acc_cfg),
                                       "AY": 0.0, "AZ": G, "T_MS": ms}),
            frame(db, "ACCEL_2", rid, {"AX": S.accel_measure(self.acc[1], S.accel_bias(acc_cfg, 1), n[3], acc_cfg),
                                       "AY": 0.0, "AZ": G, "T_MS": ms}),
        ]


class GroupRobot(Differential):
    """A robot of the simulation's group, as ``GroupPlant`` (:mod:`evloc_drake.systems.group`) moves it:
    the motor's acceleration form (3.57) and the five-state step (3.24) of
    :func:`evloc_drake.models.group.group_step`, one step per sensor period, and the walls of
    ``clamp_to_arena`` (``walls`` = (arena side, body radius), or None). Over a step the wheels turn by
    the period times the wheel speeds (3.13) the step held, so the encoders move as the pose does."""

    kind = "group"

    def __init__(self, pose, walls=None):
        super().__init__(pose)
        self.X = np.zeros((1, 5))
        self.X[0, :3] = pose
        self.A_w = np.zeros((1, 2))           # wheel angular accelerations at k-1 (3.57)
        self.V_prev = np.zeros((1, 2))        # PWM of k-1
        self.walls = walls
        self.contacts = 0

    def step(self, pwm_l, pwm_r, _aux, h):
        V = np.array([[pwm_l, pwm_r]], float)
        held = gm.wheel_speeds(self.X, self.par)[0]
        X, self.A_w, _ = gm.group_step(self.X, self.A_w, V, self.V_prev, h, self.par, self.mot)
        if self.walls is not None:
            X, hit = gm.clamp_to_arena(X, *self.walls)
            self.contacts += int(hit[0])
        self.X, self.V_prev = X, V
        self.angles = self.angles + h * held
        self.acc = self.A_w[0] * self.par.wheel_radius
        self.pose = self.X[0, :3].copy()
        self.v, self.w = float(self.X[0, 3]), float(self.X[0, 4])


class Ackermann:
    """The Ackermann brick: the simulation's ``AckermannPlant`` (rear drive motor, steering motor, bicycle
    model with slip), one update per sensor period ``h``, the wheels straight at boot."""

    kind = "ackermann"

    def __init__(self, pose, h):
        from evloc_drake.systems.plants import AckermannPlant
        self.par = ACKERMANN_NXT
        self.plant = AckermannPlant(self.par, Ts=h, initial_pose=tuple(pose))
        self.ctx = self.plant.CreateDefaultContext()
        self._pwm = self.plant.GetInputPort("pwm")
        self._out = {n: self.plant.GetOutputPort(n) for n in ("state", "wheel_angles", "wheel_accel")}
        self._read()

    def _read(self):
        st = self._out["state"].Eval(self.ctx)
        self.pose = np.array(st[:3], float)
        self.v, self.w = float(st[3]), float(st[5])
        self.angles = np.array(self._out["wheel_angles"].Eval(self.ctx), float)     # rear, steering motor
        self.acc = np.array(self._out["wheel_accel"].Eval(self.ctx), float)         # a_fx, a_fy, a_rx, a_ry

    def step(self, pwm_l, _pwm_r, pwm_aux, _h):
        self._pwm.FixValue(self.ctx, [pwm_l, pwm_aux])
        self.ctx.SetDiscreteState(self.plant.EvalUniquePeriodicDiscreteUpdate(self.ctx))
        self._read()

    def frames(self, db, rid, ms, n, cfg):
        gyro_cfg, comp_cfg, acc_cfg = cfg
        a = [S.accel_measure(self.acc[i], S.accel_bias(acc_cfg, i), n[2 + i], acc_cfg) for i in range(4)]
        return [
            frame(db, "ENCODERS_ACK", rid, {"ENC_REAR": S.encoder_counts(self.angles[0]),
                                            "ENC_FRONT": S.encoder_counts(self.angles[1]), "T_MS": ms}),
            frame(db, "GYRO", rid, {"RATE": S.gyro_measure(self.w, gyro_cfg.bias, n[0], gyro_cfg), "T_MS": ms}),
            frame(db, "COMPASS", rid, {"HEADING": S.compass_reading(self.pose[2], n[1], comp_cfg), "T_MS": ms}),
            frame(db, "ACCEL_1", rid, {"AX": a[0], "AY": a[1], "AZ": G, "T_MS": ms}),      # front axle
            frame(db, "ACCEL_2", rid, {"AX": a[2], "AY": a[3], "AZ": G, "T_MS": ms}),      # rear axle
        ]


def load_state(path):
    """``(pose, boot_count)`` saved by a previous run in ``path``, or None."""
    if not path or not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            d = json.load(f)
        pose = [float(v) for v in d["pose"]]
        if len(pose) != 3 or not all(math.isfinite(v) for v in pose):
            return None
        return pose, int(d.get("boot_count", 1))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def save_state(path, pose, boot_count):
    """Write the pose and boot count atomically (a kill between two saves loses at most a second)."""
    if not path:
        return
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump({"pose": [float(v) for v in pose], "boot_count": int(boot_count)}, f)
    os.replace(tmp, path)


def sensor_configs(a):
    """The gyro, compass and accelerometer configs of ``--gyro``, ``--compass``, ``--accel``."""
    import dataclasses
    gyro, comp, acc = S.GyroConfig(), S.CompassConfig(), S.AccelConfig()
    if a.gyro is not None:
        gyro = dataclasses.replace(gyro, sigma=a.gyro[0], bias=a.gyro[1])
    if a.compass is not None:
        comp = dataclasses.replace(comp, sigma_deg=a.compass[0], distortion_deg=(a.compass[1], a.compass[2]))
    if a.accel is not None:
        acc = dataclasses.replace(acc, sigma=a.accel[0], bias=(a.accel[1],) * 4)
    return gyro, comp, acc


def wrap(th):
    return math.atan2(math.sin(th), math.cos(th))


def main(argv=None) -> int:
    p = base_parser(__doc__, prog="python -m evloc_drake.hil.devices.nxt")
    p.add_argument("--can", required=True, help="INTERFACE:CHANNEL, e.g. remote:ws://127.0.0.1:54701/")
    p.add_argument("--kind", choices=("differential", "ackermann", "group"), default="differential",
                   help="the robot: differential drive, Ackermann (rear drive + steering motor), or group: "
                        "the differential robot as the simulation's GroupPlant steps it ((3.57), (3.24), one "
                        "step per period; the robots of evloc hil demo with a coop diagram)")
    p.add_argument("--walls", type=float, nargs=2, default=None, metavar=("ARENA", "RADIUS"),
                   help="--kind group: keep the centre in [RADIUS, ARENA - RADIUS]^2, as GroupPlant's walls "
                        "[m] (None: no walls)")
    p.add_argument("--go", default=None,
                   help="lock-step with the bridges of evloc hil demo (several robots): wait for the shared "
                        "start time (wall clock) written to this file, then at t_go + (k - GO_LEAD) / rate "
                        "take the command of the bridges' cycle k-1, step to sample k and send it; a command "
                        "not yet there is counted as late (None: free-running from the start)")
    p.add_argument("--go-lead", type=float, default=2.0 / 3.0,
                   help="with --go: how many periods before the bridges' cycle k the brick sends sample k")
    p.add_argument("--go-wait", type=float, default=2.0,
                   help="with --go: the longest wait [periods] for a command not in at the step's tick "
                        "(a late tick is run at once, never skipped)")
    p.add_argument("--robot-id", type=int, default=0, help="CAN id offset of this brick (base id + k)")
    p.add_argument("--rate", type=float, default=20.0, help="sensor rate [Hz]")
    p.add_argument("--substeps", type=int, default=5,
                   help="differential physics steps per sensor period (commands apply at the next one); "
                        "the Ackermann plant steps once per period with its own sub-steps")
    p.add_argument("--x0", type=float, nargs=3, default=(0.25, 0.25, 0.0), help="start pose x y theta [m, m, rad]")
    p.add_argument("--state", default=None,
                   help="save the pose and boot count here every second and at exit; a restart resumes "
                        "from it (None: always start at --x0)")
    p.add_argument("--seed", type=int, default=1, help="seed of the sensor noise")
    p.add_argument("--gyro", type=float, nargs=2, default=None, metavar=("SIGMA", "BIAS"),
                   help="gyro white noise [rad/s] and bias [rad/s] (None: models.sensors.GyroConfig's)")
    p.add_argument("--compass", type=float, nargs=3, default=None, metavar=("SIGMA", "DIST1", "DIST2"),
                   help="compass noise and the two distortion harmonics [deg] (None: CompassConfig's)")
    p.add_argument("--accel", type=float, nargs=2, default=None, metavar=("SIGMA", "BIAS"),
                   help="accelerometer noise and bias, every axis [m/s^2] (None: AccelConfig's)")
    p.add_argument("--boot-count", type=int, default=1,
                   help="BOOT_COUNT in NXT_HEARTBEAT (a restart increments it; with --state the saved one + 1)")
    p.add_argument("--cmd-timeout", type=float, default=0.5, help="stop the motors when MOTOR_CMD is older than this [s]")
    p.add_argument("--truth", default=None, help="MAVLink URL for the true pose (GPS emulator)")
    p.add_argument("--truth-log", default=None, help="write t_wall, x, y, theta here (.npy)")
    p.add_argument("--truth-udp", type=int, default=None, metavar="PORT",
                   help="send each sample's exact true state (float64, evloc_drake.bridge.coop_link.TRUTH) "
                        "to 127.0.0.1:PORT: the arena of several robots (None: not sent)")
    p.add_argument("--camera", action="store_true", help="answer GLOBAL_POSE_REQUEST")
    p.add_argument("--bad-every", type=int, default=0, help="inject bad frames every N sensor cycles (0: never)")
    p.add_argument("--silence", type=float, nargs=2, default=None, metavar=("START", "DUR"), help="cut the link both ways for DUR s from START s: nothing sent, "
                   "nothing heard, so --cmd-timeout stops the motors (None: never)")
    a = p.parse_args(argv)

    db = load_dbc()
    bus = open_can(a.can)
    stop = Stop()
    rid = a.robot_id
    Ts = 1.0 / a.rate
    substeps = a.substeps if a.kind == "differential" else 1
    if a.walls is not None and a.kind != "group":
        print("nxt: --walls is for --kind group", file=sys.stderr)
        return 2
    h = Ts / substeps
    boot_count = a.boot_count
    x0 = list(a.x0)
    saved = load_state(a.state)
    if saved is not None:
        x0, boot_count = saved[0], max(a.boot_count, saved[1] + 1)
    if a.kind == "group":
        body = GroupRobot(x0, tuple(a.walls) if a.walls is not None else None)
    else:
        body = Differential(x0) if a.kind == "differential" else Ackermann(x0, h)
    cfg = sensor_configs(a)
    noise = NoiseStream(a.seed, 8 if a.kind == "ackermann" else 6)
    noise.normal(0)                  # builds the stream's first block before the first sample
    truth_sock = None
    if a.truth_udp is not None:
        import socket
        truth_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    truth_conn = None
    if a.truth:
        from pymavlink import mavutil
        truth_conn = mavutil.mavlink_connection(a.truth, source_system=250)

    pwm = np.zeros(3)                # PWM_L, PWM_R, PWM_AUX
    t_cmd = -1e9
    n_cmd = n_req = 0
    pending = []                    # camera replies: (t_due, frames)
    log = []
    t_wall0 = time.time()
    lockstep = a.go is not None
    pace = Pacer(h)

    def in_silence(t_now: float) -> bool:
        return a.silence is not None and a.silence[0] <= t_now < a.silence[0] + a.silence[1]
    t = 0.0
    k = 0
    sub = 0
    hb_seq = 0
    sent = 0
    boot_frames = 0
    cmd_ms = None                    # T_MS of the command held (lock-step: the bridges' cycle it is of)
    late_steps = []                  # lock-step: steps that did not have their cycle's command
    first_cmd_step = last_cmd_step = None
    print(f"nxt: ready ({a.kind}, robot {rid}, pose {x0[0]:.3f} {x0[1]:.3f} {x0[2]:.3f}, boot {boot_count}"
          f"{', resumed from ' + a.state if saved is not None else ''})", file=sys.stderr, flush=True)
    if lockstep:
        from evloc_drake.bridge.coop_world import wait_go
        t_go = wait_go(a.go, stop) - a.go_lead * Ts           # the wall time of sample 0
        t_wall0 = t_go
        pace = Pacer(h, start=time.monotonic() + (t_go - time.time()), skip=False)
        k = -1                                                # sample 0 is sent before the first step
    first = lockstep
    try:
        while not stop.flag and (a.duration <= 0 or t < a.duration):
            if lockstep:
                pace.wait(first)
            # commands and requests addressed to this brick; lock-step: the step from sample sub waits up to
            # GO_WAIT periods for the command of cycle sub, if it is not in yet
            cut = in_silence(t)
            expected_ms = int(round(sub * h * 1000)) % 65536
            wait_until = time.monotonic() + a.go_wait * h if lockstep and not first else 0.0
            while True:
                m = bus.recv(0.0)
                if m is None:
                    left = wait_until - time.monotonic()
                    if left <= 0 or cmd_ms == expected_ms or cut:
                        break
                    m = bus.recv(left)
                    if m is None:
                        break
                if cut:
                    continue                  # the link is cut: the brick hears nothing
                if m.arbitration_id == 0x80 + rid and len(m.data) == 6:
                    d = db.get_message_by_name("MOTOR_CMD").decode(m.data, decode_choices=False)
                    on = d["MODE"] == 1
                    pwm[:] = (d["PWM_L"], d["PWM_R"], d["PWM_AUX"]) if on else (0.0, 0.0, 0.0)
                    t_cmd = t
                    cmd_ms = d["T_MS"]
                    n_cmd += 1
                    last_cmd_step = sub
                    first_cmd_step = sub if first_cmd_step is None else first_cmd_step
                elif a.camera and m.arbitration_id == 0xC0 + rid and len(m.data) == 4:
                    seq = db.get_message_by_name("GLOBAL_POSE_REQUEST").decode(m.data)["REQ_SEQ"]
                    n = noise.normal(10_000_000 + n_req)
                    n_req += 1
                    pose = body.pose
                    th = wrap(pose[2] + 0.005 * n[2])
                    pending.append((t + 0.05, [
                        frame(db, "GLOBAL_POSE_REPLY", rid, {"X": pose[0] + 0.01 * n[0],
                                                             "Y": pose[1] + 0.01 * n[1],
                                                             "THETA": th, "REPLY_SEQ": seq}),
                        frame(db, "GLOBAL_POSE_REPLY_META", rid, {
                            "REPLY_SEQ": seq, "N_SAT": 0, "T_CAM": 0.05, "SIGMA_XY": 0.01,
                            "SIGMA_THETA": 0.005})]))
            idle = t - t_cmd > a.cmd_timeout
            if idle:
                pwm[:] = 0.0
            if lockstep and not first and cmd_ms != expected_ms:
                late_steps.append(sub)   # the step from sample sub to sub + 1 should apply cycle sub's
            if not first:
                body.step(pwm[0], pwm[1], pwm[2], h)
                sub += 1
                if not lockstep:
                    pace.wait()
                while sub < pace.k:      # ticks the pacer skipped (a loaded machine): the robot moved on
                    body.step(pwm[0], pwm[1], pwm[2], h)
                    sub += 1
            first = False
            # the physics clock: the frames' T_MS and the truth log are the instant a sample is of, so the
            # bridge's speeds (count difference over stamp difference) do not see the pacing jitter
            t = sub * h
            pose = body.pose
            log.append((t_wall0 + t, pose[0], pose[1], pose[2]))
            if sub // substeps == k:
                continue
            k = sub // substeps
            if truth_sock is not None:
                from evloc_drake.bridge.coop_link import HOST, pack_truth
                try:
                    truth_sock.sendto(pack_truth(rid, k, t, (*pose, body.v, body.w)), (HOST, a.truth_udp))
                except OSError:
                    pass                      # the arena is not there (yet, or any more)
            if truth_conn is not None:
                truth_conn.mav.local_position_ned_send(int(t * 1000) & 0xFFFFFFFF, pose[1], pose[0],
                                                       0.0, body.v * math.sin(pose[2]),
                                                       body.v * math.cos(pose[2]), 0.0)
                # the heading (NED yaw = pi/2 - theta) and yaw rate, for the arena of several robots
                truth_conn.mav.attitude_send(int(t * 1000) & 0xFFFFFFFF, 0.0, 0.0, wrap(math.pi / 2 - pose[2]),
                                             0.0, 0.0, -body.w)
            if in_silence(t):
                while pending and pending[0][0] <= t:
                    pending.pop(0)            # a camera reply due while the link is cut is lost
                continue
            n = noise.normal(k)
            ms = int(round(t * 1000)) % 65536
            frames = body.frames(db, rid, ms, n, cfg)
            second = k % int(round(a.rate)) == 0
            if second:
                frames.append(frame(db, "NXT_HEARTBEAT", rid, {
                    "UPTIME_MS": int(t * 1000), "BOOT_COUNT": boot_count % 256, "STATE": 1,
                    "SEQ": hb_seq % 256, "ERRORS": 0}))
                hb_seq += 1
                save_state(a.state, pose, boot_count)
            if k == 1 or (second and idle):
                frames.append(frame(db, "NXT_BOOT_POSE", rid, {"X": pose[0], "Y": pose[1], "THETA": wrap(pose[2]),
                                                               "BOOT_COUNT": boot_count % 256}))
                boot_frames += 1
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
        if truth_sock is not None:
            truth_sock.close()
        save_state(a.state, body.pose, boot_count)
        if a.truth_log:
            np.save(a.truth_log, np.asarray(log))
        write_summary(a.summary, {"device": "nxt", "kind": a.kind, "robot_id": rid, "cycles": k,
                                  "frames_sent": sent, "commands": n_cmd, "requests": n_req,
                                  "missed_ticks": pace.missed, "t_wall0": t_wall0, "boot_count": boot_count,
                                  "boot_frames": boot_frames, "start_pose": [float(v) for v in x0],
                                  "resumed": saved is not None, "final_pose": body.pose.tolist(),
                                  # lock-step: the steps from the first command held to the last one
                                  # that had an older command (the bridges' cycles, not the tail after)
                                  **({"first_command_step": first_cmd_step,
                                      "late_commands": sum(1 for j in late_steps if first_cmd_step is not None
                                                           and j <= last_cmd_step)} if lockstep else {}),
                                  **({"wall_contacts": body.contacts} if a.kind == "group" else {})})
    return 0


if __name__ == "__main__":
    sys.exit(main())
