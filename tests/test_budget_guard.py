"""The budget trigger's turn guard (``trigger.turn_guard``): a due query is held while the robot turns (its
yaw rate times its measured round trip above the camera's heading sigma), for at most a quarter turn swept
and until the query is a quarter token late, and the count and the 60-s window are kept. Known answers on synthetic
turns (the controller alone, the link's rules of tests/test_budget.py)."""
import math

import numpy as np
import pytest

from evloc_drake.estimation.budget import BUDGET_STATE as S
from evloc_drake.estimation.budget import BudgetController

TS = 0.05


def turn_heading(t, start, duration, omega):
    """A turn at ``omega`` rad/s from ``start`` for ``duration`` s, straight before and after."""
    return omega * min(max(t - start, 0.0), duration)


def run_loop(ctl, ra_of, theta_of, duration, delay_ticks=2):
    """The controller with a synthetic R_A (``ra_of(t, t_reset)``) and heading (``theta_of(t)``): a request
    is sent when the trigger asks and none is outstanding, its reply is seen ``delay_ticks`` later (a round
    trip of 0.1 s). Returns (request times, the state after each step)."""
    s = ctl.initial_state()
    seen, t_reset, arrival, sent, states = 0, 0.0, None, [], []
    for k in range(int(round(duration / TS)) + 1):
        t = k * TS
        delivered = arrival is not None and k >= arrival
        if delivered:
            seen, t_reset, arrival = seen + 1, t, None
        request, _, s = ctl.step(s, t, ra_of(t, t_reset), seen, theta_of(t))
        states.append(s)
        if request and arrival is None and not delivered:
            sent.append(t)
            arrival = k + delay_ticks
    return np.array(sent), states


def due_at(t_due):
    """R_A far above any limit at t = 1 s (the first query: it measures the round trip; a controller
    without ``start_due``, whose first query goes when R_A passes ra_lim0) and from ``t_due`` on;
    negligible between, so the second query is due at exactly ``t_due``."""
    return lambda t, t_reset: 1e6 if (1.0 - 1e-9 <= t < 1.05 - 1e-9 or t >= t_due - 1e-9) else 1e-3


def step_at(budget, tokens, delay_ticks=2):
    """The first step at which the bucket holds ``tokens`` after the first query (its reply at 1 s plus the
    round trip leaves -0.5 tokens, then r per second)."""
    r = BudgetController(budget).rate
    return math.ceil((1.0 + delay_ticks * TS + (tokens + 0.5) / r) / TS - 1e-9) * TS


def second_request(budget, t_due, turn_start, turn_length, omega, guard=True, delay_ticks=2):
    ctl = BudgetController(budget, turn_guard=guard, start_due=False)
    sent, _ = run_loop(ctl, due_at(t_due), lambda t: turn_heading(t, turn_start, turn_length, omega), 40.0,
                       delay_ticks)
    assert sent[0] == pytest.approx(1.0)
    return sent[1]


def test_the_steps_when_the_second_query_is_due_and_a_quarter_token_late():
    """B = 4: r = 0.98 x 4 / 60 per s; half a token at 1.1 + 1 / r = 16.41 s (the step 16.45 s), three
    quarters at 1.1 + 1.25 / r = 20.23 s (20.25 s); with a 0.3-s round trip 0.2 s later."""
    assert step_at(4.0, 0.5) == pytest.approx(16.45) and step_at(4.0, 0.75) == pytest.approx(20.25)
    assert step_at(4.0, 0.5, 6) == pytest.approx(16.65) and step_at(4.0, 0.75, 6) == pytest.approx(20.45)


@pytest.mark.parametrize("omega", [1.0, -1.0])
def test_a_query_due_inside_a_turn_is_sent_at_its_end(omega):
    """The query comes due on time at 16.45 s inside a 1-rad/s turn from 15.975 s to 17.175 s (1.2 rad, less
    than a quarter turn): the guard holds it until the first step whose heading change is below
    0.1 rad/s x 0.05 s (0.01 rad over the 0.1-s round trip): at 17.20 s the step still turned 0.025 rad
    (0.5 rad/s), at 17.25 s none. Without the guard it goes at 16.45 s. Either turn direction."""
    assert second_request(4.0, 16.45, 15.975, 1.2, omega, guard=False) == pytest.approx(16.45)
    assert second_request(4.0, 16.45, 15.975, 1.2, omega) == pytest.approx(17.25)


