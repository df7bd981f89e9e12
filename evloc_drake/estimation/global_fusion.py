"""One global reply into the filter: delay handling, innovation gate, kidnap recovery (numpy only).

The filter LeafSystem calls :meth:`GlobalFusion.apply` with the reply's fields
(:class:`GlobalReply`); all the equations are here:

* ``delay_compensation``: ``"thesis"`` (8.1) shift of the fix by the stored velocity; ``"timestamped"``
  (shift by the true age ``t - t_capture``, i.e. clocks synchronised with the sensor);
  ``"none"``; ``"history"`` (:class:`~evloc_drake.estimation.history.DelayedFusionHistory`: fused at
  the capture instant the robot computes, :func:`~evloc_drake.models.request_timing.age_at_reception`,
  and re-predicted to now).
* ``correction``: ``"kalman"`` (the kernel's global correction) or ``"simplified"`` ((8.2), sign
  corrected: pose replaced, P_p reset). With ``history``, (8.2) is applied at the capture instant
  (the estimate there is the x_ev + V dT the equation approximates) and replayed.
* gate (:class:`~evloc_drake.estimation.gating.InnovationGate`): the innovation is tested against
  ``P_p + R_p`` at the instant the fix is fused; a gated fix is counted, K agreeing gated fixes in a
  row re-initialise the pose from the fix (kidnap recovery).
* a fix without heading (``R_tt >= NO_HEADING_VAR``: a GPS without yaw, the CAN reply's "no heading"
  SIGMA_THETA) is fused on its position only: its theta is the estimate's at the instant it is fused
  (zero heading innovation; with the huge R_tt the Kalman correction is the position-only one to
  ~1e-10, and theta still moves through the pose cross-covariance), and (8.2) keeps theta; a kidnap
  recovery from it sets the heading variance to pi^2/3 (uniform).

:class:`CorrelatedFixError`: a fix whose position error has a slowly varying part (the GPS bias) is fused
with a Schmidt-Kalman update that carries the pose-bias cross-covariance C as a consider state, so
repeated fixes do not average the bias away (Schmidt 1966; Bar-Shalom et al. 2001, §8.3 on coloured
measurement noise). With it the innovation covariance is ``P_p + C H_b^T + H_b C^T + H_b S_b H_b^T + R``.

:class:`MotionNoiseKernel` wraps a cascade kernel so its pose covariance grows with the odometry
error model of :mod:`evloc_drake.models.odometry_error` (distance and turning), not with time.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from evloc_drake.estimation.kernels.cascaded_models import pose_step_cov, pose_velocity_cov, velocity_pose_cov
from evloc_drake.models import odometry_error as odo
from evloc_drake.models.request_timing import age_at_reception
from evloc_drake.models.sensors import NO_HEADING_VAR

from . import delay
from .gating import ACCEPT, REINIT, InnovationGate
from .history import DelayedFusionHistory
from .adaptive import AdaptiveNoiseKernel  # noqa: F401  (filter.adaptive_noise; re-exported)

__all__ = ["GlobalReply", "GlobalFusion", "CorrelatedFixError", "MotionNoiseKernel", "OUTCOMES", "DELAY_MODES", "CORRECTIONS",
           "NO_HEADING_VAR"]

DELAY_MODES = ("thesis", "timestamped", "none", "history")
CORRECTIONS = ("kalman", "simplified", "none")
#: outcome of one reply; the history's reasons are prefixed ``history_``
OUTCOMES = ("applied", "reinit", "gated", "invalid", "ignored", "duplicate")
#: heading variance after a kidnap recovery from a fix without heading (uniform on [-pi, pi))
UNKNOWN_HEADING_VAR = math.pi ** 2 / 3.0


@dataclass
class GlobalReply:
    """The fields of one reply the filter uses (robot-side clock ``t_rx``)."""
    z: np.ndarray                      # [x, y, theta] as received
    R_diag: Optional[np.ndarray]       # sensor covariance diagonal, zeros/None: the filter's R_p
    v_e: tuple                         # world velocity stored at the event (request)
    pose_ev: tuple                     # estimate (x, y) stored at the event
    T_cam: float
    T_ss: float
    t_rx: float                        # when the reply arrived (robot clock)
    t_capture: float = math.nan        # true capture instant (only "timestamped" may use it)
    T_age: float = math.nan            # server stamp: measurement age when sent (nan or 0: unknown)
    T_hold: float = math.nan           # server stamp: time it held the request (nan: unknown)
    valid: bool = True

    def usable(self) -> bool:
        z = np.asarray(self.z, dtype=float)
        if not self.valid or z.shape != (3,) or not math.isfinite(float(z.sum())):
            return False
        if self.R_diag is not None:
            r = np.asarray(self.R_diag, dtype=float)
            if not np.all(np.isfinite(r)) or np.any(r < 0):
                return False
        return all(math.isfinite(v) for v in (self.T_cam, self.T_ss, self.t_rx))

    def age_estimate(self) -> float:
        """Age at reception the robot can compute; falls back to (8.1)'s dT without server stamps."""
        if math.isfinite(self.T_age) and self.T_age > 0.0:       # 0 / nan: the server did not stamp it
            return age_at_reception(self.T_ss, self.T_age, self.T_hold if math.isfinite(self.T_hold) else 0.0)
        return delay.delay_interval(self.T_cam, self.T_ss)

    def capture_time(self) -> float:
        """The capture instant on the robot's clock, as the history fuses it: ``t_rx`` minus the age."""
        return self.t_rx - self.age_estimate()


