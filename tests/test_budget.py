"""The budget trigger (trigger.kind=budget): the controller on synthetic R_A ramps against known answers,
the configuration's refusals, and the 10-min square diagram at B = 0.5 ... 8 queries per minute."""
import json
import math

import numpy as np
import pytest

from evloc_drake import cli
from evloc_drake.estimation.budget import BUDGET_STATE, BudgetController, queries_per_min, window_size
from evloc_drake.scenarios.config import (ConfigError, Scenario, apply_overrides, load_experiment,
                                          parse_experiment, variant_scenarios)
from evloc_drake.systems.budget_trigger import QUERY_BYTES, BudgetEvent
from evloc_drake.systems.link import REPLY_BYTES, REQUEST_BYTES
from evloc_drake.systems.triggers import TRIGGERS

TS = 0.05
DIAGRAM = "diagrams/differential_square_30min.yaml"


def simulate(budget, duration=600.0, a=1.5, c=None, ra_lim0=0.5, delay_ticks=2, gate=None, **options):
    """The controller in a loop with a synthetic R_A and the link's rules: R_A = 0.01 + c tau^a after the
    last correction (c: R_A = 0.5 at 24 s, the 10-min square at 0.14 m/s); a request is sent when the
    trigger asks, no request is outstanding, no reply arrives in the tick, and ``gate(t)`` is open; its
    reply is seen ``delay_ticks`` later. Returns (request times, limits over time, final state)."""
    c = 0.5 / 24.0 ** a if c is None else c
    ctl = BudgetController(budget, ra_lim0=ra_lim0, **options)
    s = ctl.initial_state()
    seen, t_reset, arrival, sent, limits = 0, 0.0, None, [], []
    for k in range(int(round(duration / TS)) + 1):
        t = k * TS
        delivered = arrival is not None and k >= arrival
        if delivered:
            seen, t_reset, arrival = seen + 1, t, None
        request, lim, s = ctl.step(s, t, 0.01 + c * (t - t_reset) ** a, seen)
        limits.append(lim)
        if request and arrival is None and not delivered and (gate is None or gate(t)):
            sent.append(t)
            arrival = k + delay_ticks
    return np.array(sent), np.array(limits), s


def max_in_window(times, window):
    """Most requests in any closed window [t, t + window]."""
    return max((int(np.count_nonzero((times >= t - 1e-9) & (times <= t + window + 1e-9))) for t in times), default=0)


def test_window_size_known_values():
    assert window_size(8.0) == (8, 60.0)
    assert window_size(1.0) == (1, 60.0)
    assert window_size(0.5) == (1, 120.0)
    n, w = window_size(2.5)
    assert n == 3 and w == pytest.approx(72.0)
    assert queries_per_min(budget_bytes_per_s=64.0 / 60.0, query_bytes=32.0) == pytest.approx(2.0)
    assert QUERY_BYTES == REQUEST_BYTES + REPLY_BYTES == 32.0


@pytest.mark.parametrize("a", [1.0, 3.0])
@pytest.mark.parametrize("budget", [0.5, 1.0, 2.0, 4.0, 8.0])
def test_controller_meets_the_window_and_the_count_on_a_ramp(budget, a):
    """R_A growing linearly or cubically: at most ceil(B) requests in any closed 60 s window (and one in
    any 120 s at B = 0.5). The bucket fills at r = 0.98 B / 60; the first query (at t1) restarts it at
    half a token and queries are then due at half a token, so n(t) = 1/2 + r (t - t1) to within a query
    (in 600 s, and within 10 % of 10 B), and within 1.5 queries at every second after t1 + 60 s."""
    sent, _, s = simulate(budget, a=a)
    n_w, w = window_size(budget)
    assert max_in_window(sent, 60.0) <= math.ceil(budget)
    assert max_in_window(sent, w) <= n_w
    r = 0.98 * budget / 60.0
    assert abs(len(sent) - (0.5 + r * (600.0 - sent[0]))) <= 1
    assert abs(len(sent) - 10 * budget) <= 0.1 * 10 * budget
    assert s[BUDGET_STATE.queries] == len(sent)
    t = np.arange(sent[0] + 60.0, 600.0, 1.0)
    count = np.searchsorted(sent, t, side="right")
    assert np.max(np.abs(count - (0.5 + r * (t - sent[0])))) <= 1.5


@pytest.mark.parametrize("budget", [2.0, 4.0, 8.0])
def test_controller_converges_to_the_target_rate(budget):
    """Over an hour, from a first R_A,lim 20x too low or too high: the count is 1/2 + r (t - t1) to within
    one query, the last 10 intervals are 1 / r = 60 / (0.98 B) to 1 %, and the limit settles: its mean
    over the last two 10-min blocks agrees to 10 %."""
    r = 0.98 * budget / 60.0
    for ra_lim0 in (0.025, 10.0):
        sent, limits, _ = simulate(budget, duration=3600.0, ra_lim0=ra_lim0)
        assert abs(len(sent) - (0.5 + r * (3600.0 - sent[0]))) <= 1
        assert np.diff(sent)[-10:].mean() == pytest.approx(1.0 / r, rel=0.01)
        last = np.log(limits[-24000:]).reshape(2, -1).mean(axis=1)
        assert abs(last[1] - last[0]) < 0.1

