"""Event triggers as Drake systems: when should the robot ask for a global correction?

Each trigger outputs ``request`` (1-vector, 1.0 = ask now). Stateless triggers compute it directly from
their inputs. The request gates after a trigger (:class:`GpsGate`, :class:`AbruptMotionInhibit`) are
:class:`CountingGate` systems: they count in discrete state the time they were closed and held a request,
and the abrupt-motion gate keeps its hold-off clock there too. The math is in
:mod:`evloc_drake.estimation.events`.

Configuration: one dataclass per trigger kind (:class:`EllipseEvent`, :class:`TraceEvent`,
:class:`PeriodicEvent`, :class:`NoEvent`), each with its ``kind`` and the request gates every trigger
shares (:class:`RequestGates`). A scenario's ``trigger`` is a union of them (YAML ``{kind: ellipse,
ra_lim: 0.5}`` or ``!PeriodicEvent {period: 1.0}``). :data:`TRIGGERS` maps each kind to its dataclass and
the function that builds its system; :func:`make_trigger` is the one apply function. A new trigger is one
config dataclass, one system, one :func:`register_trigger` call. Its inputs are connected by name to the
filter's outputs of the same name (``pose_covariance``, ``estimate``, ``stats``, ...).
"""

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable, Dict, Optional, Union

import numpy as np
from pydrake.systems.framework import LeafSystem

from evloc_drake.estimation import events
from evloc_drake.registry import Registry

__all__ = ["RequestGates", "EllipseEvent", "TraceEvent", "PeriodicEvent", "NoEvent", "TriggerUnion",
           "TriggerKind", "TRIGGERS", "register_trigger", "get_trigger", "make_trigger", "trigger_config",
           "PeriodicTrigger", "EllipseAreaTrigger", "TraceTrigger", "NeverTrigger", "CountingGate", "GpsGate",
           "AbruptMotionInhibit", "TriggerLogic", "AndTrigger", "OrTrigger"]


# ============================================================================ configuration

@dataclass
class RequestGates:
    """Gates every trigger's request passes (the builder adds them after the event)."""
    abrupt_motion: Optional[bool] = None   # inhibit while |PID error| > threshold, then hold off;
    #                                        None: from the scenario's profile (thesis: on, default: off)
    abrupt_threshold: float = 2.0
    abrupt_holdoff: float = 1.0         # s
    n_sat_min: int = 6                  # GPS gate N_sat > N_sat,min (outdoor)


@dataclass
class EllipseEvent(RequestGates):
    """The normalised 3-sigma ellipse event R_A > R_A,lim (6.6)-(6.7)."""
    kind: str = "ellipse"
    ra_lim: float = 0.5


@dataclass
class TraceEvent(RequestGates):
    """tr(P_p) > trace_lim (6.1), m^2."""
    kind: str = "trace"
    trace_lim: float = 0.01


@dataclass
class PeriodicEvent(RequestGates):
    """A request every ``period`` s (time-based baseline)."""
    kind: str = "periodic"
    period: float = 0.05


@dataclass
class NoEvent(RequestGates):
    """No requests: the filter runs local-only."""
    kind: str = "none"


#: the YAML schema of a scenario's ``trigger`` (untagged YAML maps load as the first member)
TriggerUnion = Union[EllipseEvent, TraceEvent, PeriodicEvent, NoEvent]


@dataclass(frozen=True)
class TriggerKind:
    """A registered trigger: its config dataclass, ``make_system(config, robot_area, Ts)`` -> a system with
    output ``request`` (and optionally ``ra``), the ranges of its own fields ({field: (lo, hi, closed)}),
    ``local_only`` (it never requests: the filter is built without global correction) and ``check(config,
    Ts)``, raising ConfigError for what ranges cannot say (called when a scenario is validated)."""
    kind: str
    config: type
    make_system: Callable[..., LeafSystem]
    ranges: Dict[str, tuple] = dataclasses.field(default_factory=dict)
    local_only: bool = False
    check: Optional[Callable[..., None]] = None


TRIGGERS: Dict[str, TriggerKind] = Registry("trigger.kind")


def register_trigger(kind: TriggerKind, replace: bool = False) -> TriggerKind:
    """Add a trigger kind to :data:`TRIGGERS` (ValueError if taken, unless ``replace``)."""
    if not (dataclasses.is_dataclass(kind.config) and issubclass(kind.config, RequestGates)):
        raise ValueError(f"trigger {kind.kind!r}: config must be a RequestGates dataclass")
    if kind.config().kind != kind.kind:
        raise ValueError(f"trigger {kind.kind!r}: {kind.config.__name__}.kind defaults to {kind.config().kind!r}")
    return TRIGGERS.register(kind.kind, kind, replace)


def unregister_trigger(kind: str) -> None:
    TRIGGERS.unregister(kind)


def get_trigger(kind: str) -> TriggerKind:
    return TRIGGERS.lookup(kind)