@dataclass(frozen=True)
class CorrelatedFixError:
    """A first-order Gauss-Markov error b on the fix's (x, y), common to successive fixes: variance
    ``variance`` [m^2] per axis, correlation time ``tau`` [s] (``b_k = exp(-dt/tau) b_{k-1} + w``). For the
    GPS both come from the sensor model's own bias process (:func:`~evloc_drake.models.sensors.gps_bias_statistics`).

    The filter does not estimate b (it is not observable from the fixes alone); it carries
    ``C = cov(pose error, b)`` (3x2) as a consider state. Between fixes C moves with the pose Jacobian and
    decays: the product of the steps' A_p = [[1, 0, -v Ts sin], [0, 1, v Ts cos], [0, 0, 1]] is
    [[1, 0, -dy], [0, 1, dx], [0, 0, 1]] for the estimate's displacement (dx, dy) since the last fix, so
    ``C <- exp(-dt/tau) A C``. At a fix (Kalman, pose error x~ = x - x^, z = x + H_b b + v):
    ``S = P_p + C H_b^T + H_b C^T + variance H_b H_b^T + R``, ``K = (P_p + C H_b^T) S^-1``,
    ``P_p <- P_p - K S K^T``, ``C <- C - K (C + variance H_b)``; a reset of the pose to the fix
    (re-initialisation, (8.2)) leaves ``C = -variance H_b``.

    ``fix_period`` [s]: the sensor's fix period (1 / GPS rate; 0: no check). Requests faster than the
    sensor get the same fix again: with the history (the fix's capture instant known), a reply whose
    capture instant is within half a period of the last fused fix's is that fix, refused and counted
    (``duplicate``); fused twice, its white noise would count as independent."""
    variance: float
    tau: float
    fix_period: float = 0.0

    def __post_init__(self):
        if not (self.variance >= 0.0 and math.isfinite(self.variance)):
            raise ValueError(f"CorrelatedFixError.variance = {self.variance!r} must be finite and >= 0")
        if not (self.tau > 0.0):
            raise ValueError(f"CorrelatedFixError.tau = {self.tau!r} must be > 0")
        if not (self.fix_period >= 0.0 and math.isfinite(self.fix_period)):
            raise ValueError(f"CorrelatedFixError.fix_period = {self.fix_period!r} must be finite and >= 0")

    def same_fix(self, t_last: float, t_cap: float) -> bool:
        """The fix captured at ``t_cap`` is the one captured at ``t_last`` (within half a fix period)."""
        return self.fix_period > 0.0 and math.isfinite(t_last) and abs(t_cap - t_last) < 0.5 * self.fix_period

    #: the consider state as a flat vector: C (3x2, row-major), t of the last fix, its (x, y)
    STATE_SIZE = 9

    @staticmethod
    def initial_state() -> np.ndarray:
        s = np.zeros(CorrelatedFixError.STATE_SIZE)
        s[6] = math.nan                      # no fix yet: C = 0
        return s

    def propagate(self, state, t: float, pose) -> np.ndarray:
        """C at instant ``t`` for the estimate ``pose`` (x, y, theta) then (3x2)."""
        C = np.array(state[:6], dtype=float).reshape(3, 2)
        t_ref = float(state[6])
        if not math.isfinite(t_ref):
            return np.zeros((3, 2))
        dx, dy = float(pose[0]) - float(state[7]), float(pose[1]) - float(state[8])
        C[0] -= dy * C[2]
        C[1] += dx * C[2]
        return C * math.exp(-max(t - t_ref, 0.0) / self.tau)

    def innovation_extra(self, C) -> np.ndarray:
        """``C H_b^T + H_b C^T + variance H_b H_b^T`` (3x3): what the fix adds to ``P_p + R``."""
        E = np.zeros((3, 3))
        E[:, :2] += C
        E[:2, :] += C.T
        E[0, 0] += self.variance
        E[1, 1] += self.variance
        return E

    def after_reset(self) -> np.ndarray:
        """C after the pose is set to the fix: ``-variance H_b``."""
        return np.array(((-self.variance, 0.0), (0.0, -self.variance), (0.0, 0.0)))

    @staticmethod
    def pack(C, t: float, pose) -> np.ndarray:
        return np.concatenate([np.asarray(C, dtype=float).reshape(-1), [float(t), float(pose[0]), float(pose[1])]])