def test_the_limit_is_held_between_queries_while_they_are_on_time():
    """The dual-ascent form: R_A,lim moves only when a reply is seen (or while a query is overdue), so
    between two on-time queries the event is a fixed-limit event; the limit changes at each query by
    at most the step 1 / (r H) of the look-ahead and the debt, and the step is 1/(r H) = 0.128 at B = 4."""
    ctl = BudgetController(4.0)
    assert ctl.step_size == pytest.approx(60.0 / (0.98 * 4.0 * 120.0))
    s = ctl.initial_state()
    c = 0.5 / 24.0 ** 1.5
    seen, t_reset, arrival, held, moved = 0, 0.0, None, 0, 0
    prev_lim, prev_seen = None, 0
    for k in range(int(round(600.0 / TS)) + 1):
        t = k * TS
        delivered = arrival is not None and k >= arrival
        if delivered:
            seen, t_reset, arrival = seen + 1, t, None
        tokens_before = s[BUDGET_STATE.tokens] + ctl.rate * max(t - s[BUDGET_STATE.t_last], 0.0)
        request, lim, s = ctl.step(s, t, 0.01 + c * (t - t_reset) ** 1.5, seen)
        if prev_lim is not None and seen == prev_seen and tokens_before <= 0.5 and s[BUDGET_STATE.queries] >= 1:
            assert lim == prev_lim
            held += 1
        elif prev_lim is not None and seen != prev_seen and s[BUDGET_STATE.queries] >= 2:
            moved += 1
        prev_lim, prev_seen = lim, seen
        if request and arrival is None and not delivered:
            arrival = k + 2
    assert held > 0.8 * 600.0 / TS and 30 <= moved <= 40


def test_controller_with_the_limit_at_its_floor_queries_as_fast_as_the_window_allows():
    """R_A far above any limit, B = 1. Without ``start_due`` the first request goes at the first tick
    after t = 0 (R_A(0) = 0.01 < ra_lim0), each next one the tick after its predecessor's stamp (the reply,
    2 ticks after the request) leaves the closed 60 s window: t_k = 0.05 + 60.15 k. With it (the default)
    the first goes when due, at the tick after 0.5 / r = 30.61 s (R_A = c tau^1.5 is the prior law, so its
    prediction is exact however large c), and the window then spaces the rest the same: 30.65 + 60.15 k."""
    sent, _, _ = simulate(1.0, duration=300.0, c=1e9, start_due=False)
    np.testing.assert_allclose(sent, 0.05 + 60.15 * np.arange(5), atol=1e-9)
    sent, _, _ = simulate(1.0, duration=300.0, c=1e9)
    np.testing.assert_allclose(sent, 30.65 + 60.15 * np.arange(5), atol=1e-9)


@pytest.mark.parametrize("ra", [2.0, 1e5])
def test_the_due_start_does_not_fire_at_t0_on_a_large_first_covariance(ra):
    """A flat R_A above the configured limit from t = 0 (a large first covariance), B = 1: with ``start_due``
    the first request waits for its due time 0.5 / r = 30.61 s (the tick after: 30.65 s), not t = 0 (no
    growth seen yet) nor the first tick where the prediction R_A (due / tau)^1.5 exceeds the limit's
    range (1e4: R_A = 1e5); without ``start_due`` it goes at t = 0, R_A > ra_lim0 = 0.5."""
    for start_due, first in ((True, 30.65), (False, 0.0)):
        ctl = BudgetController(1.0, start_due=start_due)
        s, sent = ctl.initial_state(), None
        for k in range(1000):
            request, _, s = ctl.step(s, k * TS, ra, 0)
            if request:
                sent = k * TS
                break
        assert sent == pytest.approx(first, abs=1e-9), (start_due, sent)


def test_window_holds_when_a_gate_delays_the_requests():
    """A gate (the abrupt-motion inhibit) closed at random for 0-20 s at a time delays each request after
    the trigger asks: the window still holds, since a query is stamped when its reply is seen."""
    rng = np.random.default_rng(3)
    edges = np.cumsum(rng.uniform(0.0, 20.0, 400))
    closed = lambda t: np.searchsorted(edges, t) % 2 == 1
    for budget in (1.0, 4.0, 8.0):
        sent, _, _ = simulate(budget, gate=lambda t: not closed(t), delay_ticks=5)
        assert max_in_window(sent, 60.0) <= budget
        assert len(sent) >= 0.8 * 10 * budget


def test_a_request_the_gate_held_is_caught_up_within_the_window():
    """B = 8, the gate closed from 10 to 40 s: the query due at 11.6 s waits there, and the tokens that pile
    up meanwhile (4.21 by 40 s: -0.5 after the first reply at 3.95 s, then r = 0.98 x 8 / 60 per s) are
    spent once the gate opens, one per minimum spacing (15 / B = 1.875 s from a reply, so 2.0 s from one
    request to the next on the 0.05-s grid: 40.0, 42.0, 44.0, 46.0 s) while the window has room: 8 queries in
    the first 60 s, 8 in the fullest 60 s, 23 by 180 s, the count 0.98 x 8 x 3 = 23.5."""
    sent, _, _ = simulate(8.0, duration=180.0, gate=lambda t: not (10.0 <= t < 40.0))
    assert BudgetController(8.0).min_spacing == pytest.approx(1.875)
    assert sent[0] == pytest.approx(3.85) and sent[1:5] == pytest.approx([40.0, 42.0, 44.0, 46.0])
    assert np.count_nonzero(sent <= 60.0) == 8 and len(sent) == 23
    assert max_in_window(sent, 60.0) == 8


