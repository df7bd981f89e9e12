"""The localization filter as a Drake LeafSystem: a thin wrapper over a FilterKernel.

Every ``Ts`` a periodic discrete update runs the kernel's local step (prediction + local correction,
thesis Algorithms 1-12) and, when a new global reply has arrived, the global correction: with a
Kalman gain (Algs. 9-12, EBGC) or the simplified correction of eq. (8.2) with P_p reset. The reply's
delay is compensated by eq. (8.1) before it is used. While a request is outstanding the filter simply
runs local-only, as on the NXT.

Bad input never stops the filter: a NaN/inf or wrong-sized ``z_v`` or ``u`` is rejected and counted
(the step then predicts only), a bad global reply is rejected and counted.

All outputs are state output ports, so reading them costs no Python callback.
"""
from __future__ import annotations

import math

import numpy as np
from pydrake.systems.framework import LeafSystem

from evloc_drake.estimation import delay
from evloc_drake.systems.ports import FILTER_STATS, REPLY

__all__ = ["LocalizationFilter", "FILTER_STATS", "CORRECTIONS", "DELAY_COMPENSATIONS"]

CORRECTIONS = ("kalman", "simplified", "none")
DELAY_COMPENSATIONS = ("thesis", "timestamped", "none")

_ST = FILTER_STATS
_Z_P = REPLY.span("x", "theta")
_R_DIAG = REPLY.span("R_xx", "R_tt")
_V_E = REPLY.span("vx_e", "vy_e")
_XY_EV = REPLY.span("x_ev", "y_ev")


def _finite(v):
    """All entries finite (a NaN or inf makes the dot product non-finite; ~10x cheaper than isfinite.all)."""
    return math.isfinite(float(v.dot(v))) if v.ndim == 1 else bool(np.all(np.isfinite(v)))


