"""Physical parameters of the thesis's LEGO NXT robots, SI units (m, rad, s, PWM in %).

The thesis gives lengths in mm (L13502-13508); they are converted to metres here.

Not in the thesis (defaults chosen for this library, see ARCHITECTURE.md):
- wheel radius (0.028 m, a standard NXT wheel; the thesis calibrates it with ref. [121]);
- the true differential wheel track (0.148 m, i.e. equal to the body width b). Note that the
  two-particle model (3.22) is only dynamically equivalent when the track equals 2 R_N = 0.15308 m.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

TS = 0.05
"""Sample period of the NXT local loop [s] (L3437, L13210)."""

ENCODER_COUNTS_PER_REV = 360
"""NXT motor encoder resolution (L13068, L13201)."""


def _init_with_aliases(self, aliases, kwargs):
    """Shared __init__ for the frozen parameter dataclasses: accepts field names or symbol aliases."""
    for alias, name in aliases.items():
        if alias in kwargs:
            if name in kwargs:
                raise TypeError(f"give either {alias!r} or {name!r}, not both")
            kwargs[name] = kwargs.pop(alias)
    for f in self.__dataclass_fields__.values():
        object.__setattr__(self, f.name, float(kwargs.pop(f.name, f.default)))
    if kwargs:
        raise TypeError(f"unexpected parameters: {sorted(kwargs)}")


@dataclass(frozen=True, init=False)
class DifferentialParams:
    """Differential-drive NXT (rectangular body b x c, Table 3.1 / Table 3.2, L13502-13506).

    Fields (metres): ``body_width`` (symbol ``b``, default 0.148), ``body_length`` (``c``, 0.220),
    ``wheel_track`` (0.148, not in the thesis), ``wheel_radius`` (0.028, not in the thesis).
    The constructor also accepts ``b=`` and ``c=``.

    Two-particle rectangle (3.17)/(3.20), Table 3.1: ``gamma`` = 0.5, ``R_N`` = sqrt(beta) with
    beta = (b^2 + c^2)/12, ``lam`` = 1/R_N. For b = 148 mm, c = 220 mm: R_N = 76.542 mm and
    lam = 0.0131 /mm = 13.065 /m.

    Three-particle rectangle (3.26)/(3.29), Table 3.2 (R_N = b/2): ``gamma3`` = (1 + (c/b)^2)/6,
    ``delta3`` = 1 - 2 gamma3, ``lambda_a`` = 0.5, ``lambda_alpha`` = 1/(b gamma3),
    ``lambda_alpha_gamma`` = 1/b. (For the NXT body delta3 < 0; the a/alpha formulas are unaffected.)
    """

    body_width: float = 0.148
    body_length: float = 0.220
    wheel_track: float = 0.148
    wheel_radius: float = 0.028

    def __init__(self, **kwargs):
        _init_with_aliases(self, {"b": "body_width", "c": "body_length"}, kwargs)

    @property
    def b(self) -> float:
        return self.body_width

    @property
    def c(self) -> float:
        return self.body_length

    # two-particle system, Table 3.1 (solid rectangle)
    @property
    def gamma(self) -> float:
        return 0.5

    @property
    def beta(self) -> float:
        """I_G / M_G = (b^2 + c^2)/12 [m^2] (3.20)."""
        return (self.body_width ** 2 + self.body_length ** 2) / 12.0

    @property
    def R_N(self) -> float:
        return math.sqrt(self.beta)

    @property
    def lam(self) -> float:
        """lambda = M_G R_N / I_G = 1/sqrt(beta) [1/m] (3.17), Table 3.1."""
        return 1.0 / math.sqrt(self.beta)

    # three-particle system, Table 3.2 (solid rectangle, R_N = b/2)
    @property
    def gamma3(self) -> float:
        return (1.0 + (self.body_length / self.body_width) ** 2) / 6.0

    @property
    def delta3(self) -> float:
        return 1.0 - 2.0 * self.gamma3

    @property
    def lambda_a(self) -> float:
        """gamma/(1 - delta) = 0.5 (3.26), Table 3.2."""
        return self.gamma3 / (1.0 - self.delta3)

    @property
    def lambda_alpha(self) -> float:
        """6/(b(1 + (c/b)^2)) = 1/(b gamma3) [1/m], Table 3.2."""
        return 6.0 / (self.body_width * (1.0 + (self.body_length / self.body_width) ** 2))

    @property
    def lambda_alpha_gamma(self) -> float:
        """lambda_alpha * gamma3 = 1/b [1/m] (3.34)."""
        return self.lambda_alpha * self.gamma3

    @property
    def area(self) -> float:
        return self.body_width * self.body_length


@dataclass(frozen=True, init=False)
class AckermannParams:
    """Ackermann NXT (rectangular body, three-particle model (3.41)/(3.42), L13506-13508).

    Fields (metres / rad): ``b`` (body width 0.154; alias ``body_width``), ``c`` (body length
    0.167; alias ``body_length``), ``wheelbase`` (0.167: the thesis implies l = c via
    R_N = 0.5 l = 0.5 c, L3186), ``wheel_radius`` (0.028, not in the thesis), ``max_steer``
    (0.6 rad, not in the thesis).

    (3.42): gamma = (1 + (b/c)^2)/6, delta = 1 - (1 + (b/c)^2)/3, lambda_alpha = 6/(c(1 + (b/c)^2)),
    lambda_a = 0.5, lambda_alpha_gamma = 1/c.
    """

    b: float = 0.154
    c: float = 0.167
    wheelbase: float = 0.167
    wheel_radius: float = 0.028
    max_steer: float = 0.6

    def __init__(self, **kwargs):
        _init_with_aliases(self, {"body_width": "b", "body_length": "c"}, kwargs)

    @property
    def body_width(self) -> float:
        return self.b

    @property
    def body_length(self) -> float:
        return self.c

    @property
    def gamma(self) -> float:
        return (1.0 + (self.b / self.c) ** 2) / 6.0

    @property
    def delta(self) -> float:
        return 1.0 - (1.0 + (self.b / self.c) ** 2) / 3.0

    @property
    def lambda_a(self) -> float:
        """gamma/(1 - delta) = 0.5 (3.41)/(3.42)."""
        return self.gamma / (1.0 - self.delta)

    @property
    def lambda_alpha(self) -> float:
        return 6.0 / (self.c * (1.0 + (self.b / self.c) ** 2))

    @property
    def lambda_alpha_gamma(self) -> float:
        """lambda_alpha * gamma = 1/c [1/m] (3.42)."""
        return self.lambda_alpha * self.gamma

    @property
    def area(self) -> float:
        return self.b * self.c


@lru_cache(maxsize=64)
def _zoh_coefficients(K: float, tau: float, Ts: float):
    a1 = math.exp(-Ts / tau)
    return (K / tau, a1, K * (1.0 - a1))


@dataclass(frozen=True)
class MotorParams:
    """First-order NXT motor model G(s) = K/(tau s + 1), wheel speed [rad/s] per % PWM (3.54)/(A.1).

    K = 0.1276 (rad/s)/%, tau = 0.1235 s: the average of the two wheels' global models (Table A.2).
    """

    K: float = 0.1276
    tau: float = 0.1235

    def discrete(self, Ts: float = TS):
        """ZOH coefficients ``(b0, a1, bv)`` at period Ts (3.56)/(3.57).

        b0 = K/tau (acceleration numerator, 1.033 at 50 ms), a1 = exp(-Ts/tau) (pole, 0.6671),
        bv = K(1 - a1) (velocity numerator, 0.04248). Cached.
        """
        return _zoh_coefficients(self.K, self.tau, float(Ts))


DIFFERENTIAL_NXT = DifferentialParams()
ACKERMANN_NXT = AckermannParams()
NXT_MOTOR = MotorParams()

# ---------------------------------------------------------------------------------------------
# Appendix A identification data (L16183-16254). Motor A = right wheel, motor B = left wheel.
# Rows: (step %, K_A, tau_A [s], K_B, tau_B [s]).

MOTOR_TABLE_A1_LOCAL = (
    (20, 0.0809, 0.1561, 0.0918, 0.0534),
    (40, 0.1146, 0.1452, 0.1203, 0.1062),
    (70, 0.1275, 0.1342, 0.1308, 0.1003),
    (90, 0.1311, 0.1359, 0.1339, 0.1080),
    (-20, 0.0809, 0.0530, 0.0876, 0.0481),
    (-40, 0.1158, 0.1567, 0.1177, 0.1374),
    (-70, 0.1290, 0.1333, 0.1296, 0.1044),
    (-90, 0.1314, 0.1120, 0.1324, 0.1077),
)
"""Table A.1: local (single-step) models; printed means 0.1139, 0.1283, 0.1180, 0.0957."""

MOTOR_TABLE_A1_MEANS = (0.1139, 0.1283, 0.1180, 0.0957)

MOTOR_TABLE_A2_GLOBAL = (
    ("+20,+40,+70,+90", 0.1261, 0.1513, 0.1297, 0.1062),
    ("-20,-40,-70,-90", 0.1269, 0.1307, 0.1279, 0.1059),
)
"""Table A.2: global (whole step train, pem) models; printed means 0.1265, 0.1410, 0.1288, 0.1061."""

MOTOR_TABLE_A2_MEANS = (0.1265, 0.1410, 0.1288, 0.1061)


def table_means(rows):
    """Column means (K_A, tau_A, K_B, tau_B) of a Table A.1/A.2 row list."""
    n = len(rows)
    return tuple(sum(r[i] for r in rows) / n for i in range(1, 5))


def motor_from_tables(rows=MOTOR_TABLE_A2_GLOBAL) -> MotorParams:
    """Single model for both wheels: the mean over wheels A and B of the table means (3.54)/(A.1)."""
    kA, tA, kB, tB = table_means(rows)
    return MotorParams(K=0.5 * (kA + kB), tau=0.5 * (tA + tB))
