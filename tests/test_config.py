import pytest

from evloc_drake.scenarios.config import (ConfigError, Scenario, apply_overrides, parse_experiment,
                                          validate)


def test_defaults_validate():
    validate(Scenario())


def test_override_types_and_values():
    sc = apply_overrides(Scenario(), ["trigger.ra_lim=1.2", "filter.name=EKF5s4m", "duration=60"])
    assert sc.trigger.ra_lim == 1.2 and sc.filter.name == "EKF5s4m" and sc.duration == 60.0
    assert Scenario().trigger.ra_lim == 0.5  # the base is not modified


@pytest.mark.parametrize("assignment, words", [
    ("trigger.ra_lim=-1", ["trigger.ra_lim", "-1", "allowed"]),
    ("link.loss=1.5", ["link.loss", "1.5", "[0.0, 1.0]"]),
    ("filter.name=KF9", ["filter.name", "KF9", "KF2s4m"]),
    ("trigger.ra_lim=abc", ["trigger.ra_lim", "abc", "float"]),
    ("nosuch.field=1", ["nosuch.field"]),
    ("duration", ["key=value"]),
])
def test_bad_override_names_field_value_and_range(assignment, words):
    with pytest.raises(ConfigError) as e:
        apply_overrides(Scenario(), [assignment])
    for w in words:
        assert w in str(e.value)


def test_bad_yaml_value_names_field():
    with pytest.raises(ConfigError) as e:
        parse_experiment("scenario:\n  link:\n    latency: fast\n")
    assert "scenario.link.latency" in str(e.value) and "fast" in str(e.value)
    with pytest.raises(ConfigError) as e:
        parse_experiment("scenario:\n  trigger:\n    ra_lim: -3\n")
    assert "trigger.ra_lim" in str(e.value) and "-3" in str(e.value)
    with pytest.raises(ConfigError) as e:
        parse_experiment("scenario:\n  trigger:\n    ra_limit: 3\n")
    assert "ra_limit" in str(e.value) and "ra_lim" in str(e.value)


def test_robot_filter_mismatch_refused():
    with pytest.raises(ConfigError) as e:
        apply_overrides(Scenario(), ["robot.kind=ackermann"])
    assert "KF2s4m" in str(e.value)


def test_unknown_override_suggests_the_closest_field_and_lists_the_allowed_ones():
    with pytest.raises(ConfigError) as e:
        apply_overrides(Scenario(), ["durration=120"])
    msg = str(e.value)
    assert "durration is not a known field" in msg and "did you mean 'duration'" in msg and "trigger" in msg
    with pytest.raises(ConfigError, match="did you mean 'ra_lim'"):
        apply_overrides(Scenario(), ["trigger.ralim=2"])


@pytest.mark.parametrize("text", ["nan", "inf", "-inf", ".nan", ".inf"])
def test_non_finite_override_is_refused_as_such(text):
    with pytest.raises(ConfigError, match="expected a finite number"):
        apply_overrides(Scenario(), [f"trigger.ra_lim={text}"])


def test_cli_counts_are_checked():
    from evloc_drake import cli
    p = cli.build_parser()
    for argv in (["sweep", "f.yaml", "--seeds", "0"], ["sweep", "f.yaml", "--seeds", "-2"],
                 ["run", "--jobs", "-3"], ["sweep", "f.yaml", "--seeds", "two"]):
        with pytest.raises(SystemExit) as e:
            p.parse_args(argv)
        assert e.value.code == 2
    assert p.parse_args(["sweep", "f.yaml"]).seeds is None         # the file's sweep: seeds
    assert p.parse_args(["run", "--jobs", "0"]).jobs == 0             # 0 = one per core
