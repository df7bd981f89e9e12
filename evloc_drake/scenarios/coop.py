"""Cooperative group scenarios (thesis ch. 11): typed config, diagram, Table 11.1, Fig. 11.9, plots.

A coop diagram file has ``kind: coop`` at the top level and is a :class:`CoopExperiment`: a base
:class:`CoopScenario`, named variants (``key=value`` overrides, same syntax as ``evloc run --set``;
list items as ``robots[2].dropout_time=60``) and an optional sweep.  Values are checked at load time;
a bad value raises :class:`~evloc_drake.scenarios.config.ConfigError` naming field, value and range.

Choices the thesis does not give (ch8_12 §1.9 / §7), used by ``diagrams/coop*.yaml``:

- arena: walled square of 12 m (5 robots) / 10 m (10 robots); speeds 0.13-0.16 m/s (NXT at ~35 % PWM);
- D_r = 1.5 m for every robot (the thesis: same D_r for all), C_r = 3 m >= D_r;
- relative sensor sigma_rho = 0.05 m, sigma_phi = 0.02 rad (a camera/IR ranger at 1-2 m);
- odometry (encoders + gyro) noise densities ``a_v |v| + b_v`` = 0.2|v| + 0.01 m/s/sqrt(Hz) and
  ``a_w |w| + b_w`` = 0.1|w| + 0.035 rad/s/sqrt(Hz): a lone robot's R_A reaches 3.73 in about 30 s,
  a few times faster than the time between encounters, which is the regime of Table 11.1 (mean R_A
  above R_A,lim, TCLA itself at R_A ~ 5);
- coop10 uses a gyro-aided heading, ``a_w |w| + b_w`` = 0.02|w| + 0.01 rad/s/sqrt(Hz) (our NXT gyro of
  models/sensors.py: white 0.02 rad/s at 20 Hz = 0.0045 rad/s/sqrt(Hz) plus a 0.005 rad/s residual
  bias, and a 2 % scale error).  Why: with coop5's encoder-level 0.1|w| + 0.035 a Braitenberg robot,
  which turns all the time, loses its heading within a 90-150 s no-contact gap (sigma_theta > 1 rad),
  its covariance grows ~t^3, the EKF linearisation fails (ECLA 0.2: RMSE 0.94 m, NEES 75) and the
  group's TP_y (0.155 -> 0.382 m^2) is 2-7x the thesis's Fig. 11.9 (0.0204 -> 0.1262).  With the gyro
  TP_y is 0.028 -> 0.166 m^2 (3 seeds), RMSE 0.33-0.60 m, NEES ~2 for R_A,lim >= 2;
- A_Ri = 0.9136 m^2 (Fig. 11.2) for R_A, so R_A,lim in {3.73, 5.6, 11.2} means 3sigma areas of
  3.4, 5.1, 10.2 m^2;
- network latency 20 ms (one step per hop), reply timeout 0.5 s, messages older than 1 s refused;
- coop5 trajectories share one period: segment length / speed = 60 s for every robot (speeds 0.13-0.16
  m/s), so the encounter pattern repeats each ~125-s cycle.  With equal segments the phases drifted a
  whole cycle in 20 min and a robot two lines from R1 could go minutes without a well-informed neighbour
  (last/second-quarter covariance ratio 1.55 at R_A,lim 5.6, 2.01 at 11.2; now, seed 1, <= 1.21 for
  TCLA and ECLA-KF, 0.82 for ECLA-CI; seeds 2/3 keep TCLA and ECLA-CI <= 1.10 but ECLA-KF reaches
  1.78-2.08).  Tried and rejected: lines 0.7 m apart (ratio 6.5), the new-neighbour event E4 (1.6-2.7).
- opportunistic exchange ``coop.opportunistic_fraction`` f (beyond Alg. 14 as written; built from the
  events of §1.3.5, new neighbour in D_r and R_A > R_A,lim with the limit lowered to f R_A,lim): a robot
  whose R_A exceeds f R_A,lim and that has a neighbour in D_r it has not exchanged with since that
  neighbour came into D_r initiates one exchange; any exchange with that neighbour marks the encounter,
  and the mark clears when it leaves D_r, so an encounter yields at most one such exchange (E2 exchanges
  above R_A,lim are unchanged).  f = 0 (the dataclass default, and coop10's) is the thesis's ECLA;
  coop5 uses f = 0.1.  Why: in ECLA-KF the seed-2/3 failures were a robot crossing its better-informed
  neighbour with R_A at 0.1-2.6 (just after an exchange), skipping it, and meeting it next ~60 s later
  with R_A ~ 15-38 (heading-driven growth ~t^3).  Measured on coop5, seeds 1/2/3, 20 min: f = 0.1 gives
  worst last/second-quarter ratio <= 1.25 for every variant (ECLA-KF 3.73: 1.20 / 1.01 / 1.15, was
  1.21 / 1.81 / 1.80), ECLA 3.73 at 1.81-1.96 % of TCLA's messages (was 0.86-0.92 %) with group P_x
  1.23-1.28x TCLA (was 1.85-2.98x).  Larger f leaves crossings skipped: f = 0.7 seed 2 ECLA 3.73 1.79;
  f = 0.5 and 0.25 pass ECLA 3.73 on seeds 2/3 (1.20 / 1.32, 0.96 / 1.21) but not ECLA 5.6 / 11.2 on
  seed 3 (1.79, R2: with f R_A,lim >= 1.4 it still skips R1).
  In coop10 (with its earlier encoder-level noise) f = 0.1 cost 2.2-3.2x the messages and did not
  improve the gap-driven worst quarter ratio, so coop10 keeps f = 0.

TCLA consistency (measured on coop5, see diagrams/coop5_linear.yaml).  Two defects were found and fixed:
the neighbour's range/bearing of us, measured at the message stamp t_k, was compared with t_{k+1} poses
(a (v_own - v_nb) dt bias, 15 mm at coop5's closing speed, fused at 20 Hz; ``systems.group.
align_neighbour_measurement``), and the single EKF step linearises (7.1) at a prior that can be 0.5-1.5 m
off after a long gap (mean NEES 576 after one update in a Monte-Carlo with a 0.5-m prior;
``coop.tcla_iterations`` > 1 relinearises, variant TCLA-IEKF).  What remains is the thesis's TCLA:
two limited robots exchanging at 20 Hz each treat the other's P as independent, so both covariances
collapse within ~2 s while their common-mode error (which relative measurements cannot see) stays.

``run_coop(scenario)`` builds and simulates the three-system diagram of :mod:`evloc_drake.systems.group`
and returns a :class:`CoopResult` with per-robot time-averaged P_x, 3sigma area ``9 pi sqrt(det P_xy)``,
messages (sent + received, principle 12), and the group row of Table 11.1 (averages over the limited
robots G_RL, message total over all robots).
"""
# (no "from __future__ import annotations": pydrake.yaml reads the dataclass field types)

