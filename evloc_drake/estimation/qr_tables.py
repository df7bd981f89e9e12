"""Q/R defaults of thesis Tables 8.1 (differential NXT) and 8.2 (Ackermann NXT), in one place.

The thesis numbers are kept verbatim in ``TABLE_8_1`` / ``TABLE_8_2`` (spec ch8_12 §1.6,
ch3 §3.1; merged cells were lost in the PDF, the column reading below is documented).

Unit interpretation (the thesis never states the units; our states are SI):

* **length entries are read in decimetres**: a variance of ``q`` dm^2 is ``q * 1e-2`` m^2,
  a velocity variance of ``q`` (dm/s)^2 is ``q * 1e-2`` (m/s)^2. E.g. Q_p = 0.0002 dm^2 =
  2e-6 m^2 per step; R_GM = 0.015 dm^2 = 1.5e-4 m^2 (sigma 1.2 cm, consistent with a 640x480
  overhead camera); R_v,enc = 0.4 (dm/s)^2 = 4e-3 (m/s)^2.
* **angle entries are rad** (rad^2, (rad/s)^2), used as printed.

* **Q entries are spectral densities per second**, discretised as ``Q_k = Q_c Ts`` -- the
  thesis's own approximation ``Q_k ~ W Q_c W^T Ts`` (L6788-6797) with W = I. Read per step
  instead, the pose covariance grows ~4x faster than Fig. 9.11's query counts allow (measured:
  251 queries in 3 min at R_A,lim = 0.125 against the thesis's 95); read per second, the
  3-min sweep gives the order of Fig. 9.11 (README, "Bandwidth vs accuracy").

With this reading the event rates at R_A,lim ~ 0.125 are of the order of Fig. 9.11.
Override ``LENGTH_VARIANCE_SCALE`` only through ``default_qr(..., length_variance_scale=)``.

Column reading (ours, after spec ch3 §3.1):

* Table 8.1: Q_v = (0.3, 0.1) for the full-state filters (Alg 1-5, read as the Alg 3
  column), (0.5, 0.2) for Alg 10 and Alg 12 (EKF5s4m, KF2s4m: the merged cell).
* Table 8.2: Q_w = 0.03 for the slip filters (Alg 3/10/11), 0.9 for Alg 12 (KF2e4m);
  R_v,y,enc = 0.098 only with slip; R_w,comp = 0.97 only for the no-slip KF2e4m
  (z_v = [vx, w_enc, w_gyr, w_comp]); the slip filters use z_v = [vx, vy, w_enc, w_gyr].

Not in the thesis (our defaults, documented as such): the initial covariance P0
(pose 5 mm / 0.01 rad, velocity 1 cm/s / 0.01 rad/s, so R_A(P0) is well below the
recommended 0.125 < R_A,lim < 2), the accelerometer-measurement variances and the
random-walk Q of the acceleration states of Alg 1 (EKF7s*), the wheel-speed variance of
the encoder baselines (derived from R_w,enc through (3.13)).
"""
from __future__ import annotations

import numpy as np

__all__ = ["TABLE_8_1", "TABLE_8_2", "LENGTH_VARIANCE_SCALE", "QR_COLUMNS", "default_qr", "table_qr",
           "VARIANT_QR_KEYS"]

#: dm^2 -> m^2
LENGTH_VARIANCE_SCALE = 1e-2
#: Q_k = Q_c * Ts with Ts = 50 ms (see the module docstring)
Q_TIME_SCALE = 0.05

# ---- verbatim thesis numbers (units as printed, i.e. unstated) ---------------------------
TABLE_8_1 = {
    "Q": {"x": 0.0002, "y": 0.0002, "theta": 0.0002,
          "v": {"alg3": 0.3, "alg10_12": 0.5},
          "w": {"alg3": 0.1, "alg10_12": 0.2}},
    "R": {"x_GM": 0.015, "y_GM": 0.015, "theta_GM": 0.00001,
          "v_enc": 0.4, "w_enc": 0.015, "w_gyr": 0.023, "w_comp": 0.088},
}
TABLE_8_2 = {
    "Q": {"x": 0.0001, "y": 0.0001, "theta": 0.0001,
          "vx": 0.01, "vy": 0.01,   # vy printed "-" for Alg 12 (no state); slip filters: same as vx (ours)
          "w": {"alg3_10_11": 0.03, "alg12": 0.9}},
    "R": {"x_GM": 0.015, "y_GM": 0.015, "theta_GM": 0.00001,
          "vx_enc": 0.01, "vy_enc": 0.098, "w_enc": 0.038, "w_gyr": 0.013,
          "w_comp": {"alg12": 0.97}},
}

# ---- our (non-thesis) defaults, SI ---------------------------------------------------------
_P0_POSE = (2.5e-5, 2.5e-5, 1e-4)
_P0_VEL = 1e-4
_R_ACC_DIFF = (0.01, 1.0)          # a [(m/s^2)^2], alpha [(rad/s^2)^2]
_Q_ACC_DIFF = (0.05, 2.0)          # random walk per step
_R_ACC_ACK = (0.02, 0.02, 0.02)    # u1, u2, u3 [(m/s^2)^2]
_Q_ACC_ACK = (0.1, 0.1, 0.1)

