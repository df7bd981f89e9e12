"""NXT adapters: decoded CAN frames (:mod:`evloc_drake.bridge.can`) <-> the core's ports
(``z_v``, ``u``, ``z_enc``, ``global_reply``), with the plausibility gates of the NXT's inputs.

* :class:`NxtDifferentialSensors` rebuilds the differential robot's sensor suite. Every value
  carries its age: one older than one period (``max_age``) is missing, and a missing value goes out
  as NaN, which makes ``LocalizationFilter`` predict only (it counts ``rejected_z_v`` /
  ``rejected_u``); the last speed is never fused again, and the kernel's velocity states decay toward
  rest while their covariance grows (:mod:`evloc_drake.estimation.missing_velocity`). Encoder count differences above the
  robot's physical limit (:func:`max_encoder_step`) are jumps: refused, counted, re-referenced.
* :class:`CanGlobalPoseLink` is the event-based global pose over CAN: a reply is fused only when it
  answers the outstanding request (same REPLY_SEQ), its sigmas are above a floor (sigma = 0 would
  be R = 0), and the DBC's "no heading" SIGMA_THETA goes out as R_tt = ``NO_HEADING_VAR``, which the
  global fusion fuses on its position only (:mod:`evloc_drake.estimation.global_fusion`).
* :func:`add_nxt_can_sources` adds one robot's subscribers and adapters.
"""
from __future__ import annotations

import math

import can
import numpy as np
from evloc_drake.bridge._layout import namedview
from pydrake.systems.framework import LeafSystem

from evloc_drake.bridge.can import (STAMP_MODULO, SUB_STATUS, CanInterface, CanSubscriber,
                                    SubStatus, check_robot_id, stamp_diff)
from evloc_drake.bridge.clock import timed
from evloc_drake.models.sensors import NO_HEADING_VAR
from evloc_drake.models import differential as _diff
from evloc_drake.models import sensors as _sensors
from evloc_drake.models.params import NXT_MOTOR, TS, DifferentialParams, MotorParams
from evloc_drake.systems.link import REPLY_FIELDS

#: The core's ``global_reply`` layout (``evloc_drake.systems.link.REPLY_FIELDS``).
GLOBAL_REPLY = REPLY_FIELDS
GlobalReply = namedview("GlobalReply", REPLY_FIELDS)

ENCODER_SPEED_MARGIN = 1.5
"""Allowed wheel rate over the motor's full-PWM rate K * 100 % (12.8 rad/s, 0.36 m/s at r = 28 mm):
Table A.1's wheels reach K = 0.134, 5 % above the mean model, and wheels slip; 1.5 leaves room for
both and still refuses a single corrupted count (the NXT does 37 counts per 50 ms at full speed)."""
SIGMA_XY_FLOOR = 0.001
"""Smallest credible SIGMA_XY [m] (one DBC step): a reply below it would be fused as R = 0."""
SIGMA_THETA_FLOOR = 0.0001
"""Smallest credible SIGMA_THETA [rad] (one DBC step)."""

#: NxtDifferentialSensors ``status`` layout.
NXT_SENSOR_STATUS = ("encoder_jumps", "encoder_gaps", "stale_encoders", "stale_gyro",
                     "stale_compass", "stale_accel", "encoders_age", "gyro_age")
NxtSensorStatus = namedview("NxtSensorStatus", NXT_SENSOR_STATUS)
_SensorState = namedview("NxtSensorState", (
    "v_enc", "w_enc", "w_gyr", "w_comp", "a", "alpha", "v_L", "v_R",      # z_v(4), u(2), z_enc(2)
    "wheel_L", "wheel_R",                       # held wheel speeds for the controller
    "enc_L_ref", "enc_R_ref", "enc_stamp", "enc_count", "enc_restarts", "enc_resyncs", "t_speed",
    "heading_ref", "cmp_stamp", "cmp_count", "cmp_restarts", "cmp_resyncs", "t_comp",
    *NXT_SENSOR_STATUS[:6], "enc_was_fresh", "gyr_was_fresh", "cmp_was_fresh", "acc_was_fresh",
    "encoders_age", "gyro_age"))

