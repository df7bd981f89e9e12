"""Typed configuration of a cooperative (coop) diagram file, its checks and its variants.

A coop diagram file has ``kind: coop`` at the top level and is a :class:`CoopExperiment`: a base
:class:`CoopScenario`, named variants (``key=value`` overrides, same syntax as ``evloc run --set``;
list items as ``robots[2].dropout_time=60``) and an optional sweep.  Values are checked at load time;
a bad value raises :class:`~evloc_drake.validation.ConfigError` naming field, value and range.

The defaults of the network, noise and method fields are :class:`~evloc_drake.systems.group.GroupSpec`'s
(one set of defaults); where a field uses 0 for "off" (``max_score``, ``gate``) the spec uses inf.
"""
# (no "from __future__ import annotations": pydrake.yaml reads the dataclass field types)

import math
from dataclasses import dataclass, field
from typing import List

from evloc_drake.scenarios.config import (ConfigError, SweepConfig, Variant, _override_key, assign_overrides,
                                          check_fields, load_typed, load_yaml, read_config_text)
from evloc_drake.systems.group import FAULT_KINDS, GroupSpec as _SPEC


@dataclass
class CoopRobot:
    x0: List[float] = field(default_factory=lambda: [1.0, 1.0, 0.0])
    goal: List[float] = field(default_factory=list)   # [x, y] (linear behaviour)
    speed: float = 0.0                  # m/s; 0 = behaviour.speed
    advanced: bool = False              # G_RA: global pose, zero covariance
    detection_range: float = 0.0        # D_r [m]; 0 = scenario.detection_range
    dropout_time: float = -1.0          # s; the robot leaves the network at this time (< 0: never)


@dataclass
class CoopBehaviour:
    kind: str = "linear"                # linear | braitenberg
    speed: float = 0.15                 # m/s
    sensor_range: float = 1.0           # Braitenberg proximity rays [m]
    gain: float = 2.5                   # rad/s per unit activation
    w_max: float = 1.5                  # rad/s
    body_radius: float = 0.15           # m
    wander_sigma: float = 0.0           # rad/s (OU wander; seeded)
    wander_tau: float = 5.0             # s


@dataclass
class CoopNoise:
    a_v: float = _SPEC.a_v              # odometry v noise density: a_v |v| + b_v  [m/s/sqrt(Hz)]
    b_v: float = _SPEC.b_v
    a_w: float = _SPEC.a_w              # w noise density: a_w |w| + b_w  [rad/s/sqrt(Hz)]
    b_w: float = _SPEC.b_w
    q_p: List[float] = field(default_factory=lambda: list(_SPEC.q_p))   # pose process noise per s
    sigma_rho: float = _SPEC.sigma_rho  # m
    sigma_phi: float = _SPEC.sigma_phi  # rad
    P0: List[float] = field(default_factory=lambda: list(_SPEC.P0))


@dataclass
class CoopNetwork:
    comm_range: float = _SPEC.comm_range  # C_r [m] (>= every D_r)
    latency: float = _SPEC.latency      # s, one way
    jitter: float = _SPEC.jitter        # s, half-normal scale of the extra delay
    loss: float = _SPEC.loss            # probability a message is lost
    reply_timeout: float = _SPEC.reply_timeout  # s, a requester stops waiting for a neighbour
    max_age: float = _SPEC.max_age      # s, older message stamps are refused as stale


@dataclass
class CoopMethod:
    method: str = _SPEC.method          # none | tcla | ecla
    fusion: str = _SPEC.fusion          # kf | ci (ECLA relative update) | luft (TCLA and ECLA: Luft et al. 2018)
    luft_third_party: str = _SPEC.luft_third_party  # fusion luft: bound (147-B messages) | luft (123 B)
    luft_second_order: bool = _SPEC.luft_second_order  # fusion luft: the range/bearing second-order noise
    ra_lim: float = _SPEC.ra_lim        # R_A,lim
    robot_area: float = _SPEC.robot_area  # A_Ri (Fig. 11.2)
    best_only: bool = _SPEC.best_only   # fuse only the best (lowest R_r) neighbour (ch. 11)
    max_score: float = 0.0              # discard neighbours with trace(R_r[xy]) above this (0 = off)
    use_requests: bool = _SPEC.use_requests  # a responder whose event is active also fuses the request
    altruistic: bool = _SPEC.altruistic  # principle 8
    altruistic_period: float = _SPEC.altruistic_period  # s between pushes to one neighbour
    min_request_interval: float = _SPEC.min_request_interval  # s between two exchanges a robot initiates (0 = thesis)
    new_neighbour_event: bool = _SPEC.new_neighbour_event  # E4
    nd_min: int = _SPEC.nd_min          # E5 (0 = off)
    # opportunistic exchange, f (0 = off, the thesis's Alg. 14): a neighbour in D_r not yet exchanged with
    # in this encounter, while R_A > f * R_A,lim, triggers one exchange; at most one per encounter.
    opportunistic_fraction: float = _SPEC.opportunistic_fraction
    covariance_model: str = _SPEC.covariance_model  # consistent | thesis  (R_r of (7.7)-(7.9))
    gate: float = 0.0                   # per-row innovation gate (0 = off)
    tcla_iterations: int = _SPEC.tcla_iterations  # TCLA: iterated-EKF relinearisations (1 = thesis EKF)
    # ECLA: a message budget shared by the group (every message, per minute); > 0 adapts one R_A,lim online
    # (TCLA and none have no event: they ignore it, and coop_variants says so in the label)
    message_budget_per_min: float = _SPEC.message_budget_per_min