def test_the_guard_holds_a_query_for_at_most_a_quarter_turn():
    """A 5-s turn at 1 rad/s: the hold ends once the yaw rate summed over the held steps reaches pi/2, 0.05
    rad per step, i.e. after 32 steps: at 18.05 s (the turn goes on to 20.975 s)."""
    assert second_request(4.0, 16.45, 15.975, 5.0, 1.0) == pytest.approx(18.05)


def test_the_guard_holds_a_query_until_it_is_a_quarter_token_late_and_a_late_one_not_at_all():
    """A slow 0.3-rad/s turn for 10 s: a quarter turn would take 5.2 s, but the hold ends once the query is
    a quarter of a token (a quarter of the query interval, 3.83 s) late: at 20.25 s. A query already late
    by more (due at 30 s, 0.89 tokens late: its predecessor was held or gated) is not held."""
    assert second_request(4.0, 16.45, 15.975, 10.0, 0.3) == pytest.approx(20.25)
    assert second_request(4.0, 30.0, 29.525, 10.0, 0.3) == pytest.approx(30.0)


def test_a_slow_curve_is_held_only_where_the_round_trip_makes_its_heading_stale():
    """0.09 rad/s x the 0.1-s round trip is 0.009 rad, under the camera's 0.01 rad: sent when due. Over a
    0.3-s round trip it is 0.027 rad: held, until a quarter token late, 20.45 s (a quarter turn would
    take 17 s)."""
    assert second_request(4.0, 16.65, 16.0, 10.0, 0.09) == pytest.approx(16.65)
    assert second_request(4.0, 16.65, 16.0, 10.0, 0.09, delay_ticks=6) == pytest.approx(20.45)


def test_the_held_lateness_is_not_integrated():
    """The second query sent at 17.25 s, once because the guard held it from 16.45 s, once because R_A came
    due only then (no turn): the same tokens, the same R_A seen. The limit is at its ceiling 1e4 after the
    first query (R_A 1e6); the plain query's lateness lowers it by the dual step times k_i times the tokens
    late (0.0617 at the reply, 17.35 s), the held one's does not."""
    ctl = BudgetController(4.0, turn_guard=True, start_due=False)
    held, s_held = run_loop(ctl, due_at(16.45), lambda t: turn_heading(t, 15.975, 1.2, 1.0), 17.4)
    plain, s_plain = run_loop(ctl, due_at(17.25), lambda t: 0.0, 17.4)
    assert held[1] == pytest.approx(17.25) and plain[1] == pytest.approx(17.25)
    top = math.log(1e4)
    late = -0.5 + ctl.rate * (17.35 - 1.1) - 0.5          # tokens past half at the reply
    assert late == pytest.approx(0.0617, abs=1e-4)
    assert s_held[-1][S.mu] == pytest.approx(top)
    assert s_plain[-1][S.mu] == pytest.approx(top - ctl.step_size * ctl.k_i * late)
    assert s_held[-1][S.deferred] == 1 and s_plain[-1][S.deferred] == 0


def test_the_yaw_rate_skips_the_step_of_a_fix_and_wraps():
    """The heading estimate jumps when a fix is applied (not a turn: the rate is kept); across +-pi the
    change is the short way round."""
    ctl = BudgetController(4.0, turn_guard=True)
    s = ctl.initial_state()
    s[S.have_theta], s[S.theta_prev], s[S.omega] = 1.0, 0.2, 0.3
    a = s.copy()
    ctl.update_heading(a, 0.7, TS, new_reply=True)
    assert a[S.omega] == 0.3 and a[S.theta_prev] == 0.7
    ctl.update_heading(a, 0.71, TS, new_reply=False)
    assert a[S.omega] == pytest.approx(0.2)
    b = s.copy()
    b[S.theta_prev] = math.pi - 0.01
    ctl.update_heading(b, -math.pi + 0.04, TS, new_reply=False)
    assert b[S.omega] == pytest.approx(1.0)


def test_the_round_trip_falls_at_once_and_rises_by_a_quarter_at_most_doubling():
    ctl = BudgetController(4.0, turn_guard=True)
    s = ctl.initial_state()
    for sample, expected in ((0.1, 0.1), (0.14, 0.11), (1.5, 0.1375), (0.08, 0.08), (float("nan"), 0.08)):
        ctl.update_round_trip(s, sample)
        assert s[S.rtt] == pytest.approx(expected)


def square_turns(t, period=14.0, length=1.0, omega=1.5):
    """A corner every ``period`` s: ``length`` s at ``omega`` (1.5 rad, the square's in-place turns)."""
    laps, phase = divmod(t, period)
    return (laps * length + min(max(phase - (period - length), 0.0), length)) * omega


