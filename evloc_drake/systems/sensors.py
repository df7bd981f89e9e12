"""Sensor LeafSystems: thin wrappers over :mod:`evloc_drake.models.sensors`.

Noise: every system owns a ``NoiseStream(seed, dim)`` and uses the sample of step
``k = round(t/Ts)`` (or the frame / fix index for the camera and the GPS), so results depend only on
(seed, time, inputs): a fresh context reproduces the same numbers.

The default single-robot diagram uses :class:`NxtSensorSuite` (one periodic event for all local
sensors, because each Python system costs ~6 us per step, ARCHITECTURE.md); the individual systems
(:class:`WheelEncoders`, :class:`Gyroscope`, :class:`Compass`, :class:`Accelerometers`) are for
modular diagrams and tests. :class:`OverheadCamera` and :class:`Gps` have no events at all: their
outputs are computed lazily from the input ``true_pose`` and the context time, so they cost
nothing unless a link reads them.

Timing: a periodic sensor samples the plant at its event at t_k and holds the measurement in its
discrete state during [t_k, t_{k+1}) (the consumer sees it at its own event at t_{k+1}).
"""

from __future__ import annotations

import math

import numpy as np
from pydrake.systems.framework import LeafSystem

from evloc_drake.layouts import Layout
from evloc_drake.models.noise import NoiseStream
from evloc_drake.models.params import DIFFERENTIAL_NXT, TS, DifferentialParams
from evloc_drake.models.sensors import (ACKERMANN_STEER_GEAR, CAMERA_FRAME_SIZE, GPS_FIX_SIZE,
                                        AccelConfig, CameraConfig, CompassConfig, EncoderConfig,
                                        GpsConfig, GpsModel, GyroConfig, accel_bias,
                                        accel_measure, camera_frame, compass_delta,
                                        compass_reading, encoder_counts)
from evloc_drake.systems.ports import (ACKERMANN_STATE, CAMERA_FRAME, DIFFERENTIAL_STATE, GPS_FIX,
                                       declare_state_outputs)

__all__ = ["SUITE_INTERNAL", "NxtSensorSuite", "WheelEncoders", "Gyroscope", "Compass", "Accelerometers",
           "OverheadCamera", "Gps"]

_TWO_PI = 2.0 * math.pi
_DEG = math.pi / 180.0


#: :class:`NxtSensorSuite`'s internal state: the previous encoder counts (rear/left, front/right), the
#: previous compass reading (deg), the integrated compass heading (rad), the gyro bias, whether the first
#: sample was taken, and the front encoder count at start (Ackermann steering zero)
SUITE_INTERNAL = Layout("SuiteInternal", ("count0", "count1", "compass_prev_deg", "theta_comp", "gyro_bias",
                                          "initialised", "front_count0"))
_INTERNAL = SUITE_INTERNAL
assert CAMERA_FRAME.size == CAMERA_FRAME_SIZE and GPS_FIX.size == GPS_FIX_SIZE   # models.sensors' vectors


def _step_index(t: float, Ts: float) -> int:
    return int(round(t / Ts))


