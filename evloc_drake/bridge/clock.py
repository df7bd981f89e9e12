"""Clocks, per-cycle timing, and the HIL station: run the estimator against the wire or a recording.

* Wall-clock mode: the simulator is paced with ``set_target_realtime_rate(1)`` and advanced one
  period at a time; after each period the lag behind the wall clock is measured, and every cycle
  that finishes more than one period late is a missed 50 ms deadline (:class:`RealtimeReport`).
* Per-cycle timing like the thesis's NXT test (Fig. 9.13): :class:`TaskTimer` sums, per period,
  the time spent reading (bridge subscribers and adapters), in the filter kernel, in control
  (navigation / set-point follower) and writing (publishers, recording), and reports the mean, the
  worst cycle and the sum of the per-task maxima (the bound the thesis compares with Ts).
* Replay: :func:`replay_hil` rebuilds the same diagram on a ``CanInterface(replay=...)`` and a
  ``MavlinkInterface(replay=...)``; the recorded frames come back at the poll ticks that consumed
  them live, so the estimates are reproduced exactly, without pacing (message-timed).

:func:`build_hil` is the station: the core's estimator (``scenarios.builder.make_estimator``, the
same ports as in simulation) fed by the CAN sensor adapters, the global pose from GPS over MAVLink
or from the CAN request/reply link, the core's waypoint navigator (or an external controller's
set-points) driving the brick's PWM over CAN, and the estimate published on CAN and MAVLink.
"""
from __future__ import annotations

import dataclasses
import gc
import json
import math
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

_ACTIVE = None


def timed(task: str, fn):
    """Wrap an event handler so that, while a :class:`TaskTimer` is active, its run time is
    charged to ``task`` in the cycle of the event's time. No cost beyond one check otherwise."""
    def handler(context, *args):
        tm = _ACTIVE
        if tm is None:
            return fn(context, *args)
        t0 = time.perf_counter()
        r = fn(context, *args)
        tm.add(task, time.perf_counter() - t0, context.get_time())
        return r
    return handler