#: the (table, column) pairs :func:`table_qr` knows: Table 8.1 column of Alg 3 (the full-state filters),
#: the same with Alg 1's acceleration states, the merged Alg 10/12 cell, and the encoder baselines;
#: Table 8.2 with and without slip
QR_COLUMNS = (("8.1", "alg3"), ("8.1", "alg3_accel"), ("8.1", "alg10_12"), ("8.1", "encoders"),
              ("8.2", "slip"), ("8.2", "noslip"))


def __getattr__(name):
    # VARIANT_QR_KEYS (variant name -> (table, column)) is read from the variant registry, so it includes
    # variants registered after import
    if name == "VARIANT_QR_KEYS":
        from .variants import VARIANTS
        return {n: spec.qr for n, spec in VARIANTS.items()}
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _diff(column, L):
    t, r = TABLE_8_1["Q"], TABLE_8_1["R"]
    Q_p = [t["x"] * L, t["y"] * L, t["theta"]]
    col = "alg3" if column == "alg3" else "alg10_12"
    Q_v = [t["v"][col] * L, t["w"][col]]
    R_v = [r["v_enc"] * L, r["w_enc"], r["w_gyr"], r["w_comp"]]
    R_p = [r["x_GM"] * L, r["y_GM"] * L, r["theta_GM"]]
    return Q_p, Q_v, R_v, R_p


#: the default profile's heading variance of a global fix that does not state its own (the camera) [rad^2]:
#: the simulated camera's nominal heading sigma, 0.01 rad (models/sensors.py ``CameraConfig``), where Tables
#: 8.1/8.2 give theta_GM = 1e-5, ten times below it. An R below the sensor's noise left each fix's heading
#: overconfident (x1 camera EBGC heading NEES 1.5 where 1 is consistent; x3 with adaptive_noise, 2-D NEES
#: up to 4.4), and the innovations cannot tell it where the prior dwarfs R. The tables' x, y (1.5e-4 m^2,
#: 6x the camera's (5 mm)^2) stay: an R above the noise is the side the adaptation (which only scales up)
#: and a worse camera leave safe.
DEFAULT_PROFILE_R_THETA = 1.0e-4


def default_qr(name: str, length_variance_scale: float = LENGTH_VARIANCE_SCALE,
               wheel_track: float = 0.148) -> dict:
    """SI defaults for a ``variants.make_filter`` name: :func:`table_qr` of its spec's ``qr`` column.
    ValueError for an unknown name (listing the allowed ones)."""
    from .variants import get_variant
    table, column = get_variant(name).qr
    return table_qr(table, column, length_variance_scale, wheel_track)


def table_qr(table: str, column: str, length_variance_scale: float = LENGTH_VARIANCE_SCALE,
             wheel_track: float = 0.148) -> dict:
    """SI Q/R/P0 of one (table, column) of :data:`QR_COLUMNS`.

    Returns ``dict(Q=(n,n), R_v=(m,m), R_p=(3,3), P0=(n,n))`` with the kernel's state
    layout (pose first). All matrices are diagonal. For the Alg 1 column ("alg3_accel", EKF7s*) R_v
    covers ``[z_v(4), a, alpha]``; for "encoders" (ODOMETRY/ENCODER_KF) R_v is the wheel-speed
    covariance of ``z_enc = [v_L, v_R]`` (ODOMETRY uses Q only for its pose covariance).
    """
    if (table, column) not in QR_COLUMNS:
        raise ValueError(f"unknown Q/R column {(table, column)!r}; allowed: {QR_COLUMNS}")
    L = float(length_variance_scale)
    if table == "8.1":
        Q_p, Q_v, R_v, R_p = _diff("alg3" if column in ("alg3", "alg3_accel") else "alg10_12", L)
        P0 = list(_P0_POSE) + [_P0_VEL, _P0_VEL]
        if column == "alg3_accel":
            Q = Q_p + Q_v + list(_Q_ACC_DIFF)
            R_v = R_v + list(_R_ACC_DIFF)
            P0 = P0 + [_R_ACC_DIFF[0], _R_ACC_DIFF[1]]
        elif column == "encoders":
            # wheel-speed variance from R_w,enc through (3.13): var(w) = 2 var(v_wheel) / b^2
            r_wheel = TABLE_8_1["R"]["w_enc"] * wheel_track ** 2 / 2.0
            R_v = [r_wheel, r_wheel]
            Q = Q_p + Q_v
        else:
            Q = Q_p + Q_v
    else:
        t, r = TABLE_8_2["Q"], TABLE_8_2["R"]
        Q_p = [t["x"] * L, t["y"] * L, t["theta"]]
        R_p = [r["x_GM"] * L, r["y_GM"] * L, r["theta_GM"]]
        if column == "slip":
            Q_v = [t["vx"] * L, t["vy"] * L, t["w"]["alg3_10_11"]]
            R_v = [r["vx_enc"] * L, r["vy_enc"] * L, r["w_enc"], r["w_gyr"]]
            P0 = list(_P0_POSE) + [_P0_VEL] * 3
        else:
            Q_v = [t["vx"] * L, t["w"]["alg12"]]
            R_v = [r["vx_enc"] * L, r["w_enc"], r["w_gyr"], r["w_comp"]["alg12"]]
            P0 = list(_P0_POSE) + [_P0_VEL] * 2
        Q = Q_p + Q_v
    return dict(Q=np.diag(Q) * Q_TIME_SCALE, R_v=np.diag(R_v), R_p=np.diag(R_p), P0=np.diag(P0))
