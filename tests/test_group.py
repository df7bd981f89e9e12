"""Group simulation: vectorised plant, behaviours, network, agents, bad input, dropout, short coop5 run."""
import math

import numpy as np
import pytest

from evloc_drake.estimation import cooperative as co
from evloc_drake.estimation import messages as mg
from evloc_drake.models import differential, group as gm, motor
from evloc_drake.models.params import DIFFERENTIAL_NXT, NXT_MOTOR
from evloc_drake.scenarios import coop
from evloc_drake.scenarios.config import ConfigError

COOP5 = "diagrams/coop5_linear.yaml"


def _coop5(over=()):
    from pathlib import Path
    exp = coop.load_coop_experiment(Path(__file__).resolve().parent.parent / COOP5)
    return coop.apply_coop_overrides(exp.scenario, list(over))


# --- plant ------------------------------------------------------------------------------------------

def test_group_step_matches_scalar_models_for_one_robot():
    X = np.array([[1.0, 2.0, 0.3, 0.12, 0.2]])
    A = np.array([[0.5, -0.2]])
    Vp = np.array([[30.0, 35.0]])
    V = np.array([[32.0, 31.0]])
    Xn, An, u = gm.group_step(X, A, V, Vp)
    a_w = motor.motor_accel_step(A[0], V[0], Vp[0], 0.05, NXT_MOTOR)          # (3.57)
    r = DIFFERENTIAL_NXT.wheel_radius
    a, alpha = differential.accel_three_particle(r * a_w[0], r * a_w[1], DIFFERENTIAL_NXT.lambda_a,
                                                 DIFFERENTIAL_NXT.lambda_alpha_gamma)      # (3.34)
    ref = differential.global5_step(X[0], (a, alpha), 0.05)                   # (3.24)
    np.testing.assert_allclose(An[0], a_w, atol=1e-12)
    np.testing.assert_allclose(u[0], [a, alpha], atol=1e-12)
    np.testing.assert_allclose(Xn[0], ref, atol=1e-12)
    # hand check of (3.57) at 50 ms: a_k = 1.033 (V_k - V_k-1) + 0.6671 a_k-1
    assert a_w[0] == pytest.approx(1.0332 * 2.0 + 0.6671 * 0.5, abs=2e-3)


def test_vectorised_step_equals_per_robot_steps():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(4, 5))
    A = rng.normal(size=(4, 2))
    V, Vp = rng.uniform(-50, 50, size=(2, 4, 2))
    Xn, An, _ = gm.group_step(X, A, V, Vp)
    for i in range(4):
        Xi, Ai, _ = gm.group_step(X[i:i + 1], A[i:i + 1], V[i:i + 1], Vp[i:i + 1])
        np.testing.assert_allclose(Xn[i], Xi[0])


def test_pwm_feedforward_reaches_the_commanded_speed():
    X = np.zeros((1, 5))
    A = np.zeros((1, 2))
    Vp = np.zeros((1, 2))
    for _ in range(100):
        V = gm.pwm_for(np.array([0.15]), np.array([0.3]), X)
        X, A, _ = gm.group_step(X, A, V, Vp)
        Vp = V
    assert X[0, 3] == pytest.approx(0.15, abs=1e-3)
    assert X[0, 4] == pytest.approx(0.3, abs=1e-3)


def test_vectorised_odometry_prediction_equals_OdometryEKF():
    ekf = co.OdometryEKF(a_v=0.2, b_v=0.01, a_w=0.1, b_w=0.035, q_p=(1e-6, 2e-6, 3e-6))
    rng = np.random.default_rng(1)
    x = rng.normal(size=(3, 3))
    L = rng.normal(size=(3, 3, 3))
    P = L @ L.transpose(0, 2, 1)
    v = np.array([0.1, -0.2, 0.0])
    w = np.array([0.3, 0.0, -1.0])
    xn, Pn = gm.odometry_predict(x, P, v, w, 0.05, ekf.a_v, ekf.b_v, ekf.a_w, ekf.b_w, ekf.q_p)
    for i in range(3):
        xr, Pr = ekf.predict(x[i], P[i], v[i], w[i], 0.05)
        np.testing.assert_allclose(xn[i], xr, atol=1e-12)
        np.testing.assert_allclose(Pn[i], Pr, atol=1e-12)


