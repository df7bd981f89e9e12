"""The coop diagram: :class:`GroupPlant` -> :class:`CooperativeEstimators` <-> :class:`Network`
(:mod:`evloc_drake.systems.group`), with C++ log sinks, from a :class:`CoopScenario`."""
import math

import numpy as np

from evloc_drake.scenarios.coop.config import CoopScenario


def make_spec(sc: CoopScenario):
    from evloc_drake.systems.group import GroupSpec
    R = sc.robots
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
        method=sc.coop.method, fusion=sc.coop.fusion, luft_third_party=sc.coop.luft_third_party,
        luft_second_order=sc.coop.luft_second_order, ra_lim=sc.coop.ra_lim, robot_area=sc.coop.robot_area,
        best_only=sc.coop.best_only, max_score=sc.coop.max_score or math.inf,
        use_requests=sc.coop.use_requests, altruistic=sc.coop.altruistic,
        altruistic_period=sc.coop.altruistic_period, min_request_interval=sc.coop.min_request_interval,
        new_neighbour_event=sc.coop.new_neighbour_event, nd_min=sc.coop.nd_min,
        opportunistic_fraction=sc.coop.opportunistic_fraction,
        covariance_model=sc.coop.covariance_model, gate=sc.coop.gate or math.inf,
        tcla_iterations=sc.coop.tcla_iterations, message_budget_per_min=sc.coop.message_budget_per_min if sc.coop.method == "ecla" else 0.0,
        faults=[(f.t, f.kind, f.robot - 1, f.peer - 1) for f in sc.faults])


def add_group_estimation(builder, spec, source, keep_entries: bool = True):
    """:class:`CooperativeEstimators` <-> :class:`Network` fed by ``source``'s ``state``, ``odometry``,
    ``detections`` and ``pose`` ports (the :class:`GroupPlant`, or recorded inputs). Returns
    ``(estimators, network)``."""
    from evloc_drake.systems.group import CooperativeEstimators, Network
    est = builder.AddSystem(CooperativeEstimators(spec))
    net = builder.AddSystem(Network(spec, keep_entries=keep_entries))
    for src, dst in (("state", "true_state"), ("odometry", "odometry"), ("detections", "detections")):
        builder.Connect(source.GetOutputPort(src), est.GetInputPort(dst))
    builder.Connect(net.GetOutputPort("inbox"), est.GetInputPort("inbox"))
    builder.Connect(est.GetOutputPort("outbox"), net.GetInputPort("outbox"))
    builder.Connect(source.GetOutputPort("pose"), net.GetInputPort("true_pose"))
    return est, net


def build_coop_diagram(sc: CoopScenario, keep_entries: bool = True, extend=None):
    """The diagram: GroupPlant -> CooperativeEstimators <-> Network, with C++ log sinks.
    Returns ``(diagram, parts)`` with parts = dict(plant, estimators, network, loggers). ``extend(builder,
    ports)``, when given, adds systems (the live view) reading the stacked ``truth``, ``estimate``,
    ``covariance`` and ``stats``."""
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import LogVectorOutput
    from evloc_drake.systems.group import GroupPlant
    spec = make_spec(sc)
    b = DiagramBuilder()
    plant = b.AddSystem(GroupPlant(spec))
    est, net = add_group_estimation(b, spec, plant, keep_entries)
    lp = sc.log_period
    loggers = dict(est=LogVectorOutput(est.GetOutputPort("estimate"), b, lp),
                   cov=LogVectorOutput(est.GetOutputPort("covariance"), b, lp),
                   truth=LogVectorOutput(plant.GetOutputPort("pose"), b, lp))
    if extend is not None:
        extend(b, {"truth": plant.GetOutputPort("pose"),
                   **{k: est.GetOutputPort(k) for k in ("estimate", "covariance", "stats")}})
    diagram = b.Build()
    return diagram, dict(plant=plant, estimators=est, network=net, loggers=loggers, spec=spec)