class TaskTimer:
    """Per-cycle wall time of the tasks read / filter / control / write (thesis Fig. 9.13)."""

    TASKS = ("read", "filter", "control", "write")

    def __init__(self, Ts: float = 0.05):
        self.Ts = Ts
        self._cycles: dict[int, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        self._t = 0.0

    def __enter__(self):
        global _ACTIVE
        _ACTIVE = self
        return self

    def __exit__(self, *exc):
        global _ACTIVE
        _ACTIVE = None

    def add(self, task: str, dt: float, t: float | None = None) -> None:
        if t is not None:
            self._t = t
        self._cycles[int(math.floor(self._t / self.Ts + 1e-9))][task] += dt

    def report(self) -> dict:
        """Milliseconds: per task mean / max over cycles, cycle total mean / worst, and the sum
        of the per-task maxima."""
        if not self._cycles:
            return {}
        ks = sorted(self._cycles)
        tab = np.array([[self._cycles[k].get(task, 0.0) for task in self.TASKS] for k in ks]) * 1e3
        tot = tab.sum(axis=1)
        out = {f"{task}_mean_ms": float(tab[:, i].mean()) for i, task in enumerate(self.TASKS)}
        out.update({f"{task}_max_ms": float(tab[:, i].max()) for i, task in enumerate(self.TASKS)})
        out.update(cycles=len(ks), total_mean_ms=float(tot.mean()), total_worst_ms=float(tot.max()),
                   sum_of_task_maxima_ms=float(tab.max(axis=0).sum()), Ts_ms=self.Ts * 1e3)
        return out


class _TimedKernel:
    """A filter kernel whose ``local_step`` / ``global_correct`` are charged to the 'filter' task."""

    def __init__(self, kernel):
        object.__setattr__(self, "_k", kernel)

    def __getattr__(self, name):
        return getattr(self._k, name)

    def _call(self, name, *a):
        tm = _ACTIVE
        if tm is None:
            return getattr(self._k, name)(*a)
        t0 = time.perf_counter()
        r = getattr(self._k, name)(*a)
        tm.add("filter", time.perf_counter() - t0)
        return r

    def local_step(self, *a):
        return self._call("local_step", *a)

    def global_correct(self, *a):
        return self._call("global_correct", *a)


@dataclass
class RealtimeReport:
    """Wall-clock pacing of one run."""
    target_rate: float
    achieved_rate: float
    duration: float
    wall_time: float
    missed_deadlines: list = field(default_factory=list)   # (cycle k, lag s) of each miss
    max_lag: float = 0.0
    mean_lag: float = 0.0
    wall_start: float = 0.0      # time.time() at simulated t = 0 (to align external logs)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["n_missed"] = len(self.missed_deadlines)
        d["missed_deadlines"] = self.missed_deadlines[:50]
        return d


def advance_wall_clock(simulator, duration: float, Ts: float = 0.05, rate: float = 1.0,
                       on_cycle=None) -> RealtimeReport:
    """Advance ``simulator`` to ``duration`` one period at a time, paced at ``rate`` x real time.

    A cycle k is late when it completes more than Ts after its wall-clock deadline
    t0 + k Ts / rate. ``on_cycle(k, t)`` is called after each period (e.g. to stop early by
    raising StopIteration)."""
    simulator.set_target_realtime_rate(rate)
    t_start = simulator.get_context().get_time()
    gc.collect()
    gc.freeze()       # full collections of the (large, long-lived) pydrake heap cost ~90 ms
    try:
        return _advance(simulator, duration, Ts, rate, on_cycle, t_start)
    finally:
        gc.unfreeze()


def _advance(simulator, duration, Ts, rate, on_cycle, t_start):
    n = int(round((duration - t_start) / Ts))
    w0 = time.perf_counter()
    epoch0 = time.time() - t_start / rate
    missed, lags = [], []
    for k in range(1, n + 1):
        t = t_start + k * Ts
        simulator.AdvanceTo(t)
        lag = (time.perf_counter() - w0) - (k * Ts) / rate
        lags.append(lag)
        if lag > Ts:
            missed.append((k, round(lag, 4)))
        if on_cycle is not None:
            try:
                on_cycle(k, t)
            except StopIteration:
                break
    wall = time.perf_counter() - w0
    return RealtimeReport(rate, simulator.get_actual_realtime_rate(), n * Ts, wall, missed,
                          float(max(lags, default=0.0)), float(np.mean(lags) if lags else 0.0),
                          epoch0)


# ---------------------------------------------------------------------------------------------
# the HIL station
# ---------------------------------------------------------------------------------------------

@dataclass
class HilStation:
    diagram: object
    estimator: object
    can: object = None
    mavlink: object = None
    loggers: dict = field(default_factory=dict)
    systems: dict = field(default_factory=dict)

    def close(self) -> None:
        for iface in (self.can, self.mavlink):
            if iface is not None:
                iface.close()


def build_hil(scenario, *, can=None, mavlink=None, robot_id: int = 0, datum=None,
              setpoints: bool = False, record_dir=None, replay_dir=None, can_log_name="can.asc",
              log_period: float | None = None, gps_delay: float = 0.0) -> HilStation:
    """The estimator diagram of ``scenario`` wired to the bridge.

    ``can``: ``INTERFACE:CHANNEL`` or a python-can bus (the NXT frames); ``mavlink``: a network
    URL (GPS fixes in, ODOMETRY / LOCAL_POSITION_NED / HEARTBEAT out, set-points in).
    ``record_dir`` records both links (``can.asc``, ``mavlink.tlog``); ``replay_dir`` replays them
    instead of opening anything. ``setpoints``: follow an external controller's
    SET_POSITION_TARGET_LOCAL_NED instead of the scenario's path.
    """
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput, MatrixGain

    from evloc_drake.bridge import can as C
    from evloc_drake.bridge import mavlink as M
    from evloc_drake.models import navigation as nav
    from evloc_drake.scenarios.builder import make_estimator, make_kernel, robot_params
    from evloc_drake.systems.link import REPLY_SIZE
    if scenario.robot.kind != "differential":
        raise ValueError("the HIL station drives the differential NXT (hil/nxt.dbc ENCODERS); "
                         f"robot.kind = {scenario.robot.kind!r} is not supported over the bridge yet")
    datum = datum or M.DEFAULT_DATUM
    Ts = scenario.Ts
    n = scenario.navigation
    centre = None if not n.origin else (n.origin[0] + 0.5 * n.size, n.origin[1] + 0.5 * n.size)
    path = nav.make_path(n.path, size=n.size, centre=centre)
    if list(scenario.robot.x0) == [0.25, 0.25, 0.0]:   # as in simulation: start on the path
        scenario.robot.x0 = [float(v) for v in nav.path_start_pose(path)]
    lp = log_period or scenario.log_period
    rec = Path(record_dir) if record_dir else None
    rep = Path(replay_dir) if replay_dir else None
    if rec:
        rec.mkdir(parents=True, exist_ok=True)
    b = DiagramBuilder()
    kernel, qr = make_kernel(scenario)
    est, filt = make_estimator(scenario, _TimedKernel(kernel), qr)
    est = b.AddNamedSystem("estimator", est)
    in_names = {est.get_input_port(i).get_name() for i in range(est.num_input_ports())}
    assumed = robot_params(scenario, assumed=True)

    if rep is not None:
        can_if = C.CanInterface(replay=rep / can_log_name) if (rep / can_log_name).exists() else None
        mav_if = M.MavlinkInterface(replay=rep / "mavlink.tlog") \
            if (rep / "mavlink.tlog").exists() else None
    else:
        can_if = C.CanInterface(can, record=rec / can_log_name if rec else None) \
            if can is not None else None
        mav_if = M.MavlinkInterface(mavlink, record=rec / "mavlink.tlog" if rec else None) \
            if mavlink is not None else None
    if can_if is None:
        raise ValueError("the HIL station needs the CAN link (--can) for the NXT's sensors")
    b.AddNamedSystem("can", can_if)
    if mav_if is not None:
        b.AddNamedSystem("mavlink", mav_if)
    systems = {}
    src = C.add_nxt_can_sources(b, can_if, robot_id=robot_id, params=assumed, Ts=Ts)
    b.Connect(src["z_v"], est.GetInputPort("z_v"))
    if "u" in in_names:
        b.Connect(src["u"], est.GetInputPort("u"))
    # est pose_velocity = [x, y, theta, vx_W, vy_W]
    pose_sel = b.AddNamedSystem("pose_of_pv", MatrixGain(np.eye(3, 5)))
    vel_sel = b.AddNamedSystem("vel_of_pv", MatrixGain(np.eye(2, 5, 3)))
    b.Connect(est.GetOutputPort("pose_velocity"), pose_sel.get_input_port())
    b.Connect(est.GetOutputPort("pose_velocity"), vel_sel.get_input_port())

    # global pose: GPS over MAVLink, or the CAN request/reply link (camera server / IGEPv2)
    gps = None
    if scenario.global_sensor == "gps" and mav_if is not None:
        gps = b.AddNamedSystem("gps", M.MavlinkGpsSubscriber(mav_if, datum, gps_delay=gps_delay))
        b.Connect(est.GetOutputPort("request"), gps.GetInputPort("request"))
        b.Connect(est.GetOutputPort("pose_velocity"), gps.GetInputPort("pose_velocity"))
        b.Connect(gps.GetOutputPort("global_reply"), est.GetInputPort("global_reply"))
        if "n_sat" in in_names:
            b.Connect(gps.GetOutputPort("n_sat"), est.GetInputPort("n_sat"))
        systems["gps"] = gps
    elif scenario.global_sensor in ("camera", "gps"):
        b.Connect(est.GetOutputPort("request"), src["request"])
        b.Connect(est.GetOutputPort("pose_velocity"), src["pose_velocity"])
        b.Connect(src["global_reply"], est.GetInputPort("global_reply"))
        if "n_sat" in in_names:        # the IGEPv2 applies the N_sat gate before it replies
            many = b.AddNamedSystem("n_sat_from_relay", ConstantVectorSource([99.0]))
            b.Connect(many.get_output_port(), est.GetInputPort("n_sat"))
    else:
        zero = b.AddNamedSystem("no_global", ConstantVectorSource(np.zeros(REPLY_SIZE)))
        b.Connect(zero.get_output_port(), est.GetInputPort("global_reply"))
    if gps is not None or scenario.global_sensor == "none":
        idle = b.AddNamedSystem("can_link_idle", ConstantVectorSource([0.0]))
        b.Connect(idle.get_output_port(), src["request"])

    # control: the scenario's path, or an external controller's set-points
    if setpoints:
        if mav_if is None:
            raise ValueError("setpoints need the MAVLink link (--mavlink)")
        sp = b.AddNamedSystem("setpoints", M.MavlinkSetpointSubscriber(mav_if, datum))
        ctl = b.AddNamedSystem("setpoint_follower", _TimedFollower(assumed, Ts, v_ref=n.speed))
        b.Connect(sp.GetOutputPort("setpoint"), ctl.GetInputPort("setpoint"))
        b.Connect(pose_sel.get_output_port(), ctl.GetInputPort("pose"))
        b.Connect(src["z_enc"], ctl.GetInputPort("wheel_speed"))
        systems["setpoints"] = sp
        if "control_error" in in_names:
            z = b.AddNamedSystem("no_control_error", ConstantVectorSource([0.0]))
            b.Connect(z.get_output_port(), est.GetInputPort("control_error"))
    else:
        ctl = b.AddNamedSystem("navigator", _timed_navigator()(
            path, mode="differential", params=assumed, Ts=Ts, v_ref=n.speed,
            lookahead=n.lookahead, estimate_size=3))
        b.Connect(pose_sel.get_output_port(), ctl.GetInputPort("estimate"))
        b.Connect(src["z_enc"], ctl.GetInputPort("wheel_speed"))
        if "control_error" in in_names:
            b.Connect(ctl.GetOutputPort("control_error"), est.GetInputPort("control_error"))
    systems["control"] = ctl
    pwm = b.AddNamedSystem("can_motor_cmd", C.CanPublisher(
        can_if, "MOTOR_CMD", robot_id=robot_id, signals=["PWM_L", "PWM_R"],
        constants={"PWM_AUX": 0, "MODE": 1}, period=Ts, offset=0.0))
    b.Connect(ctl.GetOutputPort("pwm"), pwm.GetInputPort("value"))
    # estimate out: CAN ESTIMATE_POSE / ESTIMATE_COV, MAVLink ODOMETRY / LOCAL_POSITION_NED
    ep = b.AddNamedSystem("can_estimate_pose", C.CanPublisher(
        can_if, "ESTIMATE_POSE", robot_id=robot_id, signals=["X", "Y", "THETA"], counter_signal="SEQ",
        period=Ts))
    b.Connect(pose_sel.get_output_port(), ep.GetInputPort("value"))
    ec = b.AddNamedSystem("can_estimate_cov", C.CanPublisher(
        can_if, "ESTIMATE_COV", robot_id=robot_id, signals=["SIGMA_X", "SIGMA_Y", "SIGMA_THETA"],
        constants={"STATUS": 0}, counter_signal="SEQ", period=Ts, transform=_sigmas_of_cov9,
        input_size=9))
    b.Connect(est.GetOutputPort("pose_covariance"), ec.GetInputPort("value"))
    systems.update(pwm=pwm, estimate_pose=ep)
    if mav_if is not None:
        odo = b.AddNamedSystem("odometry", M.MavlinkOdometryPublisher(mav_if, datum, period=Ts))
        b.Connect(pose_sel.get_output_port(), odo.GetInputPort("pose"))
        b.Connect(est.GetOutputPort("pose_covariance"), odo.GetInputPort("pose_covariance"))
        lpn = b.AddNamedSystem("local_position", M.MavlinkLocalPositionPublisher(
            mav_if, datum, period=Ts))
        b.Connect(pose_sel.get_output_port(), lpn.GetInputPort("pose"))
        b.Connect(vel_sel.get_output_port(), lpn.GetInputPort("velocity_W"))
        b.AddNamedSystem("heartbeat", M.MavlinkHeartbeatPublisher(mav_if))
        systems["odometry"] = odo

    loggers = {
        "estimate": LogVectorOutput(est.GetOutputPort("pose_velocity"), b, lp),
        "pose_covariance": LogVectorOutput(est.GetOutputPort("pose_covariance"), b, lp),
        "stats": LogVectorOutput(est.GetOutputPort("stats"), b, lp),
        "request": LogVectorOutput(est.GetOutputPort("request"), b, lp),
        "z_v": LogVectorOutput(src["z_v"], b, lp),
        "pwm": LogVectorOutput(ctl.GetOutputPort("pwm"), b, lp),
        "can_status": LogVectorOutput(can_if.GetOutputPort("status"), b, lp),
    }
    for name, sub in src["subs"].items():
        loggers[f"{name.lower()}_status"] = LogVectorOutput(sub.GetOutputPort("status"), b, lp)
    if mav_if is not None:
        loggers["mavlink_status"] = LogVectorOutput(mav_if.GetOutputPort("status"), b, lp)
    if gps is not None:
        loggers["gps_status"] = LogVectorOutput(gps.GetOutputPort("status"), b, lp)
        loggers["global_reply"] = LogVectorOutput(gps.GetOutputPort("global_reply"), b, lp)
    d = b.Build()
    d.set_name("hil_station")
    systems.update(sources=src, filter=filt)
    return HilStation(d, est, can_if, mav_if, loggers, systems)


def _sigmas_of_cov9(P):
    return [math.sqrt(max(P[0], 0.0)), math.sqrt(max(P[4], 0.0)), math.sqrt(max(P[8], 0.0))]


def _charge_control(update, context, discrete_state):
    """Run ``update`` and charge its time to the active timer's 'control' task."""
    tm = _ACTIVE
    if tm is None:
        return update(context, discrete_state)
    t0 = time.perf_counter()
    r = update(context, discrete_state)
    tm.add("control", time.perf_counter() - t0, context.get_time())
    return r


def _timed_navigator():
    from evloc_drake.systems.navigation import WaypointNavigator

    class TimedNavigator(WaypointNavigator):
        """The core's navigator with its update charged to the 'control' task."""

        def _update_diff(self, context, discrete_state):
            return _charge_control(super()._update_diff, context, discrete_state)
    return TimedNavigator


def _TimedFollower(*a, **kw):
    from evloc_drake.bridge.mavlink import SetpointFollower

    class TimedFollower(SetpointFollower):
        def _step(self, context, discrete_state):
            return _charge_control(super()._step, context, discrete_state)
    return TimedFollower(*a, **kw)


@dataclass
class HilResult:
    """Logs of one HIL run or replay (arrays are time-major)."""
    t: np.ndarray
    estimate: np.ndarray          # (N, 5) x, y, theta, vx_W, vy_W
    pose_cov: np.ndarray          # (N, 9)
    logs: dict
    realtime: RealtimeReport | None
    timing: dict
    links: dict                   # final status vectors by name

    def summary(self) -> dict:
        from evloc_drake.bridge.can import LINK_STATUS, SUB_STATUS
        from evloc_drake.bridge.mavlink import GPS_STATUS, MAV_LINK_STATUS
        names = {"can_status": LINK_STATUS, "mavlink_status": MAV_LINK_STATUS,
                 "gps_status": GPS_STATUS}
        links = {k: dict(zip(names.get(k, SUB_STATUS), map(float, v)))
                 for k, v in self.links.items()}
        return {"duration": float(self.t[-1]) if len(self.t) else 0.0,
                "final_estimate": self.estimate[-1, :3].tolist() if len(self.t) else None,
                "realtime": self.realtime.as_dict() if self.realtime else None,
                "timing_ms": self.timing, "links": links}


def _collect(station: HilStation, context, realtime, timing) -> HilResult:
    logs = {}
    t = None
    for name, lg in station.loggers.items():
        log = lg.FindLog(context)
        logs[name] = log.data().T.copy()
        if name == "estimate":
            t = log.sample_times().copy()
    links = {k: v[-1] for k, v in logs.items() if k.endswith("_status") and len(v)}
    return HilResult(t, logs["estimate"], logs["pose_covariance"], logs, realtime, timing, links)


def run_hil(scenario, *, can, mavlink=None, duration: float | None = None, robot_id: int = 0,
            record_dir=None, setpoints: bool = False, realtime_rate: float = 1.0, datum=None,
            gps_delay: float = 0.0, on_cycle=None) -> HilResult:
    """Run the estimator diagram against the wire in wall-clock mode (``realtime_rate`` x real time).

    With ``record_dir`` both links are recorded and ``estimates.npz`` / ``summary.json`` written
    there, ready for :func:`replay_hil`."""
    from pydrake.systems.analysis import Simulator
    station = build_hil(scenario, can=can, mavlink=mavlink, robot_id=robot_id, datum=datum,
                        setpoints=setpoints, record_dir=record_dir, gps_delay=gps_delay)
    duration = float(duration if duration is not None else scenario.duration)
    try:
        sim = Simulator(station.diagram)
        sim.Initialize()
        with TaskTimer(scenario.Ts) as tm:
            rt = advance_wall_clock(sim, duration, scenario.Ts, realtime_rate, on_cycle)
        res = _collect(station, sim.get_context(), rt, tm.report())
    finally:
        station.close()
    if record_dir:
        _save(Path(record_dir), res)
    return res


def replay_hil(scenario, record_dir, *, duration: float | None = None, robot_id: int = 0,
               setpoints: bool = False, datum=None, gps_delay: float = 0.0) -> HilResult:
    """Replay a recorded run (``can.asc`` + ``mavlink.tlog``) into the same diagram, unpaced.
    Returns its result; compare with ``load_recorded(record_dir)``."""
    from pydrake.systems.analysis import Simulator
    rec = Path(record_dir)
    if duration is None:
        meta = json.loads((rec / "summary.json").read_text()) if (rec / "summary.json").exists() \
            else {}
        duration = meta.get("duration", scenario.duration)
    station = build_hil(scenario, robot_id=robot_id, datum=datum, setpoints=setpoints,
                        replay_dir=rec, gps_delay=gps_delay)
    try:
        sim = Simulator(station.diagram)
        sim.Initialize()
        w0 = time.perf_counter()
        with TaskTimer(scenario.Ts) as tm:
            sim.AdvanceTo(float(duration))
        wall = time.perf_counter() - w0
        res = _collect(station, sim.get_context(), None, tm.report())
        res.timing["replay_wall_s"] = wall
    finally:
        station.close()
    return res


def _save(rec: Path, res: HilResult) -> None:
    np.savez(rec / "estimates.npz", t=res.t, estimate=res.estimate, pose_cov=res.pose_cov)
    (rec / "summary.json").write_text(json.dumps(res.summary(), indent=1))


def load_recorded(record_dir) -> dict:
    """The estimates a recorded live run produced (``t``, ``estimate``, ``pose_cov``)."""
    with np.load(Path(record_dir) / "estimates.npz") as z:
        return {k: z[k] for k in z.files}
