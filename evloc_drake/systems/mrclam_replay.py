"""Drake replay diagram of the UTIAS MRCLAM data: odometry and range/bearing from the files, Vicon
ground truth for evaluation, messages through :class:`evloc_drake.systems.group.Network` (latency,
jitter, loss, communication range).

``MrclamReplay`` -- a thin LeafSystem around :class:`evloc_drake.estimation.mrclam_replay.ReplayCore` (all the math
    is there): at each periodic event (period Ts) it runs one grid step of dead reckoning, TCLA
    (Alg. 13) or ECLA (Alg. 14) for the five robots on the delivered messages and emits the new ones.
    Input: ``inbox`` (abstract, [(sender index, receiver index, raw)]).  Outputs: ``estimate`` (N*3),
    ``covariance`` (N*9, row-major 3x3 per robot), ``truth`` (N*3, Vicon on the grid, NaN where
    invalid), ``true_pose`` (N*3, the same with gaps held, for the network's range check) and
    ``outbox`` (abstract, [(t_stamp, sender index, receiver index, kind, raw)]).

Indices: the systems use 0-based robot indices (``i = robots.index(id)``); MRCLAM ids are 1..5.

Timing: the event at t_k = k Ts (simulator time; grid time ``core.t[k]``) runs step k, so the outputs
between t_k and t_{k+1} describe step k, and a log sample at t_{k+1} holds step k.  The network's inbox
has direct feed-through from the outbox, so a message emitted at step k with latency <= Ts arrives at
step k+1 and a request/reply round trip takes two steps; a latency in (Ts, 2 Ts] adds one step per way,
and so on.  Messages are counted as the thesis does, by the network's log: sent + received per robot,
so a lost message counts once (sent only).

``network=None`` builds the diagram without a Network and with synchronous in-process delivery: it
reproduces :func:`evloc_drake.estimation.mrclam_replay.replay` exactly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Optional

import numpy as np
from pydrake.common.value import Value
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import LogVectorOutput

from evloc_drake.data import mrclam as mc
from evloc_drake.estimation import mrclam_replay as replay_engine
from evloc_drake.estimation import messages as mg
from evloc_drake.validation import check_fields
from evloc_drake.systems.group import GroupSpec, Network

__all__ = ["NetworkConfig", "MrclamReplay", "network_spec", "build_mrclam_diagram", "run_mrclam_diagram"]


@dataclass(frozen=True)
class NetworkConfig:
    """The radio between the robots (fed to :class:`Network` through a :class:`GroupSpec`).  Loss and
    jitter are drawn from streams seeded with the replay config's ``seed``."""

    latency: float = 0.02          # [s]
    jitter: float = 0.0            # [s] scale of a half-normal extra delay
    loss: float = 0.0              # probability that a message is lost
    comm_range: float = math.inf   # C_r [m], true (Vicon) distance at transmission
    reply_timeout: float = 1.0     # [s] an ECLA requester gives up this long after its request

    def __post_init__(self):
        check_fields(self, {}, dict(latency=(0.0, 60.0, True), jitter=(0.0, 60.0, True), loss=(0.0, 1.0, True),
                                    comm_range=(0.0, math.inf, False), reply_timeout=(0.0, 600.0, False)),
                     prefix="NetworkConfig.")


def _hold_gaps(truth, valid, x0):
    """Truth with invalid samples replaced by the last valid one (the first valid, or x0, before it)."""
    out = truth.copy()
    for i in range(truth.shape[1]):
        ok = np.flatnonzero(valid[:, i])
        if not len(ok):
            out[:, i] = x0[i]
            continue
        j = np.maximum.accumulate(np.where(valid[:, i], np.arange(len(valid)), -1))
        out[:, i] = truth[np.where(j >= 0, j, ok[0]), i]
    return out


