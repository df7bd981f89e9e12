"""NXT motor (wheel) model, thesis Sec. 3.3 and Appendix A, numpy only.

Continuous model (3.54)/(A.1): G(s) = w_wheel / V_c = K/(tau s + 1), V_c = PWM in % and
w_wheel in rad/s (K = 0.1276, tau = 0.1235 s). Both functions are step-invariant (ZOH)
discretisations with the PWM held over each period Ts; with (b0, a1, bv) = motor.discrete(Ts):

- velocity (derived, not printed):  w_k = a1 w_{k-1} + bv V_{k-1}          (bv = K(1 - a1))
- acceleration (3.56)/(3.57):        a_k = b0 (V_k - V_{k-1}) + a1 a_{k-1}   (b0 = K/tau)

Relation between the two (exact for the ZOH pair, checked in tests):
* a_k is the continuous wheel acceleration just *after* sample k, when V_k is applied:
  a_k = (K V_k - w_k)/tau (the ODE tau w' + w = K V evaluated at t = k Ts+).
* It is *not* the finite difference of the velocity model. Over [(k-1)Ts, kTs) the acceleration
  decays as a_{k-1} exp(-t/tau), so (w_k - w_{k-1})/Ts = a_{k-1} tau (1 - a1)/Ts, i.e. the
  finite difference lags (3.57) by one step and is scaled by tau(1 - a1)/Ts (0.822 at 50 ms).

Units: (3.57) gives wheel *angular* acceleration [rad/s^2]. The particle models (3.22)/(3.34)
need linear wheel acceleration; multiply by the wheel radius (the thesis never does, and never
gives r). Both functions broadcast over wheels: pass arrays [left, right].
"""
from __future__ import annotations

import numpy as np

from .params import MotorParams, NXT_MOTOR


def _arr(a):
    return a if isinstance(a, (float, int, np.ndarray)) else np.asarray(a, dtype=float)


def motor_velocity_step(w_prev, pwm_prev, Ts, motor: MotorParams = NXT_MOTOR):
    """ZOH of (3.54): w_k = a1 w_{k-1} + K(1 - a1) V_{k-1} [rad/s], V in % PWM."""
    _, a1, bv = motor.discrete(Ts)
    return a1 * _arr(w_prev) + bv * _arr(pwm_prev)


def motor_accel_step(a_prev, pwm, pwm_prev, Ts, motor: MotorParams = NXT_MOTOR):
    """(3.57): a_k = (K/tau)(V_k - V_{k-1}) + exp(-Ts/tau) a_{k-1} [rad/s^2].

    At Ts = 50 ms: a_k = 1.033 V_k - 1.033 V_{k-1} + 0.6671 a_{k-1} (ZOH of (3.55), see (3.56)).
    """
    b0, a1, _ = motor.discrete(Ts)
    return b0 * (_arr(pwm) - _arr(pwm_prev)) + a1 * _arr(a_prev)


def motor_accel_from_velocity(w, pwm, motor: MotorParams = NXT_MOTOR):
    """a = (K V - w)/tau: the continuous acceleration right after V is applied (equals (3.57)'s a_k
    when w = w_k from motor_velocity_step and V = V_k)."""
    return (motor.K * _arr(pwm) - _arr(w)) / motor.tau
