"""Turn a :class:`~evloc_drake.scenarios.config.Scenario` into Drake diagrams.

Two halves, following the station pattern of Drake's manipulation examples:

* :func:`make_estimator` — the robot-side estimator as one sub-diagram with the same named ports in
  simulation, replay and over the HIL bridge: inputs ``u``, ``z_v``, ``global_reply``,
  ``control_error``, ``n_sat``; outputs ``estimate``, ``pose_velocity``, ``pose_covariance``,
  ``covariance``, ``stats``, ``request``, ``ra``.
* :func:`build_simulation` — plant, sensors, navigation, global sensor and link around that estimator,
  with loggers. :func:`run_scenario` simulates it and returns logs and metrics.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, DiscreteTimeDelay, LogVectorOutput

from evloc_drake.analysis import metrics
from evloc_drake.estimation.qr_tables import DEFAULT_PROFILE_R_THETA, default_qr
from evloc_drake.estimation.variants import make_filter
from evloc_drake.models import params as robot_models
from evloc_drake.scenarios.config import Scenario
from evloc_drake.estimation.gating import InnovationGate
from evloc_drake.estimation.global_fusion import AdaptiveNoiseKernel, MotionNoiseKernel
from evloc_drake.scenarios.profiles import resolve_profile
from evloc_drake.scenarios.world import ESTIMATE_LAG
from evloc_drake.systems.filters import LocalizationFilter
from evloc_drake.systems.link import GlobalSensorLink, LinkTiming
from evloc_drake.systems.ports import FILTER_STATS, LINK_STATS, REPLY
from evloc_drake.systems.timed_link import TimedGlobalLink
from evloc_drake.systems.triggers import (AbruptMotionInhibit, CountingGate, EllipseAreaTrigger, GpsGate, get_trigger,
                                          make_trigger)
from evloc_drake.validation import ConfigError


def robot_params(scenario: Scenario, assumed: bool):
    """The true robot (assumed=False) or the robot as its calibration believes it to be."""
    base = robot_models.DIFFERENTIAL_NXT if scenario.robot.kind == "differential" else robot_models.ACKERMANN_NXT
    if not assumed:
        return base
    r = base.wheel_radius * (1.0 + scenario.robot.wheel_radius_error)
    if scenario.robot.kind == "differential":
        return robot_models.DifferentialParams(body_width=base.body_width, body_length=base.body_length,
                                    wheel_track=base.wheel_track * (1.0 + scenario.robot.track_error),
                                    wheel_radius=r)
    return robot_models.AckermannParams(b=base.b, c=base.c, wheelbase=base.wheelbase * (1.0 + scenario.robot.track_error),
                             wheel_radius=r, max_steer=base.max_steer)


def make_kernel(scenario: Scenario):
    """The filter kernel named in the scenario, with Table 8.1/8.2 Q/R and the YAML overrides, wrapped
    for the motion process noise (``filter.process_noise: motion``) and the adaptive R_v."""
    scenario = resolve_profile(scenario)
    f = scenario.filter
    qr = default_qr(f.name)
    qr = {k: (np.array(v, float) if v is not None else None) for k, v in qr.items()}
    if f.Q:
        qr["Q"] = np.diag(f.Q)
    if f.R_v:
        qr["R_v"] = np.diag(f.R_v)
    if f.R_p:
        qr["R_p"] = np.diag(f.R_p)
    elif scenario.profile == "default" and qr.get("R_p") is not None:    # the camera's heading sigma
        qr["R_p"] = np.array(qr["R_p"], float)
        qr["R_p"][2, 2] = max(qr["R_p"][2, 2], DEFAULT_PROFILE_R_THETA)
    if qr.get("Q") is not None:
        qr["Q"] = qr["Q"] * f.q_scale
    for k in ("R_v", "R_p"):
        if qr.get(k) is not None:
            qr[k] = qr[k] * f.r_scale
    if f.P0 and qr.get("P0") is not None:     # the pose block of the initial covariance
        P0 = np.array(qr["P0"], float)
        P0 = np.diag(P0) if P0.ndim == 1 else P0.copy()
        P0[:3, :3] = np.diag(f.P0)
        qr["P0"] = P0
    motion = f.process_noise == "motion"
    if motion and qr.get("Q") is not None:
        # the pose noise comes from the odometry error model; keep the table's x, y value as a small
        # time-based floor for theta too (Table 8.1's theta term is the time-growing part it replaces)
        Q = np.array(qr["Q"], float)
        Q = np.diag(Q) if Q.ndim == 1 else Q.copy()
        Q[2, 2] = Q[0, 0]
        qr["Q"] = Q
    assumed = robot_params(scenario, assumed=True)
    kernel = make_filter(f.name, assumed, scenario.Ts, qr)
    if motion:
        kernel = MotionNoiseKernel(kernel, odometry_error_model(scenario, kernel, assumed),
                                   accelerometers=accelerometer_model(scenario, assumed))
    if f.adaptive_noise:                     # outermost: its scale covers the motion noise too
        kernel = AdaptiveNoiseKernel(kernel)
    return kernel, qr


#: priors of the odometry error model (not the simulated robot's true errors): calibration by ref. [121]
#: to about 1 % in radius and 2 % in track / wheelbase, the gyro's residual bias after the static test
#: of §8.1.3 about 0.06 deg/s, its white rate noise 0.02 rad/s per sample (the assumed sensor noise)
RADIUS_PRIOR, TRACK_PRIOR, GYRO_BIAS_PRIOR, GYRO_NOISE_PRIOR = 0.01, 0.02, 0.001, 0.02
#: the accelerometers' assumed white noise per axis [m/s^2] (the sensor default) and residual bias after the
#: static calibration [m/s^2] (the scenario's default ``sensors.accel_bias``, which the simulated suite applies
#: to every axis; a bias common to the axes moves the speed only; independent per-axis biases, which would also
#: bias the yaw rate, are not modelled)
ACCEL_NOISE_PRIOR, ACCEL_BIAS_PRIOR = 0.05, 0.003


def accelerometer_model(scenario: Scenario, assumed):
    """``(Sigma_u, b_u)`` of the local KF's accelerometer input (the assumed noise plus the 9.81/200 m/s^2
    resolution's rounding, models.odometry_error.accelerometer_input_statistics)."""
    from evloc_drake.models import odometry_error as odo
    from evloc_drake.models.sensors import AccelConfig
    var = ACCEL_NOISE_PRIOR ** 2 + AccelConfig().resolution ** 2 / 12.0
    if scenario.robot.kind == "differential":
        return odo.accelerometer_input_statistics("differential", var, assumed.gamma, assumed.lam)
    return odo.accelerometer_input_statistics("ackermann", var)


