"""Drake systems of the cooperative group simulation (thesis §8.3 / ch. 11), vectorised across robots.

Three LeafSystems carry the whole group (a 10-robot, 46-min run is 55 200 steps, so the diagram has
about 1 ms per step for everything; one Python system per robot and per agent would not fit):

``GroupPlant``  -- the N true robots (models.group: (3.57) -> (3.34) -> (3.24)), their behaviour
    (linear cyclic or Braitenberg, on the true pose), the walls, and the sensors: measured body
    velocities (encoders/gyro, noise matching the filters' model) and the omnidirectional range/bearing
    sensor (7.1) within each robot's D_r.
    Inputs: none.  Outputs: ``state`` (N*5, x = [x, y, theta, v, w] per robot), ``pose`` (N*3),
    ``odometry`` (N*2: [v, w] measured), ``detections`` (2*N*N: rho then phi, row i = seen by robot i,
    NaN = not detected), ``contacts`` (N, wall contacts so far).

``CooperativeEstimators`` -- every robot's agent (requester/responder, principle 5-8) and filter:
    local odometry EKF (vectorised ``OdometryEKF``), advanced robots (G_RA) with the true pose and zero
    covariance (thesis L13699), TCLA (Alg. 13, every step, all neighbours in D_r, stacked) or ECLA
    (Alg. 14: request only when R_A > R_A,lim and N_D >= 1, sequential best-neighbour pose updates,
    ``fusion="ci"`` for covariance intersection), always answering requests, optional altruistic push.
    Every received message goes through the receiver's :class:`MessageValidator` (NaN, unknown sender,
    duplicate/stale, beyond D_r are refused and counted); own detections beyond D_r are refused and
    counted too.  ``fusion="luft"`` (TCLA and ECLA, beyond the thesis): every robot has a
    :class:`~evloc_drake.estimation.fusion_luft.LuftRobot` in the state (Luft et al., IJRR 2018, with the
    third-party bound by default); messages carry the cross-covariance factor (147 bytes, 123 without the bound) and
    are sent to a peer only on the pair's turn (:mod:`~evloc_drake.estimation.luft_exchange`); the receiver
    fuses its own detection of the sender (and an advanced sender's measurement of it) in one pairwise
    update; a factor that does not pair (a lost message, a restarted peer) is refused or reset and counted
    (``refused_factor``, ``factor_reset``).  A neighbour that never answers (dropped out, lost message) costs a ``reply_timeout``.
    Inputs: ``true_state`` (N*5), ``odometry`` (N*2), ``detections`` (2*N*N), ``inbox`` (abstract).
    Outputs: ``estimate`` (N*3), ``covariance`` (N*9 row-major 3x3 per robot), ``ra`` (N), ``outbox``
    (abstract), ``stats`` (N*len(STAT_FIELDS)).

``Network`` -- delivers each message if sender and receiver are on the air (dropout) and within the
    communication range C_r (true distance at transmission), after ``latency`` + half-normal
    ``jitter``, unless lost (probability ``loss``); fault injection for tests.  Every message sent and
    received is logged with time, sender, receiver, kind and bytes (principle 12) in the network's state.
    Inputs: ``outbox`` (abstract), ``true_pose`` (N*3).  Outputs: ``inbox`` (abstract), ``message_log``
    (abstract, a :class:`MessageLog`) and ``lost_by_reason`` (abstract, {range, loss, dropout: count}).

Timing (Drake convention of ARCHITECTURE.md: after the event at t_k a state holds the values at t_{k+1}).
The estimator's event at t_k corrects its estimate of pose_k with the detections of t_k, answers and
sends messages stamped t_k, then predicts to t_{k+1}.  The network's ``inbox`` output has direct
feed-through from ``outbox``, so a message sent at t_k with latency <= Ts arrives at the event t_{k+1};
a request/reply round trip is two steps.  Received poses are shifted to the receiver's time with the
sender's global velocities (spec §2.6.5).

State.  Numeric plant state is discrete state; the agents (one
:class:`~evloc_drake.estimation.coop_agent.CoopAgent` per robot), the in-flight messages and the message
log are abstract state whose ``__deepcopy__`` copies only what changes (Drake clones abstract state twice
per step).  The systems keep nothing on ``self`` that a run changes: re-running from a fresh context
gives identical numbers.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np
from pydrake.common.value import Value
from pydrake.systems.framework import LeafSystem

from evloc_drake.estimation import cooperative as co
from evloc_drake.estimation import fusion_luft as fl
from evloc_drake.estimation import luft_exchange as lx
from evloc_drake.estimation.budget import GroupBudget
from evloc_drake.estimation.coop_agent import CoopAgent, RetryPolicy
from evloc_drake.estimation import messages as mg
from evloc_drake.models import group as gm
from evloc_drake.models.noise import NoiseStream
from evloc_drake.models.params import DIFFERENTIAL_NXT, NXT_MOTOR, TS

__all__ = ["GroupSpec", "GroupPlant", "CooperativeEstimators", "Network", "STAT_FIELDS", "FAULT_KINDS"]

#: per-robot counters on the ``stats`` port (columns)
STAT_FIELDS = ("updates", "requests_started", "timeouts", "sensor_refused", "validator_refused",
               "refused_nan", "refused_unknown", "refused_duplicate", "refused_stale", "refused_range",
               "refused_other", "fused_meas", "gated", "refused_factor", "factor_reset")
_S = {n: i for i, n in enumerate(STAT_FIELDS)}
_REASON_COL = {mg.Reason.NAN: "refused_nan", mg.Reason.UNKNOWN_SENDER: "refused_unknown",
               mg.Reason.DUPLICATE: "refused_duplicate", mg.Reason.STALE: "refused_stale",
               mg.Reason.OUT_OF_RANGE: "refused_range"}

#: network-injected message faults, and the sensor glitch injected by the plant
FAULT_KINDS = ("nan", "unknown_sender", "duplicate", "stale", "beyond_dr", "sensor_beyond_dr")


@dataclass
class GroupSpec:
    """Everything the three systems need (built by ``scenarios.coop`` from the typed config).  Its
    defaults are the config's (:mod:`evloc_drake.scenarios.coop.config` takes them from here)."""

    x0: np.ndarray                         # (N, 3) initial true poses
    advanced: np.ndarray                   # (N,) bool, G_RA
    detection_range: np.ndarray            # (N,) D_r [m]
    arena: float = 10.0                    # side of the square arena [m]
    Ts: float = TS
    seed: int = 1
    behaviour: str = "linear"              # linear | braitenberg
    goals: Optional[np.ndarray] = None     # (N, 2) for linear
    speed: np.ndarray = None               # (N,) m/s
    braitenberg: dict = field(default_factory=dict)   # BraitenbergBehaviour keyword arguments
    # sensor noise (densities of OdometryEKF's model, per sqrt(s)) and relative sensor
    a_v: float = 0.2
    b_v: float = 0.01
    a_w: float = 0.1
    b_w: float = 0.035
    q_p: Tuple[float, float, float] = (1e-6, 1e-6, 1e-6)
    sigma_rho: float = 0.05
    sigma_phi: float = 0.02
    P0: Tuple[float, float, float] = (1e-4, 1e-4, 1e-4)
    # network
    comm_range: float = 3.0                # C_r [m]; every shipped coop diagram sets 3.0
    latency: float = 0.02
    jitter: float = 0.0
    loss: float = 0.0
    reply_timeout: float = 0.5
    max_age: float = 1.0
    retries: int = 0                       # ECLA: a request whose reply has not come is sent again (CoopAgent RetryPolicy)
    retry_after: float = 0.3
    retry_backoff: float = 1.5
    dropout: np.ndarray = None             # (N,) time the robot leaves the network (inf = never)
    # cooperative localization
    method: str = "ecla"                   # none | tcla | ecla
    fusion: str = "kf"                     # kf | ci (ECLA relative update) | luft (TCLA and ECLA, fusion_luft)
    luft_third_party: str = "bound"        # fusion luft: cross terms outside a pair, bound | luft (luft_exchange)
    luft_second_order: bool = False        # fusion luft: the range/bearing second-order noise (luft_group)
    ra_lim: float = 3.73
    robot_area: float = 0.9136
    best_only: bool = True
    max_score: float = math.inf
    use_requests: bool = True
    altruistic: bool = False
    altruistic_period: float = 1.0
    min_request_interval: float = 0.0
    new_neighbour_event: bool = False
    nd_min: int = 0
    # opportunistic exchange (E4 new neighbour combined with a lowered E2, beyond Alg. 14 as written): a
    # neighbour in D_r with whom no exchange has been made since it came into D_r, while R_A > f * R_A,lim,
    # triggers one exchange; at most one per encounter (the pair's flag resets when it leaves D_r).  0 = off
    opportunistic_fraction: float = 0.0
    covariance_model: str = "consistent"
    gate: float = math.inf
    tcla_iterations: int = 1               # iterated EKF for the TCLA stacked update (1 = thesis EKF)
    message_budget_per_min: float = 0.0    # ECLA: > 0 = one R_A,lim shared by the group, adapted to this budget
    faults: List[tuple] = field(default_factory=list)   # (t, kind, robot, peer)

    @property
    def N(self) -> int:
        return int(self.x0.shape[0])

    def __post_init__(self):
        N = self.x0.shape[0]
        self.x0 = np.asarray(self.x0, dtype=float).reshape(N, 3)
        self.advanced = np.asarray(self.advanced, dtype=bool).reshape(N)
        self.detection_range = np.asarray(self.detection_range, dtype=float).reshape(N)
        self.speed = np.full(N, 0.15) if self.speed is None else np.asarray(self.speed, float).reshape(N)
        self.dropout = np.full(N, np.inf) if self.dropout is None else np.asarray(self.dropout, float).reshape(N)