@dataclass
class CoopFault:
    t: float = 0.0
    kind: str = "nan"                   # nan | unknown_sender | duplicate | stale | beyond_dr | sensor_beyond_dr
    robot: int = 1                      # receiver (message faults) or observer (sensor glitch), 1-based
    peer: int = 2                       # observed robot for sensor_beyond_dr, 1-based


@dataclass
class CoopScenario:
    name: str = "coop"
    duration: float = 1200.0            # s
    Ts: float = 0.05                    # s
    seed: int = 1
    arena: float = 12.0                 # side of the square arena [m]
    detection_range: float = 1.5        # D_r default [m]
    log_period: float = 0.1             # s
    snapshot_times: List[float] = field(default_factory=lambda: [10.0, 60.0, 120.0])
    behaviour: CoopBehaviour = field(default_factory=CoopBehaviour)
    noise: CoopNoise = field(default_factory=CoopNoise)
    network: CoopNetwork = field(default_factory=CoopNetwork)
    coop: CoopMethod = field(default_factory=CoopMethod)
    robots: List[CoopRobot] = field(default_factory=list)
    faults: List[CoopFault] = field(default_factory=list)


@dataclass
class CoopExperiment:
    kind: str = "coop"
    title: str = ""
    description: str = ""
    reference: str = ""                 # label of the variant the others are compared with (TCLA)
    scenario: CoopScenario = field(default_factory=CoopScenario)
    variants: List[Variant] = field(default_factory=list)
    sweep: SweepConfig = field(default_factory=SweepConfig)


_CHOICES = {
    "behaviour.kind": ("linear", "braitenberg"),
    "coop.method": ("none", "tcla", "ecla"),
    "coop.fusion": ("kf", "ci", "luft"),
    "coop.luft_third_party": ("bound", "luft"),
    "coop.covariance_model": ("consistent", "thesis"),
}
_RANGES = {   # path -> (lo, hi, closed at lo)
    "duration": (0.0, 7 * 86400.0, False), "Ts": (1e-3, 1.0, False), "seed": (0, 2**31 - 1, True),
    "arena": (0.5, 1e4, False), "detection_range": (0.0, 1e3, False), "log_period": (1e-3, 60.0, False),
    "behaviour.speed": (0.0, 0.4, False), "behaviour.sensor_range": (0.0, 20.0, False),
    "behaviour.gain": (0.0, 100.0, True), "behaviour.w_max": (0.0, 10.0, False),
    "behaviour.body_radius": (0.0, 2.0, False), "behaviour.wander_sigma": (0.0, 10.0, True),
    "behaviour.wander_tau": (0.0, 1e4, False),
    "noise.a_v": (0.0, 10.0, True), "noise.b_v": (0.0, 10.0, True), "noise.a_w": (0.0, 10.0, True),
    "noise.b_w": (0.0, 10.0, True), "noise.sigma_rho": (0.0, 100.0, False),
    "noise.sigma_phi": (0.0, math.pi, False),
    "network.comm_range": (0.0, 1e4, False), "network.latency": (0.0, 10.0, True),
    "network.jitter": (0.0, 10.0, True), "network.loss": (0.0, 1.0, True),
    "network.reply_timeout": (0.0, 600.0, False), "network.max_age": (0.0, 1e6, False),
    "coop.ra_lim": (0.0, 1e6, True), "coop.robot_area": (0.0, 1e6, False), "coop.max_score": (0.0, 1e9, True),
    "coop.altruistic_period": (0.0, 1e4, False), "coop.min_request_interval": (0.0, 1e4, True),
    "coop.nd_min": (0, 100, True), "coop.tcla_iterations": (1, 50, True), "coop.gate": (0.0, 1e9, True),
    "coop.opportunistic_fraction": (0.0, 1.0, True), "coop.message_budget_per_min": (0.0, 1e6, True),
}
_ROBOT_RANGES = {"speed": (0.0, 0.4, True), "detection_range": (0.0, 1e3, True)}