def trigger_config(kind: str, base: Optional[RequestGates] = None, **values) -> RequestGates:
    """The config dataclass of ``kind``, carrying over from ``base`` every field the two share (the
    gates, and e.g. ``ra_lim`` when both have it), then ``values``."""
    cls = get_trigger(kind).config
    names = {f.name for f in dataclasses.fields(cls)} - {"kind"}
    carried = {} if base is None else {f.name: getattr(base, f.name) for f in dataclasses.fields(base)
                                       if f.name in names}
    carried.update(values)
    return cls(**carried)


def make_trigger(config: RequestGates, robot_area: float, Ts: float) -> LeafSystem:
    """The event system of a trigger config (the one apply function). A config whose ``kind`` was
    changed by attribute assignment is converted to that kind's dataclass first."""
    spec = get_trigger(config.kind)
    if type(config) is not spec.config:
        config = trigger_config(config.kind, config)
    return spec.make_system(config, robot_area=robot_area, Ts=Ts)


# ============================================================================ systems


class PeriodicTrigger(LeafSystem):
    """Time-based correction: request once every ``period`` seconds (the TCLA/time-based baseline)."""

    def __init__(self, period: float, Ts: float = 0.05):
        super().__init__()
        self.period = float(period)
        self.half = 0.5 * float(Ts)
        self.DeclareVectorOutputPort("request", 1, self._calc)

    def _calc(self, context, out):
        t = context.get_time()
        phase = math.fmod(t + self.half, self.period)
        out.SetAtIndex(0, 1.0 if phase < 2.0 * self.half else 0.0)


class EllipseAreaTrigger(LeafSystem):
    """The normalised 3-sigma ellipse event R_A > R_A,lim, eqs. (6.6)-(6.7).

    Input ``pose_covariance`` (9, row-major 3x3); outputs ``request`` and ``ra`` (R_A itself).
    """

    def __init__(self, robot_area: float, ra_lim: float):
        super().__init__()
        if not robot_area > 0:
            raise ValueError(f"robot_area = {robot_area!r} must be > 0")
        self.robot_area = float(robot_area)
        self.ra_lim = float(ra_lim)
        self._P = self.DeclareVectorInputPort("pose_covariance", 9)
        self.DeclareVectorOutputPort("request", 1, self._calc_request)
        self._ra_port = self.DeclareVectorOutputPort("ra", 1, self._calc_ra)

    def _ra(self, context):
        p = self._P.Eval(context).tolist()
        return events.area_ratio(((p[0], p[1]), (p[3], p[4])), self.robot_area)

    def _calc_ra(self, context, out):
        out.SetAtIndex(0, self._ra(context))

    def _calc_request(self, context, out):
        # R_A from the (cached) ra port: computed once per step for both outputs
        out.SetAtIndex(0, 1.0 if self._ra_port.Eval(context)[0] > self.ra_lim else 0.0)


class TraceTrigger(LeafSystem):
    """The first-proposal event tr(P_p) > limit, eq. (6.1). Outputs ``request`` and ``trace``."""

    def __init__(self, trace_lim: float, position_only: bool = True):
        super().__init__()
        self.trace_lim = float(trace_lim)
        self.position_only = position_only
        self._P = self.DeclareVectorInputPort("pose_covariance", 9)
        self.DeclareVectorOutputPort("request", 1, self._calc_request)
        self.DeclareVectorOutputPort("trace", 1, self._calc_trace)

    def _trace(self, context):
        p = self._P.Eval(context).reshape(3, 3)
        return events.trace_ratio(p[:2, :2] if self.position_only else p)

    def _calc_trace(self, context, out):
        out.SetAtIndex(0, self._trace(context))

    def _calc_request(self, context, out):
        out.SetAtIndex(0, 1.0 if self._trace(context) > self.trace_lim else 0.0)


class CountingGate(LeafSystem):
    """A gate between a trigger and the link: passes ``request`` while not :meth:`closed`. Input
    ``request``, outputs ``request`` and ``inhibited`` (1.0 while closed). Each step Ts it counts the steps
    it was closed and the steps it held a request: closed while its input asks for a query that has not
    yet passed it (a request that passed and is in flight at the link is not held; a gate's input is what
    the gate before it passed). :meth:`held_seconds` gives both, so a query a gate held is reported, not
    lost silently. A request re-sent while the input stays high (a lost one timed out) is not counted."""

    def __init__(self, Ts: float):
        super().__init__()
        self.Ts = float(Ts)
        self._req = self.DeclareVectorInputPort("request", 1)
        # closed steps, held steps, and 1 once the input's current request has passed the gate
        self._i_counts = int(self.DeclareDiscreteState(np.zeros(3)))
        self.DeclarePeriodicDiscreteUpdateEvent(self.Ts, 0.0, self._update)
        self.DeclareVectorOutputPort("request", 1, self._calc)
        self.DeclareVectorOutputPort("inhibited", 1, self._calc_inhibited)

    def closed(self, context) -> bool:
        raise NotImplementedError

    def _count(self, context, discrete_state):
        closed, held, passed = context.get_discrete_state(self._i_counts).get_value()
        want = self._req.Eval(context)[0] > 0.5
        shut = self.closed(context)
        if shut:
            closed += 1.0
            if want and passed < 0.5:
                held += 1.0
        passed = 0.0 if not want else (1.0 if not shut else passed)
        discrete_state.get_mutable_vector(self._i_counts).SetFromVector([closed, held, passed])

    def _update(self, context, discrete_state):
        self._count(context, discrete_state)

    def held_seconds(self, context):
        """(seconds closed, seconds a request was held) so far, in this gate's ``context``."""
        c = context.get_discrete_state(self._i_counts).get_value()
        return round(float(c[0]) * self.Ts, 9), round(float(c[1]) * self.Ts, 9)

    def _calc_inhibited(self, context, out):
        out.SetAtIndex(0, 1.0 if self.closed(context) else 0.0)

    def _calc(self, context, out):
        want = self._req.Eval(context)[0] > 0.5
        out.SetAtIndex(0, 1.0 if (want and not self.closed(context)) else 0.0)


