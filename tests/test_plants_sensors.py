"""Plants (systems/plants.py), sensor equations (models/sensors.py) and sensor systems."""
import math
import time

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

from evloc_drake.models import sensors as ms
from evloc_drake.models.differential import arc_step
from evloc_drake.models.params import ACKERMANN_NXT, DIFFERENTIAL_NXT, NXT_MOTOR
from evloc_drake.systems.plants import AckermannPlant, AckermannSlip, DifferentialPlant
from evloc_drake.systems.sensors import (Accelerometers, Compass, Gps, Gyroscope, NxtSensorSuite,
                                         OverheadCamera, WheelEncoders)

R = DIFFERENTIAL_NXT.wheel_radius
B = DIFFERENTIAL_NXT.wheel_track
K, TAU = NXT_MOTOR.K, NXT_MOTOR.tau
QUIET = dict(gyro=ms.GyroConfig(sigma=0.0, bias=0.0),
             compass=ms.CompassConfig(sigma_deg=0.0, resolution_deg=0.0, distortion_deg=(0.0, 0.0)),
             accel=ms.AccelConfig(sigma=0.0, bias=0.0, resolution=0.0))


def open_loop(plant, pwm, suite=None, T=2.0, logs=("state",)):
    b = DiagramBuilder()
    b.AddSystem(plant)
    src = b.AddSystem(ConstantVectorSource(list(pwm)))
    b.Connect(src.get_output_port(), plant.GetInputPort("pwm"))
    lg = {n: LogVectorOutput(plant.GetOutputPort(n), b, 0.05) for n in logs}
    if suite is not None:
        b.AddSystem(suite)
        for n in ("state", "wheel_angles", "wheel_accel"):
            b.Connect(plant.GetOutputPort(n), suite.GetInputPort(n))
        for n in ("z_v", "u", "z_enc"):
            lg["suite_" + n] = LogVectorOutput(suite.GetOutputPort(n), b, 0.05)
    d = b.Build()
    sim = Simulator(d)
    sim.Initialize()
    sim.AdvanceTo(T)
    ctx = sim.get_context()
    out = {n: l.FindLog(ctx).data() for n, l in lg.items()}
    out["t"] = lg[logs[0]].FindLog(ctx).sample_times()
    return out, sim, d


# ----------------------------------------------------------------------------------------------
# Plants
# ----------------------------------------------------------------------------------------------

def test_differential_straight_line_matches_motor_solution():
    out, sim, _ = open_loop(DifferentialPlant(initial_pose=(0.0, 0.0, 0.0)), (50.0, 50.0), T=1.0)
    X, t = out["state"], out["t"]
    v_exact = R * K * 50.0 * (1.0 - np.exp(-t / TAU))          # state at t is x(t) (first event at 0)
    x_exact = R * K * 50.0 * (t - TAU * (1.0 - np.exp(-t / TAU)))
    assert np.allclose(X[3], v_exact, atol=1e-12)
    assert np.allclose(X[0], x_exact, atol=1e-12)
    assert np.allclose(X[1:3], 0.0) and np.allclose(X[4], 0.0)


def test_differential_pwm_saturation_and_spin():
    out, _, _ = open_loop(DifferentialPlant(initial_pose=(1.0, 1.0, 0.0)), (-150.0, 150.0), T=3.0,
                          logs=("state", "wheel_angles"))
    X = out["state"]
    assert np.allclose(X[:2, -1], 1.0, atol=1e-12)              # spins on the spot
    w_ss = 2.0 * R * K * 100.0 / B                              # saturated to +-100 %
    assert np.isclose(X[4, -1], w_ss, rtol=1e-6)
    assert np.allclose(out["wheel_angles"][0], -out["wheel_angles"][1])