def validate_coop(sc: CoopScenario) -> CoopScenario:
    """Check every value; raise ConfigError naming the field, the value and what is allowed."""
    check_fields(sc, _CHOICES, _RANGES)
    n = len(sc.robots)
    if n < 2:
        raise ConfigError(f"robots = {n} robot(s) is not allowed: a group needs N >= 2 (thesis condition 1)")
    if not any(r.advanced for r in sc.robots):
        raise ConfigError("robots[*].advanced = all false is not allowed: at least one robot needs the "
                          "global pose (thesis condition 6)")
    for i, r in enumerate(sc.robots):
        p = f"robots[{i}]"
        if len(r.x0) != 3:
            raise ConfigError(f"{p}.x0 = {r.x0!r} is not allowed: expected 3 numbers [x, y, theta]")
        if not (0.0 < r.x0[0] < sc.arena and 0.0 < r.x0[1] < sc.arena):
            raise ConfigError(f"{p}.x0 = {r.x0!r} is out of range; x and y must lie in (0, arena = {sc.arena})")
        if sc.behaviour.kind == "linear":
            if len(r.goal) != 2:
                raise ConfigError(f"{p}.goal = {r.goal!r} is not allowed: linear behaviour needs [x, y]")
            if not (0.0 < r.goal[0] < sc.arena and 0.0 < r.goal[1] < sc.arena):
                raise ConfigError(f"{p}.goal = {r.goal!r} is out of range; must lie in (0, arena = {sc.arena})")
        try:
            check_fields(r, {}, _ROBOT_RANGES)
        except ConfigError as e:
            raise ConfigError(f"{p}.{e}") from None
        dr = r.detection_range or sc.detection_range
        if dr > sc.network.comm_range:
            raise ConfigError(f"{p}.detection_range = {dr!r} is out of range; must be <= network.comm_range = "
                              f"{sc.network.comm_range} (principle 4: C_r >= D_r)")
    for name in ("q_p", "P0"):
        vals = getattr(sc.noise, name)
        if len(vals) != 3 or any(not (v >= 0.0) for v in vals):
            raise ConfigError(f"noise.{name} = {vals!r} is not allowed: expected 3 variances >= 0")
    for i, f in enumerate(sc.faults):
        if f.kind not in FAULT_KINDS:
            raise ConfigError(f"faults[{i}].kind = {f.kind!r} is not allowed; allowed values: {', '.join(FAULT_KINDS)}")
        for name in ("robot", "peer"):
            v = getattr(f, name)
            if not (1 <= v <= n):
                raise ConfigError(f"faults[{i}].{name} = {v!r} is out of range; allowed [1, {n}]")
    budget = sc.coop.message_budget_per_min
    if budget * sc.Ts / 60.0 > n:
        raise ConfigError(f"coop.message_budget_per_min = {budget!r} is more than one message per robot per step "
                          f"(at most {60.0 * n / sc.Ts:g} for {n} robots at Ts = {sc.Ts:g} s)")
    if sc.coop.fusion == "luft":
        if sc.network.latency > sc.Ts:
            raise ConfigError(f"network.latency = {sc.network.latency!r} is out of range for coop.fusion = luft; "
                              f"must be <= Ts = {sc.Ts} (a factor is handed over on each pair's turn, one step)")
        if sc.network.jitter > 0.0:
            raise ConfigError(f"network.jitter = {sc.network.jitter!r} is not allowed with coop.fusion = luft; "
                              f"set network.jitter=0 (a late message would land off its pair's turn)")
        if sc.coop.altruistic:
            raise ConfigError("coop.altruistic = true is not allowed with coop.fusion = luft (a push would hand "
                              "over a factor outside an exchange); set coop.altruistic=false")
    if sc.duration < sc.Ts:
        raise ConfigError(f"duration = {sc.duration!r} is out of range; must be >= Ts = {sc.Ts}")
    return sc


def apply_coop_overrides(sc: CoopScenario, assignments) -> CoopScenario:
    """``key=value`` overrides (``coop.ra_lim=5.6``, ``robots[2].dropout_time=60``), then validate."""
    return validate_coop(assign_overrides(sc, assignments, "coop.ra_lim=5.6"))


def parse_coop_experiment(text, source="<string>") -> CoopExperiment:
    raw = load_yaml(text, source)                # YAML 1.2 numbers; ConfigError on any parse failure
    if isinstance(raw, dict) and raw.get("kind", "coop") != "coop":
        raise ConfigError(f"kind = {raw.get('kind')!r} is not allowed here; allowed values: coop")
    exp = load_typed(CoopExperiment, raw, source)
    validate_coop(exp.scenario)
    for v in exp.variants:
        apply_coop_overrides(exp.scenario, v.set)
    return exp


def load_coop_experiment(path) -> CoopExperiment:
    return parse_coop_experiment(read_config_text(path), source=str(path))


def coop_variants(exp: CoopExperiment, extra_overrides=None):
    """(label, CoopScenario) per variant (the base scenario alone when there are none).  The caller's
    overrides apply after the variant's own; when one replaces a field the variant sets, the label says
    so (``ECLA 3.73 [coop.ra_lim=50]``), so that no row is shown under a setting it did not run with."""
    extra = list(extra_overrides or [])
    variants = exp.variants or [Variant(label=exp.scenario.coop.method.upper(), set=[])]
    out = []
    for v in variants:
        own = {_override_key(o) for o in v.set}
        clash = [o for o in extra if _override_key(o) in own]
        label = v.label + (f" [{', '.join(clash)}]" if clash else "")
        sc = apply_coop_overrides(exp.scenario, list(v.set) + extra)
        if sc.coop.message_budget_per_min > 0 and sc.coop.method != "ecla":   # only ECLA's event has a limit
            label += f" [no message budget: {sc.coop.method} has no event]"
        out.append((label, sc))
    return out
