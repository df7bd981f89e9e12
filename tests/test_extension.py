"""Extension points: a new filter is one kernel class plus one ``register_variant``; a new trigger is one
config dataclass, one system and one ``register_trigger``; a new global sensor is one system and one
``register_global_sensor``. Each is run in a diagram built by the builder."""
import math
from dataclasses import dataclass

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantVectorSource

from evloc_drake.estimation.filters import FilterKernel
from evloc_drake.estimation.variants import VariantSpec, register_variant, unregister_variant
from evloc_drake.scenarios.builder import make_estimator, run_scenario
from evloc_drake.scenarios.config import ConfigError, Scenario, apply_overrides, parse_experiment
from evloc_drake.scenarios import config
from evloc_drake.scenarios.world import GLOBAL_SENSORS, GlobalSensorKind, register_global_sensor
from evloc_drake.systems.link import MeasurementLayout
from evloc_drake.systems.ports import FILTER_STATS, LINK_STATS, MEASUREMENT, REPLY
from evloc_drake.systems.triggers import RequestGates, TriggerKind, register_trigger, unregister_trigger

TS = 0.05


# ----------------------------------------------------------------------------- a toy filter

class DeadReckoning:
    """Written to the FilterKernel protocol only (no base class): v, w read from the encoders' z_v,
    Euler pose; a global fix replaces the pose. P is a constant diagonal."""

    n, u_dim, zv_dim = 5, 2, 4
    pose_index = (0, 1, 2)
    uses_encoders_only = False

    def __init__(self, Q=None, R_v=None, R_p=None, P0=None, params=None, Ts=TS):
        self.Ts = Ts
        self.P = np.diag([1e-4, 1e-4, 1e-4, 1e-2, 1e-2])

    def initial_state(self, x0=None, P0=None):
        return np.array(x0, float), self.P.copy()

    def local_step(self, x, P, u, z_v):
        v, w = (z_v[0], z_v[1]) if np.all(np.isfinite(z_v)) else (x[3], x[4])
        th = x[2]
        return np.array([x[0] + self.Ts * v * math.cos(th), x[1] + self.Ts * v * math.sin(th),
                         th + self.Ts * w, v, w]), P

    def global_correct(self, x, P, z_p, R_p=None):
        return np.r_[z_p, x[3:]], P

    def global_correct_simplified(self, x, P, z_p_shifted, P0_p=None):
        return self.global_correct(x, P, z_p_shifted)

    def pose_covariance(self, P):
        return P[:3, :3]

    def velocity_global(self, x):
        return x[3] * math.cos(x[2]), x[3] * math.sin(x[2])


@pytest.fixture
def toy_filter():
    register_variant(VariantSpec("TOY_DR", ("differential",), 0, DeadReckoning, ("8.1", "alg3"),
                                 description="dead reckoning from z_v"))
    yield "TOY_DR"
    unregister_variant("TOY_DR")


def test_toy_filter_follows_the_protocol_and_is_allowed_by_the_config(toy_filter):
    assert isinstance(DeadReckoning(), FilterKernel)
    assert "TOY_DR" in config.FILTER_NAMES
    sc = apply_overrides(Scenario(), [f"filter.name={toy_filter}"])
    assert sc.filter.name == toy_filter
    with pytest.raises(ConfigError, match="robot.kind"):
        apply_overrides(Scenario(), [f"filter.name={toy_filter}", "robot.kind=ackermann"])


