"""Fusion kernels: one class per thesis algorithm (Chapter 5, Algorithms 1-8, and the
encoder baselines), all implementing the :class:`FilterKernel` protocol (numpy only).

Every kernel is stateless between calls: ``(x, P)`` live in the caller (the Drake
LeafSystem's discrete state); the kernel only holds constant configuration (model, Q, R,
precomputed matrices). Each kernel stores the full state ``x = [x, y, theta, x_v...]``
(pose first, ``pose_index = (0, 1, 2)``); the cascaded-model kernels (Alg 7/8) keep the
cross-covariances identically zero (they have none, (5.38)-(5.45)).

Time-based vs event-based: Algorithms 9-12 (Chapter 6) are exactly the kernels of
Algorithms 5-8 with ``global_correct`` called only when an event fires (R_A > R_A,lim,
decided by the LeafSystem / trigger); the time-based algorithms call ``global_correct``
at every step where a z_p exists. Full-measurement Algs 1/3 are also offered as a single
joint update (``step``), which is the thesis's literal form; with linear H and block-diagonal
R, ``local_step`` followed by ``global_correct`` gives the same result (sequential update).

Invalid measurements: ``local_step`` accepts z_v with NaN/inf or the wrong size; it then
skips the correction (prediction only) and sets ``last_local_rejected``. A non-finite input
u is replaced by zeros (``last_input_rejected``). ``global_correct`` with an invalid z_p is
a no-op (``last_global_rejected``). The kernels never raise on bad data.

Models (configuration ``model=``):

* ``'differential'``: x = [x, y, theta, v, w], u = [a, alpha], z_v = [v_enc, w_enc, w_gyr,
  w_comp]; full model (3.24), local (3.23), pose (3.11) with Jacobians (5.40)/(5.42).
* ``'ackermann_slip'``: x = [x, y, theta, vx, vy, w], u = [u1, u2, u3], z_v = [vx_enc,
  vy_enc, w_enc, w_gyr]; full (3.51)/(5.12), local (3.50), pose (3.36), (5.40).
* ``'ackermann_noslip'``: x = [x, y, theta, vx, w], u = [u1, u3], z_v = [vx_enc, w_enc,
  w_gyr, w_comp]; full (3.53), local (3.52), cascade pose (3.11) with v = vx (Ch. 10).
"""
from __future__ import annotations

import math
from typing import Optional, Protocol, Tuple, runtime_checkable

import numpy as np

from evloc_drake.models import ackermann as ack
from evloc_drake.models import differential as dif
from evloc_drake.models.params import (ACKERMANN_NXT, DIFFERENTIAL_NXT, TS, AckermannParams,
                                       DifferentialParams)

from .kalman import (kf_update, pose_only_update, sigma_points, ukf_augmented_step, ukf_augmented_update,
                     ukf_step, ukf_update, valid_measurement)

__all__ = [
    "FilterKernel", "RobotModel", "make_model", "wrap_angle",
    "FullEKF", "FullUKF", "InputAssignedEKF", "InputAssignedUKF", "CascadeEKF",
    "CascadeReducedEKF", "CascadeModelsEKF", "CascadeModelsKF", "EncoderOdometry", "EncoderKF",
]

_TWO_PI = 2.0 * math.pi


def wrap_angle(a: float) -> float:
    """Wrap to [-pi, pi)."""
    return (a + math.pi) % _TWO_PI - math.pi


@runtime_checkable
class FilterKernel(Protocol):
    """Protocol shared by every kernel (ARCHITECTURE.md "estimation/")."""

    n: int
    pose_index: Tuple[int, int, int]

    def initial_state(self, x0=None, P0=None): ...
    def local_step(self, x, P, u, z_v): ...
    def global_correct(self, x, P, z_p, R_p=None): ...
    def pose_covariance(self, P): ...
    def velocity_global(self, x): ...


# ============================================================================ models


