"""The robot models of Chapter 3 as the kernels use them (numpy only)."""
from __future__ import annotations

import math
from typing import Tuple

import numpy as np

from evloc_drake.models import ackermann as ack
from evloc_drake.models import differential as dif
from evloc_drake.models.params import ACKERMANN_NXT, DIFFERENTIAL_NXT, TS

__all__ = ["RobotModel", "make_model"]


class RobotModel:
    """Adapter over ``evloc_drake.models`` giving each kernel what it needs.

    Attributes: ``name``, ``robot`` ('differential'|'ackermann'), ``nv`` (velocity states),
    ``velocity_fields`` / ``input_fields`` (names of x_v and u),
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
            self.velocity_fields, self.input_fields = ("v", "w"), ("a", "alpha")
            self.H_v = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0], [0.0, 1.0]])
            self.A_v, self.B_v = dif.local_linear_matrices(Ts)
            self.linear_local = True
        elif name == "ackermann_slip":
            self.params = params if params is not None else ACKERMANN_NXT
            self.robot = "ackermann"
            self.nv, self.u_dim = 3, 3
            self.velocity_fields, self.input_fields = ("vx", "vy", "w"), ("u1", "u2", "u3")
            self.H_v = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0, 0, 1.0]])
            self.linear_local = False
            la, lg = self.params.lambda_a, self.params.lambda_alpha_gamma
            self.B_v = Ts * np.diag([la, la, lg])
        elif name == "ackermann_noslip":
            self.params = params if params is not None else ACKERMANN_NXT
            self.robot = "ackermann"
            self.nv, self.u_dim = 2, 2
            self.velocity_fields, self.input_fields = ("vx", "w"), ("u1", "u3")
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