def test_differential_steady_turn_is_a_circle_and_arc_kernel():
    vL, vR = R * K * 30.0, R * K * 60.0
    out, _, _ = open_loop(DifferentialPlant(initial_pose=(1.0, 1.0, 0.3)), (30.0, 60.0), T=6.0,
                          logs=("state", "wheel_accel"))
    X = out["state"]
    v, w = 0.5 * (vL + vR), (vR - vL) / B
    assert np.isclose(X[3, -1], v, rtol=1e-6) and np.isclose(X[4, -1], w, rtol=1e-6)
    rad = v / w
    centres = X[:2, 60:] + rad * np.vstack([-np.sin(X[2, 60:]), np.cos(X[2, 60:])])
    assert np.ptp(centres, axis=1).max() < 1e-6                  # exact arcs in steady state
    # one steady step equals the exact discretisation (3.10)
    assert np.allclose(X[:3, -1], arc_step(X[:3, -2], v, w, 0.05), atol=1e-9)
    # wheel_accel = mean linear acceleration over the last period
    A = out["wheel_accel"]
    vLs = X[3] - 0.5 * B * X[4]
    assert np.allclose(A[0, 1:], np.diff(vLs) / 0.05, atol=1e-9)


def test_per_wheel_motors():
    slow = NXT_MOTOR.__class__(K=0.1, tau=0.1)
    out, _, _ = open_loop(DifferentialPlant(motor=(slow, NXT_MOTOR), initial_pose=(0, 0, 0)),
                          (50.0, 50.0), T=2.0)
    assert out["state"][4, -1] > 0.0                             # weaker left motor: turns left


def test_ackermann_steady_turn_with_modest_slip():
    p = ACKERMANN_NXT
    slip = AckermannSlip()
    out, _, _ = open_loop(AckermannPlant(initial_pose=(1.0, 1.0, 0.0)), (50.0, 30.0), T=8.0,
                          logs=("state", "steer", "wheel_accel"))
    X, S = out["state"], out["steer"]
    assert np.isclose(S[0, -1], p.max_steer) and S[1, -1] == 0.0          # steering at its stop
    vx = X[3, -1]
    assert np.isclose(vx, p.wheel_radius * K * 50.0, rtol=1e-6)
    w_kin = vx * math.tan(p.max_steer) / p.wheelbase                       # (3.39)
    w_ss = w_kin / (1.0 + slip.understeer * vx ** 2)
    assert np.isclose(X[5, -1], w_ss, rtol=1e-6) and X[5, -1] < w_kin
    assert np.isclose(X[4, -1], w_ss * (0.5 * p.wheelbase - slip.lateral * vx ** 2), rtol=1e-6)
    # axle accelerometers in a steady turn: centripetal a_y = vx w, a_x = -vy w (3.38)
    A = out["wheel_accel"][:, -1]
    u1, u2, u3 = ms.ackermann_inputs(*A)
    assert np.isclose(u1, -2 * X[4, -1] * X[5, -1], atol=1e-9)
    assert np.isclose(u2, 2 * vx * X[5, -1], rtol=1e-6) and abs(u3) < 1e-9


def test_ackermann_kinematic_limit_matches_bicycle():
    p = ACKERMANN_NXT
    plant = AckermannPlant(initial_pose=(0.0, 0.0, 0.0), slip=AckermannSlip(1e-9, 0.0, 0.0))
    out, _, _ = open_loop(plant, (40.0, -30.0), T=8.0)
    X = out["state"]
    vx = X[3, -1]
    assert np.isclose(X[5, -1], -vx * math.tan(p.max_steer) / p.wheelbase, rtol=1e-6)
    assert np.isclose(X[4, -1], 0.5 * p.wheelbase * X[5, -1], rtol=1e-6)   # no rear-axle slip


# ----------------------------------------------------------------------------------------------
# Encoders
# ----------------------------------------------------------------------------------------------

