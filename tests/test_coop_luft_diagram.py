"""coop.fusion: luft in the group diagram (systems.group + estimation.luft_exchange)."""
import math

import numpy as np
import pytest

from evloc_drake.estimation import fusion_luft as fl
from evloc_drake.estimation import luft_exchange as lx
from evloc_drake.estimation import luft_group as lg
from evloc_drake.estimation import messages as mg
from evloc_drake.estimation import cooperative as co
from evloc_drake.estimation.coop_agent import CoopAgent
from evloc_drake.models import group as gm
from evloc_drake.scenarios.coop import apply_coop_overrides, load_coop_experiment, run_coop
from evloc_drake.validation import ConfigError

COOP5 = "diagrams/coop5_linear.yaml"


def _pair_with_history():
    """Two limited robots that exchanged once (robot 1 fused robot 0's message) and then moved: a
    non-zero cross-covariance, held as sigma_10 (robot 1) times sigma_01 (robot 0)."""
    r0 = fl.LuftRobot(0, [1.0, 1.0, 0.1], np.diag([0.04, 0.03, 0.01]), bound_third_party=True)
    r1 = fl.LuftRobot(1, [2.1, 1.2, 3.0], np.diag([0.09, 0.05, 0.02]), bound_third_party=True)
    m = r0.outgoing(1)
    z = fl.range_bearing_rows(r1.x, r0.pose(), 1.05, 2.9, 0.05**2, 0.02**2)
    assert r1.receive(m, r0.pose(), r0.pose_cov(), z)[0] == fl.OK
    F = np.array([[1.0, 0.0, -0.02], [0.0, 1.0, 0.03], [0.0, 0.0, 1.0]])
    for r in (r0, r1):
        r.predict(F, 1e-4 * np.eye(3), F @ r.x)
    C = r1.factors[0].sigma @ r0.factors[1].sigma.T
    assert np.abs(C).max() > 1e-3                      # the test needs a cross term to matter
    return r0, r1