def test_relative_detections_within_D_r_only():
    P3 = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, math.pi / 2], [3.0, 0.0, 0.0]])
    rho, phi = gm.relative_detections(P3, np.array([1.5, 2.5, 1.5]), 0.0, 0.0)
    assert rho[0, 1] == pytest.approx(1.0) and phi[0, 1] == pytest.approx(0.0)
    assert phi[1, 0] == pytest.approx(math.pi / 2)      # robot 0 is to robot 1's left... (ccw from pi/2)
    assert math.isnan(rho[0, 2]) and rho[1, 2] == pytest.approx(2.0)   # D_r per robot: one-way detection
    assert math.isnan(rho[2, 1]) and math.isnan(rho[0, 0])


def test_braitenberg_keeps_robots_inside_the_arena():
    L = 6.0
    N = 8
    rng = np.random.default_rng(3)
    X = np.zeros((N, 5))
    X[:, :2] = rng.uniform(1.0, 5.0, size=(N, 2))
    X[:, 2] = rng.uniform(-math.pi, math.pi, N)
    A = np.zeros((N, 2))
    Vp = np.zeros((N, 2))
    b = gm.BraitenbergBehaviour(arena=L, speed=np.full(N, 0.2))
    turn = np.zeros(N)
    contacts = 0
    lo, hi = np.inf, -np.inf
    for _ in range(6000):                                       # 5 min
        v, w, turn = b.command(X, np.zeros(N), turn)
        V = gm.pwm_for(v, w, X)
        X, A, _ = gm.group_step(X, A, V, Vp)
        Vp = V
        X, hit = gm.clamp_to_arena(X, L, b.body_radius)
        contacts += int(hit.sum())
        lo, hi = min(lo, X[:, :2].min()), max(hi, X[:, :2].max())
    assert contacts == 0
    assert lo > b.body_radius and hi < L - b.body_radius
    assert np.all(np.hypot(*(X[:, :2] - X[:, :2].mean(0)).T) > 0)          # they moved apart


# --- network, agents, bad input ----------------------------------------------------------------------

def _two_robot_scenario(**kw):
    sc = coop.CoopScenario(
        name="pair", duration=kw.pop("duration", 20.0), arena=10.0, detection_range=1.5, log_period=0.05,
        behaviour=coop.CoopBehaviour(kind="linear", speed=0.1),
        robots=[coop.CoopRobot(x0=[4.0, 5.0, 0.0], goal=[6.0, 5.0], advanced=True),
                coop.CoopRobot(x0=[5.0, 5.5, 0.0], goal=[7.0, 5.5])])
    sc.coop.method = kw.pop("method", "ecla")
    sc.coop.ra_lim = kw.pop("ra_lim", 0.05)
    for k, v in kw.items():
        setattr(sc, k, v)
    return sc


def test_network_delivers_only_within_C_r_and_logs_sent_and_received():
    # two robots 1 m apart (within D_r and C_r): messages flow; log counts sent + received per robot
    r = coop.run_coop(_two_robot_scenario(method="tcla"), keep_entries=True)
    assert r.total_messages > 0
    assert r.sent.sum() == r.received.sum() + r.lost
    e = r.entries
    assert set(np.unique(e[:, 2])) == {0.0, 1.0}
    assert np.all(e[:, 5] == mg.WIRE_SIZE)
    np.testing.assert_array_equal(r.messages, r.sent + r.received)
    # the config refuses C_r < D_r (principle 4)
    sc = _two_robot_scenario(method="tcla")
    sc.network.comm_range = 1.2
    with pytest.raises(ConfigError, match="comm_range"):
        coop.run_coop(sc)


def test_network_range_check_drops_messages_beyond_C_r():
    from evloc_drake.systems.group import Network
    sc = _two_robot_scenario()
    spec = coop.make_spec(sc)
    spec.comm_range = 0.5
    net = Network(spec)
    ctx = net.CreateDefaultContext()
    raw = mg.encode(mg.CoopMessage(mg.REQUEST, 1, 0, 1, 0.0, np.zeros(3), np.eye(3)))
    net.GetInputPort("outbox").FixValue(ctx, [(0.0, 1, 0, mg.REQUEST, raw)])
    net.GetInputPort("true_pose").FixValue(ctx, np.array([0, 0, 0, 1.0, 0, 0]))
    ctx.SetTime(0.05)
    assert net.GetOutputPort("inbox").Eval(ctx) == []
    net.GetInputPort("true_pose").FixValue(ctx, np.array([0, 0, 0, 0.4, 0, 0]))
    assert net.GetOutputPort("inbox").Eval(ctx) == [(1, 0, raw)]