def test_encoder_quantisation_by_hand():
    deg = math.pi / 180
    assert ms.encoder_counts(0.0) == 0
    assert ms.encoder_counts(0.999 * deg) == 0
    assert ms.encoder_counts(1.0 * deg) == 1
    assert ms.encoder_counts(2 * math.pi) == 360
    assert ms.encoder_counts(-0.5 * deg) == -1
    assert math.isclose(ms.encoder_speed(3, 0.028, 0.05), 3 * deg * 0.028 / 0.05)   # 0.029322 m/s
    vL, vR, v, w = ms.encoders_to_body(10, 14, 0.028, 0.148, 0.05)
    assert math.isclose(v, 12 * deg * 0.028 / 0.05) and math.isclose(w, (vR - vL) / 0.148)


def test_suite_encoders_from_plant_and_calibration_error():
    plant = DifferentialPlant(initial_pose=(0, 0, 0))
    suite = NxtSensorSuite(encoder=ms.EncoderConfig(radius_error=0.1, track_error=-0.05), **QUIET)
    out, _, _ = open_loop(plant, (37.0, 53.0), suite=suite, T=3.0, logs=("state", "wheel_angles"))
    ang, ze, zv = out["wheel_angles"], out["suite_z_enc"], out["suite_z_v"]
    # suite sample at log column j+1 uses the plant sample at column j (one step of latency)
    cnt = np.floor(ang * 360 / (2 * np.pi) + 1e-9)
    r_ass = R * 1.1
    expect = np.diff(cnt, axis=1) * (np.pi / 180) * r_ass / 0.05
    assert np.allclose(ze[:, 2:], expect[:, :-1], atol=1e-12)
    assert np.allclose(zv[0, 2:], 0.5 * (expect[0, :-1] + expect[1, :-1]))
    assert np.allclose(zv[1, 2:], (expect[1, :-1] - expect[0, :-1]) / (B * 0.95))
    # the radius error shows up as a 10 % speed over-estimate (averaged over the quantisation)
    v_true = out["state"][3, -1]
    assert np.isclose(zv[0, -40:].mean(), 1.1 * v_true, rtol=0.02)
    # stand-alone encoder system gives the same numbers
    enc = WheelEncoders(cfg=ms.EncoderConfig(radius_error=0.1, track_error=-0.05))
    b = DiagramBuilder()
    b.AddSystem(enc)
    pl = b.AddSystem(DifferentialPlant(initial_pose=(0, 0, 0)))
    src = b.AddSystem(ConstantVectorSource([37.0, 53.0]))
    b.Connect(src.get_output_port(), pl.GetInputPort("pwm"))
    b.Connect(pl.GetOutputPort("wheel_angles"), enc.GetInputPort("wheel_angles"))
    lg = LogVectorOutput(enc.GetOutputPort("z_enc"), b, 0.05)
    sim = Simulator(b.Build())
    sim.AdvanceTo(3.0)
    assert np.allclose(lg.FindLog(sim.get_context()).data(), ze)


# ----------------------------------------------------------------------------------------------
# Compass, gyro, accelerometers
# ----------------------------------------------------------------------------------------------

def test_compass_unwrap_hand_checked():
    r = [350.0, 355.0, 2.0, 8.0, 359.0, 340.0, 181.0, 5.0, 190.0]
    assert np.allclose(ms.compass_unwrap(r), [350, 355, 362, 368, 359, 340, 181, 5, -170])
    assert ms.compass_delta(359.0, 1.0) == 2.0
    assert ms.compass_delta(1.0, 359.0) == -2.0
    assert ms.compass_delta(10.0, 190.0) == 180.0
    cw = ms.CompassConfig(sigma_deg=0, resolution_deg=0, distortion_deg=(0, 0))
    assert ms.compass_reading(0.0, 0.0, cw) == 90.0                       # facing +x = east
    assert math.isclose(ms.compass_reading(math.pi / 2, 0.0, cw), 0.0, abs_tol=1e-9)   # north
    assert math.isclose(ms.compass_reading(math.pi, 0.0, cw), 270.0)
    # turning CCW by 4 deg across north: reading goes 2 -> 358, rate is +4 deg/Ts CCW
    assert math.isclose(ms.compass_rate(2.0, 358.0, 0.05, cw), math.radians(4) / 0.05)
    ccw = ms.CompassConfig(sigma_deg=0, resolution_deg=1.0, distortion_deg=(0, 0), clockwise=False,
                           offset_deg=0.0)
    assert ms.compass_reading(math.radians(359.6), 0.0, ccw) == 0.0       # rounds to 360 -> 0