class RobotModel:
    """Adapter over ``evloc_drake.models`` giving each kernel what it needs.

    Attributes: ``name``, ``robot`` ('differential'|'ackermann'), ``nv`` (velocity states),
    ``n = 3 + nv``, ``u_dim``, ``zv_dim``, ``H_v`` (zv x nv), ``G_u`` (n x u_dim,
    d f / d u), ``linear_local`` and (if linear) ``A_v``, ``B_v``.
    """

    def __init__(self, name: str, params=None, Ts: float = TS):
        self.name = name
        self.Ts = Ts = float(Ts)
        if name == "differential":
            self.params = params if params is not None else DIFFERENTIAL_NXT
            self.robot = "differential"
            self.nv, self.u_dim = 2, 2
            self.H_v = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0], [0.0, 1.0]])
            self.A_v, self.B_v = dif.local_linear_matrices(Ts)
            self.linear_local = True
        elif name == "ackermann_slip":
            self.params = params if params is not None else ACKERMANN_NXT
            self.robot = "ackermann"
            self.nv, self.u_dim = 3, 3
            self.H_v = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0, 0, 1.0]])
            self.linear_local = False
            la, lg = self.params.lambda_a, self.params.lambda_alpha_gamma
            self.B_v = Ts * np.diag([la, la, lg])
        elif name == "ackermann_noslip":
            self.params = params if params is not None else ACKERMANN_NXT
            self.robot = "ackermann"
            self.nv, self.u_dim = 2, 2
            self.H_v = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0], [0.0, 1.0]])
            self.A_v, self.B_v = ack.noslip_local_matrices(
                Ts, self.params.lambda_a, self.params.lambda_alpha_gamma)
            self.linear_local = True
        else:
            raise ValueError(f"unknown model {name!r}; allowed: 'differential', "
                             "'ackermann_slip', 'ackermann_noslip'")
        self.n = 3 + self.nv
        self.zv_dim = self.H_v.shape[0]
        self.G_u = np.zeros((self.n, self.u_dim))
        self.G_u[3:, :] = self.B_v

    # full-state model f(x, u), F = df/dx  -------------------------------------------
    def f_full(self, x, u):
        Ts = self.Ts
        if self.name == "differential":
            return dif.global5_step(x, u, Ts)
        p = self.params
        if self.name == "ackermann_slip":
            return ack.global6_step(x, u, Ts, p.lambda_a, p.lambda_alpha_gamma)
        return ack.noslip_global_step(x, u, Ts, p.lambda_a, p.lambda_alpha_gamma)

    def F_full(self, x, u):
        if self.name == "differential":
            return dif.global5_jacobian(x, u, self.Ts)
        if self.name == "ackermann_slip":
            return ack.global6_jacobian(x, u, self.Ts)
        return ack.noslip_global_jacobian(x, u, self.Ts)

    # local velocity model ----------------------------------------------------------
    def f_v(self, xv, u):
        if self.linear_local:
            return self.A_v @ xv + self.B_v @ u
        p = self.params
        return ack.slip_local_step(xv, u, self.Ts, p.lambda_a, p.lambda_alpha_gamma)

    def Av_at(self, xv):
        if self.linear_local:
            return self.A_v
        return ack.slip_local_jacobian(xv, self.Ts)

    # cascade pose model (5.39) and Jacobians (5.40) -----------------------------------
    def pose_step(self, pose, xv):
        if self.name == "ackermann_slip":
            return ack.kinematics_step(pose, xv, self.Ts)
        return dif.pose_step(pose, xv, self.Ts)   # (3.11); Ackermann no slip with v = vx

    def pose_jacobians(self, pose, xv):
        if self.name == "ackermann_slip":
            return ack.pose_jacobians_slip(pose, xv, self.Ts)
        return dif.pose_jacobians(pose, xv, self.Ts)

    def velocity_world(self, x) -> Tuple[float, float]:
        th = float(x[2])
        c, s = math.cos(th), math.sin(th)
        if self.name == "ackermann_slip":
            vx, vy = float(x[3]), float(x[4])
            return vx * c - vy * s, vx * s + vy * c
        v = float(x[3])
        return v * c, v * s


def make_model(model, params=None, Ts: float = TS) -> RobotModel:
    """``RobotModel`` from a name (or pass through an existing one)."""
    if isinstance(model, RobotModel):
        return model
    return RobotModel(model, params, Ts)


# ============================================================================ base


def _as_mat(A, n, name):
    A = np.asarray(A, dtype=float)
    if A.ndim == 1:
        A = np.diag(A)
    if A.shape != (n, n):
        raise ValueError(f"{name} must be {n}x{n}, got {A.shape}")
    return A


def _joint_update(x, P, z_p, R_p, z_v, R_v, H):
    """One correction with the stacked z = [z_p ; z_v] and block-diagonal R (the literal Alg 1/3
    full-measurement form, (5.11) row order)."""
    m = len(z_v)
    R = np.zeros((3 + m, 3 + m))
    R[:3, :3] = R_p
    R[3:, 3:] = R_v
    x, P, _, _ = kf_update(x, P, np.concatenate([z_p, z_v]), H, R)
    return x, P