def in_turn(t, period=14.0, length=1.0):
    return (t % period) > period - length + 1e-9


@pytest.mark.parametrize("budget", [1.0, 4.0, 8.0])
def test_with_turns_every_query_is_sent_outside_them_and_the_count_and_window_hold(budget):
    """600 s of the R_A ramp of tests/test_budget.py (0.5 at 24 s) with a 1.5-rad/s corner of 1 s every 14 s:
    with the guard no request is sent inside a corner (each held to its end, 1.5 rad < pi/2), the count is
    the unguarded one's (10 B less the 2 % margin, to one query) and never more than ceil(B) in a closed 60 s;
    without it some requests fall inside the corners (1 s of every 14)."""
    c = 0.5 / 24.0 ** 1.5
    ramp = lambda t, t_reset: 0.01 + c * (t - t_reset) ** 1.5
    guarded, states = run_loop(BudgetController(budget, turn_guard=True), ramp, square_turns, 600.0)
    plain, _ = run_loop(BudgetController(budget, turn_guard=False), ramp, square_turns, 600.0)
    assert not any(in_turn(t) for t in guarded)
    assert sum(in_turn(t) for t in plain) >= 1
    assert abs(len(guarded) - len(plain)) <= 1
    assert abs(len(guarded) - 0.98 * 10 * budget) <= 1.5
    most = max(int(np.count_nonzero((guarded >= t - 1e-9) & (guarded <= t + 60.0 + 1e-9))) for t in guarded)
    assert most <= math.ceil(budget)
    assert states[-1][S.deferred] >= 1


def test_turn_sigma_must_be_positive():
    with pytest.raises(ValueError, match="turn_sigma"):
        BudgetController(4.0, turn_sigma=0.0)


def test_in_the_diagram_the_guard_moves_the_fixes_out_of_the_turns():
    """The square at 0.28 m/s with a fixed 0.15 m look-ahead (``navigation.lookahead_time=0``: the robot
    weaves) and the abrupt-motion gate off, B = 4, 200 s, seed 1: the robot's yaw rate swings by about 1 rad/s
    all the time and the fixes of the plain budget trigger turn
    the true heading by more than 3 deg between the camera's capture and the correction in 9 of its 12
    fixes after the first (which the guard cannot hold: no round trip measured yet); with the guard in 2,
    with the same 13 queries, and the RMSE falls from 0.187 to 0.134 m (the first query at the configured
    limit, ``start_due=false``, as when the guard was measured). Fails with the guard not passed from the
    config to the controller, or with the heading read from another field of pose_velocity."""
    from evloc_drake.scenarios.builder import run_scenario
    from evloc_drake.scenarios.config import apply_overrides, load_experiment
    from evloc_drake.systems.ports import REPLY
    base = apply_overrides(load_experiment("diagrams/differential_square_30min.yaml").scenario,
                           ["duration=200", "seed=1", "navigation.speed=0.28", "navigation.lookahead_time=0",
                            "trigger.abrupt_motion=false", "trigger.kind=budget", "trigger.budget_per_min=4", "trigger.start_due=false"])
    out = {}
    for guard in (False, True):
        r = run_scenario(apply_overrides(base, [f"trigger.turn_guard={str(guard).lower()}"]))
        seq = r.replies[:, REPLY.seq]
        first = np.r_[0, np.nonzero(np.diff(seq) > 0)[0] + 1]
        first = first[seq[first] > 0]
        captured = r.replies[first, REPLY.t_capture]
        heading = np.unwrap(r.truth[:, 2])
        fixes = r.event_times()[:captured.size]
        turned = np.degrees(np.abs(np.interp(fixes, r.t, heading) - np.interp(captured, r.t, heading)))
        out[guard] = (r.metrics.global_queries, r.metrics.rmse, int(np.sum(turned[1:] > 3.0)))
    assert out[False][0] == out[True][0] == 13
    assert out[False][2] >= 8 and out[True][2] <= 3
    assert out[False][1] == pytest.approx(0.187, rel=0.15)
    assert out[True][1] == pytest.approx(0.134, rel=0.15)


def _built_turn_guard(overrides):
    """(turn_guard, turn_sigma) of the controller in the estimator built from the square's scenario."""
    from evloc_drake.scenarios.builder import make_estimator
    from evloc_drake.scenarios.config import apply_overrides, load_experiment
    sc = apply_overrides(load_experiment("diagrams/differential_square_30min.yaml").scenario,
                         ["trigger.kind=budget", "trigger.budget_per_min=4"] + overrides)
    ctl = make_estimator(sc)[0].GetSubsystemByName("budget_event").controller
    return ctl.turn_guard, ctl.turn_sigma