def test_compass_system_unwraps_through_many_turns():
    # spin on the spot several times: the reading crosses 0/360 repeatedly
    plant = DifferentialPlant(initial_pose=(1, 1, 0.2))
    comp = Compass(seed=4)
    b = DiagramBuilder()
    b.AddSystem(plant)
    b.AddSystem(comp)
    b.Connect(b.AddSystem(ConstantVectorSource([-40.0, 40.0])).get_output_port(),
              plant.GetInputPort("pwm"))
    b.Connect(plant.GetOutputPort("state"), comp.GetInputPort("state"))
    lth = LogVectorOutput(comp.GetOutputPort("theta_comp"), b, 0.05)
    lrd = LogVectorOutput(comp.GetOutputPort("reading"), b, 0.05)
    lx = LogVectorOutput(plant.GetOutputPort("state"), b, 0.05)
    sim = Simulator(b.Build())
    sim.AdvanceTo(10.0)
    c = sim.get_context()
    th_c, rd, X = lth.FindLog(c).data()[0], lrd.FindLog(c).data()[0], lx.FindLog(c).data()
    assert X[2, -1] - X[2, 0] > 2 * 2 * math.pi                          # > 2 turns
    assert np.sum(np.abs(np.diff(rd)) > 180) >= 2                         # crossings seen
    dth_true = X[2, :-1] - X[2, 0]                                       # one-step latency
    err = th_c[1:] - dth_true
    assert np.abs(err - err.mean()).max() < math.radians(8)               # distortion + noise only


def test_gyro_and_accelerometers_bias_noise():
    cfg = ms.GyroConfig(sigma=0.0, bias=0.01)
    assert ms.gyro_measure(0.5, 0.01, 0.3, cfg) == 0.51
    g2 = ms.GyroConfig(sigma=0.02, bias=0.0, bias_rw=0.01)
    assert math.isclose(ms.gyro_bias_step(0.0, 1.0, 0.05, g2), 0.01 * math.sqrt(0.05))
    a = ms.AccelConfig(sigma=0.0, bias=(0.02, -0.02), resolution=0.05)
    assert ms.accel_measure(0.111, ms.accel_bias(a, 0), 0.0, a) == pytest.approx(0.15)
    assert ms.accel_measure(0.111, ms.accel_bias(a, 1), 0.0, a) == pytest.approx(0.10)
    # gyroscope system: w + bias + noise with the configured sigma
    plant = DifferentialPlant(initial_pose=(1, 1, 0))
    gy = Gyroscope(seed=5, cfg=ms.GyroConfig(sigma=0.02, bias=0.005))
    acc = Accelerometers(seed=6, cfg=ms.AccelConfig(sigma=0.0, bias=0.0, resolution=0.0))
    b = DiagramBuilder()
    for s in (plant, gy, acc):
        b.AddSystem(s)
    b.Connect(b.AddSystem(ConstantVectorSource([20.0, 60.0])).get_output_port(),
              plant.GetInputPort("pwm"))
    b.Connect(plant.GetOutputPort("state"), gy.GetInputPort("state"))
    b.Connect(plant.GetOutputPort("wheel_accel"), acc.GetInputPort("wheel_accel"))
    lg = LogVectorOutput(gy.GetOutputPort("w_gyr"), b, 0.05)
    lu = LogVectorOutput(acc.GetOutputPort("u"), b, 0.05)
    lx = LogVectorOutput(plant.GetOutputPort("state"), b, 0.05)
    la = LogVectorOutput(plant.GetOutputPort("wheel_accel"), b, 0.05)
    sim = Simulator(b.Build())
    sim.AdvanceTo(30.0)
    c = sim.get_context()
    wg, X = lg.FindLog(c).data()[0], lx.FindLog(c).data()
    e = wg[1:] - X[4, :-1]
    assert abs(e.mean() - 0.005) < 0.003 and 0.015 < e.std() < 0.025
    U, A = lu.FindLog(c).data(), la.FindLog(c).data()
    gam, lam = DIFFERENTIAL_NXT.gamma, DIFFERENTIAL_NXT.lam
    assert np.allclose(U[0, 1:], gam * (A[0, :-1] + A[1, :-1]))          # (3.22)
    assert np.allclose(U[1, 1:], lam * gam * (A[1, :-1] - A[0, :-1]))