class _Kernel:
    """Common configuration and protocol pieces."""

    algorithm: int = 0
    event_algorithm: Optional[int] = None
    uses_encoders_only = False
    pose_index = (0, 1, 2)

    def __init__(self, model="differential", Q=None, R_v=None, R_p=None, P0=None,
                 params=None, Ts: float = TS, n: Optional[int] = None, zv_dim: Optional[int] = None):
        self.model = make_model(model, params, Ts)
        self.Ts = float(Ts)
        self.robot = self.model.robot
        self.n = int(n if n is not None else self.model.n)
        self.u_dim = self.model.u_dim
        self.zv_dim = int(zv_dim if zv_dim is not None else self.model.zv_dim)
        n_ = self.n
        self.Q = _as_mat(Q if Q is not None else np.full(n_, 1e-4), n_, "Q")
        self.R_v = _as_mat(R_v if R_v is not None else np.full(self.zv_dim, 1e-2), self.zv_dim, "R_v")
        self.R_p = _as_mat(R_p if R_p is not None else [1.5e-4, 1.5e-4, 1e-5], 3, "R_p")
        self.P0 = _as_mat(P0 if P0 is not None else np.full(n_, 1e-4), n_, "P0")
        self._zero_u = np.zeros(self.u_dim)
        self._H_p_full = np.zeros((3, n_))
        self._H_p_full[0, 0] = self._H_p_full[1, 1] = self._H_p_full[2, 2] = 1.0
        self.last_local_rejected = False
        self.last_global_rejected = False
        self.last_input_rejected = False

    # -- protocol ------------------------------------------------------------------
    def initial_state(self, x0=None, P0=None):
        """``(x, P)`` copies of the initial state (default zeros) and covariance (default P0)."""
        x = np.zeros(self.n) if x0 is None else np.array(x0, dtype=float).reshape(-1)
        if x.shape[0] != self.n:
            raise ValueError(f"x0 must have length {self.n}")
        P = self.P0.copy() if P0 is None else _as_mat(P0, self.n, "P0").copy()
        return x, 0.5 * (P + P.T)

    def pose_covariance(self, P):
        """3x3 pose block ``P_p``."""
        return np.array(P[:3, :3], dtype=float)

    def velocity_global(self, x):
        """World-frame velocity ``(vx_W, vy_W)`` for the delay compensation (8.1)."""
        return self.model.velocity_world(x)

    # -- helpers -------------------------------------------------------------------
    def _check_u(self, u):
        if u is not None and valid_measurement(u, self.u_dim):
            self.last_input_rejected = False
            return np.asarray(u, dtype=float)
        self.last_input_rejected = True
        return self._zero_u

    def _check_zp(self, x, z_p, R_p):
        """Validated z_p with theta moved to the branch nearest x_theta, and R_p."""
        if not valid_measurement(z_p, 3):
            self.last_global_rejected = True
            return None, None
        R = self.R_p if R_p is None else _as_mat(R_p, 3, "R_p")
        if not np.all(np.isfinite(R)):
            self.last_global_rejected = True
            return None, None
        self.last_global_rejected = False
        z = np.array(z_p, dtype=float)
        z[2] = float(x[2]) + wrap_angle(z[2] - float(x[2]))
        return z, R

    def global_correct(self, x, P, z_p, R_p=None):
        """Global correction with z_p = [x, y, theta] (H_p = I_3). Default: full-state
        correction of every state through the cross-covariances (GLOBAL_EKF (5.31))."""
        z, R = self._check_zp(x, z_p, R_p)
        if z is None:
            return x, P
        xn, Pn, _, _ = kf_update(x, P, z, self._H_p_full, R)
        return xn, Pn

    def global_correct_simplified(self, x, P, z_p_shifted, P0_p=None):
        """Simplified global correction (8.2), sign corrected (see ``delay.simplified_correction``):
        the pose is replaced by ``z_p_shifted`` (which already carries the corrected-sign
        shift, so the estimate moves to the measurement), P_p is reset to ``P0_p``
        (default: this kernel's initial pose covariance) and the pose/velocity
        cross-covariances are zeroed. Velocities are untouched. Invalid z -> no-op."""
        if not valid_measurement(z_p_shifted, 3):
            self.last_global_rejected = True
            return x, P
        self.last_global_rejected = False
        xn = np.array(x, dtype=float)
        xn[:3] = np.asarray(z_p_shifted, dtype=float)
        Pn = np.array(P, dtype=float)
        Pn[:3, :] = 0.0
        Pn[:, :3] = 0.0
        Pn[:3, :3] = self.P0[:3, :3] if P0_p is None else _as_mat(P0_p, 3, "P0_p")
        return xn, 0.5 * (Pn + Pn.T)



_pose_only_correct = pose_only_update   # kalman.py, shared with the C export (evloc_drake.codegen)


# ============================================================================ full-state EKFs


class CascadeEKF(_Kernel):
    """Algorithm 5 (cascade EKF, (5.32), L9259-9349); event-based: Algorithm 9.

    PREDICT the full state with the full model ((3.24) / (3.51)) and Jacobian (W = I);
    LOCAL correction with z_v only (H = [0 H_v], inverse of size zv); GLOBAL correction
    (``global_correct``) with z_p on the locally corrected (x, P), updating every state
    and the full P (GLOBAL_EKF (5.31)). Read sequentially this equals Alg 3 exactly
    (spec §2.10). As Alg 9 the LeafSystem calls ``global_correct`` only on events.
    """

    algorithm = 5
    event_algorithm = 9

    def __init__(self, model="differential", Q=None, R_v=None, R_p=None, P0=None,
                 params=None, Ts: float = TS):
        super().__init__(model, Q, R_v, R_p, P0, params, Ts)
        m = self.model
        self.H_v_full = np.zeros((self.zv_dim, self.n))
        self.H_v_full[:, 3:] = m.H_v

    def _predict(self, x, P, u):
        F = self.model.F_full(x, u)
        xn = self.model.f_full(x, u)
        Pn = F @ P @ F.T + self.Q
        return xn, 0.5 * (Pn + Pn.T)

    def local_step(self, x, P, u, z_v):
        """Prediction + local correction with z_v (LOCAL_EKF (5.30))."""
        u = self._check_u(u)
        x, P = self._predict(x, P, u)
        if not valid_measurement(z_v, self.zv_dim):
            self.last_local_rejected = True
            return x, P
        self.last_local_rejected = False
        x, P, _, _ = kf_update(x, P, np.asarray(z_v, dtype=float), self.H_v_full, self.R_v)
        return x, P

    def step(self, x, P, u, z_v, z_p=None, R_p=None):
        """One time-based step: ``local_step`` then (if z_p) ``global_correct``."""
        x, P = self.local_step(x, P, u, z_v)
        if z_p is not None:
            x, P = self.global_correct(x, P, z_p, R_p)
        return x, P


