"""Navigation math (models/navigation.py) and the WaypointNavigator system."""
import math

import numpy as np
import pytest

from evloc_drake.models import navigation as nav


@pytest.mark.parametrize("name", sorted(nav.PATHS))
def test_paths_dense_closed_positive_quadrant(name):
    p = nav.make_path(name)
    assert p.ndim == 2 and p.shape[1] == 2 and p.shape[0] > 500
    steps = np.linalg.norm(np.diff(np.vstack([p, p[:1]]), axis=0), axis=1)
    assert steps.max() < 0.0101 and steps.min() > 0.003       # 1 cm by arc length (chords at corners)
    assert np.isclose(np.median(steps), 0.01, rtol=1e-2)
    assert p.min() >= 0.25 - 1e-9                               # positive quadrant, camera frame
    assert np.isclose(p.min(axis=0), 0.25, atol=1e-3).all()     # lower-left extreme at (0.25, 0.25)


def test_make_path_errors_and_kwargs():
    with pytest.raises(ValueError, match="allowed values.*square"):
        nav.make_path("triangle")
    p = nav.make_path("square", size=1.0, centre=(0.0, 0.0), spacing=0.05)
    assert np.allclose(p[0], (-0.5, -0.5)) and len(p) == 80
    assert np.isclose(len(nav.square()) * nav.path_spacing(nav.square()), 8.0)


def test_start_pose_on_path():
    p = nav.square()
    assert np.allclose(nav.path_start_pose(p), (0.25, 0.25, 0.0))
    assert np.allclose(nav.path_start_pose(nav.double_square())[2], math.pi / 2)


def test_lookahead_monotone_and_cyclic():
    p = nav.square(spacing=0.01)                                # 800 points
    t, i = nav.lookahead_target(p, (0.25, 0.25), 0.2, 0)
    assert i == 0 and np.allclose(t, (0.45, 0.25))
    # progress never goes backwards even if the robot is behind its last index
    t, i = nav.lookahead_target(p, (0.25, 0.25), 0.2, 50)
    assert i == 50
    # near the end of a lap the index keeps growing and the target wraps to the next lap
    t, i = nav.lookahead_target(p, (0.25, 0.30), 0.2, 790)
    assert i == 795 and np.allclose(t, p[(795 + 20) % 800])
    t, i = nav.lookahead_target(p, (0.30, 0.25), 0.2, 795)
    assert i == 805                                             # second lap, unwrapped
    # figure eight: on the shared edge the branch follows the progress, not the other pass
    d = nav.double_square()
    _, i1 = nav.lookahead_target(d, d[50], 0.2, 40)
    assert i1 == 50
    _, i2 = nav.lookahead_target(d, d[450], 0.2, 440)
    assert i2 == 450                                             # same point as index 50 twice


def test_pure_pursuit_differential():
    pose = (0.0, 0.0, 0.0)
    vL, vR = nav.pure_pursuit_differential(pose, (0.2, 0.0), 0.13, 0.148)
    assert np.isclose(vL, 0.13) and np.isclose(vR, 0.13)
    vL, vR = nav.pure_pursuit_differential(pose, (0.2, 0.2), 0.13, 0.148)   # target on the left
    assert vR > vL
    ld = math.hypot(0.2, 0.2)
    w = 2 * 0.13 * math.sin(math.pi / 4) / ld
    assert np.isclose(0.5 * (vL + vR), 0.13 * math.cos(math.pi / 4))
    assert np.isclose((vR - vL) / 0.148, w)
    vL, vR = nav.pure_pursuit_differential(pose, (-0.2, -0.01), 0.13, 0.148)  # behind: spin
    assert np.isclose(vL + vR, 0.0) and vR < 0


def test_pure_pursuit_ackermann():
    v, s = nav.pure_pursuit_ackermann((0, 0, 0), (0.3, 0.0), 0.13, 0.167, 0.6)
    assert np.isclose(v, 0.13) and s == 0.0
    v, s = nav.pure_pursuit_ackermann((0, 0, 0), (0.0, -0.3), 0.13, 0.167, 0.6)
    assert s == -0.6
    v, s = nav.pure_pursuit_ackermann((0, 0, math.pi / 2), (0.01, 0.3), 0.13, 0.167, 0.6)
    assert -0.6 < s < 0                                          # target slightly to the right