def test_one_diagram_exchange_is_one_luft_pair_update():
    """Robot 0's message delivered to robot 1 in the diagram = LuftRobot.receive on the message's
    contents (float32 as on the wire) with robot 1's own detection, then the prediction (to 1e-12)."""
    from pydrake.systems.analysis import Simulator
    from evloc_drake.systems.group import CooperativeEstimators, GroupSpec, STAT_FIELDS
    spec = GroupSpec(x0=np.array([[1.0, 1.0, 0.1], [2.1, 1.2, 3.0]]), advanced=np.array([False, False]),
                     detection_range=np.array([1.5, 1.5]), method="tcla", fusion="luft", luft_second_order=True)
    est = CooperativeEstimators(spec)
    ctx = est.CreateDefaultContext()
    r0, r1 = _pair_with_history()
    S = ctx.get_mutable_abstract_state(0).get_mutable_value()
    tc = co.TriggerConfig(ra_lim=spec.ra_lim, robot_area=spec.robot_area)
    a0 = CoopAgent(0, [0, 1], tc, fusion="luft", luft_bound=True)
    a1 = CoopAgent(1, [0, 1], tc, fusion="luft", luft_bound=True)
    l0 = lx.copy_robot(r0)
    raw = a0.message(mg.REQUEST, 1, 0.0, r0.pose(), r0.pose_cov(), np.zeros(3), factor=l0.outgoing(1))
    assert len(raw) == 147                             # robot 0 has handed sigma_01 over
    S.agents = [a0, a1]
    S.luft = [l0, lx.copy_robot(r1)]
    S.x = np.array([r0.x, r1.x])
    S.P = np.array([r0.P, r1.P])
    rho, phi = 1.07, 2.95                              # robot 1's own detection of robot 0 at t = 0
    det = np.full((2, 2, 2), np.nan)
    det[0, 1, 0], det[1, 1, 0] = rho, phi
    X = np.zeros((2, 5))
    X[:, :3] = S.x
    est.GetInputPort("true_state").FixValue(ctx, X.ravel())
    est.GetInputPort("odometry").FixValue(ctx, np.zeros(4))
    est.GetInputPort("detections").FixValue(ctx, det.ravel())
    est.GetInputPort("inbox").FixValue(ctx, [(0, 1, raw)])
    sim = Simulator(est, ctx)
    sim.Initialize()
    sim.AdvanceTo(0.5 * spec.Ts)                       # the event at t = 0 only
    out = ctx.get_abstract_state(0).get_value()
    stats = est.GetOutputPort("stats").Eval(ctx).reshape(2, len(STAT_FIELDS))
    assert stats[1, STAT_FIELDS.index("updates")] == 1
    assert not est.GetOutputPort("outbox").Eval(ctx)   # step 0 is robot 0's turn: robot 1 does not reply

    # the same directly: decoded message (float32), one pairwise update, the prediction with v = w = 0
    ref = lx.copy_robot(r1)
    m = mg.decode(raw[:mg.WIRE_SIZE])
    fm = fl.FactorMessage.unpack(raw[mg.WIRE_SIZE:], 0, 1)
    assert np.abs(fm.sigma - r0.factors[1].sigma).max() < 1e-6   # what was sent: float32 of sigma_01

    def rows(x_own, x_peer):
        return fl.range_bearing_rows(x_own, x_peer, rho, phi, spec.sigma_rho**2, spec.sigma_phi**2)
    st, _ = ref.receive(fm, m.pose, m.P, [rows(ref.x, m.pose)], relinearize=[rows], iterations=5,
                        second_order=[lg.observer_second_order])
    assert st == fl.OK
    _, Q = gm.odometry_predict(ref.x[None], np.zeros((1, 3, 3)), np.zeros(1), np.zeros(1), spec.Ts, spec.a_v,
                               spec.b_v, spec.a_w, spec.b_w, spec.q_p)
    ref.predict(np.eye(3), Q[0], ref.x.copy())
    got = out.luft[1]
    assert np.abs(got.x - ref.x).max() < 1e-12
    assert np.abs(got.P - ref.P).max() < 1e-12
    assert np.abs(got.factors[0].sigma - ref.factors[0].sigma).max() < 1e-12
    assert np.abs(out.x[1] - ref.x).max() < 1e-12 and np.abs(out.P[1] - ref.P).max() < 1e-12
    # the second-order noise is in it (coop.luft_second_order: true, the numpy loop's default): first order differs
    first = lx.copy_robot(r1)
    first.receive(fm, m.pose, m.P, [rows(first.x, m.pose)], relinearize=[rows], iterations=5)
    assert np.abs(first.P - (ref.P - Q[0])).max() > 1e-6
    # the update moved robot 1 by more than the tolerance, and the cross term changed it
    assert np.abs(ref.x - r1.x).max() > 1e-3
    no_cross = lx.copy_robot(r1)
    no_cross.factors.clear()
    no_cross.receive(fl.FactorMessage(0, 1, None, -1, -1, 0, -1), m.pose, m.P, [rows(no_cross.x, m.pose)],
                     relinearize=[rows], iterations=5, second_order=[lg.observer_second_order])
    assert np.abs(no_cross.P - (ref.P - Q[0])).max() > 1e-4


def _coop5(sets, duration=60.0):
    exp = load_coop_experiment(COOP5)
    return apply_coop_overrides(exp.scenario, list(sets) + [f"duration={duration}"])


def test_no_factor_is_refused_without_loss_and_message_size():
    """With delivery within a step the pairs' turns keep every factor pairing: nothing refused.  Each
    message is 79 + 44 (+ 24 with the bound) bytes."""
    r = run_coop(_coop5(["coop.method=tcla", "coop.fusion=luft"]))
    assert r.stats["refused_factor"].sum() == 0 and r.stats["factor_reset"].sum() == 0
    assert r.stats["updates"][1:].min() > 50
    assert r.bytes_sent.sum() == 147 * r.sent.sum()
    r = run_coop(_coop5(["coop.method=tcla", "coop.fusion=luft", "coop.luft_third_party=luft"], 40.0))
    assert r.sent.sum() > 0 and r.bytes_sent.sum() == 123 * r.sent.sum()