class InputAssignedEKF(CascadeEKF):
    """Algorithm 3 (EKF with input assignment, L6170-6243): the accelerometers are the
    model input u, z = [z_v ; z_p] (EKF5s7m differential, EKF6e7m Ackermann slip).

    ``step`` is the thesis's literal form: one joint correction with the stacked
    (zv+3)-row measurement (a (zv+3)x(zv+3) inverse). ``local_step``/``global_correct``
    (the protocol, as called by the LeafSystem) apply the same rows sequentially, which
    with linear H and block-diagonal R is mathematically identical (spec §2.10)."""

    algorithm = 3
    event_algorithm = None

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.H_full = np.vstack([self._H_p_full, self.H_v_full])

    def step(self, x, P, u, z_v, z_p=None, R_p=None):
        """Joint Alg 3 update with z = [z_p ; z_v] (sectioned order (5.11)); falls back to
        the rows that are valid."""
        u = self._check_u(u)
        x, P = self._predict(x, P, u)
        zv_ok = valid_measurement(z_v, self.zv_dim)
        self.last_local_rejected = not zv_ok
        zp, R = (None, None) if z_p is None else self._check_zp(x, z_p, R_p)
        if zp is None or not zv_ok:
            if zv_ok:
                x, P, _, _ = kf_update(x, P, np.asarray(z_v, float), self.H_v_full, self.R_v)
            elif zp is not None:
                x, P, _, _ = kf_update(x, P, zp, self._H_p_full, R)
            return x, P
        return _joint_update(x, P, zp, R, np.asarray(z_v, float), self.R_v, self.H_full)


class CascadeReducedEKF(CascadeEKF):
    """Algorithm 6 (reduced cascade EKF, (5.33)-(5.35), L9350-9437); event-based: Alg 10.

    Prediction and local correction as Alg 5; the global correction updates only the pose
    and its covariance block: ``K_p = P_p (P_p + R_p)^-1``, ``x_p += K_p dz``,
    ``P_p -= K_p P_p``; x_v, P_v, P_pv are untouched (K_vp = 0, K_p H_p P_pv omitted:
    the "less optimistic" filter). EKF5s4m (differential), EKF6e4m (Ackermann).

    Covariance consistency (our finding, tested): the literal (5.34) - P_p reduced, P_pv
    kept - can make the joint P indefinite (P_p shrinks below P_pv P_v^-1 P_vp; seen on the
    Ackermann slip model within a few hundred steps). By default we therefore apply the
    omitted term to the cross block, ``P_pv <- (I - K_p) P_pv`` (the Joseph form of the
    pose-only gain K = [K_p; 0], PSD by construction). x_v, P_v and K_vp = 0 are unchanged,
    so the velocity estimate is the same either way (and equal to Alg 7's).
    ``literal_cross=True`` reproduces (5.34) verbatim.
    """

    algorithm = 6
    event_algorithm = 10

    def __init__(self, model="differential", Q=None, R_v=None, R_p=None, P0=None,
                 params=None, Ts: float = TS, literal_cross: bool = False):
        super().__init__(model, Q, R_v, R_p, P0, params, Ts)
        self.literal_cross = bool(literal_cross)

    def global_correct(self, x, P, z_p, R_p=None):
        z, R = self._check_zp(x, z_p, R_p)
        if z is None:
            return x, P
        return _pose_only_correct(x, P, z, R, not getattr(self, "literal_cross", True))