def test_a_caught_up_backlog_is_spaced_and_the_window_echoes_it_as_clusters():
    """B = 8, the gate closed 10-40 s, 600 s. Without the minimum spacing the catch-up is a burst one round
    trip apart (40.0, 40.15, 40.3 s) and the 60-s window re-opens in the same pattern every minute for the
    whole run (11 pairs < 1 s apart after 120 s, each second fix finding R_A just reset). With it the backlog
    is spent one spacing apart (2.0 s on the grid), and the window still repeats that cluster of 4 every
    minute while the debt lasts (the 2 % margin pays it off slowly): 20 gaps under 2.5 s after 120 s, the
    last at 585 s; without the gate the least gap is 7.6 s. The count is the one without the gate, 78."""
    sent, _, _ = simulate(8.0, duration=600.0, gate=lambda t: not (10.0 <= t < 40.0))
    late = sent[sent > 120.0]
    assert np.diff(late).min() >= 1.875
    assert np.diff(sent[1:]).min() >= 1.875
    assert np.count_nonzero(np.diff(late) < 2.5) == 20          # the echo: clusters of 4, one spacing apart
    assert np.diff(simulate(8.0, duration=600.0)[0]).min() > 7.0
    assert len(sent) == pytest.approx(len(simulate(8.0, duration=600.0)[0]), rel=0.10)
    assert len(sent) == pytest.approx(78, abs=1)


def test_the_lateness_a_gate_held_request_accrued_is_not_integrated():
    """B = 8, the gate closed 10-40 s: the request made at 11.95 s (R_A crossed the limit just after the due
    time) is answered at 40.1 s. At that reply the bucket holds 3.72 tokens past half, but the limit's dual
    step integrates only the lateness accrued before twice the round trip (0.1 s) elapsed: 0.071 tokens. The
    state's mu after the reply is mu + eta (g (m - mu) - k_i late_link), and integrating the full 3.7
    tokens would lower it by a further eta k_i 3.7 = 0.12."""
    ctl = BudgetController(8.0)
    c = 0.5 / 24.0 ** 1.5
    s = ctl.initial_state()
    seen, t_reset, arrival, states = 0, 0.0, None, []
    for k in range(int(round(41.0 / TS)) + 1):
        t = k * TS
        delivered = arrival is not None and k >= arrival
        if delivered:
            seen, t_reset, arrival = seen + 1, t, None
        before = s
        request, _, s = ctl.step(s, t, 0.01 + c * (t - t_reset) ** 1.5, seen)
        states.append((t, before, s))
        if request and arrival is None and not delivered and not (10.0 <= t < 40.0):
            arrival = k + 2
    t, before, after = next((t, b, a) for t, b, a in states if a[BUDGET_STATE.queries] == 2)
    assert t == pytest.approx(40.1)
    S = BUDGET_STATE
    t_sent, mu = before[S.t_sent], before[S.mu]
    assert t_sent == pytest.approx(11.95)                 # R_A crossed the limit 0.35 s after due
    tokens = before[S.tokens] + ctl.rate * (t - before[S.t_last])
    late = tokens - 0.5
    late_link = late - ctl.rate * (t - t_sent - 2.0 * 0.1)
    assert late == pytest.approx(-1.0 + ctl.rate * (40.1 - 3.95), abs=1e-9) == pytest.approx(3.72, abs=0.01)
    assert late_link == pytest.approx(-1.0 + ctl.rate * (11.95 + 0.2 - 3.95), abs=1e-9)     # 0.071
    m = ctl.look_ahead(before[S.ra_sent], t_sent - before[S.t_reset], ctl.target_growth_time(t - t_sent), mu, None)
    step = ctl.step_size
    assert after[S.mu] == pytest.approx(mu + step * (ctl.gain * (m - mu) - ctl.k_i * late_link), abs=1e-9)
    assert step * ctl.k_i * (late - late_link) == pytest.approx(0.12, abs=0.01)


def test_growth_estimate_recovers_the_exponent_of_a_power_law():
    """R_A = c tau^a: the two-point slope between a checkpoint and the request is a, from the latest
    checkpoint at most tau / 1.5 (else the one before), clipped to [0.5, 3]; none: the prior 1.5."""
    ctl = BudgetController(2.0)
    ra = lambda tau, a: 0.02 * tau ** a
    for a in (0.7, 1.0, 2.2):
        assert ctl.growth_estimate(13.0, ra(13.0, a), 8.0, ra(8.0, a), 4.0, ra(4.0, a)) == pytest.approx(a)
        # the latest checkpoint too close (10 > 13 / 1.5): the one before
        assert ctl.growth_estimate(13.0, ra(13.0, a), 10.0, 99.0, 4.0, ra(4.0, a)) == pytest.approx(a)
    assert ctl.growth_estimate(13.0, ra(13.0, 5.0), 8.0, ra(8.0, 5.0), 0.0, 0.0) == 3.0
    assert ctl.growth_estimate(1.2, 0.1, 1.0, 0.05, 0.0, 0.0) == 1.5


def mean_ra_run(trigger, a, duration=600.0, delay_ticks=2):
    """Noise-free: R_A = 0.01 + c tau^a after each correction (c: R_A = 0.5 at 24 s for a = 1.5), the
    link's rules as in :func:`simulate`; ``trigger(t, ra, seen) -> request``. Returns (requests, the mean
    of R_A over the run): R_A is the covariance's area, so its mean is the MSE the queries buy."""
    c = 0.5 / 24.0 ** 1.5
    seen, t_reset, arrival, n, total = 0, 0.0, None, 0, 0.0
    steps = int(round(duration / TS)) + 1
    for k in range(steps):
        t = k * TS
        delivered = arrival is not None and k >= arrival
        if delivered:
            seen, t_reset, arrival = seen + 1, t, None
        ra = 0.01 + c * (t - t_reset) ** a
        total += ra
        if trigger(t, ra, seen) and arrival is None and not delivered:
            n, arrival = n + 1, k + delay_ticks
    return n, total / steps


