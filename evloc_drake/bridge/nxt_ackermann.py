"""The Ackermann NXT over CAN: decoded frames (``hil/nxt.dbc``) -> the core's ports.

:class:`NxtAckermannSensors` rebuilds the simulated Ackermann suite's vectors
(:class:`~evloc_drake.systems.sensors.NxtSensorSuite`, ``robot="ackermann"``) from ENCODERS_ACK (rear
drive-motor and steering-motor counts), GYRO, COMPASS and ACCEL_1 / ACCEL_2 (front / rear axle centre,
AX along and AY across the body):

* rear speed vx_enc from the rear count difference over the sender's own stamps (§8.1.3), steering angle
  phi_enc = gear x steering-motor angle (ENC_FRONT is 0 with the wheels straight), w_enc = vx tan(phi)/l
  (3.39), vy_enc = 0.5 vx tan(phi) (the body centre's kinematic lateral speed, as the simulated suite);
* u from the axle accelerometers, u1 = a_fx + a_rx, u2 = a_fy + a_ry, u3 = a_fy - a_ry (L3313-3323);
* no-slip filters (KF2e4m): ``z_v`` = [vx_enc, w_enc, w_gyr, w_comp], ``u`` = [u1, u3]; slip filters
  (``slip=True``): ``z_v`` = [vx_enc, vy_enc, w_enc, w_gyr], ``u`` = [u1, u2, u3];
  ``z_enc`` = [vx_enc, phi_enc, w_front_enc] (the navigator's ``wheel_speed``, held when stale).

The input gates are the differential adapter's (:mod:`evloc_drake.bridge.nxt`): a value older than
``max_age`` is NaN (the filter predicts only), count differences beyond the motor's physical limit are
jumps (refused, counted, re-referenced), stamp steps outside (0, 3 Ts] are gaps, a sender restart
re-references. :func:`add_nxt_ackermann_sources` adds one robot's subscribers, this adapter and the
global pose link (:class:`~evloc_drake.bridge.nxt.CanGlobalPoseLink`, the IGEPv2 relay's replies).
"""
from __future__ import annotations

import math

import numpy as np

from evloc_drake.bridge._layout import namedview
from evloc_drake.bridge.can import (STAMP_MODULO, CanInterface, CanSubscriber, SubStatus,
                                    check_robot_id, stamp_diff)
from evloc_drake.bridge.clock import timed
from evloc_drake.bridge.nxt import (ENCODER_SPEED_MARGIN, NXT_SENSOR_STATUS, CanGlobalPoseLink, _age,
                                    _NxtSensorAdapter, max_encoder_step)
from evloc_drake.models import ackermann as _ack
from evloc_drake.models import sensors as _sensors
from evloc_drake.models.params import ACKERMANN_NXT, NXT_MOTOR, TS, AckermannParams, MotorParams

VY_FACTOR = 0.5
"""vy_enc = VY_FACTOR vx tan(phi): the lateral speed of the body centre (l_r / l), as the simulated suite."""

_State = namedview("NxtAckermannState", (
    "vx", "w_enc", "w_gyr", "w_comp", "vy", "u1", "u2", "u3", "phi", "w_front",   # the current values
    "hold_vx", "hold_phi", "hold_wf",            # last plausible [vx, phi, w_front] for the controller
    "rear_ref", "front_ref", "enc_stamp", "enc_count", "enc_restarts", "enc_resyncs", "t_speed",
    "heading_ref", "cmp_stamp", "cmp_count", "cmp_restarts", "cmp_resyncs", "t_comp",
    *NXT_SENSOR_STATUS[:6], "enc_was_fresh", "gyr_was_fresh", "cmp_was_fresh", "acc_was_fresh",
    "encoders_age", "gyro_age"))


