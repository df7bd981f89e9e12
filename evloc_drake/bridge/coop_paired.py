"""The simulation paired with a run of several robots over the bridge: the group's estimators and network
on the inputs the bridges really had.

The pure simulation of the same diagram and seed (``scenarios.coop.run_coop``) drives the robots with
``GroupPlant``. Over the bridge the trajectories are the NXT emulators' (``--kind group``: GroupPlant's
robot model in lock-step with the bridges, within a fraction of a millimetre of the plant's while no command
is late), and an event-based exchange is sensitive to them: the pure simulation's own 120-s message count
moves between 116 and 148 (coop5_linear, ECLA) when the start poses move by 1 cm, because an encounter that
starts one step earlier or later changes which event fires and when. So a bridge run is also compared with
this *paired* simulation: the simulation's own
``CooperativeEstimators`` and ``Network`` (:mod:`evloc_drake.systems.group`), fed for every cycle k what
the bridges fed their agents at k: each robot's true state (from the arena frame), its odometry (encoders
plus the diagram's noise) and its detections of the others (7.1). What differs from the bridge run is then
only the bridge itself: the distributed agents, the UDP delivery and the wall-clock cycles.

:class:`RealisedInputs` plays the recorded inputs as ``GroupPlant``'s four output ports (value k at
t = k Ts, which is what the estimators' update at t_k reads from the plant: Drake handles the
publishes that end a step before the updates that start the next, so a logger at t_k and the update at t_k
see the same value). Replaying a pure simulation's own logged inputs gives back its estimates and its
messages exactly (``tests/test_hil_coop.py``).
"""
from __future__ import annotations

import numpy as np
from pydrake.systems.framework import LeafSystem


class RealisedInputs(LeafSystem):
    """Recorded group inputs as ``GroupPlant``'s ports ``state`` (5N), ``pose`` (3N), ``odometry`` (2N)
    and ``detections`` (2N^2: rho then phi, row = observer). ``state`` (K, N, 5), ``odometry`` (K, N, 2),
    ``rho`` / ``phi`` (K, N, N) [NaN = not detected]; at t the value of cycle round(t / Ts) (the last one
    after the end)."""

    def __init__(self, Ts: float, state, odometry, rho, phi):
        super().__init__()
        self.Ts = float(Ts)
        self.state = np.asarray(state, float)
        K, N, _ = self.state.shape
        self.odometry = np.asarray(odometry, float).reshape(K, N, 2)
        self.det = np.concatenate([np.asarray(rho, float).reshape(K, N * N),
                                   np.asarray(phi, float).reshape(K, N * N)], axis=1)
        self.K, self.N = K, N
        self.DeclareVectorOutputPort("state", 5 * N, lambda c, o: o.SetFromVector(self.state[self._k(c)].ravel()))
        self.DeclareVectorOutputPort("pose", 3 * N, lambda c, o: o.SetFromVector(self.state[self._k(c), :, :3].ravel()))
        self.DeclareVectorOutputPort("odometry", 2 * N,
                                     lambda c, o: o.SetFromVector(self.odometry[self._k(c)].ravel()))
        self.DeclareVectorOutputPort("detections", 2 * N * N, lambda c, o: o.SetFromVector(self.det[self._k(c)]))

    def _k(self, context) -> int:
        return min(int(round(context.get_time() / self.Ts)), self.K - 1)


def paired_simulation(sc, state, odometry, rho, phi, label: str = "paired simulation", keep_entries: bool = False):
    """The group's estimators and network on recorded inputs (:class:`RealisedInputs`), as ``run_coop``
    runs them (to ``sc.duration``, logged every ``log_period``); a
    :class:`~evloc_drake.scenarios.coop.tables.CoopResult`."""
    import time

    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import LogVectorOutput

    from evloc_drake.scenarios.coop import make_spec
    from evloc_drake.scenarios.coop.diagram import add_group_estimation
    from evloc_drake.scenarios.coop.tables import CoopResult
    from evloc_drake.systems.group import STAT_FIELDS
    spec = make_spec(sc)
    src = RealisedInputs(spec.Ts, state, odometry, rho, phi)
    N, K = src.N, src.K
    if N != spec.N:
        raise ValueError(f"recorded inputs of {N} robots for a diagram of {spec.N}")
    b = DiagramBuilder()
    b.AddSystem(src)
    est, net = add_group_estimation(b, spec, src, keep_entries)
    lp = sc.log_period
    logs = dict(est=LogVectorOutput(est.GetOutputPort("estimate"), b, lp),
                cov=LogVectorOutput(est.GetOutputPort("covariance"), b, lp),
                truth=LogVectorOutput(src.GetOutputPort("pose"), b, lp))
    sim = Simulator(b.Build())
    t0 = time.perf_counter()
    sim.Initialize()
    sim.AdvanceTo(sc.duration)         # as run_coop (K Ts may round above it and take one more step)
    ctx = sim.get_context()
    data = {k: lg.FindLog(ctx).data().T.copy() for k, lg in logs.items()}
    t = logs["est"].FindLog(ctx).sample_times().copy()
    net_ctx = net.GetMyContextFromRoot(ctx)
    log = net.message_log(net_ctx)
    stats = est.GetOutputPort("stats").Eval(est.GetMyContextFromRoot(ctx)).reshape(N, len(STAT_FIELDS))
    return CoopResult(
        label=label, scenario=sc, t=t, est=data["est"].reshape(-1, N, 3), P=data["cov"].reshape(-1, N, 3, 3),
        truth=data["truth"].reshape(-1, N, 3), advanced=spec.advanced.copy(),
        detection_range=spec.detection_range.copy(), sent=np.array([log.sent[i] for i in range(N)]),
        received=np.array([log.received[i] for i in range(N)]),
        bytes_sent=np.array([log.bytes_sent[i] for i in range(N)]), lost=int(log.lost),
        lost_by_reason=dict(net.lost_by_reason(net_ctx)),
        stats={k: stats[:, i].copy() for i, k in enumerate(STAT_FIELDS)}, contacts=np.zeros(N),
        wall_time=time.perf_counter() - t0, steps=K,
        entries=np.array([(e.t, e.robot, 1 if e.direction == "rx" else 0, e.peer, e.kind, e.nbytes)
                          for e in log.entries], dtype=float).reshape(-1, 6) if keep_entries else None)


def bridge_inputs(out, N: int):
    """The inputs each robot's bridge gave its agent, stacked: (state (K, N, 5), odometry (K, N, 2),
    rho (K, N, N), phi (K, N, N)) from ``out/robot_i/coop_bridge.npz``, K = the fewest cycles any ran."""
    from pathlib import Path
    z = [np.load(Path(out) / f"robot_{i}" / "coop_bridge.npz") for i in range(N)]
    K = min(len(zi["t"]) for zi in z)
    state = np.stack([zi["truth"][:K] for zi in z], axis=1)
    odo = np.stack([zi["odometry"][:K] for zi in z], axis=1)
    rho = np.stack([zi["rho"][:K] for zi in z], axis=1)
    phi = np.stack([zi["phi"][:K] for zi in z], axis=1)
    return state, odo, rho, phi