#: CanGlobalPoseLink ``status`` layout.
GLOBAL_LINK_STATUS = ("requests", "replies", "unrequested", "bad_sigma", "no_heading")
GlobalLinkStatus = namedview("GlobalLinkStatus", GLOBAL_LINK_STATUS)
_LinkState = namedview("CanGlobalLinkState", (
    "req_seq", "t_req", "outstanding", "req_input_prev", "pose_count", "meta_count",
    "x_ev", "y_ev", "theta_ev", "vx_e", "vy_e", *GLOBAL_LINK_STATUS))


def max_encoder_step(dt: float, motor: MotorParams = NXT_MOTOR,
                     margin: float = ENCODER_SPEED_MARGIN,
                     counts_per_rev: int = _sensors.ENCODER_COUNTS_PER_REV) -> float:
    """Largest credible count difference over ``dt`` seconds: ``margin`` x the wheel rate at 100 %
    PWM of the motor model (3.54), K * 100 [rad/s], in counts."""
    return margin * motor.K * 100.0 * dt * counts_per_rev / (2.0 * math.pi)


def encoder_wheel_speeds(d_left: float, d_right: float, dt: float, radius: float,
                         max_step: float) -> tuple[float, float] | None:
    """Wheel speeds [m/s] from count differences over ``dt`` (§8.1.3), or None when a difference
    is beyond ``max_step`` counts or not finite (an implausible jump)."""
    if not (math.isfinite(d_left) and math.isfinite(d_right) and dt > 0):
        return None
    if abs(d_left) > max_step or abs(d_right) > max_step:
        return None
    return (_sensors.encoder_speed(d_left, radius, dt), _sensors.encoder_speed(d_right, radius, dt))


class PwmQuantiser:
    """Whole-percent PWM for MOTOR_CMD (the brick's motor power is an integer %, ``hil/nxt.dbc``) by
    error feedback (first-order sigma-delta): it sends ``round(V + e)`` and carries ``e`` = what was
    asked minus what was sent, ``|e| <= 0.5``. The sum of the PWM sent then stays within half a percent
    of the sum asked over any run of steps, where plain rounding leaves a bias of up to 0.5 % every step:
    1 % of the wheel speed at 0.15 m/s (33 %), 17 cm along the path in 120 s. ``n`` channels."""

    def __init__(self, n: int = 2):
        self.error = np.zeros(n)

    def __call__(self, pwm) -> np.ndarray:
        want = np.clip(np.asarray(pwm, dtype=float), -100.0, 100.0) + self.error
        sent = np.clip(np.round(want), -100.0, 100.0)
        self.error = want - sent
        return sent.astype(int)


_AGE = SUB_STATUS.index("age")


def _age(port, context) -> float:
    """Age [s] of the frame behind ``port`` (a subscriber's status); 0 when unconnected."""
    if not port.HasValue(context):
        return 0.0
    return float(port.Eval(context)[_AGE])