def odometry_error_model(scenario: Scenario, kernel, assumed):
    """The :mod:`~evloc_drake.models.odometry_error` model of the robot for ``kernel``: the encoder's and
    the gyro's shares of the fused yaw rate come from the kernel's R_v."""
    from evloc_drake.models import odometry_error as odo
    zv = np.asarray(getattr(kernel, "R_v", np.zeros((0, 0))))
    if zv.shape == (4, 4):
        w_enc, w_gyr = odo.fused_yaw_weights(zv)
    else:                                     # encoder-only baselines: pure odometry
        w_enc, w_gyr = 1.0, 0.0
    common = dict(k_wheel=odo.WHEEL_SLIP_PRIOR, sigma_radius=RADIUS_PRIOR, heading_weight=w_enc, gyro_weight=w_gyr,
                  gyro_bias_sigma=GYRO_BIAS_PRIOR if w_gyr > 0 else 0.0,
                  gyro_noise_sigma=GYRO_NOISE_PRIOR if w_gyr > 0 else 0.0, Ts=scenario.Ts,
                  accel_bias_sigma=ACCEL_BIAS_PRIOR)
    if scenario.robot.kind == "differential":
        return odo.DifferentialOdometryError(track=assumed.wheel_track, sigma_track=TRACK_PRIOR, **common)
    # the tyre coefficients' priors: 1 sigma = the magnitudes of the plant's bicycle/tyre model (AckermannSlip)
    from evloc_drake.systems.plants import AckermannSlip
    tyres = AckermannSlip()
    return odo.AckermannOdometryError(wheelbase=assumed.wheelbase, sigma_wheelbase=TRACK_PRIOR,
                                      lateral_offset_sigma=0.5 * assumed.wheelbase,
                                      sigma_side_slip=tyres.lateral, sigma_understeer=tyres.understeer, **common)