class GlobalFusion:
    """Applies global replies to ``(x, P)`` of ``kernel``; see the module docstring.

    ``history``: a :class:`DelayedFusionHistory` (required for ``delay_compensation="history"``;
    the caller pushes every local step into it). ``gate``: an :class:`InnovationGate` or None.
    ``fix_error``: a :class:`CorrelatedFixError` (the GPS bias) or None; its consider state is
    ``fix_error_state`` (a flat vector the caller saves and restores, :meth:`CorrelatedFixError.initial_state`).
    Counters: ``outcomes`` (by :data:`OUTCOMES` and ``history_<reason>``).
    """

    def __init__(self, kernel, correction: str = "kalman", delay_compensation: str = "thesis",
                 P0_p=None, R_p_default=None, gate: Optional[InnovationGate] = None,
                 history: Optional[DelayedFusionHistory] = None,
                 fix_error: Optional[CorrelatedFixError] = None):
        if correction not in CORRECTIONS:
            raise ValueError(f"correction = {correction!r} is not allowed; allowed: {', '.join(CORRECTIONS)}")
        if delay_compensation not in DELAY_MODES:
            raise ValueError(f"delay_compensation = {delay_compensation!r} is not allowed; "
                             f"allowed: {', '.join(DELAY_MODES)}")
        if delay_compensation == "history" and history is None:
            raise ValueError("delay_compensation = 'history' needs a DelayedFusionHistory")
        self.kernel = kernel
        self.correction = correction
        self.delay_compensation = delay_compensation
        self.P0_p = None if P0_p is None else np.asarray(P0_p, dtype=float)
        self.R_p_default = None if R_p_default is None else np.asarray(R_p_default, dtype=float)
        self.gate = gate
        self.history = history
        self.outcomes = {}
        self.last_gain = None          # pose gain K_p of the last Kalman correction (for consider states)
        self.fix_error = fix_error
        self.fix_error_state = CorrelatedFixError.initial_state()
        self._fix_error_next = None    # the consider state after the fix being fused (kept if it is applied)
        self._S_saved, self._S_replayed = None, False   # the motion kernel's S before a fix (apply)
        self._lever, self._u_replayed = None, False     # the second-order lever at the fix (apply)
        k = kernel
        while getattr(k, "__dict__", {}).get("_k") is not None:     # the innermost kernel of the wrappers
            k = k.__dict__["_k"]
        #: a Kalman fix is fused with the second-order prior (:meth:`_second_order_prior`) when the kernel
        #: propagates the pose covariance with the odometry error model (the default profile's motion noise)
        self.second_order = bool(getattr(kernel, "second_order_fix", False))
        from .kernels.base import PoseOnlyGlobal
        #: the kernel's global correction touches the pose only (its velocities are not corrected)
        self._pose_only = isinstance(k, PoseOnlyGlobal)

    def _count(self, what):
        self.outcomes[what] = self.outcomes.get(what, 0) + 1
        return what

    def _R(self, reply):
        if reply.R_diag is not None and np.any(np.asarray(reply.R_diag) > 0):
            return np.diag(np.asarray(reply.R_diag, dtype=float))
        return self.R_p_default if self.R_p_default is not None else self.kernel.R_p

    def _correct_at(self, x, P, z, R, z_simplified=None, t=None, t_fix=None):
        """The correction at the fix's instant (:meth:`_fuse_fix`); an adaptive kernel is told what it did."""
        out = self._fuse_fix(x, P, z, R, z_simplified, t, t_fix)
        note = getattr(self.kernel, "note_global_correction", None)
        if note is not None and out is not None:
            i = list(self.kernel.pose_index)
            reset = self._verdict == "reinit" or self.correction == "simplified"
            note(np.asarray(x, dtype=float)[i], np.asarray(out[0], dtype=float)[i], reset)
        return out

    # gate, then Kalman / (8.2) / re-initialisation
    def _fuse_fix(self, x, P, z, R, z_simplified=None, t=None, t_fix=None):
        i = list(self.kernel.pose_index)
        self.last_gain = None
        self._fix_error_next = None
        no_heading = R[2, 2] >= NO_HEADING_VAR
        if no_heading:                                   # fuse the position only
            z = np.array(z, dtype=float)
            z[2] = x[i[2]]
            if z_simplified is not None:
                z_simplified = np.array(z_simplified, dtype=float)
                z_simplified[2] = x[i[2]]
        if self.second_order and self._lever is not None and self.correction == "kalman":   # second-order moments
            x, P = self._second_order_prior(x, P, i)
        fe = self.fix_error
        C = extra = None
        if fe is not None:                         # the bias: R_eff = R + C H_b^T + H_b C^T + var H_b H_b^T
            t_at = t if t_fix is None else t_fix
            C = fe.propagate(self.fix_error_state, t_at, x[i])
            extra = fe.innovation_extra(C)
        note = getattr(self.kernel, "note_global_innovation", None)
        if note is not None:                       # adaptive noise: every innovation, gated ones too; its
            # scale multiplies the white R only, the bias terms are part of the predicted innovation covariance
            R = note(z, x[i], np.asarray(P)[np.ix_(i, i)], R, extra)
        R_white = R                                # the (scaled) white part, for a re-initialisation
        if extra is not None:
            R = np.asarray(R, dtype=float) + extra
        if self.gate is not None:
            verdict = self.gate.check(z, x[i], np.asarray(P)[np.ix_(i, i)], R, t)
            if verdict == REINIT:
                self._verdict = "reinit"
                R0 = np.array(R if fe is None else R_white, dtype=float)
                if fe is not None:                       # the pose is the fix: its error is b + v
                    R0[0, 0] += fe.variance
                    R0[1, 1] += fe.variance
                    self._fix_error_next = fe.pack(fe.after_reset(), t_at, z)
                if no_heading:                           # heading unknown: uniform, pi^2 / 3
                    R0[2, 2] = UNKNOWN_HEADING_VAR
                return InnovationGate.reinitialise(x, P, z, R0, self.kernel.pose_index)
            if verdict != ACCEPT:
                self._verdict = "gated"
                return None
        self._verdict = "applied"
        if self.correction == "simplified":
            out = self.kernel.global_correct_simplified(x, P, z if z_simplified is None else z_simplified,
                                                        self.P0_p)
            if fe is not None:
                self._fix_error_next = fe.pack(fe.after_reset(), t_at, out[0][i])
            return out
        if fe is not None:
            return self._schmidt_correct(x, P, z, R, C, t_at)
        Pp = np.asarray(P)[np.ix_(i, i)]
        self.last_gain = np.linalg.solve((Pp + R).T, Pp.T).T      # P_p (P_p + R)^-1
        return self.kernel.global_correct(x, P, z, R)

    def _second_order_prior(self, x, P, i):
        """The prior of a fix with the second-order terms of the position's dependence on the heading
        (:func:`~evloc_drake.models.odometry_error.heading_second_order`) for the kernel's lever ``u``
        at the fix's instant (:attr:`MotionNoiseKernel.second_order_lever`): mean ``x_p - u/2``,
        covariance ``P_pp + 1/2 u u^T``. In the prior, not in R: they are the position's own error, so
        the fix's gain along the displacement must grow with them."""
        x = np.array(x, dtype=float)
        P = np.array(P, dtype=float)
        dp, T = odo.heading_second_order(self._lever)
        x[i[0]] += dp[0]
        x[i[1]] += dp[1]
        P[np.ix_(i[:2], i[:2])] += T
        return x, P

    def _schmidt_correct(self, x, P, z, R_eff, C, t_fix):
        """Kalman correction with the bias as a consider state (:class:`CorrelatedFixError`); ``R_eff``
        already holds the bias terms of S. A pose-only kernel keeps its velocities and cross blocks."""
        i = list(self.kernel.pose_index)
        x = np.array(x, dtype=float)
        P = np.array(P, dtype=float)
        Pp = P[np.ix_(i, i)]
        S = Pp + R_eff
        S = 0.5 * (S + S.T)
        G = P[:, i].copy()                        # cov(x~, innovation) = P H^T + C_full H_b^T
        G[i, :2] += C
        if self._pose_only:
            mask = np.zeros(len(x), dtype=bool)
            mask[i] = True
            G[~mask, :] = 0.0
        K = np.linalg.solve(S, G.T).T
        nu = np.asarray(z, dtype=float) - x[i]
        nu[2] = (nu[2] + math.pi) % (2.0 * math.pi) - math.pi
        x = x + K @ nu
        Pn = P - K @ S @ K.T
        Pn = 0.5 * (Pn + Pn.T)
        Kp = K[i, :]
        self.last_gain = Kp
        Hb_var = np.zeros((3, 2))
        Hb_var[0, 0] = Hb_var[1, 1] = self.fix_error.variance
        self._fix_error_next = self.fix_error.pack(C - Kp @ (C + Hb_var), t_fix, x[i])
        return x, Pn

    def apply(self, x, P, reply: GlobalReply, t: float):
        """``(x, P, outcome)``: the filter state after the reply, and what happened.

        A MotionNoiseKernel's consider sensitivity ``S`` moves with the fix: at now, ``S <- (I - K_p) S``
        (or 0 after a pose reset); with the history, the fix is fused at its capture instant, so ``S`` is
        rewound to that instant, corrected there and advanced again by the replay with the corrected
        covariance (:meth:`_consider_at_capture`). Correcting today's S with the gain of the capture
        instant instead left ``P - S Sigma_c S^T`` indefinite after the replay, and the next steps'
        consider noise made the pose covariance non-positive-definite."""
        S_saved = getattr(self.kernel, "S", None)
        self._S_saved, self._S_replayed = S_saved, False
        u_saved = self.kernel.second_order_lever if self.second_order else None
        self._lever, self._u_replayed = u_saved, False
        snap = getattr(self.kernel, "adaptive_snapshot", None)
        ad_saved = snap() if snap is not None else None    # adaptive R: a replay must not count twice
        x, P, outcome = self._apply(x, P, reply, t)
        if u_saved is not None and outcome not in ("applied", "reinit"):
            self.kernel.second_order_lever = u_saved       # nothing fused (gated, refused, a failed replay)
        elif u_saved is not None and not self._u_replayed:
            # a fix at now: the lever starts again after an applied one (the fix measured the position the
            # steps so far led to); a replayed one (history) has set it at the capture entry and the replay
            # re-accumulated it to now
            self.kernel.second_order_lever = (0.0, 0.0)
        self._lever = None
        if ad_saved is not None:
            self.kernel.adaptive_restore(ad_saved)
        if S_saved is not None and not self._S_replayed:   # consider state after a fix at now, or undo
            self.kernel.S = S_saved
            if outcome == "reinit" or (outcome == "applied" and self.correction == "simplified"):
                self.kernel.reset()
            elif outcome == "applied":
                self.kernel.corrected(self.last_gain)
        return x, P, outcome

    def _lever_at_capture(self):
        """The second-order lever at the history's capture entry: today's minus what the steps the replay
        re-runs added (each step's ``P_thth d`` from the stored entries)."""
        h = self.history
        u = np.array(self._lever, dtype=float)
        for r in range(h.last_rank):       # the step from entry r+1 to entry r (0 = newest)
            x_r, x_prev = h._x[h._index(r)], h._x[h._index(r + 1)]
            var = float(h._P[h._index(r + 1)][2, 2])
            u[0] -= var * (float(x_r[0]) - float(x_prev[0]))
            u[1] -= var * (float(x_r[1]) - float(x_prev[1]))
        return u

    def _consider_at_capture(self):
        """Called when a fix was fused at the capture entry of the history, before the replay: set the
        kernel's ``S`` to its value at that entry (rewound from now over the steps the replay re-runs,
        :meth:`~evloc_drake.models.odometry_error.ConsiderOdometry.rewound`), corrected by the fix."""
        h = self.history
        ith = int(self.kernel.pose_index[2])
        S = self._S_saved
        rows = np.asarray(S, dtype=float).tolist()
        for r in range(h.last_rank):       # the step from entry r+1 to entry r (0 = newest)
            x_r, x_prev = h._x[h._index(r)], h._x[h._index(r + 1)]
            rows = self.kernel.consider.rewound(rows, float(x_prev[ith]),
                                                self.kernel.motion(float(x_r[3]), float(x_r[4])))
        self.kernel.S = np.array(rows, dtype=float)
        if self._verdict == "reinit" or (self._verdict == "applied" and self.correction == "simplified"):
            self.kernel.reset()
        elif self._verdict == "applied":
            self.kernel.corrected(self.last_gain)

    def _apply(self, x, P, reply, t):
        if self.correction == "none":
            return x, P, self._count("ignored")
        if not reply.usable():
            return x, P, self._count("invalid")
        R = self._R(reply)
        z = np.array(reply.z, dtype=float)
        if self.delay_compensation == "history":
            t_cap = reply.capture_time()
            if self.fix_error is not None and self.fix_error.same_fix(self.history.last_capture, t_cap):
                return x, P, self._count("duplicate")
            def correct(xx, PP, zz, RR):
                if self._lever is not None:
                    self._lever = self._lever_at_capture()
                out = self._correct_at(xx, PP, zz, RR, t=t, t_fix=t_cap)
                if out is not None and self._S_saved is not None:
                    self._consider_at_capture()
                if out is not None and self._lever is not None:
                    self.kernel.second_order_lever = (0.0, 0.0)     # the replay re-accumulates it to now
                    self._u_replayed = True
                return out

            res, why = self.history.fuse(z, t_now=t, t_cap=t_cap, R_p=R, correct=correct)
            if res is None:
                return x, P, self._count("gated" if why == "declined" else "history_" + why)
            self._S_replayed = self._S_saved is not None     # S was corrected at t_cap and replayed to now
            self._commit_fix_error()
            return res[0], res[1], self._count(self._verdict)
        v_e = reply.v_e
        z_s = None
        if self.correction == "simplified":
            i = self.kernel.pose_index
            z_s = delay.simplified_correction((x[i[0]], x[i[1]], x[i[2]]), reply.pose_ev, z, reply.T_cam,
                                              reply.T_ss, v_e)
            # gate on the fix moved to now the same way (the (8.2) shift applied to the measurement)
            z = np.array(z_s)
        elif self.delay_compensation == "thesis":
            z = delay.compensate_delay(z, reply.T_cam, reply.T_ss, v_e)
        elif self.delay_compensation == "timestamped":
            age = t - reply.t_capture
            if not math.isfinite(age) or age < 0:
                return x, P, self._count("invalid")
            z = np.array([z[0] + v_e[0] * age, z[1] + v_e[1] * age, z[2]])
        out = self._correct_at(np.asarray(x, dtype=float), np.asarray(P, dtype=float), z, R, z_s, t)
        if out is None:
            return x, P, self._count("gated")
        x2, P2 = out
        if not (np.all(np.isfinite(x2)) and np.all(np.isfinite(P2))):
            return x, P, self._count("invalid")
        self._commit_fix_error()
        return x2, P2, self._count(self._verdict)

    def _commit_fix_error(self):
        if self._fix_error_next is not None:
            self.fix_error_state = self._fix_error_next
            self._fix_error_next = None