# ---------------------------------------------------------------------------------------------------
# plant + sensors
# ---------------------------------------------------------------------------------------------------

class GroupPlant(LeafSystem):
    """N true robots with behaviour, walls and sensors (see the module docstring for the ports)."""

    def __init__(self, spec: GroupSpec, params=DIFFERENTIAL_NXT, motor=NXT_MOTOR):
        super().__init__()
        self.spec = spec
        self.params = params
        self.motor = motor
        N = spec.N
        self.N = N
        self.Ts = float(spec.Ts)
        if spec.behaviour == "linear":
            goals = np.asarray(spec.goals, dtype=float).reshape(N, 2)
            self.behaviour = gm.LinearBehaviour(spec.x0[:, :2].copy(), goals, spec.speed)
        elif spec.behaviour == "braitenberg":
            self.behaviour = gm.BraitenbergBehaviour(arena=spec.arena, speed=spec.speed, **spec.braitenberg)
        else:
            raise ValueError(f"unknown behaviour {spec.behaviour!r}")
        self.body_radius = float(spec.braitenberg.get("body_radius", 0.15))
        # noise: [v, w] per robot, rho and phi per pair, wander per robot
        self._noise = gm.group_noise_stream(spec.seed, N)
        self._sensor_faults = [(float(t), int(r), int(p)) for (t, kind, r, p) in spec.faults
                               if kind == "sensor_beyond_dr"]
        # state layout: X (5N) | A_w (2N) | V_prev (2N) | to_goal (N) | wander (N) | contacts (N) | turn (N)
        self._o = np.cumsum([0, 5 * N, 2 * N, 2 * N, N, N, N, N])
        s0 = np.zeros(self._o[-1])
        X0 = np.zeros((N, 5))
        X0[:, :3] = spec.x0
        s0[:5 * N] = X0.ravel()
        s0[self._o[3]:self._o[4]] = 1.0
        self._i = self.DeclareDiscreteState(s0)
        self.DeclareVectorOutputPort("state", 5 * N, self._calc_state)
        self.DeclareVectorOutputPort("pose", 3 * N, self._calc_pose)
        self.DeclareVectorOutputPort("odometry", 2 * N, self._calc_odometry)
        self.DeclareVectorOutputPort("detections", 2 * N * N, self._calc_detections)
        self.DeclareVectorOutputPort("contacts", N, self._calc_contacts)
        self.DeclarePeriodicDiscreteUpdateEvent(self.Ts, 0.0, self._update)

    def _X(self, context):
        return context.get_discrete_state(self._i).get_value()[:5 * self.N].reshape(self.N, 5)

    def _k(self, context):
        return int(round(context.get_time() / self.Ts))

    def _calc_state(self, context, out):
        out.SetFromVector(context.get_discrete_state(self._i).get_value()[:5 * self.N])

    def _calc_pose(self, context, out):
        out.SetFromVector(self._X(context)[:, :3].ravel())

    def _calc_contacts(self, context, out):
        out.SetFromVector(context.get_discrete_state(self._i).get_value()[self._o[5]:self._o[6]])

    def _calc_odometry(self, context, out):
        X = self._X(context)
        sp = self.spec
        n = self._noise.normal(self._k(context))
        sv, sw = gm.velocity_noise_std(X[:, 3], X[:, 4], sp.a_v, sp.b_v, sp.a_w, sp.b_w, self.Ts)
        N = self.N
        z = np.empty((N, 2))
        z[:, 0] = X[:, 3] + sv * n[:N]
        z[:, 1] = X[:, 4] + sw * n[N:2 * N]
        out.SetFromVector(z.ravel())

    def _calc_detections(self, context, out):
        X = self._X(context)
        N = self.N
        n = self._noise.normal(self._k(context))
        nz = n[2 * N:2 * N + 2 * N * N].reshape(2, N, N)
        rho, phi = gm.relative_detections(X[:, :3], self.spec.detection_range, self.spec.sigma_rho,
                                          self.spec.sigma_phi, nz)
        if self._sensor_faults:
            t = context.get_time()
            for (tf, r, p) in self._sensor_faults:
                if abs(t - tf) < 0.5 * self.Ts:      # one glitch sample: a range beyond D_r
                    rho[r, p] = self.spec.detection_range[r] + 1.0
                    phi[r, p] = 0.0
        out.SetFromVector(np.concatenate([rho.ravel(), phi.ravel()]))

    def _update(self, context, discrete_state):
        s = context.get_discrete_state(self._i).get_value()
        o = self._o
        N = self.N
        X = s[:o[1]].reshape(N, 5)
        A = s[o[1]:o[2]].reshape(N, 2)
        Vp = s[o[2]:o[3]].reshape(N, 2)
        to_goal = s[o[3]:o[4]] > 0.5
        wander = s[o[4]:o[5]].copy()
        contacts = s[o[5]:o[6]].copy()
        turn = s[o[6]:o[7]]
        if isinstance(self.behaviour, gm.LinearBehaviour):
            v, w, to_goal = self.behaviour.command(X, to_goal)
        else:
            v, w, turn = self.behaviour.command(X, wander, turn)
            b = self.behaviour
            if b.wander_sigma > 0:
                n = self._noise.normal(self._k(context))[2 * N + 2 * N * N:]
                a = math.exp(-self.Ts / b.wander_tau)
                wander = a * wander + b.wander_sigma * math.sqrt(1 - a * a) * n
        V = gm.pwm_for(v, w, X, self.Ts, self.params, self.motor)
        Xn, An, _ = gm.group_step(X, A, V, Vp, self.Ts, self.params, self.motor)
        Xn, hit = gm.clamp_to_arena(Xn, self.spec.arena, self.body_radius)
        contacts = contacts + hit
        new = np.concatenate([Xn.ravel(), An.ravel(), V.ravel(), to_goal.astype(float), wander, contacts, turn])
        discrete_state.get_mutable_vector(self._i).SetFromVector(new)