import copy
import dataclasses
import json
import math
import sys
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from evloc_drake.scenarios.parallel import default_jobs, run_all
from evloc_drake.scenarios.config import (ConfigError, SweepConfig, Variant, _check_types, assign_overrides, check_fields, _parse_value,
                                          _scalar_ok, _type_error, load_typed, load_yaml, read_config_text)

# ---------------------------------------------------------------------------------------------------
# typed configuration
# ---------------------------------------------------------------------------------------------------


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
    a_v: float = 0.2                    # odometry v noise density: a_v |v| + b_v  [m/s/sqrt(Hz)]
    b_v: float = 0.01
    a_w: float = 0.1                    # w noise density: a_w |w| + b_w  [rad/s/sqrt(Hz)]
    b_w: float = 0.035
    q_p: List[float] = field(default_factory=lambda: [1e-6, 1e-6, 1e-6])   # pose process noise per s
    sigma_rho: float = 0.05             # m
    sigma_phi: float = 0.02             # rad
    P0: List[float] = field(default_factory=lambda: [1e-4, 1e-4, 1e-4])


@dataclass
class CoopNetwork:
    comm_range: float = 3.0             # C_r [m] (>= every D_r)
    latency: float = 0.02               # s, one way
    jitter: float = 0.0                 # s, half-normal scale of the extra delay
    loss: float = 0.0                   # probability a message is lost
    reply_timeout: float = 0.5          # s, a requester stops waiting for a neighbour
    max_age: float = 1.0                # s, older message stamps are refused as stale