@pytest.mark.parametrize("kind,col", [("nan", "refused_nan"), ("unknown_sender", "refused_unknown"),
                                      ("duplicate", "refused_duplicate"), ("stale", "refused_stale"),
                                      ("beyond_dr", "refused_range"), ("sensor_beyond_dr", "sensor_refused")])
def test_every_bad_input_is_refused_and_counted_and_the_robot_continues(kind, col):
    sc = _two_robot_scenario(method="tcla", duration=10.0)
    sc.faults = [coop.CoopFault(t=3.0, kind=kind, robot=2, peer=1)]
    r = coop.run_coop(sc)
    assert r.stats[col][1] == 1
    ok = coop.run_coop(_two_robot_scenario(method="tcla", duration=10.0))
    assert ok.stats[col].sum() == 0
    # the robot kept exchanging and fusing after the fault
    assert r.stats["updates"][1] >= ok.stats["updates"][1] - 2
    assert np.all(np.isfinite(r.P)) and np.all(np.isfinite(r.est))


def test_dropout_does_not_stall_the_others():
    base = _coop5(["duration=100", "coop.method=ecla"])
    drop = _coop5(["duration=100", "coop.method=ecla", "robots[1].dropout_time=20"])
    r0 = coop.run_coop(base, keep_entries=True)
    r1 = coop.run_coop(drop, keep_entries=True)
    e = r1.entries
    late = e[e[:, 0] > 21.0]
    # robot 2 (index 1) neither sends nor receives after dropping out; the others keep exchanging
    assert not np.any((late[:, 1] == 1) & (late[:, 2] == 1))
    assert np.any((late[:, 1] != 1) & (late[:, 2] == 1))
    assert r1.stats["updates"][[2, 3, 4]].sum() > 0
    assert np.all(np.isfinite(r1.P))
    assert r1.lost_by_reason["dropout"] >= 0
    assert r0.total_messages > 0


def test_rerun_from_fresh_context_is_identical():
    sc = _two_robot_scenario(duration=8.0)
    a = coop.run_coop(sc)
    b = coop.run_coop(sc)
    np.testing.assert_array_equal(a.est, b.est)
    np.testing.assert_array_equal(a.messages, b.messages)


def test_message_log_is_state_of_its_context_not_of_the_system():
    """Two simulations of one diagram, each from a fresh context, keep separate message logs (the log is
    the network's state, read on its output ports), so the first run's record survives the second."""
    from pydrake.systems.analysis import Simulator
    sc = _two_robot_scenario(method="tcla", duration=4.0)
    sc.network.loss = 0.2
    diagram, parts = coop.build_coop_diagram(sc, keep_entries=True)
    net = parts["network"]
    sims = [Simulator(diagram) for _ in range(2)]
    sims[0].AdvanceTo(4.0)
    ctx0 = net.GetMyContextFromRoot(sims[0].get_context())
    log0 = net.message_log(ctx0)
    n0, lost0 = log0.total_messages, dict(net.lost_by_reason(ctx0))
    assert n0 > 0 and lost0["loss"] > 0 and log0.lost == sum(lost0.values())
    assert len(log0.entries) == log0.unique_sent + sum(log0.received.values())
    sims[1].AdvanceTo(2.0)                 # a second, shorter run of the same systems
    ctx1 = net.GetMyContextFromRoot(sims[1].get_context())
    assert 0 < net.message_log(ctx1).total_messages < n0
    assert net.message_log(ctx0).total_messages == n0 and net.lost_by_reason(ctx0) == lost0
    # the tx entries are the sender's counts, the rx entries the receiver's
    tx = [e for e in log0.entries if e.direction == "tx"]
    assert len(tx) == log0.unique_sent and {e.nbytes for e in tx} == {mg.WIRE_SIZE}


def test_advanced_robot_has_true_pose_and_zero_covariance():
    r = coop.run_coop(_two_robot_scenario(duration=5.0))
    np.testing.assert_allclose(r.est[:, 0], r.truth[:, 0], atol=1e-9)
    assert np.all(r.P[:, 0] == 0.0)