@pytest.mark.parametrize("overrides, expected", [
    ([], (True, 0.01)),                                             # the camera's default heading sigma
    (["sensors.camera_noise_theta=0.03"], (True, 0.03)),           # the scenario's camera, not the model's
    (["sensors.camera_noise_theta=0.03", "trigger.turn_sigma=0.02"], (True, 0.02)),    # the user's value
    (["global_sensor=gps"], (True, 0.05)),                          # the GPS's heading sigma at n_ref
    (["global_sensor=none"], (False, 0.01)),                        # no fix, no heading: no guard
])
def test_the_turn_sigma_is_the_scenario_global_sensors_heading_sigma(overrides, expected):
    """``trigger.turn_sigma: 0`` (the default) takes the heading sigma of the scenario's own global sensor:
    ``sensors.camera_noise_theta`` for the camera, GpsConfig.sigma_theta_ref (0.05 rad) for the GPS; no
    global sensor (or a fix without heading, :func:`resolve_turn_sigma` with None) turns the guard off."""
    guard, sigma = _built_turn_guard(overrides)
    assert guard is expected[0]
    assert sigma == pytest.approx(expected[1], rel=1e-12)


def test_resolve_turn_sigma_keeps_a_set_value_and_floors_a_noise_free_sensor():
    from evloc_drake.systems.budget_trigger import MIN_TURN_SIGMA, BudgetEvent, resolve_turn_sigma
    cfg = BudgetEvent(budget_per_min=2.0)
    assert resolve_turn_sigma(cfg, 0.02).turn_sigma == 0.02
    assert resolve_turn_sigma(cfg, 0.0).turn_sigma == MIN_TURN_SIGMA
    assert resolve_turn_sigma(cfg, None).turn_guard is False
    assert resolve_turn_sigma(BudgetEvent(budget_per_min=2.0, turn_sigma=0.04), 0.02).turn_sigma == 0.04


def test_a_registered_global_sensor_gives_the_turn_sigma_through_its_hook():
    """A global sensor registered with ``register_global_sensor``: its kind's ``heading_sigma(scenario)`` is
    the guard's sigma (0.07 rad here), None turns the guard off (a fix without heading); a kind without the
    hook is refused in one line unless ``trigger.turn_sigma`` is set or the guard is off."""
    from evloc_drake.scenarios.config import ConfigError
    from evloc_drake.scenarios.world import GLOBAL_SENSORS, GlobalSensorKind, get_global_sensor, register_global_sensor
    cam = get_global_sensor("camera")
    kinds = {"toy_heading": lambda sc: 0.07, "toy_no_heading": lambda sc: None, "toy_no_hook": None}
    for name, hook in kinds.items():
        register_global_sensor(GlobalSensorKind(name, cam.make, cam.output, cam.layout, heading_sigma=hook))
    try:
        assert _built_turn_guard(["global_sensor=toy_heading"]) == (True, 0.07)
        assert _built_turn_guard(["global_sensor=toy_no_heading"])[0] is False
        with pytest.raises(ConfigError, match="global_sensor=toy_no_hook registers no heading_sigma"):
            _built_turn_guard(["global_sensor=toy_no_hook"])
        assert _built_turn_guard(["global_sensor=toy_no_hook", "trigger.turn_sigma=0.03"]) == (True, 0.03)
        assert _built_turn_guard(["global_sensor=toy_no_hook", "trigger.turn_guard=false"])[0] is False
    finally:
        for name in kinds:
            GLOBAL_SENSORS.pop(name)


def test_an_unresolved_turn_sigma_turns_the_guard_off():
    """``turn_sigma: 0`` built without a scenario (no :func:`resolve_turn_sigma`): no sensor sigma to compare
    with, so no guard (not the camera model's default); a set sigma is used."""
    from evloc_drake.systems.budget_trigger import BudgetEvent
    from evloc_drake.systems.triggers import make_trigger
    assert make_trigger(BudgetEvent(budget_per_min=2.0), robot_area=0.05, Ts=0.05).controller.turn_guard is False
    ctl = make_trigger(BudgetEvent(budget_per_min=2.0, turn_sigma=0.02), robot_area=0.05, Ts=0.05).controller
    assert ctl.turn_guard is True and ctl.turn_sigma == 0.02
