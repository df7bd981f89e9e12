"""Pure-numpy robot and sensor models (thesis Ch. 3 and App. A). No Drake import.

Submodules: ``params``, ``differential``, ``ackermann``, ``motor``, ``noise``.
Only the parameter objects and the noise stream are re-exported here.
"""
from .noise import NoiseStream
from .params import (ACKERMANN_NXT, DIFFERENTIAL_NXT, ENCODER_COUNTS_PER_REV, NXT_MOTOR, TS,
                     AckermannParams, DifferentialParams, MotorParams)

__all__ = ["NoiseStream", "ACKERMANN_NXT", "DIFFERENTIAL_NXT", "ENCODER_COUNTS_PER_REV",
           "NXT_MOTOR", "TS", "AckermannParams", "DifferentialParams", "MotorParams"]