def test_config_errors_name_field_value_and_range():
    with pytest.raises(ConfigError, match=r"coop.ra_lim = -1.0 is out of range"):
        coop.apply_coop_overrides(_coop5(), ["coop.ra_lim=-1"])
    with pytest.raises(ConfigError, match=r"coop.method = 'x' is not allowed; allowed values"):
        coop.apply_coop_overrides(_coop5(), ["coop.method=x"])
    with pytest.raises(ConfigError, match=r"robots\[0\].x0"):
        coop.apply_coop_overrides(_coop5(), ["robots[0].x0=[50.0, 1.0, 0.0]"])
    with pytest.raises(ConfigError, match=r"index 9 is out of range"):
        coop.apply_coop_overrides(_coop5(), ["robots[9].speed=0.1"])
    with pytest.raises(ConfigError, match=r"coop.opportunistic_fraction = 1.5 is out of range"):
        coop.apply_coop_overrides(_coop5(), ["coop.opportunistic_fraction=1.5"])


# --- time alignment of the neighbour's measurement (TCLA/ECLA Cases 1 and 3) ----------------------------

def test_neighbour_measurement_is_referred_to_the_receive_time():
    from evloc_drake.models import relative as rel
    from evloc_drake.systems.group import align_neighbour_measurement
    dt = 0.05
    p1 = np.array([5.0, 5.0, 0.2])
    p2 = np.array([5.6, 5.9, 3.0])
    v1 = np.array([0.15 * math.cos(0.2), 0.15 * math.sin(0.2), 0.1])      # global velocities
    v2 = np.array([0.14 * math.cos(3.0), 0.14 * math.sin(3.0), -0.2])
    r21, f21 = rel.range_bearing(p2, p1)                                  # measured at the stamp
    info = co.NeighbourInfo(1, p2.copy(), np.zeros((3, 3)), rho_nb=float(r21), phi_nb=float(f21),
                            v_global=v2, stamp=10.0)
    align_neighbour_measurement(info, v1, 10.0 + dt)
    r_t, f_t = rel.range_bearing(p2 + v2 * dt, p1 + v1 * dt)               # geometry at the receive time
    assert info.rho_nb == pytest.approx(float(r_t), abs=1e-12)
    assert info.phi_nb == pytest.approx(float(f_t), abs=1e-12)
    # what it corrects: the raw t_k measurement against t_{k+1} poses is off by (v1 - v2) dt
    assert abs(float(r21) - float(r_t)) + float(r_t) * abs(float(rel.wrap(f21 - f_t))) > 0.01
    # a message without M_R,r, or already at the receive time, is left alone
    info2 = co.NeighbourInfo(1, p2.copy(), np.zeros((3, 3)), v_global=v2, stamp=10.0)
    align_neighbour_measurement(info2, v1, 10.05)
    assert math.isnan(info2.rho_nb)


def _passing_pair(seed):
    sc = coop.CoopScenario(name="pass", duration=30.0, seed=seed, arena=10.0, detection_range=1.5, log_period=0.05,
                           behaviour=coop.CoopBehaviour(kind="linear", speed=0.15),
                           robots=[coop.CoopRobot(x0=[2.0, 5.0, 0.0], goal=[8.0, 5.0], advanced=True),
                                   coop.CoopRobot(x0=[8.0, 5.8, 3.14159], goal=[2.0, 5.8])])
    sc.coop.method = "tcla"
    return sc


def test_tcla_is_unbiased_and_consistent_while_two_robots_pass_each_other():
    # R2 (well localised, P0 small, so no linearisation effect) passes the advanced R1 in the opposite
    # direction at 0.3 m/s closing speed.  Before the neighbour's measurement was referred to the receive
    # time, R2's along-track error during the contact had a bias of +12..16 mm on every seed and the mean
    # position NEES was 3.7 (2 = consistent); now the bias is < 4 mm and the NEES 1.7.
    nees, bias = [], []
    for seed in (1, 2, 3, 4):
        r = coop.run_coop(_passing_pair(seed))
        d = np.hypot(*(r.truth[:, 0, :2] - r.truth[:, 1, :2]).T)
        k = d < 1.4
        e = r.est[k, 1, :2] - r.truth[k, 1, :2]
        P = r.P[k, 1, :2, :2]
        nees.append(np.einsum("ki,kij,kj->k", e, np.linalg.inv(P), e).mean())
        bias.append(e[:, 0].mean())
    assert max(abs(b) for b in bias) < 0.006
    assert np.mean(nees) < 2.5