def make_estimator(scenario: Scenario, kernel=None, qr=None):
    """The estimator sub-diagram: filter + event trigger chain (see module docstring for ports)."""
    scenario = resolve_profile(scenario)
    if kernel is None:
        kernel, qr = make_kernel(scenario)
    b = DiagramBuilder()
    x0 = initial_estimate(scenario, kernel)
    P0 = qr.get("P0") if qr and qr.get("P0") is not None else np.eye(kernel.n) * 1e-6
    trig = scenario.trigger
    local_only = get_trigger(trig.kind).local_only
    correction = "none" if scenario.global_sensor == "none" or local_only else scenario.filter.correction
    f = scenario.filter
    innovation_gate = None
    if f.gate == "chi2" and correction != "none":
        innovation_gate = InnovationGate(prob=f.gate_prob, recover_after=f.gate_recover_after)
    filt = b.AddNamedSystem("filter", LocalizationFilter(
        kernel, scenario.Ts, x0, P0, correction=correction, delay_compensation=f.delay_compensation,
        R_p=qr.get("R_p") if qr else None, gate=innovation_gate, history_horizon=f.history_horizon,
        fix_error=fix_error_model(scenario) if correction == "kalman" else None))
    area = robot_params(scenario, assumed=False).area
    from evloc_drake.systems.budget_trigger import BudgetEvent, resolve_turn_sigma
    if isinstance(trig, BudgetEvent) and trig.turn_guard and not trig.turn_sigma > 0:
        trig = resolve_turn_sigma(trig, global_heading_sigma(scenario))   # the global sensor's heading sigma
    ev = b.AddNamedSystem(f"{trig.kind}_event", make_trigger(trig, robot_area=area, Ts=scenario.Ts))
    _connect_from_filter(b, filt, ev)
    # the ratio R_A is always reported, whatever fires the request
    if ev.HasOutputPort("ra"):
        ra = ev
    else:
        ra = b.AddNamedSystem("ra_monitor", EllipseAreaTrigger(area, 1e300))
        _connect_from_filter(b, filt, ra)
    request = ev.GetOutputPort("request")
    if _gates_on_n_sat(scenario.global_sensor):
        gate = b.AddNamedSystem("gps_gate", GpsGate(trig.n_sat_min, scenario.Ts))
        b.Connect(request, gate.GetInputPort("request"))
        b.ExportInput(gate.GetInputPort("n_sat"), "n_sat")
        request = gate.GetOutputPort("request")
    if trig.abrupt_motion and not local_only:
        gate = b.AddNamedSystem("abrupt_motion", AbruptMotionInhibit(trig.abrupt_threshold,
                                                                      trig.abrupt_holdoff, scenario.Ts))
        b.Connect(request, gate.GetInputPort("request"))
        b.ExportInput(gate.GetInputPort("control_error"), "control_error")
        request = gate.GetOutputPort("request")
    if filt.u_dim > 0:
        b.ExportInput(filt.GetInputPort("u"), "u")
    b.ExportInput(filt.GetInputPort("z_v"), "z_v")
    b.ExportInput(filt.GetInputPort("global_reply"), "global_reply")
    for name in ("estimate", "pose_velocity", "pose_covariance", "covariance", "stats"):
        b.ExportOutput(filt.GetOutputPort(name), name)
    b.ExportOutput(request, "request")
    b.ExportOutput(ra.GetOutputPort("ra"), "ra")
    d = b.Build()
    d.set_name("estimator")
    return d, filt