class NxtSensorSuite(LeafSystem):
    """All local NXT sensors of one robot in one periodic system (§8.1.2, §8.1.3).

    Args:
        params: the robot's *true* geometry (the same object given to the plant); the robot's
            assumed radius/track follow from ``encoder`` calibration errors.
        robot: "differential" or "ackermann".
        Ts: sample period (0.05 s). seed: noise seed.
        encoder, gyro, compass, accel: configs (``models.sensors``).
        slip: Ackermann only: True -> slip vectors, False -> no-slip vectors (see below).
        steer_gear: Ackermann front-motor gear ratio assumed by the robot.
        vy_factor: Ackermann vy_enc = vy_factor * vx_enc * tan(phi_enc). The thesis writes
            vy_enc ~ vx tan(phi) (L13229, factor 1); the default 0.5 = l_r/l is the kinematic
            lateral velocity of the body centre P0 (consistent with the plant).
        steer_offset: Ackermann steering zero error phi_0 [rad]: the robot reads phi_true - phi_0 (the
            steering offset of the odometry error model's calibration, ``AckermannOdometryError``).

    Input ports: ``state`` (5 differential / 6 Ackermann, the plant's true x), ``wheel_angles`` (2),
    ``wheel_accel`` (2 / 4).

    Output ports (ARCHITECTURE.md conventions):
      differential: ``z_v`` = [v_enc, w_enc, w_gyr, w_comp], ``u`` = [a, alpha] by (3.22) from the
      two wheel accelerometers, ``z_enc`` = [v_L_enc, v_R_enc];
      Ackermann slip: ``z_v`` = [vx_enc, vy_enc, w_enc, w_gyr], ``u`` = [u1, u2, u3];
      Ackermann no slip: ``z_v`` = [vx_enc, w_enc, w_gyr, w_comp], ``u`` = [u1, u3];
      Ackermann ``z_enc`` = [vx_enc, phi_enc, w_front_enc] (rear speed m/s, steering angle rad,
      front motor speed rad/s); ``theta_comp`` (1): unwrapped compass heading (rad, CCW).
    """

    _NOISE_DIM = 8   # gyro, gyro-bias walk, compass, accel x4, spare

    def __init__(self, params=DIFFERENTIAL_NXT, robot: str = "differential", Ts: float = TS,
                 seed: int = 0, encoder: EncoderConfig = EncoderConfig(),
                 gyro: GyroConfig = GyroConfig(), compass: CompassConfig = CompassConfig(),
                 accel: AccelConfig = AccelConfig(), slip: bool = False,
                 steer_gear: float = ACKERMANN_STEER_GEAR, vy_factor: float = 0.5,
                 steer_offset: float = 0.0):
        super().__init__()
        if robot not in ("differential", "ackermann"):
            raise ValueError(f"robot must be 'differential' or 'ackermann', got {robot!r}")
        self.robot = robot
        self.Ts = float(Ts)
        self.params = params
        self.enc, self.gyro, self.compass, self.accel = encoder, gyro, compass, accel
        self.slip = bool(slip)
        self._noise = NoiseStream(seed, self._NOISE_DIM)
        self._cpr = encoder.counts_per_rev
        self._r = params.wheel_radius * (1.0 + encoder.radius_error)
        self._kc = _TWO_PI / self._cpr
        self._sqrtTs = math.sqrt(self.Ts)
        self._comp_sign = -1.0 if compass.clockwise else 1.0
        self._ab = [accel_bias(accel, i) for i in range(4)]
        diff = robot == "differential"
        if diff:
            self._b = params.wheel_track * (1.0 + encoder.track_error)
            self._gl = (params.gamma, params.lam)
            ns, na, nu, ne = DIFFERENTIAL_STATE.size, 2, 2, 2
        else:
            self._l = params.wheelbase
            self._g = encoder.steer_gear if encoder.steer_gear is not None else steer_gear
            self._vyf = float(vy_factor)
            self._phi0 = float(steer_offset)
            ns, na, nu, ne = ACKERMANN_STATE.size, 4, (3 if self.slip else 2), 3
        self._in_state = self.DeclareVectorInputPort("state", ns)
        self._in_ang = self.DeclareVectorInputPort("wheel_angles", 2)
        self._in_acc = self.DeclareVectorInputPort("wheel_accel", na)
        self._i_zv, self._i_u, self._i_zenc = declare_state_outputs(self, (
            ("z_v", np.zeros(4)), ("u", np.zeros(nu)), ("z_enc", np.zeros(ne))))
        internal = np.zeros(SUITE_INTERNAL.size)
        internal[SUITE_INTERNAL.gyro_bias] = gyro.bias
        self._i_internal = int(self.DeclareDiscreteState(internal))
        (self._i_theta_comp,) = declare_state_outputs(self, (("theta_comp", np.zeros(1)),))
        self.DeclarePeriodicDiscreteUpdateEvent(
            self.Ts, 0.0, self._update_diff if diff else self._update_ack)

    # shared pieces ---------------------------------------------------------------------------
    def _common(self, context, th, w):
        """Gyro and compass from the true heading/yaw rate; returns the pieces and new internal."""
        k = _step_index(context.get_time(), self.Ts)
        n = self._noise.normal(k).tolist()
        it = context.get_discrete_state(self._i_internal).get_value().tolist()
        g = self.gyro
        bias = it[_INTERNAL.gyro_bias] + g.bias_rw * self._sqrtTs * n[1] if g.bias_rw else it[_INTERNAL.gyro_bias]
        w_gyr = (1.0 + g.scale_error) * w + bias + g.sigma * n[0]
        reading = compass_reading(th, n[2], self.compass)
        if it[_INTERNAL.initialised] == 0.0:
            d_deg = 0.0
        else:
            d_deg = compass_delta(it[_INTERNAL.compass_prev_deg], reading)
        w_comp = self._comp_sign * d_deg * _DEG / self.Ts
        theta_comp = it[_INTERNAL.theta_comp] + self._comp_sign * d_deg * _DEG
        return n, it, bias, w_gyr, reading, w_comp, theta_comp

    def _update_diff(self, context, ds):
        _, _, th, _, w = self._in_state.Eval(context).tolist()
        angL, angR = self._in_ang.Eval(context).tolist()
        aL, aR = self._in_acc.Eval(context).tolist()
        n, it, bias, w_gyr, reading, w_comp, theta_comp = self._common(context, th, w)
        cL = encoder_counts(angL, self._cpr)
        cR = encoder_counts(angR, self._cpr)
        if it[_INTERNAL.initialised] == 0.0:
            dL = dR = 0.0
        else:
            dL, dR = cL - it[_INTERNAL.count0], cR - it[_INTERNAL.count1]
        kv = self._kc * self._r / self.Ts
        vL, vR = dL * kv, dR * kv
        acc = self.accel
        aLm = accel_measure(aL, self._ab[0], n[3], acc)
        aRm = accel_measure(aR, self._ab[1], n[4], acc)
        gam, lam = self._gl
        ds.set_value(self._i_zv, np.array((0.5 * (vL + vR), (vR - vL) / self._b, w_gyr, w_comp)))
        ds.set_value(self._i_u, np.array((gam * (aRm + aLm), lam * gam * (aRm - aLm))))   # (3.22)
        ds.set_value(self._i_zenc, np.array((vL, vR)))
        ds.set_value(self._i_internal, np.array((cL, cR, reading, theta_comp, bias, 1.0, 0.0)))   # SUITE_INTERNAL
        ds.set_value(self._i_theta_comp, np.array((theta_comp,)))

    def _update_ack(self, context, ds):
        _, _, th, _, _, w = self._in_state.Eval(context).tolist()
        angr, angf = self._in_ang.Eval(context).tolist()
        afx, afy, arx, ary = self._in_acc.Eval(context).tolist()
        n, it, bias, w_gyr, reading, w_comp, theta_comp = self._common(context, th, w)
        cr = encoder_counts(angr, self._cpr)
        cf = encoder_counts(angf, self._cpr)
        if it[_INTERNAL.initialised] == 0.0:
            dr = df = 0.0
            cf0 = cf
        else:
            dr, df = cr - it[_INTERNAL.count0], cf - it[_INTERNAL.count1]
            cf0 = it[_INTERNAL.front_count0]
        vx = dr * self._kc * self._r / self.Ts
        phi = self._g * (cf - cf0) * self._kc - self._phi0
        wfe = df * self._kc / self.Ts
        tphi = math.tan(phi)
        w_enc = vx * tphi / self._l                     # (3.39)
        vy = self._vyf * vx * tphi
        acc, ab = self.accel, self._ab
        mfx = accel_measure(afx, ab[0], n[3], acc)
        mfy = accel_measure(afy, ab[1], n[4], acc)
        mrx = accel_measure(arx, ab[2], n[5], acc)
        mry = accel_measure(ary, ab[3], n[6], acc)
        u1, u2, u3 = mfx + mrx, mfy + mry, mfy - mry     # L3313-3323
        if self.slip:
            ds.set_value(self._i_zv, np.array((vx, vy, w_enc, w_gyr)))
            ds.set_value(self._i_u, np.array((u1, u2, u3)))
        else:
            ds.set_value(self._i_zv, np.array((vx, w_enc, w_gyr, w_comp)))
            ds.set_value(self._i_u, np.array((u1, u3)))
        ds.set_value(self._i_zenc, np.array((vx, phi, wfe)))
        ds.set_value(self._i_internal, np.array((cr, cf, reading, theta_comp, bias, 1.0, cf0)))   # SUITE_INTERNAL
        ds.set_value(self._i_theta_comp, np.array((theta_comp,)))