# ---------------------------------------------------------------------------------------------------
# agents and filters
# ---------------------------------------------------------------------------------------------------

def align_neighbour_measurement(info: co.NeighbourInfo, v_own, t) -> None:
    """Refer the neighbour's range/bearing of us (M_R,r, measured at ``info.stamp``) to ``t``, in place.

    The message stamped t_k arrives at t_{k+1}; its pose is shifted to t_{k+1} with the sender's global
    velocities (:func:`~evloc_drake.estimation.cooperative.time_align`), but its measurement of us was
    taken at t_k, when we were where our estimate at t_k puts us.  Used as is, the (7.1) rows / z_r of
    Cases 1 and 3 compare a t_k measurement with t_{k+1} poses: a bias of (v_own - v_nb) dt (15 mm at the
    0.29 m/s closing speed of coop5, 0.7 sigma_phi in bearing at 1 m), fused 20 times a second by TCLA.
    Here the relative vector ``d = rho (cos, sin)(theta_2 + phi_21)`` (us minus the neighbour, at t_k) is
    moved by ``(v_own - v_nb) dt`` -- ``v_own`` is the rate of our own last prediction, so the shift is
    exactly the one our estimate made -- and re-expressed in the neighbour's heading at ``t``.
    """
    if not info.sees_us:
        return
    dt = float(t - info.stamp)
    if dt == 0.0:
        return
    th2 = float(info.pose[2])
    vn = np.asarray(info.v_global, dtype=float)
    ang = th2 + info.phi_nb
    dx = info.rho_nb * math.cos(ang) + (float(v_own[0]) - vn[0]) * dt
    dy = info.rho_nb * math.sin(ang) + (float(v_own[1]) - vn[1]) * dt
    info.rho_nb = math.hypot(dx, dy)
    info.phi_nb = float(gm.wrap(math.atan2(dy, dx) - (th2 + vn[2] * dt)))