class LocalizationFilter(LeafSystem):
    """Drake system over a :class:`evloc_drake.estimation.filters` kernel.

    Inputs: ``u`` (kernel.u_dim; absent when 0), ``z_v`` (kernel.zv_dim), ``global_reply``
    (:data:`~evloc_drake.systems.ports.REPLY`).
    Outputs: ``estimate`` (x), ``covariance`` (P, n*n row-major), ``pose_covariance`` (9),
    ``pose_velocity`` (:data:`~evloc_drake.systems.ports.POSE_VELOCITY`), ``stats``
    (:data:`~evloc_drake.systems.ports.FILTER_STATS`). Rejections are counted on ``stats``; the kernel
    keeps no record of them (it is stateless).

    ``correction``: "kalman" (kernel.global_correct), "simplified" (eq. 8.2, P_p reset to P0_p) or
    "none" (global replies ignored: local-only filter). ``delay_compensation``: "thesis" (eq. 8.1),
    "timestamped" (shift by the measurement's true age, now - t_capture; needs clocks synchronised
    with the global sensor, which the NXT did not have) or "none".
    """

    def __init__(self, kernel, Ts, x0, P0, correction="kalman", delay_compensation="thesis",
                 R_p=None, name=None):
        super().__init__()
        if correction not in CORRECTIONS:
            raise ValueError(f"correction = {correction!r} is not allowed; allowed: {', '.join(CORRECTIONS)}")
        if delay_compensation not in DELAY_COMPENSATIONS:
            raise ValueError(f"delay_compensation = {delay_compensation!r} is not allowed; "
                             f"allowed: {', '.join(DELAY_COMPENSATIONS)}")
        if name:
            self.set_name(name)
        self.kernel = kernel
        self.Ts = float(Ts)
        self.correction = correction
        self.delay_compensation = delay_compensation
        x, P = kernel.initial_state(np.asarray(x0, float), np.asarray(P0, float))
        self.n = len(x)
        self.P0_p = np.array(kernel.pose_covariance(P), float)
        self.R_p_default = None if R_p is None else np.asarray(R_p, float)
        self.u_dim = int(kernel.u_dim)
        self.zv_dim = int(kernel.zv_dim)
        self._u = self.DeclareVectorInputPort("u", self.u_dim) if self.u_dim > 0 else None
        self._zv = self.DeclareVectorInputPort("z_v", self.zv_dim)
        self._reply = self.DeclareVectorInputPort("global_reply", REPLY.size)
        self._i_x = self.DeclareDiscreteState(x)
        self._i_P = self.DeclareDiscreteState(P.reshape(-1))
        self._i_pose_cov = self.DeclareDiscreteState(self.P0_p.reshape(-1))
        self._i_pose_vel = self.DeclareDiscreteState(self._pose_velocity(x))
        self._i_stats = self.DeclareDiscreteState(FILTER_STATS.size)
        self.DeclarePeriodicDiscreteUpdateEvent(self.Ts, 0.0, self._update)
        self.DeclareStateOutputPort("estimate", self._i_x)
        self.DeclareStateOutputPort("covariance", self._i_P)
        self.DeclareStateOutputPort("pose_covariance", self._i_pose_cov)
        self.DeclareStateOutputPort("pose_velocity", self._i_pose_vel)
        self.DeclareStateOutputPort("stats", self._i_stats)
        self._zero_u = np.zeros(self.u_dim)

    def _pose_velocity(self, x):
        i = self.kernel.pose_index
        vx, vy = self.kernel.velocity_global(x)
        return np.array([x[i[0]], x[i[1]], x[i[2]], vx, vy])   # POSE_VELOCITY order

    def _update(self, context, xd):
        n = self.n
        x = context.get_discrete_state(self._i_x).get_value()
        P = context.get_discrete_state(self._i_P).get_value().reshape(n, n)
        st = context.get_discrete_state(self._i_stats).get_value().copy()
        st[_ST.local_steps] += 1.0

        z_v = self._zv.Eval(context)
        if not _finite(z_v):
            st[_ST.rejected_z_v] += 1.0
            z_v = np.full(self.zv_dim, np.nan)      # the kernel predicts only
        if self._u is not None:
            u = self._u.Eval(context)
            if not _finite(u):
                st[_ST.rejected_u] += 1.0
                u = self._zero_u                      # constant-velocity prediction
        else:
            u = self._zero_u
        x, P = self.kernel.local_step(x, P, u, z_v)

        reply = self._reply.Eval(context)
        seq = reply[REPLY.seq]
        if seq > st[_ST.last_seq] + 0.5:
            st[_ST.last_seq] = seq
            if self.correction != "none":
                applied = self._global(x, P, reply, context.get_time())
                if applied is None:
                    st[_ST.rejected_global] += 1.0
                else:
                    x, P = applied
                    st[_ST.global_corrections] += 1.0

        xd.get_mutable_vector(self._i_x).SetFromVector(x)
        xd.get_mutable_vector(self._i_P).SetFromVector(P.reshape(-1))
        xd.get_mutable_vector(self._i_pose_cov).SetFromVector(np.asarray(self.kernel.pose_covariance(P)).reshape(-1))
        xd.get_mutable_vector(self._i_pose_vel).SetFromVector(self._pose_velocity(x))
        xd.get_mutable_vector(self._i_stats).SetFromVector(st)

    def _global(self, x, P, reply, t):
        """Apply one global reply; None if the reply is invalid (no fix, NaN, bad covariance)."""
        z = reply[_Z_P]
        R_diag = reply[_R_DIAG]
        if reply[REPLY.valid] < 0.5 or not _finite(z) or not _finite(R_diag) or np.any(R_diag < 0):
            return None
        v_e = reply[_V_E]
        T_cam, T_ss = reply[REPLY.T_cam], reply[REPLY.T_ss]
        if self.correction == "simplified":
            i = self.kernel.pose_index
            pose_kf = (x[i[0]], x[i[1]], x[i[2]])
            z_s = delay.simplified_correction(pose_kf, reply[_XY_EV], z, T_cam, T_ss, v_e)
            return self.kernel.global_correct_simplified(x, P, z_s, self.P0_p)
        if self.delay_compensation == "thesis":
            z = delay.compensate_delay(z, T_cam, T_ss, v_e)
        elif self.delay_compensation == "timestamped":
            age = t - reply[REPLY.t_capture]
            z = np.array([z[0] + v_e[0] * age, z[1] + v_e[1] * age, z[2]])
        # the sensor's own covariance when it sends one (GPS: scaled by N_sat), else the filter's R_p
        R_p = np.diag(R_diag) if np.any(R_diag > 0) else self.R_p_default
        x2, P2 = self.kernel.global_correct(x, P, z, R_p)
        if not (_finite(x2) and _finite(P2)):
            return None
        return x2, P2