class _NxtSensorAdapter(LeafSystem):
    """What both NXT adapters share: the subscribers' input ports (values and ``*_status``), the
    adapter state's accessor and the fresh/stale bookkeeping (a fresh -> stale transition counted
    once per silence)."""

    _STALE_COUNTER = {"enc": "stale_encoders", "gyr": "stale_gyro", "cmp": "stale_compass",
                      "acc": "stale_accel"}

    def _declare_sensor_inputs(self, accel_size: int):
        self._enc = self.DeclareVectorInputPort("encoders", 2)
        self._gyr = self.DeclareVectorInputPort("gyro", 1)
        self._cmp = self.DeclareVectorInputPort("compass", 1)
        self._a1 = self.DeclareVectorInputPort("accel_1", accel_size)
        self._a2 = self.DeclareVectorInputPort("accel_2", accel_size)
        self._enc_st = self.DeclareVectorInputPort("encoders_status", len(SUB_STATUS))
        self._cmp_st = self.DeclareVectorInputPort("compass_status", len(SUB_STATUS))
        self._gyr_st = self.DeclareVectorInputPort("gyro_status", len(SUB_STATUS))
        self._a1_st = self.DeclareVectorInputPort("accel_1_status", len(SUB_STATUS))
        self._a2_st = self.DeclareVectorInputPort("accel_2_status", len(SUB_STATUS))

    def _x(self, context):
        return context.get_discrete_state(self._xi).get_value()

    def _fresh(self, x, name, age):
        """Whether sensor ``name`` is fresh; a fresh -> stale transition is counted once per
        silence."""
        fresh = age <= self._max_age
        was = name + "_was_fresh"
        if not fresh and getattr(x, was) > 0:
            counter = self._STALE_COUNTER[name]
            setattr(x, counter, getattr(x, counter) + 1)
        setattr(x, was, 1.0 if fresh else 0.0)
        return fresh

    def _compass_rate(self, t, x, context):
        """The compass yaw rate from two headings over the sender's stamps (NaN after a restart or a
        stamp step outside (0, 3 Ts]); missing once older than one period."""
        cst = SubStatus(self._cmp_st.Eval(context))
        if cst.count > x.cmp_count:
            heading = self._cmp.Eval(context)[0]
            if x.cmp_count == 0 or cst.restarts != x.cmp_restarts or cst.resyncs != x.cmp_resyncs:
                w_comp = math.nan
            else:
                dt = stamp_diff(cst.last_stamp, x.cmp_stamp, STAMP_MODULO) * 1e-3
                w_comp = _sensors.compass_rate(x.heading_ref, heading, dt, self._compass) \
                    if 0.0 < dt <= 3.0 * self._Ts else math.nan
            x.heading_ref, x.cmp_stamp = heading, cst.last_stamp
            x.cmp_count, x.cmp_restarts, x.cmp_resyncs = cst.count, cst.restarts, cst.resyncs
            x.w_comp = w_comp
            x.t_comp = t - cst.age if math.isfinite(w_comp) else -math.inf
        if not self._fresh(x, "cmp", t - x.t_comp):
            x.w_comp = math.nan