class MotionNoiseKernel:
    """A cascade kernel whose pose process noise comes from the odometry error model.

    ``local_step`` runs the wrapped kernel (built with the small time-based ``Q_p`` floor it was
    given) and adds ``Q_k`` of :class:`~evloc_drake.models.odometry_error.ConsiderOdometry` for the
    step's motion ``(ds, dth) = (v Ts, w Ts)`` of the corrected velocity. The consider sensitivity
    ``S`` (3 x n_c) is an attribute the caller saves and restores (``S`` in the filter's state).
    :meth:`corrected` applies ``S = (I - K_p) S`` after a Kalman pose correction, :meth:`reset` sets
    ``S = 0`` after a pose reset ((8.2) or re-initialisation).
    Everything else is delegated to the wrapped kernel.

    For a models-in-cascade KF (KF2s4m, KF2e4m: no pose-velocity cross-covariance) the pose block is
    ``A_p P_p A_p^T + Q_p + Q_k`` in place of the kernel's (5.42). (5.42)'s ``A_pv P_v A_pv^T`` counts the
    local posterior P_v (from Table 8.1's R_v) as a white error every step, yet the encoder's and the
    compass's rate errors telescope (they are differences of absolute readings); what does not telescope
    is in ``Q_k`` (wheel slip, gyro noise, calibration). And ``A_p P_p A_p^T``, which KF2s4m's NXT form
    skips, carries the heading uncertainty into the position (without it a straight leg never grows a
    cross-track covariance). A step without a usable velocity measurement (predict only) keeps (5.42)'s
    ``A_pv P_v A_pv^T``: its velocity is the model's prediction, whose error does not telescope.

    ``accelerometers``: ``(Sigma_u, b_u)`` of :func:`~evloc_drake.models.odometry_error.accelerometer_input_statistics`
    for the assumed accelerometer noise (None: no accelerometer terms). The local KF's DC gain of its input
    (:func:`~evloc_drake.models.odometry_error.local_input_gains`, from the kernel's Q_v, R_v, H_v, B_v) turns
    them into the error model's ``accel_white`` and ``accel_bias_column``; recomputed when R_v is adapted
    (:meth:`set_yaw_noise`).
    """

    #: fixes are fused with the position's second-order moments (GlobalFusion._second_order_prior)
    second_order_fix = True

    def __init__(self, kernel, error_model, accelerometers=None):
        self._k = kernel
        self._accel = accelerometers
        if accelerometers is not None:
            error_model = self._with_accelerometers(error_model, getattr(kernel, "R_v", None))
        self.error_model = error_model
        self.consider = odo.ConsiderOdometry(error_model)
        self._diff = isinstance(error_model, odo.DifferentialOdometryError)
        self._S = [[0.0] * self.consider.n_c for _ in range(3)]
        #: the second-order lever u = sum_k P_thth,k d_k over the steps d_k since the last applied fix
        #: (odometry_error.heading_second_order); kept with S in the filter's state (state_vector)
        self._u = [0.0, 0.0]
        self._Ts = float(kernel.Ts)
        self._ith = int(kernel.pose_index[2])
        if tuple(kernel.pose_index) != (0, 1, 2):
            raise ValueError("MotionNoiseKernel needs the pose at indices (0, 1, 2)")
        from .kernels import CascadeModelsKF
        #: the pose block is propagated here (A_p P_p A_p^T + Q_p + Q_k), not by the kernel's (5.42)
        self.owns_pose_covariance = isinstance(kernel, CascadeModelsKF)
        # its local KF and pose step without the (5.42) pose covariance this wrapper replaces
        self._propagate = kernel.propagate_floats if type(kernel).local_step is CascadeModelsKF.local_step else None
        self._zv_dim = int(getattr(kernel, "zv_dim", -1))
        mv = getattr(kernel, "missing_velocity", None)
        self._white_gain = float(mv.white_gain) if mv is not None else 1.0
        self._Qp = [list(map(float, r)) for r in np.asarray(getattr(kernel, "Q_p", np.zeros((3, 3))), float)]

    def __getattr__(self, name):
        return getattr(self._k, name)

    # called every step: delegated explicitly (cheaper than the __getattr__ fallback)
    def pose_covariance(self, P):
        return self._k.pose_covariance(P)

    def velocity_global(self, x):
        return self._k.velocity_global(x)

    @property
    def wrapped(self):
        return self._k

    @property
    def S(self) -> np.ndarray:
        """Consider sensitivity (3 x n_c)."""
        return np.array(self._S, dtype=float)

    @S.setter
    def S(self, value):
        self._S = np.asarray(value, dtype=float).tolist()       # rows of floats (the hot path's form)

    @property
    def second_order_lever(self) -> np.ndarray:
        """``u`` (2): the sum of ``P_thth d`` over the steps since the last applied fix."""
        return np.array(self._u, dtype=float)

    @second_order_lever.setter
    def second_order_lever(self, value):
        self._u = [float(value[0]), float(value[1])]

    def state_vector(self) -> np.ndarray:
        """What the filter keeps in its state for this wrapper: ``S`` (row-major) then ``u``."""
        return np.concatenate([self.S.reshape(-1), self._u])

    def load_S(self, flat) -> None:
        """Take ``S`` and ``u`` from a flat vector laid out as :meth:`state_vector` (the filter's state
        group; hot path)."""
        f = flat.tolist()
        k = self.consider.n_c
        self._S = [f[0:k], f[k:2 * k], f[2 * k:3 * k]]
        self._u = f[3 * k:3 * k + 2]

    def store_S(self, flat) -> None:
        """Write ``S`` and ``u`` into a flat vector laid out as :meth:`state_vector` (in place)."""
        r0, r1, r2 = self._S
        flat[:] = r0 + r1 + r2 + self._u

    def motion(self, v: float, w: float):
        Ts = self._Ts
        ds, dth = v * Ts, w * Ts
        if self._diff:
            h = 0.5 * self.error_model.track * dth
            return (ds - h, ds + h)
        phi = math.atan(dth * self.error_model.wheelbase / ds) if abs(ds) > 1e-12 else 0.0
        return (ds, phi)

    def local_step(self, x, P, u, z_v):
        theta0 = float(x[self._ith])
        if not self.owns_pose_covariance:
            x0, y0, var0 = float(x[0]), float(x[1]), float(P[2][2])
            x, P = self._k.local_step(x, P, u, z_v)
            self._u[0] += var0 * (float(x[0]) - x0)
            self._u[1] += var0 * (float(x[1]) - y0)
            q, self._S = self.consider.process_noise_floats(self._S, theta0, self.motion(float(x[3]), float(x[4])))
            P = np.array(P, dtype=float, copy=True)
            P[0, 0] += q[0]
            P[1, 1] += q[3]
            P[2, 2] += q[5]
            P[0, 1] += q[1]
            P[1, 0] += q[1]
            P[0, 2] += q[2]
            P[2, 0] += q[2]
            P[1, 2] += q[4]
            P[2, 1] += q[4]
            return x, P
        L = P.tolist() if isinstance(P, np.ndarray) else P
        p00, p01, p02 = L[0][0], 0.5 * (L[0][1] + L[1][0]), 0.5 * (L[0][2] + L[2][0])
        p11, p12, p22 = L[1][1], 0.5 * (L[1][2] + L[2][1]), L[2][2]
        Ts = self._Ts
        if self._propagate is not None:            # the kernel's step without its pose covariance
            X = x.tolist() if isinstance(x, np.ndarray) else list(x)
            px, py, pth, v, w, a, b, d, _, _, _, c, sn, measured = self._propagate(X, L, u, z_v)
            x = np.array((px, py, pth, v, w))
        else:
            x, P = self._k.local_step(x, P, u, z_v)
            v, w = float(x[3]), float(x[4])
            Pv = P[3:5, 3:5].tolist()
            a, b, d = Pv[0][0], 0.5 * (Pv[0][1] + Pv[1][0]), Pv[1][1]
            mid = theta0 + 0.5 * Ts * w              # the kernel's midpoint heading
            c, sn = math.cos(mid), math.sin(mid)
            measured = self._measured(z_v)
        q, self._S = self.consider.process_noise_floats(self._S, theta0, self.motion(v, w))
        # A_p P_p A_p^T + Q_p + Q_k at the kernel's midpoint heading
        tv = Ts * v
        U = self._u
        U[0] += p22 * tv * c
        U[1] += p22 * tv * sn
        a00, a01, a02, a11, a12 = pose_step_cov(p00, p01, p02, p11, p12, p22, -tv * sn, tv * c)
        Qp = self._Qp
        n00 = a00 + Qp[0][0] + q[0]
        n01 = a01 + Qp[0][1] + q[1]
        n02 = a02 + Qp[0][2] + q[2]
        n11 = a11 + Qp[1][1] + q[3]
        n12 = a12 + Qp[1][2] + q[4]
        n22 = p22 + Qp[2][2] + q[5]
        if not measured:
            # predict only: the velocity's uncertainty drives the pose, (5.42), with the Gauss-Markov
            # velocity's white-equivalent P_v (missing_velocity.white_gain)
            g = self._white_gain
            m00, m01, m02, m11, m12, m22 = velocity_pose_cov(g * a, g * b, g * d, Ts, tv, c, sn)
            n00 += m00
            n01 += m01
            n02 += m02
            n11 += m11
            n12 += m12
            n22 += m22
        return x, pose_velocity_cov(n00, n01, n02, n11, n12, n22, a, b, d)

    def set_yaw_noise(self, r_v, gyro_noise_sigma=None) -> None:
        """The local sensors' variances changed (``filter.adaptive_noise``: ``r_v`` the adapted diagonal of
        z_v = [v_enc, w_enc, w_gyr, w_comp]): the encoder's and the gyro's shares of the fused yaw rate
        (:func:`~evloc_drake.models.odometry_error.fused_yaw_weights`), as the local KF now weighs them.
        Without this the odometry error model kept the shares of the configured R_v: a 3x noisier gyro moved
        weight to the encoders, whose slip then reached the heading more than the model said.
        ``gyro_noise_sigma``: the gyro's white rate noise (:class:`~evloc_drake.estimation.adaptive.GyroWhiteNoise`;
        None keeps the model's). Not Grubbs' gyro variance: that also holds the gap between the gyro's
        instantaneous sample and the encoders' step mean, which telescopes in the heading."""
        em = self.error_model
        r = np.asarray(r_v, dtype=float).reshape(-1)
        if em.gyro_weight <= 0.0 or r.shape != (4,) or not np.all(r > 0.0):
            return
        w_enc, w_gyr = odo.fused_yaw_weights(r)
        sg = em.gyro_noise_sigma
        if gyro_noise_sigma is not None and math.isfinite(gyro_noise_sigma) and gyro_noise_sigma > 0.0:
            sg = float(gyro_noise_sigma)
        em = dataclasses.replace(em, heading_weight=w_enc, gyro_weight=w_gyr, gyro_noise_sigma=sg)
        em = self._with_accelerometers(em, np.diag(r))      # the local KF's input gain at the adapted R_v
        self.error_model = em
        self.consider.model = em

    def _with_accelerometers(self, em, R_v):
        """``em`` with the accelerometers' white and bias terms for the local KF's gain at ``R_v``."""
        k = self._k
        if self._accel is None or R_v is None or not hasattr(k, "B_v") or not hasattr(k, "H_v"):
            return em
        fast = getattr(self, "_acc_fast", None)
        R = np.asarray(R_v, dtype=float)
        if fast is not None and R.shape == (len(fast[0]), len(fast[0])) and not np.any(R - np.diag(np.diag(R))):
            # decoupled channels (odometry_error.local_input_gains' closed form) in floats: per step when adapted
            rows, q, b, sig, bu, Ts = fast
            white, column = odo.decoupled_accelerometer_terms(rows, np.diag(R).tolist(), q, b, sig, bu, Ts)
            return dataclasses.replace(em, accel_white=white, accel_bias_column=column)
        Q_v = np.asarray(k.Q, dtype=float)[3:, 3:]
        G = odo.local_input_gains(Q_v, R, k.H_v, k.B_v)
        white, column = odo.accelerometer_terms(G, self._accel[0], self._accel[1], float(k.Ts))
        Sig, H, B = np.asarray(self._accel[0], float), np.asarray(k.H_v, float), np.asarray(k.B_v, float)
        decoupled = all(not np.any(M - np.diag(np.diag(M))) for M in (Q_v, B, Sig)) and \
            bool(np.all(np.count_nonzero(H, axis=1) <= 1)) and np.all(np.diag(Q_v) > 0.0) and G.shape == (2, 2)
        if decoupled:                          # the float path for later calls
            self._acc_fast = (H.tolist(), np.diag(Q_v).tolist(), np.diag(B).tolist(), np.diag(Sig).tolist(),
                              np.asarray(self._accel[1], float).tolist(), float(k.Ts))
        return dataclasses.replace(em, accel_white=white, accel_bias_column=column)

    def _measured(self, z_v) -> bool:
        """The kernel corrects its velocity with ``z_v`` this step (the same test as its local step)."""
        if z_v is None:
            return False
        try:
            return len(z_v) == self._zv_dim and math.isfinite(math.fsum(z_v))
        except (TypeError, ValueError):
            return False

    def corrected(self, K_p):
        if K_p is not None:
            self.S = self.consider.corrected(self.S, K_p)

    def reset(self):
        self.S = self.consider.zero_sensitivity()


def set_measurement_noise(kernel, R_v) -> None:
    """Replace a kernel's local R_v (and what it precomputed from it). Uses ``kernel.set_R_v`` when the
    kernel has one; else handles :class:`~evloc_drake.estimation.filters.CascadeModelsKF`'s cached
    information-form terms, and plain ``R_v`` attributes of the other kernels."""
    if hasattr(kernel, "set_R_v"):
        kernel.set_R_v(R_v)
        return
    R = np.diag(np.asarray(R_v, dtype=float)) if np.ndim(R_v) == 1 else np.asarray(R_v, dtype=float)
    kernel.R_v = R
    if hasattr(kernel, "_HtRi"):
        H = np.asarray(kernel.H_v, dtype=float)
        HtRi = H.T @ np.linalg.inv(R)
        kernel._HtRi = [list(r) for r in HtRi.tolist()]
        kernel._J = (HtRi @ H).tolist()
