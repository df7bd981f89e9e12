"""robot.steer_offset: the simulated Ackermann robot's steering zero error (the robot reads phi_true - phi_0),
wired from the scenario to the sensor suite, refused where it has no meaning."""
import numpy as np
import pytest

from evloc_drake.scenarios.builder import build_simulation, run_scenario
from evloc_drake.scenarios.config import Scenario, apply_overrides, validate
from evloc_drake.validation import ConfigError

ACK = ["robot.kind=ackermann", "filter.name=KF2e4m", "profile=default", "global_sensor=none",
       "trigger.kind=none", "duration=20", "log_period=0.25"]


def test_refused_for_the_differential_robot():
    with pytest.raises(ConfigError, match="robot.steer_offset = 0.01 is not allowed for robot.kind = 'differential'"):
        validate(apply_overrides(Scenario(), ["robot.steer_offset=0.01"]))
    validate(apply_overrides(Scenario(), ACK + ["robot.steer_offset=0.01"]))        # the Ackermann robot takes it


def test_wired_to_the_suite_and_biases_the_heading():
    h = build_simulation(apply_overrides(Scenario(), ACK + ["robot.steer_offset=0.02"]))
    suite = h.diagram.GetSubsystemByName("sensors")
    assert suite._phi0 == pytest.approx(0.02)
    base = run_scenario(apply_overrides(Scenario(), ACK), label="0")
    off = run_scenario(apply_overrides(Scenario(), ACK + ["robot.steer_offset=0.02"]), label="0.02")
    d = (off.estimate[-1, 2] - off.truth[-1, 2]) - (base.estimate[-1, 2] - base.truth[-1, 2])
    # the robot believes it turns 0.02 rad of steering less to the left than it does: its encoder yaw rate misses
    # v phi_0 / l ~ 0.016 rad/s (3.39), of which the local KF keeps the encoder's share (~0.27), so over 20 s the
    # heading estimate falls behind by about 0.08 rad (less the start-up ramp)
    assert -0.12 < d < -0.03, d


def test_a_recording_made_before_the_field_still_replays():
    # a manifest written before robot.steer_offset existed lacks the key: no difference while the given value is
    # the default (the field was not used), a difference once it is not
    from evloc_drake.bridge.manifest import _diff, _plain
    sc = Scenario()
    recorded = _plain(sc)
    del recorded["robot"]["steer_offset"]
    assert _diff(recorded, _plain(sc), default=_plain(Scenario())) == []
    other = apply_overrides(Scenario(), ["robot.kind=ackermann", "filter.name=KF2e4m", "robot.steer_offset=0.01"])
    keys = [k for k, _, _ in _diff(recorded, _plain(other), default=_plain(Scenario()))]
    assert "robot.steer_offset" in keys and "robot.kind" in keys