class NxtDifferentialSensors(_NxtSensorAdapter):
    """The differential robot's sensor suite rebuilt from CAN: the same ports as the simulated one.

    Inputs: ``encoders`` [ENC_L, ENC_R] counts, ``gyro`` [RATE], ``compass`` [HEADING deg],
    ``accel_1`` / ``accel_2`` [AX] (over the left / right wheel) and the matching ``*_status``
    ports of the subscribers (``gyro_status`` and ``accel_*_status`` optional: unconnected means
    always fresh). It updates every ``period`` (default: ``Ts``; the station uses the bus poll
    period so a fresh frame reaches the filter without waiting a whole Ts) and outputs
    ``z_v`` = [v_enc, w_enc, w_gyr, w_comp], ``u`` = [a, alpha] (3.22), ``z_enc`` = [v_L, v_R]
    (encoder preprocessing of L13201-13232: count difference over the sender's own stamps, then
    (3.13)), ``wheel_speed`` (the last plausible [v_L, v_R], held, for the wheel PIDs) and
    ``status`` (:data:`NXT_SENSOR_STATUS`: jumps, stamp gaps, fresh-to-stale transitions per
    sensor, current ages).

    A value older than ``max_age`` (default: one period ``Ts`` plus the one poll a frame may wait
    in the inbox) is NaN on ``z_v`` / ``u`` / ``z_enc``. A count difference beyond
    :func:`max_encoder_step` or over a stamp step outside (0, 3 Ts] gives no speed and re-references.
    A sender restart (or re-synchronised stamp) resets the encoder and compass references.
    """

    def __init__(self, params: DifferentialParams | None = None, Ts: float = TS,
                 gyro_bias: float = 0.0, compass: _sensors.CompassConfig | None = None,
                 period: float | None = None, max_age: float | None = None,
                 motor: MotorParams = NXT_MOTOR, speed_margin: float = ENCODER_SPEED_MARGIN,
                 offset: float = 0.0):
        super().__init__()
        self._p = params or DifferentialParams()
        self._Ts = Ts
        self._period = period or Ts
        self._max_age = float(max_age) if max_age is not None else Ts + (period or 0.0) + 1e-9
        self._gyro_bias = gyro_bias
        self._compass = compass or _sensors.CompassConfig()
        self._motor, self._margin = motor, speed_margin
        self._declare_sensor_inputs(accel_size=1)
        x0 = _SensorState(np.zeros(len(_SensorState.get_fields())))
        x0.t_speed = x0.t_comp = -math.inf
        x0.v_enc = x0.w_enc = x0.w_comp = x0.v_L = x0.v_R = math.nan
        self._xi = self.DeclareDiscreteState(x0[:])
        self.DeclarePeriodicDiscreteUpdateEvent(self._period, offset, timed("read", self._step))
        f = _SensorState.get_fields()
        for name, sl in (("z_v", slice(0, 4)), ("u", slice(4, 6)), ("z_enc", slice(6, 8)),
                         ("wheel_speed", slice(8, 10))):
            self.DeclareVectorOutputPort(name, sl.stop - sl.start,
                                         lambda c, o, sl=sl: o.SetFromVector(self._x(c)[sl]),
                                         prerequisites_of_calc={self.xd_ticket()})
        idx = [f.index(n) for n in NXT_SENSOR_STATUS]
        self.DeclareVectorOutputPort("status", len(NXT_SENSOR_STATUS),
                                     lambda c, o: o.SetFromVector(self._x(c)[idx]),
                                     prerequisites_of_calc={self.xd_ticket()})

    def _step(self, context, discrete_state):
        t = context.get_time()
        x = _SensorState(self._x(context).copy())
        st = SubStatus(self._enc_st.Eval(context))
        max_dt = 3.0 * self._Ts
        if st.count > x.enc_count:
            enc = self._enc.Eval(context)
            if x.enc_count == 0 or st.restarts != x.enc_restarts or st.resyncs != x.enc_resyncs:
                speeds = None                  # first frame, restart, re-sync: new reference
            else:
                dt = stamp_diff(st.last_stamp, x.enc_stamp, STAMP_MODULO) * 1e-3
                if not 0.0 < dt <= max_dt:
                    x.encoder_gaps += 1
                    speeds = None
                else:
                    speeds = encoder_wheel_speeds(enc[0] - x.enc_L_ref, enc[1] - x.enc_R_ref, dt,
                                                  self._p.wheel_radius,
                                                  max_encoder_step(dt, self._motor, self._margin))
                    if speeds is None:
                        x.encoder_jumps += 1
            x.enc_L_ref, x.enc_R_ref, x.enc_stamp = enc[0], enc[1], st.last_stamp
            x.enc_count, x.enc_restarts, x.enc_resyncs = st.count, st.restarts, st.resyncs
            if speeds is None:
                x.t_speed = -math.inf
            else:
                x.t_speed = t - st.age
                x.v_L, x.v_R = speeds
                x.wheel_L, x.wheel_R = speeds
                x.v_enc, x.w_enc = _diff.wheels_to_body(x.v_L, x.v_R, self._p.wheel_track)
        x.encoders_age = t - x.t_speed
        if not self._fresh(x, "enc", x.encoders_age):
            x.v_enc = x.w_enc = x.v_L = x.v_R = math.nan
        gyro_age = _age(self._gyr_st, context)
        x.gyro_age = gyro_age
        x.w_gyr = self._gyr.Eval(context)[0] - self._gyro_bias \
            if self._fresh(x, "gyr", gyro_age) else math.nan
        self._compass_rate(t, x, context)
        acc_age = max(_age(self._a1_st, context), _age(self._a2_st, context))
        if self._fresh(x, "acc", acc_age):
            x.a, x.alpha = _diff.accel_two_particle(self._a1.Eval(context)[0],
                                                    self._a2.Eval(context)[0],
                                                    self._p.gamma, self._p.lam)
        else:
            x.a = x.alpha = math.nan
        discrete_state.get_mutable_vector(self._xi).SetFromVector(x[:])