class FullEKF(CascadeEKF):
    """Algorithm 1 (EKF with full measurement, L5817-5889), in the Chapter 9 form with the
    accelerations appended to the state (spec §2.4, reconstructed): differential
    x = [x, y, theta, v, w, a, alpha] (7 states); Ackermann slip
    x = [x, y, theta, vx, vy, w, u1, u2, u3]. The acceleration states are random walks
    (``a_k = a_{k-1} + w_a``, not stated by the thesis); the model has no input, and the
    accelerometer reading u enters as measurement rows: z = [z_v, u] (EKF7s6m) plus z_p
    when time-based (EKF7s9m: ``step`` does the joint 9-row update; ``local_step`` +
    ``global_correct`` give the same result sequentially)."""

    algorithm = 1
    event_algorithm = None

    def __init__(self, model="differential", Q=None, R_v=None, R_p=None, P0=None,
                 params=None, Ts: float = TS):
        m = make_model(model, params, Ts)
        n = m.n + m.u_dim
        zv = m.zv_dim + m.u_dim
        _Kernel.__init__(self, m, Q, R_v, R_p, P0, params, Ts, n=n, zv_dim=zv)
        self.sensor_zv_dim = m.zv_dim
        self.meas_dim = zv          # rows of R_v: [z_v, u]
        self.zv_dim = m.zv_dim      # length of the z_v port
        self.H_v_full = np.zeros((zv, n))
        self.H_v_full[: m.zv_dim, 3 : m.n] = m.H_v
        self.H_v_full[m.zv_dim :, m.n :] = np.eye(m.u_dim)
        self.H_full = np.vstack([self._H_p_full, self.H_v_full])
        self._n0 = m.n

    def _predict(self, x, P, u_unused):
        n0 = self._n0
        m = self.model
        acc = x[n0:]
        F = np.eye(self.n)
        F[:n0, :n0] = m.F_full(x[:n0], acc)
        F[:n0, n0:] = m.G_u
        xn = np.empty(self.n)
        xn[:n0] = m.f_full(x[:n0], acc)
        xn[n0:] = acc
        Pn = F @ P @ F.T + self.Q
        return xn, 0.5 * (Pn + Pn.T)

    def _zrows(self, u, z_v):
        """Measurement vector and row mask from the valid parts of z_v and u."""
        zv_ok = valid_measurement(z_v, self.sensor_zv_dim)
        u_ok = u is not None and valid_measurement(u, self.u_dim)
        self.last_local_rejected = not zv_ok
        self.last_input_rejected = not u_ok
        if zv_ok and u_ok:
            return np.concatenate([np.asarray(z_v, float), np.asarray(u, float)]), None
        if not (zv_ok or u_ok):
            return None, None
        k = self.sensor_zv_dim
        idx = np.arange(k) if zv_ok else np.arange(k, self.meas_dim)
        return np.asarray(z_v if zv_ok else u, float), idx

    def local_step(self, x, P, u, z_v):
        """Prediction (no input) + correction with [z_v, u] (accelerometers as measurements)."""
        x, P = self._predict(x, P, None)
        z, idx = self._zrows(u, z_v)
        if z is None:
            return x, P
        if idx is None:
            H, R = self.H_v_full, self.R_v
        else:
            H, R = self.H_v_full[idx], self.R_v[np.ix_(idx, idx)]
        x, P, _, _ = kf_update(x, P, z, H, R)
        return x, P

    def step(self, x, P, u, z_v, z_p=None, R_p=None):
        """Alg 1 literally: prediction then one joint correction with z = [z_p, z_v, u]."""
        x, P = self._predict(x, P, None)
        z, idx = self._zrows(u, z_v)
        zp, R = (None, None) if z_p is None else self._check_zp(x, z_p, R_p)
        if zp is None or z is None or idx is not None:
            if z is not None:
                H = self.H_v_full if idx is None else self.H_v_full[idx]
                Rv = self.R_v if idx is None else self.R_v[np.ix_(idx, idx)]
                x, P, _, _ = kf_update(x, P, z, H, Rv)
            if zp is not None:
                x, P, _, _ = kf_update(x, P, zp, self._H_p_full, R)
            return x, P
        return _joint_update(x, P, zp, R, z, self.R_v, self.H_full)


# ============================================================================ UKFs


def _default_kappa(n: int) -> float:
    """Thesis recommendation kappa = 3 - n (4.43), clipped at 0 so W0 >= 0 (for n >= 3 this
    is the plain 2n-point UT (4.29)/(4.30) with W = 1/(2n); see spec §1.9 caution)."""
    return max(3.0 - n, 0.0)


class InputAssignedUKF(_Kernel):
    """Algorithm 4 (UKF with input assignment, L6244-6416), additive-noise form
    (4.31)-(4.39) with the kappa weights (4.42)/(4.43) and re-drawn sigma points (4.34).
    Full state as Alg 3, u = accelerometers. UKF5s4m (Ch. 9): local z_v only; a
    ``global_correct`` (UKF update with h = pose) is available for z_p."""

    algorithm = 4

    def __init__(self, model="differential", Q=None, R_v=None, R_p=None, P0=None,
                 params=None, Ts: float = TS, kappa: Optional[float] = None):
        super().__init__(model, Q, R_v, R_p, P0, params, Ts)
        self.kappa = _default_kappa(self.n) if kappa is None else float(kappa)
        self.H_v_full = np.zeros((self.zv_dim, self.n))
        self.H_v_full[:, 3:] = self.model.H_v

    def local_step(self, x, P, u, z_v):
        u = self._check_u(u)
        m = self.model
        fx = lambda s: m.f_full(s, u)  # noqa: E731
        ok = valid_measurement(z_v, self.zv_dim)
        self.last_local_rejected = not ok
        H = self.H_v_full
        x, P, _, _ = ukf_step(x, P, fx, lambda s: H @ s, np.asarray(z_v, float) if ok else None,
                              self.Q, self.R_v, self.kappa)
        return x, P

    def global_correct(self, x, P, z_p, R_p=None):
        z, R = self._check_zp(x, z_p, R_p)
        if z is None:
            return x, P
        x, P, _, _ = ukf_update(x, P, lambda s: s[:3], z, R, self.kappa)
        return x, P