@dataclass
class CoopMethod:
    method: str = "ecla"                # none | tcla | ecla
    fusion: str = "kf"                  # kf | ci  (ECLA relative update)
    ra_lim: float = 3.73                # R_A,lim
    robot_area: float = 0.9136          # A_Ri (Fig. 11.2)
    best_only: bool = True              # fuse only the best (lowest R_r) neighbour (ch. 11)
    max_score: float = 0.0              # discard neighbours with trace(R_r[xy]) above this (0 = off)
    use_requests: bool = True           # a responder whose event is active also fuses the request
    altruistic: bool = False            # principle 8
    altruistic_period: float = 1.0      # s between pushes to one neighbour
    min_request_interval: float = 0.0   # s between two exchanges a robot initiates (0 = thesis)
    new_neighbour_event: bool = False   # E4
    nd_min: int = 0                     # E5 (0 = off)
    # opportunistic exchange, f (0 = off, the thesis's Alg. 14): a neighbour in D_r not yet exchanged with
    # in this encounter, while R_A > f * R_A,lim, triggers one exchange; at most one per encounter.
    opportunistic_fraction: float = 0.0
    covariance_model: str = "consistent"  # consistent | thesis  (R_r of (7.7)-(7.9))
    gate: float = 0.0                   # per-row innovation gate (0 = off)
    tcla_iterations: int = 1            # TCLA: iterated-EKF relinearisations (1 = thesis EKF)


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
    "coop.fusion": ("kf", "ci"),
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
    "coop.opportunistic_fraction": (0.0, 1.0, True),
}
_ROBOT_RANGES = {"speed": (0.0, 0.4, True), "detection_range": (0.0, 1e3, True)}
_FAULT_KINDS = ("nan", "unknown_sender", "duplicate", "stale", "beyond_dr", "sensor_beyond_dr")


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
        if f.kind not in _FAULT_KINDS:
            raise ConfigError(f"faults[{i}].kind = {f.kind!r} is not allowed; allowed values: {', '.join(_FAULT_KINDS)}")
        for name in ("robot", "peer"):
            v = getattr(f, name)
            if not (1 <= v <= n):
                raise ConfigError(f"faults[{i}].{name} = {v!r} is out of range; allowed [1, {n}]")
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


def _override_key(item: str) -> str:
    return item.split("=", 1)[0].strip()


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
        out.append((label, apply_coop_overrides(exp.scenario, list(v.set) + extra)))
    return out


# ---------------------------------------------------------------------------------------------------
# diagram and run
# ---------------------------------------------------------------------------------------------------

def make_spec(sc: CoopScenario):
    from evloc_drake.systems.group import GroupSpec
    R = sc.robots
    N = len(R)
    b = sc.behaviour
    return GroupSpec(
        x0=np.array([r.x0 for r in R], dtype=float),
        advanced=np.array([r.advanced for r in R]),
        detection_range=np.array([r.detection_range or sc.detection_range for r in R]),
        arena=sc.arena, Ts=sc.Ts, seed=sc.seed, behaviour=b.kind,
        goals=np.array([r.goal for r in R], dtype=float) if b.kind == "linear" else None,
        speed=np.array([r.speed or b.speed for r in R]),
        braitenberg=dict(sensor_range=b.sensor_range, gain=b.gain, w_max=b.w_max, body_radius=b.body_radius,
                         wander_sigma=b.wander_sigma, wander_tau=b.wander_tau),
        a_v=sc.noise.a_v, b_v=sc.noise.b_v, a_w=sc.noise.a_w, b_w=sc.noise.b_w, q_p=tuple(sc.noise.q_p),
        sigma_rho=sc.noise.sigma_rho, sigma_phi=sc.noise.sigma_phi, P0=tuple(sc.noise.P0),
        comm_range=sc.network.comm_range, latency=sc.network.latency, jitter=sc.network.jitter,
        loss=sc.network.loss, reply_timeout=sc.network.reply_timeout, max_age=sc.network.max_age,
        dropout=np.array([r.dropout_time if r.dropout_time >= 0 else np.inf for r in R]),
        method=sc.coop.method, fusion=sc.coop.fusion, ra_lim=sc.coop.ra_lim, robot_area=sc.coop.robot_area,
        best_only=sc.coop.best_only, max_score=sc.coop.max_score or math.inf,
        use_requests=sc.coop.use_requests, altruistic=sc.coop.altruistic,
        altruistic_period=sc.coop.altruistic_period, min_request_interval=sc.coop.min_request_interval,
        new_neighbour_event=sc.coop.new_neighbour_event, nd_min=sc.coop.nd_min,
        opportunistic_fraction=sc.coop.opportunistic_fraction,
        covariance_model=sc.coop.covariance_model, gate=sc.coop.gate or math.inf,
        tcla_iterations=sc.coop.tcla_iterations,
        faults=[(f.t, f.kind, f.robot - 1, f.peer - 1) for f in sc.faults])


