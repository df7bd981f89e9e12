"""A message budget for the event trigger: adapt R_A,lim online so the queries meet a rate.

The thesis's event R_A > R_A,lim (6.6)-(6.7) is tuned by hand; the right limit moves with path, speed and
noise, and the thesis names online adaptation of the event levels as future work. This controller takes a
budget of B queries per minute instead and keeps the event form, so the queries still go where the pose
covariance is largest (variance-based triggering, Trimpe & D'Andrea 2014, "Event-based state estimation
with variance-based triggering", IEEE TAC 59(12)):

- **Hard constraint (sliding window).** At most ``N_w = ceil(B)`` queries in any window of
  ``W = 60 N_w / B`` s (W = 60 s for integer B), so never more than ceil(B) in any 60 s and never more
  than B/60 per s on average. A query is only started when the queries seen in the closed window
  ``[t - W, t]`` leave room for one more; the controller stamps a query when its reply is seen, which is
  no earlier than the request, so the window is met however long the link or a gate delays the request.
  One query is outstanding at a time (the trigger holds its request until the reply is seen).
- **Rate (a token bucket and dual ascent on log R_A,lim).** The Lagrangian relaxation of "least error
  with B queries per minute" is a fixed threshold on the covariance, the threshold being the multiplier of
  the rate constraint (Wu, Jia, Johansson, Shi 2013, "Event-based sensor data scheduling: trade-off
  between communication rate and estimation quality", IEEE TAC 58(4)). So the limit ``mu`` (log R_A,lim)
  is held constant between queries, as a fixed limit would be, and the queries fall where R_A crosses
  it; only at each query is ``mu`` moved, by stochastic dual ascent on the rate with the step
  ``eta = 1 / (r H)`` (one over the queries in the horizon H = 120 s, at most 1; larger at the first
  queries with ``decreasing_step``):
  ``mu <- mu + eta (g (m - mu) - k_i (b - 1/2))``. ``m`` is the look-ahead: the log of the fixed limit
  that would have fired this cycle after the target growth time ``1/r`` less the request-to-reply time,
  from the R_A seen when the request went out, grown like tau^a (the position variance of a random walk
  grows linearly, of an integrated one cubically: a = 1.5 in between; ``measure_growth`` uses instead the
  cycle's own exponent, the log-log slope of R_A between a checkpoint at tau = 1, 2, 4 ... s and the
  request, for filters whose R_A grows unlike the prior). ``b`` is a token bucket filled at
  ``r = (1 - margin) B/60`` per s (capped at ``N_w``) and emptied by one per query; queries are due at
  half a token, so ``b - 1/2`` is the count's debt, and the integral term keeps the count on
  ``1/2 + r (t - t1)``. A debt that the window, the spacing or the turn guard caused (they held the
  request: ``blocked``) is not integrated (conditional integration, the anti-windup), nor the lateness a
  request accrued after it went out past twice the measured round trip (a gate downstream, e.g. the
  abrupt-motion inhibit, held it: the limit fired on time). The margin (2 %) leaves the window room: at the full rate B the window
  would fix every query time and the event would choose nothing. The small step is what lets the
  covariance choose: a step of one per query would make every interval 1/r, i.e. a periodic trigger.
- **Spacing** (:attr:`BudgetController.min_spacing`). A request needs a quarter of the budget interval,
  15 / B s, since the last reply. Without it a backlog (tokens piled up while a gate held the requests) is
  spent in a burst one round trip apart, each fix finding R_A just reset, and the window, re-opening as each
  burst leaves it, repeats the burst every W for as long as the debt lasts (the 2 % margin pays it at
  0.02 B per minute: 23 min for the 3.7 tokens of a 30-s hold at B = 8). With it the backlog is paid at up to
  four times the budget's rate, one spacing apart; the window still repeats that cluster (4 queries 2 s apart
  at B = 8) every minute while the debt lasts, but no fix comes one round trip after another. On the target
  rate (intervals 1 / r) it does not bind: half the interval changed no run on the benchmark's square,
  circle, double square and 0.28 m/s at B = 4 and 8 (8 seeds), so a quarter cannot there either. Where the
  abrupt-motion gate is closed about 80 % of the time (the square at 0.21 m/s) it binds: half the interval
  sent fewer queries than no spacing at a lower RMSE (B = 8: 53 against 70 of 80, 0.81 of its RMSE, paired); a
  quarter was chosen over half after measuring both there (60 of 80, 0.91 of half's RMSE, paired).
- **Overdue.** While a query is overdue (b > 1/2, or past ``late_band`` tokens more) the limit falls by
  k_p per token of lateness, and a full bucket lowers ``mu`` at that rate, so a first limit far too high
  cannot stall the trigger. The first query sets the phase (the bucket restarts at half a token) and
  ``mu = m``.
- **Start** (``start_due``, on by default). The bucket starts empty, so the first query is due half an
  interval after the start (the count n(t) = 1/2 + r (t - t1) still rounds to r t), and before it the
  limit is the prior growth law's prediction of R_A at that due time from the R_A seen now, i.e. the
  first query is sent when due (:meth:`start_log_limit`). Without it the first query goes when R_A first
  passes the configured ``ra_lim0`` (0.5: about 17 s in on the square, at every B), which at B <= 1 spends
  one of 5 or 10 queries where the error is still small and, where the window allows one query per
  window (N_w = 1), shifts every later query by the same amount. Paired on the benchmark's seeds it gives
  0.64-1.00 of the RMSE without it at B <= 1 (1.08 on the square at B = 0.5; circle B = 1: 1.19 -> 1.11 of
  the best fixed limit; 0.28 m/s B = 0.5: 1.19 -> 0.77) and 1.10-1.27 at 0.28 m/s for B >= 2, where the
  shifted phase moves the fixes relative to the corners (README, budget section).
- **Turn guard** (``turn_guard``). The simplified correction (8.2) sets the heading to the camera's, and
  neither it nor (8.1) moves the heading for the delay, so a fix captured while the robot turns at
  omega is applied about omega d off (d the fix's age: more than the round trip). A budget trigger
  chooses *when* to spend a scarce query, so it holds a due query while that error would exceed the
  fix's own heading sigma: ``|omega| d > turn_sigma`` (the scenario's global sensor's heading sigma,
  systems.budget_trigger.resolve_turn_sigma), omega from the robot's heading estimate (its
  gyro and encoders; the step that applied a fix is skipped) and d its measured round trip, request to
  reply (it falls at once to a shorter one and rises by a quarter of a longer one, counting at most
  twice d, since a gate can hold a request). The thesis's abrupt-motion inhibit (L13405-13440) holds
  requests on the same ground (a fix is poor during abrupt motion); variance-based triggering (Trimpe &
  D'Andrea 2014) fires on the prior's variance but assumes the measurement's noise does not depend on
  when it is taken, which the stale heading breaks. The hold ends when the turn does, after a quarter
  turn swept since the hold began (sum of |omega| dt: a corner is one), or once the query is a quarter
  token late (1/(4 r) for one due on time; one already that late is not held); its lateness is not integrated (as a window block), and the bucket still counts the
  tokens, so the count and the window are kept. On by default: over the benchmark's 20 cells (4 paths or
  speeds x 5 budgets, 8 seeds) it lowers the RMSE's geometric mean over the best fixed limit from 1.07 to
  0.87 at the same counts (README, budget section); ``turn_guard=False`` is the controller without it.
- **Options (off by default).** ``decreasing_step``: the dual step at the k-th query is
  ``max(1 / (g (k - 1)), 1 / (r H))``, at most 1, so the first look-aheads are averaged (Robbins & Monro
  1951, "A stochastic approximation method", Ann. Math. Stat. 22: the step 1/k) before the constant step
  tracks a limit that moves with the path (constant-step stochastic approximation, Kushner & Yin 2003,
  "Stochastic approximation and recursive algorithms", ch. 8). ``late_band``: the limit falls only past
  that many tokens of lateness (where the window can catch a late query up, N_w >= 2), so queries stay on
  R_A crossings instead of the limit sinking under a flat R_A (the square's in-place turns, where a fix
  sets the heading far off: the simplified correction (8.2) takes the camera's heading, stale by the
  link's delay). With ``start_due`` they bring a noise-free cubic R_A ramp (the prior exponent wrong) from
  1.46 (none of the three) and 1.12 (``start_due`` alone) to 1.01 of the best fixed limit's RMSE at B = 4
  (tests/test_budget.py); on the simulated paths they move where the fixes land relative to the corners,
  which decides the RMSE more than the limit does, so they are not the default (README, budget section).
- **Gains.** With R_A ~ tau^a' a query corrects the fraction eta (g a + k_i) / a' of the log error in
  the limit; g = 0.5, k_i = 0.5, a = 1.5 keep it below 1 (no overshoot) for a' >= 1.25 eta and below 2
  (stable) for a' >= 0.63 eta. The window still caps the freedom: at 98 % of ceil(B) per 60 s the count
  in every minute is nearly fixed, so the event chooses the query times within the minute.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from evloc_drake.layouts import Layout

__all__ = ["BudgetController", "BUDGET_STATE", "GroupBudget", "queries_per_min", "window_size"]

WINDOW = 60.0          # s, the budget's window
B_REF = 0.5            # tokens left when a query is due: queries on the target rate

#: the controller's scalar state (then the window's query stamps, ``window_size`` of them)
BUDGET_STATE = Layout("BudgetState", ("t_last", "tokens", "mu", "seen", "outstanding", "queries",
                                           "blocked", "t_reset", "ra_sent", "t_sent",
                                           "tau_ck", "ra_ck", "tau_ck0", "ra_ck0", "a_sent",
                                           "theta_prev", "have_theta", "omega", "rtt", "defer_start", "defer_angle",
                                           "deferred"))


def window_size(budget_per_min: float):
    """``(N_w, W)``: at most N_w = ceil(B) queries in any W = 60 N_w / B seconds."""
    n = max(1, math.ceil(budget_per_min - 1e-9))
    return n, WINDOW * n / budget_per_min


def queries_per_min(budget_per_min: float = 0.0, budget_bytes_per_s: float = 0.0, query_bytes: float = 1.0):
    """The budget in queries per minute, from either form (bytes per second / bytes per query)."""
    return budget_per_min if budget_per_min > 0 else 60.0 * budget_bytes_per_s / query_bytes


@dataclass(frozen=True)
class BudgetController:
    """Budget of ``budget_per_min`` queries per minute; ``ra_lim0`` the first R_A,lim. Pure functions of a
    state vector (:meth:`initial_state`, :meth:`step`) so a Drake system keeps it in discrete state."""
    budget_per_min: float
    ra_lim0: float = 0.5
    k_p: float = 2.0
    k_i: float = 0.5
    gain: float = 0.5
    horizon: float = 120.0
    margin: float = 0.02
    start_due: bool = True
    decreasing_step: bool = False
    late_band: float = 0.0
    growth_exponent: float = 1.5
    exponent_range: tuple = (0.5, 3.0)
    measure_growth: bool = False
    log_lim_range: tuple = (math.log(1e-4), math.log(1e4))
    turn_guard: bool = True
    turn_sigma: float = 0.01

    def __post_init__(self):
        if not (math.isfinite(self.budget_per_min) and self.budget_per_min > 0):
            raise ValueError(f"budget_per_min = {self.budget_per_min!r} must be a finite number > 0")
        if not (math.isfinite(self.ra_lim0) and self.ra_lim0 > 0):
            raise ValueError(f"ra_lim0 = {self.ra_lim0!r} must be a finite number > 0")
        if not (math.isfinite(self.late_band) and self.late_band >= 0):
            raise ValueError(f"late_band = {self.late_band!r} must be a finite number >= 0")
        if not (math.isfinite(self.turn_sigma) and self.turn_sigma > 0):
            raise ValueError(f"turn_sigma = {self.turn_sigma!r} must be a finite number > 0")

    @property
    def rate(self) -> float:
        """Target rate, queries per second."""
        return (1.0 - self.margin) * self.budget_per_min / 60.0

    @property
    def step_size(self) -> float:
        """The dual step per query: one over the queries in ``horizon`` s (at most 1), so the limit moves
        on the time scale of the horizon, not of one query interval."""
        return min(1.0, 1.0 / (self.rate * self.horizon))

    def dual_step(self, k: int) -> float:
        """The step at the k-th query (k >= 2): ``1 / (r H)``; with ``decreasing_step``
        ``max(1 / (g (k - 1)), 1 / (r H))``, at most 1. While the
        first term is the larger, ``mu`` is the running mean of the k - 1 look-aheads seen so far (the
        Robbins-Monro step 1/k, the least-variance estimate of a fixed limit); then the constant step,
        which tracks a limit that moves with the path (constant-step stochastic approximation, Kushner &
        Yin 2003, ch. 8)."""
        if not self.decreasing_step:
            return self.step_size
        return min(1.0, max(1.0 / (self.gain * max(k - 1, 1)), self.step_size))

    def start_log_limit(self, ra: float, tau: float, tokens: float, mu: float) -> float:
        """log R_A,lim before the first query with ``start_due``: the fixed limit that the prior growth law
        R_A ~ tau^a predicts R_A to reach when the first query is due (half a token, half an interval after the
        start), from the R_A seen now, ``tau`` s after the start. With the law exact it fires at the due
        time, and a faster R_A growth fires it no later (the overdue term). No upper clip: a prediction
        above ``log_lim_range`` is still the due time's (a clip there would fire an R_A above it at once).
        At ``tau <= 0`` (the start's own step: no growth seen yet) or with no R_A seen, +inf: no query
        (the due start is time-driven)."""
        lo, _ = self.log_lim_range
        if not (ra > 0 and tau > 0):
            return math.inf
        due = tau + max(B_REF - tokens, 0.0) / self.rate
        lim = math.log(ra) + self.growth_exponent * math.log(due / tau) - self.k_p * max(tokens - B_REF, 0.0)
        return max(lim, lo)

    @property
    def window(self):
        return window_size(self.budget_per_min)

    @property
    def min_spacing(self) -> float:
        """The least time from a query's reply to the next request: a quarter of the budget interval, 15 / B s
        (W / (4 N_w)). A backlog (a gate held the requests) is then paid at up to four times the budget's rate
        (the window caps it at B per 60 s), not in a burst of round trips whose fixes find R_A just reset; on
        the target rate (intervals 1 / r) it does not bind, and with R_A ~ tau^1.5 a fix sooner would find
        under (1/4)^1.5 = 12.5 % of the R_A a due one does."""
        return 0.25 * WINDOW / self.budget_per_min

    @property
    def state_size(self) -> int:
        return BUDGET_STATE.size + self.window[0]

    def initial_state(self, t0: float = 0.0) -> np.ndarray:
        s = np.full(self.state_size, -np.inf)
        tokens0 = B_REF - 0.5 if self.start_due else B_REF
        s[:BUDGET_STATE.size] = [t0, tokens0, math.log(self.ra_lim0), 0.0, 0.0, 0.0, 0.0, t0, 0.0, t0,
                                 0.0, 0.0, 0.0, 0.0, self.growth_exponent,
                                 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0]
        return s

    def log_limit(self, mu: float, tokens: float) -> float:
        """log R_A,lim now: ``mu``, lowered by k_p per token the query is overdue beyond ``late_band``
        (none while on time or less late)."""
        lo, hi = self.log_lim_range
        return min(max(mu - self.k_p * max(tokens - B_REF - self.overdue_band, 0.0), lo), hi)

    @property
    def overdue_band(self) -> float:
        """Tokens a query may be late before the limit falls: ``late_band`` where the window lets a late
        query be caught up (N_w >= 2 queries in a window), 0 where it does not (N_w = 1: the queries are at
        least W apart, W = 1.02 / r, so a late query stays late)."""
        return self.late_band if self.window[0] >= 2 else 0.0

    def target_growth_time(self, delay: float) -> float:
        """The R_A growth time (last reply to the next request) that puts the queries on the target rate:
        ``1/r`` less the request-to-reply time (at most half of it)."""
        period = 1.0 / self.rate
        return period - min(max(delay, 0.0), 0.5 * period)

    def look_ahead(self, ra: float, tau: float, target: float, mu: float, exponent=None) -> float:
        """log of the fixed R_A,lim that would have fired at ``target`` s after the last correction, from
        the R_A seen ``tau`` s after it: R_A grown like tau^exponent (the look-ahead on the predicted R_A
        growth; ``growth_exponent`` unless the cycle's own is given); ``mu`` if nothing was seen."""
        lo, hi = self.log_lim_range
        if not (ra > 0 and tau > 0 and target > 0):
            return mu
        a = self.growth_exponent if exponent is None else exponent
        return min(max(math.log(ra) + a * math.log(target / tau), lo), hi)

    def growth_estimate(self, tau: float, ra: float, tau_ck: float, ra_ck: float, tau_ck0: float, ra_ck0: float):
        """The cycle's R_A growth exponent d log R_A / d log tau between the request (``tau``, ``ra``) and
        the latest checkpoint at most tau / 1.5 (the checkpoints are R_A at tau = 1, 2, 4, ... s after the
        last correction), clipped to ``exponent_range``; ``growth_exponent`` if no checkpoint fits."""
        for tc, rc in ((tau_ck, ra_ck), (tau_ck0, ra_ck0)):
            if tc > 0 and rc > 0 and ra > 0 and tau >= 1.5 * tc:
                lo, hi = self.exponent_range
                return min(max(math.log(ra / rc) / math.log(tau / tc), lo), hi)
        return self.growth_exponent

    def window_count(self, stamps: np.ndarray, t: float) -> int:
        """Queries stamped in the closed window [t - W, t]."""
        return int(np.count_nonzero(stamps >= t - self.window[1] - 1e-9))

    def stale_heading(self, s: np.ndarray) -> float:
        """The heading a fix requested now would be off by when applied: |omega| d, the robot's yaw rate
        (from its own heading estimate) times its measured round trip (0 before the first reply)."""
        return abs(s[BUDGET_STATE.omega]) * s[BUDGET_STATE.rtt]

    def turning(self, s: np.ndarray) -> bool:
        """The stale heading exceeds ``turn_sigma`` (the global sensor's heading sigma)."""
        return self.stale_heading(s) > self.turn_sigma

    def update_heading(self, s: np.ndarray, theta, dt: float, new_reply: bool) -> None:
        """In place: the yaw rate from the change of the heading estimate over the step (kept through a
        step that applied a fix: the heading jumps there)."""
        S = BUDGET_STATE
        if theta is not None and math.isfinite(theta):
            if s[S.have_theta] > 0.5 and not new_reply and dt > 0:
                s[S.omega] = math.remainder(theta - s[S.theta_prev], 2.0 * math.pi) / dt
            s[S.theta_prev], s[S.have_theta] = theta, 1.0

    def update_round_trip(self, s: np.ndarray, sample: float) -> None:
        """In place: the round trip d (request to reply seen) falls at once to a shorter sample and rises by
        a quarter of a longer one's excess, counting at most 2 d (a request a gate held is not the link)."""
        S = BUDGET_STATE
        if not (sample > 0 and math.isfinite(sample)):
            return
        if s[S.rtt] <= 0 or sample < s[S.rtt]:
            s[S.rtt] = sample
        else:
            s[S.rtt] += 0.25 * (min(sample, 2.0 * s[S.rtt]) - s[S.rtt])

    def defers(self, s: np.ndarray, t: float, dt: float, tokens: float = 0.0) -> bool:
        """In place: whether the turn guard holds a due query now: while the robot turns, until it has
        turned a quarter turn since the first held step (a corner is one: its sum of |omega| dt), and only
        while the query is less than a quarter token late (a quarter of the query interval, 1 / (4 r), for
        a query due on time; a query already later, its predecessors held by a gate or the window, is not
        held, so holds do not add up to a lost count)."""
        S = BUDGET_STATE
        if not self.turn_guard or not self.turning(s):
            return False
        if s[S.defer_start] < 0:
            s[S.defer_start], s[S.defer_angle] = t, 0.0
            held = tokens < B_REF + 0.25
            s[S.deferred] += 1.0 if held else 0.0     # a query already late is sent, not counted as held
            return held
        s[S.defer_angle] += abs(s[S.omega]) * dt
        return s[S.defer_angle] < 0.5 * math.pi and tokens < B_REF + 0.25

    def step(self, state: np.ndarray, t: float, ra: float, replies_seen: float, theta=None):
        """``(request, ra_lim, new_state)`` at time ``t`` given the current R_A, the number of replies the
        filter has seen (a query is spent when its reply arrives) and the robot's heading estimate
        ``theta`` (for the turn guard; None: no guard). A pure function of its arguments."""
        S = BUDGET_STATE
        s = np.array(state, float)
        n_w, _ = self.window
        stamps = s[S.size:]
        dt = max(t - s[S.t_last], 0.0)
        self.update_heading(s, theta, dt, replies_seen > s[S.seen] + 0.5)
        tokens = s[S.tokens] + self.rate * dt
        mu = s[S.mu]
        lo, hi = self.log_lim_range
        if tokens > n_w:                    # a full bucket: tokens lost, the limit is far too high
            if s[S.blocked] < 0.5 and s[S.outstanding] < 0.5:
                mu = max(mu - self.k_p * (tokens - n_w), lo)
            tokens = float(n_w)
        for _ in range(int(round(replies_seen - s[S.seen]))):      # replies seen since the last step
            late = tokens - B_REF
            held = max(t - s[S.t_sent] - 2.0 * s[S.rtt], 0.0) if s[S.rtt] > 0 else 0.0
            late_link = late - self.rate * held     # less what accrued past twice the round trip: a gate held it
            self.update_round_trip(s, t - s[S.t_sent])
            target = self.target_growth_time(t - s[S.t_sent])
            seen_lim = self.look_ahead(s[S.ra_sent], s[S.t_sent] - s[S.t_reset], target, mu,
                                       s[S.a_sent] if self.measure_growth else None)
            if s[S.queries] == 0:               # the first query sets the phase and the limit
                mu, tokens = seen_lim, B_REF
            else:                               # dual ascent: towards this cycle's limit, minus the debt
                skip = s[S.blocked] > 0.5 and late > 0     # the window, the spacing or the guard made it late
                step = self.dual_step(int(s[S.queries]) + 1)
                mu = mu + step * (self.gain * (seen_lim - mu) - (0.0 if skip else self.k_i * late_link))
                mu = min(max(mu, lo), hi)
            s[S.blocked] = 0.0
            tokens -= 1.0
            stamps[np.argmin(stamps)] = t                           # replace the oldest stamp
            s[S.queries] += 1.0
            s[S.outstanding] = 0.0
            s[S.t_reset] = t
            s[S.tau_ck] = s[S.ra_ck] = s[S.tau_ck0] = s[S.ra_ck0] = 0.0
        s[S.seen] = max(replies_seen, s[S.seen])
        tau = t - s[S.t_reset]
        if s[S.outstanding] < 0.5 and tau >= max(2.0 * s[S.tau_ck], 1.0) and ra > 0:   # an R_A checkpoint
            s[S.tau_ck0], s[S.ra_ck0] = s[S.tau_ck], s[S.ra_ck]
            s[S.tau_ck], s[S.ra_ck] = tau, ra
        if s[S.queries] == 0 and self.start_due:    # before the first query: the prior growth law's limit
            log_lim = self.start_log_limit(ra, tau, tokens, mu)
        else:
            log_lim = self.log_limit(mu, tokens)
        ra_lim = math.exp(log_lim)
        request = s[S.outstanding] > 0.5
        if not request and ra > ra_lim:
            spaced = s[S.queries] < 0.5 or tau >= self.min_spacing - 1e-9
            room = self.window_count(stamps, t) + 1 <= n_w and spaced
            if room and self.defers(s, t, dt, tokens):
                s[S.blocked] = 1.0                  # held by the turn guard: its lateness is not integrated
            elif room:
                request = True
                s[S.defer_start] = -1.0
                s[S.outstanding], s[S.ra_sent], s[S.t_sent] = 1.0, ra, t
                s[S.a_sent] = self.growth_estimate(tau, ra, s[S.tau_ck], s[S.ra_ck], s[S.tau_ck0], s[S.ra_ck0])
            else:
                s[S.blocked] = 1.0
        s[S.t_last], s[S.tokens], s[S.mu] = t, tokens, mu
        s[S.size:] = stamps
        return request, ra_lim, s


def most_in_window(times, window: float = WINDOW) -> int:
    """The most of ``times`` in any closed window [t, t + window] (exact: the windows that start at each time)."""
    t = np.sort(np.asarray(times, dtype=float))
    if t.size == 0:
        return 0
    return int((np.searchsorted(t, t + window + 1e-9, side="right") - np.arange(t.size)).max())


class GroupBudget:
    """A message budget shared by a group of cooperative agents (ECLA, Alg. 14): ``messages_per_min``
    cooperative messages per minute over the whole group, every kind (requests, replies, pushes), counted
    when sent. It is mutable state of the group: the in-process numpy replay shares one object between
    every robot's :class:`~evloc_drake.estimation.coop_agent.CoopAgent` (``agent.budget``); the Drake group
    diagram (``coop.message_budget_per_min``, :class:`~evloc_drake.systems.group.CooperativeEstimators`)
    keeps one in its abstract state and copies it (:meth:`copy`) with the state each step.

    All robots fire on one shared limit, so the robot whose R_A is largest fires first: the budget goes
    where the covariance is largest across the group. The limit is a PI / dual-ascent update of log
    R_A,lim on the message count error ``e = r (t - t0) - sent`` (messages under the budget so far, the
    negative of Neely's virtual queue, "Stochastic network optimization", 2010):
    ``log R_A,lim = mu - k_p e``, ``d mu / dt = -k_i e``; ``e`` is clipped to +-one minute's budget (the
    anti-windup). With the message rate ~ R_A,lim^(-1/a), a ~ 1.5, the loop's damping is
    ``0.5 sqrt(k_p r / (a k_i))``: k_p = 0.1 per message, k_i = k_p / 60 s give 0.6-1 for 20-60 messages
    per minute. A push is sent only while the group is within budget (e >= 0).

    **The 60-s window** (at most ``floor(B)`` messages in any 60 s, ``window=True``). An event needs room
    in the closed window [t - 60 s, t] for its exchange, a request and a reply per neighbour in D_r (``2 n``),
    which it reserves until they are sent (or ``hold`` s pass: replies that never came), a push for one and a
    retry for its pairs; a batched exchange asks :meth:`pair` for each neighbour it requests (they are the
    ones seen since the event, not those the event reserved for). An event without room is held
    (every reason, counted in ``held``) and the integral stops meanwhile (conditional integration), or the
    count's debt would lower the limit until every robot is above it and the first in the loop takes every
    free slot. A congestion price keeps the free slots for the largest R_A: the limit rises by
    ``price`` (log) as the window fills from half to full (Kelly's shadow price of a shared link, "Charging
    and rate control for elastic traffic", 1997), so near a full window only a robot far above the limit
    fires. ``price = ln 4``: at a full window R_A must be 4 times the limit.
    """

    def __init__(self, messages_per_min: float, ra_lim0: float = 3.0, k_p: float = 0.1, k_i=None,
                 window: bool = True, price: float = math.log(4.0)):
        if not (math.isfinite(messages_per_min) and messages_per_min > 0):
            raise ValueError(f"messages_per_min = {messages_per_min!r} must be a finite number > 0")
        if not (math.isfinite(ra_lim0) and ra_lim0 > 0):
            raise ValueError(f"ra_lim0 = {ra_lim0!r} must be a finite number > 0")
        self.budget_per_min = float(messages_per_min)
        self.rate = self.budget_per_min / WINDOW
        self.k_p = float(k_p)
        self.k_i = self.k_p / WINDOW if k_i is None else float(k_i)
        self.mu = math.log(ra_lim0)
        self.t0 = None
        self.t = None
        self.sent = 0
        self.stamps = []                     # send times of the last 60 s
        self.events = 0
        self.window = bool(window)
        self.cap = max(1, math.floor(self.budget_per_min + 1e-9))   # messages in any 60 s
        self.price = float(price)
        self.held = 0                        # events held for want of room in the window
        self.blocked = False                 # the last event was held: do not integrate the debt
        self.push_reserve = 2                # a push leaves room for one exchange (request + reply)
        self.queue = [None, 0.0, 0.0]        # [t, largest R_A held at t, the same at the step before]
        self.hold = 1.2                      # s a reservation is kept: past the batch defer (1 s) and reply timeout (0.5 s)
        self.reserved = []                   # [expiry, messages] reserved by events, not yet sent

    def copy(self) -> "GroupBudget":
        """An independent copy (a Drake diagram's abstract state is cloned each step)."""
        c = GroupBudget.__new__(GroupBudget)
        c.__dict__.update(self.__dict__)
        c.stamps = list(self.stamps)
        c.reserved = [list(r) for r in self.reserved]
        return c

    def _advance(self, t):
        if t is None:
            t = self.t if self.t is not None else 0.0
        if self.t0 is None:
            self.t0 = self.t = t
        if t > self.t:                       # the integral of -k_i e over (self.t, t]
            if not (self.blocked and self.error(self.t) > 0):
                self.mu -= self.k_i * self.error(self.t) * (t - self.t)
            lo, hi = BudgetController.log_lim_range
            self.mu = min(max(self.mu, lo), hi)
            self.t = t
        self.stamps = [s for s in self.stamps if s >= t - WINDOW - 1e-9]     # the closed window
        self.reserved = [r for r in self.reserved if r[0] > t and r[1] > 0]
        return t

    def occupancy(self, t=None) -> int:
        """Messages sent in the closed window [t - 60 s, t], plus those reserved by exchanges under way."""
        t = self._advance(t)
        return len(self.stamps) + sum(r[1] for r in self.reserved)

    def room(self, t, n: int = 1) -> bool:
        """``n`` more messages fit in the 60-s window (always True without the window)."""
        return not self.window or self.occupancy(t) + n <= self.cap

    def error(self, t) -> float:
        """Messages under the budget at ``t`` (negative: over), clipped to +-one minute's budget."""
        e = self.rate * (t - self.t0) - self.sent
        return min(max(e, -self.budget_per_min), self.budget_per_min)

    def ra_lim(self, t=None) -> float:
        t = self._advance(t)
        lo, hi = BudgetController.log_lim_range
        fill = min(max(2.0 * self.occupancy(t) / self.cap - 1.0, 0.0), 1.0) if self.window else 0.0
        return math.exp(min(max(self.mu - self.k_p * self.error(t) + self.price * fill, lo), hi))

    def window_full(self, t) -> bool:
        return not self.room(t, 1)

    def event(self, trigger, P, neighbours, pose=None, t=None) -> int:
        """The agent's event (bit mask of ``cooperative.EV_*``) with E2 on the shared limit: R_A > R_A,lim
        now, a neighbour in D_r and room in the window. ``trigger``'s own E2 (its configured R_A,lim) is
        replaced; E4, E5 and E7 are kept."""
        from evloc_drake.estimation import cooperative as co
        reasons, ra = trigger.check(P, neighbours, pose)
        if reasons & co.EV_AREA:
            trigger.fired[co.EV_AREA] -= 1
        reasons &= ~co.EV_AREA
        t = self._advance(t)
        if ra > self.ra_lim(t) and set(neighbours):
            reasons |= co.EV_AREA
            trigger.fired[co.EV_AREA] += 1
        if reasons and not self.admit(t, ra, len(set(neighbours))):
            if reasons & co.EV_AREA:
                trigger.fired[co.EV_AREA] -= 1
            return 0
        return reasons

    def admit(self, t, ra: float, n_neighbours: int) -> bool:
        """An event of an agent at R_A ``ra`` with ``n_neighbours`` in D_r goes ahead: room in the window for
        its request and reply per neighbour (reserved now), and no larger R_A held at the step before;
        otherwise it is held (counted) and the integral stops."""
        t = self._advance(t)
        if self.queue[0] != t:                           # a new step: the held R_A move back one
            self.queue = [t, 0.0, self.queue[1]]
        cost = 2 * max(int(n_neighbours), 1)             # a request and a reply per neighbour
        if not self.room(t, cost) or ra < self.queue[2]:
            self.queue[1] = max(self.queue[1], ra)
            self.held += 1
            self.blocked = True
            return False
        self.blocked = False
        self.events += 1
        if self.window:
            self.reserved.append([t + self.hold, cost])
        return True

    def push_allowed(self, t) -> bool:
        """An altruistic push is sent while the group is not over its budget (e >= 0)."""
        t = self._advance(t)
        return self.error(t) >= 0.0 and self.room(t, 1 + self.push_reserve)

    def spend(self, t, n: int = 1):
        """``n`` messages sent at ``t``: stamped at the budget's clock if that is later (a message may carry
        its measurement's time, before the step that sends it)."""
        t = self._advance(t if self.t is None else max(t, self.t))
        self.sent += n
        self.stamps.extend([t] * n)
        left = n
        for r in self.reserved:              # the messages fill the reservations, oldest first
            used = min(r[1], left)
            r[1], left = r[1] - used, left - used
        self.reserved = [r for r in self.reserved if r[1] > 0]

    def claim(self, t, n: int) -> bool:
        """Room for ``n`` messages (an exchange's requests and replies): reserve them and return True."""
        if not self.room(t, n):
            return False
        if self.window:
            self.reserved.append([self.t + self.hold, int(n)])
        return True

    def pair(self, t) -> bool:
        """A request and its reply may be sent now: reserved by an event, or room in the window."""
        t = self._advance(t)
        return not self.window or sum(r[1] for r in self.reserved) >= 2 or self.room(t, 2)

    def messages_per_min(self) -> float:
        """Messages sent per minute so far."""
        return 60.0 * self.sent / (self.t - self.t0) if self.t is not None and self.t > self.t0 else 0.0
