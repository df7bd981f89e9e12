"""Kernels with the models in cascade: Alg 7/11 (EKF) and Alg 8/12 (KF, the NXT filter)."""
from __future__ import annotations

import math

import numpy as np

from evloc_drake.models.params import TS

from ..kalman import kf_update, valid_measurement
from .base import PoseOnlyGlobal
from .model import make_model

__all__ = ["CascadeModelsEKF", "CascadeModelsKF"]


def pose_step_cov(p00, p01, p02, p11, p12, p22, ea, eb):
    """A_p P_p A_p^T of the pose step (3.11) in floats, A_p = [[1, 0, ea], [0, 1, eb], [0, 0, 1]]:
    the entries (00, 01, 02, 11, 12); 22 is unchanged."""
    return (p00 + 2.0 * ea * p02 + ea * ea * p22, p01 + ea * p12 + eb * p02 + ea * eb * p22, p02 + ea * p22,
            p11 + 2.0 * eb * p12 + eb * eb * p22, p12 + eb * p22)


def velocity_pose_cov(pa, pb, pd, Ts, tv, c, s):
    """(5.42): A_pv P_v A_pv^T in floats, P_v = [[pa, pb], [pb, pd]], rows of A_pv r0 = (Ts c, -h s),
    r1 = (Ts s, h c), r2 = (0, Ts) with h = Ts tv / 2: the entries (00, 01, 02, 11, 12, 22)."""
    h = 0.5 * Ts * tv
    r00, r01 = Ts * c, -h * s
    r10, r11 = Ts * s, h * c
    t00 = pa * r00 + pb * r01; t01 = pb * r00 + pd * r01      # P_v r0
    t10 = pa * r10 + pb * r11; t11 = pb * r10 + pd * r11      # P_v r1
    t20 = pb * Ts; t21 = pd * Ts                              # P_v r2
    return (r00 * t00 + r01 * t01, r00 * t10 + r01 * t11, r00 * t20 + r01 * t21,
            r10 * t10 + r11 * t11, r10 * t20 + r11 * t21, Ts * t21)


def pose_velocity_cov(q00, q01, q02, q11, q12, q22, a, b, d) -> np.ndarray:
    """The 5x5 covariance of [pose, velocity] with no pose-velocity cross terms (the cascades' form)."""
    return np.fromiter((q00, q01, q02, 0.0, 0.0,          # flat then reshaped: cheaper than nested
                        q01, q11, q12, 0.0, 0.0,
                        q02, q12, q22, 0.0, 0.0,
                        0.0, 0.0, 0.0, a, b,
                        0.0, 0.0, 0.0, b, d), float, 25).reshape(5, 5)


class CascadeModelsEKF(PoseOnlyGlobal):
    """Algorithm 7 (cascade filter with cascaded models, (5.38)-(5.44), L10147-10290);
    event-based: Algorithm 11.

    LOCAL EKF on x_v only (5.38) (model (3.50) with slip; for linear local models this is
    a KF); POSE from the global kinematic model with the corrected current velocity and
    the previous heading (5.39); P_p by (5.42) - exact-without-cross form
    ``A_p P_p A_p^T + A_pv P_v A_pv^T + Q_p`` or, with ``approx_pose_cov=True``, the cheap
    ``P_p + A_pv P_v A_pv^T + Q_p``. The Jacobians are evaluated at (previous pose,
    corrected velocity) - the exact linearisation point of f_p (spec review note).
    GLOBAL correction (5.43): pose only, 3x3. No cross-covariances (kept zero in P).
    EKF3e4m (Ackermann slip)."""


    def __init__(self, model="ackermann_slip", Q=None, R_v=None, R_p=None, P0=None,
                 params=None, Ts: float = TS, approx_pose_cov: bool = False):
        super().__init__(model, Q, R_v, R_p, P0, params, Ts)
        self.approx_pose_cov = bool(approx_pose_cov)
        self.Q_p = self.Q[:3, :3].copy()
        self.Q_v = self.Q[3:, 3:].copy()
        self.H_v = self.model.H_v

    def local_step(self, x, P, u, z_v):
        u = self._check_u(u)
        m = self.model
        xv0 = x[3:]
        Av = m.Av_at(xv0)
        xv = m.f_v(xv0, u)
        Pv = Av @ P[3:, 3:] @ Av.T + self.Q_v
        Pv = 0.5 * (Pv + Pv.T)
        if valid_measurement(z_v, self.zv_dim):
            xv, Pv, _, _ = kf_update(xv, Pv, np.asarray(z_v, float), self.H_v, self.R_v)
            Pv_pose = Pv
        else:                                   # unobserved velocity: toward rest
            xv, Pv, Pv_pose = self.missing_velocity.velocity_block(xv, Pv)
        pose0 = x[:3]
        pose = m.pose_step(pose0, xv)
        A_p, A_pv = m.pose_jacobians(pose0, xv)
        Pp0 = P[:3, :3]
        Pp = (Pp0 if self.approx_pose_cov else A_p @ Pp0 @ A_p.T) + A_pv @ Pv_pose @ A_pv.T + self.Q_p
        xn = np.empty(self.n)
        xn[:3] = pose
        xn[3:] = xv
        Pn = np.zeros((self.n, self.n))
        Pn[:3, :3] = 0.5 * (Pp + Pp.T)
        Pn[3:, 3:] = Pv
        return xn, Pn