# ----------------------------------------------------------------------------------------------
# Individual sensors (modular diagrams)
# ----------------------------------------------------------------------------------------------

class WheelEncoders(LeafSystem):
    """Differential wheel encoders (§8.1.3): input ``wheel_angles`` (2, true shaft angles);
    outputs ``z_enc`` = [v_L, v_R] and ``v_omega`` = [v_enc, w_enc] (3.13), with the assumed
    radius/track of ``cfg``."""

    def __init__(self, params: DifferentialParams = DIFFERENTIAL_NXT, Ts: float = TS,
                 cfg: EncoderConfig = EncoderConfig()):
        super().__init__()
        self.Ts = float(Ts)
        self.cfg = cfg
        self._kv = _TWO_PI / cfg.counts_per_rev * params.wheel_radius * (1 + cfg.radius_error) / Ts
        self._b = params.wheel_track * (1.0 + cfg.track_error)
        self._in = self.DeclareVectorInputPort("wheel_angles", 2)
        self._i_zenc, self._i_v_omega = declare_state_outputs(self, (("z_enc", np.zeros(2)),
                                                                    ("v_omega", np.zeros(2))))
        self._i_counts = int(self.DeclareDiscreteState(3))   # [count_L, count_R, initialised]
        self.DeclarePeriodicDiscreteUpdateEvent(self.Ts, 0.0, self._update)

    def _update(self, context, ds):
        aL, aR = self._in.Eval(context).tolist()
        cpr = self.cfg.counts_per_rev
        cL, cR = encoder_counts(aL, cpr), encoder_counts(aR, cpr)
        pL, pR, init = context.get_discrete_state(self._i_counts).get_value().tolist()
        dL, dR = (cL - pL, cR - pR) if init else (0.0, 0.0)
        vL, vR = dL * self._kv, dR * self._kv
        ds.set_value(self._i_zenc, np.array((vL, vR)))
        ds.set_value(self._i_v_omega, np.array((0.5 * (vL + vR), (vR - vL) / self._b)))
        ds.set_value(self._i_counts, np.array((cL, cR, 1.0)))