class _EstimatorState:
    """Abstract state of CooperativeEstimators: every robot's filter state (stacked, for the vectorised
    prediction) and its :class:`~evloc_drake.estimation.coop_agent.CoopAgent` (copied cheaply)."""

    def __init__(self, spec: GroupSpec):
        N = spec.N
        self.x = spec.x0.copy()
        self.P = np.zeros((N, 3, 3))
        for i in range(N):
            if not spec.advanced[i]:
                self.P[i] = np.diag(spec.P0)
        self.met = np.zeros((N, N), dtype=bool)   # exchanged with j during the current encounter (in D_r)
        self.vprev = np.zeros((N, 3))   # own pose change per second of the last prediction (t_{k-1} -> t_k)
        self.stats = np.zeros((N, len(STAT_FIELDS)))
        ids = list(range(N))
        tc = co.TriggerConfig(ra_lim=spec.ra_lim, robot_area=spec.robot_area,
                              new_neighbour=spec.new_neighbour_event, nd_min=spec.nd_min)
        dr = dict(enumerate(spec.detection_range))
        retry = RetryPolicy(int(spec.retries), float(spec.retry_after), float(spec.retry_backoff))
        luft = spec.fusion == "luft"
        bound = spec.luft_third_party == "bound"
        self.agents: List[CoopAgent] = [CoopAgent(i, ids, tc, fusion=spec.fusion, detection_range=dr,
                                                  max_age=spec.max_age, retry=retry, luft_bound=bound)
                                        for i in ids]
        # fusion luft: every robot's share of the decentralized filter (authoritative; x and P mirror it)
        self.luft: Optional[List[fl.LuftRobot]] = (
            [fl.LuftRobot(i, self.x[i].copy(), self.P[i].copy(), bound_third_party=bound) for i in ids]
            if luft else None)
        # fusion luft, ECLA: no request to j before hold[i, j] (a peer that left nothing to gain), and the
        # trace of the pose covariance when i's open exchange was requested
        self.hold = np.full((N, N), -np.inf)
        self.asked = np.full(N, np.inf)
        self.outbox: list = []
        # the group's message budget (estimation.budget.GroupBudget): E2 on its shared limit
        self.budget = GroupBudget(spec.message_budget_per_min, spec.ra_lim) if spec.message_budget_per_min > 0 else None

    # Copy-on-write: Drake clones abstract state twice per step, so the clone is shallow and the
    # update makes the state it receives private (``own``) before changing anything: arrays are
    # copied once per step, an agent only when it changes (``agent``); ``agents[i]`` is for reading.
    def __deepcopy__(self, memo):
        c = _EstimatorState.__new__(_EstimatorState)
        c.__dict__.update(self.__dict__)
        c.agents = list(self.agents)
        c._owned = set()
        return c

    def own(self):
        for name in ("x", "P", "stats", "vprev", "met", "hold", "asked"):
            setattr(self, name, getattr(self, name).copy())
        self.agents = list(self.agents)
        self._owned = set()
        if self.budget is not None:
            self.budget = self.budget.copy()
        if self.luft is not None:               # every robot's factors change at every prediction
            self.luft = [lx.copy_robot(r) for r in self.luft]

    def ra_lim(self, spec, t) -> float:
        """E2's R_A,lim now: the group budget's shared limit, or the configured one."""
        return spec.ra_lim if self.budget is None else self.budget.ra_lim(t)

    def agent(self, i) -> CoopAgent:
        """Robot i's agent, to be changed (copied first if this state shares it)."""
        if i not in self._owned:
            self.agents[i] = self.agents[i].copy()
            self._owned.add(i)
        return self.agents[i]