def budget_over_best_fixed(budget, a, controller=None, **kw):
    """sqrt(mean R_A of the budget trigger / that of the best fixed limit at the same count): the fixed
    limits' (queries, mean R_A), 64 limits a factor 1.26 apart, interpolated log-log at the budget's
    count (an RMSE ratio, as the benchmark's)."""
    ctl = BudgetController(budget, **kw) if controller is None else controller
    box = [ctl.initial_state()]

    def step(t, ra, seen):
        request, _, box[0] = ctl.step(box[0], t, ra, seen)
        return request
    n, cost = mean_ra_run(step, a)
    pts = sorted(mean_ra_run(lambda t, ra, seen, v=v: ra > v, a) for v in np.geomspace(0.02, 3e3, 64))
    q = np.array([p[0] for p in pts if p[0] > 0], float)
    uq = np.unique(q)
    uc = np.array([min(p[1] for p in pts if p[0] == u) for u in uq])
    return n, math.sqrt(cost / math.exp(np.interp(math.log(n), np.log(uq), np.log(uc))))


#: the controller's options that start at the due time (on by default), average the first look-aheads
#: and hold the limit for half a token of lateness (both off by default)
OPTIONS = dict(start_due=True, decreasing_step=True, late_band=0.5)


def budget_ratio(budget, a, **kw):
    return budget_over_best_fixed(budget, a, controller=BudgetController(budget, **kw))


def test_a_cubic_ramp_gets_the_best_fixed_limit_with_the_start_and_step_options():
    """Noise-free R_A ramps (:func:`mean_ra_run`), the prior growth exponent 1.5 right (a = 1.5), or
    wrong (a = 1, 3): the best fixed limit at the same count is known (the sweep of 64 limits), and the
    budget trigger's RMSE ratio to it is within 3 % at B = 4 and 8 for every a (a = 3: 1.014 at both),
    counts 39 and 78, with the options ``start_due``, ``decreasing_step`` and ``late_band`` (:data:`OPTIONS`).
    Without one of the first two the cubic case breaks at B = 4: the first query due at the start with the
    configured limit (1.077), the constant step from the first queries on (1.12; 1.29 at B = 8); none of
    the three: 1.46 and 1.37; the default (``start_due`` only): 1.12 at B = 4."""
    for budget, n_target in ((4.0, 39), (8.0, 78)):
        for a in (1.0, 1.5, 3.0):
            n, ratio = budget_ratio(budget, a, **OPTIONS)
            assert n == n_target and ratio <= 1.03, (budget, a, n, ratio)
    assert budget_ratio(4.0, 3.0, **dict(OPTIONS, start_due=False))[1] > 1.05
    assert budget_ratio(4.0, 3.0, **dict(OPTIONS, decreasing_step=False))[1] > 1.08
    assert budget_ratio(8.0, 3.0, **dict(OPTIONS, decreasing_step=False))[1] > 1.2
    assert budget_ratio(4.0, 3.0, start_due=False)[1] > 1.4     # none of the options
    assert budget_ratio(8.0, 3.0, start_due=False)[1] > 1.3
    assert budget_ratio(4.0, 3.0)[1] == pytest.approx(1.116, abs=0.01)     # the default: start_due only


def test_the_limit_falls_only_past_the_overdue_band_where_the_window_can_catch_up():
    """log R_A,lim = mu - k_p max(b - 1/2 - band, 0), k_p = 2: with ``late_band = 0.5`` at B = 4 (N_w = 4)
    the band is half a token,
    so at b = 0.9 the limit is still mu and at b = 1.25 it is mu - 0.5; at B = 1 (N_w = 1: queries at
    least 60 s apart, a late query cannot be caught up) there is no band, so b = 0.9 gives mu - 0.8."""
    mu = math.log(0.3)
    four, one = BudgetController(4.0, late_band=0.5), BudgetController(1.0, late_band=0.5)
    assert BudgetController(4.0).overdue_band == 0.0                       # the default: no band
    assert four.overdue_band == 0.5 and one.overdue_band == 0.0
    assert four.log_limit(mu, 0.9) == pytest.approx(mu)
    assert four.log_limit(mu, 1.25) == pytest.approx(mu - 0.5)
    assert one.log_limit(mu, 0.9) == pytest.approx(mu - 0.8)
    assert one.log_limit(mu, 0.4) == pytest.approx(mu)


def test_measured_growth_spends_the_budget_as_well_as_the_best_fixed_limit():
    """With ``measure_growth`` (each cycle's own exponent in the look-ahead) the noise-free ramps at B = 4
    stay within 10 % of the best fixed limit, linear and cubic, the counts 10 B to 10 %."""
    for a in (1.0, 3.0):
        n, ratio = budget_over_best_fixed(4.0, a, measure_growth=True)
        assert abs(n - 40) <= 4 and ratio <= 1.1, (a, n, ratio)


def test_the_first_query_is_due_half_an_interval_after_the_start():
    """``start_due`` (the default): the bucket starts empty, so the first query is due at half a token, 0.5 / r = 30.6 s at B = 1
    (r = 0.98 / 60 per s), whatever the configured first limit (0.025 or 10, a factor 400 apart) and the
    R_A growth (linear or cubic); before it, the limit reported is the prior growth law's prediction of
    R_A at the due time, above R_A. The count then is n(t) = 1/2 + r (t - t1). Without it the first query
    goes as soon as R_A passes the configured limit, more than 10 s off the due time."""
    due = 0.5 * 60.0 / 0.98
    for ra_lim0 in (0.025, 10.0):
        for a in (1.0, 3.0):
            sent, limits, _ = simulate(1.0, duration=200.0, a=a, ra_lim0=ra_lim0, start_due=True)
            assert abs(sent[0] - simulate(1.0, duration=200.0, a=a, ra_lim0=ra_lim0)[0][0]) < 1e-9   # the default
            assert abs(simulate(1.0, duration=200.0, a=a, ra_lim0=ra_lim0, start_due=False)[0][0] - due) > 10.0
            assert abs(sent[0] - due) <= 2 * TS, (ra_lim0, a, sent[0])
    ctl = BudgetController(1.0, start_due=True)
    _, lim, _ = ctl.step(ctl.initial_state(), 10.0, 0.2, 0)
    assert lim == pytest.approx(0.2 * (due / 10.0) ** 1.5, rel=1e-6)


