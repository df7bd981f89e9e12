"""Differential-drive kinematics and dynamics (thesis Sec. 3.1), numpy only.

State x = [x, y, theta, v, w] (3.24), input u = [a, alpha] (3.22)/(3.34). Discrete models are
forward: X_k = f(X_{k-1}, u_{k-1}). Poses, velocities and inputs may be sequences or arrays; the
functions return new float arrays. Scalar math uses ``math`` for speed (hot path).

The functions used by the exported C filters (``global5_*``, ``half_angle_step``, ``pose_*``) take
an optional ``math`` namespace (default: the ``math`` module): :mod:`evloc_drake.codegen` passes
``sympy`` and symbols to trace these same equations into C, so they are written once.
"""
from __future__ import annotations

import math

import numpy as np

_I2 = np.eye(2)


def _seq(a):
    """Python floats from an array (fast element access); sequences pass through."""
    return a.tolist() if isinstance(a, np.ndarray) else a


def _sinc_half(w: float, Ts: float) -> float:
    """(2/w) sin(0.5 Ts w) / Ts = sin(h)/h with h = 0.5 Ts w, with the series for small h."""
    h = 0.5 * Ts * w
    if abs(h) < 1e-3:
        h2 = h * h
        return 1.0 - h2 / 6.0 + h2 * h2 / 120.0
    return math.sin(h) / h


def arc_step(pose, v, w, Ts):
    """Exact discretisation (3.10) of (3.1) with v, w held over Ts (ZOH, (3.2)).

    x_k = x + (2v/w) sin(0.5 Ts w) cos(theta + 0.5 Ts w), y likewise with sin, theta_k = theta + Ts w.
    As w -> 0 the chord factor (2v/w) sin(0.5 Ts w) -> v Ts, which is (3.11).
    """
    p = _seq(pose)
    th = p[2]
    chord = v * Ts * _sinc_half(w, Ts)
    mid = th + 0.5 * Ts * w
    return np.array((p[0] + chord * math.cos(mid), p[1] + chord * math.sin(mid), th + Ts * w))


def half_angle_step(pose, v, w, Ts, math=math):
    """First approximation (3.11): x_k = x + Ts v cos(theta + 0.5 Ts w), ..., theta_k = theta + Ts w."""
    p = _seq(pose)
    th = p[2]
    mid = th + 0.5 * Ts * w
    d = Ts * v
    return np.array((p[0] + d * math.cos(mid), p[1] + d * math.sin(mid), th + Ts * w))


def euler_step(pose, v, w, Ts):
    """Second approximation (3.12) = (1.1): x_k = x + Ts v cos(theta), ..., theta_k = theta + Ts w."""
    p = _seq(pose)
    th = p[2]
    d = Ts * v
    return np.array((p[0] + d * math.cos(th), p[1] + d * math.sin(th), th + Ts * w))


def wheels_to_body(v_L, v_R, track):
    """(3.13): v = (v_L + v_R)/2, w = (v_R - v_L)/track. Right wheel faster -> w > 0 (CCW)."""
    return 0.5 * (v_L + v_R), (v_R - v_L) / track


def body_to_wheels(v, w, track):
    """Inverse of (3.13): v_L = v - w track/2, v_R = v + w track/2."""
    half = 0.5 * track * w
    return v - half, v + half


def accel_two_particle(a_L, a_R, gamma, lam):
    """Two-particle local accelerations (3.22): a = gamma (a_R + a_L), alpha = lam gamma (a_R - a_L)."""
    return gamma * (a_R + a_L), lam * gamma * (a_R - a_L)


def accel_three_particle(a_L, a_R, lambda_a, lambda_alpha_gamma):
    """Three-particle local accelerations (3.34): a = lambda_a (a_R + a_L),
    alpha = (lambda_alpha gamma) (a_R - a_L)."""
    return lambda_a * (a_R + a_L), lambda_alpha_gamma * (a_R - a_L)


def local_linear_matrices(Ts):
    """Local linear model (3.23): [v, w]_k = A_v [v, w]_{k-1} + B_v [a, alpha]_{k-1},
    A_v = I2, B_v = Ts I2. Fresh arrays each call."""
    return _I2.copy(), Ts * _I2


def global5_step(x, u, Ts, math=math):
    """Five-state global dynamic model (3.24): pose by (3.11), velocities by (3.23)."""
    s = _seq(x)
    q = _seq(u)
    th, v, w = s[2], s[3], s[4]
    mid = th + 0.5 * Ts * w
    d = Ts * v
    return np.array((s[0] + d * math.cos(mid), s[1] + d * math.sin(mid), th + Ts * w,
                     v + Ts * q[0], w + Ts * q[1]))


def global5_jacobian(x, u, Ts, math=math):
    """Jacobian d f / d x of (3.24) at (x_{k-1}, u_{k-1}) (derived; the Ackermann analogue is (5.12)).

    With s, c = sin, cos(theta + 0.5 Ts w):
    [[1,0,-Ts v s, Ts c, -0.5 Ts^2 v s], [0,1, Ts v c, Ts s, 0.5 Ts^2 v c],
     [0,0,1,0,Ts], [0,0,0,1,0], [0,0,0,0,1]]. ``u`` does not enter (kept for the EKF signature).
    """
    s_ = _seq(x)
    v, w = s_[3], s_[4]
    mid = s_[2] + 0.5 * Ts * w
    s = math.sin(mid)
    c = math.cos(mid)
    tv = Ts * v
    h = 0.5 * Ts * tv
    return np.array(((1.0, 0.0, -tv * s, Ts * c, -h * s),
                     (0.0, 1.0, tv * c, Ts * s, h * c),
                     (0.0, 0.0, 1.0, 0.0, Ts),
                     (0.0, 0.0, 0.0, 1.0, 0.0),
                     (0.0, 0.0, 0.0, 0.0, 1.0)))


def pose_step(pose, vel, Ts, math=math):
    """Cascade pose model: (3.11) fed with vel = [v, w] (in the cascade, the corrected x_v,k)."""
    q = _seq(vel)
    return half_angle_step(pose, q[0], q[1], Ts, math)


def pose_jacobians(pose, vel, Ts, math=math):
    """(A_p 3x3, A_pv 3x2) of pose_step, differential form of (5.40)/(5.42).

    With s, c = sin, cos(theta + 0.5 Ts w) and [v, w] = vel:
    A_p = [[1,0,-Ts v s],[0,1,Ts v c],[0,0,1]],
    A_pv = [[Ts c, -0.5 Ts^2 v s],[Ts s, 0.5 Ts^2 v c],[0, Ts]].
    """
    p = _seq(pose)
    q = _seq(vel)
    v, w = q[0], q[1]
    mid = p[2] + 0.5 * Ts * w
    s = math.sin(mid)
    c = math.cos(mid)
    tv = Ts * v
    h = 0.5 * Ts * tv
    A_p = np.array(((1.0, 0.0, -tv * s), (0.0, 1.0, tv * c), (0.0, 0.0, 1.0)))
    A_pv = np.array(((Ts * c, -h * s), (Ts * s, h * c), (0.0, Ts)))
    return A_p, A_pv