class MrclamReplay(LeafSystem):
    """One grid step of :class:`~evloc_drake.estimation.mrclam_replay.ReplayCore` per periodic event (see the module
    docstring for ports and timing)."""

    def __init__(self, core: replay_engine.ReplayCore):
        super().__init__()
        self.core = core
        N = self.N = core.N
        self.Ts = float(core.cfg.Ts)
        self.robots = core.robots
        x0 = np.array([core.x0[r] for r in core.robots])
        self._truth = np.where(core.valid[..., None], core.truth, np.nan)
        self._true_pose = _hold_gaps(core.truth, core.valid, x0)
        self._inbox = self.DeclareAbstractInputPort("inbox", Value[object]([]))
        self._i = self.DeclareAbstractState(Value[object](core.initial_state()))
        st = {self.all_state_ticket()}
        self.DeclareVectorOutputPort("estimate", 3 * N, self._calc_est, prerequisites_of_calc=st)
        self.DeclareVectorOutputPort("covariance", 9 * N, self._calc_cov, prerequisites_of_calc=st)
        self.DeclareVectorOutputPort("truth", 3 * N, self._calc_truth, prerequisites_of_calc=st)
        self.DeclareVectorOutputPort("true_pose", 3 * N, self._calc_true_pose, prerequisites_of_calc=st)
        self.DeclareAbstractOutputPort("outbox", lambda: Value[object]([]), self._calc_outbox,
                                       prerequisites_of_calc=st)
        self.DeclarePeriodicUnrestrictedUpdateEvent(self.Ts, 0.0, self._update)

    def state(self, context) -> replay_engine.ReplayState:
        return context.get_abstract_state(self._i).get_value()

    def _k(self, context) -> int:
        return min(max(self.state(context).k, 0), self.core.K - 1)

    def _calc_est(self, context, out):
        out.SetFromVector(self.core.poses(self.state(context))[0].ravel())

    def _calc_cov(self, context, out):
        out.SetFromVector(self.core.poses(self.state(context))[1].ravel())

    def _calc_truth(self, context, out):
        out.SetFromVector(self._truth[self._k(context)].ravel())

    def _calc_true_pose(self, context, out):
        out.SetFromVector(self._true_pose[self._k(context)].ravel())

    def _calc_outbox(self, context, out):
        S = self.state(context)
        col, ts = self.core.col, S.k * self.Ts
        out.set_value([(ts, col[snd], col[rcv], kind, raw) for (snd, rcv, kind, raw) in S.outbox])

    def _update(self, context, state):
        k = int(round(context.get_time() / self.Ts))
        S: replay_engine.ReplayState = state.get_mutable_abstract_state(self._i).get_mutable_value()
        if k >= self.core.K or k != S.k + 1:
            S.outbox = []          # past the data (or a repeated event): hold
            return
        inbox = []
        if self.core.delivery == "async" and self._inbox.HasValue(context):
            ids = self.robots
            inbox = [(ids[s], ids[r], raw) for (s, r, raw) in self._inbox.Eval(context)]
        self.core.step(S, k, inbox)


def network_spec(core: replay_engine.ReplayCore, net: NetworkConfig) -> GroupSpec:
    """The :class:`GroupSpec` of the five MRCLAM robots for :class:`Network` (only the network fields
    and x0/advanced/D_r matter to it); seeded with the replay config's seed."""
    cfg = core.cfg
    return GroupSpec(x0=np.array([core.x0[r] for r in core.robots]),
                     advanced=np.array([r in cfg.advanced for r in core.robots]),
                     detection_range=np.full(core.N, cfg.max_range), Ts=cfg.Ts, seed=cfg.seed,
                     comm_range=net.comm_range, latency=net.latency, jitter=net.jitter, loss=net.loss,
                     reply_timeout=net.reply_timeout)


@dataclass
class MrclamDiagram:
    diagram: object
    core: replay_engine.ReplayCore
    replay: MrclamReplay
    network: Optional[Network]
    loggers: dict                  # port name -> VectorLogSink