def test_the_dual_step_decreases_as_one_over_the_queries_to_the_horizon_step():
    """``decreasing_step``: ``dual_step(k) = min(1, max(1 / (g (k - 1)), 1 / (r H)))``, g = 0.5: 1 at the
    second query (mu
    becomes the mean of the first two look-aheads), 0.4 at the sixth, then 1/(r H) = 0.128 at B = 4 from
    the 17th query on; at B = 0.5 the horizon step is 1 throughout."""
    ctl = BudgetController(4.0, decreasing_step=True)
    assert BudgetController(4.0).dual_step(2) == ctl.step_size             # the default: constant
    assert [ctl.dual_step(k) for k in (2, 3, 6)] == pytest.approx([1.0, 1.0, 0.4])
    assert ctl.dual_step(17) == pytest.approx(ctl.step_size) == pytest.approx(60.0 / (0.98 * 4.0 * 120.0))
    assert ctl.dual_step(100) == ctl.step_size
    assert all(BudgetController(0.5, decreasing_step=True).dual_step(k) == 1.0 for k in (2, 5, 50))


def test_controller_is_a_pure_function_of_its_state():
    ctl = BudgetController(2.0)
    s = ctl.initial_state()
    r1 = ctl.step(s, 1.0, 0.3, 0)
    r2 = ctl.step(s, 1.0, 0.3, 0)
    assert r1[0] == r2[0] and r1[1] == r2[1] and np.array_equal(r1[2], r2[2])
    assert np.all(s[BUDGET_STATE.size:] == -np.inf)             # the input state is not modified


# ----------------------------------------------------------------------------- configuration

def test_budget_config_loads_and_carries_the_gates():
    assert "budget" in TRIGGERS
    sc = apply_overrides(Scenario(), ["trigger.kind=budget", "trigger.budget_per_min=2", "trigger.ra_lim=0.25"])
    assert sc.trigger == BudgetEvent(budget_per_min=2.0, ra_lim=0.25)
    assert apply_overrides(sc, ["trigger.measure_growth=true"]).trigger.measure_growth is True
    exp = parse_experiment("scenario: {trigger: {kind: budget, budget_bytes_per_s: 3.2, abrupt_motion: false}}")
    assert exp.scenario.trigger.queries_per_min == pytest.approx(6.0)
    assert exp.scenario.trigger.abrupt_motion is False
    exp = parse_experiment("scenario: {trigger: !BudgetEvent {budget_per_min: 4, query_bytes: 64}}")
    assert exp.scenario.trigger.budget_per_min == 4.0


@pytest.mark.parametrize("overrides, message", [
    (["trigger.budget_per_min=0"], "needs a budget > 0"),
    ([], "needs a budget > 0"),
    (["trigger.budget_per_min=-1"], r"trigger.budget_per_min = -1.0 is out of range; allowed > 0, or 0 to leave it unset"),
    (["trigger.budget_per_min=nan"], "expected a finite number"),
    (["trigger.budget_per_min=inf"], "expected a finite number"),
    (["trigger.budget_per_min=1200.5"], r"more than one query per step \(Ts = 0.05 s: at most 1200 per minute\)"),
    (["trigger.budget_bytes_per_s=641"], "1201.88 queries per minute at 32 B"),
    (["trigger.budget_per_min=2", "trigger.budget_bytes_per_s=10"], "not both"),
    (["trigger.budget_per_min=2", "trigger.ra_lim=0"], "trigger.ra_lim = 0.0 is out of range"),
    (["trigger.budget_per_min=2", "Ts=0.1", "trigger.budget_per_min=700"], "at most 600 per minute"),
])
def test_bad_budgets_are_refused(overrides, message):
    with pytest.raises(ConfigError, match=message):
        apply_overrides(Scenario(), ["trigger.kind=budget"] + overrides)


def test_one_query_per_step_is_allowed():
    assert apply_overrides(Scenario(), ["trigger.kind=budget", "trigger.budget_per_min=1200"]).trigger.budget_per_min == 1200


@pytest.mark.parametrize("value", ["0", "-2", "nan", "5000"])
def test_cli_refuses_a_bad_budget_in_one_line_with_exit_2(value, capsys):
    rc = cli.main(["run", DIAGRAM, "--set", "duration=600", "--set", "trigger.kind=budget",
                   "--set", f"trigger.budget_per_min={value}", "--jobs", "1", "--out", "unused"])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and err.startswith("evloc: configuration error: trigger.")


# ----------------------------------------------------------------------------- the diagram