def build_coop_diagram(sc: CoopScenario, keep_entries: bool = True):
    """The diagram: GroupPlant -> CooperativeEstimators <-> Network, with C++ log sinks.
    Returns ``(diagram, parts)`` with parts = dict(plant, estimators, network, loggers)."""
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import LogVectorOutput
    from evloc_drake.systems.group import CooperativeEstimators, GroupPlant, Network
    spec = make_spec(sc)
    b = DiagramBuilder()
    plant = b.AddSystem(GroupPlant(spec))
    est = b.AddSystem(CooperativeEstimators(spec))
    net = b.AddSystem(Network(spec, keep_entries=keep_entries))
    b.Connect(plant.GetOutputPort("state"), est.GetInputPort("true_state"))
    b.Connect(plant.GetOutputPort("odometry"), est.GetInputPort("odometry"))
    b.Connect(plant.GetOutputPort("detections"), est.GetInputPort("detections"))
    b.Connect(net.GetOutputPort("inbox"), est.GetInputPort("inbox"))
    b.Connect(est.GetOutputPort("outbox"), net.GetInputPort("outbox"))
    b.Connect(plant.GetOutputPort("pose"), net.GetInputPort("true_pose"))
    lp = sc.log_period
    loggers = dict(est=LogVectorOutput(est.GetOutputPort("estimate"), b, lp),
                   cov=LogVectorOutput(est.GetOutputPort("covariance"), b, lp),
                   truth=LogVectorOutput(plant.GetOutputPort("pose"), b, lp))
    diagram = b.Build()
    return diagram, dict(plant=plant, estimators=est, network=net, loggers=loggers, spec=spec)


