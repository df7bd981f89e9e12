"""Typed scenario configuration, loaded from YAML with Drake's ``yaml_load_typed``.

A diagram file is an :class:`Experiment`: a base :class:`Scenario` plus named variants, each a list
of ``key=value`` overrides in the same syntax as ``evloc run --set``. Every value is checked at load
time; a bad value raises :class:`ConfigError` naming the field, the value and what is allowed.
"""

import copy
import dataclasses
import difflib
import math
import re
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
    steer_offset: float = 0.0           # rad, Ackermann steering zero error: the robot reads phi_true - steer_offset
    # auto (from the profile) | fixed (the two errors above and sensors.gyro_bias as given) | drawn (they
    # are the 1-sigma of N(0, sigma^2) draws from the seed, the priors the filter assumes)
    calibration: str = "auto"
    # non-systematic wheel slip of the simulated differential robot, k [m]: each wheel's ground travel
    # per step is N(0, k |ds|) off what it rolled (0: no slip, the thesis's plant)
    wheel_slip: float = 0.0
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
    fix_bias: str = "auto"              # auto | consider (the GPS bias as a Schmidt consider state) | none
    gate_prob: float = 0.997            # chi-square gate probability on the (x, y) innovation
    gate_recover_after: int = 3         # gated fixes in a row that agree -> re-initialise (0: never)
    adaptive_noise: bool = False        # Sage-Husa adaptation of the local R_v
    history_horizon: float = 2.0        # s of filter history kept for delay_compensation = history
    q_scale: float = 1.0
    r_scale: float = 1.0
    Q: List[float] = field(default_factory=list)      # optional diagonal override
    R_v: List[float] = field(default_factory=list)    # optional diagonal override
    R_p: List[float] = field(default_factory=list)    # optional diagonal override
    P0: List[float] = field(default_factory=list)     # optional initial variances of x, y, theta (pose block)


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
    lookahead: float = 0.15             # m, the shortest look-ahead distance
    lookahead_time: float = 1.07        # s; look-ahead = max(lookahead, lookahead_time * speed), 0 = fixed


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
    "robot.calibration": ("auto", "fixed", "drawn"),
    "filter.correction": ("auto",) + CORRECTIONS,
    "filter.delay_compensation": ("auto",) + DELAY_COMPENSATIONS,
    "filter.process_noise": ("auto", "time", "motion"),
    "filter.gate": ("auto", "chi2", "none"),
    "filter.fix_bias": ("auto", "consider", "none"),
    "profile": PROFILES,
    "link.kind": ("bluetooth", "usb"),
    "navigation.path": ("square", "double_square", "rectangle", "circle", "lemniscate", "polar_rose",
                        "rectangular_spiral", "double_diagonal_square"),
}
#: the longest look-ahead distance (m), fixed or lookahead_time * speed
MAX_LOOKAHEAD = 10.0
_RANGES = {
    "duration": (0.0, 7 * 86400.0, False), "Ts": (1e-4, 1.0, False), "log_period": (1e-4, 60.0, False),
    "seed": (0, 2**31 - 1, True),
    "robot.wheel_radius_error": (-0.5, 0.5, True), "robot.track_error": (-0.5, 0.5, True),
    "robot.steer_offset": (-0.1, 0.1, True),
    "filter.q_scale": (0.0, 1e6, False), "filter.r_scale": (0.0, 1e6, False),
    "filter.gate_prob": (0.5, 1.0 - 1e-12, False), "filter.gate_recover_after": (0, 1000, True),
    "filter.history_horizon": (0.05, 60.0, False),
    "trigger.abrupt_threshold": (0.0, 1e6, False),
    "trigger.abrupt_holdoff": (0.0, 60.0, True), "trigger.n_sat_min": (0, 64, True),
    "link.latency": (0.0, 10.0, True), "link.jitter": (0.0, 10.0, True), "link.loss": (0.0, 1.0, True),
    "link.bitrate": (1.0, 1e10, False), "link.timeout": (1e-3, 60.0, False),
    "navigation.size": (0.05, 1e4, False), "navigation.speed": (0.0, 2.0, False),
    "navigation.lookahead": (0.0, MAX_LOOKAHEAD, False), "navigation.lookahead_time": (0.0, 10.0, True),
    "sensors.encoder_counts_per_rev": (1, 1e6, True), "sensors.camera_fps": (0.1, 1000.0, False),
    "sensors.gps_rate": (0.01, 100.0, False), "sensors.gps_nsat_mean": (0.0, 40.0, True),
}


