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
- **Rate (token bucket + PI on log R_A,lim).** A bucket gains ``r = (1 - margin) B/60`` tokens per second
  (capped at ``N_w``) and loses one per query. The margin (2 %) leaves the window room: at the full rate
  B the window would fix every query time (B queries in each 60 s) and the event would choose nothing.
  The bucket starts with half a token, so the first query comes at ``ra_lim0`` (lowered by k_p per token
  gained while it does not come); that query sets the phase (the bucket restarts at half a token, mu at
  R_A at that query extrapolated to the target interval as R_A ~ tau^1: the position variance of a random
  walk grows linearly, so the 3-sigma area ~ sigma_x sigma_y does), so a first limit that was far off does
  not leave a debt to catch up in bursts. The limit is ``log R_A,lim = mu - k_p (b - 1/2)``: tokens left unspent
  lower the limit, so the next event comes sooner. At each query ``mu <- mu - k_i (b - 1/2)`` (b just before
  the query): the integral term that makes the queries fall at half a token, i.e. on the target rate;
  tokens that overflow a full bucket lower ``mu`` as they would have lowered the limit (k_p per token: the
  limit keeps falling at the same rate when the bucket is full, so a far too high first limit cannot
  stall the trigger when the bucket holds one token); neither integrates a lateness the window or a
  held request caused (conditional integration, the anti-windup). It
  is Lagrangian dual ascent on the rate constraint with the multiplier in log form (the event limit is
  the multiplier of the communication-rate constraint in the relaxed problem: Wu, Jia, Johansson, Shi
  2013, "Event-based sensor data scheduling: trade-off between communication rate and estimation
  quality", IEEE TAC 58(4)). With R_A growing like c tau^a after a correction, the linearised loop over
  queries has eigenvalues of modulus sqrt(a / (a + k_p)); k_p = 2, k_i = 1 keep it below 0.8 for
  a in [0.5, 3] (the ellipse area grows between linearly and cubically in time).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from evloc_drake.layouts import Layout

__all__ = ["BudgetController", "BUDGET_STATE", "queries_per_min", "window_size"]

WINDOW = 60.0          # s, the budget's window
B_REF = 0.5            # tokens left when a query is due: queries on the target rate

#: the controller's scalar state (then the window's query stamps, ``window_size`` of them)
BUDGET_STATE = Layout("BudgetState", ("t_last", "tokens", "mu", "seen", "outstanding", "queries",
                                           "blocked", "t_start", "ra_sent", "t_sent"))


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
    k_i: float = 1.0
    margin: float = 0.02
    growth_exponent: float = 1.0
    log_lim_range: tuple = (math.log(1e-4), math.log(1e4))

    def __post_init__(self):
        if not (math.isfinite(self.budget_per_min) and self.budget_per_min > 0):
            raise ValueError(f"budget_per_min = {self.budget_per_min!r} must be a finite number > 0")
        if not (math.isfinite(self.ra_lim0) and self.ra_lim0 > 0):
            raise ValueError(f"ra_lim0 = {self.ra_lim0!r} must be a finite number > 0")

    @property
    def rate(self) -> float:
        """Target rate, queries per second."""
        return (1.0 - self.margin) * self.budget_per_min / 60.0

    @property
    def window(self):
        return window_size(self.budget_per_min)

    @property
    def state_size(self) -> int:
        return BUDGET_STATE.size + self.window[0]

    def initial_state(self, t0: float = 0.0) -> np.ndarray:
        s = np.full(self.state_size, -np.inf)
        s[:BUDGET_STATE.size] = [t0, B_REF, math.log(self.ra_lim0), 0.0, 0.0, 0.0, 0.0, t0, 0.0, t0]
        return s

    def log_limit(self, mu: float, tokens: float) -> float:
        lo, hi = self.log_lim_range
        return min(max(mu - self.k_p * (tokens - B_REF), lo), hi)

    def first_log_limit(self, ra: float, tau: float) -> float:
        """log R_A,lim for the target interval 1/r, from the first query's R_A after ``tau`` s: R_A grown
        like tau^growth_exponent, extrapolated to 1/r (the look-ahead on the predicted R_A growth)."""
        lo, hi = self.log_lim_range
        if not (ra > 0 and tau > 0):
            return math.log(self.ra_lim0)
        return min(max(math.log(ra) + self.growth_exponent * math.log(1.0 / (self.rate * tau)), lo), hi)

    def window_count(self, stamps: np.ndarray, t: float) -> int:
        """Queries stamped in the closed window [t - W, t]."""
        return int(np.count_nonzero(stamps >= t - self.window[1] - 1e-9))

    def step(self, state: np.ndarray, t: float, ra: float, replies_seen: float):
        """``(request, ra_lim, new_state)`` at time ``t`` given the current R_A and the number of replies the
        filter has seen (a query is spent when its reply arrives). A pure function of its arguments."""
        S = BUDGET_STATE
        s = np.array(state, float)
        n_w, _ = self.window
        stamps = s[S.size:]
        tokens = s[S.tokens] + self.rate * max(t - s[S.t_last], 0.0)
        mu = s[S.mu]
        lo, hi = self.log_lim_range
        if tokens > n_w:                    # a full bucket: tokens lost, the limit is too high
            if s[S.blocked] < 0.5 and s[S.outstanding] < 0.5:
                mu = max(mu - self.k_p * (tokens - n_w), lo)
            tokens = float(n_w)
        for _ in range(int(round(replies_seen - s[S.seen]))):      # replies seen since the last step
            late = tokens - B_REF
            if s[S.queries] == 0:               # the first query sets the phase and the limit
                mu = self.first_log_limit(s[S.ra_sent], s[S.t_sent] - s[S.t_start])
                tokens = B_REF
            elif not (s[S.blocked] > 0.5 and late > 0):                # the window made it late
                mu = min(max(mu - self.k_i * late, lo), hi)
            s[S.blocked] = 0.0
            tokens -= 1.0
            stamps[np.argmin(stamps)] = t                           # replace the oldest stamp
            s[S.queries] += 1.0
            s[S.outstanding] = 0.0
        s[S.seen] = max(replies_seen, s[S.seen])
        log_lim = self.log_limit(mu, tokens)
        ra_lim = math.exp(log_lim)
        request = s[S.outstanding] > 0.5
        if not request and ra > ra_lim:
            if self.window_count(stamps, t) + 1 <= n_w:
                request = True
                s[S.outstanding], s[S.ra_sent], s[S.t_sent] = 1.0, ra, t
            else:
                s[S.blocked] = 1.0
        s[S.t_last], s[S.tokens], s[S.mu] = t, tokens, mu
        s[S.size:] = stamps
        return request, ra_lim, s