class Gyroscope(LeafSystem):
    """Rate gyro: input ``state`` (true x, yaw rate at ``w_index``), output ``w_gyr`` (1)."""

    def __init__(self, Ts: float = TS, seed: int = 0, cfg: GyroConfig = GyroConfig(),
                 state_size: int = 5, w_index: int | None = None):
        super().__init__()
        self.Ts = float(Ts)
        self.cfg = cfg
        self._wi = state_size - 1 if w_index is None else int(w_index)
        self._noise = NoiseStream(seed, 2)
        self._in = self.DeclareVectorInputPort("state", state_size)
        (self._i_w_gyr,) = declare_state_outputs(self, (("w_gyr", np.zeros(1)),))
        self._i_bias = int(self.DeclareDiscreteState(np.array([cfg.bias])))
        self.DeclarePeriodicDiscreteUpdateEvent(self.Ts, 0.0, self._update)

    def _update(self, context, ds):
        w = self._in.Eval(context)[self._wi]
        n = self._noise.normal(_step_index(context.get_time(), self.Ts))
        c = self.cfg
        bias = context.get_discrete_state(self._i_bias).get_value()[0]
        if c.bias_rw:
            bias = bias + c.bias_rw * math.sqrt(self.Ts) * n[1]
        ds.set_value(self._i_w_gyr, np.array(((1.0 + c.scale_error) * w + bias + c.sigma * n[0],)))
        ds.set_value(self._i_bias, np.array((bias,)))


class Compass(LeafSystem):
    """Compass: input ``state`` (heading at index 2); outputs ``w_comp`` (1, rad/s, CCW,
    Δtheta_comp/Ts), ``theta_comp`` (1, unwrapped, rad CCW from the first reading) and
    ``reading`` (1, raw 0-360°) (§8.1.3)."""

    def __init__(self, Ts: float = TS, seed: int = 0, cfg: CompassConfig = CompassConfig(),
                 state_size: int = 5):
        super().__init__()
        self.Ts = float(Ts)
        self.cfg = cfg
        self._s = -1.0 if cfg.clockwise else 1.0
        self._noise = NoiseStream(seed, 1)
        self._in = self.DeclareVectorInputPort("state", state_size)
        self._i_w_comp, self._i_theta_comp, self._i_reading = declare_state_outputs(self, (
            ("w_comp", np.zeros(1)), ("theta_comp", np.zeros(1)), ("reading", np.zeros(1))))
        self._i_initialised = int(self.DeclareDiscreteState(1))
        self.DeclarePeriodicDiscreteUpdateEvent(self.Ts, 0.0, self._update)

    def _update(self, context, ds):
        th = self._in.Eval(context)[2]
        n = self._noise.normal(_step_index(context.get_time(), self.Ts))[0]
        rd = compass_reading(th, n, self.cfg)
        dstate = context.get_discrete_state()
        init = dstate.get_vector(self._i_initialised).GetAtIndex(0)
        d = compass_delta(dstate.get_vector(self._i_reading).GetAtIndex(0), rd) if init else 0.0
        dth = self._s * d * _DEG
        ds.set_value(self._i_w_comp, np.array((dth / self.Ts,)))
        ds.set_value(self._i_theta_comp, np.array((dstate.get_vector(self._i_theta_comp).GetAtIndex(0) + dth,)))
        ds.set_value(self._i_reading, np.array((rd,)))
        ds.set_value(self._i_initialised, np.array((1.0,)))