# ----------------------------------------------------------------------------- YAML 1.2 reading
#
# PyYAML resolves plain scalars by YAML 1.1 rules: ``010`` is octal 8, ``1:30`` is sexagesimal 90,
# ``1_000`` is 1000, ``yes`` is true and ``1e3`` (no dot) is a string.  Diagram files and ``--set``
# values are read with the YAML 1.2 core schema instead (decimal, ``0o`` octal and ``0x`` hex
# integers; ``1e3`` is a float; only true/false are booleans; anything else is a string), duplicate
# keys are refused, and the checked values are handed to Drake's ``yaml_load_typed`` re-emitted in
# canonical form, so both readers see the same numbers.

_INT12 = re.compile(r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$")
_FLOAT12 = re.compile(r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"
                      r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$")
MAX_FILE_BYTES = 16 * 2**20      # a diagram file is a few kB; refuse anything larger than this


class _Tagged(dict):
    """A mapping written with a local tag (``!Name {...}``), as Drake's loader takes for a variant."""

    def __init__(self, tag, items):
        super().__init__(items)
        self.tag = tag


class _Loader12(yaml.SafeLoader):
    """PyYAML's safe loader with the YAML 1.2 core schema's implicit types (see above)."""


_Loader12.yaml_implicit_resolvers = {}
for _tag, _rx, _first in (
        ("tag:yaml.org,2002:null", r"^(?:~|null|Null|NULL|)$", ["~", "n", "N", ""]),
        ("tag:yaml.org,2002:bool", r"^(?:true|True|TRUE|false|False|FALSE)$", list("tTfF")),
        ("tag:yaml.org,2002:int", _INT12.pattern, list("-+0123456789")),
        ("tag:yaml.org,2002:float", _FLOAT12.pattern, list("-+0123456789.")),):
    _Loader12.add_implicit_resolver(_tag, re.compile(_rx), _first)


def _construct_int12(loader, node):
    v = loader.construct_scalar(node)
    if not _INT12.match(v):      # explicitly tagged !!int with something else
        raise yaml.constructor.ConstructorError(None, None, f"{v!r} is not a YAML 1.2 integer", node.start_mark)
    if v.startswith("0o"):
        return int(v[2:], 8)
    if v.startswith("0x"):
        return int(v[2:], 16)
    return int(v, 10)            # "010" is ten (YAML 1.2), not eight


def _construct_float12(loader, node):
    v = loader.construct_scalar(node)
    if not _FLOAT12.match(v):    # explicitly tagged !!float with a 1.1 form such as 1:30
        raise yaml.constructor.ConstructorError(None, None, f"{v!r} is not a YAML 1.2 float", node.start_mark)
    low = v.lower()
    if low.endswith(".inf"):
        return -math.inf if low.startswith("-") else math.inf
    if low == ".nan":
        return math.nan
    return float(v)


def _construct_bool12(loader, node):
    v = loader.construct_scalar(node)
    if v not in ("true", "True", "TRUE", "false", "False", "FALSE"):
        raise yaml.constructor.ConstructorError(None, None, f"{v!r} is not a YAML 1.2 boolean", node.start_mark)
    return v.lower() == "true"


def _construct_mapping12(loader, node, deep=False):
    """Mapping constructor that refuses duplicate keys (PyYAML silently keeps the last one)."""
    loader.flatten_mapping(node)
    out = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=deep)
        try:
            hash(key)
        except TypeError:
            raise yaml.constructor.ConstructorError(None, None, "a mapping key must be a scalar",
                                                    key_node.start_mark) from None
        if key in out:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark)
        out[key] = loader.construct_object(value_node, deep=deep)
    return out


def _construct_map12(loader, node):
    data = {}
    yield data
    data.update(_construct_mapping12(loader, node))


