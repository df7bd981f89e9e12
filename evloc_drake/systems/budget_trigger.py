"""The budget trigger (``trigger.kind: budget``): the ellipse event R_A > R_A,lim with R_A,lim adapted
online so the queries meet a budget (:mod:`evloc_drake.estimation.budget` has the controller).

One config dataclass (:class:`BudgetEvent`), one system (:class:`BudgetTrigger`), one registration.
"""
import math
from dataclasses import dataclass, replace

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from evloc_drake.estimation import events
from evloc_drake.estimation.budget import BudgetController, queries_per_min
from evloc_drake.systems.ports import FILTER_STATS, POSE_VELOCITY
from evloc_drake.systems.link import REPLY_BYTES, REQUEST_BYTES
from evloc_drake.systems.triggers import RequestGates, TriggerKind, register_trigger
from evloc_drake.validation import ConfigError

__all__ = ["BudgetEvent", "BudgetTrigger", "QUERY_BYTES", "check_budget", "resolve_turn_sigma"]

#: bytes one query costs on the link: the request and its reply (systems.link's message format)
QUERY_BYTES = float(REQUEST_BYTES + REPLY_BYTES)


@dataclass
class BudgetEvent(RequestGates):
    """R_A > R_A,lim with R_A,lim adapted to a budget: ``budget_per_min`` queries per minute, or
    ``budget_bytes_per_s`` bytes per second of link traffic at ``query_bytes`` per query (request + reply;
    0 = the link's format, :data:`QUERY_BYTES`). Set exactly one budget. ``ra_lim`` is the first R_A,lim
    (with ``start_due``, the default, only the limit until an R_A is seen: the first query is sent when due,
    half an interval in); ``measure_growth`` makes the look-ahead use each cycle's measured R_A growth
    exponent instead of the prior 1.5; ``start_due`` (on), ``decreasing_step`` and ``late_band`` (off) are
    the controller's options of the same names (:class:`~evloc_drake.estimation.budget.BudgetController`).
    ``turn_guard`` (on by default) holds a due query while the robot turns (its yaw rate times its round
    trip above ``turn_sigma`` rad), for at most a quarter turn. ``turn_sigma = 0`` (the default) is the
    scenario's global sensor's heading sigma (:func:`resolve_turn_sigma`, from the sensor kind's
    ``heading_sigma`` hook: ``sensors.camera_noise_theta`` for the camera, the GPS's heading sigma at its
    reference satellite count for the GPS); left unresolved (no scenario), the guard is off."""
    kind: str = "budget"
    budget_per_min: float = 0.0
    budget_bytes_per_s: float = 0.0
    query_bytes: float = 0.0
    ra_lim: float = 0.5
    measure_growth: bool = False
    start_due: bool = True
    decreasing_step: bool = False
    late_band: float = 0.0
    turn_guard: bool = True
    turn_sigma: float = 0.0

    @property
    def bytes_per_query(self) -> float:
        return self.query_bytes if self.query_bytes > 0 else QUERY_BYTES

    @property
    def queries_per_min(self) -> float:
        return queries_per_min(self.budget_per_min, self.budget_bytes_per_s, self.bytes_per_query)


def check_budget(config: BudgetEvent, Ts: float) -> None:
    """ConfigError (one line) for a budget that is unset, set twice, not finite, <= 0 or above one query
    per step."""
    for name in ("budget_per_min", "budget_bytes_per_s", "query_bytes", "ra_lim", "late_band", "turn_sigma"):
        v = getattr(config, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"trigger.{name} = {v!r} is not allowed: expected a finite number")
        positive = name == "ra_lim"
        if v < 0 or (positive and v == 0):
            allowed = ("> 0" if positive else
                       "> 0, or 0 to leave it unset (exactly one of budget_per_min and budget_bytes_per_s is set)"
                       if name.startswith("budget_") else ">= 0")
            raise ConfigError(f"trigger.{name} = {v!r} is out of range; allowed {allowed}")
    per_min, per_s = config.budget_per_min, config.budget_bytes_per_s
    if per_min > 0 and per_s > 0:
        raise ConfigError("trigger.kind=budget: set one of trigger.budget_per_min and trigger.budget_bytes_per_s, "
                          f"not both (got {per_min!r} and {per_s!r})")
    if per_min == 0 and per_s == 0:
        raise ConfigError("trigger.kind=budget needs a budget > 0: trigger.budget_per_min (queries per minute) "
                          "or trigger.budget_bytes_per_s")
    q = config.queries_per_min
    if q * Ts / 60.0 > 1.0 + 1e-12:
        what = (f"trigger.budget_per_min = {per_min!r}" if per_min > 0 else
                f"trigger.budget_bytes_per_s = {per_s!r} ({q:g} queries per minute at {config.bytes_per_query:g} B)")
        raise ConfigError(f"{what} is more than one query per step (Ts = {Ts:g} s: at most {60.0 / Ts:g} per minute)")