def test_square_diagram_meets_each_budget_within_10_percent():
    """The issue's command (evloc run diagrams/differential_square_30min.yaml --set duration=600 --set
    trigger.kind=budget --set trigger.budget_per_min=B), its KF EBGC variant: 10 B +- 10 % link requests,
    at most ceil(B) in any closed 60 s window (request times from the replies: t_reply - T_ss). The counts
    are round(0.98 * 10 B) = 5, 10, 20, 39, 78 to one query (the bucket fills at r = 0.98 B / 60 per s and
    the first query is due half an interval in, t1 = 0.5 / r, so n = 1/2 + r (600 s - t1) = 600 r)."""
    from evloc_drake.scenarios.builder import run_scenario
    from evloc_drake.systems.ports import REPLY
    exp = load_experiment(DIAGRAM)
    for budget in (0.5, 1.0, 2.0, 4.0, 8.0):
        runs = dict(variant_scenarios(exp, ["duration=600", "trigger.kind=budget", f"trigger.budget_per_min={budget:g}"]))
        sc = runs["KF EBGC"]
        assert type(sc.trigger) is BudgetEvent and sc.trigger.budget_per_min == budget
        r = run_scenario(sc)
        assert abs(r.metrics.global_queries - 10 * budget) <= 0.1 * 10 * budget, (budget, r.metrics.global_queries)
        assert abs(r.metrics.global_queries - round(0.98 * 10 * budget)) <= 1, (budget, r.metrics.global_queries)
        seq = r.replies[:, REPLY.seq]
        first = np.r_[0, np.nonzero(np.diff(seq) > 0)[0] + 1]
        first = first[seq[first] > 0]
        sent = r.replies[first, REPLY.t_reply] - r.replies[first, REPLY.T_ss]
        assert max_in_window(sent, 60.0) <= math.ceil(budget)
        assert r.metrics.rmse < 0.1


# ----------------------------------------------------------------------------- the group budget (ECLA)

def simulate_group(budget, growth, duration=1200.0, ra_lim0=3.0, cost=2, sends=None, **kw):
    """Robots sharing one GroupBudget; robot i's R_A = growth[i] * tau after its last exchange (a = 1), a
    neighbour always in range, each exchange ``cost`` messages (request + reply). Returns (exchanges per
    robot, the budget); ``sends`` (a list) collects the send times."""
    from evloc_drake.estimation import cooperative as co
    from evloc_drake.estimation.budget import GroupBudget
    from evloc_drake.estimation.events import area_ratio
    gb = GroupBudget(budget, ra_lim0=ra_lim0, **kw)
    cfg = co.TriggerConfig(ra_lim=math.inf)
    unit = area_ratio(np.eye(2), cfg.robot_area)               # R_A of P_xy = I: R_A(s I) = s unit
    triggers = [co.CooperativeTrigger(cfg) for _ in growth]
    last, counts = [0.0] * len(growth), [0] * len(growth)
    for k in range(int(round(duration / TS)) + 1):
        t = k * TS
        for i, c in enumerate(growth):
            P = np.eye(3) * (1e-9 + c * (t - last[i])) / unit
            if gb.event(triggers[i], P, [9], None, t) & co.EV_AREA:
                gb.spend(t, cost)
                last[i], counts[i] = t, counts[i] + 1
                if sends is not None:
                    sends.extend([t] * cost)
    return counts, gb


def test_group_budget_meets_the_rate_and_spends_it_where_ra_grows_fastest():
    """Two robots, R_A growing 4x faster on the second, 12 messages per minute shared: the group sends
    12 / min to 5 % over 20 min (11.5: the hard window, 12 in any 60 s, costs the slots an uneven
    interval leaves), never more than 12 in a closed 60-s window, and on one shared limit L the intervals
    are L / c_i, so the second robot makes 4x the exchanges of the first (to 15 %), which an even split of
    the budget would not."""
    sends = []
    counts, gb = simulate_group(12.0, [0.01, 0.04], sends=sends)
    assert gb.messages_per_min() == pytest.approx(12.0, rel=0.05)
    assert max_in_window(np.array(sends), 60.0) <= 12
    assert counts[1] / counts[0] == pytest.approx(4.0, rel=0.15)
    assert sum(counts) * 2 == gb.sent


def test_group_budget_window_holds_where_the_rate_alone_would_break_it():
    """Three robots whose R_A grows at once after a common start (an encounter: every limit crossed
    together), 20 messages per minute: without the window the PI alone sends more than 20 in 60 s (the
    check is not vacuous: 90 in the first minute), with it never more than 20; the rate stays within 10 %, the held events are
    counted, and with the window no robot starves (each makes at least a quarter of its even share)."""
    free, held = [], []
    _, gb0 = simulate_group(20.0, [0.2, 0.2, 0.2], ra_lim0=0.05, sends=free, window=False)
    counts, gb = simulate_group(20.0, [0.2, 0.2, 0.2], ra_lim0=0.05, sends=held)
    assert max_in_window(np.array(free), 60.0) > 20
    assert max_in_window(np.array(held), 60.0) <= 20
    assert gb.messages_per_min() == pytest.approx(20.0, rel=0.10)
    assert gb.held > 0 and gb0.held == 0
    assert min(counts) >= 0.25 * sum(counts) / 3


@pytest.mark.parametrize("ra_lim0", [0.05, 300.0])
def test_group_budget_converges_from_a_far_first_limit(ra_lim0):
    """A first limit 100x too high or too low: the rate is still met to 5 % over 20 min."""
    _, gb = simulate_group(30.0, [0.02, 0.05, 0.1], ra_lim0=ra_lim0)
    assert gb.messages_per_min() == pytest.approx(30.0, rel=0.05)


def test_group_budget_stops_pushes_over_budget_and_refuses_bad_budgets():
    from evloc_drake.estimation.budget import GroupBudget
    gb = GroupBudget(6.0)
    gb.spend(0.0, 1)
    assert gb.push_allowed(5.0) is False             # 0.5 messages earned, 1 spent
    assert gb.push_allowed(10.0) is True             # 1 earned
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="messages_per_min"):
            GroupBudget(bad)


