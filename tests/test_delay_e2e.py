"""End to end: delay handling at a known latency, the (8.2) event estimate, and kidnap recovery."""
import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from evloc_drake.scenarios.builder import build_simulation, run_scenario
from evloc_drake.scenarios.config import Scenario, apply_overrides
from evloc_drake.systems.ports import FILTER_STATS

V = 0.14
# a 30 m square: the first 40 s are a straight line at constant speed; a fix every 2 s over a
# 0.3 s one-way link without jitter (known latency)
STRAIGHT = ["duration=40", "seed=3", "navigation.path=square", "navigation.size=30", "navigation.origin=[0, 0]",
            f"navigation.speed={V}", "link.latency=0.3", "link.jitter=0.0", "trigger.kind=periodic",
            "trigger.period=2.0", "trigger.abrupt_motion=false", "profile=thesis"]


def _errors_after_fixes(sets):
    r = run_scenario(apply_overrides(Scenario(), STRAIGHT + sets))
    c = r.stats[:, FILTER_STATS.global_corrections]
    idx = np.nonzero(np.diff(c) > 0)[0] + 1
    idx = idx[r.t[idx] > 10.0]                       # past the start transient
    e = np.hypot(*(r.estimate[idx, :2] - r.truth[idx, :2]).T)
    return r, e


@pytest.mark.parametrize("mode, limit", [("none", None), ("thesis", 0.015), ("history", 0.012),
                                         ("timestamped", 0.015)])
def test_known_latency_straight_line_needs_compensation(mode, limit):
    r, e = _errors_after_fixes(["filter.correction=kalman", f"filter.delay_compensation={mode}"])
    assert len(e) >= 10
    if limit is None:
        # uncompensated, every fix puts the estimate V * age behind: 0.14 m/s * ~0.39 s = 5.5 cm
        assert np.median(e) > 0.035
        assert np.median(e) == pytest.approx(V * (0.3 + 0.05 + 1 / 60 + 0.002), rel=0.3)
    else:
        assert np.median(e) < limit, np.median(e)


def test_simplified_correction_uses_the_estimate_stored_at_the_event():
    """(8.2) moves x_ev (the estimate when the request left) by V dT to the capture instant; with the
    current estimate instead of x_ev, or dT = 0, the fix lands 3-9 cm off."""
    _, e = _errors_after_fixes(["filter.correction=simplified", "filter.delay_compensation=thesis"])
    assert len(e) >= 10 and np.median(e) < 0.015, np.median(e)
    _, e_h = _errors_after_fixes(["filter.correction=simplified", "filter.delay_compensation=history"])
    assert np.median(e_h) < 0.012


def test_kidnapped_robot_is_gated_then_relocalised():
    sets = ["duration=60", "seed=2", "profile=default", "trigger.kind=periodic", "trigger.period=1.0",
            "filter.gate_recover_after=3"]
    sc = apply_overrides(Scenario(), sets)
    h = build_simulation(sc)
    sim = Simulator(h.diagram)
    sim.Initialize()
    t_k = 30.5                                      # between two requests: the link is silent
    sim.AdvanceTo(t_k)
    plant = h.systems["plant"]
    pctx = plant.GetMyMutableContextFromRoot(sim.get_mutable_context())
    for i in (0, 1):                                # state [x, y, theta, v, w] and pose: carried 1 m in y
        v = pctx.get_discrete_state(i).get_value().copy()
        v[1] += 1.0
        pctx.get_mutable_discrete_state(i).SetFromVector(v)
    with pytest.warns(UserWarning, match="kidnap"):
        sim.AdvanceTo(sc.duration)
    ctx = sim.get_context()
    st = h.loggers["stats"].FindLog(ctx).data().T
    t = h.loggers["stats"].FindLog(ctx).sample_times()
    tr = h.loggers["truth"].FindLog(ctx).data().T
    es = h.loggers["estimate"].FindLog(ctx).data().T
    e = np.hypot(*(es[:, :2] - tr[:, :2]).T)
    assert st[-1, FILTER_STATS.reinit] == 1
    assert st[-1, FILTER_STATS.gated] >= 2                     # the first fixes after the kidnap were refused
    t_gate = t[np.argmax(st[:, FILTER_STATS.gated] > 0)]
    t_reinit = t[np.argmax(st[:, FILTER_STATS.reinit] > 0)]
    assert t_k < t_gate < t_reinit <= t_gate + 5.0
    # before: fine; right after the kidnap: ~1 m off; within 5 s of the first refused fix: back
    assert e[(t > 20) & (t < t_k)].max() < 0.05
    assert e[(t > t_k + 0.2) & (t < t_gate)].min() > 0.9
    after = (t > t_reinit + 0.5)
    assert e[after].max() < 0.05
