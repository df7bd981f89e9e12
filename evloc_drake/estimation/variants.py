"""The filter-variant registry: one :class:`VariantSpec` per named filter of Chapters 9-10.

Thesis notation ``{KF|EKF|UKF}{n}{s|e}{m}m``: n states, s = differential ("s" in the thesis's Ch. 9
names), e = Ackermann (our suffix, Ch. 10 writes EKF6s4m etc.), m measurements per step.

Everything that depends on the variant is read from its spec: the kernel (:func:`make_filter`), the
Q/R table column (``qr_tables.default_qr``), the allowed ``filter.name`` values and the robot-kind check
of a scenario, and the sensor model the simulated world gives the filter. A new filter is one kernel
class (the :class:`~evloc_drake.estimation.filters.FilterKernel` protocol) plus one
:func:`register_variant` call.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Callable, Dict, Optional, Tuple

from evloc_drake.models.params import TS
from evloc_drake.registry import Registry

from .kernels import (AckermannOdometry, CascadeEKF, CascadeModelsEKF, CascadeModelsKF, CascadeReducedEKF,
                      EncoderKF, EncoderOdometry, FilterKernel, FullEKF, FullUKF, InputAssignedEKF,
                      InputAssignedUKF)

__all__ = ["VariantSpec", "VARIANTS", "register_variant", "unregister_variant", "get_variant", "variant_names", "make_filter",
           "ROBOT_KINDS", "SENSOR_MODELS"]

ROBOT_KINDS = ("differential", "ackermann")
#: what the simulated NXT suite feeds the filter's ``z_v`` port: the suite's ``z_v`` output, the same with
#: the Ackermann lateral-slip vectors (z_v = [vx, vy, w_enc, w_gyr], u = [u1, u2, u3]), or the raw
#: wheel encoders ``z_enc``
SENSOR_MODELS = ("nxt", "nxt_slip", "encoders")


@dataclass(frozen=True)
class VariantSpec:
    """One named filter.

    ``kernel(Q=, R_v=, R_p=, P0=, params=, Ts=)`` builds the kernel. ``qr`` is the (table, column) of
    ``qr_tables.default_qr`` ("8.1"/"8.2" and a column name). ``time_based_global``: the variant corrects
    with z_p at every step (Algs 1-3) rather than on events. ``algorithm`` / ``event_algorithm``: the
    thesis's algorithm numbers (0 for the baselines; None: no event-based form).
    """
    name: str
    robots: Tuple[str, ...]
    algorithm: int
    kernel: Callable[..., FilterKernel]
    qr: Tuple[str, str]
    time_based_global: bool = False
    sensors: str = "nxt"
    event_algorithm: Optional[int] = None
    description: str = ""

    def __post_init__(self):
        bad = [r for r in self.robots if r not in ROBOT_KINDS]
        if bad or not self.robots:
            raise ValueError(f"variant {self.name}: robots {self.robots!r}; allowed: {', '.join(ROBOT_KINDS)}")
        if self.sensors not in SENSOR_MODELS:
            raise ValueError(f"variant {self.name}: sensors = {self.sensors!r}; allowed: {', '.join(SENSOR_MODELS)}")

    @property
    def slip_sensors(self) -> bool:
        """The simulated Ackermann suite reports the slip vectors."""
        return self.sensors == "nxt_slip"

    @property
    def uses_encoders_only(self) -> bool:
        return self.sensors == "encoders"


#: name -> spec, in registration order (the order of tables and ``evloc`` help)
VARIANTS: Dict[str, VariantSpec] = Registry("filter.name")


def register_variant(spec: VariantSpec, replace: bool = False) -> VariantSpec:
    """Add ``spec`` to :data:`VARIANTS` (ValueError if the name is taken, unless ``replace``)."""
    return VARIANTS.register(spec.name, spec, replace)


def unregister_variant(name: str) -> None:
    """Remove a registered variant (tests that register a toy filter clean up with this)."""
    VARIANTS.unregister(name)


def get_variant(name: str) -> VariantSpec:
    """The spec of ``name``; ConfigError (a ValueError) listing the allowed names for an unknown one."""
    return VARIANTS.lookup(name)


def variant_names():
    return list(VARIANTS)


def make_filter(name: str, params=None, Ts: float = TS, qr: Optional[dict] = None):
    """Kernel for a variant name with the Q/R of ``qr_tables.default_qr(name)``; ``qr`` (a dict with any
    of Q, R_v, R_p, P0) overrides them. Raises ValueError for unknown names (listing the allowed ones).
    The kernel gets ``.variant`` (name) and ``.time_based_global`` (from the spec)."""
    from .qr_tables import default_qr
    spec = get_variant(name)
    track = getattr(params, "wheel_track", 0.148) if params is not None else 0.148
    q = default_qr(name, wheel_track=track)
    if qr:
        unknown = set(qr) - {"Q", "R_v", "R_p", "P0"}
        if unknown:
            raise ValueError(f"unknown qr keys {sorted(unknown)}; allowed Q, R_v, R_p, P0")
        q.update({k: v for k, v in qr.items() if v is not None})
    k = spec.kernel(Q=q["Q"], R_v=q["R_v"], R_p=q["R_p"], P0=q["P0"], params=params, Ts=Ts)
    if bool(k.uses_encoders_only) != spec.uses_encoders_only:
        raise ValueError(f"variant {name}: kernel uses_encoders_only = {k.uses_encoders_only} but the spec's "
                         f"sensors = {spec.sensors!r}")
    k.variant = name
    k.time_based_global = spec.time_based_global
    return k


def _odometry(params=None, **kw):
    """The encoder-odometry baseline: differential (3.13)+(3.12), or the car-like encoders of an Ackermann
    robot (params with a wheelbase)."""
    if getattr(params, "wheelbase", None) is not None:
        return AckermannOdometry("ackermann_noslip", params=params, **kw)
    return EncoderOdometry("differential", params=params, **kw)


# Pose covariance of Alg 8/12 (5.42): KF2s4m uses the NXT's cheap form (skips A_p), which with the
# differential Q/R reproduces the order of Fig. 9.11's query counts; KF2e4m keeps A_p P_p A_p^T,
# because with the Ackermann's much smaller Table 8.2 Q the cheap form ignores how heading
# uncertainty spreads into position and was overconfident (NEES 169 vs 12 over 30 min; 2 events).
_DIFF, _ACK, _ANY = ("differential",), ("ackermann",), ROBOT_KINDS
for _spec in (
    VariantSpec("KF2s4m", _DIFF, 8, partial(CascadeModelsKF, "differential", approx_pose_cov=True),
                ("8.1", "alg10_12"), event_algorithm=12, description="Alg 8/12, differential (3.23)+(3.11)"),
    VariantSpec("EKF5s4m", _DIFF, 6, partial(CascadeReducedEKF, "differential"), ("8.1", "alg10_12"),
                event_algorithm=10, description="Alg 6/10, differential (3.24)"),
    VariantSpec("EKF5s7m", _DIFF, 3, partial(InputAssignedEKF, "differential"), ("8.1", "alg3"),
                time_based_global=True, description="Alg 3, differential, z_v(4)+z_p(3)"),
    VariantSpec("EKF7s6m", _DIFF, 1, partial(FullEKF, "differential"), ("8.1", "alg3_accel"),
                description="Alg 1, 7 states (accelerations), z_v+[a,alpha]"),
    VariantSpec("EKF7s9m", _DIFF, 1, partial(FullEKF, "differential"), ("8.1", "alg3_accel"),
                time_based_global=True, description="Alg 1, 7 states, z_v+[a,alpha]+z_p"),
    VariantSpec("UKF5s4m", _DIFF, 4, partial(InputAssignedUKF, "differential"), ("8.1", "alg3"),
                description="Alg 4, differential, local z_v"),
    VariantSpec("EKF6e7m", _ACK, 3, partial(InputAssignedEKF, "ackermann_slip"), ("8.2", "slip"),
                time_based_global=True, sensors="nxt_slip", description="Alg 3, Ackermann slip, z_v(4)+z_p(3)"),
    VariantSpec("EKF6e4m", _ACK, 6, partial(CascadeReducedEKF, "ackermann_slip"), ("8.2", "slip"),
                sensors="nxt_slip", event_algorithm=10, description="Alg 6/10, Ackermann slip"),
    VariantSpec("EKF3e4m", _ACK, 7, partial(CascadeModelsEKF, "ackermann_slip"), ("8.2", "slip"),
                sensors="nxt_slip", event_algorithm=11, description="Alg 7/11, Ackermann slip local 3 states"),
    VariantSpec("KF2e4m", _ACK, 8, partial(CascadeModelsKF, "ackermann_noslip", approx_pose_cov=False),
                ("8.2", "noslip"), event_algorithm=12, description="Alg 8/12, Ackermann no slip"),
    VariantSpec("CEKF5s4m", _DIFF, 5, partial(CascadeEKF, "differential"), ("8.1", "alg3"),
                event_algorithm=9, description="Alg 5/9, differential"),
    VariantSpec("UKF5s7m", _DIFF, 2, partial(FullUKF, "differential", accel_states=False), ("8.1", "alg3"),
                time_based_global=True, description="Alg 2 (augmented UKF), differential, z_v(4)+z_p(3)"),
    VariantSpec("ODOMETRY", _ANY, 0, _odometry, ("8.1", "encoders"), sensors="encoders",
                description="(3.13)+(3.12) from z_enc"),
    VariantSpec("ENCODER_KF", _ANY, 0, partial(EncoderKF, "differential"), ("8.1", "encoders"),
                sensors="encoders", description="KF on [v,w], z_enc via (3.13)"),
):
    register_variant(_spec)
del _spec