def fix_error_model(scenario: Scenario):
    """The GPS bias as a :class:`~evloc_drake.estimation.global_fusion.CorrelatedFixError`, from the GPS
    sensor model's own bias process (``filter.fix_bias: consider`` with ``global_sensor: gps``), or None."""
    if scenario.filter.fix_bias != "consider" or scenario.global_sensor != "gps":
        return None
    from evloc_drake.estimation.global_fusion import CorrelatedFixError
    from evloc_drake.models.sensors import gps_bias_statistics
    from evloc_drake.scenarios.world import sensor_configs
    gps = sensor_configs(scenario)[5]
    var, tau = gps_bias_statistics(gps)
    return CorrelatedFixError(var, tau, fix_period=1.0 / gps.rate) if var > 0.0 else None


def global_heading_sigma(scenario: Scenario):
    """The heading sigma [rad] of the scenario's global fix, its kind's ``heading_sigma`` hook (the camera's
    ``sensors.camera_noise_theta``, the GPS's at its reference satellite count); None without a global
    sensor; ConfigError for a kind registered without the hook (the turn guard would be off unseen)."""
    from evloc_drake.scenarios.world import get_global_sensor
    if scenario.global_sensor == "none":
        return None
    kind = get_global_sensor(scenario.global_sensor)
    if kind.heading_sigma is None:
        raise ConfigError(f"global_sensor={kind.name} registers no heading_sigma, which trigger.turn_guard needs: "
                          "set trigger.turn_sigma > 0 (rad) or trigger.turn_guard=false")
    return kind.heading_sigma(scenario)


def _gates_on_n_sat(global_sensor):
    from evloc_drake.scenarios.world import get_global_sensor
    return global_sensor != "none" and get_global_sensor(global_sensor).n_sat


def _connect_from_filter(b, filt, system):
    """Connect each input of ``system`` to the filter's output of the same name (a trigger reads
    ``pose_covariance``, ``estimate``, ``stats``, ...); ConfigError naming any input left without one."""
    for i in range(system.num_input_ports()):
        port = system.get_input_port(i)
        if not filt.HasOutputPort(port.get_name()):
            raise ConfigError(f"trigger input {port.get_name()!r} has no filter output of that name; the filter "
                              f"outputs {', '.join(filt.get_output_port(j).get_name() for j in range(filt.num_output_ports()))}")
        b.Connect(filt.GetOutputPort(port.get_name()), port)


def initial_estimate(scenario: Scenario, kernel):
    """Kernel state with the robot's known start pose and zero velocity."""
    from evloc_drake.scenarios.world import start_pose
    x0 = np.zeros(kernel.n)
    i = kernel.pose_index
    x0[i[0]], x0[i[1]], x0[i[2]] = start_pose(scenario)
    return x0


@dataclass
class SimulationHandles:
    diagram: object
    estimator: object
    filter: object
    loggers: dict = field(default_factory=dict)
    systems: dict = field(default_factory=dict)


def _world_systems(scenario: Scenario):
    """Plant, sensor suite, navigator and global sensor for a scenario (import here: optional parts)."""
    from evloc_drake.scenarios import world
    return world.make_world(scenario)


