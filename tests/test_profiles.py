"""Scenario profiles (scenarios/profiles.py): the simulated robot's calibration, fixed or drawn."""
import numpy as np
import pytest

from evloc_drake.scenarios.config import ConfigError, Scenario, apply_overrides
from evloc_drake.scenarios.profiles import draw_calibration, resolve_profile


def _cal(s):
    return s.robot.wheel_radius_error, s.robot.track_error, s.sensors.gyro_bias


DRAWN = "robot.calibration=drawn"


def test_drawn_calibration_comes_from_the_priors():
    draws = np.array([_cal(resolve_profile(apply_overrides(Scenario(), [f"seed={k}", DRAWN])))
                      for k in range(1, 401)])
    # the file's values (1 %, 2 %, 0.001 rad/s) are the 1-sigma of the draws
    np.testing.assert_allclose(draws.std(axis=0), [0.01, 0.02, 0.001], rtol=0.1)
    assert np.all(np.abs(draws.mean(axis=0)) < 0.2 * np.array([0.01, 0.02, 0.001]))
    # independent of each other
    c = np.corrcoef(draws.T)
    assert np.all(np.abs(c[np.triu_indices(3, 1)]) < 0.15)
    # seeded: the same seed draws the same robot; another seed another one
    a = resolve_profile(apply_overrides(Scenario(), ["seed=7", DRAWN]))
    b = resolve_profile(apply_overrides(Scenario(), ["seed=7", DRAWN]))
    assert _cal(a) == _cal(b) == draw_calibration(7, 0.01, 0.02, 0.001)
    assert _cal(a) != _cal(resolve_profile(apply_overrides(Scenario(), ["seed=8", DRAWN])))


def test_both_profiles_simulate_the_files_robot():
    # a profile chooses the filter, not the world
    for prof in ("default", "thesis"):
        s = resolve_profile(apply_overrides(Scenario(), [f"profile={prof}", "seed=5"]))
        assert _cal(s) == (0.01, 0.02, 0.001) and s.robot.calibration == "fixed"


def test_resolving_twice_keeps_the_draw_and_thesis_keeps_the_file():
    s = resolve_profile(apply_overrides(Scenario(), ["seed=3", DRAWN]))
    assert s.robot.calibration == "fixed"
    assert _cal(resolve_profile(s)) == _cal(s)
    t = resolve_profile(apply_overrides(Scenario(), ["profile=thesis", "seed=3"]))
    assert _cal(t) == (0.01, 0.02, 0.001) and t.robot.calibration == "fixed"
    f = resolve_profile(apply_overrides(Scenario(), ["robot.calibration=fixed", "robot.track_error=0.03"]))
    assert _cal(f) == (0.01, 0.03, 0.001)
    d = resolve_profile(apply_overrides(Scenario(), ["profile=thesis", "robot.calibration=drawn", "seed=3"]))
    assert _cal(d) == _cal(s)


def test_bad_calibration_value_is_refused():
    with pytest.raises(ConfigError, match="robot.calibration"):
        apply_overrides(Scenario(), ["robot.calibration=random"])


def test_default_profile_takes_the_cameras_heading_variance():
    """The camera fix's R_theta: the simulated camera's (0.01 rad)^2 under the default profile, Table 8.1's
    1e-5 under the thesis's; the position's R stays the table's; filter.R_p wins over both."""
    from evloc_drake.models.sensors import CameraConfig
    from evloc_drake.scenarios.builder import make_kernel
    R = {p: np.diag(make_kernel(apply_overrides(Scenario(), [f"profile={p}"]))[1]["R_p"]) for p in ("default", "thesis")}
    np.testing.assert_allclose(R["default"], [1.5e-4, 1.5e-4, CameraConfig().sigma_theta ** 2], rtol=1e-12)
    np.testing.assert_allclose(R["thesis"], [1.5e-4, 1.5e-4, 1e-5], rtol=1e-12)
    ack = apply_overrides(Scenario(), ["robot.kind=ackermann", "filter.name=KF2e4m"])
    assert make_kernel(ack)[1]["R_p"][2, 2] == pytest.approx(1e-4)
    own = apply_overrides(Scenario(), ["filter.R_p=[1e-4,1e-4,2e-5]"])
    np.testing.assert_allclose(np.diag(make_kernel(own)[1]["R_p"]), [1e-4, 1e-4, 2e-5])