class GpsGate(CountingGate):
    """Outdoor gate N_sat > N_sat,min (L11015-11024): passes ``request`` only with enough satellites.

    Inputs ``request`` and ``n_sat``; outputs ``request`` and ``inhibited``.
    """

    def __init__(self, n_sat_min: int, Ts: float = 0.05):
        super().__init__(Ts)
        self.n_sat_min = int(n_sat_min)
        self._nsat = self.DeclareVectorInputPort("n_sat", 1)

    def closed(self, context) -> bool:
        return not events.gps_gate(self._nsat.Eval(context)[0], self.n_sat_min)


class AbruptMotionInhibit(CountingGate):
    """Abrupt-motion gate (L13405-13440): no request while |PID error| > threshold, nor for
    ``holdoff`` seconds after it drops back below (the NXT PID settling time, >= 1 s).

    Inputs ``request`` and ``control_error``; outputs ``request`` and ``inhibited``. Discrete state: the
    time the error was last above the threshold (-inf at start).
    """

    def __init__(self, threshold: float = 2.0, holdoff: float = 1.0, Ts: float = 0.05):
        super().__init__(Ts)
        self.threshold = float(threshold)
        self.holdoff = float(holdoff)
        self._err = self.DeclareVectorInputPort("control_error", 1)
        self._i_last_above = int(self.DeclareDiscreteState(np.array([-1e9])))   # last time |error| > threshold

    def _update(self, context, discrete_state):
        self._count(context, discrete_state)
        if abs(self._err.Eval(context)[0]) > self.threshold:
            discrete_state.get_mutable_vector(self._i_last_above).SetAtIndex(0, context.get_time())

    def closed(self, context) -> bool:
        if abs(self._err.Eval(context)[0]) > self.threshold:
            return True
        last = context.get_discrete_state(self._i_last_above).GetAtIndex(0)
        return context.get_time() - last < self.holdoff


class TriggerLogic(LeafSystem):
    """AND / OR composition of ``n`` request inputs (``request_0`` ... ``request_{n-1}``)."""

    def __init__(self, n: int, mode: str = "and"):
        super().__init__()
        if mode not in ("and", "or"):
            raise ValueError(f"mode = {mode!r} is not allowed; allowed: and, or")
        self.mode = mode
        self._ins = [self.DeclareVectorInputPort(f"request_{i}", 1) for i in range(n)]
        self.DeclareVectorOutputPort("request", 1, self._calc)

    def _calc(self, context, out):
        vals = [p.Eval(context)[0] > 0.5 for p in self._ins]
        out.SetAtIndex(0, 1.0 if (all(vals) if self.mode == "and" else any(vals)) else 0.0)


def AndTrigger(n: int = 2):
    return TriggerLogic(n, "and")


def OrTrigger(n: int = 2):
    return TriggerLogic(n, "or")


class NeverTrigger(LeafSystem):
    """A trigger that never fires (local-only filters): ``request`` is always 0."""

    def __init__(self):
        super().__init__()
        self.DeclareVectorOutputPort("request", 1, self._calc)

    def _calc(self, context, out):
        out.SetAtIndex(0, 0.0)


for _kind in (
    TriggerKind("ellipse", EllipseEvent, lambda c, robot_area, Ts: EllipseAreaTrigger(robot_area, c.ra_lim),
                {"ra_lim": (0.0, 1e6, False)}),
    TriggerKind("trace", TraceEvent, lambda c, robot_area, Ts: TraceTrigger(c.trace_lim),
                {"trace_lim": (0.0, 1e6, False)}),
    TriggerKind("periodic", PeriodicEvent, lambda c, robot_area, Ts: PeriodicTrigger(c.period, Ts),
                {"period": (1e-4, 1e6, False)}),
    TriggerKind("none", NoEvent, lambda c, robot_area, Ts: NeverTrigger(), local_only=True),
):
    register_trigger(_kind)
del _kind

from evloc_drake.systems import budget_trigger  # noqa: E402,F401  (registers trigger.kind=budget)