def test_mrclam_group_budget_is_met_within_10_percent_and_holds_every_60_s_window():
    """MRCLAM 6, ECLA (batched, pushes), 300 s from the start: the group's messages (every kind, counted
    once when sent) per minute are the budget to 10 % at 30 and 60 per minute (28.6 and 56.2: the hard
    window costs the slots an uneven demand leaves), and no closed 60-s window holds more than B (without
    the window: 29 at 20 per minute); a negative budget is refused."""
    from evloc_drake.data import mrclam as mc
    from evloc_drake.estimation import mrclam_replay as rp
    path = mc.find_data_dir()
    if path is None:
        pytest.skip("MRCLAM_Dataset6 not found (set EVLOC_DATA or place shared/data beside the repo)")
    data = mc.load_mrclam(path)
    for budget in (30.0, 60.0):
        r = rp.replay(data, rp.ReplayConfig(advanced=(1,), message_budget_per_min=budget, duration=300.0,
                                            keep_log=True))
        span = r.t[-1] - r.t[0]
        per_min = 60.0 * sum(r.log.sent.values()) / span
        assert per_min == pytest.approx(budget, rel=0.10), (budget, per_min)
        sent = np.array(sorted(e.t for e in r.log.entries if e.direction == "tx"))
        assert sent.size == sum(r.log.sent.values())
        assert max_in_window(sent, 60.0) <= budget
        assert "budget" in r.config.label()
    with pytest.raises(ConfigError, match="message_budget_per_min"):
        rp.ReplayConfig(message_budget_per_min=-1.0)


def test_a_budget_cell_rmse_band_against_the_fixed_limit_with_the_same_queries():
    """The 10-min square at B = 8 (seed 1; a cell of ``python benchmarks/budget.py``): the budget trigger
    makes 78 queries at 0.0163 m RMSE (with its default turn guard; 0.0166 m without); the fixed R_A,lim
    that meets the same target on this path (0.113, interpolated from the benchmark's fixed sweep: 83
    queries) has 0.0228 m, so the ratio is 0.71. Both are pinned (RMSE to 8 %, ratio to +-0.1). Injected
    bugs that spend the same queries at other times leave the band (one run is a lottery of where the fixes
    land, so they leave it downwards as well): the dual step without its 1/(r H) scale (0.0136 m), R_A from
    the (x, theta) block of P (0.0147 m)."""
    from evloc_drake.scenarios.builder import run_scenario
    base = apply_overrides(load_experiment(DIAGRAM).scenario, ["duration=600", "seed=1"])
    budget = run_scenario(apply_overrides(base, ["trigger.kind=budget", "trigger.budget_per_min=8"])).metrics
    fixed = run_scenario(apply_overrides(base, ["trigger.ra_lim=0.113"])).metrics
    assert abs(budget.global_queries - 78) <= 2 and abs(fixed.global_queries - 83) <= 2
    assert budget.rmse == pytest.approx(0.0163, rel=0.08)
    assert fixed.rmse == pytest.approx(0.0228, rel=0.08)
    assert budget.rmse / fixed.rmse == pytest.approx(0.71, abs=0.10)


def test_most_in_window_counts_every_closed_60_s_window():
    from evloc_drake.estimation.budget import most_in_window
    assert most_in_window([]) == 0
    assert most_in_window([0.0, 60.0]) == 2                    # closed: [0, 60] holds both
    assert most_in_window([0.0, 60.001]) == 1
    assert most_in_window([5.0, 0.0, 30.0, 61.0, 64.0, 90.5]) == 4   # [30, 90] or [5, 65]: 4; [0, 60]: 3


def test_run_line_says_what_a_gate_held_and_the_budget_missed(tmp_path, capsys):
    """At 0.24 m/s with a fixed 0.15 m look-ahead (``navigation.lookahead_time=0``) the robot weaves and the
    thesis's abrupt-motion gate is closed (the wheels' PID error stays above 2 rad/s):
    ``evloc run`` says so, and that the budget of 4 per minute sent at most 1 of its 4 queries in 60 s,
    instead of a bare 0 in the queries column. The local-only rows have no gate."""
    rc = cli.main(["run", DIAGRAM, "--set", "duration=60", "--set", "navigation.speed=0.24",
                   "--set", "navigation.lookahead_time=0",
                   "--set", "trigger.kind=budget", "--set", "trigger.budget_per_min=4",
                   "--jobs", "1", "--out", str(tmp_path)])
    assert rc == 0
    lines = capsys.readouterr().out.splitlines()
    assert "30 min (thesis Table 9.3); --set duration, the file's 1800 s overridden  [profile thesis; 60 s simulated]" in lines[0]
    ebgc = next(line for line in lines if line.startswith("KF EBGC:"))
    closed = float(ebgc.split("abrupt-motion gate closed ")[1].split(" %")[0])
    held = float(ebgc.split("requests held ")[1].split(" s in all")[0])
    assert closed >= 90 and 20 <= held <= 60, ebgc
    sent = int(ebgc.split("budget 4/min: ")[1].split(" of 4 (")[0].split()[0])
    assert sent <= 1 and f"({100 * (sent / 4 - 1):+.1f} %)" in ebgc, ebgc
    local = next(line for line in lines if line.startswith("KF (local):"))
    assert "gate" not in local and "budget" not in local
    saved = json.loads((tmp_path / "results.json").read_text())
    assert next(r for r in saved if r["label"] == "KF EBGC")["request_held_s"] == pytest.approx(held, abs=0.5)