#: the least turn sigma [rad]: a heading sigma of 0 (a noise-free sensor) holds a query in any measurable turn
MIN_TURN_SIGMA = 1e-6


def resolve_turn_sigma(config: BudgetEvent, heading_sigma) -> BudgetEvent:
    """``config`` with an automatic ``turn_sigma`` (0) set to the global sensor's heading sigma [rad]:
    the stale heading |omega| d is compared with the error the fix's heading has anyway. ``heading_sigma``
    None: the fix carries no heading (a GPS without yaw, the CAN reply's "no heading": the correction leaves
    the heading alone, so a fix in a turn has no stale heading to avoid) and the guard is off. A
    ``turn_sigma`` > 0 set by the user is kept."""
    if config.turn_sigma > 0:
        return config
    if heading_sigma is None or not math.isfinite(heading_sigma):
        return replace(config, turn_guard=False)
    return replace(config, turn_sigma=max(float(heading_sigma), MIN_TURN_SIGMA))


class BudgetTrigger(LeafSystem):
    """The ellipse event with an adapted limit. Inputs ``pose_covariance`` (9), ``stats``
    (:data:`~.ports.FILTER_STATS`: its ``last_seq`` counts the replies the filter has seen, each a spent
    query) and ``pose_velocity`` (:data:`~.ports.POSE_VELOCITY`: the heading estimate, for the turn
    guard); outputs ``request``, ``ra`` (R_A) and ``ra_lim`` (the limit now). The controller's state is
    discrete state updated every ``Ts``; the outputs are the same pure function of it and the inputs."""

    def __init__(self, robot_area: float, controller: BudgetController, Ts: float = 0.05):
        super().__init__()
        if not robot_area > 0:
            raise ValueError(f"robot_area = {robot_area!r} must be > 0")
        self.robot_area = float(robot_area)
        self.controller = controller
        self._P = self.DeclareVectorInputPort("pose_covariance", 9)
        self._stats = self.DeclareVectorInputPort("stats", FILTER_STATS.size)
        self._pose = self.DeclareVectorInputPort("pose_velocity", POSE_VELOCITY.size)
        self._s = self.DeclareDiscreteState(BasicVector(controller.initial_state()))
        self.DeclarePeriodicDiscreteUpdateEvent(float(Ts), 0.0, self._update)
        self.DeclareVectorOutputPort("request", 1, lambda c, out: out.SetAtIndex(0, float(self._step(c)[0])))
        self.DeclareVectorOutputPort("ra", 1, lambda c, out: out.SetAtIndex(0, self._ra(c)))
        self.DeclareVectorOutputPort("ra_lim", 1, lambda c, out: out.SetAtIndex(0, self._step(c)[1]))

    def _ra(self, context):
        p = self._P.Eval(context)
        return events.area_ratio(np.array([[p[0], p[1]], [p[3], p[4]]]), self.robot_area)

    def _step(self, context):
        return self.controller.step(context.get_discrete_state(self._s).get_value(), context.get_time(),
                                    self._ra(context), self._stats.Eval(context)[FILTER_STATS.last_seq],
                                    self._pose.Eval(context)[POSE_VELOCITY.theta])

    def _update(self, context, discrete_state):
        discrete_state.get_mutable_vector(self._s).SetFromVector(self._step(context)[2])


def _make(config: BudgetEvent, robot_area: float, Ts: float) -> BudgetTrigger:
    """The system; an automatic ``turn_sigma`` (0) not resolved from a scenario (:func:`resolve_turn_sigma`)
    turns the guard off: there is no sensor's heading sigma to compare with."""
    check_budget(config, Ts)
    guard = dict(turn_guard=bool(config.turn_guard), turn_sigma=float(config.turn_sigma))
    if not config.turn_sigma > 0:
        guard = dict(turn_guard=False)
    return BudgetTrigger(robot_area, BudgetController(config.queries_per_min, ra_lim0=config.ra_lim,
                                                      measure_growth=bool(config.measure_growth),
                                                      start_due=bool(config.start_due),
                                                      decreasing_step=bool(config.decreasing_step),
                                                      late_band=float(config.late_band), **guard),
                         Ts)


register_trigger(TriggerKind("budget", BudgetEvent, _make, check=check_budget))
