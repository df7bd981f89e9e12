"""Named filter variants of Chapters 9-10 (thesis notation ``{KF|EKF|UKF}{n}{s|e}{m}m``:
n states, s = differential ("s" in the thesis's Ch. 9 names), e = Ackermann (our suffix,
Ch. 10 writes EKF6s4m etc.), m measurements per step).

``make_filter(name, params=None, Ts=0.05, qr=None)`` builds the kernel with the Q/R of
``qr_tables.default_qr(name)``; ``qr`` (a dict with any of Q, R_v, R_p, P0) overrides them.
"""
from __future__ import annotations

from typing import Optional

from evloc_drake.models.params import TS

from .filters import (AckermannOdometry, CascadeEKF, CascadeModelsEKF, CascadeModelsKF, CascadeReducedEKF,
                      EncoderKF, EncoderOdometry, FullEKF, FullUKF, InputAssignedEKF,
                      InputAssignedUKF)
from .qr_tables import default_qr

__all__ = ["make_filter", "VARIANTS", "variant_names"]

#: name -> (class, model, extra kwargs, time_based_global, description)
#: Pose covariance of Alg 8/12 (5.42): KF2s4m uses the NXT's cheap form (skips A_p), which with the
#: differential Q/R reproduces the order of Fig. 9.11's query counts; KF2e4m keeps A_p P_p A_p^T,
#: because with the Ackermann's much smaller Table 8.2 Q the cheap form ignores how heading
#: uncertainty spreads into position and was overconfident (NEES 169 vs 12 over 30 min; 2 events).
VARIANTS = {
    "KF2s4m": (CascadeModelsKF, "differential", {"approx_pose_cov": True}, False, "Alg 8/12, differential (3.23)+(3.11)"),
    "EKF5s4m": (CascadeReducedEKF, "differential", {}, False, "Alg 6/10, differential (3.24)"),
    "EKF5s7m": (InputAssignedEKF, "differential", {}, True, "Alg 3, differential, z_v(4)+z_p(3)"),
    "EKF7s6m": (FullEKF, "differential", {}, False, "Alg 1, 7 states (accelerations), z_v+[a,alpha]"),
    "EKF7s9m": (FullEKF, "differential", {}, True, "Alg 1, 7 states, z_v+[a,alpha]+z_p"),
    "UKF5s4m": (InputAssignedUKF, "differential", {}, False, "Alg 4, differential, local z_v"),
    "EKF6e7m": (InputAssignedEKF, "ackermann_slip", {}, True, "Alg 3, Ackermann slip, z_v(4)+z_p(3)"),
    "EKF6e4m": (CascadeReducedEKF, "ackermann_slip", {}, False, "Alg 6/10, Ackermann slip"),
    "EKF3e4m": (CascadeModelsEKF, "ackermann_slip", {}, False, "Alg 7/11, Ackermann slip local 3 states"),
    "KF2e4m": (CascadeModelsKF, "ackermann_noslip", {"approx_pose_cov": False}, False, "Alg 8/12, Ackermann no slip"),
    "CEKF5s4m": (CascadeEKF, "differential", {}, False, "Alg 5/9, differential"),
    "UKF5s7m": (FullUKF, "differential", {"accel_states": False}, True,
                "Alg 2 (augmented UKF), differential, z_v(4)+z_p(3)"),
    "ODOMETRY": (EncoderOdometry, "differential", {}, False, "(3.13)+(3.12) from z_enc"),
    "ENCODER_KF": (EncoderKF, "differential", {}, False, "KF on [v,w], z_enc via (3.13)"),
}


def variant_names():
    return list(VARIANTS)


def make_filter(name: str, params=None, Ts: float = TS, qr: Optional[dict] = None):
    """Kernel for a variant name. Raises ValueError for unknown names (listing the allowed
    ones). The kernel gets ``.variant`` (name) and ``.time_based_global`` (True when the
    variant corrects with z_p at every step: EKF5s7m, EKF7s9m, EKF6e7m, UKF5s7m)."""
    if name not in VARIANTS:
        raise ValueError(f"unknown filter variant {name!r}; allowed: {', '.join(VARIANTS)}")
    cls, model, extra, time_based, _ = VARIANTS[name]
    if name == "ODOMETRY" and getattr(params, "wheelbase", None) is not None:
        cls, model = AckermannOdometry, "ackermann_noslip"   # same baseline, car-like encoders
    track = getattr(params, "wheel_track", 0.148) if params is not None else 0.148
    q = default_qr(name, wheel_track=track)
    if qr:
        unknown = set(qr) - {"Q", "R_v", "R_p", "P0"}
        if unknown:
            raise ValueError(f"unknown qr keys {sorted(unknown)}; allowed Q, R_v, R_p, P0")
        q.update({k: v for k, v in qr.items() if v is not None})
    k = cls(model, Q=q["Q"], R_v=q["R_v"], R_p=q["R_p"], P0=q["P0"], params=params, Ts=Ts, **extra)
    k.variant = name
    k.time_based_global = time_based
    return k