def test_pid_antiwindup_and_saturation():
    g = nav.PidGains(kp=10.0, ki=50.0, kff=0.0)
    st = nav.PidState()
    for _ in range(200):                                         # unreachable reference
        u, st, e = nav.pid_step(st, [100.0, -100.0], [0.0, 0.0], 0.05, g)
    assert np.allclose(u, [100.0, -100.0])
    assert np.all(np.abs(st.integral) < 2.5)                     # integral did not wind up
    u, st2, e = nav.pid_step(st, [0.0, 0.0], [0.0, 0.0], 0.05, g)
    assert np.all(np.abs(u) <= 100.0)
    # unsaturated: PI arithmetic by hand
    st = nav.PidState()
    u, st, e = nav.pid_step(st, [1.0, 2.0], [0.5, 2.5], 0.05, nav.PidGains(kp=2, ki=10, kd=0, kff=1))
    assert np.allclose(e, [0.5, -0.5])
    assert np.allclose(u, [1 + 2 * 0.5 + 10 * 0.025, 2 - 2 * 0.5 - 10 * 0.025])


def test_pid_scalar_matches_vector():
    g = nav.PidGains(kp=6.0, ki=48.0, kd=0.3)
    st = nav.PidState()
    I, ep = [0.0, 0.0], [0.0, 0.0]
    rng = np.random.default_rng(3)
    for _ in range(100):
        ref = rng.normal(0, 8, 2)
        meas = rng.normal(0, 8, 2)
        u, st, e = nav.pid_step(st, ref, meas, 0.05, g)
        for j in range(2):
            uj, I[j], ej = nav.pid_step_scalar(I[j], ep[j], ref[j], meas[j], 0.05, g)
            ep[j] = ej
            assert np.isclose(uj, u[j]) and np.isclose(ej, e[j]) and np.isclose(I[j], st.integral[j])


# ----------------------------------------------------------------------------------------------
# Closed loop: plant + sensor suite + navigator fed with the TRUE pose
# ----------------------------------------------------------------------------------------------

def _closed_loop(mode, path_name, T, seed=1, **nav_kw):
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import LogVectorOutput

    from evloc_drake.models.params import ACKERMANN_NXT
    from evloc_drake.systems.navigation import WaypointNavigator
    from evloc_drake.systems.plants import AckermannPlant, DifferentialPlant
    from evloc_drake.systems.sensors import NxtSensorSuite

    path = nav.make_path(path_name)
    p0 = nav.path_start_pose(path)
    b = DiagramBuilder()
    if mode == "differential":
        plant = b.AddSystem(DifferentialPlant(initial_pose=p0))
        suite = b.AddSystem(NxtSensorSuite(seed=seed))
    else:
        plant = b.AddSystem(AckermannPlant(initial_pose=p0))
        suite = b.AddSystem(NxtSensorSuite(ACKERMANN_NXT, robot="ackermann", seed=seed))
    navigator = b.AddSystem(WaypointNavigator(path, mode=mode, **nav_kw))
    for n in ("state", "wheel_angles", "wheel_accel"):
        b.Connect(plant.GetOutputPort(n), suite.GetInputPort(n))
    b.Connect(plant.GetOutputPort("pose"), navigator.GetInputPort("estimate"))
    b.Connect(suite.GetOutputPort("z_enc"), navigator.GetInputPort("wheel_speed"))
    b.Connect(navigator.GetOutputPort("pwm"), plant.GetInputPort("pwm"))
    lx = LogVectorOutput(plant.GetOutputPort("state"), b, 0.05)
    le = LogVectorOutput(navigator.GetOutputPort("control_error"), b, 0.05)
    lu = LogVectorOutput(navigator.GetOutputPort("pwm"), b, 0.05)
    sim = Simulator(b.Build())
    sim.Initialize()
    sim.AdvanceTo(T)
    ctx = sim.get_context()
    prog = navigator.GetOutputPort("progress").Eval(navigator.GetMyContextFromRoot(ctx))
    return (path, lx.FindLog(ctx).data(), le.FindLog(ctx).data()[0], lu.FindLog(ctx).data(),
            prog[0] / len(path))