class CooperativeEstimators(LeafSystem):
    """All robots' agents and filters (see the module docstring for the ports and the protocol)."""

    def __init__(self, spec: GroupSpec):
        super().__init__()
        if spec.method not in ("none", "tcla", "ecla"):
            raise ValueError(f"unknown method {spec.method!r}")
        if spec.fusion not in ("kf", "ci", "luft"):
            raise ValueError(f"unknown fusion {spec.fusion!r}")
        if spec.luft_third_party not in lx.THIRD_PARTY:
            raise ValueError(f"unknown luft_third_party {spec.luft_third_party!r}")
        self.spec = spec
        N = spec.N
        self.N = N
        self.Ts = float(spec.Ts)
        self._var_rho = spec.sigma_rho ** 2
        self._var_phi = spec.sigma_phi ** 2
        self._true = self.DeclareVectorInputPort("true_state", 5 * N)
        self._odo = self.DeclareVectorInputPort("odometry", 2 * N)
        self._det = self.DeclareVectorInputPort("detections", 2 * N * N)
        self._inbox = self.DeclareAbstractInputPort("inbox", Value[object]([]))
        self._i = self.DeclareAbstractState(Value[object](_EstimatorState(spec)))
        self.DeclareVectorOutputPort("estimate", 3 * N, self._calc_est,
                                     prerequisites_of_calc={self.all_state_ticket()})
        self.DeclareVectorOutputPort("covariance", 9 * N, self._calc_cov,
                                     prerequisites_of_calc={self.all_state_ticket()})
        self.DeclareVectorOutputPort("ra", N, self._calc_ra, prerequisites_of_calc={self.all_state_ticket()})
        self.DeclareVectorOutputPort("stats", N * len(STAT_FIELDS), self._calc_stats,
                                     prerequisites_of_calc={self.all_state_ticket()})
        self.DeclareAbstractOutputPort("outbox", lambda: Value[object]([]), self._calc_outbox,
                                       prerequisites_of_calc={self.all_state_ticket()})
        self.DeclarePeriodicUnrestrictedUpdateEvent(self.Ts, 0.0, self._update)

    # outputs ----------------------------------------------------------------------------------------
    def _agents(self, context) -> _EstimatorState:
        return context.get_abstract_state(self._i).get_value()

    def _calc_est(self, context, out):
        out.SetFromVector(self._agents(context).x.ravel())

    def _calc_cov(self, context, out):
        out.SetFromVector(self._agents(context).P.ravel())

    def _calc_ra(self, context, out):
        out.SetFromVector(gm.area_ratios(self._agents(context).P, self.spec.robot_area))

    def _calc_stats(self, context, out):
        out.SetFromVector(self._agents(context).stats.ravel())

    def _calc_outbox(self, context, out):
        out.set_value(self._agents(context).outbox)

    # helpers ----------------------------------------------------------------------------------------
    def _send(self, S: _EstimatorState, out, t, kind, snd, rcv, vglob, rho=math.nan, phi=math.nan):
        factor = None if S.luft is None else S.luft[snd].outgoing(int(rcv))   # handed over (fusion luft)
        raw = S.agent(snd).message(kind, rcv, t, S.x[snd], S.P[snd], vglob[snd], rho, phi, factor=factor)
        if S.budget is not None:
            S.budget.spend(t)
        out.append((t, snd, rcv, kind, raw))

    def _fuse(self, S: _EstimatorState, r, infos, rho, phi, valid, t):
        sp = self.spec
        per = {}
        for info in infos:                      # one info per neighbour: prefer one with M_R,r
            if info.sender not in per or (info.sees_us and not per[info.sender].sees_us):
                per[info.sender] = info
        infos = []
        for info in per.values():
            align_neighbour_measurement(info, S.vprev[r], t)
            info.pose = co.time_align(info, t)
            infos.append(info)
        dets = {int(j): co.Detection(int(j), float(rho[r, j]), float(phi[r, j])) for j in np.nonzero(valid[r])[0]}
        x, P = S.x[r], S.P[r]
        if sp.method == "tcla":
            xn, Pn, st, n = co.tcla_update(x, P, infos, dets, self._var_rho, self._var_phi, gate=sp.gate,
                                              iterations=sp.tcla_iterations)
            ok = st == co.OK
            if st == co.REFUSED_GATE:
                S.stats[r, _S["gated"]] += 1
            nf = 1 if ok else 0
        else:
            meas = co.relative_measurements(x, infos, dets, self._var_rho, self._var_phi,
                                            covariance=sp.covariance_model)
            kept, _ = co.select_measurements(meas, sp.best_only, float(sp.detection_range[r]), sp.max_score)
            xn, Pn, nf, nb = co.ecla_update(x, P, kept, fusion=S.agents[r].fusion, gate=sp.gate)
            S.stats[r, _S["gated"]] += nb
            ok = nf > 0
        if ok:
            S.x[r] = xn
            S.P[r] = Pn
            S.stats[r, _S["updates"]] += 1
            S.stats[r, _S["fused_meas"]] += nf
            S.agent(r).fused(per.keys())

    # the step: phases of every robot's agent (estimation.coop_agent), vectorised where the group allows --
    def _update(self, context, state):
        sp = self.spec
        N = self.N
        t = context.get_time()
        S: _EstimatorState = state.get_mutable_abstract_state(self._i).get_mutable_value()
        S.own()
        Xt = self._true.Eval(context).reshape(N, 5)
        odo = self._odo.Eval(context).reshape(N, 2)
        det = self._det.Eval(context)
        rho = det[:N * N].reshape(N, N)
        phi = det[N * N:].reshape(N, N)
        valid = self._own_detections(S, rho, phi)
        adv = sp.advanced
        # advanced robots: true pose, zero covariance (thesis L13699)
        S.x[adv] = Xt[adv, :3]
        S.P[adv] = 0.0
        out: list = []
        if sp.fusion == "luft":
            self._luft_step(S, _Step(t, rho, phi, valid, t < sp.dropout, self._global_velocities(S, odo, Xt), out),
                            self._inbox.Eval(context))
            S.outbox = out
            self._luft_predict(S, odo, Xt)
            return
        if sp.method != "none":
            step = _Step(t, rho, phi, valid, t < sp.dropout, self._global_velocities(S, odo, Xt), out)
            fuse_in, replies = self._receive(S, step, self._inbox.Eval(context))
            for r, infos in fuse_in.items():
                self._fuse(S, r, infos, rho, phi, valid, t)
            self._answer(S, step, replies)
            self._initiate(S, step)
            if sp.altruistic:
                self._push(S, step)
        S.outbox = out
        self._predict(S, odo, Xt)

    # fusion luft (estimation.luft_exchange): the same phases, factor-carrying messages on each pair's turn --
    def _luft_step(self, S: _EstimatorState, step: "_Step", inbox):
        """One event with ``fusion="luft"``: every robot's :class:`LuftRobot` (``S.luft``) takes the
        delivered messages (validator, then :func:`luft_exchange.fuse`: its own detection of the sender and,
        from an advanced sender, the sender's measurement of it), answers every request, and starts
        requests (TCLA: every neighbour in D_r; ECLA: on its event), each to a peer only on the pair's
        turn (:func:`luft_exchange.holds_turn`)."""
        sp = self.spec
        N, t, adv = self.N, step.t, sp.advanced
        k = int(round(t / self.Ts))
        for i in range(N):
            r = S.luft[i]
            if adv[i]:                                # true pose, zero covariance: correlated with nothing
                r.x = S.x[i].copy()
                r.P = np.zeros((3, 3))
                r.dependent.clear()
        if sp.method == "none":
            return
        used = np.zeros((N, N), dtype=bool)           # (observer, target): own detection already fused
        replies = []
        for (snd, rcv, raw) in inbox:
            if not step.alive[rcv]:
                continue
            ag = S.agent(rcv)
            reason, m, fm = ag.accept_luft(raw, t)
            if m is None:
                S.stats[rcv, _S["validator_refused"]] += 1
                S.stats[rcv, _S[_REASON_COL.get(reason, "refused_other")]] += 1
                continue
            awaited = False
            if m.kind == mg.REQUEST:
                replies.append((rcv, m.sender))
            elif m.kind == mg.REPLY:
                awaited = ag.reply_awaited(m.sender)
            info = m.to_info()
            s = m.sender
            fns = []
            if not adv[rcv]:
                if step.valid[rcv, s] and not used[rcv, s]:
                    used[rcv, s] = True
                    fns.append(lx.own_rows(float(step.rho[rcv, s]), float(step.phi[rcv, s]),
                                           self._var_rho, self._var_phi))
                if adv[s] and info.sees_us:           # an advanced robot fuses nothing: its measurement here
                    align_neighbour_measurement(info, S.vprev[rcv], t)
                    fns.append(lx.carried_rows(info.rho_nb, info.phi_nb, self._var_rho, self._var_phi))
            robot = S.luft[rcv]
            st, _ = lx.fuse(robot, fm, co.time_align(info, t), info.P, fns, gate=sp.gate,
                            second_order=sp.luft_second_order)
            S.x[rcv] = robot.x
            S.P[rcv] = robot.P
            if fns and st == fl.OK:
                S.stats[rcv, _S["updates"]] += 1
                S.stats[rcv, _S["fused_meas"]] += len(fns)
                ag.fused([s])
            elif st == fl.REFUSED_GATE:
                S.stats[rcv, _S["gated"]] += 1
            if sp.method == "ecla" and awaited and fns and lx.no_gain(st, robot.P, S.asked[rcv]):
                S.hold[rcv, s] = t + lx.NO_GAIN_HOLDOFF
        for i in range(N):
            c = S.luft[i].counts
            S.stats[i, _S["refused_factor"]] = c[fl.REFUSED_MISMATCH] + c[fl.REFUSED_MISSING]
            S.stats[i, _S["factor_reset"]] = c[fl.PEER_RESTARTED] + c[fl.STALE_FACTOR]
        sent = np.zeros((N, N), dtype=bool)
        for (r, j) in replies:                        # principle 7; the request came on our turn
            if step.alive[r] and lx.holds_turn(k, r, j) and not sent[r, j]:
                self._request_to(S, step, mg.REPLY, r, j)
                sent[r, j] = True
        if sp.method == "tcla":
            for r in np.nonzero(~adv & step.alive)[0]:
                for j in np.nonzero(step.valid[r])[0]:
                    if not sent[r, j] and lx.holds_turn(k, r, j):
                        self._request_to(S, step, mg.REQUEST, r, int(j))
            return
        self._luft_initiate(S, step, k)

    def _close_or_retry(self, S: _EstimatorState, step: "_Step", r, turn_step=None):
        """Robot ``r``'s open exchange: closed when complete or timed out (counted), else a lost request or
        reply asked again when its retry is due and the budget has room; with ``turn_step`` (the Luft
        fusion) only the neighbours whose turn it is at that step."""
        t = step.t
        if S.agents[r].exchange_over(t) and S.agent(r).close_exchange(t):
            S.stats[r, _S["timeouts"]] += 1
        ex = S.agents[r].exchange
        if ex is None or not step.alive[r] or t < ex.next_retry - 1e-9:
            return
        turn = None if turn_step is None else [j for j in ex.awaited if lx.holds_turn(turn_step, r, j)]
        if turn is not None and not turn:
            return                              # no neighbour's turn: the retry waits for one
        if S.budget is None or S.budget.claim(t, 2 * len(ex.awaited if turn is None else turn)):
            for j in sorted(S.agent(r).retry_due(t, wanted=turn)):
                self._request_to(S, step, mg.REQUEST, r, int(j))

    def _luft_initiate(self, S: _EstimatorState, step: "_Step", k):
        """ECLA with ``fusion="luft"``: :meth:`_initiate`'s events, requests only to the neighbours whose
        turn it is (none: the event is checked again at the next step) and not held off."""
        sp = self.spec
        N, t, valid = self.N, step.t, step.valid
        ra = gm.area_ratios(S.P, sp.robot_area)
        lim = S.ra_lim(sp, t)
        for r in range(N):
            self._close_or_retry(S, step, r, turn_step=k)
        S.met &= valid
        waiting = np.array([a.waiting for a in S.agents])
        last_request = np.array([a.last_request for a in S.agents])
        cand = (~sp.advanced & step.alive & valid.any(axis=1) & ~waiting
                & (t - last_request >= sp.min_request_interval - 1e-9))
        opp = np.zeros(N, dtype=bool)
        if sp.opportunistic_fraction > 0.0:
            opp = cand & (ra > sp.opportunistic_fraction * lim) & (valid & ~S.met).any(axis=1)
        if not (sp.new_neighbour_event or sp.nd_min > 0):
            cand &= (ra > lim) | opp
        for r in np.nonzero(cand)[0]:
            nb = np.nonzero(valid[r])[0]
            targets = [int(j) for j in nb if lx.holds_turn(k, r, j) and t >= S.hold[r, j] - 1e-9]
            if not targets:
                continue
            fired = (S.agent(r).event(S.P[r], nb.tolist(), S.x[r]) if S.budget is None else
                     S.budget.event(S.agent(r).trigger, S.P[r], nb.tolist(), S.x[r], t))
            if not fired and not (opp[r] and (S.budget is None or S.budget.claim(t, 2 * len(targets)))):
                continue
            S.met[r, targets] = True
            for j in targets:
                self._request_to(S, step, mg.REQUEST, r, j)
            S.agent(r).open_exchange(targets, t, sp.reply_timeout)
            S.asked[r] = float(np.trace(S.P[r]))
            S.stats[r, _S["requests_started"]] += 1

    def _luft_predict(self, S: _EstimatorState, odo, Xt):
        """:meth:`_predict`, then every LuftRobot's prediction with the same means (its covariance is
        ``F P F^T + Q``, its factors and dependent parts ``F sigma``; ``F = A_p``, ``Q`` of (5.42))."""
        sp, N = self.spec, self.N
        F = gm.pose_transition_matrices(S.x, odo, self.Ts)
        P = S.P
        S.P = np.zeros_like(P)
        self._predict(S, odo, Xt)                     # the means; from P = 0 its covariance is Q
        Q = S.P
        S.P = P
        for i in range(N):
            r = S.luft[i]
            r.predict(F[i], Q[i], S.x[i].copy())
            if not sp.advanced[i]:
                S.P[i] = r.P

    def _own_detections(self, S: _EstimatorState, rho, phi):
        """Valid own detections (N, N): NaN = not detected; a finite reading outside (0, D_r] is refused
        and counted."""
        finite = np.isfinite(rho) & np.isfinite(phi)
        valid = finite & (rho > 0.0) & (rho <= self.spec.detection_range[:, None])
        bad = finite & ~valid
        if bad.any():
            S.stats[:, _S["sensor_refused"]] += bad.sum(axis=1)
        return valid

    def _global_velocities(self, S: _EstimatorState, odo, Xt):
        """Each robot's global velocity (vx_W, vy_W, w) sent with its messages (§2.6.5); the advanced
        robots' from their true state."""
        adv = self.spec.advanced
        vglob = np.empty((self.N, 3))
        vglob[:, 0] = odo[:, 0] * np.cos(S.x[:, 2])
        vglob[:, 1] = odo[:, 0] * np.sin(S.x[:, 2])
        vglob[:, 2] = odo[:, 1]
        if adv.any():
            vglob[adv, 0] = Xt[adv, 3] * np.cos(Xt[adv, 2])
            vglob[adv, 1] = Xt[adv, 3] * np.sin(Xt[adv, 2])
            vglob[adv, 2] = Xt[adv, 4]
        return vglob

    def _receive(self, S: _EstimatorState, step: "_Step", inbox):
        """Every delivered message through its receiver's validator; returns ({receiver: infos to fuse},
        [(responder, requester)]).  A request is always answered (principle 7) and fused if the
        responder's event is active; a reply is fused if awaited (or the event is active); a push only
        if the event is active."""
        sp = self.spec
        adv = sp.advanced
        tcla = sp.method == "tcla"
        ra = gm.area_ratios(S.P, sp.robot_area)
        lim = S.ra_lim(sp, step.t)
        fuse_in, replies = {}, []
        for (snd, rcv, raw) in inbox:
            if not step.alive[rcv]:
                continue
            reason, m = S.agent(rcv).accept(raw, step.t)
            if m is None:
                S.stats[rcv, _S["validator_refused"]] += 1
                S.stats[rcv, _S[_REASON_COL.get(reason, "refused_other")]] += 1
                continue
            active = (not adv[rcv]) and (tcla or ra[rcv] > lim)
            if m.kind == mg.REQUEST:
                replies.append((rcv, m.sender))
                if active and sp.use_requests:
                    fuse_in.setdefault(rcv, []).append(m.to_info())
            elif m.kind == mg.REPLY:
                waited = S.agent(rcv).reply_awaited(m.sender)
                if sp.altruistic and step.valid[rcv, m.sender]:
                    S.agent(rcv).note_reply(m.sender, m.has_relative)
                if not adv[rcv] and (waited or active):
                    fuse_in.setdefault(rcv, []).append(m.to_info())
            elif active:  # PUSH (altruistic): used only if the own event is active
                fuse_in.setdefault(rcv, []).append(m.to_info())
        return fuse_in, replies

    def _request_to(self, S: _EstimatorState, step: "_Step", kind, r, j):
        """A message r -> j carrying r's measurement of j (if j is in r's D_r)."""
        if step.valid[r, j]:
            self._send(S, step.out, step.t, kind, r, j, step.vglob, float(step.rho[r, j]), float(step.phi[r, j]))
        else:
            self._send(S, step.out, step.t, kind, r, j, step.vglob)

    def _answer(self, S: _EstimatorState, step: "_Step", replies):
        """Always answer a request (principle 7), with our measurement of the requester if in D_r."""
        for (r, j) in replies:
            self._request_to(S, step, mg.REPLY, r, j)

    def _initiate(self, S: _EstimatorState, step: "_Step"):
        """Close exchanges that are complete or timed out, then start the ones whose event fires: TCLA
        (Alg. 13) requests every neighbour in D_r at every step; ECLA (Alg. 14) when R_A > R_A,lim (or
        E4/E5, or the opportunistic exchange) and no exchange of its own is open."""
        sp = self.spec
        N, t, valid = self.N, step.t, step.valid
        tcla = sp.method == "tcla"
        ra = gm.area_ratios(S.P, sp.robot_area)
        lim = S.ra_lim(sp, t)
        for r in range(N):
            self._close_or_retry(S, step, r)
        cand = ~sp.advanced & step.alive & valid.any(axis=1)
        opp = np.zeros(N, dtype=bool)
        if not tcla:
            S.met &= valid                      # an encounter ends when the neighbour leaves D_r
            waiting = np.array([a.waiting for a in S.agents])
            last_request = np.array([a.last_request for a in S.agents])
            cand &= ~waiting & (t - last_request >= sp.min_request_interval - 1e-9)
            if sp.opportunistic_fraction > 0.0:
                opp = cand & (ra > sp.opportunistic_fraction * lim) & (valid & ~S.met).any(axis=1)
            if not (sp.new_neighbour_event or sp.nd_min > 0):
                cand &= (ra > lim) | opp  # only E2 (+ opportunistic) configured
        for r in np.nonzero(cand)[0]:
            nb = np.nonzero(valid[r])[0]
            if not tcla:
                fired = (S.agent(r).event(S.P[r], nb.tolist(), S.x[r]) if S.budget is None else
                         S.budget.event(S.agent(r).trigger, S.P[r], nb.tolist(), S.x[r], t))
                if not fired and not (opp[r] and (S.budget is None or S.budget.claim(t, 2 * len(nb)))):
                    continue                        # (the group budget's window holds the opportunistic one too)
                S.met[r, nb] = True
            for j in nb:
                self._request_to(S, step, mg.REQUEST, r, int(j))
            if not tcla:
                S.agent(r).open_exchange(nb, t, sp.reply_timeout)
                S.stats[r, _S["requests_started"]] += 1

    def _push(self, S: _EstimatorState, step: "_Step"):
        """Altruistic pushes (principle 8) to the neighbours on a robot's help list that it sees."""
        for r in range(self.N):
            if not (step.alive[r] and S.agents[r].help):
                continue
            for j in sorted(S.agents[r].help):
                if S.budget is not None and not S.budget.push_allowed(step.t):
                    return
                if step.valid[r, j] and S.agent(r).push_due(j, step.t, self.spec.altruistic_period):
                    self._request_to(S, step, mg.PUSH, r, j)

    def _predict(self, S: _EstimatorState, odo, Xt):
        """Local prediction to t_{k+1}: the odometry EKF for every robot, the advanced robots' true motion."""
        sp, Ts, adv = self.spec, self.Ts, self.spec.advanced
        x, P = gm.odometry_predict(S.x, S.P, odo[:, 0], odo[:, 1], Ts, sp.a_v, sp.b_v, sp.a_w, sp.b_w, sp.q_p)
        if adv.any():
            th = Xt[adv, 2]
            mid = th + 0.5 * Ts * Xt[adv, 4]
            x[adv, 0] = Xt[adv, 0] + Ts * Xt[adv, 3] * np.cos(mid)
            x[adv, 1] = Xt[adv, 1] + Ts * Xt[adv, 3] * np.sin(mid)
            x[adv, 2] = gm.wrap(th + Ts * Xt[adv, 4])
            P[adv] = 0.0
        S.vprev = (x - S.x) / Ts
        S.vprev[:, 2] = gm.wrap(x[:, 2] - S.x[:, 2]) / Ts
        S.x = x
        S.P = P


