"""The localization filter as a Drake LeafSystem: a thin wrapper over a FilterKernel.

Every ``Ts`` a periodic discrete update runs the kernel's local step (prediction + local correction,
thesis Algorithms 1-12) and, when a new global reply has arrived, the global correction: with a
Kalman gain (Algs. 9-12, EBGC) or the simplified correction of eq. (8.2) with P_p reset. The reply's
delay is handled by eq. (8.1), by its true age, or by fusing it at its capture instant from a history
of the filter (``history``); an innovation gate may refuse it (and re-localize a kidnapped robot).
The math is in :mod:`evloc_drake.estimation.global_fusion`. While a request is outstanding the filter
simply runs local-only, as on the NXT.

Bad input never stops the filter: a NaN/inf or wrong-sized ``z_v`` or ``u`` is rejected and counted
(the step then predicts only; without ``z_v`` the kernel's velocity states decay toward rest,
:mod:`evloc_drake.estimation.missing_velocity`), a bad or gated global reply is rejected and counted.

All outputs are state output ports, so reading them costs no Python callback. Everything the filter
remembers (history, consider sensitivities, adapted R, the gate's run) is discrete state too.
"""
from __future__ import annotations

import math

import numpy as np
from pydrake.systems.framework import LeafSystem

from evloc_drake.estimation.global_fusion import CORRECTIONS, DELAY_MODES, GlobalFusion, GlobalReply
from evloc_drake.estimation.history import DelayedFusionHistory
from evloc_drake.systems.ports import FILTER_STATS, REPLY, declare_state_outputs

__all__ = ["LocalizationFilter", "FILTER_STATS", "CORRECTIONS", "DELAY_COMPENSATIONS"]

DELAY_COMPENSATIONS = DELAY_MODES

_STATS = FILTER_STATS
_Z_P = REPLY.span("x", "theta")
_R_DIAG = REPLY.span("R_xx", "R_tt")


def _finite(v):
    """All entries finite (a NaN or inf makes the dot product non-finite; ~10x cheaper than isfinite.all)."""
    return math.isfinite(float(v.dot(v))) if v.ndim == 1 else bool(np.all(np.isfinite(v)))


def _find(kernel, attr):
    """The kernel or the wrapper in its chain (wrappers keep the inner kernel in ``_k``) whose own
    attributes include ``attr``, or None."""
    k = kernel
    while k is not None:
        d = getattr(k, "__dict__", {})
        if attr in d:
            return k
        k = d.get("_k")
    return None


