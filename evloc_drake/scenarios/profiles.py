"""Scenario profiles: ``profile: thesis | default`` fills every field left at ``auto``.

``thesis`` reproduces the thesis's choices (Tables 8.1/8.2, §8.1.5): time-based process noise, the
delay compensation (8.2) with the simplified correction on the differential robot (Ch. 9) and (8.1)
with a Kalman correction on the Ackermann robot (Ch. 10), the abrupt-motion guard, no innovation gate.

``default`` is this library's honest filter (issue #9): process noise from the odometry error model
(it grows with distance and turning), the out-of-sequence Kalman update at the capture instant
(``history``), a Kalman correction, the chi-square innovation gate with kidnap recovery, and no
abrupt-motion guard (the guard protected (8.1)'s straight-line assumption during the delay, which the
history replay does not make).

A field set explicitly in the file or with ``--set`` wins over the profile.
"""
from __future__ import annotations

import copy

PROFILES = ("default", "thesis")
AUTO = "auto"


def _thesis(scenario):
    diff = scenario.robot.kind == "differential"
    return {"correction": "simplified" if diff else "kalman", "delay_compensation": "thesis",
            "process_noise": "time", "gate": "none", "abrupt_motion": True}


def _default(scenario):
    return {"correction": "kalman", "delay_compensation": "history", "process_noise": "motion",
            "gate": "chi2", "abrupt_motion": False}


def profile_values(scenario) -> dict:
    """The values the scenario's profile gives to the ``auto`` fields."""
    if scenario.profile not in PROFILES:
        raise ValueError(f"profile = {scenario.profile!r} is not allowed; allowed: {', '.join(PROFILES)}")
    return _thesis(scenario) if scenario.profile == "thesis" else _default(scenario)


def resolve_profile(scenario):
    """A copy of ``scenario`` with every ``auto`` field (filter.correction, filter.delay_compensation,
    filter.process_noise, filter.gate, trigger.abrupt_motion = None) set from its profile."""
    s = copy.deepcopy(scenario)
    vals = profile_values(s)
    f = s.filter
    for name in ("correction", "delay_compensation", "process_noise", "gate"):
        if getattr(f, name) == AUTO:
            setattr(f, name, vals[name])
    if s.trigger.abrupt_motion is None:
        s.trigger.abrupt_motion = vals["abrupt_motion"]
    return s