def test_differential_follows_square_for_three_laps():
    path, X, err, pwm, laps = _closed_loop("differential", "square", 180.0)
    cte = np.array([nav.cross_track_error(path, X[:2, i]) for i in range(0, X.shape[1], 5)])
    assert cte.max() < 0.08 and cte.mean() < 0.02                  # corners cut by < 8 cm
    assert 2.7 < laps < 3.3                                         # ~1 min per 8 m lap
    assert np.all(np.abs(pwm) <= 100.0)
    assert np.mean(err > 2.0) < 0.05                                # guard rarely trips
    assert X[3, 200:].mean() > 0.11                                 # cruising near v_ref


def test_ackermann_follows_double_square():
    path, X, err, pwm, laps = _closed_loop("ackermann", "double_square", 150.0)
    cte = np.array([nav.cross_track_error(path, X[:2, i]) for i in range(0, X.shape[1], 5)])
    assert cte.max() < 0.12 and cte.mean() < 0.04
    assert laps > 1.8
    assert np.mean(err > 2.0) < 0.1
    assert np.abs(X[4]).max() < 0.05                                # lateral slip stays modest


def test_navigator_is_deterministic_and_validates_mode():
    from evloc_drake.systems.navigation import WaypointNavigator
    a = _closed_loop("differential", "circle", 20.0)
    b = _closed_loop("differential", "circle", 20.0)
    assert np.array_equal(a[1], b[1])
    with pytest.raises(ValueError):
        WaypointNavigator(nav.square(), mode="hovercraft")


# ----------------------------------------------------------------------------------------------
# Look-ahead proportional to speed
# ----------------------------------------------------------------------------------------------

def test_lookahead_distance_keeps_the_shipped_distance_and_scales_with_speed():
    assert nav.lookahead_distance(0.14, 0.15, 1.07) == 0.15          # the shipped diagrams, bit for bit
    assert nav.lookahead_distance(0.07, 0.15, 1.07) == 0.15
    assert nav.lookahead_distance(0.28, 0.15, 1.07) == pytest.approx(0.2996)
    assert nav.lookahead_distance(0.28, 0.15, 0.0) == 0.15           # lookahead_time 0: a fixed distance


def test_fast_robots_do_not_weave_with_the_speed_scaled_lookahead():
    """At 0.28 m/s a fixed 0.15 m look-ahead weaves the differential robot on the straights (yaw-rate
    std 0.76 rad/s, the abrupt-motion guard's |e| > 2 on 52 % of the steps) and the Ackermann cuts 0.41 m
    off the double square; at 1.07 s x v: 0.40 rad/s, 1 %, 0.13 m."""
    L = nav.lookahead_distance(0.28, 0.15, 1.07)
    path, X, err, pwm, laps = _closed_loop("differential", "square", 120.0, v_ref=0.28, lookahead=L)
    assert np.mean(err > 2.0) < 0.05
    assert X[4, 200:].std() < 0.5
    path, X, err, pwm, laps = _closed_loop("ackermann", "double_square", 120.0, v_ref=0.28, lookahead=L)
    cte = np.array([nav.cross_track_error(path, X[:2, i]) for i in range(0, X.shape[1], 5)])
    assert cte.max() < 0.2 and cte.mean() < 0.08


def test_scenario_navigator_uses_the_speed_scaled_lookahead():
    from evloc_drake.scenarios.builder import build_simulation
    from evloc_drake.scenarios.config import Scenario, apply_overrides
    for over, want in ((["navigation.speed=0.28"], 0.2996), (["navigation.speed=0.14"], 0.15),
                       (["navigation.speed=0.28", "navigation.lookahead_time=0"], 0.15)):
        h = build_simulation(apply_overrides(Scenario(duration=1.0), over))
        assert h.systems["navigator"].lookahead == pytest.approx(want, abs=1e-12)