@dataclass
class CoopResult:
    label: str
    scenario: CoopScenario
    t: np.ndarray                       # (K,)
    est: np.ndarray                     # (K, N, 3)
    P: np.ndarray                       # (K, N, 3, 3)
    truth: np.ndarray                   # (K, N, 3)
    advanced: np.ndarray                # (N,) bool
    detection_range: np.ndarray         # (N,)
    sent: np.ndarray                    # (N,)
    received: np.ndarray                # (N,)
    bytes_sent: np.ndarray              # (N,)
    lost: int
    lost_by_reason: Dict[str, int]
    stats: Dict[str, np.ndarray]        # STAT_FIELDS -> (N,)
    contacts: np.ndarray                # (N,) wall contacts
    wall_time: float
    steps: int
    entries: Optional[np.ndarray] = None  # (M, 6): t, robot, rx(1)/tx(0), peer, kind, nbytes

    @property
    def N(self) -> int:
        return int(self.est.shape[1])

    @property
    def messages(self) -> np.ndarray:
        """Per robot, sent + received (thesis count)."""
        return self.sent + self.received

    @property
    def total_messages(self) -> int:
        return int(self.messages.sum())

    @property
    def limited(self) -> np.ndarray:
        return ~self.advanced

    def Px_mean(self) -> np.ndarray:
        return self.P[:, :, 0, 0].mean(axis=0)

    def Py_mean(self) -> np.ndarray:
        return self.P[:, :, 1, 1].mean(axis=0)

    def area(self) -> np.ndarray:
        """3sigma ellipse area 9 pi sqrt(det P_xy), (K, N)."""
        P = self.P
        det = P[:, :, 0, 0] * P[:, :, 1, 1] - P[:, :, 0, 1] * P[:, :, 1, 0]
        return 9.0 * math.pi * np.sqrt(np.maximum(det, 0.0))

    def area_mean(self) -> np.ndarray:
        return self.area().mean(axis=0)

    def position_rmse(self) -> np.ndarray:
        e = np.hypot(self.est[..., 0] - self.truth[..., 0], self.est[..., 1] - self.truth[..., 1])
        return np.sqrt(np.mean(e * e, axis=0))

    def nees(self) -> np.ndarray:
        """Mean 2-D position NEES per robot (2 for a consistent filter; nan for G_RA)."""
        e = self.est[..., :2] - self.truth[..., :2]
        P = self.P
        det = P[:, :, 0, 0] * P[:, :, 1, 1] - P[:, :, 0, 1] ** 2
        q = (P[:, :, 1, 1] * e[..., 0] ** 2 - 2 * P[:, :, 0, 1] * e[..., 0] * e[..., 1]
             + P[:, :, 0, 0] * e[..., 1] ** 2)
        out = np.full(self.N, np.nan)
        for i in range(self.N):
            ok = det[:, i] > 1e-12
            if ok.any():
                out[i] = float(np.mean(q[ok, i] / det[ok, i]))
        return out

    def trace_xy(self) -> np.ndarray:
        """trace(P_xy) per sample and robot, (K, N) [m^2]."""
        return self.P[:, :, 0, 0] + self.P[:, :, 1, 1]

    def quarter_trace(self, reduce=np.mean) -> np.ndarray:
        """``reduce`` (mean, max, min) of trace(P_xy) over each quarter of the run, (4, N) [m^2]."""
        tr = self.trace_xy()
        K = len(self.t)
        return np.array([reduce(tr[q * K // 4:(q + 1) * K // 4], axis=0) for q in range(4)])

    def quarter_means(self) -> np.ndarray:
        """Mean of trace(P_xy) over each quarter of the run, (4, N) [m^2]."""
        return self.quarter_trace(np.mean)

    def quarter_ratio(self) -> np.ndarray:
        """Mean of trace(P_xy) over the last quarter / over the second quarter, per robot (nan for G_RA)."""
        qm = self.quarter_means()
        q2, q4 = qm[1], qm[3]
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(q2 > 0, q4 / q2, np.nan)
        r[self.advanced] = np.nan
        return r

    def group(self) -> dict:
        """Table 11.1 group row: averages over G_RL, message total over all robots; plus TP_y (Fig. 11.9)."""
        L = self.limited
        return dict(Px=float(self.Px_mean()[L].mean()), area=float(self.area_mean()[L].mean()),
                    messages=self.total_messages, TPy=float(self.Py_mean()[L].mean()),
                    bytes=int(self.bytes_sent.sum()), rmse=float(np.sqrt(np.mean(self.position_rmse()[L] ** 2))),
                    nees=float(np.nanmean(self.nees()[L])), max_quarter_ratio=float(np.nanmax(self.quarter_ratio())),
                    refused=int(self.stats["validator_refused"].sum() + self.stats["sensor_refused"].sum()))

    def summary(self) -> dict:
        """JSON-able summary (per robot and group)."""
        return dict(label=self.label, duration=self.scenario.duration, wall_time=self.wall_time,
                    steps=self.steps, group=self.group(),
                    robots=[dict(robot=i + 1, advanced=bool(self.advanced[i]), Px=float(self.Px_mean()[i]),
                                 area=float(self.area_mean()[i]), messages=int(self.messages[i]),
                                 sent=int(self.sent[i]), received=int(self.received[i]),
                                 bytes_sent=int(self.bytes_sent[i]), rmse=float(self.position_rmse()[i]),
                                 nees=float(self.nees()[i]), quarter_ratio=float(self.quarter_ratio()[i]),
                                 updates=int(self.stats["updates"][i]), contacts=int(self.contacts[i]),
                                 **{k: int(v[i]) for k, v in self.stats.items() if k.startswith("refused")
                                    or k in ("sensor_refused", "validator_refused", "timeouts")})
                            for i in range(self.N)],
                    lost=self.lost, lost_by_reason=self.lost_by_reason)


def run_coop(config: CoopScenario, label: Optional[str] = None, keep_entries: bool = False) -> CoopResult:
    """Simulate one coop scenario (deterministic in ``config.seed``)."""
    from pydrake.systems.analysis import Simulator
    from evloc_drake.systems.group import STAT_FIELDS
    sc = validate_coop(copy.deepcopy(config))
    diagram, parts = build_coop_diagram(sc, keep_entries=keep_entries)
    sim = Simulator(diagram)
    t0 = time.perf_counter()
    sim.Initialize()
    sim.AdvanceTo(sc.duration)
    wall = time.perf_counter() - t0
    ctx = sim.get_context()
    N = len(sc.robots)
    lg = parts["loggers"]

    def data(name):
        log = lg[name].FindLog(ctx)
        return log.sample_times().copy(), log.data().T.copy()

    t, est = data("est")
    _, cov = data("cov")
    _, truth = data("truth")
    net = parts["network"]
    est_sys = parts["estimators"]
    stats = est_sys.GetOutputPort("stats").Eval(est_sys.GetMyContextFromRoot(ctx)).reshape(N, len(STAT_FIELDS))
    plant = parts["plant"]
    contacts = plant.GetOutputPort("contacts").Eval(plant.GetMyContextFromRoot(ctx))
    log = net.log
    entries = None
    if keep_entries:
        entries = np.array([(e.t, e.robot, 1 if e.direction == "rx" else 0, e.peer, e.kind, e.nbytes)
                            for e in log.entries], dtype=float).reshape(-1, 6)
    spec = parts["spec"]
    return CoopResult(
        label=label or sc.name, scenario=sc, t=t, est=est.reshape(-1, N, 3), P=cov.reshape(-1, N, 3, 3),
        truth=truth.reshape(-1, N, 3), advanced=spec.advanced.copy(), detection_range=spec.detection_range.copy(),
        sent=np.array([log.sent[i] for i in range(N)]), received=np.array([log.received[i] for i in range(N)]),
        bytes_sent=np.array([log.bytes_sent[i] for i in range(N)]), lost=int(log.lost),
        lost_by_reason=dict(net.lost_by_reason), stats={k: stats[:, i].copy() for i, k in enumerate(STAT_FIELDS)},
        contacts=np.asarray(contacts).copy(), wall_time=wall, steps=int(round(sc.duration / sc.Ts)),
        entries=entries)


# ---------------------------------------------------------------------------------------------------
# tables
# ---------------------------------------------------------------------------------------------------

def format_coop_table(result, others: Sequence = ()) -> str:
    """Table 11.1 layout: per robot time-averaged P_x, 3sigma area, messages; the G_R row (averages over
    the limited robots, message total over all).  ``result`` may be one CoopResult or a list; the
    variants are printed side by side (four per block)."""
    results = list(result) if isinstance(result, (list, tuple)) else [result]
    results += list(others)
    blocks = []
    for b0 in range(0, len(results), 4):
        rs = results[b0:b0 + 4]
        w = 30
        head = f"{'R_i':>5} " + "".join(f"{r.label[:w]:^{w}}" for r in rs)
        sub = f"{'':>5} " + "".join(f"{'P_x':>9}{'A_ellip':>10}{'Msgs':>9}  " for _ in rs)
        lines = [head, sub, "-" * len(sub)]
        N = rs[0].N
        for i in range(N):
            row = f"{i + 1:>4}{'*' if rs[0].advanced[i] else ' '} "
            for r in rs:
                row += f"{r.Px_mean()[i]:9.4f}{r.area_mean()[i]:10.4f}{int(r.messages[i]):9d}  "
            lines.append(row)
        row = f"{'G_R':>5} "
        for r in rs:
            g = r.group()
            row += f"{g['Px']:9.4f}{g['area']:10.4f}{g['messages']:9d}  "
        lines += ["-" * len(sub), row]
        blocks.append("\n".join(lines))
    note = "(* = advanced robot G_RA; P_x in m^2, A_ellip = 9 pi sqrt(det P_xy) in m^2; G_R row: P_x and " \
           "A_ellip averaged over the limited robots, messages (sent + received) summed over all)"
    return "\n\n".join(blocks) + "\n" + note


def compare_lines(results, reference: str) -> List[str]:
    """Messages and covariance of each variant relative to the reference, and the boundedness check."""
    ref = next((r for r in results if r.label == reference), None)
    lines = []
    for r in results:
        g = r.group()
        s = (f"{r.label}: T.M. = {g['messages']}, group P_x = {g['Px']:.4f}, TP_y = {g['TPy']:.4f}, "
             f"RMSE = {g['rmse']:.3f} m, NEES = {g['nees']:.2f}, max last/second-quarter = "
             f"{g['max_quarter_ratio']:.2f}, refused = {g['refused']}, {r.wall_time:.1f} s wall")
        if ref is not None and r is not ref:
            gr = ref.group()
            s += (f"; vs {reference}: messages {100.0 * g['messages'] / max(gr['messages'], 1):.2f} %, "
                  f"P_x x{g['Px'] / gr['Px']:.2f}")
        lines.append(s)
    return lines


# ---------------------------------------------------------------------------------------------------
# plots
# ---------------------------------------------------------------------------------------------------

def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_covariance(results, path, max_time=None):
    """All robots' P_x over time, one panel per variant."""
    plt = _plt()
    results = list(results)
    fig, axes = plt.subplots(len(results), 1, figsize=(10, 2.6 * len(results)), squeeze=False, sharex=True)
    for ax, r in zip(axes[:, 0], results):
        sel = slice(None) if max_time is None else r.t <= max_time
        for i in range(r.N):
            ax.plot(r.t[sel], r.P[sel, i, 0, 0], lw=0.7, label=f"R{i + 1}" + ("*" if r.advanced[i] else ""))
        ax.set_ylabel("P_x [m^2]")
        ax.set_title(f"{r.label}  (T.M. = {r.total_messages})", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(ncol=min(10, results[0].N), fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_topview(result, path, times=None):
    """Top view of the arena at chosen instants: robots (index, heading line), D_r circles and the 3sigma
    area drawn as a dark disc of equal area (thesis Figs. 8.7/8.8)."""
    plt = _plt()
    from matplotlib.patches import Circle, Rectangle
    r = result
    times = [t for t in (times if times is not None else r.scenario.snapshot_times) if t <= r.t[-1]] or [r.t[-1]]
    L = r.scenario.arena
    fig, axes = plt.subplots(1, len(times), figsize=(4.2 * len(times), 4.9), squeeze=False)
    A = r.area()
    for ax, tq in zip(axes[0], times):
        k = int(np.clip(np.searchsorted(r.t, tq), 0, len(r.t) - 1))
        ax.add_patch(Rectangle((0, 0), L, L, fill=False, lw=2, color="k"))
        for i in range(r.N):
            x, y, th = r.truth[k, i]
            ax.add_patch(Circle((x, y), math.sqrt(A[k, i] / math.pi), color="0.25", alpha=0.6, lw=0))
            ax.add_patch(Circle((x, y), r.detection_range[i], fill=False, lw=0.6, color="tab:blue"))
            ax.add_patch(Circle((x, y), 0.15, color="gold" if r.advanced[i] else "0.85", ec="k", lw=0.5))
            ax.plot([x, x + 0.3 * math.cos(th)], [y, y + 0.3 * math.sin(th)], color="w", lw=1.2)
            ax.text(x, y, str(i + 1), ha="center", va="center", fontsize=6)
        ax.set_xlim(-0.3, L + 0.3)
        ax.set_ylim(-0.3, L + 0.3)
        ax.set_aspect("equal")
        ax.set_title(f"{r.label}, t = {r.t[k]:.0f} s", fontsize=9)
        ax.set_xlabel("x [m]")
    axes[0][0].set_ylabel("y [m]")
    from matplotlib.lines import Line2D
    handles = [Line2D([], [], marker="o", ls="", mfc="gold", mec="k", label="advanced (G_RA)"),
               Line2D([], [], marker="o", ls="", mfc="0.85", mec="k", label="limited (G_RL)"),
               Line2D([], [], marker="o", ls="", mfc="none", mec="tab:blue", label="D_r"),
               Line2D([], [], marker="o", ls="", mfc="0.25", mec="none", alpha=0.6, label="3σ area (equal-area disc)")]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_tradeoff(table, path):
    """Fig. 11.9: total mean covariance TP_y and total messages against R_A,lim, and TP_y vs T.M."""
    plt = _plt()
    v = np.array(table["values"])
    c = np.array(table["cov_mean"])
    cs = np.array(table["cov_std"])
    m = np.array(table["msgs_mean"])
    ms = np.array(table["msgs_std"])
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    a1.errorbar(v, c, yerr=cs, color="tab:red", marker="o", capsize=3)
    a1.set_xlabel(table["param"])
    a1.set_ylabel("TP_y [m^2]", color="tab:red")
    a1b = a1.twinx()
    a1b.errorbar(v, m, yerr=ms, color="tab:blue", marker="s", capsize=3)
    a1b.set_ylabel("total messages T.M.", color="tab:blue")
    a1.grid(alpha=0.3)
    a2.errorbar(m, c, xerr=ms, yerr=cs, marker="o", capsize=3)
    for vi, mi, ci in zip(v, m, c):
        a2.annotate(f"{vi:g}", (mi, ci), textcoords="offset points", xytext=(4, 4), fontsize=7)
    a2.set_xlabel("total messages T.M.")
    a2.set_ylabel("total mean covariance TP_y [m^2]")
    a2.grid(alpha=0.3)
    fig.suptitle("accuracy-bandwidth trade-off (thesis Fig. 11.9)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------------
# CLI entry points (evloc run / evloc sweep dispatch here for kind: coop)
# ---------------------------------------------------------------------------------------------------

def _run_item(args):
    label, sc = args
    return run_coop(sc, label=label)


def _map(items, jobs):
    return run_all(_run_item, items, jobs, label=lambda item: str(item[0]))


def run_coop_file(path, overrides=None, out_dir="out", jobs=0) -> int:
    """``evloc run`` for a coop diagram: every variant, Table 11.1, comparisons, PNGs, results.json."""
    exp = load_coop_experiment(path)
    runs = coop_variants(exp, overrides)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs = default_jobs(jobs)
    print(f"{exp.title or exp.scenario.name}: {len(runs)} run(s) of {runs[0][1].duration:g} s, "
          f"{len(runs[0][1].robots)} robots, {jobs} process(es)", file=sys.stderr)
    results = _map(runs, jobs)
    print(exp.title)
    print(format_coop_table(results))
    print()
    # the variants in file order; a label may carry the caller's overrides (coop_variants)
    variant_sets = [list(v.set) for v in exp.variants] or [[]]
    reference = next((label for (label, _), v in zip(runs, exp.variants) if v.label == exp.reference),
                     exp.reference)
    for line in compare_lines(results, reference):
        print(line)
    plot_covariance(results, out / "coop_covariance.png")
    if runs[0][1].duration > 180.0:
        plot_covariance(results, out / "coop_covariance_first_3min.png", max_time=180.0)
    for r in results:
        safe = "".join(ch if ch.isalnum() else "_" for ch in r.label)
        plot_topview(r, out / f"coop_topview_{safe}.png")
    summaries = [dict(r.summary(), variant_set=vs, extra_overrides=list(overrides or []))
                 for r, vs in zip(results, variant_sets)]
    (out / "coop_results.json").write_text(json.dumps(summaries, indent=1))
    print(f"plots and coop_results.json written to {out}/")
    return 0


def _sweep_item(args):
    label, value, seed, sc = args
    r = run_coop(sc, label=label)
    g = r.group()
    return dict(label=label, value=value, seed=seed, TPy=g["TPy"], Px=g["Px"], messages=g["messages"],
                max_quarter_ratio=g["max_quarter_ratio"], nees=g["nees"], rmse=g["rmse"], wall=r.wall_time,
                quarter_means=r.quarter_means()[:, r.limited].tolist())


def sweep_items(exp: CoopExperiment, param, values, seeds, overrides=None):
    items = []
    for v in values:
        for s in range(seeds):
            sc = apply_coop_overrides(exp.scenario, list(overrides or []) +
                                      [f"{param}={v}", f"seed={exp.scenario.seed + s}"])
            items.append((f"{param}={v:g}", float(v), exp.scenario.seed + s, sc))
    return items


def _spearman(a, b):
    a = np.argsort(np.argsort(a)).astype(float)
    b = np.argsort(np.argsort(b)).astype(float)
    if a.std() == 0 or b.std() == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def ensemble_quarter_ratio(quarter_means) -> np.ndarray:
    """Per robot, E[mean trace P_xy over the last quarter] / E[... over the second quarter], E over runs
    (seeds) of one configuration; ``quarter_means`` is a list of (4, N) arrays (:meth:`CoopResult.
    quarter_means`).  A covariance that diverges grows in expectation; one that is bounded by recurring
    encounters has a stationary expectation, whatever the length of one run's longest gap."""
    qm = np.asarray(quarter_means, dtype=float)        # (runs, 4, N)
    return qm[:, 3].mean(axis=0) / qm[:, 1].mean(axis=0)


def sweep_table(param, values, seeds, rows) -> dict:
    by = {}
    for r in rows:
        by.setdefault(r["value"], []).append(r)
    cm, cs, mm, ms, qr, er = [], [], [], [], [], []
    lines = []
    head = (f"{param:>14}  {'TP_y m^2':>9}  {'sd':>7}  {'T.M.':>9}  {'sd':>8}  {'max q4/q2':>9}  "
            f"{'E q4/E q2':>9}  {'NEES':>6}")
    for v in values:
        rs = by[float(v)]
        c = np.array([r["TPy"] for r in rs])
        m = np.array([r["messages"] for r in rs], dtype=float)
        q = max(r["max_quarter_ratio"] for r in rs)
        e = ensemble_quarter_ratio([r["quarter_means"] for r in rs]).max()
        cm.append(float(c.mean())); cs.append(float(c.std())); mm.append(float(m.mean())); ms.append(float(m.std()))
        qr.append(float(q)); er.append(float(e))
        lines.append(f"{v:>14g}  {c.mean():9.4f}  {c.std():7.4f}  {m.mean():9.0f}  {m.std():8.0f}  {q:9.2f}  "
                     f"{e:9.2f}  {np.mean([r['nees'] for r in rs]):6.2f}")
    mono_m = bool(np.all(np.diff(mm) <= 0))
    mono_c = bool(np.all(np.diff(cm) >= 0))
    text = "\n".join([head, "-" * len(head)] + lines)
    text += (f"\nmessages fall monotonically with {param}: {mono_m}; covariance rises monotonically: {mono_c}"
             f"; Spearman (value, T.M.) = {_spearman(values, mm):.3f}, (value, TP_y) = {_spearman(values, cm):.3f}")
    return dict(param=param, values=[float(v) for v in values], seeds=seeds, cov_mean=cm, cov_std=cs,
                msgs_mean=mm, msgs_std=ms, max_quarter_ratio=qr, ensemble_quarter_ratio=er, monotone_messages=mono_m,
                monotone_covariance=mono_c, text=text, rows=rows)


def sweep_coop_file(path, param=None, values=None, seeds=None, overrides=None, out_dir="out", jobs=0,
                    scheduler=None) -> int:
    """``evloc sweep`` for a coop diagram: (value x seed) runs in processes or on a Dask cluster;
    prints the trade-off table, writes coop_tradeoff.png (Fig. 11.9) and coop_sweep.json."""
    exp = load_coop_experiment(path)
    param = param or exp.sweep.param
    values = list(values or exp.sweep.values)
    seeds = int(seeds or exp.sweep.seeds or 1)
    if not param or not values:
        raise ConfigError("sweep needs --param and --values (or a sweep: section in the diagram file)")
    items = sweep_items(exp, param, values, seeds, overrides)
    print(f"coop sweep {param} over {len(values)} values x {seeds} seeds = {len(items)} runs", file=sys.stderr)
    rows = run_all(_sweep_item, items, jobs, scheduler, label=lambda item: str(item[0]))
    table = sweep_table(param, values, seeds, rows)
    print(exp.title)
    print(table["text"])
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plot_tradeoff(table, out / "coop_tradeoff.png")
    (out / "coop_sweep.json").write_text(json.dumps({k: v for k, v in table.items() if k != "text"}, indent=1))
    print(f"plot written to {out}/coop_tradeoff.png")
    return 0