class CascadeModelsKF(PoseOnlyGlobal):
    """Algorithm 8 (KF cascade with cascaded models, (5.45), L10291-10410); event-based:
    Algorithm 12 (the NXT filter). KF2s4m (differential, (3.23)) and KF2e4m (Ackermann no
    slip, (3.52), pose by (3.11) with v = vx).

    Hot path, plain floats: LOCAL linear KF on x_v = [v, w] (A_v = I, B_v = Ts I or
    Ts diag(lambda_a, lambda_alpha_gamma)); the correction uses the information form
    ``P+ = (P-^-1 + H^T R^-1 H)^-1``, ``x+ = x- + P+ H^T R^-1 (z - H x-)``, identical to the
    4x4-inverse gain ``K = P- H^T (H P- H^T + R)^-1`` (matrix-inversion lemma) but needs only
    2x2 inverses with ``H^T R^-1`` and ``H^T R^-1 H`` precomputed; POSE (3.11) with the
    corrected velocity and previous heading (5.39); P_p by (5.42) (exact form, or
    ``approx_pose_cov=True`` to skip A_p); GLOBAL 3x3 pose correction."""


    def __init__(self, model="differential", Q=None, R_v=None, R_p=None, P0=None,
                 params=None, Ts: float = TS, approx_pose_cov: bool = False,
                 H_v=None, B_v=None):
        m = make_model(model, params, Ts)
        if m.nv != 2 or not m.linear_local:
            raise ValueError("CascadeModelsKF needs a 2-state linear local model "
                             "('differential' or 'ackermann_noslip')")
        H_v = m.H_v if H_v is None else np.asarray(H_v, dtype=float)
        super().__init__(m, Q, R_v, R_p, P0, params, Ts, zv_dim=H_v.shape[0])
        self.H_v = H_v
        self.B_v = m.B_v if B_v is None else np.asarray(B_v, dtype=float)
        self.approx_pose_cov = bool(approx_pose_cov)
        Rinv = np.linalg.inv(self.R_v)          # constant, once
        HtRi = H_v.T @ Rinv                     # 2 x m
        HtRiH = HtRi @ H_v                      # 2 x 2
        self._HtRi = [list(r) for r in HtRi.tolist()]
        self._J = HtRiH.tolist()
        self._B = self.B_v.tolist()
        self._Qv = self.Q[3:, 3:].tolist()
        self._Qp = self.Q[:3, :3].tolist()
        self.Q_p = self.Q[:3, :3].copy()
        self._m = self.zv_dim
        self._Hrows = H_v.tolist()

    def local_step(self, x, P, u, z_v):
        X = x.tolist() if isinstance(x, np.ndarray) else list(x)
        PL = P.tolist() if isinstance(P, np.ndarray) else P
        px, py, pth, v, w, a, b, d, pa, pb, pd, c, s, _ = self.propagate_floats(X, PL, u, z_v)
        Ts = self.Ts
        tv = Ts * v
        m00, m01, m02, m11, m12, m22 = velocity_pose_cov(pa, pb, pd, Ts, tv, c, s)
        p00 = PL[0][0]; p01 = 0.5 * (PL[0][1] + PL[1][0]); p02 = 0.5 * (PL[0][2] + PL[2][0])
        p11 = PL[1][1]; p12 = 0.5 * (PL[1][2] + PL[2][1]); p22 = PL[2][2]
        if not self.approx_pose_cov:
            p00, p01, p02, p11, p12 = pose_step_cov(p00, p01, p02, p11, p12, p22, -tv * s, tv * c)
        Qp = self._Qp
        q00 = p00 + m00 + Qp[0][0]; q01 = p01 + m01 + Qp[0][1]; q02 = p02 + m02 + Qp[0][2]
        q11 = p11 + m11 + Qp[1][1]; q12 = p12 + m12 + Qp[1][2]; q22 = p22 + m22 + Qp[2][2]
        return np.array((px, py, pth, v, w)), pose_velocity_cov(q00, q01, q02, q11, q12, q22, a, b, d)

    def propagate_floats(self, X, PL, u, z_v):
        """The local KF and the pose step (3.11)/(5.39) of :meth:`local_step` in plain floats, without
        the pose covariance: ``(px, py, pth, v, w, a, b, d, pa, pb, pd, c, s, measured)`` with ``(a, b,
        d)`` the posterior P_v, ``(pa, pb, pd)`` the P_v that (5.42) propagates into the pose (P_v, or
        the missing velocity's white-equivalent), ``c, s`` the cosine and sine of the midpoint heading,
        ``measured`` whether ``z_v`` corrected the velocity. ``X``, ``PL``: x and P as lists.
        (A wrapper that propagates the pose covariance itself,
        :class:`~evloc_drake.estimation.global_fusion.MotionNoiseKernel`, calls this.)"""
        Ts = self.Ts
        # input (3.23)/(3.52)
        if isinstance(u, np.ndarray):
            u = u.tolist()
        if u is None or len(u) != 2 or not math.isfinite(u[0] + u[1]):
            u0 = u1 = 0.0
        else:
            u0, u1 = float(u[0]), float(u[1])
        B = self._B
        v = X[3] + B[0][0] * u0 + B[0][1] * u1
        w = X[4] + B[1][0] * u0 + B[1][1] * u1
        Qv = self._Qv
        a = PL[3][3] + Qv[0][0]
        b = 0.5 * (PL[3][4] + PL[4][3]) + Qv[0][1]
        d = PL[4][4] + Qv[1][1]
        # local correction
        z = z_v.tolist() if isinstance(z_v, np.ndarray) else z_v
        ok = z is not None and len(z) == self._m
        if ok:
            try:
                ok = math.isfinite(math.fsum(z))
            except (TypeError, ValueError):
                ok = False
        if ok:
            det = a * d - b * b
            J = self._J
            # information matrix Y = P^-1 + H^T R^-1 H
            y00 = d / det + J[0][0]
            y01 = -b / det + J[0][1]
            y11 = a / det + J[1][1]
            dy = y00 * y11 - y01 * y01
            a, b, d = y11 / dy, -y01 / dy, y00 / dy
            # innovation projected: g = H^T R^-1 (z - H x)
            Hr = self._Hrows
            HtRi = self._HtRi
            g0 = g1 = 0.0
            for i in range(self._m):
                r = float(z[i]) - (Hr[i][0] * v + Hr[i][1] * w)
                g0 += HtRi[0][i] * r
                g1 += HtRi[1][i] * r
            v, w = v + a * g0 + b * g1, w + b * g0 + d * g1
            pa, pb, pd = a, b, d
        else:                               # unobserved velocity: toward rest (missing_velocity)
            xv, Pv, Pv_pose = self.missing_velocity.velocity_block((v, w), ((a, b), (b, d)))
            v, w = float(xv[0]), float(xv[1])
            a, b, d = float(Pv[0, 0]), float(Pv[0, 1]), float(Pv[1, 1])
            pa, pb, pd = float(Pv_pose[0, 0]), float(Pv_pose[0, 1]), float(Pv_pose[1, 1])
        # pose (3.11) with the corrected velocity and the previous heading (5.39)
        th = X[2]
        mid = th + 0.5 * Ts * w
        c = math.cos(mid)
        s = math.sin(mid)
        tv = Ts * v
        px = X[0] + tv * c
        py = X[1] + tv * s
        pth = th + Ts * w
        return px, py, pth, v, w, a, b, d, pa, pb, pd, c, s, ok
