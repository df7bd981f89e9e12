"""Typed scenario configuration, loaded from YAML with Drake's ``yaml_load_typed``.

A diagram file is an :class:`Experiment`: a base :class:`Scenario` plus named variants, each a list
of ``key=value`` overrides in the same syntax as ``evloc run --set``. Every value is checked at load
time; a bad value raises :class:`ConfigError` naming the field, the value and what is allowed.
"""

import copy
import dataclasses
import difflib
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional

import yaml
from pydrake.common.yaml import yaml_load_typed

from evloc_drake.estimation.variants import ROBOT_KINDS, get_variant, variant_names
from evloc_drake.systems.filters import CORRECTIONS, DELAY_COMPENSATIONS
from evloc_drake.systems.triggers import (TRIGGERS, EllipseEvent, RequestGates, TriggerUnion, get_trigger,
                                          trigger_config)
from evloc_drake.scenarios.profiles import PROFILES, adaptive_noise_supported, motion_noise_supported
from evloc_drake.validation import ConfigError, check_fields, non_finite as _non_finite


@dataclass
class RobotConfig:
    kind: str = "differential"          # differential | ackermann
    wheel_radius_error: float = 0.01    # relative calibration error of the radius the robot assumes
    track_error: float = 0.02           # relative error of the wheel track (or wheelbase) it assumes
    x0: List[float] = field(default_factory=lambda: [0.25, 0.25, 0.0])


@dataclass
class SensorsConfig:
    """Sensor noise and rates (the thesis gives no noise figures; defaults documented in models/sensors.py)."""
    encoder_counts_per_rev: int = 360
    gyro_noise: float = 0.02            # rad/s, 1 sigma
    gyro_bias: float = 0.001            # rad/s residual bias after the static calibration (0.06 deg/s)
    gyro_bias_walk: float = 0.0         # rad/s/sqrt(s)
    compass_noise: float = 0.0087       # rad, 1 sigma on the heading reading (0.5 deg)
    compass_distortion: float = 0.052   # rad, first-harmonic amplitude of the heading distortion (3 deg)
    accel_noise: float = 0.05           # m/s^2, 1 sigma
    accel_bias: float = 0.003           # m/s^2 residual bias after the static calibration (same on every axis)
    camera_noise_xy: float = 0.005      # m, 1 sigma
    camera_noise_theta: float = 0.01    # rad
    camera_fps: float = 30.0
    camera_T_cam: float = 0.05          # s, processing time
    camera_T_cam_jitter: float = 0.01   # s
    gps_rate: float = 4.0               # Hz
    gps_noise: float = 0.5              # m, 1 sigma at the reference satellite count
    gps_nsat_mean: float = 9.0
    gps_outage_rate: float = 1.0 / 180.0   # outages per second
    gps_bias: float = 0.5               # m, slowly varying bias amplitude


@dataclass
class FilterConfig:
    name: str = "KF2s4m"
    # "auto": from the scenario's profile (scenarios/profiles.py)
    correction: str = "auto"            # auto | kalman | simplified (eq. 8.2 with P reset) | none
    delay_compensation: str = "auto"    # auto | thesis (eq. 8.1) | timestamped | none | history
    process_noise: str = "auto"         # auto | time (Tables 8.1/8.2) | motion (odometry error model)
    gate: str = "auto"                  # auto | chi2 (innovation gate + kidnap recovery) | none
    gate_prob: float = 0.997            # chi-square gate probability on the (x, y) innovation
    gate_recover_after: int = 3         # gated fixes in a row that agree -> re-initialise (0: never)
    adaptive_noise: bool = False        # Sage-Husa adaptation of the local R_v
    history_horizon: float = 2.0        # s of filter history kept for delay_compensation = history
    q_scale: float = 1.0
    r_scale: float = 1.0
    Q: List[float] = field(default_factory=list)      # optional diagonal override
    R_v: List[float] = field(default_factory=list)    # optional diagonal override
    R_p: List[float] = field(default_factory=list)    # optional diagonal override


@dataclass
class LinkConfig:
    kind: str = "bluetooth"             # bluetooth | usb
    latency: float = 0.025              # s, one way
    jitter: float = 0.01                # s, 1 sigma of the extra one-way delay (half-normal)
    loss: float = 0.0                   # probability a request or reply is lost
    bitrate: float = 115200.0           # bit/s; payload time = bytes * 8 / bitrate
    timeout: float = 1.0                # s, give up on a lost request