def test_gps_gate_share_is_reported_on_the_gps_diagram():
    """``diagrams/ackermann_gps_outdoor.yaml`` for 120 s: the EBGC run reports the GPS gate closed for the
    share of steps whose satellite count fails N_sat > 6 (the GPS model's own count, computed here), and
    the local-only odometry row reports no gate."""
    from evloc_drake.scenarios.builder import run_scenario
    from evloc_drake.scenarios.config import variant_scenarios
    from evloc_drake.scenarios.world import get_global_sensor
    from evloc_drake.estimation import events
    exp = load_experiment("diagrams/ackermann_gps_outdoor.yaml")
    runs = dict(variant_scenarios(exp, ["duration=120"]))
    ebgc = run_scenario(runs["KF2e4m GPS EBGC"])
    sc = ebgc.scenario
    gps = get_global_sensor("gps").make(sc)
    steps = int(round(sc.duration / sc.Ts))
    shut = [not events.gps_gate(gps.model.n_sat(gps.model.fix_index(k * sc.Ts) / gps.cfg.rate), 6)
            for k in range(steps)]
    closed, held = ebgc.gates["gps_gate"]
    assert closed == pytest.approx(sum(shut) * sc.Ts, abs=1e-6) and 0 < closed < sc.duration
    assert 0 <= held <= closed
    assert run_scenario(runs["odometry"]).gates == {}


def _budget_bench():
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "budget.py"
    spec = importlib.util.spec_from_file_location("budget_bench", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


@pytest.mark.parametrize("args, message", [
    (["--budgets", "0"], "--budgets '0': 0 is not a finite number > 0"),
    (["--budgets", "-1"], "--budgets '-1': -1 is not a finite number > 0"),
    (["--budgets", "2,nan"], "nan is not a finite number > 0"),
    (["--budgets", "1200.5"], "--budgets 1200.5: trigger.budget_per_min = 1200.5 is more than one query per step"),
    (["--budgets", "2", "--budget-set", "trigger.late_band=-1"], "--budgets 2 with --budget-set trigger.late_band=-1:"),
    (["--limits", "0.5,x"], "--limits '0.5,x': expected numbers"),
    (["--group", "-5"], "--group '-5'"),
    (["--coop", "0"], "--coop '0'"),
    (["--seeds", "1-2-3"], "--seeds '1-2-3': expected A-B"),
    (["--seeds", "3-1"], "names no seed"),
    (["--diagnose", "circle:0"], "--diagnose circle:0: trigger.kind=budget needs a budget > 0"),
    (["--diagnose", "circle"], "is not COND:B"),
    (["--diagnose", "circle:x"], "is not a number"),
    (["--diagnose", "foo:1"], "unknown condition 'foo'"),
    (["--conditions", "square,foo"], "--conditions: unknown condition 'foo'"),
    (["--parts", "direct", "--direct-cells", "circle:3"], "--direct-cells circle:3: the cell is not run"),
    (["--parts", "direct", "--direct-cells", "q4:1"], "--direct-cells q4:1: the cell is not run"),
])
def test_budget_benchmark_refuses_bad_arguments_in_one_line(args, message, tmp_path, capsys, monkeypatch):
    """``python benchmarks/budget.py`` with a bad budget, number or cell: one line naming the flag on
    stderr, exit 2, and no run started."""
    bench = _budget_bench()
    def no_run(*a, **k):
        raise AssertionError("a run was started")
    for name in ("run", "traced_run", "run_all", "group_main", "coop_main", "diagnose_main"):
        if hasattr(bench, name):
            monkeypatch.setattr(bench, name, no_run)
    assert bench.main(args + ["--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("budget.py: ") and message in err, err


@pytest.mark.parametrize("args", [
    [], ["--group", "20,40,60"], ["--coop", "20,30,40"], ["--parts", "report"], ["--direct-cells", ""],
    ["--seeds", "1,2,5"], ["--diagnose", "circle:1,fast:4"], ["--diagnose", "circle:1,"], ["--budgets", "0.5, 1"],
    ["--parts", "direct", "--direct-cells", "circle:1.0,fast:4"], ["--budgets", "1200"],
    ["--budget-set", "trigger.decreasing_step=true,trigger.late_band=0.5"],
])
def test_budget_benchmark_accepts_valid_command_lines(args):
    bench = _budget_bench()
    assert bench.bad_arguments(bench.build_parser().parse_args(args)) is None


def test_run_line_budget_part_by_hand():
    """The budget part of the run line for stub runs: 40 queries against 40.01 (no "-0.0 %"), one query
    (singular), a byte budget named, and nothing without a global sensor."""
    from types import SimpleNamespace
    def line(trigger, queries, sensor="camera", gates=None):
        sc = SimpleNamespace(duration=600.0, global_sensor=sensor, trigger=trigger)
        return cli._gates_and_budget(SimpleNamespace(scenario=sc, gates=gates or {},
                                                     metrics=SimpleNamespace(global_queries=queries)))
    per_min = SimpleNamespace(kind="budget", queries_per_min=4.001, budget_bytes_per_s=0.0)
    assert line(per_min, 40) == "; budget 4.001/min: 40 queries of 40.01 (+0.0 %)"
    assert line(per_min, 1).endswith(": 1 query of 40.01 (-97.5 %)")
    by_bytes = SimpleNamespace(kind="budget", queries_per_min=2.0, budget_bytes_per_s=1.0666667)
    assert line(by_bytes, 20) == "; budget 2/min (1.06667 B/s): 20 queries of 20 (+0.0 %)"
    assert line(per_min, 0, sensor="none") == ""
    assert line(SimpleNamespace(kind="ellipse"), 7, gates={"abrupt_motion": (300.0, 120.4)}) == (
        "; abrupt-motion gate closed 50.0 % of the run, requests held 120 s in all")