class CanGlobalPoseLink(LeafSystem):
    """Event-based global pose over CAN: the same ports as the simulated link.

    Input ``request`` (1 = want a correction): on a rising edge (and again every
    ``retry_period`` while it stays 1 and nothing came back) a GLOBAL_POSE_REQUEST with a new
    REQ_SEQ is sent. Inputs ``reply`` / ``reply_meta`` (+ their ``*_status``) come from two
    CanSubscribers of GLOBAL_POSE_REPLY and GLOBAL_POSE_REPLY_META. When both halves with the
    REPLY_SEQ of the outstanding request are in, ``global_reply`` (:data:`GLOBAL_REPLY`) gets a new
    ``seq``; ``T_ss`` is the round trip measured here, ``T_cam`` the responder's processing time.
    Input ``pose_velocity`` [x, y, theta, vx_W, vy_W] is sampled when a request goes out and fills
    ``x_ev, y_ev, vx_e, vy_e`` for the delay compensation (8.1)/(8.2).

    Refused and counted on ``status`` (:data:`GLOBAL_LINK_STATUS`): a reply nobody asked for or
    for another REQ_SEQ (``unrequested``), SIGMA_XY or SIGMA_THETA below one DBC step
    (``bad_sigma``: R = 0). SIGMA_THETA at the DBC's maximum means "no heading" (counted in
    ``no_heading``): R_tt = ``global_fusion.NO_HEADING_VAR``, which the global fusion reads as "fuse
    the position only" (neither the Kalman nor the simplified correction (8.2) moves theta by it).
    """

    def __init__(self, iface: CanInterface, *, robot_id: int = 0, retry_period: float = 1.0,
                 poll_period: float | None = None):
        super().__init__()
        self._iface = iface
        self._req = self.DeclareVectorInputPort("request", 1)
        self._pose = self.DeclareVectorInputPort("reply", 4)       # X, Y, THETA, REPLY_SEQ
        self._meta = self.DeclareVectorInputPort("reply_meta", 5)  # SEQ, N_SAT, T_CAM, SXY, STH
        self._pose_st = self.DeclareVectorInputPort("reply_status", len(SUB_STATUS))
        self._meta_st = self.DeclareVectorInputPort("reply_meta_status", len(SUB_STATUS))
        self._msg = iface.dbc.get_message_by_name("GLOBAL_POSE_REQUEST")
        self._frame_id = self._msg.frame_id + check_robot_id(robot_id, iface.dbc)
        meta = iface.dbc.get_message_by_name("GLOBAL_POSE_REPLY_META")
        self._no_heading = meta.get_signal_by_name("SIGMA_THETA").maximum
        self._retry = retry_period
        self._pv = self.DeclareVectorInputPort("pose_velocity", 5)
        self._n_r = len(GLOBAL_REPLY)
        self._xi = self.DeclareDiscreteState(self._n_r + len(_LinkState.get_fields()))
        self.DeclarePeriodicDiscreteUpdateEvent(poll_period or iface.poll_period,
                                                0.0 if poll_period else iface.poll_offset,
                                                timed("read", self._step))
        self.DeclareVectorOutputPort(
            "global_reply", self._n_r,
            lambda c, o: o.SetFromVector(self._xv(c)[:self._n_r]),
            prerequisites_of_calc={self.xd_ticket()})
        f = _LinkState.get_fields()
        idx = [self._n_r + f.index(n) for n in GLOBAL_LINK_STATUS]
        self.DeclareVectorOutputPort("status", len(GLOBAL_LINK_STATUS),
                                     lambda c, o: o.SetFromVector(self._xv(c)[idx]),
                                     prerequisites_of_calc={self.xd_ticket()})

    def _xv(self, context):
        return context.get_discrete_state(self._xi).get_value()

    def _step(self, context, discrete_state):
        t = context.get_time()
        xv = self._xv(context).copy()
        reply, x = GlobalReply(xv[:self._n_r]), _LinkState(xv[self._n_r:])
        req = self._req.Eval(context)[0] > 0.5
        rising = req and x.req_input_prev < 0.5
        if req and (rising or (x.outstanding > 0 and t - x.t_req >= self._retry - 1e-9)):
            x.req_seq = (x.req_seq + 1) % 256
            x.t_req = t
            x.outstanding = 1.0
            data = self._msg.encode({"REQ_SEQ": int(x.req_seq), "FLAGS": 0,
                                     "T_MS": int(round(t * 1000)) % STAMP_MODULO})
            self._iface.send(can.Message(arbitration_id=self._frame_id, is_extended_id=False,
                                         data=data), t)
            x.requests += 1
            if self._pv.HasValue(context):
                x.x_ev, x.y_ev, x.theta_ev, x.vx_e, x.vy_e = self._pv.Eval(context)
        x.req_input_prev = 1.0 if req else 0.0
        pc = SubStatus(self._pose_st.Eval(context)).count
        mc = SubStatus(self._meta_st.Eval(context)).count
        if pc > x.pose_count and mc > x.meta_count:
            pose, meta = self._pose.Eval(context), self._meta.Eval(context)
            if int(pose[3]) == int(meta[0]):
                x.pose_count, x.meta_count = pc, mc
                self._accept(t, context, reply, x, pose, meta)
        xv[:self._n_r], xv[self._n_r:] = reply[:], x[:]
        discrete_state.get_mutable_vector(self._xi).SetFromVector(xv)

    def _accept(self, t, context, reply, x, pose, meta):
        reason, r = check_global_reply(pose, meta, x.outstanding > 0, int(x.req_seq),
                                       self._no_heading)
        if reason is not None:
            setattr(x, reason, getattr(x, reason) + 1)
            return
        if not r["has_heading"]:
            x.no_heading += 1
        T_ss = t - x.t_req
        reply.seq += 1
        reply.x, reply.y, reply.theta = pose[0], pose[1], pose[2]
        reply.T_cam, reply.T_ss, reply.t_reply = r["T_cam"], T_ss, t
        reply.R_xx = reply.R_yy = r["R_xy"]
        reply.R_tt = r["R_tt"]
        reply.n_sat = r["n_sat"]
        reply.vx_e, reply.vy_e, reply.x_ev, reply.y_ev = x.vx_e, x.vy_e, x.x_ev, x.y_ev
        reply.valid = 1.0
        reply.t_capture = t - (r["T_cam"] + 0.5 * (T_ss - r["T_cam"]))      # as in (8.1)
        x.replies += 1
        x.outstanding = 0.0