class FullUKF(_Kernel):
    """Algorithm 2 (UKF with full measurement, augmented form, L5890-5970).

    Augmented state [x, w, n], P^a = blkdiag(P, Q, R) (4.40)/(4.41), kappa weights of the
    augmented dimension, f(x, w) = f(x, u) + w and h(x, n) = H x + n passed the noise
    parts of the sigma points, no +Q/+R (spec §2.5). ``accel_states=True``: the Alg 1 state
    with accelerations as random-walk states and z = [z_v, u] (as FullEKF);
    ``accel_states=False``: the 5/6-state model with u as input and z = z_v (+ z_p), i.e.
    UKF5s7m. ``global_correct`` is the augmented UKF update with z_p (time-based: every
    step)."""

    algorithm = 2

    def __init__(self, model="differential", Q=None, R_v=None, R_p=None, P0=None,
                 params=None, Ts: float = TS, kappa: Optional[float] = None,
                 accel_states: bool = False, redraw: bool = True):
        m = make_model(model, params, Ts)
        self.accel_states = bool(accel_states)
        if accel_states:
            n, zv = m.n + m.u_dim, m.zv_dim + m.u_dim
        else:
            n, zv = m.n, m.zv_dim
        _Kernel.__init__(self, m, Q, R_v, R_p, P0, params, Ts, n=n, zv_dim=zv)
        self.redraw = bool(redraw)
        self._n0 = m.n
        self.sensor_zv_dim = m.zv_dim
        self.meas_dim = zv
        self.zv_dim = m.zv_dim
        H = np.zeros((zv, n))
        H[: m.zv_dim, 3 : m.n] = m.H_v
        if accel_states:
            H[m.zv_dim :, m.n :] = np.eye(m.u_dim)
        self.H_v_full = H
        na_local = n + n + zv   # augmented [x, w, n]
        self.kappa = _default_kappa(na_local) if kappa is None else float(kappa)
        self.kappa_global = _default_kappa(n + 3) if kappa is None else float(kappa)

    def local_step(self, x, P, u, z_v):
        m = self.model
        n0 = self._n0
        if self.accel_states:
            def f(s, w):
                out = np.empty(self.n)
                out[:n0] = m.f_full(s[:n0], s[n0:])
                out[n0:] = s[n0:]
                return out + w
            ok_v = valid_measurement(z_v, self.sensor_zv_dim)
            ok_u = u is not None and valid_measurement(u, self.u_dim)
            self.last_input_rejected = not ok_u
            ok = ok_v and ok_u
            z = np.concatenate([np.asarray(z_v, float), np.asarray(u, float)]) if ok else None
        else:
            uu = self._check_u(u)
            f = lambda s, w: m.f_full(s, uu) + w  # noqa: E731
            ok = valid_measurement(z_v, self.sensor_zv_dim)
            z = np.asarray(z_v, float) if ok else None
        self.last_local_rejected = not ok
        H = self.H_v_full
        h = lambda s, nn: H @ s + nn  # noqa: E731
        if z is None:
            # prediction only: augmented with [x, w]
            from .kalman import ukf_augmented_predict
            xp, Pp = ukf_augmented_predict(x, P, f, self.Q, self.kappa)
            return xp, Pp
        x, P, _, _ = ukf_augmented_step(x, P, f, h, z, self.Q, self.R_v, self.kappa,
                                        redraw=self.redraw)
        return x, P

    def global_correct(self, x, P, z_p, R_p=None):
        z, R = self._check_zp(x, z_p, R_p)
        if z is None:
            return x, P
        x, P, _, _ = ukf_augmented_update(x, P, lambda s, nn: s[:3] + nn, z, R, self.kappa_global)
        return x, P


# ============================================================================ cascaded models


class _PoseOnlyGlobal(_Kernel):
    """Global stage on the pose alone, ``K_p = P_p (P_p + R_p)^-1`` with H_p = I (5.43)/(5.45):
    the models-in-cascade filters and the baselines keep no pose-velocity cross-covariance."""

    def global_correct(self, x, P, z_p, R_p=None):
        z, R = self._check_zp(x, z_p, R_p)
        if z is None:
            return x, P
        return _pose_only_correct(x, P, z, R, False)


