"""Scenario profiles: ``profile: thesis | default`` fills every field left at ``auto``.

``thesis`` reproduces the thesis's choices (Tables 8.1/8.2, §8.1.5): time-based process noise, the
delay compensation (8.2) with the simplified correction on the differential robot (Ch. 9) and (8.1)
with a Kalman correction on the Ackermann robot (Ch. 10), the abrupt-motion guard, no innovation gate,
and a simulated robot whose calibration errors are the fixed values of the file (``robot.calibration:
fixed``).

``default`` is this library's honest filter (issue #9): process noise from the odometry error model
(it grows with distance and turning), the out-of-sequence Kalman update at the capture instant
(``history``), a Kalman correction, the chi-square innovation gate with kidnap recovery, the GPS bias
as a consider state of the fix (``filter.fix_bias: consider``), a camera fix's heading variance of the
simulated camera's (0.01 rad)^2 instead of the tables' 1e-5 (``qr_tables.DEFAULT_PROFILE_R_THETA``), and no
abrupt-motion guard (the guard protected (8.1)'s straight-line assumption during the delay, which the
history replay does not make).

A profile chooses the filter, not the world: under both profiles the simulated robot's calibration
errors are the file's fixed values. ``robot.calibration: drawn`` instead draws them (wheel radius, track
or wheelbase, gyro bias) from the priors the filter's odometry error model assumes, seeded from the
scenario (:func:`draw_calibration`). A filter that carries them as consider parameters is consistent
over such robots, not against one fixed error, so the consistency benchmark draws them.

A field set explicitly in the file or with ``--set`` wins over the profile.
"""
from __future__ import annotations

import copy
from functools import lru_cache

import numpy as np

PROFILES = ("default", "thesis")
AUTO = "auto"


@lru_cache(maxsize=None)
def motion_noise_supported(name: str) -> bool:
    """The odometry error model needs the pose at (0, 1, 2) and the velocities [v, w] at (3, 4): the
    differential and the no-slip Ackermann models (read from the variant's kernel)."""
    from evloc_drake.estimation.variants import make_filter
    k = make_filter(name)
    return tuple(k.pose_index) == (0, 1, 2) and getattr(getattr(k, "model", None), "name", None) in (
        "differential", "ackermann_noslip")


@lru_cache(maxsize=None)
def adaptive_noise_supported(name: str) -> bool:
    """The Sage-Husa adaptation needs a linear local model with x_v = [v, w] (KF2s4m, KF2e4m)."""
    from evloc_drake.estimation.variants import make_filter
    k = make_filter(name)
    m = getattr(k, "model", None)
    return bool(getattr(m, "linear_local", False)) and getattr(m, "nv", 0) == 2 and hasattr(k, "B_v") \
        and not getattr(k, "uses_encoders_only", False)


def _thesis(scenario):
    diff = scenario.robot.kind == "differential"
    return {"correction": "simplified" if diff else "kalman", "delay_compensation": "thesis",
            "process_noise": "time", "gate": "none", "abrupt_motion": True, "calibration": "fixed",
            "fix_bias": "none"}


def _default(scenario):
    motion = motion_noise_supported(scenario.filter.name)
    return {"correction": "kalman", "delay_compensation": "history", "process_noise": "motion" if motion else "time",
            "gate": "chi2", "abrupt_motion": False, "calibration": "fixed", "fix_bias": "consider"}


#: stream tag of the calibration draw (independent of every sensor's noise stream of the same seed)
CALIBRATION_STREAM = 0xCA11B


def draw_calibration(seed: int, sigma_radius: float, sigma_track: float, sigma_gyro_bias: float):
    """``(eps_r, eps_b, b_g)`` ~ N(0, diag(sigma^2)) from ``seed``: the simulated robot's relative wheel
    radius and track (wheelbase) errors and its gyro's residual bias."""
    n = np.random.default_rng([int(seed), CALIBRATION_STREAM]).standard_normal(3)
    return float(sigma_radius * n[0]), float(sigma_track * n[1]), float(sigma_gyro_bias * n[2])


def profile_values(scenario) -> dict:
    """The values the scenario's profile gives to the ``auto`` fields."""
    if scenario.profile not in PROFILES:
        raise ValueError(f"profile = {scenario.profile!r} is not allowed; allowed: {', '.join(PROFILES)}")
    return _thesis(scenario) if scenario.profile == "thesis" else _default(scenario)


def resolve_profile(scenario):
    """A copy of ``scenario`` with every ``auto`` field (filter.correction, filter.delay_compensation,
    filter.process_noise, filter.gate, trigger.abrupt_motion = None, robot.calibration) set from its
    profile; ``robot.calibration: drawn`` replaces the robot's calibration errors by their draws (and
    becomes ``fixed``, so resolving again keeps them)."""
    s = copy.deepcopy(scenario)
    vals = profile_values(s)
    f = s.filter
    for name in ("correction", "delay_compensation", "process_noise", "gate", "fix_bias"):
        if getattr(f, name) == AUTO:
            setattr(f, name, vals[name])
    if s.trigger.abrupt_motion is None:
        s.trigger.abrupt_motion = vals["abrupt_motion"]
    r = s.robot
    if r.calibration == AUTO:
        r.calibration = vals["calibration"]
    if r.calibration == "drawn":          # once: the resolved scenario holds the drawn errors, "fixed"
        r.wheel_radius_error, r.track_error, s.sensors.gyro_bias = draw_calibration(
            s.seed, r.wheel_radius_error, r.track_error, s.sensors.gyro_bias)
        r.calibration = "fixed"
    return s