def build_simulation(scenario: Scenario, extend=None) -> SimulationHandles:
    """The simulation diagram; ``extend(builder, ports)``, when given, adds systems (the live view of
    :mod:`evloc_drake.scenarios.live_view`) reading ``ports``: ``truth`` (aligned with the estimate),
    ``estimate``, ``pose_covariance``, ``stats`` and ``request``."""
    scenario = resolve_profile(scenario)
    kernel, qr = make_kernel(scenario)
    b = DiagramBuilder()
    est_diagram, filt = make_estimator(scenario, kernel, qr)
    est = b.AddNamedSystem("estimator", est_diagram)
    w = _world_systems(scenario)
    for name, sys_ in w.systems.items():
        b.AddNamedSystem(name, sys_)
    w.connect(b, est, kernel)
    link = None
    if scenario.global_sensor != "none":
        timing = LinkTiming.preset(scenario.link.kind, latency=scenario.link.latency, jitter=scenario.link.jitter,
                                   loss=scenario.link.loss, bitrate=scenario.link.bitrate,
                                   timeout=scenario.link.timeout)
        if w.sampler is not None:
            # the sensor is sampled at its capture instant from the true-pose history (systems/timed_link.py)
            link = b.AddNamedSystem("link", TimedGlobalLink(timing, w.sampler, seed=scenario.seed * 1000 + 7,
                                                            Ts=scenario.Ts, request_lag_steps=ESTIMATE_LAG,
                                                            apply_lag_steps=ESTIMATE_LAG - 1))
            b.Connect(w.systems["plant"].GetOutputPort("pose"), link.GetInputPort("true_pose"))
        else:
            # a registered sensor without a sampler: its output is sampled when the request is sent
            link = b.AddNamedSystem("link", GlobalSensorLink(timing, seed=scenario.seed * 1000 + 7, Ts=scenario.Ts,
                                                             layout=w.layout))
            b.Connect(w.measurement_port, link.GetInputPort("measurement"))
        b.Connect(est.GetOutputPort("request"), link.GetInputPort("request"))
        b.Connect(est.GetOutputPort("pose_velocity"), link.GetInputPort("pose_velocity"))
        b.Connect(link.GetOutputPort("global_reply"), est.GetInputPort("global_reply"))
    else:
        zero = b.AddNamedSystem("no_global", ConstantVectorSource(REPLY.zeros()))
        b.Connect(zero.get_output_port(), est.GetInputPort("global_reply"))
    lp = scenario.log_period
    # the estimate after the update at t_k is the pose at t_{k-1}, the plant's state the pose at
    # t_{k+1}. A one-step DiscreteTimeDelay (C++, no Python cost) outputs after t_k what it sampled at
    # t_{k-1}, i.e. the pose at t_{k-1}: ESTIMATE_LAG = 2 logged samples, aligned at any log period
    n_truth = w.truth_port.size()
    lag = b.AddNamedSystem("truth_delay", DiscreteTimeDelay(scenario.Ts, ESTIMATE_LAG - 1, n_truth))
    b.Connect(w.truth_port, lag.get_input_port())
    loggers = {
        "truth": LogVectorOutput(lag.get_output_port(), b, lp),
        "estimate": LogVectorOutput(est.GetOutputPort("pose_velocity"), b, lp),
        "pose_covariance": LogVectorOutput(est.GetOutputPort("pose_covariance"), b, lp),
        "ra": LogVectorOutput(est.GetOutputPort("ra"), b, lp),
        "stats": LogVectorOutput(est.GetOutputPort("stats"), b, lp),
    }
    if link is not None:
        loggers["link"] = LogVectorOutput(link.GetOutputPort("link_stats"), b, lp)
        loggers["reply"] = LogVectorOutput(link.GetOutputPort("global_reply"), b, lp)
    if extend is not None:
        extend(b, {"truth": lag.get_output_port(), "estimate": est.GetOutputPort("pose_velocity"),
                   **{k: est.GetOutputPort(k) for k in ("pose_covariance", "stats", "request")}})
    d = b.Build()
    return SimulationHandles(d, est, filt, loggers, dict(w.systems, link=link))


@dataclass
class RunResult:
    label: str
    scenario: Scenario
    t: np.ndarray
    truth: np.ndarray          # (N, 3+) true pose
    estimate: np.ndarray       # (N, 5) x, y, theta, vx_W, vy_W
    pose_cov: np.ndarray       # (N, 3, 3)
    ra: np.ndarray             # (N,)
    stats: np.ndarray          # (N, FILTER_STATS.size)
    link: np.ndarray           # (N, LINK_STATS.size), zeros without a link
    wall_time: float
    replies: np.ndarray = None  # (N, REPLY.size) last delivered global reply at each sample
    metrics: metrics.RunMetrics = None
    gates: dict = field(default_factory=dict)   # request gate -> (s closed, s it held a request)

    @property
    def realtime_factor(self):
        return self.scenario.duration / self.wall_time if self.wall_time > 0 else float("inf")

    def distance_travelled(self):
        """Cumulative true distance along the run (m)."""
        d = np.hypot(np.diff(self.truth[:, 0]), np.diff(self.truth[:, 1]))
        return np.r_[0.0, np.cumsum(d)]

    def lap_errors(self, lap_length):
        """Mean position error in each lap of ``lap_length`` metres of true travel."""
        lap = np.floor(self.distance_travelled() / lap_length).astype(int)
        e = metrics.position_errors(self.truth[:, :3], self.estimate[:, :3])
        return np.array([e[lap == k].mean() for k in range(lap.max() + 1)])

    def event_times(self):
        """Times at which a global correction was applied."""
        c = self.stats[:, FILTER_STATS.global_corrections]
        idx = np.nonzero(np.diff(c) > 0)[0] + 1
        return self.t[idx]