def test_toy_filter_estimate_is_the_hand_computed_dead_reckoning(toy_filter):
    """The builder's estimator with constant z_v = [v, w, w, w]: after k local steps from (x0, y0, th0)
    the Euler pose is th_k = th0 + k Ts w, x_k = x0 + Ts v sum_{j<k} cos(th0 + j Ts w) (and sin for y)."""
    sc = apply_overrides(Scenario(), [f"filter.name={toy_filter}", "global_sensor=none", "trigger.kind=none",
                                      "robot.x0=[0.5, -0.2, 0.3]"])
    est, filt = make_estimator(sc)
    b = DiagramBuilder()
    e = b.AddSystem(est)
    v, w = 0.1, 0.4
    for name, value in (("z_v", [v, w, w, w]), ("u", [0.0, 0.0]), ("global_reply", REPLY.zeros())):
        b.Connect(b.AddSystem(ConstantVectorSource(value)).get_output_port(), e.GetInputPort(name))
    d = b.Build()
    sim = Simulator(d)
    sim.AdvanceTo(2.0)
    ctx = e.GetMyContextFromRoot(sim.get_context())
    x = e.GetOutputPort("estimate").Eval(ctx)
    k = int(e.GetOutputPort("stats").Eval(ctx)[FILTER_STATS.local_steps])
    assert k == 40                                    # updates at t = 0, 0.05, ..., 1.95
    th = 0.3 + TS * w * np.arange(k)
    np.testing.assert_allclose(x, [0.5 + TS * v * np.cos(th).sum(), -0.2 + TS * v * np.sin(th).sum(),
                                   0.3 + k * TS * w, v, w], rtol=0, atol=1e-12)
    assert x[2] == pytest.approx(0.3 + 40 * 0.05 * 0.4, abs=1e-12)   # 1.1 rad


def test_toy_filter_in_the_simulated_world_with_global_corrections(toy_filter):
    """In build_simulation's world (NXT encoders, camera, link): a periodic fix every 2 s replaces the
    pose, so the error stays at dead-reckoning-over-2-s size (the local-only run drifts further)."""
    base = [f"filter.name={toy_filter}", "duration=20", "trigger.kind=periodic", "trigger.period=2.0",
            "trigger.abrupt_motion=false"]
    r = run_scenario(apply_overrides(Scenario(), base))
    assert r.stats[-1, FILTER_STATS.global_corrections] == r.link[-1, LINK_STATS.delivered] == 10
    assert r.stats[-1, FILTER_STATS.rejected_z_v] == 0
    err = np.hypot(*(r.estimate[:, :2] - r.truth[:, :2]).T)
    local = run_scenario(apply_overrides(Scenario(), base + ["trigger.kind=none"]))
    err_local = np.hypot(*(local.estimate[:, :2] - local.truth[:, :2]).T)
    assert err.max() < 0.05 and err_local[-1] > 2 * err[-1]


# ----------------------------------------------------------------------------- a toy trigger

@dataclass
class StepCountEvent(RequestGates):
    """Request every ``every``-th local step of the filter (read from its ``stats`` port)."""
    kind: str = "step_count"
    every: int = 40


class StepCountTrigger(LeafSystem):
    def __init__(self, every):
        super().__init__()
        self.every = every
        self._stats = self.DeclareVectorInputPort("stats", FILTER_STATS.size)   # wired by name
        self.DeclareVectorOutputPort("request", 1, self._calc)

    def _calc(self, context, out):
        k = self._stats.Eval(context)[FILTER_STATS.local_steps]
        out.SetAtIndex(0, 1.0 if k > 0 and k % self.every == 0 else 0.0)


@pytest.fixture
def toy_trigger():
    register_trigger(TriggerKind("step_count", StepCountEvent,
                                 lambda c, robot_area, Ts: StepCountTrigger(c.every), {"every": (1, 10**6, True)}))
    yield "step_count"
    unregister_trigger("step_count")