def check_global_reply(pose, meta, outstanding: bool, req_seq: int,
                       no_heading_sigma: float = 6.5) -> tuple[str | None, dict]:
    """Decide on one GLOBAL_POSE_REPLY [X, Y, THETA, REPLY_SEQ] + META [REPLY_SEQ, N_SAT, T_CAM,
    SIGMA_XY, SIGMA_THETA] pair: ``(reason, fields)`` with reason ``unrequested`` (no request
    outstanding, or another REQ_SEQ), ``bad_sigma`` (a sigma below its floor, or a non-finite
    field) or None; fields ``R_xy``, ``R_tt`` (``NO_HEADING_VAR`` without a heading),
    ``has_heading``, ``T_cam``, ``n_sat``."""
    if not outstanding or int(pose[3]) != int(req_seq) or int(meta[0]) != int(req_seq):
        return "unrequested", {}
    n_sat, T_cam, sxy, sth = (float(v) for v in meta[1:5])
    if not all(math.isfinite(v) for v in (*pose[:3], n_sat, T_cam, sxy, sth)):
        return "bad_sigma", {}
    has_heading = sth < no_heading_sigma
    if sxy < SIGMA_XY_FLOOR or (has_heading and sth < SIGMA_THETA_FLOOR):
        return "bad_sigma", {}
    return None, {"R_xy": sxy * sxy, "R_tt": sth * sth if has_heading else NO_HEADING_VAR,
                  "has_heading": has_heading, "T_cam": T_cam, "n_sat": n_sat}