def test_suite_ackermann_vectors_and_determinism():
    p = ACKERMANN_NXT

    def run(seed, slip, steer_offset=0.0):
        plant = AckermannPlant(initial_pose=(1, 1, 0))
        suite = NxtSensorSuite(p, robot="ackermann", seed=seed, slip=slip, steer_offset=steer_offset)
        return open_loop(plant, (50.0, 20.0), suite=suite, T=6.0, logs=("state", "steer"))[0]

    a, a2, b, ns = run(3, True), run(3, True), run(4, True), run(3, False)
    # a steering zero error phi_0: the robot reads phi_true - phi_0, and (3.39) uses what it reads
    off = run(3, True, steer_offset=0.01)
    np.testing.assert_allclose(off["suite_z_enc"][1, 1:] - a["suite_z_enc"][1, 1:], -0.01, atol=1e-12)   # after the first step
    np.testing.assert_allclose(off["suite_z_v"][2], off["suite_z_enc"][0] * np.tan(off["suite_z_enc"][1]) / p.wheelbase)
    assert np.array_equal(a["suite_z_v"], a2["suite_z_v"])                 # same seed, same numbers
    assert not np.array_equal(a["suite_z_v"], b["suite_z_v"])
    assert a["suite_u"].shape[0] == 3 and ns["suite_u"].shape[0] == 2
    X, S, ze = a["state"], a["steer"], a["suite_z_enc"]
    assert abs(ze[1, -1] - S[0, -2]) < 0.2 * math.pi / 180 + 1e-9         # phi_enc: gear * 1 count
    assert np.isclose(ze[0, -20:].mean(), X[3, -1], rtol=0.02)             # vx_enc
    zv = a["suite_z_v"]
    assert np.isclose(zv[2, -1], ze[0, -1] * math.tan(ze[1, -1]) / p.wheelbase)   # (3.39)
    assert np.isclose(zv[1, -1], 0.5 * ze[0, -1] * math.tan(ze[1, -1]))
    assert np.allclose(ns["suite_z_v"][0], a["suite_z_v"][0])              # vx_enc first in both
    with pytest.raises(ValueError):
        NxtSensorSuite(robot="tricycle")


# ----------------------------------------------------------------------------------------------
# Camera and GPS (lazy)
# ----------------------------------------------------------------------------------------------

def _lazy(system, pose=(1.0, 2.0, 0.5)):
    b = DiagramBuilder()
    b.AddSystem(system)
    b.Connect(b.AddSystem(ConstantVectorSource(list(pose))).get_output_port(),
              system.GetInputPort("true_pose"))
    d = b.Build()
    return d, system