class NxtAckermannSensors(_NxtSensorAdapter):
    """The Ackermann robot's sensor suite rebuilt from CAN (see the module docstring).

    Inputs: ``encoders`` [ENC_REAR, ENC_FRONT] counts, ``gyro`` [RATE], ``compass`` [HEADING deg],
    ``accel_1`` / ``accel_2`` [AX, AY] (front / rear axle) and their ``*_status``. Outputs ``z_v``,
    ``u``, ``z_enc``, ``wheel_speed`` (= held ``z_enc``) and ``status`` (:data:`NXT_SENSOR_STATUS`).
    Updates every ``period`` (the bus poll period)."""

    def __init__(self, params: AckermannParams | None = None, Ts: float = TS, *, slip: bool = False,
                 steer_gear: float = _sensors.ACKERMANN_STEER_GEAR, gyro_bias: float = 0.0,
                 compass: _sensors.CompassConfig | None = None, period: float | None = None,
                 max_age: float | None = None, motor: MotorParams = NXT_MOTOR,
                 speed_margin: float = ENCODER_SPEED_MARGIN,
                 counts_per_rev: int = _sensors.ENCODER_COUNTS_PER_REV, offset: float = 0.0):
        super().__init__()
        self._p = params or ACKERMANN_NXT
        self._Ts = Ts
        self._period = period or Ts
        self._max_age = float(max_age) if max_age is not None else Ts + (period or 0.0) + 1e-9
        self._slip = bool(slip)
        self._gear = float(steer_gear)
        self._gyro_bias = gyro_bias
        self._compass = compass or _sensors.CompassConfig()
        self._motor, self._margin, self._cpr = motor, speed_margin, counts_per_rev
        self._declare_sensor_inputs(accel_size=2)
        x0 = _State(np.zeros(len(_State.get_fields())))
        x0.t_speed = x0.t_comp = -math.inf
        x0.vx = x0.w_enc = x0.w_comp = x0.vy = x0.phi = x0.w_front = math.nan
        self._xi = self.DeclareDiscreteState(x0[:])
        self.DeclarePeriodicDiscreteUpdateEvent(self._period, offset, timed("read", self._step))
        f = _State.get_fields()
        ix = {n: f.index(n) for n in f}
        if self._slip:
            zv, u = ("vx", "vy", "w_enc", "w_gyr"), ("u1", "u2", "u3")
        else:
            zv, u = ("vx", "w_enc", "w_gyr", "w_comp"), ("u1", "u3")
        for name, fields in (("z_v", zv), ("u", u), ("z_enc", ("vx", "phi", "w_front")),
                             ("wheel_speed", ("hold_vx", "hold_phi", "hold_wf")), ("status", NXT_SENSOR_STATUS)):
            idx = [ix[n] for n in fields]
            self.DeclareVectorOutputPort(name, len(idx),
                                         lambda c, o, idx=idx: o.SetFromVector(self._x(c)[idx]),
                                         prerequisites_of_calc={self.xd_ticket()})

    def _encoders(self, t, x, context):
        st = SubStatus(self._enc_st.Eval(context))
        if not st.count > x.enc_count:
            return
        rear, front = self._enc.Eval(context)
        ok = False
        if not (x.enc_count == 0 or st.restarts != x.enc_restarts or st.resyncs != x.enc_resyncs):
            dt = stamp_diff(st.last_stamp, x.enc_stamp, STAMP_MODULO) * 1e-3
            if not 0.0 < dt <= 3.0 * self._Ts:
                x.encoder_gaps += 1
            else:
                d_rear, d_front = rear - x.rear_ref, front - x.front_ref
                lim = max_encoder_step(dt, self._motor, self._margin, self._cpr)
                if abs(d_rear) > lim or abs(d_front) > lim:
                    x.encoder_jumps += 1
                else:
                    k = 2.0 * math.pi / self._cpr
                    x.vx = _sensors.encoder_speed(d_rear, self._p.wheel_radius, dt, self._cpr)
                    x.phi = self._gear * front * k
                    x.w_front = d_front * k / dt
                    x.w_enc = _ack.yaw_rate(x.vx, x.phi, self._p.wheelbase)       # (3.39)
                    x.vy = VY_FACTOR * x.vx * math.tan(x.phi)
                    x.hold_vx, x.hold_phi, x.hold_wf = x.vx, x.phi, x.w_front
                    x.t_speed = t - st.age
                    ok = True
        x.rear_ref, x.front_ref, x.enc_stamp = rear, front, st.last_stamp
        x.enc_count, x.enc_restarts, x.enc_resyncs = st.count, st.restarts, st.resyncs
        if not ok:
            x.t_speed = -math.inf

    def _step(self, context, discrete_state):
        t = context.get_time()
        x = _State(self._x(context).copy())
        self._encoders(t, x, context)
        x.encoders_age = t - x.t_speed
        if not self._fresh(x, "enc", x.encoders_age):
            x.vx = x.w_enc = x.vy = x.phi = x.w_front = math.nan
        x.gyro_age = _age(self._gyr_st, context)
        x.w_gyr = self._gyr.Eval(context)[0] - self._gyro_bias \
            if self._fresh(x, "gyr", x.gyro_age) else math.nan
        self._compass_rate(t, x, context)
        acc_age = max(_age(self._a1_st, context), _age(self._a2_st, context))
        if self._fresh(x, "acc", acc_age):
            (a_fx, a_fy), (a_rx, a_ry) = self._a1.Eval(context), self._a2.Eval(context)
            x.u1, x.u2, x.u3 = _sensors.ackermann_inputs(a_fx, a_fy, a_rx, a_ry)
        else:
            x.u1 = x.u2 = x.u3 = math.nan
        discrete_state.get_mutable_vector(self._xi).SetFromVector(x[:])