def add_nxt_can_sources(builder, iface: CanInterface, *, robot_id: int = 0,
                        params: DifferentialParams | None = None, Ts: float = TS,
                        gyro_bias: float = 0.0, prefix: str = "") -> dict:
    """Add the subscribers and adapters of one differential NXT; returns the ports by name.

    Keys: ``z_v``, ``u``, ``z_enc``, ``wheel_speed``, ``global_reply`` (outputs), ``request``,
    ``pose_velocity`` (inputs) and the systems ``sensors``, ``link`` and ``subs`` (by message).
    """
    robot_id = check_robot_id(robot_id, iface.dbc)
    pre = prefix or f"robot{robot_id}_"
    subs = {}
    for name, sigs in (("ENCODERS", ["ENC_L", "ENC_R"]), ("GYRO", ["RATE"]),
                       ("COMPASS", ["HEADING"]), ("ACCEL_1", ["AX"]), ("ACCEL_2", ["AX"]),
                       ("GLOBAL_POSE_REPLY", ["X", "Y", "THETA", "REPLY_SEQ"]),
                       ("GLOBAL_POSE_REPLY_META", ["REPLY_SEQ", "N_SAT", "T_CAM", "SIGMA_XY",
                                                   "SIGMA_THETA"]),
                       ("NXT_HEARTBEAT", ["UPTIME_MS", "BOOT_COUNT", "STATE", "SEQ", "ERRORS"])):
        subs[name] = builder.AddNamedSystem(pre + "can_" + name.lower(),
                                            CanSubscriber(iface, name, robot_id=robot_id,
                                                          signals=sigs))
    sens = builder.AddNamedSystem(pre + "can_sensors",
                                  NxtDifferentialSensors(params, Ts, gyro_bias=gyro_bias,
                                                         period=iface.poll_period,
                                                         offset=iface.poll_offset))
    for port, name in (("encoders", "ENCODERS"), ("gyro", "GYRO"), ("compass", "COMPASS"),
                       ("accel_1", "ACCEL_1"), ("accel_2", "ACCEL_2")):
        builder.Connect(subs[name].GetOutputPort("value"), sens.GetInputPort(port))
        builder.Connect(subs[name].GetOutputPort("status"), sens.GetInputPort(port + "_status"))
    link = builder.AddNamedSystem(pre + "can_global_link", CanGlobalPoseLink(iface, robot_id=robot_id))
    builder.Connect(subs["GLOBAL_POSE_REPLY"].GetOutputPort("value"), link.GetInputPort("reply"))
    builder.Connect(subs["GLOBAL_POSE_REPLY"].GetOutputPort("status"),
                    link.GetInputPort("reply_status"))
    builder.Connect(subs["GLOBAL_POSE_REPLY_META"].GetOutputPort("value"),
                    link.GetInputPort("reply_meta"))
    builder.Connect(subs["GLOBAL_POSE_REPLY_META"].GetOutputPort("status"),
                    link.GetInputPort("reply_meta_status"))
    return {"z_v": sens.GetOutputPort("z_v"), "u": sens.GetOutputPort("u"),
            "z_enc": sens.GetOutputPort("z_enc"), "wheel_speed": sens.GetOutputPort("wheel_speed"),
            "global_reply": link.GetOutputPort("global_reply"),
            "request": link.GetInputPort("request"),
            "pose_velocity": link.GetInputPort("pose_velocity"), "sensors": sens, "link": link,
            "subs": subs}


_VELOCITY_AND_HEADING = np.array([[0, 0, 0, 1, 0], [0, 0, 0, 0, 1], [0, 0, 1, 0, 0]], float)


def add_velocity_probe(builder, iface: CanInterface, estimator, *, robot_id: int = 0,
                       publish_offset: float = 0.001):
    """One NXT's CAN sources into ``estimator`` (no global requests), and an ESTIMATE_POSE publisher of
    [vx_W, vy_W, θ]: the smallest station whose output shows the step a sensor frame entered (the
    latency benchmark and the on-arrival tests time it). Returns the added estimator system."""
    from pydrake.systems.primitives import ConstantVectorSource, MatrixGain
    from evloc_drake.bridge.can import CanPublisher
    src = add_nxt_can_sources(builder, iface, robot_id=robot_id)
    est = builder.AddNamedSystem(f"estimator{robot_id}", estimator)
    names = {est.get_input_port(i).get_name() for i in range(est.num_input_ports())}
    builder.Connect(src["z_v"], est.GetInputPort("z_v"))
    if "u" in names:
        builder.Connect(src["u"], est.GetInputPort("u"))
    builder.Connect(src["global_reply"], est.GetInputPort("global_reply"))
    zero = builder.AddSystem(ConstantVectorSource([0.0]))
    builder.Connect(zero.get_output_port(), src["request"])
    for extra in ("control_error", "n_sat"):
        if extra in names:
            builder.Connect(zero.get_output_port(), est.GetInputPort(extra))
    sel = builder.AddSystem(MatrixGain(_VELOCITY_AND_HEADING))
    builder.Connect(est.GetOutputPort("pose_velocity"), sel.get_input_port())
    pub = builder.AddSystem(CanPublisher(iface, "ESTIMATE_POSE", robot_id=robot_id, signals=["X", "Y", "THETA"],
                                         counter_signal="SEQ", offset=publish_offset))
    builder.Connect(sel.get_output_port(), pub.GetInputPort("value"))
    return est