def build_mrclam_diagram(data: mc.MrclamDataset, cfg: replay_engine.ReplayConfig,
                         network: Optional[NetworkConfig] = NetworkConfig()) -> MrclamDiagram:
    """MrclamReplay <-> Network (``network=None``: no network, synchronous delivery), with
    ``LogVectorOutput`` sinks (period Ts) on ``estimate``, ``covariance`` and ``truth``."""
    delivery = "sync" if network is None else "async"
    core = replay_engine.ReplayCore(data, cfg, delivery=delivery,
                         reply_timeout=network.reply_timeout if network is not None else 1.0)
    b = DiagramBuilder()
    rp = b.AddSystem(MrclamReplay(core))
    rp.set_name("mrclam_replay")
    net = None
    if network is not None:
        net = b.AddSystem(Network(network_spec(core, network), keep_entries=cfg.keep_log))
        net.set_name("network")
        b.Connect(rp.GetOutputPort("outbox"), net.GetInputPort("outbox"))
        b.Connect(rp.GetOutputPort("true_pose"), net.GetInputPort("true_pose"))
        b.Connect(net.GetOutputPort("inbox"), rp.GetInputPort("inbox"))
    loggers = {name: LogVectorOutput(rp.GetOutputPort(name), b, cfg.Ts)
               for name in ("estimate", "covariance", "truth")}
    return MrclamDiagram(b.Build(), core, rp, net, loggers)


def _relabel(log: mg.MessageLog, robots) -> mg.MessageLog:
    """The network's log (0-based indices) with the MRCLAM robot ids."""
    out = mg.MessageLog(robots, keep_entries=log.keep_entries)
    for i, r in enumerate(robots):
        out.sent[r], out.received[r], out.refused[r] = log.sent[i], log.received[i], log.refused[i]
        out.bytes_sent[r], out.bytes_received[r] = log.bytes_sent[i], log.bytes_received[i]
    out.lost = log.lost
    out.entries = [replace(e, robot=robots[e.robot], peer=robots[e.peer]) for e in log.entries]
    return out


def run_mrclam_diagram(data: mc.MrclamDataset, cfg: replay_engine.ReplayConfig,
                       network: Optional[NetworkConfig] = NetworkConfig()) -> replay_engine.ReplayResult:
    """Simulate :func:`build_mrclam_diagram` over the whole grid and return the same
    :class:`~evloc_drake.estimation.mrclam_replay.ReplayResult` as :func:`~evloc_drake.estimation.mrclam_replay.replay` (so
    ``rmse``, ``group_rmse``, ``messages`` and ``nees_position`` apply).  Messages come from the
    network's log (sent + received; lost = sent only); with ``network=None`` from the in-process log."""
    d = build_mrclam_diagram(data, cfg, network)
    core, K, N = d.core, d.core.K, d.core.N
    sim = Simulator(d.diagram)
    sim.AdvanceTo(K * cfg.Ts)
    ctx = sim.get_context()
    logs = {n: lg.FindLog(ctx) for n, lg in d.loggers.items()}
    tl = logs["estimate"].sample_times()
    # the sample at t_{k+1} holds step k
    idx = np.searchsorted(tl, (np.arange(K) + 1) * cfg.Ts - 1e-9 * cfg.Ts)
    if len(idx) and (idx[-1] >= len(tl) or not np.allclose(tl[idx], (np.arange(K) + 1) * cfg.Ts)):
        raise RuntimeError("logged samples do not cover the replay grid")
    est = logs["estimate"].data()[:, idx].T.reshape(K, N, 3)
    P = logs["covariance"].data()[:, idx].T.reshape(K, N, 3, 3)
    S = d.replay.state(d.replay.GetMyContextFromRoot(ctx))
    log = (_relabel(d.network.message_log(d.network.GetMyContextFromRoot(ctx)), core.robots)
           if d.network is not None else S.log)
    res = core.result(est, P, log, S)
    res.diagram_truth = logs["truth"].data()[:, idx].T.reshape(K, N, 3)
    return res