@dataclass
class _Step:
    """What one step's phases share: time, own detections (rho, phi, valid), who is on the air, the
    global velocities sent with the messages, and the outbox being filled."""

    t: float
    rho: np.ndarray
    phi: np.ndarray
    valid: np.ndarray
    alive: np.ndarray
    vglob: np.ndarray
    out: list


# ---------------------------------------------------------------------------------------------------
# network
# ---------------------------------------------------------------------------------------------------

LOSS_REASONS = ("range", "loss", "dropout")


class _NetState:
    """Abstract state of Network: the messages in flight, and the run record (counters per robot, losses
    by reason, and the log entries as an append-only chain of tuples, shared between copies)."""

    def __init__(self, N: int):
        self.queue: list = []         # (deliver_t, sender, receiver, kind, raw)
        self.last_raw: dict = {}      # receiver -> last raw delivered to it
        self.faults_done: frozenset = frozenset()
        self.counts = mg.MessageLog(range(N), keep_entries=False)
        self.lost_by_reason = dict.fromkeys(LOSS_REASONS, 0)
        self.entries = ()             # () or (older chain, tuple of LogEntry)

    def __deepcopy__(self, memo):
        c = _NetState.__new__(_NetState)
        c.queue = list(self.queue)
        c.last_raw = dict(self.last_raw)
        c.faults_done = self.faults_done
        n = c.counts = copy.copy(self.counts)
        for name in ("sent", "received", "refused", "bytes_sent", "bytes_received"):
            setattr(n, name, dict(getattr(self.counts, name)))
        c.lost_by_reason = dict(self.lost_by_reason)
        c.entries = self.entries
        return c

    def entry_list(self) -> list:
        chunks, node = [], self.entries
        while node:
            node, chunk = node
            chunks.append(chunk)
        return [e for chunk in reversed(chunks) for e in chunk]