def _construct_local_tag(loader, suffix, node):
    if not isinstance(node, yaml.MappingNode):
        raise yaml.constructor.ConstructorError(None, None, f"tag !{suffix} is only allowed on a mapping",
                                                node.start_mark)
    return _Tagged("!" + suffix, _construct_mapping12(loader, node, deep=True))


_Loader12.add_constructor("tag:yaml.org,2002:int", _construct_int12)
_Loader12.add_constructor("tag:yaml.org,2002:float", _construct_float12)
_Loader12.add_constructor("tag:yaml.org,2002:bool", _construct_bool12)
_Loader12.add_constructor("tag:yaml.org,2002:map", _construct_map12)
for _t in ("timestamp", "binary", "omap", "pairs", "set"):
    _Loader12.yaml_constructors.pop(f"tag:yaml.org,2002:{_t}", None)
_Loader12.add_multi_constructor("!", _construct_local_tag)


class _Dumper(yaml.SafeDumper):
    """Canonical re-emission of checked values for ``yaml_load_typed`` (tags kept)."""


_Dumper.add_representer(_Tagged, lambda d, data: d.represent_mapping(data.tag, dict(data)))


def _one_line(text) -> str:
    return " ".join(str(text).split())


MAX_FLOW_DEPTH = 32      # PyYAML's scanner is quadratic in the [ { nesting depth (2 s at 2000)
_BRACKETS = re.compile(r"[\[\]{}]")


def _flow_depth(text) -> int:
    """Largest nesting depth of [ ] { } in ``text`` (quotes ignored: an upper bound)."""
    if text.count("[") + text.count("{") <= MAX_FLOW_DEPTH:
        return 0
    depth = deepest = 0
    for m in _BRACKETS.finditer(text):
        depth = depth + 1 if m.group() in "[{" else max(0, depth - 1)
        deepest = max(deepest, depth)
    return deepest


def _yaml12(text):
    if _flow_depth(text) > MAX_FLOW_DEPTH:
        raise RecursionError
    return yaml.load(text, Loader=_Loader12)


def load_yaml(text, source="<string>"):
    """Parse YAML ``text`` with the 1.2 core schema; any failure is a one-line :class:`ConfigError`."""
    try:
        return _yaml12(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"{source}: not valid YAML: {_one_line(e)}") from None
    except RecursionError:
        raise ConfigError(f"{source}: not valid YAML: nested too deeply "
                          f"(at most {MAX_FLOW_DEPTH} levels of [ ] and {{ }})") from None


def parse_yaml_value(key, text):
    """The value of one ``key=value`` override, parsed as a YAML 1.2 flow scalar or list."""
    try:
        return _yaml12(text)
    except (yaml.YAMLError, RecursionError) as e:
        why = "nested too deeply" if isinstance(e, RecursionError) else _one_line(getattr(e, "problem", "") or e)
        raise ConfigError(f"{key} = {text.strip()!r} is not allowed: not a valid value ({why})") from None