class Accelerometers(LeafSystem):
    """Differential wheel accelerometers: input ``wheel_accel`` (2, true a_L, a_R); outputs
    ``u`` = [a, alpha] by (3.22) and ``a_meas`` = measured [a_L, a_R]."""

    def __init__(self, params: DifferentialParams = DIFFERENTIAL_NXT, Ts: float = TS,
                 seed: int = 0, cfg: AccelConfig = AccelConfig()):
        super().__init__()
        self.Ts = float(Ts)
        self.cfg = cfg
        self._gl = (params.gamma, params.lam)
        self._noise = NoiseStream(seed, 2)
        self._in = self.DeclareVectorInputPort("wheel_accel", 2)
        self._i_u, self._i_a_meas = declare_state_outputs(self, (("u", np.zeros(2)), ("a_meas", np.zeros(2))))
        self.DeclarePeriodicDiscreteUpdateEvent(self.Ts, 0.0, self._update)

    def _update(self, context, ds):
        aL, aR = self._in.Eval(context).tolist()
        n = self._noise.normal(_step_index(context.get_time(), self.Ts)).tolist()
        c = self.cfg
        mL = accel_measure(aL, accel_bias(c, 0), n[0], c)
        mR = accel_measure(aR, accel_bias(c, 1), n[1], c)
        g, lam = self._gl
        ds.set_value(self._i_u, np.array((g * (mR + mL), lam * g * (mR - mL))))
        ds.set_value(self._i_a_meas, np.array((mL, mR)))


# ----------------------------------------------------------------------------------------------
# Global sensors (lazy, no events)
# ----------------------------------------------------------------------------------------------

class OverheadCamera(LeafSystem):
    """Zenithal camera + Camera Server (§8.1.5, L13340-13371), evaluated lazily.

    Input ``true_pose`` (3). Output ``frame`` (6) = [x, y, theta, T_cam, k, t_frame] for frame
    k = floor(t*fps) of the context time t, noise ``NoiseStream(seed, 4).normal(k)``. The pose is the
    true pose at the time of evaluation plus noise (the robot moves < 5 mm within one frame at
    NXT speeds); T_cam is the processing time reported by the C.S. (50 ms +- jitter).
    No events: it costs nothing unless something evaluates ``frame``.
    """

    def __init__(self, seed: int = 0, cfg: CameraConfig = CameraConfig()):
        super().__init__()
        self.cfg = cfg
        self._noise = NoiseStream(seed, 4)
        self._in = self.DeclareVectorInputPort("true_pose", 3)
        self.DeclareVectorOutputPort(
            "frame", CAMERA_FRAME.size, self._calc,
            prerequisites_of_calc={self.time_ticket(), self.all_input_ports_ticket()})

    def _calc(self, context, output):
        t = context.get_time()
        k = int(math.floor(t * self.cfg.fps + 1e-9))
        output.SetFromVector(camera_frame(self._in.Eval(context), t, self._noise.normal(k), self.cfg))


class Gps(LeafSystem):
    """Local-frame GPS (§8.2, IG-500N used as a plain GPS), evaluated lazily at its fix rate.

    Input ``true_pose`` (3). Outputs ``fix`` (9) = [x, y, theta, n_sat, valid, R_xx, R_yy, R_tt,
    t_fix] of the fix epoch j = floor(t*rate) (NaN position and valid = 0 during outages,
    N_sat < n_sat_min_fix), and ``n_sat`` (1). N_sat, outages and bias come from a seeded
    :class:`~evloc_drake.models.sensors.GpsModel`; white noise from ``NoiseStream(seed, 3).normal(j)``.
    """

    def __init__(self, seed: int = 0, cfg: GpsConfig = GpsConfig()):
        super().__init__()
        self.cfg = cfg
        self.model = GpsModel(cfg, seed)
        self._noise = NoiseStream(seed, 3)
        self._in = self.DeclareVectorInputPort("true_pose", 3)
        tickets = {self.time_ticket(), self.all_input_ports_ticket()}
        self.DeclareVectorOutputPort("fix", GPS_FIX.size, self._calc_fix,
                                     prerequisites_of_calc=tickets)
        self.DeclareVectorOutputPort("n_sat", 1, self._calc_nsat,
                                     prerequisites_of_calc={self.time_ticket()})

    def _calc_fix(self, context, output):
        t = context.get_time()
        j = self.model.fix_index(t)
        output.SetFromVector(self.model.fix(self._in.Eval(context), t, self._noise.normal(j)))

    def _calc_nsat(self, context, output):
        t = context.get_time()
        output.SetAtIndex(0, float(self.model.n_sat(self.model.fix_index(t) / self.cfg.rate)))