class CascadeModelsEKF(_PoseOnlyGlobal):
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

    algorithm = 7
    event_algorithm = 11

    def __init__(self, model="ackermann_slip", Q=None, R_v=None, R_p=None, P0=None,
                 params=None, Ts: float = TS, approx_pose_cov: bool = False):
        super().__init__(model, Q, R_v, R_p, P0, params, Ts)
        self.approx_pose_cov = bool(approx_pose_cov)
        self.Q_p = self.Q[:3, :3].copy()
        self.Q_v = self.Q[3:, 3:].copy()
        self.H_v = self.model.H_v

    def initial_state(self, x0=None, P0=None):
        x, P = super().initial_state(x0, P0)
        P[:3, 3:] = 0.0
        P[3:, :3] = 0.0
        return x, P

    def local_step(self, x, P, u, z_v):
        u = self._check_u(u)
        m = self.model
        xv0 = x[3:]
        Av = m.Av_at(xv0)
        xv = m.f_v(xv0, u)
        Pv = Av @ P[3:, 3:] @ Av.T + self.Q_v
        Pv = 0.5 * (Pv + Pv.T)
        if valid_measurement(z_v, self.zv_dim):
            self.last_local_rejected = False
            xv, Pv, _, _ = kf_update(xv, Pv, np.asarray(z_v, float), self.H_v, self.R_v)
        else:
            self.last_local_rejected = True
        pose0 = x[:3]
        pose = m.pose_step(pose0, xv)
        A_p, A_pv = m.pose_jacobians(pose0, xv)
        Pp0 = P[:3, :3]
        Pp = (Pp0 if self.approx_pose_cov else A_p @ Pp0 @ A_p.T) + A_pv @ Pv @ A_pv.T + self.Q_p
        xn = np.empty(self.n)
        xn[:3] = pose
        xn[3:] = xv
        Pn = np.zeros((self.n, self.n))
        Pn[:3, :3] = 0.5 * (Pp + Pp.T)
        Pn[3:, 3:] = Pv
        return xn, Pn



class CascadeModelsKF(_PoseOnlyGlobal):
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

    algorithm = 8
    event_algorithm = 12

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

    def initial_state(self, x0=None, P0=None):
        x, P = super().initial_state(x0, P0)
        P[:3, 3:] = 0.0
        P[3:, :3] = 0.0
        return x, P

    def local_step(self, x, P, u, z_v):
        Ts = self.Ts
        X = x.tolist() if isinstance(x, np.ndarray) else list(x)
        PL = P.tolist() if isinstance(P, np.ndarray) else P
        # input (3.23)/(3.52)
        if isinstance(u, np.ndarray):
            u = u.tolist()
        if u is None or len(u) != 2 or not math.isfinite(u[0] + u[1]):
            self.last_input_rejected = True
            u0 = u1 = 0.0
        else:
            self.last_input_rejected = False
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
            self.last_local_rejected = False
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
        else:
            self.last_local_rejected = True
        # pose (3.11) with the corrected velocity and the previous heading (5.39)
        th = X[2]
        mid = th + 0.5 * Ts * w
        c = math.cos(mid)
        s = math.sin(mid)
        tv = Ts * v
        px = X[0] + tv * c
        py = X[1] + tv * s
        pth = th + Ts * w
        # (5.42): A_pv P_v A_pv^T, rows r0 = (Ts c, -h s), r1 = (Ts s, h c), r2 = (0, Ts)
        h = 0.5 * Ts * tv
        r00, r01 = Ts * c, -h * s
        r10, r11 = Ts * s, h * c
        t00 = a * r00 + b * r01; t01 = b * r00 + d * r01      # P_v r0
        t10 = a * r10 + b * r11; t11 = b * r10 + d * r11      # P_v r1
        t20 = b * Ts; t21 = d * Ts                            # P_v r2
        m00 = r00 * t00 + r01 * t01
        m01 = r00 * t10 + r01 * t11
        m02 = r00 * t20 + r01 * t21
        m11 = r10 * t10 + r11 * t11
        m12 = r10 * t20 + r11 * t21
        m22 = Ts * t21
        p00 = PL[0][0]; p01 = 0.5 * (PL[0][1] + PL[1][0]); p02 = 0.5 * (PL[0][2] + PL[2][0])
        p11 = PL[1][1]; p12 = 0.5 * (PL[1][2] + PL[2][1]); p22 = PL[2][2]
        if not self.approx_pose_cov:
            # A_p P_p A_p^T with A_p = [[1,0,ea],[0,1,eb],[0,0,1]]
            ea, eb = -tv * s, tv * c
            n00 = p00 + 2.0 * ea * p02 + ea * ea * p22
            n01 = p01 + ea * p12 + eb * p02 + ea * eb * p22
            n02 = p02 + ea * p22
            n11 = p11 + 2.0 * eb * p12 + eb * eb * p22
            n12 = p12 + eb * p22
            p00, p01, p02, p11, p12 = n00, n01, n02, n11, n12
        Qp = self._Qp
        q00 = p00 + m00 + Qp[0][0]; q01 = p01 + m01 + Qp[0][1]; q02 = p02 + m02 + Qp[0][2]
        q11 = p11 + m11 + Qp[1][1]; q12 = p12 + m12 + Qp[1][2]; q22 = p22 + m22 + Qp[2][2]
        xn = np.array((px, py, pth, v, w))
        Pn = np.array(((q00, q01, q02, 0.0, 0.0),
                       (q01, q11, q12, 0.0, 0.0),
                       (q02, q12, q22, 0.0, 0.0),
                       (0.0, 0.0, 0.0, a, b),
                       (0.0, 0.0, 0.0, b, d)))
        return xn, Pn