def read_config_text(path) -> str:
    """The UTF-8 text of diagram file ``path``; ConfigError (naming the file) when it cannot be read."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"diagram file {str(path)!r} does not exist")
    if path.is_dir():
        raise ConfigError(f"diagram file {str(path)!r} is a directory")
    try:
        with open(path, "rb") as fh:
            data = fh.read(MAX_FILE_BYTES + 1)
    except OSError as e:
        raise ConfigError(f"diagram file {str(path)!r} cannot be read: {e.strerror or e}") from None
    if len(data) > MAX_FILE_BYTES:
        raise ConfigError(f"diagram file {str(path)!r} is larger than {MAX_FILE_BYTES} bytes")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"diagram file {str(path)!r} is not UTF-8 text (byte 0x{data[e.start]:02x} "
                          f"at offset {e.start})") from None


def load_typed(schema, raw, source="<string>"):
    """``schema`` instance from the checked mapping ``raw`` (see :func:`_check_types`) via Drake's
    ``yaml_load_typed``, fed the values re-emitted in canonical YAML."""
    _check_types(schema, raw)
    text = yaml.dump(raw, Dumper=_Dumper, default_flow_style=False, sort_keys=False)
    try:
        return yaml_load_typed(schema=schema, data=text, allow_schema_with_no_yaml=True)
    except (RuntimeError, ValueError, TypeError, AssertionError, OverflowError) as e:
        raise ConfigError(f"{source}: not allowed: {_one_line(e)}") from None


def _type_error(path, value, tp):
    name = getattr(tp, "__name__", None) or str(tp).replace("typing.", "")
    return ConfigError(f"{path} = {value!r} is not allowed: expected {name}")


def _check_types(schema, raw, prefix=""):
    """Walk raw YAML against a dataclass schema and name the first field whose value has the wrong type."""
    if raw is None and not prefix:
        raise ConfigError("the document is empty: expected a mapping (e.g. scenario: ...)")
    if not isinstance(raw, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'document'} = {raw!r} is not allowed: expected a mapping")
    hints = typing.get_type_hints(schema)
    names = {f.name for f in dataclasses.fields(schema)}
    for key, value in raw.items():
        path = f"{prefix}{key}"
        if key not in names:
            raise ConfigError(f"{path} is not a known field; allowed: {', '.join(sorted(names))}")
        _check_value(hints[key], value, path)


def _check_value(tp, value, path):
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, _Tagged) and value.tag != "!" + tp.__name__:
            raise ConfigError(f"{path}: tag {value.tag} is not allowed here; allowed: !{tp.__name__}")
        _check_types(tp, value, path + ".")
    elif origin in (list, List):
        (item,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise _type_error(path, value, tp)
        for i, v in enumerate(value):
            _check_value(item, v, f"{path}[{i}]")
    elif origin is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None and type(None) in typing.get_args(tp):
            return
        classes = [a for a in args if dataclasses.is_dataclass(a)]
        if classes and isinstance(value, dict):
            tag = getattr(value, "tag", None)
            pick = [a for a in classes if tag == "!" + a.__name__] if tag else classes[:1]
            if not pick:
                raise ConfigError(f"{path}: tag {tag} is not allowed; allowed: "
                                  f"{', '.join('!' + a.__name__ for a in classes)}")
            _check_types(pick[0], value, path + ".")
        elif not any(_scalar_ok(value, a) for a in args if not dataclasses.is_dataclass(a)):
            raise _type_error(path, value, args[0])
    elif not _scalar_ok(value, tp):
        raise _type_error(path, value, tp)
    elif tp is float and _non_finite(value):
        raise ConfigError(f"{path} = {value!r} is not allowed: expected a finite number")


def _scalar_ok(v, tp):
    if tp is float:
        if isinstance(v, int) and not isinstance(v, bool):
            return abs(v) < 1e300          # converts to a float without overflow
        return isinstance(v, float)
    if tp is int:
        return isinstance(v, int) and not isinstance(v, bool)
    if tp is bool:
        return isinstance(v, bool)
    if tp is str:
        return isinstance(v, str)
    return not dataclasses.is_dataclass(tp) and not isinstance(v, (dict, list))


# ----------------------------------------------------------------------------- value checks
#
# Bounds on fields that _RANGES does not cover: physical noise figures are >= 0 and below what any
# real sensor of these robots reports (a gyro of 10 rad/s noise is already meaningless); positions
# stay within 10 km.  Every float anywhere in the scenario must also be finite.

_POS = 1e4                   # m, largest coordinate accepted for a position
_VALUE_BOUNDS = {
    "sensors.gyro_noise": (0.0, 10.0), "sensors.gyro_bias": (-10.0, 10.0), "robot.wheel_slip": (0.0, 1.0),
    "sensors.gyro_bias_walk": (0.0, 10.0), "sensors.compass_noise": (0.0, math.pi),
    "sensors.compass_distortion": (0.0, math.pi), "sensors.accel_noise": (0.0, 100.0),
    "sensors.accel_bias": (-100.0, 100.0), "sensors.camera_noise_xy": (0.0, 100.0),
    "sensors.camera_noise_theta": (0.0, math.pi), "sensors.camera_T_cam": (0.0, 10.0),
    "sensors.camera_T_cam_jitter": (0.0, 10.0), "sensors.gps_noise": (0.0, 1e3),
    "sensors.gps_outage_rate": (0.0, 100.0), "sensors.gps_bias": (0.0, 1e3),
}
# list fields: (allowed lengths, lo, hi) of every element
_LIST_BOUNDS = {
    "robot.x0": ((3,), -_POS, _POS), "navigation.origin": ((0, 2), -_POS, _POS),
    "filter.Q": (None, 0.0, 1e6), "filter.R_v": (None, 0.0, 1e6), "filter.R_p": (None, 0.0, 1e6),
    "filter.P0": (None, 0.0, 1e6),
}


def _non_finite_fields(obj, prefix=""):
    """Dotted paths of the float fields (and list items) of dataclass ``obj`` that are not finite."""
    bad = []
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        path = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(v):
            bad += _non_finite_fields(v, path + ".")
        elif isinstance(v, float) and not math.isfinite(v):
            bad.append((path, v))
        elif isinstance(v, (list, tuple)):
            for i, item in enumerate(v):
                if dataclasses.is_dataclass(item):
                    bad += _non_finite_fields(item, f"{path}[{i}].")
                elif isinstance(item, float) and not math.isfinite(item):
                    bad.append((path, list(v)))
                    break
    return bad


def _get(obj, path):
    for part in path.split("."):
        if not hasattr(obj, part):
            return _MISSING
        obj = getattr(obj, part)
    return obj


_MISSING = object()


def check_values(scenario) -> None:
    """Finite numbers everywhere, and the bounds of ``_VALUE_BOUNDS`` / ``_LIST_BOUNDS``; ConfigError
    naming the field otherwise (called by :func:`validate`, in files and ``--set`` alike)."""
    for path, v in _non_finite_fields(scenario)[:1]:
        raise ConfigError(f"{path} = {v!r} is not allowed: expected a finite number")
    for path, (lo, hi) in _VALUE_BOUNDS.items():
        v = _get(scenario, path)
        if v is _MISSING:
            continue
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and lo <= v <= hi):
            raise ConfigError(f"{path} = {v!r} is out of range; allowed [{lo:g}, {hi:g}]")
    for path, (lengths, lo, hi) in _LIST_BOUNDS.items():
        v = _get(scenario, path)
        if v is _MISSING:
            continue
        if lengths is not None and len(v) not in lengths:
            want = " or ".join("empty" if n == 0 else f"{n} numbers" for n in lengths)
            raise ConfigError(f"{path} = {v!r} is not allowed: expected {want}")
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and lo <= x <= hi for x in v):
            raise ConfigError(f"{path} = {v!r} is out of range; every item in [{lo:g}, {hi:g}]")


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
    check_values(scenario)
    if trigger.check is not None:
        trigger.check(scenario.trigger, scenario.Ts)
    if len(scenario.robot.x0) != 3:
        raise ConfigError(f"robot.x0 = {scenario.robot.x0!r} is not allowed: expected 3 numbers [x, y, theta]")
    for name in ("Q", "R_v", "R_p", "P0"):
        vals = getattr(scenario.filter, name)
        if any((not (v >= 0.0)) for v in vals):
            raise ConfigError(f"filter.{name} = {vals!r} is not allowed: variances must be >= 0")
    if scenario.filter.P0 and len(scenario.filter.P0) != 3:
        raise ConfigError(f"filter.P0 = {scenario.filter.P0!r} is not allowed: expected 3 variances [x, y, theta]")
    if scenario.filter.R_p and len(scenario.filter.R_p) != 3:
        raise ConfigError(f"filter.R_p = {scenario.filter.R_p!r} is not allowed: expected 3 variances [x, y, theta]")
    if (scenario.filter.Q or scenario.filter.R_v) and scenario.filter.name in variant_names():
        from evloc_drake.estimation.qr_tables import default_qr
        qr = default_qr(scenario.filter.name)
        for name in ("Q", "R_v"):
            vals, ref = getattr(scenario.filter, name), qr.get(name)
            n = None if ref is None else len(ref)
            if vals and n is not None and len(vals) != n:
                raise ConfigError(f"filter.{name} = {vals!r} is not allowed for filter.name = {scenario.filter.name!r}: "
                                  f"expected {n} variances (its diagonal)")
    n = scenario.navigation
    if n.lookahead_time * n.speed > MAX_LOOKAHEAD:
        raise ConfigError(f"navigation.lookahead_time = {n.lookahead_time!r} is not allowed at navigation.speed = "
                          f"{n.speed!r}: the look-ahead lookahead_time * speed = {n.lookahead_time * n.speed:.9g} m "
                          f"exceeds {MAX_LOOKAHEAD:g} m")
    if scenario.duration < scenario.Ts:
        raise ConfigError(f"duration = {scenario.duration!r} is out of range; must be >= Ts = {scenario.Ts}")
    kind = scenario.robot.kind
    if scenario.robot.wheel_slip > 0.0 and kind != "differential":
        raise ConfigError(f"robot.wheel_slip = {scenario.robot.wheel_slip!r} is not allowed for robot.kind = "
                          f"{kind!r}: only the differential plant slips (its tyres: AckermannSlip)")
    if scenario.robot.steer_offset != 0.0 and kind != "ackermann":
        raise ConfigError(f"robot.steer_offset = {scenario.robot.steer_offset!r} is not allowed for robot.kind = "
                          f"{kind!r}: only the Ackermann robot steers")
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


def _parse_value(text, key="value"):
    return parse_yaml_value(key, text)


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
                       f"(keys are relative to the file's scenario, e.g. duration=120)")


def assign_overrides(root, assignments, example="trigger.ra_lim=1.0"):
    """A deep copy of dataclass ``root`` with ``key=value`` overrides applied (dotted keys, list items
    as ``name[i]``); not validated. ``example`` is shown when an item has no ``=``."""
    root = copy.deepcopy(root)   # the caller's nested dataclasses stay untouched
    for item in _discriminators_first(assignments or []):
        if not isinstance(item, str) or "=" not in item:
            raise ConfigError(f"override {item!r} is not allowed: expected key=value, e.g. {example}")
        key, text = item.split("=", 1)
        key = key.strip()
        parts = key.split(".")
        target = parent = root
        for p in parts[:-1]:
            name, idx = _resolve(target, p, key)
            parent, target = target, getattr(target, name)
            if idx is not None:
                if not isinstance(target, list):
                    raise ConfigError(f"{key}: {name} is not a list; write {name}.<field>=...")
                if not (-len(target) <= idx < len(target)):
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


def _override_key(item) -> str:
    return item.split("=", 1)[0].strip() if isinstance(item, str) else ""


def _discriminators_first(assignments):
    """``trigger.kind=...`` before the other overrides, so ``trigger.period=1 trigger.kind=periodic`` sets the
    period of the periodic trigger."""
    return sorted(assignments, key=lambda item: not _override_key(item).endswith("trigger.kind"))


def _split_trigger(raw):
    """``(raw without scenario.trigger, the trigger config it held or None)``. The config's dataclass is the
    registered one named by the YAML tag (``!PeriodicEvent {...}``), else the one of its ``kind``
    (``{kind: periodic, ...}``), else :class:`EllipseEvent` (what an untagged mapping is); so a trigger
    registered after import loads as well as the built-in ones."""
    scenario = raw.get("scenario") if isinstance(raw, dict) else None
    trig = scenario.get("trigger") if isinstance(scenario, dict) else None
    if trig is None:
        return raw, None
    if not isinstance(trig, dict):
        raise ConfigError(f"scenario.trigger = {trig!r} is not allowed: expected a mapping, e.g. "
                          "{kind: ellipse, ra_lim: 0.5}")
    configs = {k.config.__name__: k.config for k in TRIGGERS.values()}
    if isinstance(trig, _Tagged):
        if trig.tag.lstrip("!") not in configs:
            raise ConfigError(f"scenario.trigger: {trig.tag} is not allowed; allowed: "
                              f"{', '.join('!' + name for name in configs)}")
        cls = configs[trig.tag.lstrip("!")]
    else:
        kind = trig.get("kind")
        cls = TRIGGERS[kind].config if isinstance(kind, str) and kind in TRIGGERS else EllipseEvent
    _check_types(cls, dict(trig), "scenario.trigger.")
    config = yaml_load_typed(schema=cls, data=yaml.safe_dump(dict(trig)))
    raw = dict(raw, scenario={k: v for k, v in scenario.items() if k != "trigger"})
    return raw, config


def _is_section(tp) -> bool:
    """A dataclass, a union of dataclasses or a list of dataclasses: set through its fields."""
    args = typing.get_args(tp)
    return dataclasses.is_dataclass(tp) or any(dataclasses.is_dataclass(a) for a in args)


def coerce_override(key, text, tp):
    """Parse the YAML 1.2 scalar or list ``text`` of override ``key`` and check it against type ``tp``
    (ints become floats for float fields; NaN and infinity are refused)."""
    if _is_section(tp):
        raise ConfigError(f"{key} = {text.strip()!r} is not allowed: {key} is a section; "
                          f"set one of its fields, e.g. {key}.<field>=...")
    value = parse_yaml_value(key, text)
    if isinstance(value, _Tagged):
        raise _type_error(key, value, tp)
    if _non_finite(value) and (tp is float or typing.get_origin(tp) is None):
        raise ConfigError(f"{key} = {text.strip()!r} is not allowed: expected a finite number")
    if typing.get_origin(tp) in (list, List):
        (item,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise _type_error(key, value, tp)
        for i, v in enumerate(value):
            if not _scalar_ok(v, item):
                raise _type_error(f"{key}[{i}]", v, item)
            if item is float and _non_finite(v):
                raise ConfigError(f"{key} = {text.strip()!r} is not allowed: expected finite numbers")
        return [float(v) if item is float else v for v in value]
    if typing.get_origin(tp) is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None and type(None) in typing.get_args(tp):
            return None
        tp = next((a for a in args if _scalar_ok(value, a)), args[0])
    if not _scalar_ok(value, tp):
        raise _type_error(key, value, tp)
    if tp is float:
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{key} = {text.strip()!r} is not allowed: expected a finite number")
    return value


def load_experiment(path) -> Experiment:
    """Load and validate a diagram file (YAML); every failure is a :class:`ConfigError` naming the file."""
    return parse_experiment(read_config_text(path), source=str(path))


def parse_experiment(text, source="<string>") -> Experiment:
    """Parse and validate a diagram file's text (YAML 1.2 numbers, see :func:`load_yaml`); the trigger
    is built as the union member its tag or ``kind`` names (:func:`_split_trigger`)."""
    raw = load_yaml(text, source)
    raw, trigger = _split_trigger(raw)
    exp = load_typed(Experiment, raw, source)
    if trigger is not None:
        exp.scenario.trigger = trigger
    validate(exp.scenario)
    for i, v in enumerate(exp.variants):
        try:
            apply_overrides(exp.scenario, v.set)
        except ConfigError as e:
            raise ConfigError(f"variants[{i}] ({v.label}): {e}") from None
    return exp


def variant_scenarios(exp: Experiment, extra_overrides=None):
    """(label, Scenario) for each variant (or the base scenario when there are none). The user's
    ``extra_overrides`` apply to every variant except where the variant sets the same key itself: the
    odometry row of Table 9.3 stays odometry under ``--set filter.name=EKF5s4m``, and the local-only rows
    stay local under ``--set trigger.kind=budget``."""
    if not exp.variants:
        return [(exp.scenario.filter.name, apply_overrides(exp.scenario, list(extra_overrides or [])))]
    out = []
    for v in exp.variants:
        try:
            out.append((v.label, apply_overrides(exp.scenario, variant_overrides(v.set, extra_overrides))))
        except ConfigError as e:
            base_error = _override_error(exp.scenario, extra_overrides)
            if base_error is not None:
                raise base_error from None     # wrong for the file's own scenario: its fields are listed
            raise ConfigError(f"variant {v.label!r} ({', '.join(v.set) or 'no own settings'}): {e}") from None
    return out


def _override_error(scenario, overrides):
    """The ConfigError ``overrides`` raise on the file's own scenario, or None."""
    try:
        apply_overrides(scenario, list(overrides or []))
    except ConfigError as e:
        return e
    return None


def variant_overrides(own, extra):
    """A variant's own ``key=value`` list followed by the user's, less the user's keys the variant sets."""
    keys = {_override_key(item) for item in own}
    return list(own) + [item for item in (extra or []) if _override_key(item) not in keys]