# --- short coop5 run -----------------------------------------------------------------------------------

def test_short_coop5_ecla_sends_far_fewer_messages_than_tcla_and_stays_bounded():
    t = coop.run_coop(_coop5(["duration=120", "coop.method=tcla"]), label="TCLA")
    e = coop.run_coop(_coop5(["duration=120", "coop.method=ecla", "coop.ra_lim=3.73"]), label="ECLA")
    assert t.total_messages > 0 and e.total_messages > 0
    assert e.total_messages < 0.05 * t.total_messages
    for r in (t, e):
        assert np.all(np.isfinite(r.P))
        assert r.P[:, ~r.advanced, 0, 0].max() < 5.0
    assert e.group()["Px"] < 5.0 * t.group()["Px"]
    text = coop.format_coop_table([t, e])
    assert "G_R" in text and "TCLA" in text


def test_coop5_full_run_meets_the_message_target_and_stays_bounded():
    # the whole 20-min diagram (~25 s): shorter runs are not an honest check of boundedness here (in the
    # first ~10 min R3's covariance is still settling into the cycle: a 10-min run gives a ratio of 2.3).
    # ECLA at 3.73 uses <= 3 % of TCLA's messages with group P_x <= 3x TCLA's.  Last/second-quarter
    # ratio of every robot's mean trace(P_xy): TCLA <= 1.5 (1.14 / 1.09 / 1.10 on seeds 1 / 2 / 3), ECLA-KF
    # with the coop5 default opportunistic exchange (f = 0.1) <= 1.5 (1.20 / 1.01 / 1.15; with f = 0 it was
    # 1.21 / 1.81 / 1.80, see test_coop5_opportunistic_exchange_keeps_seed_2_bounded).
    t = coop.run_coop(_coop5(["coop.method=tcla"]), label="TCLA")
    e = coop.run_coop(_coop5(["coop.method=ecla", "coop.ra_lim=3.73"]), label="ECLA")
    assert e.total_messages <= 0.03 * t.total_messages
    assert e.group()["Px"] <= 3.0 * t.group()["Px"]
    assert t.group()["max_quarter_ratio"] <= 1.5, t.quarter_ratio()
    assert e.group()["max_quarter_ratio"] <= 1.5, e.quarter_ratio()


def test_coop5_opportunistic_exchange_keeps_seed_2_bounded():
    # seed 2 failed the 1.5x boundedness target with the thesis's events alone (ECLA-KF 3.73: 1.81, R3:
    # it crosses R2 with R_A below R_A,lim, skips the exchange and meets R2 again only a cycle later, with
    # R_A ~20).  The opportunistic exchange (default f = 0.1 in coop5: one exchange per encounter while
    # R_A > 0.1 R_A,lim) removes the skipped crossings.  Full 20-min runs (two ECLA runs, ~10-20 s each):
    # the ratio is only meaningful over the whole cycle pattern.
    on = coop.run_coop(_coop5(["seed=2", "coop.method=ecla", "coop.ra_lim=3.73"]), label="ECLA f=0.1")
    off = coop.run_coop(_coop5(["seed=2", "coop.method=ecla", "coop.ra_lim=3.73",
                                "coop.opportunistic_fraction=0"]), label="ECLA f=0")
    assert off.group()["max_quarter_ratio"] > 1.5, off.quarter_ratio()     # the failure it fixes
    assert on.group()["max_quarter_ratio"] <= 1.5, on.quarter_ratio()
    assert on.group()["Px"] < off.group()["Px"]
    # message budget: TCLA sends ~75,000 messages on this diagram (74,896-75,016 over seeds 1-3)
    assert off.total_messages < on.total_messages <= 0.03 * 74000


COOP10 = "diagrams/coop10_braitenberg.yaml"


def _coop10(over=()):
    from pathlib import Path
    exp = coop.load_coop_experiment(Path(__file__).resolve().parent.parent / COOP10)
    return coop.apply_coop_overrides(exp.scenario, list(over))


def _group_quarter_ratio(r):
    qm = r.quarter_means()[:, r.limited].mean(axis=1)
    return qm[3] / qm[1]