def test_camera_lazy_deterministic():
    d, cam = _lazy(OverheadCamera(seed=11))

    def frame(t, ctx=None):
        ctx = ctx or d.CreateDefaultContext()
        ctx.SetTime(t)
        return cam.GetOutputPort("frame").Eval(cam.GetMyContextFromRoot(ctx)).copy()

    f1 = frame(1.0)
    assert f1[4] == 30 and math.isclose(f1[5], 1.0)                      # frame k = floor(30 t)
    assert np.array_equal(f1, frame(1.0))                                 # fresh context, same
    assert np.array_equal(f1, frame(1.02))                                # same frame k = 30
    f2 = frame(1.05)
    assert f2[4] == 31 and not np.array_equal(f1[:3], f2[:3])
    assert abs(f1[0] - 1.0) < 0.03 and abs(f1[2] - 0.5) < 0.06
    Tc = np.array([frame(t)[3] for t in np.arange(0, 20, 1 / 30)])
    assert 0.045 < Tc.mean() < 0.055 and Tc.min() >= 0.02
    # re-evaluation in the same context after time moves
    ctx = d.CreateDefaultContext()
    a = frame(2.0, ctx)
    b = frame(3.0, ctx)
    assert b[4] == 90 and np.array_equal(a, frame(2.0, ctx))
    assert len(cam.GetMyContextFromRoot(ctx).get_discrete_state().get_data()) == 0   # stateless


def test_gps_outages_and_sigma_vs_nsat():
    cfg = ms.GpsConfig(outage_every=60.0)
    d, gps = _lazy(Gps(seed=2, cfg=cfg))
    model = gps.model
    assert len(model.outage_starts) > 10

    def fix(t):
        ctx = d.CreateDefaultContext()
        ctx.SetTime(t)
        return gps.GetOutputPort("fix").Eval(gps.GetMyContextFromRoot(ctx)).copy()

    t_out = 0.5 * (model.outage_starts[0] + model.outage_ends[0])
    f = fix(t_out)
    assert f[4] == 0.0 and f[3] < 4 and np.isnan(f[:3]).all()
    g = fix(model.outage_starts[0] - 1.0)
    assert g[4] == 1.0 and g[3] >= 4 and abs(g[0] - 1.0) < 5.0
    assert np.array_equal(g, fix(model.outage_starts[0] - 1.0))           # deterministic
    # sigma grows as N_sat falls; R on the fix is consistent with the reported N_sat
    s12, s8, s4 = (model.sigmas(n)[0] for n in (12, 8, 4))
    assert s12 < s8 < s4 and np.isclose(s8, cfg.sigma_xy_ref)
    ts = np.arange(0.0, 1800.0, 0.25)
    F = np.array([model.fix((0.0, 0.0, 0.0), t, np.zeros(3)) for t in ts])
    ok = F[:, 4] == 1
    assert np.allclose(F[ok, 5], (cfg.sigma_xy_ref * cfg.n_ref / F[ok, 3]) ** 2)
    assert len(np.unique(F[ok, 3])) >= 3                                   # N_sat varies
    assert (~ok).sum() > 0 and np.all(F[~ok, 3] < 4)
    # white-noise spread of the position follows sigma(N_sat) (bias removed)
    n = np.random.default_rng(0).standard_normal((4000, 3))
    i_lo, i_hi = np.argmin(np.where(ok, F[:, 3], 99)), np.argmax(F[:, 3])
    for i in (i_lo, i_hi):
        t = ts[i]
        xs = np.array([model.fix((0, 0, 0), t, nk)[0] for nk in n]) - model.bias(t)[0]
        assert np.isclose(xs.std(), np.sqrt(F[i, 5]), rtol=0.05)
    assert F[i_lo, 5] > F[i_hi, 5]
    nsat_out = gps.GetOutputPort("n_sat")
    ctx = d.CreateDefaultContext()
    ctx.SetTime(t_out)
    assert nsat_out.Eval(gps.GetMyContextFromRoot(ctx))[0] == f[3]


# ----------------------------------------------------------------------------------------------
# Per-step cost
# ----------------------------------------------------------------------------------------------

MAX_STEP_COST_RATIO = 15.0
"""A plant, sensor suite or navigator step costs at most this many minimal Python steps (measured 4-11 on
this machine, loaded and not; an accidental per-step rebuild or solve costs far more)."""


