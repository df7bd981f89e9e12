"""Ackermann (car-like, bicycle-model) kinematics and dynamics (thesis Sec. 3.2), numpy only.

Slip model: x = [x, y, theta, vx, vy, w], u = [u1, u2, u3] with u1 = a_fx + a_rx,
u2 = a_fy + a_ry, u3 = a_fy - a_ry (front/rear axle-centre accelerometers, (3.48)/(3.49)).
No-slip model: x_v = [vx, w], u = [u1, u3]; global x = [x, y, theta, vx, w] (3.53).
All discrete models are forward Euler, right-hand sides at k-1.
"""
from __future__ import annotations

import math

import numpy as np

_I2 = np.eye(2)


def _seq(a):
    return a.tolist() if isinstance(a, np.ndarray) else a


def kinematics_step(pose, vel3, Ts):
    """(3.36): L_k = L_{k-1} + Ts R(theta) [vx, vy, w] (Euler of (3.35))."""
    p = _seq(pose)
    q = _seq(vel3)
    th = p[2]
    vx, vy, w = q[0], q[1], q[2]
    c = math.cos(th)
    s = math.sin(th)
    return np.array((p[0] + Ts * (vx * c - vy * s), p[1] + Ts * (vx * s + vy * c), th + Ts * w))


def pose_jacobians_slip(pose, vel3, Ts):
    """(A_p 3x3, A_pv 3x3) of kinematics_step (5.40), with cs = Ts cos(theta), sn = Ts sin(theta):
    A_p = [[1,0,-vx sn - vy cs],[0,1,vx cs - vy sn],[0,0,1]], A_pv = [[cs,-sn,0],[sn,cs,0],[0,0,Ts]]."""
    p = _seq(pose)
    q = _seq(vel3)
    vx, vy = q[0], q[1]
    cs = Ts * math.cos(p[2])
    sn = Ts * math.sin(p[2])
    A_p = np.array(((1.0, 0.0, -vx * sn - vy * cs), (0.0, 1.0, vx * cs - vy * sn), (0.0, 0.0, 1.0)))
    A_pv = np.array(((cs, -sn, 0.0), (sn, cs, 0.0), (0.0, 0.0, Ts)))
    return A_p, A_pv


def body_accelerations(dvx, dvy, vx, vy, w):
    """(3.38): a_x = dvx - vy w, a_y = dvy + vx w (tangential + normal components, (3.37))."""
    return dvx - vy * w, dvy + vx * w


def yaw_rate(vx, steer, wheelbase):
    """(3.39): w = vx tan(phi) / l (bicycle model, phi = mean steering angle)."""
    if isinstance(steer, np.ndarray):
        return vx * np.tan(steer) / wheelbase
    return vx * math.tan(steer) / wheelbase


def slip_local_step(xv, u, Ts, lambda_a, lambda_alpha_gamma):
    """Discrete local model with slip (3.50) (Euler of (3.49)):
    vx_k = vx + Ts (vy w + lambda_a u1), vy_k = vy + Ts (-vx w + lambda_a u2),
    w_k = w + Ts lambda_alpha_gamma u3."""
    s = _seq(xv)
    q = _seq(u)
    vx, vy, w = s[0], s[1], s[2]
    return np.array((vx + Ts * (vy * w + lambda_a * q[0]),
                     vy + Ts * (-vx * w + lambda_a * q[1]),
                     w + Ts * lambda_alpha_gamma * q[2]))


def slip_local_jacobian(xv, Ts):
    """A_v of (3.50) (L9600-9609): [[1, Ts w, Ts vy], [-Ts w, 1, -Ts vx], [0, 0, 1]]."""
    s = _seq(xv)
    vx, vy, w = s[0], s[1], s[2]
    tw = Ts * w
    return np.array(((1.0, tw, Ts * vy), (-tw, 1.0, -Ts * vx), (0.0, 0.0, 1.0)))


def global6_step(x, u, Ts, lambda_a, lambda_alpha_gamma):
    """Six-state global model (3.51), printed in full as (5.12): pose by (3.36), velocities by (3.50)."""
    s = _seq(x)
    q = _seq(u)
    th, vx, vy, w = s[2], s[3], s[4], s[5]
    c = math.cos(th)
    sn = math.sin(th)
    return np.array((s[0] + Ts * (vx * c - vy * sn),
                     s[1] + Ts * (vx * sn + vy * c),
                     th + Ts * w,
                     vx + Ts * (vy * w + lambda_a * q[0]),
                     vy + Ts * (-vx * w + lambda_a * q[1]),
                     w + Ts * lambda_alpha_gamma * q[2]))


def global6_jacobian(x, u, Ts):
    """Jacobian (5.12) of (3.51), cs = Ts cos(theta), sn = Ts sin(theta). ``u`` does not enter."""
    s = _seq(x)
    th, vx, vy, w = s[2], s[3], s[4], s[5]
    cs = Ts * math.cos(th)
    sn = Ts * math.sin(th)
    tw = Ts * w
    return np.array(((1.0, 0.0, -vx * sn - vy * cs, cs, -sn, 0.0),
                     (0.0, 1.0, vx * cs - vy * sn, sn, cs, 0.0),
                     (0.0, 0.0, 1.0, 0.0, 0.0, Ts),
                     (0.0, 0.0, 0.0, 1.0, tw, Ts * vy),
                     (0.0, 0.0, 0.0, -tw, 1.0, -Ts * vx),
                     (0.0, 0.0, 0.0, 0.0, 0.0, 1.0)))


def noslip_local_matrices(Ts, lambda_a, lambda_alpha_gamma):
    """No-slip local linear model (3.52), vy ~ 0: A_v = I2, B_v = Ts diag(lambda_a, lambda_alpha_gamma)."""
    return _I2.copy(), np.array(((Ts * lambda_a, 0.0), (0.0, Ts * lambda_alpha_gamma)))


def noslip_global_step(x, u, Ts, lambda_a, lambda_alpha_gamma):
    """No-slip global model (3.53) (reconstructed in the spec), x = [x, y, theta, vx, w], u = [u1, u3]:
    X_k = X + Ts [vx cos(theta), vx sin(theta), w, lambda_a u1, lambda_alpha_gamma u3] (Euler).
    (The thesis's KF2e4m runs the pose with (3.11) instead: use differential.pose_step for that.)"""
    s = _seq(x)
    q = _seq(u)
    th, vx, w = s[2], s[3], s[4]
    d = Ts * vx
    return np.array((s[0] + d * math.cos(th), s[1] + d * math.sin(th), th + Ts * w,
                     vx + Ts * lambda_a * q[0], w + Ts * lambda_alpha_gamma * q[1]))


def noslip_global_jacobian(x, u, Ts):
    """Jacobian of (3.53): [[1,0,-Ts vx sin, Ts cos, 0], [0,1, Ts vx cos, Ts sin, 0],
    [0,0,1,0,Ts], [0,0,0,1,0], [0,0,0,0,1]]. ``u`` does not enter."""
    s = _seq(x)
    th, vx = s[2], s[3]
    cs = Ts * math.cos(th)
    sn = Ts * math.sin(th)
    return np.array(((1.0, 0.0, -vx * sn, cs, 0.0),
                     (0.0, 1.0, vx * cs, sn, 0.0),
                     (0.0, 0.0, 1.0, 0.0, Ts),
                     (0.0, 0.0, 0.0, 1.0, 0.0),
                     (0.0, 0.0, 0.0, 0.0, 1.0)))