# ============================================================================ baselines


class EncoderKF(CascadeModelsKF):
    """Baseline "Encoder KF" of Table 9.1 (Fig. 4.3 / (3.13)): a KF on x_v = [v, w] with a
    random-walk model (A = I, no input) and z_enc = [v_L, v_R] through the inverse of
    (3.13), ``H = [[1, -t/2], [1, t/2]]`` (t = wheel track); pose by (3.11).
    ``u`` is ignored."""

    algorithm = 0
    event_algorithm = None
    uses_encoders_only = True

    def __init__(self, model="differential", Q=None, R_v=None, R_p=None, P0=None,
                 params=None, Ts: float = TS, approx_pose_cov: bool = False):
        m = make_model(model, params, Ts)
        t = float(getattr(m.params, "wheel_track", 0.148))
        H = np.array([[1.0, -0.5 * t], [1.0, 0.5 * t]])
        super().__init__(m, Q, R_v, R_p, P0, params, Ts, approx_pose_cov, H_v=H,
                         B_v=np.zeros((2, 2)))
        self.track = t

    def local_step(self, x, P, u, z_v):
        x, P = super().local_step(x, P, None, z_v)
        self.last_input_rejected = False
        return x, P


class EncoderOdometry(_PoseOnlyGlobal):
    """Baseline odometry (Table 9.2): z_enc = [v_L, v_R] -> (v, w) by (3.13), pose by the
    Euler model (3.12). x = [x, y, theta, v, w]; P_p is propagated with the measured-speed
    covariance (``A_p P_p A_p^T + A_pv R_vw A_pv^T + Q_p``) so an event / global correction
    can still be applied (pose-only, like Alg 6). Invalid z_enc: the previous (v, w) are
    held. ``u`` is ignored."""

    algorithm = 0
    uses_encoders_only = True

    def __init__(self, model="differential", Q=None, R_v=None, R_p=None, P0=None,
                 params=None, Ts: float = TS):
        m = make_model(model, params, Ts)
        super().__init__(m, Q, R_v, R_p, P0, params, Ts, zv_dim=2)
        self.track = t = float(getattr(m.params, "wheel_track", 0.148))
        T = np.array([[0.5, 0.5], [-1.0 / t, 1.0 / t]])   # (3.13)
        self._T = T
        self.R_vw = T @ self.R_v @ T.T
        self.Q_p = self.Q[:3, :3].copy()

    def local_step(self, x, P, u, z_v):
        Ts = self.Ts
        vw = self._body_velocity(z_v)
        if vw is not None:
            self.last_local_rejected = False
            v, w = vw
        else:
            self.last_local_rejected = True
            v, w = float(x[3]), float(x[4])
        th = float(x[2])
        c, s = math.cos(th), math.sin(th)
        xn = np.array((x[0] + Ts * v * c, x[1] + Ts * v * s, th + Ts * w, v, w))
        A_p = np.array(((1.0, 0.0, -Ts * v * s), (0.0, 1.0, Ts * v * c), (0.0, 0.0, 1.0)))
        A_pv = np.array(((Ts * c, 0.0), (Ts * s, 0.0), (0.0, Ts)))
        Pp = A_p @ P[:3, :3] @ A_p.T + A_pv @ self.R_vw @ A_pv.T + self.Q_p
        Pn = np.zeros((5, 5))
        Pn[:3, :3] = 0.5 * (Pp + Pp.T)
        Pn[3:, 3:] = self.R_vw
        return xn, Pn

    def _body_velocity(self, z_v):
        """(v, w) from z_enc = [v_L, v_R] by (3.13); None if invalid."""
        if not valid_measurement(z_v, 2):
            return None
        vL, vR = float(z_v[0]), float(z_v[1])
        return 0.5 * (vL + vR), (vR - vL) / self.track



class AckermannOdometry(EncoderOdometry):
    """Ackermann baseline odometry: z_enc = [vx_enc, phi_enc, w_front_enc] (rear encoder speed,
    steering angle from the integrated front encoder, L13221-13229) -> v = vx,
    w = vx tan(phi) / l (3.39); pose by (3.12). R_v is the rear wheel-speed variance, mapped to
    (v, w) as the differential baseline maps it through (3.13)."""

    def __init__(self, model="ackermann_noslip", Q=None, R_v=None, R_p=None, P0=None,
                 params=None, Ts: float = TS):
        super().__init__(model, Q, R_v, R_p, P0, params, Ts)
        self.zv_dim = 3
        self.wheelbase = float(getattr(self.model.params, "wheelbase", 0.167))
        # as (3.13) maps wheel-speed variance through 1/track, (3.39) maps it through 1/l near phi = 0
        self.R_vw = np.diag([self.R_v[0, 0], self.R_v[0, 0] / self.wheelbase ** 2])

    def _body_velocity(self, z_v):
        if not valid_measurement(z_v, 3):
            return None
        vx, phi = float(z_v[0]), float(z_v[1])
        return vx, vx * math.tan(phi) / self.wheelbase

