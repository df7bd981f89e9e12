"""The one cooperative agent (estimation/coop_agent.py): its phases in isolation against hand-computed
answers, and the group simulation and the MRCLAM replay driving the same class and fusion kernel."""

import math

import numpy as np
import pytest

from evloc_drake.estimation import cooperative as co
from evloc_drake.estimation import messages as mg
from evloc_drake.estimation.coop_agent import CoopAgent

TRIGGER = co.TriggerConfig(ra_lim=1.0, robot_area=0.1)


def _agent(i, fusion="kf"):
    return CoopAgent(i, [1, 2, 3], TRIGGER, fusion=fusion, detection_range=2.0)


def test_kalman_fusion_step_matches_hand_computation():
    # prior N(0, diag(1, 4, 0.1)), z = [1, 1] on x, y with R = diag(1, 4):
    # K = P H^T (H P H^T + R)^-1 = diag(1/2, 1/2): x = [0.5, 0.5], P_xy = diag(0.5, 2), theta untouched
    a = _agent(1)
    x, P = np.zeros(3), np.diag([1.0, 4.0, 0.1])
    H = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    xn, Pn, st, nis = a.fuse(x, P, np.array([1.0, 1.0]), H, np.diag([1.0, 4.0]))
    assert st == co.OK
    np.testing.assert_allclose(xn, [0.5, 0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(Pn, np.diag([0.5, 2.0, 0.1]), atol=1e-12)
    assert nis == pytest.approx(1.0 / 2 + 1.0 / 8)      # nu^T S^-1 nu with S = diag(2, 8)


def test_ci_fusion_step_matches_hand_computation():
    # CI of N(0, diag(1, 4, 1)) with z = [1, 1, 0], H = I3, R = diag(4, 1, 1):
    # det(P+^-1) = (w + (1-w)/4)(w/4 + 1-w)(w + 1-w) is largest at w = 1/2, so P+ = diag(1.6, 1.6, 1) and
    # x+ = P+ (w P^-1 x + (1-w) R^-1 z) = 0.5 P+ [1/4, 1, 0] = [0.2, 0.8, 0]
    a = _agent(1, fusion="ci")
    x, P = np.zeros(3), np.diag([1.0, 4.0, 1.0])
    xn, Pn, st, w = a.fuse(x, P, np.array([1.0, 1.0, 0.0]), np.eye(3), np.diag([4.0, 1.0, 1.0]))
    assert st == co.OK and w == pytest.approx(0.5, abs=1e-4)
    np.testing.assert_allclose(xn, [0.2, 0.8, 0.0], atol=1e-4)
    np.testing.assert_allclose(Pn, np.diag([1.6, 1.6, 1.0]), atol=1e-4)


def test_unknown_fusion_is_refused_and_a_kernel_can_be_plugged_in():
    with pytest.raises(ValueError, match="unknown fusion 'split'"):
        _agent(1, fusion="split")
    calls = []

    def keep_prior(x, P, z, H3, R, idx=co.POSE, wrap_theta=True):
        calls.append(len(z))
        return x, P, co.OK, None

    a = _agent(1, fusion=keep_prior)
    x, P = np.zeros(3), np.eye(3)
    assert a.fuse(x, P, np.ones(2), np.eye(3)[:2], np.eye(2))[0] is x and calls == [2]


def test_message_round_trip_sequence_and_duplicate_refused():
    a, b = _agent(1), _agent(2)
    raw = a.message(mg.REQUEST, 2, 10.0, np.array([1.0, 2.0, 0.1]), 0.01 * np.eye(3), np.zeros(3), 1.5, 0.2)
    assert len(raw) == mg.WIRE_SIZE and a.seq == 1
    reason, m = b.accept(raw, 10.0)
    assert reason == mg.Reason.OK and m.sender == 1 and m.seq == 1 and m.rho == pytest.approx(1.5)
    reason, m = b.accept(raw, 10.05)
    assert m is None and reason == mg.Reason.DUPLICATE
    assert a.message(mg.REPLY, 2, 10.1, np.zeros(3), np.eye(3), np.zeros(3)) != raw and a.seq == 2


def test_exchange_awaits_each_reply_once_and_times_out():
    a = _agent(1)
    a.open_exchange([2, 3], 5.0, 0.5)
    assert a.waiting and a.last_request == 5.0
    assert a.reply_awaited(2) and not a.reply_awaited(2) and not a.reply_awaited(1)
    assert a.close_exchange(5.2) is None and a.waiting      # 3 still awaited, before the deadline
    assert a.close_exchange(5.5) == 1 and not a.waiting     # deadline: one reply never came
    a.open_exchange([2], 6.0, 0.5)
    assert a.reply_awaited(2) and a.close_exchange(6.05) == 0   # complete: closed at once


def test_event_deferral_help_list_and_push_pacing():
    a = _agent(1)
    P_big = np.diag([1.0, 1.0, 0.1])          # R_A = 9 pi / 0.1 >> R_A,lim = 1
    assert a.event(P_big, []) == 0            # no neighbour in D_r: no request (N_D >= 1)
    assert a.event(P_big, [2]) & co.EV_AREA
    assert not a.deferred_event(P_big, [2], None, 1.0, defer=0.5)   # armed at 1.0, due at 1.5
    assert not a.deferred_event(1e-9 * P_big, [], None, 1.2, defer=0.5)
    assert a.deferred_event(1e-9 * P_big, [], None, 1.5, defer=0.5)
    assert not a.deferred_event(1e-9 * P_big, [2], None, 1.6, defer=0.5)   # fired once; R_A small now
    a.note_reply(2, sees_us=False)
    a.note_reply(3, sees_us=True)
    assert a.help == {2}
    a.note_reply(2, sees_us=True)
    assert a.help == frozenset()
    assert a.push_due(2, 0.0, 1.0) and not a.push_due(2, 0.5, 1.0) and a.push_due(2, 1.0, 1.0)


def test_copy_is_independent():
    a = _agent(1)
    a.open_exchange([2], 0.0, 1.0)
    c = a.copy()
    c.message(mg.PUSH, 2, 0.0, np.zeros(3), np.eye(3), np.zeros(3))
    c.reply_awaited(2)
    c.push_due(3, 0.0, 1.0)
    c.fused([2])
    assert a.seq == 0 and a.exchange.awaited == {2} and a.last_push == {}
    assert c.seq == 1 and c.exchange.awaited == frozenset()


def test_group_and_mrclam_replay_drive_the_same_agent_and_kernel(monkeypatch, tmp_path):
    """Both the coop diagrams and the MRCLAM replay hold CoopAgents and fuse through the kernel
    registered under their ``fusion`` name: a counting kernel sees both."""
    from evloc_drake.scenarios import coop
    from evloc_drake.data import mrclam as mc
    from evloc_drake.estimation import mrclam_replay as rp
    from evloc_drake.systems.group import CooperativeEstimators
    from test_group import _two_robot_scenario   # tests/ is on sys.path (rootdir without __init__.py)
    from test_mrclam import _write_synthetic

    calls = {"n": 0}
    kalman = co.FUSION_KERNELS["kf"]

    def counting(*args, **kw):
        calls["n"] += 1
        return kalman(*args, **kw)

    monkeypatch.setitem(co.FUSION_KERNELS, "kf", counting)
    sc = _two_robot_scenario(method="ecla", duration=5.0)
    est = CooperativeEstimators(coop.make_spec(sc))
    agents = est.CreateDefaultContext().get_abstract_state(0).get_value().agents
    assert all(type(a) is CoopAgent for a in agents)
    r = coop.run_coop(sc)
    n_group = calls["n"]
    assert n_group == int(r.stats["fused_meas"].sum()) > 0

    data = mc.load_mrclam(_write_synthetic(tmp_path))
    cfg = rp.ReplayConfig(t_start=19.0, method="ecla", ra_lim=2.0, global_rate=2.0,
                          global_sigma=(0.01, 0.01, 0.005))
    core = rp.ReplayCore(data, cfg)
    assert all(type(s.agent) is CoopAgent for s in core.initial_state().agents.values())
    res = rp.replay(data, cfg)
    assert calls["n"] > n_group and sum(res.updates.values()) > 0


def test_retry_schedule_is_bounded_with_backoff():
    """retries 2, after 0.3 s, backoff 1.5, reply_timeout 1 s: the request goes again at 0.3 s and at
    0.75 s (0.3 + 0.45) to the neighbours still awaited, never a third time, never after the deadline."""
    from evloc_drake.estimation.coop_agent import RetryPolicy
    a = CoopAgent(1, [1, 2, 3], TRIGGER, retry=RetryPolicy(retries=2, after=0.3, backoff=1.5))
    a.open_exchange([2, 3], 10.0, 1.0)
    sent = {round(t, 2): a.retry_due(10.0 + t) for t in np.arange(0.0, 1.2, 0.05)}
    assert {t: s for t, s in sent.items() if s} == {0.3: {2, 3}, 0.75: {2, 3}}
    assert a.retries_sent == 4 and a.exchange.tries == 3
    b = CoopAgent(1, [1, 2, 3], TRIGGER, retry=RetryPolicy(retries=5, after=0.3, backoff=2.0))
    b.open_exchange([2, 3], 0.0, 1.0)
    assert b.retry_due(0.3) == {2, 3} and b.reply_awaited(2)
    assert not b.retry_due(0.6) and b.retry_due(0.9) == {3}      # 0.3 + 0.6; then 0.9 + 1.2 > deadline
    assert not any(b.retry_due(t) for t in (0.95, 1.0, 2.1)) and b.retries_sent == 3
    w = CoopAgent(1, [1, 2, 3], TRIGGER, retry=RetryPolicy(retries=2, after=0.3, backoff=1.5))
    w.open_exchange([2, 3], 0.0, 1.0)                             # only 3 is still worth a retry
    assert w.retry_due(0.3, wanted={3}) == {3} and w.exchange.awaited == {2, 3} and w.retries_sent == 1
    assert w.retry_due(0.75, wanted=()) == frozenset() and w.exchange.tries == 3       # the retry slot is used
    assert w.close_exchange(0.8) is None and w.close_exchange(1.0) == 2                # both still missing
    c = CoopAgent(1, [1, 2, 3], TRIGGER)                          # default: no retry (thesis)
    c.open_exchange([2], 0.0, 1.0)
    assert not any(c.retry_due(t) for t in np.arange(0.0, 2.0, 0.05)) and c.exchange.tries == 1
    with pytest.raises(ValueError, match="retries"):
        RetryPolicy(retries=-1)


@pytest.mark.parametrize("retries, p_complete", [(0, 0.49), (1, 1 - 0.51**2), (2, 1 - 0.51**3)])
def test_retries_complete_more_exchanges_at_30_percent_loss(retries, p_complete):
    """Known answer: each request and each reply is lost with p = 0.3, round trip 0.2 s < retry_after;
    an attempt succeeds with 0.7^2 = 0.49, so an exchange with n retries completes with 1 - 0.51^(n+1)
    (0.49, 0.74, 0.87).  Messages add up: each attempt is a request, plus a reply when it arrives."""
    from evloc_drake.estimation.coop_agent import RetryPolicy
    rng = np.random.default_rng(5)
    Ts, n_ex, complete, requests, replies = 0.05, 4000, 0, 0, 0
    a = CoopAgent(1, [1, 2], TRIGGER, retry=RetryPolicy(retries=retries, after=0.3, backoff=1.5))
    for e in range(n_ex):
        t0 = 10.0 * e
        a.open_exchange([2], t0, 1.0)
        arrivals, missing, tries = [], None, 0
        for k in range(int(round(1.2 / Ts)) + 1):
            t = t0 + k * Ts
            if any(abs(t - ta) < 1e-9 for ta in arrivals):
                a.reply_awaited(2)
            missing = a.close_exchange(t)
            if missing is not None:
                break
            for _ in range(1 if k == 0 else len(a.retry_due(t))):   # the request (again): does it arrive,
                requests += 1                                        # and does its reply?
                tries += 1
                if rng.random() > 0.3:
                    replies += 1
                    if rng.random() > 0.3:
                        arrivals.append(t + 0.2)
        assert missing is not None and tries <= retries + 1            # closed by the deadline; bounded
        complete += missing == 0
    assert complete / n_ex == pytest.approx(p_complete, abs=0.025)
    assert requests == n_ex + a.retries_sent and a.retries_sent <= retries * n_ex
    assert replies == pytest.approx(0.7 * requests, rel=0.05)


def test_group_simulation_retries_through_the_same_agent(monkeypatch):
    """The coop group simulation drives the agent's retries too (GroupSpec.retries).  Two robots, 60 s,
    50 % loss: an attempt gets through with 0.5^2 = 0.25, so without retries 75 % of the exchanges time
    out, with 2 retries 0.75^3 = 42 % (measured 31/44 and 11/28); every retry is a request on the log,
    at most 2 per exchange; with no loss the run is the same with or without retries."""
    import dataclasses
    from evloc_drake.scenarios import coop
    from evloc_drake.scenarios.coop import diagram as cd
    from test_group import _two_robot_scenario   # tests/ is on sys.path (rootdir without __init__.py)

    plain = cd.make_spec

    def run(retries, loss, duration=60.0):
        monkeypatch.setattr(cd, "make_spec", lambda sc: dataclasses.replace(plain(sc), retries=retries))
        sc = _two_robot_scenario(method="ecla", duration=duration)
        sc.network.loss, sc.network.latency, sc.network.reply_timeout = loss, 0.05, 1.0
        r = coop.run_coop(sc, keep_entries=True)
        req = int(((r.entries[:, 2] == 0) & (r.entries[:, 4] == mg.REQUEST)).sum())
        return r, req, int(r.stats["timeouts"].sum()), int(r.stats["requests_started"].sum())

    r0, req0, to0, st0 = run(0, 0.5)
    r2, req2, to2, st2 = run(2, 0.5)
    assert to0 / st0 == pytest.approx(0.75, abs=0.1) and to2 / st2 == pytest.approx(0.42, abs=0.12)
    assert req0 == st0 and 0 < req2 - st2 <= 2 * st2           # retries are requests; at most 2 each
    a0, a2 = run(0, 0.0, 20.0), run(2, 0.0, 20.0)
    assert np.array_equal(a0[0].est, a2[0].est) and a0[1:] == a2[1:]