def test_toy_trigger_fires_at_the_known_steps(toy_trigger):
    """every = 40: the filter has made k updates by t = k Ts, so requests start at t = 2, 4, 6, 8 s
    (9-s run); each reply's t_reply - T_ss is its request time, the instant of the estimate the request
    was decided on (2 Ts before the link's tick, systems/timed_link.py)."""
    sc = apply_overrides(Scenario(), ["duration=9", "trigger.kind=step_count", "trigger.every=40",
                                      "trigger.abrupt_motion=false"])
    assert type(sc.trigger) is StepCountEvent and sc.trigger.every == 40
    r = run_scenario(sc)
    assert r.link[-1, LINK_STATS.requests] == 4
    seq = r.replies[:, REPLY.seq]
    first = np.r_[0, np.nonzero(np.diff(seq) > 0)[0] + 1]
    first = first[seq[first] > 0]
    t_request = r.replies[first, REPLY.t_reply] - r.replies[first, REPLY.T_ss]
    np.testing.assert_allclose(t_request, np.array([2.0, 4.0, 6.0, 8.0]) - 2 * 0.05, atol=1e-9)
    assert r.stats[-1, FILTER_STATS.global_corrections] == 4


def test_toy_trigger_loads_from_yaml_and_rejects_bad_values(toy_trigger):
    exp = parse_experiment("scenario: {trigger: {kind: step_count, every: 10}}")
    assert exp.scenario.trigger == StepCountEvent(every=10)
    exp = parse_experiment("scenario: {trigger: !StepCountEvent {every: 7, abrupt_motion: false}}")
    assert exp.scenario.trigger == StepCountEvent(every=7, abrupt_motion=False)
    with pytest.raises(ConfigError, match="trigger.every"):
        apply_overrides(Scenario(), ["trigger.kind=step_count", "trigger.every=0"])
    with pytest.raises(ConfigError, match="belongs to trigger.kind=step_count"):
        apply_overrides(Scenario(), ["trigger.every=3"])


# ----------------------------------------------------------------------------- a toy global sensor

class OracleSensor(LeafSystem):
    """The true pose, noise-free, in the generic MEASUREMENT layout with a fixed covariance."""

    R = (4e-6, 9e-6, 1e-6)

    def __init__(self):
        super().__init__()
        self._pose = self.DeclareVectorInputPort("true_pose", 3)
        self.DeclareVectorOutputPort("measurement", MEASUREMENT.size, self._calc,
                                     prerequisites_of_calc={self.time_ticket(), self.all_input_ports_ticket()})

    def _calc(self, context, out):
        m = MEASUREMENT.zeros()
        m[MEASUREMENT.span("x", "theta")] = self._pose.Eval(context)
        m[MEASUREMENT.valid] = 1.0
        m[MEASUREMENT.t_capture] = context.get_time()
        m[MEASUREMENT.span("R_xx", "R_tt")] = self.R
        out.SetFromVector(m)


@pytest.fixture
def toy_sensor():
    register_global_sensor(GlobalSensorKind("oracle", lambda sc: OracleSensor(), "measurement",
                                            MeasurementLayout.generic))
    yield "oracle"
    GLOBAL_SENSORS.pop("oracle")


def test_toy_global_sensor_reaches_the_filter_through_its_layout(toy_sensor):
    # thesis profile: no innovation gate (this sensor is sampled when the request is sent, so under the
    # default profile's gate its 2-3 mm covariance refuses fixes a round trip old)
    r = run_scenario(apply_overrides(Scenario(), ["global_sensor=oracle", "duration=30", "trigger.kind=periodic",
                                                  "trigger.period=2.0", "trigger.abrupt_motion=false",
                                                  "profile=thesis"]))
    corr = np.nonzero(np.diff(r.stats[:, FILTER_STATS.global_corrections]) > 0)[0] + 1
    assert len(corr) == r.link[-1, LINK_STATS.delivered] == 15
    np.testing.assert_array_equal(r.replies[corr][:, REPLY.span("R_xx", "R_tt")], np.tile(OracleSensor.R, (len(corr), 1)))
    assert np.all(r.replies[corr, REPLY.valid] == 1.0) and np.all(r.replies[corr, REPLY.T_cam] == 0.0)
    with pytest.raises(ConfigError, match="oracle"):
        apply_overrides(Scenario(), ["global_sensor=oracl"])
