"""Global-measurement delay compensation, thesis Ch. 8 (§8.1.5), eqs. (8.1) and (8.2).

(8.1) shift the received measurement by the global velocity stored at the event:
``dT = T_cam + 0.5 (T_ss - T_cam)``, ``x += v_x dT``, ``y += v_y dT``, theta unchanged.

(8.2) simplified correction (no Kalman gain, very limited platforms): with the estimate
``p_ev`` stored at the event, ``dT = (T_ss - T_cam)/2`` and the current estimate
``p_kf``, the thesis prints ``dX = (x_ev + v_x dT) - x_GM``, ``x = x_KF + dX``. That sign
moves the estimate *away* from the measurement; we implement the corrected sign
``x = x_KF - dX = x_GM + (x_KF - x_ev - v_x dT)`` (spec ch6_7 §B, ch8_12 §1.5), theta =
theta_GM, and the caller resets P_p (see ``filters.global_correct_simplified``).
"""
from __future__ import annotations

import numpy as np

__all__ = ["delay_interval", "compensate_delay", "simplified_delay_interval",
           "simplified_correction"]


def delay_interval(T_cam: float, T_ss: float) -> float:
    """(8.1): ``dT = T_cam + 0.5 (T_ss - T_cam)``."""
    return float(T_cam) + 0.5 * (float(T_ss) - float(T_cam))


def compensate_delay(z_p, T_cam: float, T_ss: float, v_W) -> np.ndarray:
    """(8.1): return ``[x + v_x dT, y + v_y dT, theta]`` for the received ``z_p``.

    ``v_W = (v_x, v_y)`` is the world-frame velocity stored when the request was sent."""
    dT = delay_interval(T_cam, T_ss)
    z = np.array(z_p, dtype=float)
    z[0] += float(v_W[0]) * dT
    z[1] += float(v_W[1]) * dT
    return z


def simplified_delay_interval(T_cam: float, T_ss: float) -> float:
    """(8.2): ``dT = (T_ss - T_cam)/2``."""
    return 0.5 * (float(T_ss) - float(T_cam))


def simplified_correction(pose_kf, pose_ev, z_p, T_cam: float, T_ss: float, v_W) -> np.ndarray:
    """(8.2), sign corrected: the pose that replaces the current estimate.

    ``pose_kf``: current estimate [x, y, theta]; ``pose_ev``: estimate stored at the
    event; ``z_p``: received camera pose; ``v_W``: velocity stored at the event.
    ``dX = (x_ev + v_x dT) - x_GM`` (printed), returned ``x = x_KF - dX``; theta = theta_GM.
    The result is the "shifted" z_p to give ``filters.*.global_correct_simplified``.
    """
    dT = simplified_delay_interval(T_cam, T_ss)
    dX = (float(pose_ev[0]) + float(v_W[0]) * dT) - float(z_p[0])
    dY = (float(pose_ev[1]) + float(v_W[1]) * dT) - float(z_p[1])
    return np.array([float(pose_kf[0]) - dX, float(pose_kf[1]) - dY, float(z_p[2])])
