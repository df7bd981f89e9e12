"""Range/bearing of a known landmark seen from a robot (the (7.1) geometry with a fixed target).

numpy only.  ``h(pose, l) = [ |l - p|, wrap(atan2(l_y - y, l_x - x) - theta) ]`` with pose = (x, y, theta),
the bearing counter-clockwise from the heading as in :mod:`evloc_drake.models.relative`.
"""
from __future__ import annotations

import math

import numpy as np

from evloc_drake.models.relative import wrap


def landmark_range_bearing(pose, landmark_xy):
    """``(h (2,), H (2x3) = dh/dpose, G (2x2) = dh/dlandmark)``; raises ``ValueError`` when the robot
    stands on the landmark (range below 1 mm, bearing undefined)."""
    dx = float(landmark_xy[0]) - float(pose[0])
    dy = float(landmark_xy[1]) - float(pose[1])
    q = dx * dx + dy * dy
    if q < 1e-6:
        raise ValueError("robot on the landmark: bearing undefined")
    r = math.sqrt(q)
    h = np.array([r, float(wrap(math.atan2(dy, dx) - float(pose[2])))])
    G = np.array([[dx / r, dy / r], [-dy / q, dx / q]])
    H = np.zeros((2, 3))
    H[:, :2] = -G
    H[1, 2] = -1.0
    return h, H, G


def landmark_rows(pose, landmark_xy, rho, phi, var_rho, var_phi, landmark_cov=None):
    """Innovation, Jacobian and noise of one landmark observation: ``(nu (2,), H (2x3), R (2x2))``.
    The bearing innovation is wrapped; the surveyed position's covariance enters as ``G C G^T``."""
    h, H, G = landmark_range_bearing(pose, landmark_xy)
    nu = np.array([float(rho) - h[0], float(wrap(float(phi) - h[1]))])
    R = np.diag([float(var_rho), float(var_phi)])
    if landmark_cov is not None:
        R = R + G @ np.asarray(landmark_cov, dtype=float) @ G.T
    return nu, H, R