def add_nxt_ackermann_sources(builder, iface: CanInterface, *, robot_id: int = 0,
                              params: AckermannParams | None = None, Ts: float = TS, slip: bool = False,
                              gyro_bias: float = 0.0, prefix: str = "") -> dict:
    """:func:`evloc_drake.bridge.nxt.add_nxt_can_sources` for the Ackermann NXT: the same keys
    (``z_v``, ``u``, ``z_enc``, ``wheel_speed``, ``global_reply``, ``request``, ``pose_velocity``,
    ``sensors``, ``link``, ``subs``)."""
    robot_id = check_robot_id(robot_id, iface.dbc)
    pre = prefix or f"robot{robot_id}_"
    subs = {}
    for name, sigs in (("ENCODERS_ACK", ["ENC_REAR", "ENC_FRONT"]), ("GYRO", ["RATE"]),
                       ("COMPASS", ["HEADING"]), ("ACCEL_1", ["AX", "AY"]), ("ACCEL_2", ["AX", "AY"]),
                       ("GLOBAL_POSE_REPLY", ["X", "Y", "THETA", "REPLY_SEQ"]),
                       ("GLOBAL_POSE_REPLY_META", ["REPLY_SEQ", "N_SAT", "T_CAM", "SIGMA_XY",
                                                   "SIGMA_THETA"]),
                       ("NXT_HEARTBEAT", ["UPTIME_MS", "BOOT_COUNT", "STATE", "SEQ", "ERRORS"])):
        subs[name] = builder.AddNamedSystem(pre + "can_" + name.lower(),
                                            CanSubscriber(iface, name, robot_id=robot_id, signals=sigs))
    sens = builder.AddNamedSystem(pre + "can_sensors", NxtAckermannSensors(
        params, Ts, slip=slip, gyro_bias=gyro_bias, period=iface.poll_period,
        offset=iface.poll_offset))
    for port, name in (("encoders", "ENCODERS_ACK"), ("gyro", "GYRO"), ("compass", "COMPASS"),
                       ("accel_1", "ACCEL_1"), ("accel_2", "ACCEL_2")):
        builder.Connect(subs[name].GetOutputPort("value"), sens.GetInputPort(port))
        builder.Connect(subs[name].GetOutputPort("status"), sens.GetInputPort(port + "_status"))
    link = builder.AddNamedSystem(pre + "can_global_link", CanGlobalPoseLink(iface, robot_id=robot_id))
    for port, name in (("reply", "GLOBAL_POSE_REPLY"), ("reply_meta", "GLOBAL_POSE_REPLY_META")):
        builder.Connect(subs[name].GetOutputPort("value"), link.GetInputPort(port))
        builder.Connect(subs[name].GetOutputPort("status"), link.GetInputPort(port + "_status"))
    return {"z_v": sens.GetOutputPort("z_v"), "u": sens.GetOutputPort("u"),
            "z_enc": sens.GetOutputPort("z_enc"), "wheel_speed": sens.GetOutputPort("wheel_speed"),
            "global_reply": link.GetOutputPort("global_reply"), "request": link.GetInputPort("request"),
            "pose_velocity": link.GetInputPort("pose_velocity"), "sensors": sens, "link": link, "subs": subs}
