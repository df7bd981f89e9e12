"""The scenario's trigger as a union of per-kind dataclasses selected by trigger.kind."""
import pytest

from evloc_drake.scenarios.config import ConfigError, Scenario, apply_overrides, parse_experiment
from evloc_drake.scenarios.builder import make_estimator
from evloc_drake.systems.triggers import EllipseEvent, NoEvent, PeriodicEvent, TraceEvent, make_trigger


def test_yaml_forms_untagged_kind_and_tagged():
    assert parse_experiment("scenario: {trigger: {kind: ellipse, ra_lim: 1.2}}").scenario.trigger == EllipseEvent(ra_lim=1.2)
    t = parse_experiment("scenario: {trigger: {kind: periodic, period: 2.0, abrupt_motion: false}}").scenario.trigger
    assert t == PeriodicEvent(period=2.0, abrupt_motion=False)
    assert parse_experiment("scenario: {trigger: !TraceEvent {trace_lim: 0.2}}").scenario.trigger == TraceEvent(trace_lim=0.2)
    assert parse_experiment("scenario: {duration: 5}").scenario.trigger == EllipseEvent()
    # the shipped diagrams' form, gates included
    t = parse_experiment("scenario: {trigger: {kind: ellipse, ra_lim: 400.0, n_sat_min: 6}}").scenario.trigger
    assert (t.ra_lim, t.n_sat_min) == (400.0, 6)


@pytest.mark.parametrize("text, words", [
    ("scenario: {trigger: {kind: periodic, ra_lim: 2.0}}", ["scenario.trigger.ra_lim", "period"]),
    ("scenario: {trigger: {kind: bogus}}", ["trigger.kind", "bogus", "ellipse, trace, periodic, none"]),
    ("scenario: {trigger: {kind: periodic, period: -1}}", ["trigger.period", "out of range"]),
    ("scenario: {trigger: !PeriodicEvent {kind: ellipse}}", ["PeriodicEvent", "EllipseEvent"]),
    ("scenario: {trigger: !Foo {}}", ["!Foo", "!EllipseEvent"]),
    ("scenario: {trigger: 3}", ["scenario.trigger", "mapping"]),
])
def test_yaml_errors_name_the_field(text, words):
    with pytest.raises(ConfigError) as e:
        parse_experiment(text)
    for w in words:
        assert w in str(e.value)


def test_overrides_select_the_dataclass_and_carry_the_gates():
    sc = apply_overrides(Scenario(), ["trigger.abrupt_holdoff=3", "trigger.period=1.5", "trigger.kind=periodic"])
    assert sc.trigger == PeriodicEvent(period=1.5, abrupt_holdoff=3.0)     # kind applied first, gates kept
    assert Scenario().trigger == EllipseEvent()                             # the base is untouched
    # a parameter of another kind is accepted (and unused) on a trigger that never fires: the README's
    # `evloc run FILE --set trigger.ra_lim=...` over files whose baselines set trigger.kind=none
    sc = apply_overrides(Scenario(), ["trigger.kind=none", "trigger.ra_lim=1.0"])
    assert sc.trigger == NoEvent()
    with pytest.raises(ConfigError, match="trigger.period is not a field of trigger.kind=ellipse; it belongs to "
                                          "trigger.kind=periodic"):
        apply_overrides(Scenario(), ["trigger.period=1"])
    with pytest.raises(ConfigError, match="expected float"):
        apply_overrides(Scenario(), ["trigger.kind=none", "trigger.ra_lim=abc"])


def test_make_trigger_builds_the_registered_system_and_converts_a_reassigned_kind():
    assert type(make_trigger(EllipseEvent(ra_lim=2.0), robot_area=0.03, Ts=0.05)).__name__ == "EllipseAreaTrigger"
    assert make_trigger(EllipseEvent(ra_lim=2.0), robot_area=0.03, Ts=0.05).ra_lim == 2.0
    sc = Scenario(global_sensor="none")
    sc.trigger.kind = "none"              # attribute assignment (the HIL tests do this)
    est, filt = make_estimator(sc)
    names = {est.GetSystems()[i].get_name() for i in range(len(est.GetSystems()))}
    assert "none_event" in names and "ellipse_event" not in names and filt.correction == "none"