def _progress(label, frac, t0, stream):
    width = 30
    n = int(frac * width)
    el = time.perf_counter() - t0
    stream.write(f"\r{label[:24]:<24} [{'#' * n}{'.' * (width - n)}] {100 * frac:5.1f}% {el:6.1f}s")
    stream.flush()


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def run_scenario(scenario: Scenario, label=None, progress=False, chunks=50, extend=None,
                 realtime_rate=0.0) -> RunResult:
    """Simulate one scenario with Drake's Simulator; progress bar on stderr when asked. ``extend``: see
    :func:`build_simulation`; ``realtime_rate`` > 0 paces the run at that multiple of real time."""
    label = label or scenario.name
    scenario = resolve_profile(scenario)
    h = build_simulation(scenario, extend)
    sim = Simulator(h.diagram)
    if realtime_rate > 0:
        sim.set_target_realtime_rate(realtime_rate)
    sim.Initialize()
    t0 = time.perf_counter()
    bar = progress and _is_terminal(sys.stderr)       # no \r frames into pipes and log files
    for i in range(1, chunks + 1):
        sim.AdvanceTo(scenario.duration * i / chunks)
        if bar:
            _progress(label, i / chunks, t0, sys.stderr)
    wall = time.perf_counter() - t0
    if bar:
        sys.stderr.write("\n")
    elif progress:
        sys.stderr.write(f"{label}: {scenario.duration:.0f} s simulated in {wall:.1f} s\n")
    ctx = sim.get_context()

    def log(name):
        lg = h.loggers[name].FindLog(ctx)
        return lg.sample_times(), lg.data().T

    t, truth = log("truth")
    _, est = log("estimate")
    _, pc = log("pose_covariance")
    _, ra = log("ra")
    _, st = log("stats")
    link = log("link")[1] if "link" in h.loggers else np.zeros((len(t), LINK_STATS.size))
    replies = log("reply")[1] if "reply" in h.loggers else None
    # drop the first ESTIMATE_LAG ticks, before the delayed truth holds the initial pose
    L = int(np.searchsorted(t, ESTIMATE_LAG * scenario.Ts - 1e-9))
    n = min(len(t), len(est))
    sl = slice(L, n)
    res = RunResult(label, scenario, t[sl], truth[sl], est[sl], pc[sl].reshape(-1, 3, 3), ra[sl, 0], st[sl],
                    link[sl], wall, None if replies is None else replies[sl])
    if h.systems.get("link") is not None and not get_trigger(scenario.trigger.kind).local_only:
        res.gates = gate_seconds(h.estimator, ctx)       # gates matter only where a request can go out
    queries = int(link[-1, LINK_STATS.requests]) if len(link) else 0
    nbytes = int(link[-1, LINK_STATS.bytes]) if len(link) else 0
    origin = (0.0, 0.0)
    res.metrics = metrics.run_metrics(label, res.t, res.truth[:, :3], res.estimate[:, :3], res.pose_cov,
                                      global_queries=queries, link_bytes=nbytes, origin=origin)
    if res.gates:
        res.metrics.request_held_s = round(sum(held for _, held in res.gates.values()), 6)
    return res


def gate_seconds(estimator, root_context):
    """``{gate: (s closed, s it held a request)}`` for the request gates (every
    :class:`~evloc_drake.systems.triggers.CountingGate`) in the estimator diagram, by system name."""
    out = {}
    for gate in estimator.GetSystems():
        if isinstance(gate, CountingGate):
            out[gate.get_name()] = gate.held_seconds(gate.GetMyContextFromRoot(root_context))
    return out