class _Counter(LeafSystem):
    """The least a Python LeafSystem step does: one periodic discrete update of one number."""

    def __init__(self):
        super().__init__()
        self._x = self.DeclareDiscreteState(1)
        self.DeclarePeriodicDiscreteUpdateEvent(0.05, 0.0, self._update)
        self.DeclareStateOutputPort("x", self._x)

    def _update(self, context, state):
        state.get_mutable_vector().SetAtIndex(0, context.get_discrete_state_vector().GetAtIndex(0) + 1.0)


def _minimal_step(b):
    b.AddSystem(_Counter())


def _us_per_step(build, T=100.0):
    b = DiagramBuilder()
    build(b)
    sim = Simulator(b.Build())
    sim.Initialize()
    t0 = time.perf_counter()
    sim.AdvanceTo(T)
    return (time.perf_counter() - t0) / (T / 0.05) * 1e6


@pytest.mark.wallclock
def test_per_step_cost(capsys):
    def plant(b):
        p = b.AddSystem(DifferentialPlant())
        b.Connect(b.AddSystem(ConstantVectorSource([40.0, 50.0])).get_output_port(),
                  p.GetInputPort("pwm"))
        return p

    def plant_suite(b):
        p = plant(b)
        s = b.AddSystem(NxtSensorSuite(seed=1))
        for n in ("state", "wheel_angles", "wheel_accel"):
            b.Connect(p.GetOutputPort(n), s.GetInputPort(n))

    def aplant(b):
        p = b.AddSystem(AckermannPlant())
        b.Connect(b.AddSystem(ConstantVectorSource([40.0, 5.0])).get_output_port(),
                  p.GetInputPort("pwm"))
        return p

    def aplant_suite(b):
        p = aplant(b)
        s = b.AddSystem(NxtSensorSuite(ACKERMANN_NXT, robot="ackermann", seed=1))
        for n in ("state", "wheel_angles", "wheel_accel"):
            b.Connect(p.GetOutputPort(n), s.GetInputPort(n))

    def navigator(b):
        from evloc_drake.models.navigation import square
        from evloc_drake.systems.navigation import WaypointNavigator
        n = b.AddSystem(WaypointNavigator(square()))
        b.Connect(b.AddSystem(ConstantVectorSource([1.0, 0.3, 0.5])).get_output_port(),
                  n.GetInputPort("estimate"))
        b.Connect(b.AddSystem(ConstantVectorSource([0.1, 0.12])).get_output_port(),
                  n.GetInputPort("wheel_speed"))

    _us_per_step(plant, T=10.0)                                          # warm-up
    best = {}
    for _ in range(2):          # each the faster of two runs, the baseline interleaved with the others
        for f in (_minimal_step, plant, plant_suite, aplant, aplant_suite, navigator):
            best[f] = min(best.get(f, math.inf), _us_per_step(f))
    t0, tp, ta, tn = best[_minimal_step], best[plant], best[aplant], best[navigator]
    ts, tas = best[plant_suite] - tp, best[aplant_suite] - ta
    with capsys.disabled():
        print(f"\n[per-step cost] DifferentialPlant {tp:.1f} us, NxtSensorSuite(diff) {ts:.1f} us, "
              f"AckermannPlant {ta:.1f} us, NxtSensorSuite(ack) {tas:.1f} us, "
              f"WaypointNavigator {tn:.1f} us; a minimal Python step {t0:.1f} us")
    # against a minimal Python LeafSystem step in the same run (a loaded machine slows both)
    ratios = {"DifferentialPlant": tp / t0, "NxtSensorSuite(diff)": ts / t0, "AckermannPlant": ta / t0,
              "NxtSensorSuite(ack)": tas / t0, "WaypointNavigator": tn / t0}
    assert max(ratios.values()) < MAX_STEP_COST_RATIO, ratios