class LocalizationFilter(LeafSystem):
    """Drake system over a :class:`evloc_drake.estimation.filters` kernel (or a wrapper of one:
    :class:`~evloc_drake.estimation.global_fusion.MotionNoiseKernel`,
    :class:`~evloc_drake.estimation.global_fusion.AdaptiveNoiseKernel`).

    Inputs: ``u`` (kernel.u_dim; absent when 0), ``z_v`` (kernel.zv_dim), ``global_reply``
    (:data:`~evloc_drake.systems.ports.REPLY`).
    Outputs: ``estimate`` (x), ``covariance`` (P, n*n row-major), ``pose_covariance`` (9),
    ``pose_velocity`` (:data:`~evloc_drake.systems.ports.POSE_VELOCITY`), ``stats``
    (:data:`~evloc_drake.systems.ports.FILTER_STATS`). Rejections are counted on ``stats``.

    ``correction``: "kalman" (kernel.global_correct), "simplified" (eq. 8.2, P_p reset to P0_p) or
    "none" (global replies ignored: local-only filter). ``delay_compensation``: "thesis" (eq. 8.1),
    "timestamped" (shift by the measurement's true age, now - t_capture; needs clocks synchronised
    with the global sensor, which the NXT did not have), "none", or "history" (fused at the capture
    instant and re-predicted, :class:`~evloc_drake.estimation.history.DelayedFusionHistory`).
    ``gate``: an :class:`~evloc_drake.estimation.gating.InnovationGate` or None. ``estimate_lag``: how
    much older than the tick the estimate is (the pipeline's sensor latch, one Ts; history entries are
    stamped with ``t - estimate_lag``).
    """

    def __init__(self, kernel, Ts, x0, P0, correction="kalman", delay_compensation="thesis",
                 R_p=None, name=None, gate=None, history_horizon=2.0, estimate_lag=None, fix_error=None):
        super().__init__()
        if correction not in CORRECTIONS:
            raise ValueError(f"correction = {correction!r} is not allowed; allowed: {', '.join(CORRECTIONS)}")
        if delay_compensation not in DELAY_COMPENSATIONS:
            raise ValueError(f"delay_compensation = {delay_compensation!r} is not allowed; "
                             f"allowed: {', '.join(DELAY_COMPENSATIONS)}")
        if name:
            self.set_name(name)
        self.kernel = kernel
        self._pose_index = tuple(int(i) for i in kernel.pose_index)
        self.Ts = float(Ts)
        self.correction = correction
        self.delay_compensation = delay_compensation
        self.estimate_lag = self.Ts if estimate_lag is None else float(estimate_lag)
        x, P = kernel.initial_state(np.asarray(x0, float), np.asarray(P0, float))
        self.n = len(x)
        self.P0_p = np.array(kernel.pose_covariance(P), float)
        self.R_p_default = None if R_p is None else np.asarray(R_p, float)
        self.history = None
        if delay_compensation == "history":
            self.history = DelayedFusionHistory(kernel, int(math.ceil(history_horizon / self.Ts)) + 1, self.Ts)
        self.gate = gate
        self.fusion = GlobalFusion(kernel, correction, delay_compensation, P0_p=self.P0_p,
                                   R_p_default=self.R_p_default, gate=gate, history=self.history,
                                   fix_error=fix_error)
        self.u_dim = int(kernel.u_dim)
        self.zv_dim = int(kernel.zv_dim)
        self._u = self.DeclareVectorInputPort("u", self.u_dim) if self.u_dim > 0 else None
        self._zv = self.DeclareVectorInputPort("z_v", self.zv_dim)
        self._reply = self.DeclareVectorInputPort("global_reply", REPLY.size)
        # each output port is one discrete-state group; the update reads them by these indices
        self._i_x, self._i_P, self._i_pose_cov, self._i_pose_vel, self._i_stats = declare_state_outputs(self, (
            ("estimate", x), ("covariance", P.reshape(-1)), ("pose_covariance", self.P0_p.reshape(-1)),
            ("pose_velocity", self._pose_velocity(x)), ("stats", FILTER_STATS.zeros())))
        # what else the filter remembers is discrete state too (a fresh context is a fresh run)
        self._motion = _find(kernel, "_S")
        self._adaptive = _find(kernel, "adapter")
        self._i_hist = self._i_S = self._i_ad = self._i_gate = self._i_fe = None
        if self.history is not None:
            self._i_hist = self.DeclareDiscreteState(self.history.buf.copy())
        if self._motion is not None:
            self._i_S = self.DeclareDiscreteState(self._motion.state_vector())   # S, then the second-order lever
        self._fuse_before_step = (self.history is not None and self._motion is None
                                  and self._adaptive is None and fix_error is None)
        if self._adaptive is not None:
            self._i_ad = self.DeclareDiscreteState(self._adaptive.adapter.get_state())
        if gate is not None:
            self._i_gate = self.DeclareDiscreteState(gate.get_state())
        if fix_error is not None:            # the GPS bias's consider state (GlobalFusion.fix_error_state)
            self._i_fe = self.DeclareDiscreteState(self.fusion.fix_error_state.copy())
        self.DeclarePeriodicDiscreteUpdateEvent(self.Ts, 0.0, self._update)
        self._zero_u = np.zeros(self.u_dim)

    def _pose_velocity(self, x):
        i0, i1, i2 = self._pose_index
        vx, vy = self.kernel.velocity_global(x)
        xs = x.tolist() if isinstance(x, np.ndarray) else x
        return np.array((xs[i0], xs[i1], xs[i2], vx, vy))   # POSE_VELOCITY order

    def _update(self, context, xd):
        n = self.n
        # xd starts as a copy of the context's discrete state: the update reads it and writes into it in
        # place (each group through one numpy view; the kernels return new arrays)
        group = xd.get_mutable_value                 # one call per group (cheaper than vector then value)
        x_out = group(self._i_x)
        P_out = group(self._i_P)
        x, P = x_out.copy(), P_out.reshape(n, n).copy()
        st = group(self._i_stats)
        st[_STATS.local_steps] += 1.0
        if self._i_S is not None:
            S_out = group(self._i_S)
            self._motion.load_S(S_out)
        if self._i_ad is not None:
            self._adaptive.adapter.set_state(context.get_discrete_state(self._i_ad).get_value())

        z_v = self._zv.Eval(context)
        if not _finite(z_v):
            st[_STATS.rejected_z_v] += 1.0
            z_v = np.full(self.zv_dim, np.nan)      # the kernel predicts only
        if self._u is not None:
            u = self._u.Eval(context)
            if not _finite(u):
                st[_STATS.rejected_u] += 1.0
                u = self._zero_u                      # constant-velocity prediction
        else:
            u = self._zero_u
        tau = context.get_time() - self.estimate_lag   # the instant this estimate is of
        reply = self._reply.Eval(context)
        seq = reply[REPLY.seq]
        fresh = seq > st[_STATS.last_seq] + 0.5
        if self.history is not None:
            self.history.attach(group(self._i_hist))
            # a fix whose instant is already in the history is fused there first: the local step below
            # is then the replay's last step (same result, one local step fewer; kernels with no
            # state outside x, P, the ring and the gate)
            if fresh and self._fuse_before_step:
                rep = _global_reply(reply)
                if self.history.fuses_before_step(rep.capture_time(), tau):
                    x, P = self._fresh_reply(context, xd, x, P, rep, seq, tau, st)
                    fresh = False
        x, P = self.kernel.local_step(x, P, u, z_v)
        if self.history is not None:
            self.history.push(tau, x, P, u, z_v)
        if fresh:
            x, P = self._fresh_reply(context, xd, x, P, _global_reply(reply), seq, tau, st)

        x_out[:] = x
        P_out[:] = P.reshape(-1)
        xd.set_value(self._i_pose_cov, np.asarray(self.kernel.pose_covariance(P)).reshape(-1))
        xd.set_value(self._i_pose_vel, self._pose_velocity(x))
        if self._i_S is not None:
            self._motion.store_S(S_out)
        if self._i_ad is not None:
            xd.get_mutable_vector(self._i_ad).SetFromVector(self._adaptive.adapter.get_state())

    def _fresh_reply(self, context, xd, x, P, rep, seq, tau, st):
        """A new reply ``rep`` (:class:`GlobalReply`, number ``seq``): its consider and gate states in,
        :meth:`_global`, and the states out."""
        st[_STATS.last_seq] = seq
        if self.gate is not None:
            self.gate.set_state(context.get_discrete_state(self._i_gate).get_value())
        if self._i_fe is not None:
            self.fusion.fix_error_state = context.get_discrete_state(self._i_fe).get_value().copy()
        x, P = self._global(x, P, rep, tau, st)
        if self._i_fe is not None:
            xd.get_mutable_vector(self._i_fe).SetFromVector(self.fusion.fix_error_state)
        if self.gate is not None:
            xd.get_mutable_vector(self._i_gate).SetFromVector(self.gate.get_state())
        return x, P

    def _global(self, x, P, rep, tau, st):
        """Apply one global reply (:class:`GlobalFusion`) and count the outcome in ``st``."""
        x2, P2, outcome = self.fusion.apply(x, P, rep, tau)
        if outcome in ("applied", "reinit"):
            st[_STATS.global_corrections] += 1.0
            if outcome == "reinit":
                st[_STATS.reinit] += 1.0
            return x2, P2
        if outcome == "gated":
            st[_STATS.gated] += 1.0
        elif outcome != "ignored":
            st[_STATS.rejected_global] += 1.0
        return x, P


def _global_reply(r) -> GlobalReply:
    """The reply port's vector (:data:`~evloc_drake.systems.ports.REPLY`) as a :class:`GlobalReply`."""
    return GlobalReply(r[_Z_P].copy(), r[_R_DIAG].copy(), (r[REPLY.vx_e], r[REPLY.vy_e]),
                       (r[REPLY.x_ev], r[REPLY.y_ev]), r[REPLY.T_cam], r[REPLY.T_ss], r[REPLY.t_reply],
                       r[REPLY.t_capture], r[REPLY.T_age], r[REPLY.T_hold], r[REPLY.valid] > 0.5)