@dataclass
class NavigationConfig:
    path: str = "square"
    size: float = 2.0                   # m, side of the square (or diameter)
    origin: List[float] = field(default_factory=lambda: [0.25, 0.25])
    speed: float = 0.14                 # m/s reference
    lookahead: float = 0.15             # m


@dataclass
class Scenario:
    name: str = "differential_square"
    duration: float = 1800.0            # s
    Ts: float = 0.05                    # s
    seed: int = 1
    global_sensor: str = "camera"       # camera | gps | none (scenarios.world.GLOBAL_SENSORS)
    profile: str = "default"            # default (issue #9's honest filter) | thesis (scenarios/profiles.py)
    log_period: float = 0.05            # s
    robot: RobotConfig = field(default_factory=RobotConfig)
    sensors: SensorsConfig = field(default_factory=SensorsConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    # one of systems.triggers.TRIGGERS' configs, selected by trigger.kind (ellipse | trace | periodic | none)
    trigger: TriggerUnion = field(default_factory=EllipseEvent)
    link: LinkConfig = field(default_factory=LinkConfig)
    navigation: NavigationConfig = field(default_factory=NavigationConfig)


@dataclass
class Variant:
    label: str = "run"
    set: List[str] = field(default_factory=list)


@dataclass
class SweepConfig:
    param: str = ""
    values: List[float] = field(default_factory=list)
    seeds: int = 1


@dataclass
class Experiment:
    title: str = ""
    description: str = ""
    reference: str = ""                 # label of the row that improvement % is measured against
    scenario: Scenario = field(default_factory=Scenario)
    variants: List[Variant] = field(default_factory=list)
    sweep: SweepConfig = field(default_factory=SweepConfig)


def __getattr__(name):
    # FILTER_NAMES and TRIGGER_KINDS are read from the registries, so they include later registrations
    if name == "FILTER_NAMES":
        return tuple(variant_names())
    if name == "TRIGGER_KINDS":
        return tuple(TRIGGERS)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# field path -> allowed values (filter.name, trigger.kind, global_sensor: the registries, checked in validate)
_CHOICES = {
    "robot.kind": ROBOT_KINDS,
    "filter.correction": ("auto",) + CORRECTIONS,
    "filter.delay_compensation": ("auto",) + DELAY_COMPENSATIONS,
    "filter.process_noise": ("auto", "time", "motion"),
    "filter.gate": ("auto", "chi2", "none"),
    "profile": PROFILES,
    "link.kind": ("bluetooth", "usb"),
    "navigation.path": ("square", "double_square", "rectangle", "circle", "lemniscate", "polar_rose",
                        "rectangular_spiral", "double_diagonal_square"),
}
_RANGES = {
    "duration": (0.0, 7 * 86400.0, False), "Ts": (1e-4, 1.0, False), "log_period": (1e-4, 60.0, False),
    "seed": (0, 2**31 - 1, True),
    "robot.wheel_radius_error": (-0.5, 0.5, True), "robot.track_error": (-0.5, 0.5, True),
    "filter.q_scale": (0.0, 1e6, False), "filter.r_scale": (0.0, 1e6, False),
    "filter.gate_prob": (0.5, 1.0 - 1e-12, False), "filter.gate_recover_after": (0, 1000, True),
    "filter.history_horizon": (0.05, 60.0, False),
    "trigger.abrupt_threshold": (0.0, 1e6, False),
    "trigger.abrupt_holdoff": (0.0, 60.0, True), "trigger.n_sat_min": (0, 64, True),
    "link.latency": (0.0, 10.0, True), "link.jitter": (0.0, 10.0, True), "link.loss": (0.0, 1.0, True),
    "link.bitrate": (1.0, 1e10, False), "link.timeout": (1e-3, 60.0, False),
    "navigation.size": (0.05, 1e4, False), "navigation.speed": (0.0, 2.0, False),
    "navigation.lookahead": (0.0, 10.0, False),
    "sensors.encoder_counts_per_rev": (1, 1e6, True), "sensors.camera_fps": (0.1, 1000.0, False),
    "sensors.gps_rate": (0.01, 100.0, False), "sensors.gps_nsat_mean": (0.0, 40.0, True),
}


def _type_error(path, value, tp):
    return ConfigError(f"{path} = {value!r} is not allowed: expected {getattr(tp, '__name__', str(tp))}")


def _check_types(schema, raw, prefix=""):
    """Walk raw YAML against a dataclass schema and name the first field whose value has the wrong type."""
    if raw is None:
        return
    if not isinstance(raw, dict):
        raise ConfigError(f"{prefix or 'document'} = {raw!r} is not allowed: expected a mapping")
    hints = typing.get_type_hints(schema)
    names = {f.name for f in dataclasses.fields(schema)}
    for key, value in raw.items():
        path = f"{prefix}{key}"
        if key not in names:
            raise ConfigError(f"{path} is not a known field; allowed: {', '.join(sorted(names))}")
        tp = hints[key]
        origin = typing.get_origin(tp)
        if dataclasses.is_dataclass(tp):
            _check_types(tp, value, path + ".")
        elif origin in (list, List):
            (item,) = typing.get_args(tp)
            if not isinstance(value, list):
                raise _type_error(path, value, tp)
            for i, v in enumerate(value):
                if dataclasses.is_dataclass(item):
                    _check_types(item, v, f"{path}[{i}].")
                elif not _scalar_ok(v, item):
                    raise _type_error(f"{path}[{i}]", v, item)
        elif origin is typing.Union:
            args = [a for a in typing.get_args(tp) if a is not type(None)]
            if value is not None and not any(_scalar_ok(value, a) for a in args):
                raise _type_error(path, value, args[0])
        elif not _scalar_ok(value, tp):
            raise _type_error(path, value, tp)


def _scalar_ok(v, tp):
    if tp is float:
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    if tp is int:
        return isinstance(v, int) and not isinstance(v, bool)
    if tp is bool:
        return isinstance(v, bool)
    if tp is str:
        return isinstance(v, str)
    return True


def validate(scenario: Scenario) -> Scenario:
    """Check every value against its allowed set or range; raise ConfigError naming the field."""
    from evloc_drake.scenarios.world import global_sensor_names   # world builds on this module's Scenario
    check_fields(scenario, {**_CHOICES, "filter.name": variant_names(), "trigger.kind": tuple(TRIGGERS),
                            "global_sensor": global_sensor_names()}, _RANGES)
    trigger = get_trigger(scenario.trigger.kind)
    if type(scenario.trigger) is not trigger.config:
        raise ConfigError(f"trigger = {type(scenario.trigger).__name__} is not allowed for trigger.kind = "
                          f"{scenario.trigger.kind!r}: expected {trigger.config.__name__}")
    check_fields(scenario.trigger, {}, trigger.ranges, prefix="trigger.")
    if len(scenario.robot.x0) != 3:
        raise ConfigError(f"robot.x0 = {scenario.robot.x0!r} is not allowed: expected 3 numbers [x, y, theta]")
    for name in ("Q", "R_v", "R_p"):
        vals = getattr(scenario.filter, name)
        if any((not (v >= 0.0)) for v in vals):
            raise ConfigError(f"filter.{name} = {vals!r} is not allowed: variances must be >= 0")
    if scenario.duration < scenario.Ts:
        raise ConfigError(f"duration = {scenario.duration!r} is out of range; must be >= Ts = {scenario.Ts}")
    kind = scenario.robot.kind
    if kind not in get_variant(scenario.filter.name).robots:
        raise ConfigError(f"filter.name = {scenario.filter.name!r} is not allowed for robot.kind = {kind!r}")
    if scenario.filter.process_noise == "motion" and not motion_noise_supported(scenario.filter.name):
        ok = [n for n in variant_names() if motion_noise_supported(n)]
        raise ConfigError(f"filter.process_noise = 'motion' is not allowed for filter.name = {scenario.filter.name!r}; "
                          f"allowed filters: {', '.join(ok)}")
    if scenario.filter.adaptive_noise and not adaptive_noise_supported(scenario.filter.name):
        ok = [n for n in variant_names() if adaptive_noise_supported(n)]
        raise ConfigError(f"filter.adaptive_noise = true is not allowed for filter.name = {scenario.filter.name!r}; "
                          f"allowed filters: {', '.join(ok)}")
    return scenario


def _parse_value(text):
    return yaml.safe_load(text)


def apply_overrides(scenario: Scenario, assignments) -> Scenario:
    """Apply ``key=value`` overrides (``filter.name=KF2s4m``, ``trigger.ra_lim=1.2``) and validate.

    Values are parsed as YAML scalars; types are checked against the schema.
    """
    return validate(assign_overrides(scenario, assignments, "trigger.ra_lim=1.0"))


def _resolve(target, part, key):
    """Field name and optional list index of one dotted ``part`` (``robots[2]``) of override ``key``."""
    name, idx = part, None
    if part.endswith("]") and "[" in part:
        name, rest = part[:-1].split("[", 1)
        try:
            idx = int(rest)
        except ValueError:
            raise ConfigError(f"{key}: index {rest!r} is not allowed: expected an integer") from None
    if not dataclasses.is_dataclass(target) or name not in {f.name for f in dataclasses.fields(target)}:
        raise _unknown_field(key, name, target)
    return name, idx


def _unknown_field(key, name, target):
    """ConfigError for an override key that names no field: the fields allowed there, and the closest."""
    if not dataclasses.is_dataclass(target):
        return ConfigError(f"{key} is not a known field: {key.rsplit('.', 1)[0]} has no sub-fields")
    names = sorted(f.name for f in dataclasses.fields(target))
    near = difflib.get_close_matches(name, names, n=1)
    hint = f" (did you mean {near[0]!r}?)" if near else ""
    return ConfigError(f"{key} is not a known field{hint}; allowed here: {', '.join(names)} "
                       f"(keys are relative to the file's scenario:, e.g. duration=120)")


def assign_overrides(root, assignments, example="trigger.ra_lim=1.0"):
    """A deep copy of dataclass ``root`` with ``key=value`` overrides applied (dotted keys, list items
    as ``name[i]``); not validated. ``example`` is shown when an item has no ``=``."""
    root = copy.deepcopy(root)   # the caller's nested dataclasses stay untouched
    for item in _discriminators_first(assignments or []):
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not allowed: expected key=value, e.g. {example}")
        key, text = item.split("=", 1)
        key = key.strip()
        parts = key.split(".")
        target = parent = root
        for p in parts[:-1]:
            name, idx = _resolve(target, p, key)
            parent, target = target, getattr(target, name)
            if idx is not None:
                if not isinstance(target, list) or not (-len(target) <= idx < len(target)):
                    raise ConfigError(f"{key}: index {idx} is out of range; the list has {len(target)} items")
                target = target[idx]
            if not dataclasses.is_dataclass(target):
                raise _unknown_field(key, name, target)
        if isinstance(target, RequestGates) and _other_trigger_field(target, parts[-1], key, text):
            continue
        leaf, idx = _resolve(target, parts[-1], key)
        if idx is not None:
            raise ConfigError(f"{key}: cannot assign a whole list item; set one of its fields")
        value = coerce_override(key, text, typing.get_type_hints(type(target))[leaf])
        if isinstance(target, RequestGates) and leaf == "kind":
            setattr(parent, name, trigger_config(value, base=target))   # the kind selects the dataclass
        else:
            setattr(target, leaf, value)
    return root


def _other_trigger_field(trigger, leaf, key, text):
    """True when ``leaf`` is a field of another trigger kind and ``trigger`` never requests (kind none):
    the value is type-checked and unused, so ``--set trigger.ra_lim=1`` applies to every variant of a file
    whose baselines run without a trigger. For a trigger that requests, ConfigError naming the kind the
    field belongs to."""
    names = {f.name for f in dataclasses.fields(trigger)}
    owners = [k for k in TRIGGERS.values() if leaf in {f.name for f in dataclasses.fields(k.config)}]
    if leaf in names or not owners:
        return False
    if not get_trigger(trigger.kind).local_only:
        kinds = ", ".join(f"trigger.kind={k.kind}" for k in owners)
        raise ConfigError(f"{key} is not a field of trigger.kind={trigger.kind}; it belongs to {kinds}")
    coerce_override(key, text, typing.get_type_hints(owners[0].config)[leaf])
    return True


def _discriminators_first(assignments):
    """``trigger.kind=...`` before the other overrides, so ``trigger.period=1 trigger.kind=periodic`` sets the
    period of the periodic trigger."""
    return sorted(assignments, key=lambda item: not item.split("=", 1)[0].strip().endswith("trigger.kind"))


class _TaggedMapping(dict):
    """A YAML mapping written with a ``!Tag`` (the union member it is for)."""

    def __init__(self, tag, mapping):
        super().__init__(mapping)
        self.tag = tag


class _TagLoader(yaml.SafeLoader):
    """safe_load that keeps a ``!Tag {...}`` mapping (a union member) as a :class:`_TaggedMapping`."""


_TagLoader.add_multi_constructor("!", lambda loader, suffix, node: _TaggedMapping(
    suffix, loader.construct_mapping(node, deep=True)) if isinstance(node, yaml.MappingNode) else
    loader.construct_object(node))


def _split_trigger(raw):
    """``(raw without scenario.trigger, the trigger config it held or None)``. The config's dataclass is the
    registered one named by the YAML tag (``!PeriodicEvent {...}``), else the one of its ``kind``
    (``{kind: periodic, ...}``), else :class:`EllipseEvent` (what an untagged mapping is); so a trigger
    registered after import loads as well as the built-in ones."""
    scenario = raw.get("scenario")
    trig = scenario.get("trigger") if isinstance(scenario, dict) else None
    if trig is None:
        return raw, None
    if not isinstance(trig, dict):
        raise ConfigError(f"scenario.trigger = {trig!r} is not allowed: expected a mapping, e.g. "
                          "{kind: ellipse, ra_lim: 0.5}")
    configs = {k.config.__name__: k.config for k in TRIGGERS.values()}
    if isinstance(trig, _TaggedMapping):
        if trig.tag not in configs:
            raise ConfigError(f"scenario.trigger: !{trig.tag} is not allowed; allowed: "
                              f"{', '.join('!' + name for name in configs)}")
        cls = configs[trig.tag]
    else:
        cls = TRIGGERS[trig["kind"]].config if trig.get("kind") in TRIGGERS else EllipseEvent
    _check_types(cls, dict(trig), "scenario.trigger.")
    config = yaml_load_typed(schema=cls, data=yaml.safe_dump(dict(trig)))
    raw = dict(raw, scenario={k: v for k, v in scenario.items() if k != "trigger"})
    return raw, config


def coerce_override(key, text, tp):
    """Parse the YAML scalar or list ``text`` of override ``key`` and check it against type ``tp``."""
    value = _parse_value(text)
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if tp is float and _non_finite(value):
        raise ConfigError(f"{key} = {text.strip()!r} is not allowed: expected a finite number")
    if typing.get_origin(tp) in (list, List):
        if not isinstance(value, list):
            raise _type_error(key, value, tp)
        return [float(v) if isinstance(v, int) else v for v in value]
    if not _scalar_ok(value, tp):
        raise _type_error(key, value, tp)
    return value


def load_experiment(path) -> Experiment:
    """Load and validate a diagram file (YAML)."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"diagram file {str(path)!r} does not exist")
    text = path.read_text()
    return parse_experiment(text, source=str(path))


def parse_experiment(text, source="<string>") -> Experiment:
    try:
        raw = yaml.load(text, Loader=_TagLoader) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{source}: not valid YAML: {e}") from None
    raw, trigger = _split_trigger(raw)
    _check_types(Experiment, raw)
    exp = yaml_load_typed(schema=Experiment, data=text if trigger is None else yaml.safe_dump(raw),
                          allow_schema_with_no_yaml=True)
    if trigger is not None:
        exp.scenario.trigger = trigger
    validate(exp.scenario)
    for v in exp.variants:
        apply_overrides(exp.scenario, v.set)
    return exp


def variant_scenarios(exp: Experiment, extra_overrides=None):
    """(label, Scenario) for each variant (or the base scenario when there are none)."""
    variants = exp.variants or [Variant(label=exp.scenario.filter.name, set=[])]
    return [(v.label, apply_overrides(exp.scenario, list(v.set) + list(extra_overrides or [])))
            for v in variants]