def test_coop10_trade_off_ends_and_no_divergence():
    # the whole 46-min diagram (~30-100 s per run) at both ends of the thesis's range, seed 1, and the same
    # group without cooperation as the case the divergence checks must catch.  Fig. 11.9 (thesis): TP_y
    # 0.0204 -> 0.1262 and T.M. 158265 -> 4904 from R_A,lim 0.2 to 7; measured here 0.028 -> 0.166 and
    # ~22000 -> ~1900 (3-seed means, README).  benchmarks/coop_long_run.py runs the same diagram for
    # hours, where each robot's last/second-quarter ratio is no longer set by one gap.
    lo = coop.run_coop(_coop10(["coop.ra_lim=0.2"]), label="ECLA 0.2")
    hi = coop.run_coop(_coop10(["coop.ra_lim=7"]), label="ECLA 7")
    # without cooperation the trace grows linearly from the start (q4/q2 -> 2.33 at any length): a third
    # of the diagram (920 s: q4/q2 2.30, max trace 16.5 m^2, every quarter's minimum >= 1.2 m^2)
    dr = coop.run_coop(_coop10(["coop.method=none", "duration=920"]), label="DR")
    assert lo.total_messages > 5 * hi.total_messages > 0
    assert lo.group()["TPy"] < 0.3 * hi.group()["TPy"]
    tr = {r.label: r.trace_xy()[:, r.limited] for r in (lo, hi, dr)}
    minima = {r.label: r.quarter_trace(np.min)[:, r.limited] for r in (lo, hi, dr)}
    # bounded: the group's last-quarter mean within 1.5x its second-quarter mean and every robot's trace
    # below 4 m^2 all run long (largest seen: 1.4 m^2 here, 3.0 m^2 in 6-h runs); without cooperation the
    # same checks fail by far
    for r in (lo, hi):
        print(r.label, "group q4/q2", _group_quarter_ratio(r), "max trace", tr[r.label].max())
        assert _group_quarter_ratio(r) <= 1.5, r.quarter_means()
        assert tr[r.label].max() < 4.0, tr[r.label].max(axis=0)
        # every robot is re-localised in every quarter: its trace falls below 0.2 m^2 (sigma ~0.3 m)
        assert np.all(minima[r.label] < 0.2), minima[r.label]
    print("DR group q4/q2", _group_quarter_ratio(dr), "max trace", tr["DR"].max(), "NEES hi", hi.group()["nees"])
    assert _group_quarter_ratio(dr) > 2.0                 # 2.30 over 920 s: it grows without bound
    assert tr["DR"].max() > 10.0
    assert np.all(minima["DR"][1:] > 0.2)
    # ECLA at the high end is consistent (mean 2-D NEES ~2); at 0.2 it fuses at almost every encounter
    # step and double counts (NEES ~12, README)
    assert hi.group()["nees"] < 3.5


def test_a_user_override_of_a_variant_field_is_shown_in_the_label():
    from pathlib import Path
    exp = coop.load_coop_experiment(Path(__file__).resolve().parent.parent / COOP5)
    runs = dict(coop_variants_labels := coop.coop_variants(exp, ["coop.ra_lim=50", "duration=60"]))
    labels = [label for label, _ in coop_variants_labels]
    assert "ECLA 3.73 [coop.ra_lim=50]" in labels and "TCLA" in labels     # TCLA sets no ra_lim
    assert runs["ECLA 3.73 [coop.ra_lim=50]"].coop.ra_lim == 50.0
    assert all(sc.duration == 60.0 for sc in runs.values())
    plain = [label for label, _ in coop.coop_variants(exp, ["duration=60"])]
    assert "ECLA 3.73" in plain


def test_pose_transition_matrices_equal_the_scalar_jacobian():
    """models.group.pose_transition_matrices is differential.pose_jacobians' A_p, robot by robot."""
    import numpy as np
    from evloc_drake.models import differential, group
    rng = np.random.default_rng(7)
    x = rng.normal(size=(6, 3))
    vw = rng.normal(size=(6, 2))
    F = group.pose_transition_matrices(x, vw, 0.05)
    for i in range(6):
        A_p = np.asarray(differential.pose_jacobians(x[i], vw[i], 0.05)[0], dtype=float)
        np.testing.assert_allclose(F[i], A_p, rtol=0, atol=1e-15)