def test_lost_messages_and_a_restart_are_refused_and_counted_and_the_others_go_on():
    """A lost message leaves a factor unpaired (refused, counted, covariances inflated); a restarted robot's
    peers drop its old factors (counted); every limited robot keeps fusing and stays consistent."""
    from pydrake.systems.analysis import Simulator
    from evloc_drake.scenarios.coop.diagram import build_coop_diagram
    from evloc_drake.systems.group import STAT_FIELDS
    sc = _coop5(["coop.method=tcla", "coop.fusion=luft", "network.loss=0.1"], 60.0)
    diagram, parts = build_coop_diagram(sc, keep_entries=False)
    sim = Simulator(diagram)
    sim.Initialize()
    sim.AdvanceTo(30.0)
    est = parts["estimators"]
    ectx = est.GetMyContextFromRoot(sim.get_mutable_context())
    k = len(STAT_FIELDS)
    before = est.GetOutputPort("stats").Eval(ectx).reshape(5, k).copy()
    S = ectx.get_mutable_abstract_state(0).get_mutable_value()
    S.own()
    S.luft[2].restart(S.x[2], np.diag(parts["spec"].P0))   # robot 3 reboots: fresh prior, new epoch
    S.P[2] = S.luft[2].P
    sim.AdvanceTo(60.0)
    after = est.GetOutputPort("stats").Eval(ectx).reshape(5, k)
    col = STAT_FIELDS.index
    assert before[:, col("refused_factor")].sum() > 0                       # losses: refused and counted
    assert after[:, col("factor_reset")].sum() >= 1                         # the restart: counted
    assert (after[1:, col("updates")] - before[1:, col("updates")]).min() > 20   # everyone goes on
    S = ectx.get_abstract_state(0).get_value()
    assert all(np.all(np.linalg.eigvalsh(S.P[i]) > 0) for i in range(1, 5))


def test_coop5_short_run_nees_band():
    """coop5 seed 1, 300 s.  TCLA-luft consistent at TCLA's accuracy: NEES 1.95, RMSE 0.477 m (thesis TCLA
    there: NEES 9.5, 0.458 m; with the factors ignored, C = 0: NEES 6.1).  ECLA-luft: NEES 1.27, RMSE 0.534 m,
    336 messages (without the no-gain hold-off two robots ask each other at every round trip: 2164 in 400 s)."""
    t = run_coop(_coop5(["coop.method=tcla", "coop.fusion=luft"], 300.0)).group()
    assert 1.2 < t["nees"] < 3.0 and 0.38 < t["rmse"] < 0.58
    e = run_coop(_coop5(["coop.method=ecla", "coop.fusion=luft"], 300.0)).group()
    assert 0.8 < e["nees"] < 2.0 and 0.40 < e["rmse"] < 0.65
    assert 200 < e["messages"] < 600 and e["messages"] < 0.1 * t["messages"]


def test_config_errors():
    with pytest.raises(ConfigError, match="latency"):
        _coop5(["coop.fusion=luft", "network.latency=0.08"])
    with pytest.raises(ConfigError, match="altruistic"):
        _coop5(["coop.fusion=luft", "coop.altruistic=true"])
    with pytest.raises(ConfigError, match="network.jitter"):
        _coop5(["coop.fusion=luft", "network.jitter=0.01"])
    with pytest.raises(ConfigError, match="luft_third_party"):
        _coop5(["coop.fusion=luft", "coop.luft_third_party=exact"])


def test_a_thesis_format_message_is_refused_by_a_luft_agent():
    a = CoopAgent(1, [0, 1], co.TriggerConfig(), fusion="luft", luft_bound=False)
    raw = mg.encode(mg.CoopMessage(mg.REQUEST, 0, 1, 1, 0.0, np.zeros(3), np.eye(3)))
    reason, m, f = a.accept_luft(raw, 0.0)
    assert reason == mg.Reason.BAD_FORMAT and m is None and a.validator.counts[mg.Reason.BAD_FORMAT] == 1
    with pytest.raises(ValueError, match="luft"):
        a.fuse(np.zeros(3), np.eye(3), np.zeros(2), np.eye(2, 3), np.eye(2))
    assert math.isfinite(lx.wire_size(True)) and lx.wire_size(True) == 147 and lx.wire_size(False) == 123