def _craft(kind, raw, own_dr):
    """A faulty copy of a delivered message (fault injection); bytes after the 79-byte pose message (the
    Luft factor fields) are kept."""
    if kind == "duplicate":
        return raw
    raw, tail = raw[:mg.WIRE_SIZE], raw[mg.WIRE_SIZE:]
    m = mg.decode(raw)
    if kind == "nan":
        m.pose = np.array([math.nan, m.pose[1], m.pose[2]])
    elif kind == "unknown_sender":
        m.sender = 999
    elif kind == "stale":
        m.seq = max(0, m.seq - 1)
    elif kind == "beyond_dr":
        m.seq = m.seq + 100000
        m.rho = float(own_dr) + 5.0
        m.phi = 0.0
    return mg.encode(m) + tail


class Network(LeafSystem):
    """Message delivery within C_r with latency, jitter, loss and dropout; logs every message in its
    state (output ports ``message_log``, a :class:`MessageLog`, and ``lost_by_reason``)."""

    def __init__(self, spec: GroupSpec, keep_entries: bool = True):
        super().__init__()
        self.spec = spec
        N = spec.N
        self.N = N
        self.Ts = float(spec.Ts)
        self.keep_entries = keep_entries
        self._maxm = 8 * N * N + 8
        self._rand = NoiseStream(spec.seed * 1000 + 29, self._maxm)
        self._faults = [(float(t), kind, int(r), int(p)) for (t, kind, r, p) in spec.faults
                        if kind != "sensor_beyond_dr"]
        self._out = self.DeclareAbstractInputPort("outbox", Value[object]([]))
        self._pose = self.DeclareVectorInputPort("true_pose", 3 * N)
        self._i = self.DeclareAbstractState(Value[object](_NetState(N)))
        self.DeclareAbstractOutputPort("inbox", lambda: Value[object]([]), self._calc_inbox)
        st = {self.all_state_ticket()}
        self.DeclareAbstractOutputPort("message_log", lambda: Value[object](mg.MessageLog(range(N))),
                                       self._calc_log, prerequisites_of_calc=st)
        self.DeclareAbstractOutputPort("lost_by_reason", lambda: Value[object]({}),
                                       lambda c, out: out.set_value(dict(self._state(c).lost_by_reason)),
                                       prerequisites_of_calc=st)
        self.DeclarePeriodicUnrestrictedUpdateEvent(self.Ts, 0.0, self._update)

    def _state(self, context) -> _NetState:
        return context.get_abstract_state(self._i).get_value()

    def _calc_log(self, context, out):
        st = self._state(context)
        log = copy.deepcopy(st.counts)
        log.keep_entries = self.keep_entries
        log.entries = st.entry_list()
        out.set_value(log)

    def message_log(self, context) -> mg.MessageLog:
        """Every message sent and received so far in this (sub)context's run."""
        return self.GetOutputPort("message_log").Eval(context)

    def lost_by_reason(self, context) -> dict:
        return self.GetOutputPort("lost_by_reason").Eval(context)

    def _route(self, context):
        """(delivered now [(snd, rcv, kind, raw)], remaining queue, sent [(ts, snd, rcv, kind, n, lost)],
        faults fired) -- a pure function of the context."""
        sp = self.spec
        t = context.get_time()
        st: _NetState = context.get_abstract_state(self._i).get_value()
        outbox = self._out.Eval(context)
        if not outbox and not st.queue and len(st.faults_done) == len(self._faults):
            return [], [], [], []
        sent = []
        queue = list(st.queue)
        if outbox:
            pose = self._pose.Eval(context).reshape(self.N, 3)
            k = int(round(t / self.Ts))
            u = self._rand.uniform(k) if (sp.loss > 0 or sp.jitter > 0) else None
            jit = np.abs(self._rand.normal(k)) if sp.jitter > 0 else None
            for idx, (ts, snd, rcv, kind, raw) in enumerate(outbox):
                q = idx % self._maxm
                if not (t < sp.dropout[snd] and t < sp.dropout[rcv]):
                    lost = "dropout"
                elif math.hypot(pose[snd, 0] - pose[rcv, 0], pose[snd, 1] - pose[rcv, 1]) > sp.comm_range:
                    lost = "range"
                elif sp.loss > 0 and u[q] < sp.loss:
                    lost = "loss"
                else:
                    lost = None
                sent.append((ts, snd, rcv, kind, len(raw), lost))
                if lost is None:
                    lat = sp.latency + (sp.jitter * jit[q] if jit is not None else 0.0)
                    queue.append((ts + lat, snd, rcv, kind, raw))
        due, remaining = [], []
        for item in queue:
            (due if item[0] <= t + 1e-9 else remaining).append(item)
        due.sort(key=lambda it: it[0])
        delivered = [(snd, rcv, kind, raw, True) for (_, snd, rcv, kind, raw) in due]
        fired = []
        crafted = []
        for fi, (tf, kind, r, p) in enumerate(self._faults):
            if fi in st.faults_done or t < tf - 1e-9:
                continue
            last = st.last_raw.get(r)
            if last is None:
                continue            # nothing to corrupt yet: wait for the first message to r
            head = mg.decode(last[:mg.WIRE_SIZE])
            sender = head.sender
            crafted.append((sender, r, head.kind,
                            _craft(kind, last, sp.detection_range[sender]), False))
            fired.append(fi)
        # a corrupted copy of the last message arrives before this step's genuine ones
        return crafted + delivered, remaining, sent, fired

    def _calc_inbox(self, context, out):
        delivered, _, _, _ = self._route(context)
        out.set_value([(snd, rcv, raw) for (snd, rcv, kind, raw, _) in delivered])

    def _update(self, context, state):
        t = context.get_time()
        delivered, remaining, sent, fired = self._route(context)
        S: _NetState = state.get_mutable_abstract_state(self._i).get_mutable_value()
        log = S.counts
        new = []
        for (ts, snd, rcv, kind, n, lost) in sent:
            log.tx(ts, snd, rcv, kind, n)
            if self.keep_entries:
                new.append(mg.LogEntry(ts, snd, "tx", rcv, kind, n))
            if lost is not None:
                log.lost += 1
                S.lost_by_reason[lost] += 1
        for (snd, rcv, kind, raw, genuine) in delivered:
            log.rx(t, rcv, snd, kind, len(raw))
            if self.keep_entries:
                new.append(mg.LogEntry(t, rcv, "rx", snd, kind, len(raw), int(mg.Reason.OK)))
            if genuine:
                S.last_raw[rcv] = raw
        if new:
            S.entries = (S.entries, tuple(new))
        S.queue = remaining
        if fired:
            S.faults_done = S.faults_done | frozenset(fired)
