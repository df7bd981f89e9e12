"""The HIL station: the core's estimator wired to the wire (or to a recording) through transports.

:func:`build_hil` builds the station diagram: the core's estimator
(``scenarios.builder.make_estimator``, the same ports as in simulation), the core's waypoint
navigator (or an external controller's set-points), and whatever the registered transports
offer. A transport is one class with ``open`` and ``add`` (:class:`Transport`) plus one call of
:func:`register_transport`; CAN (the NXT's sensors, the CAN request/reply global link, the PWM
and estimate frames) and MAVLink (GPS fixes, set-points, ODOMETRY / LOCAL_POSITION_NED /
HEARTBEAT) are the two shipped ones. In ``add`` a transport adds its systems and *offers* ports
for a role of the station (:class:`StationWiring`):

* ``sensors``: ``z_v``, ``u``, ``z_enc`` (to the estimator) and ``wheel_speed`` (to the wheel PIDs);
* ``global``: the request/reply link of the event-based global correction (``request`` and
  ``pose_velocity`` inputs, ``global_reply`` and optional ``n_sat`` outputs) for the
  ``global_sensor`` kinds it can serve; the highest ``priority`` offer wins;
* ``setpoints``: an external controller's ``setpoint`` (:data:`evloc_drake.bridge.mavlink.SETPOINT`);

and registers outputs with ``on_outputs``, called once the estimator and the controller exist
(ports ``pose``, ``velocity_W``, ``pose_covariance``, ``pwm``). The station, like the interfaces,
is a context manager (``with build_hil(...) as station:`` closes every link).

:func:`run_hil` runs it in wall-clock mode and :func:`replay_hil` replays a recording exactly.
"""
from __future__ import annotations

import copy
import gc
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from evloc_drake.bridge import clock as _clock
from evloc_drake.bridge.clock import RealtimeReport, TaskTimer, _TimedKernel, advance_wall_clock


class Transport(Protocol):
    """One link of the HIL station (see the module docstring)."""

    name: str
    """Registry key; also the keyword of :func:`build_hil`'s ``links``."""
    log_name: str
    """File the link records to / replays from inside ``record_dir`` / ``replay_dir``."""

    def open(self, spec, *, record: Path | None, replay: Path | None):
        """The link's interface system for ``spec`` (or for the recording ``replay``), or None
        when it needs none. Anything with ``close()`` is closed with the station."""

    def add(self, wiring: "StationWiring", iface) -> None:
        """Add the link's systems to ``wiring.builder`` and offer ports (``wiring.offer``)."""


TRANSPORTS: dict[str, Transport] = {}


def register_transport(transport: Transport) -> Transport:
    """Make ``transport`` available to :func:`build_hil` under ``transport.name``."""
    TRANSPORTS[transport.name] = transport
    return transport


@dataclass
class Offer:
    transport: str
    role: str
    ports: dict
    priority: int = 0
    kinds: tuple = ()


@dataclass
class StationWiring:
    """What a transport sees while the station is built: the builder, the scenario (a copy), the
    station options, and the places to offer ports, add loggers and register outputs."""
    builder: object
    scenario: object
    robot_id: int
    datum: object
    setpoints: bool
    options: dict
    offers: list = field(default_factory=list)
    outputs: list = field(default_factory=list)
    systems: dict = field(default_factory=dict)
    logged: dict = field(default_factory=dict)
    ports: dict = field(default_factory=dict)
    _current: str = ""

    def offer(self, role: str, *, priority: int = 0, kinds=(), **ports) -> None:
        if role not in ("sensors", "global", "setpoints"):
            raise ValueError(f"role {role!r}: use sensors, global or setpoints")
        self.offers.append(Offer(self._current, role, ports, priority, tuple(kinds)))

    def on_outputs(self, fn) -> None:
        """``fn(wiring)`` is called once ``wiring.ports`` has ``pose``, ``velocity_W``,
        ``pose_covariance`` and ``pwm``."""
        self.outputs.append(fn)

    def log(self, name: str, port) -> None:
        """Log ``port`` every log period under ``name`` (a ``*_status`` name is in the summary)."""
        self.logged[name] = port

    def best(self, role: str, kind: str | None = None):
        cands = [o for o in self.offers if o.role == role and (kind is None or kind in o.kinds)]
        return max(cands, key=lambda o: o.priority, default=None)


@dataclass
class HilStation:
    """The built station: its diagram, the estimator, the open links by transport name."""
    diagram: object
    estimator: object
    interfaces: dict = field(default_factory=dict)
    loggers: dict = field(default_factory=dict)
    systems: dict = field(default_factory=dict)
    start: dict = field(default_factory=dict)
    """The start pose: ``x0``, ``source`` (x0 / device / diagram), ``boot`` (the NXT_BOOT_POSE or None),
    ``warnings`` (:func:`choose_start_pose`)."""
    mode: str = "periodic"
    """Clock mode (:data:`evloc_drake.bridge.clock.MODES`)."""
    Ts: float = 0.05
    poll: list | None = None
    """The links' [poll period, offset] [s] (:func:`poll_period_for`; a replay polls as recorded)."""
    sensor_frames: tuple = ()
    """CAN ids of the robot's sensor frames of one cycle (the on-arrival trigger)."""
    phase: float | None = None
    """Periodic mode: the frames' lag behind the tick after :func:`lock_phase` (None: not locked)."""

    def advance(self, simulator, duration: float, *, realtime_rate: float = 1.0, on_cycle=None):
        """Run ``simulator`` (of :attr:`diagram`) to ``duration`` in the station's mode: paced on a
        wall-clock tick (``periodic``), or stepped when the robot's sensor frames arrive
        (``on-arrival``, :func:`evloc_drake.bridge.clock.advance_on_arrival`)."""
        live = self.can is not None and not self.can.replaying and self.sensor_frames
        if self.mode == "on-arrival":
            if not live:
                raise ValueError("on-arrival mode needs a live CAN link with the robot's sensor frames")
            watch = self.can.watch_arrivals(self.sensor_frames)
            try:
                return _clock.advance_on_arrival(simulator, duration, self.Ts, watch, on_cycle=on_cycle,
                                                 write_offset=WRITE_OFFSET)
            finally:
                self.can.unwatch(watch)
        if live and realtime_rate == 1.0:
            # collect and freeze the heap first: advance_wall_clock's own collection (~90 ms when not
            # frozen) would otherwise shift the tick off the phase locked here
            gc.collect()
            gc.freeze()
            watch = self.can.watch_arrivals(self.sensor_frames)
            try:
                start = phase_lock_start(watch, self.Ts)
            finally:
                self.can.unwatch(watch)
            self.phase = None if start is None else self.Ts / 2.0
            # the clock starts at the locked instant itself, after advance_wall_clock's own collection
            # (a collection between the lock and the clock's start moved the ticks off the phase)
            return advance_wall_clock(simulator, duration, self.Ts, realtime_rate, on_cycle, start_at=start)
        return advance_wall_clock(simulator, duration, self.Ts, realtime_rate, on_cycle)

    @property
    def can(self):
        return self.interfaces.get("can")

    @property
    def mavlink(self):
        return self.interfaces.get("mavlink")

    def __enter__(self) -> "HilStation":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for iface in self.interfaces.values():
            if hasattr(iface, "close"):
                iface.close()


# ---------------------------------------------------------------------------------------------
# the two shipped transports
# ---------------------------------------------------------------------------------------------

BRIDGE_ESTIMATE_LAG = 0.5
"""The bridge's estimate at k Ts is of k Ts - this many periods (see ``_wire``)."""

WRITE_OFFSET = 0.001
"""Publishers run this long [s] after the filter's step at k Ts: a Drake publish event at k Ts sees the
state before that instant's discrete updates, so a publisher at offset 0 sent the estimate of step k - 1
one period late."""

SENSOR_FRAMES = ("ENCODERS", "ENCODERS_ACK", "GYRO", "COMPASS", "ACCEL_1", "ACCEL_2")
"""The NXT's frames of one sensor cycle (``hil/nxt.dbc``; the on-arrival trigger waits for them)."""


PHASE_WAIT = 0.5
"""Longest wait [s] for the robot's first sensor frames before a periodic run starts unlocked."""


LOCK_CYCLES = 4
"""Cycles of the robot's frames :func:`lock_phase` observes (their earliest arrival phase is the lock)."""


def lock_phase(watch, Ts: float, wait: float = PHASE_WAIT, cycles: int = LOCK_CYCLES) -> float | None:
    """:func:`phase_lock_start`, then sleep to its instant; Ts/2 when locked, None without frames."""
    start = phase_lock_start(watch, Ts, wait, cycles)
    if start is None:
        return None
    _clock._sleep_to_phase(start, Ts)
    return Ts / 2.0


def phase_lock_start(watch, Ts: float, wait: float = PHASE_WAIT, cycles: int = LOCK_CYCLES) -> float | None:
    """Periodic mode: the ``time.perf_counter()`` instant at which to start the paced clock
    (``advance_wall_clock(start_at=...)``; tick k is k Ts later) so that its ticks fall (``advance_wall_clock`` starts its clock
    here, so tick k is k Ts later) falls half a period after the robot's sensor frames arrive.

    Unlocked, the 50 ms tick had an arbitrary phase against the robot's 50 ms frames; when they came
    near the tick, a few ms of jitter moved a frame before or after it, so one tick saw no new frame
    (the missing-velocity step: the filter predicts only, its speed decays and the distance of that
    period is lost) and the next saw two. Half a period away (the link polls Ts/4 before the tick), jitter below Ts/4 never does. The phase is
    the earliest of ``cycles`` cycles' first arrivals (a loaded machine only delays an arrival: one
    cycle's could put the lock 15 ms off). None without frames."""
    deadline = time.perf_counter() + wait
    firsts = []
    for _ in range(max(1, int(cycles))):
        out, first = watch.wait(deadline, Ts / 5.0)
        watch.consume()
        if first is None:
            break
        firsts.append(first)
    if not firsts:
        return None
    ref = firsts[-1]
    arrival = ref + min(((f - ref + Ts / 2.0) % Ts) - Ts / 2.0 for f in firsts)
    # next cycle's frames at arrival + Ts; its tick Ts/2 later: start the clock one Ts before that tick
    start = arrival + Ts + Ts / 2.0 - Ts
    while start < time.perf_counter():
        start += Ts
    return start


def poll_period_for(mode: str, Ts: float) -> tuple[float, float]:
    """The links' ``(poll period, offset)`` in ``mode``: one poll per period, before the filter's step.
    On arrival half a period before it: the sensor adapter is a discrete update like the filter, and
    discrete updates at the same instant read the same state, so the adapter must run before k Ts: the
    step then drains the frames at k Ts - Ts/2 and the filter fuses them at k Ts, in one AdvanceTo.
    Periodic a quarter period before it: :func:`lock_phase` puts the robot's frames half a period before
    the tick, so they are in by then with Ts/4 to spare for jitter (a 5-ms poll cost 10 stations 1.4
    cores and their deadlines on a 2-core machine, ``benchmarks/bridge_latency.py``). For the CAN link;
    periodic MAVLink keeps 5 ms (:func:`_poll_kw`)."""
    if mode not in _clock.MODES:
        from evloc_drake.validation import ConfigError
        raise ConfigError(f"mode {mode!r}: use {' or '.join(_clock.MODES)}")
    return (Ts, Ts / 2.0) if mode == "on-arrival" else (Ts, 0.75 * Ts)


class CanTransport:
    """The NXT over CAN (``hil/nxt.dbc``): sensors (the differential robot's ENCODERS or the Ackermann
    robot's ENCODERS_ACK, :mod:`evloc_drake.bridge.nxt_ackermann`), the camera / IGEPv2 global link, PWM
    out (Ackermann: rear motor on PWM_L, steering on PWM_AUX), ESTIMATE_POSE / ESTIMATE_COV out, and the
    brick's NXT_BOOT_POSE (the start pose, :func:`build_hil`). ``spec``: ``INTERFACE:CHANNEL`` or a
    python-can bus."""

    name = "can"
    log_name = "can.asc"

    def open(self, spec, *, record, replay, poll: tuple | None = None):
        from evloc_drake.bridge.can import CanInterface
        kw = {"poll_period": poll[0], "poll_offset": poll[1]} if poll else {}
        if replay is not None:
            return CanInterface(replay=replay, **kw)
        return CanInterface(spec, record=record, **kw)

    def add(self, w: StationWiring, iface) -> None:
        from pydrake.systems.primitives import ConstantVectorSource

        from evloc_drake.bridge import can as C
        from evloc_drake.bridge.nxt import add_nxt_can_sources
        from evloc_drake.scenarios.builder import robot_params
        b = w.builder
        b.AddNamedSystem("can", iface)
        sc = w.scenario
        ackermann = sc.robot.kind == "ackermann"
        if ackermann:
            from evloc_drake.bridge.nxt_ackermann import add_nxt_ackermann_sources
            from evloc_drake.estimation.variants import get_variant
            src = add_nxt_ackermann_sources(b, iface, robot_id=w.robot_id,
                                            params=robot_params(sc, assumed=True), Ts=sc.Ts,
                                            slip=get_variant(sc.filter.name).slip_sensors)
        else:
            src = add_nxt_can_sources(b, iface, robot_id=w.robot_id,
                                      params=robot_params(sc, assumed=True), Ts=sc.Ts)
        boot = b.AddNamedSystem(f"robot{w.robot_id}_can_nxt_boot_pose", C.CanSubscriber(
            iface, "NXT_BOOT_POSE", robot_id=w.robot_id, signals=["X", "Y", "THETA", "BOOT_COUNT"],
            period=0.5))                # a 1 Hz status frame: polled at 2 Hz, not at the bus poll rate
        src["subs"]["NXT_BOOT_POSE"] = boot
        w.systems["sources"] = src
        w.systems["sensor_frames"] = tuple(sub.frame_id for name, sub in src["subs"].items()
                                           if name in SENSOR_FRAMES)
        w.offer("sensors", priority=1, z_v=src["z_v"], u=src["u"], z_enc=src["z_enc"],
                wheel_speed=src["wheel_speed"])
        # the IGEPv2 applies the N_sat gate before it replies: n_sat is "many"
        many = b.AddNamedSystem("n_sat_from_relay", ConstantVectorSource([99.0]))
        w.offer("global", priority=1, kinds=("camera", "gps"), request=src["request"],
                pose_velocity=src["pose_velocity"], global_reply=src["global_reply"],
                n_sat=many.get_output_port(), request_required=True)
        w.log("can_status", iface.GetOutputPort("status"))
        for name, sub in src["subs"].items():
            w.log(f"{name.lower()}_status", sub.GetOutputPort("status"))
        w.log("nxt_sensors_status", src["sensors"].GetOutputPort("status"))
        w.log("can_global_link_status", src["link"].GetOutputPort("status"))

        def outputs(w: StationWiring):
            Ts, rid = w.scenario.Ts, w.robot_id
            # the controller's pwm: differential [left, right]; Ackermann [rear drive, steering]
            motors = (["PWM_L", "PWM_AUX"], {"PWM_R": 0, "MODE": 1}) if ackermann else \
                (["PWM_L", "PWM_R"], {"PWM_AUX": 0, "MODE": 1})
            pwm = b.AddNamedSystem("can_motor_cmd", C.CanPublisher(
                iface, "MOTOR_CMD", robot_id=rid, signals=motors[0], constants=motors[1],
                period=Ts, offset=WRITE_OFFSET))
            b.Connect(w.ports["pwm"], pwm.GetInputPort("value"))
            ep = b.AddNamedSystem("can_estimate_pose", C.CanPublisher(
                iface, "ESTIMATE_POSE", robot_id=rid, signals=["X", "Y", "THETA"],
                counter_signal="SEQ", period=Ts, offset=WRITE_OFFSET))
            b.Connect(w.ports["pose"], ep.GetInputPort("value"))
            ec = b.AddNamedSystem("can_estimate_cov", C.CanPublisher(
                iface, "ESTIMATE_COV", robot_id=rid,
                signals=["SIGMA_X", "SIGMA_Y", "SIGMA_THETA"], constants={"STATUS": 0},
                counter_signal="SEQ", period=Ts, offset=WRITE_OFFSET, transform=_sigmas_of_cov9,
                input_size=9))
            b.Connect(w.ports["pose_covariance"], ec.GetInputPort("value"))
            w.systems.update(pwm=pwm, estimate_pose=ep)
        w.on_outputs(outputs)


class MavlinkTransport:
    """GPS fixes, set-points and the estimate over MAVLink (network URLs only)."""

    name = "mavlink"
    log_name = "mavlink.tlog"

    def open(self, spec, *, record, replay, poll: tuple | None = None):
        from evloc_drake.bridge.mavlink import MavlinkInterface
        kw = {"poll_period": poll[0], "poll_offset": poll[1]} if poll else {}
        if replay is not None:
            return MavlinkInterface(replay=replay, **kw)
        return MavlinkInterface(spec, record=record, **kw)

    def add(self, w: StationWiring, iface) -> None:
        from evloc_drake.bridge import mavlink as M
        b = w.builder
        b.AddNamedSystem("mavlink", iface)
        w.log("mavlink_status", iface.GetOutputPort("status"))
        if w.scenario.global_sensor == "gps":
            gps = b.AddNamedSystem("gps", M.MavlinkGpsSubscriber(
                iface, w.datum, gps_delay=w.options.get("gps_delay", 0.0),
                max_speed=w.options.get("max_speed")))
            w.offer("global", priority=2, kinds=("gps",), request=gps.GetInputPort("request"),
                    pose_velocity=gps.GetInputPort("pose_velocity"),
                    global_reply=gps.GetOutputPort("global_reply"), n_sat=gps.GetOutputPort("n_sat"),
                    request_required=False)
            w.systems["gps"] = gps
            w.log("gps_status", gps.GetOutputPort("status"))
            w.log("global_reply", gps.GetOutputPort("global_reply"))
        if w.setpoints:
            sp = b.AddNamedSystem("setpoints", M.MavlinkSetpointSubscriber(iface, w.datum))
            w.offer("setpoints", priority=1, setpoint=sp.GetOutputPort("setpoint"))
            w.systems["setpoints"] = sp
            w.log("setpoint_status", sp.GetOutputPort("status"))

        def outputs(w: StationWiring):
            Ts = w.scenario.Ts
            odo = b.AddNamedSystem("odometry", M.MavlinkOdometryPublisher(iface, w.datum, period=Ts,
                                                                          offset=WRITE_OFFSET))
            b.Connect(w.ports["pose"], odo.GetInputPort("pose"))
            b.Connect(w.ports["pose_covariance"], odo.GetInputPort("pose_covariance"))
            lpn = b.AddNamedSystem("local_position", M.MavlinkLocalPositionPublisher(
                iface, w.datum, period=Ts, offset=WRITE_OFFSET))
            b.Connect(w.ports["pose"], lpn.GetInputPort("pose"))
            b.Connect(w.ports["velocity_W"], lpn.GetInputPort("velocity_W"))
            b.AddNamedSystem("heartbeat", M.MavlinkHeartbeatPublisher(iface))
            w.systems["odometry"] = odo
        w.on_outputs(outputs)


register_transport(CanTransport())
register_transport(MavlinkTransport())


# ---------------------------------------------------------------------------------------------
# the station
# ---------------------------------------------------------------------------------------------

def build_hil(scenario, *, can=None, mavlink=None, links: dict | None = None, robot_id: int = 0,
              datum=None, setpoints: bool = False, record_dir=None, replay_dir=None,
              replay_logs: dict | None = None, can_log_name: str | None = None,
              log_period: float | None = None, gps_delay: float = 0.0,
              max_speed: float | None = None, x0=None, boot_timeout: float = 0.0,
              mode: str = "periodic", poll: tuple | None = None) -> HilStation:
    """The estimator diagram of ``scenario`` (copied, never changed) wired to the transports.

    ``links``: transport name -> spec (``can=`` and ``mavlink=`` are the same for the two shipped
    ones: ``INTERFACE:CHANNEL`` or a python-can bus; a network URL). ``record_dir`` records every
    open link into its ``log_name``; ``replay_dir`` replays them instead of opening anything
    (``replay_logs``: name -> file, overriding ``replay_dir / log_name``; ``can_log_name`` is the
    CAN one's file name inside ``replay_dir``). ``setpoints``: follow an external controller's
    set-points instead of the scenario's path. ``max_speed`` [m/s] bounds the GPS jump gate
    (default: the robot's full-PWM wheel speed).

    Start pose (the filter's initial pose, ``station.start``: :func:`choose_start_pose`): ``x0`` when
    given, else the brick's NXT_BOOT_POSE when one arrives within ``boot_timeout`` s (live CAN only;
    the brick repeats it every second while idle), else the diagram's start; a disagreement between
    them beyond 3 sigma of the initial covariance is a warning (``station.start["warnings"]``).

    ``mode``: ``periodic`` or ``on-arrival`` (:meth:`HilStation.advance`); it sets the links' poll
    period and offset (:func:`poll_period_for`) unless ``poll`` = (period, offset) is given (a replay
    uses the recorded one).
    """
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput, MatrixGain

    from evloc_drake.bridge.can import check_robot_id
    from evloc_drake.bridge.mavlink import DEFAULT_DATUM
    from evloc_drake.models import navigation as nav
    from evloc_drake.scenarios.builder import make_estimator, make_kernel, robot_params
    from evloc_drake.systems.link import REPLY_SIZE
    scenario = copy.deepcopy(scenario)
    if setpoints and scenario.robot.kind != "differential":
        from evloc_drake.validation import ConfigError
        raise ConfigError(f"--setpoints drives the differential robot only (robot.kind = "
                          f"{scenario.robot.kind!r}); follow the diagram's path instead")
    robot_id = check_robot_id(robot_id)
    datum = datum or DEFAULT_DATUM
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
    specs = {"can": can, "mavlink": mavlink, **(links or {})}
    logs = dict(replay_logs or {})
    if can_log_name and "can" not in logs and rep is not None:
        logs["can"] = rep / can_log_name
    for name in specs:
        if name not in TRANSPORTS:
            raise ValueError(f"no transport {name!r}; registered: {', '.join(TRANSPORTS)}")
    assumed = robot_params(scenario, assumed=True)
    if max_speed is None:
        from evloc_drake.bridge.nxt import ENCODER_SPEED_MARGIN
        from evloc_drake.models.params import NXT_MOTOR
        max_speed = ENCODER_SPEED_MARGIN * NXT_MOTOR.K * 100.0 * assumed.wheel_radius

    poll = tuple(poll) if poll else poll_period_for(mode, scenario.Ts)
    b = DiagramBuilder()
    w = StationWiring(b, scenario, robot_id, datum, setpoints,
                      {"gps_delay": gps_delay, "max_speed": max_speed})
    interfaces = {}
    try:
        for name, t in TRANSPORTS.items():
            if (rep is not None or logs) and getattr(t, "live_in_replay", False):
                if specs.get(name) is None:       # a view (records nothing): open as in a live run
                    continue
                iface = t.open(specs[name], record=None, replay=None)
            elif rep is not None or logs:
                path_log = Path(logs[name]) if name in logs else (rep / t.log_name if rep else None)
                if path_log is None or not path_log.exists():
                    continue
                iface = t.open(None, record=None, replay=path_log, **_poll_kw(t, poll, mode))
            else:
                if specs.get(name) is None:
                    continue
                iface = t.open(specs[name], record=rec / t.log_name if rec else None, replay=None,
                               **_poll_kw(t, poll, mode))
            interfaces[name] = iface
            w._current = name
            t.add(w, iface)
        kernel, qr = make_kernel(scenario)
        boot = None
        can_if = interfaces.get("can")
        if can_if is not None and not can_if.replaying and boot_timeout > 0:
            boot = wait_boot_pose(can_if, robot_id, boot_timeout)
        P0 = np.asarray(qr.get("P0") if qr.get("P0") is not None else np.eye(kernel.n) * 1e-6)
        i = list(kernel.pose_index)
        start = choose_start_pose(list(scenario.robot.x0), x0, boot, np.sqrt(np.diag(P0)[i]))
        scenario.robot.x0 = list(start["x0"])
        st = _wire(w, b, interfaces, path, assumed, lp, make_estimator, (kernel, qr),
                   ConstantVectorSource, LogVectorOutput, MatrixGain, REPLY_SIZE)
        st.start = start
        st.mode, st.Ts = mode, scenario.Ts
        st.poll = list(poll) if poll else ([can_if.poll_period, can_if.poll_offset] if can_if is not None
                                           else None)
        st.sensor_frames = tuple(w.systems.get("sensor_frames", ()))
        return st
    except BaseException:
        for iface in interfaces.values():
            if hasattr(iface, "close"):
                iface.close()
        raise


def _poll_kw(transport, poll, mode) -> dict:
    """The poll for ``transport``. Periodic MAVLink keeps its 5 ms poll: a GPS fix's capture time is its
    poll time less the receiver delay, and nothing locks the GPS's phase to the tick."""
    import inspect
    if mode == "periodic" and transport.name == "mavlink":
        return {}
    if poll and "poll" in inspect.signature(transport.open).parameters:
        return {"poll": tuple(poll)}
    return {}


def _wire(w, b, interfaces, path, assumed, lp, make_estimator, kernel_qr,
          ConstantVectorSource, LogVectorOutput, MatrixGain, REPLY_SIZE) -> HilStation:
    sc, Ts, n = w.scenario, w.scenario.Ts, w.scenario.navigation
    kernel, qr = kernel_qr
    est, filt = make_estimator(sc, _TimedKernel(kernel), qr)
    # The instant the estimate at k Ts is of: in simulation one period back (the sensor latch); over the
    # bridge the frames it fuses were drained half a period before the step (on arrival; periodic mode
    # locks the frames there too). With one period, a GPS fix received in the second half of a period
    # was "from the future" for the history and refused (47 of 210 fixes in a 60-s periodic demo).
    filt.estimate_lag = BRIDGE_ESTIMATE_LAG * Ts
    est = b.AddNamedSystem("estimator", est)
    in_names = {est.get_input_port(i).get_name() for i in range(est.num_input_ports())}
    sensors = w.best("sensors")
    if sensors is None:
        raise ValueError("the HIL station needs a transport that offers the robot's sensors "
                         "(CAN: --can)")
    # an encoder-only kernel (ODOMETRY) reads the raw encoder speeds, as in simulation (world.connect)
    b.Connect(sensors.ports["z_enc" if kernel.uses_encoders_only and "z_enc" in sensors.ports else "z_v"],
              est.GetInputPort("z_v"))
    if "u" in in_names:
        b.Connect(sensors.ports["u"], est.GetInputPort("u"))
    # est pose_velocity = [x, y, theta, vx_W, vy_W]
    pose_sel = b.AddNamedSystem("pose_of_pv", MatrixGain(np.eye(3, 5)))
    vel_sel = b.AddNamedSystem("vel_of_pv", MatrixGain(np.eye(2, 5, 3)))
    b.Connect(est.GetOutputPort("pose_velocity"), pose_sel.get_input_port())
    b.Connect(est.GetOutputPort("pose_velocity"), vel_sel.get_input_port())

    # global pose: the best offer for the scenario's global sensor; the other links stay idle
    chosen = w.best("global", sc.global_sensor) if sc.global_sensor != "none" else None
    if chosen is not None:
        b.Connect(est.GetOutputPort("request"), chosen.ports["request"])
        b.Connect(est.GetOutputPort("pose_velocity"), chosen.ports["pose_velocity"])
        b.Connect(chosen.ports["global_reply"], est.GetInputPort("global_reply"))
        if "n_sat" in in_names and chosen.ports.get("n_sat") is not None:
            b.Connect(chosen.ports["n_sat"], est.GetInputPort("n_sat"))
    else:
        zero = b.AddNamedSystem("no_global", ConstantVectorSource(np.zeros(REPLY_SIZE)))
        b.Connect(zero.get_output_port(), est.GetInputPort("global_reply"))
    for o in w.offers:
        if o.role == "global" and o is not chosen:
            if o.ports.get("request_required"):
                idle = b.AddNamedSystem(f"{o.transport}_global_idle", ConstantVectorSource([0.0]))
                b.Connect(idle.get_output_port(), o.ports["request"])
            if "pose_velocity" in o.ports:
                b.Connect(est.GetOutputPort("pose_velocity"), o.ports["pose_velocity"])

    # control: the scenario's path, or an external controller's set-points
    if w.setpoints:
        sp = w.best("setpoints")
        if sp is None:
            raise ValueError("setpoints need a transport that offers them (MAVLink: --mavlink)")
        ctl = b.AddNamedSystem("setpoint_follower", _TimedFollower(assumed, Ts, v_ref=n.speed))
        b.Connect(sp.ports["setpoint"], ctl.GetInputPort("setpoint"))
        b.Connect(pose_sel.get_output_port(), ctl.GetInputPort("pose"))
        b.Connect(sensors.ports["wheel_speed"], ctl.GetInputPort("wheel_speed"))
        if "control_error" in in_names:
            z = b.AddNamedSystem("no_control_error", ConstantVectorSource([0.0]))
            b.Connect(z.get_output_port(), est.GetInputPort("control_error"))
    else:
        ctl = b.AddNamedSystem("navigator", _timed_navigator()(
            path, mode=sc.robot.kind, params=assumed, Ts=Ts, v_ref=n.speed,
            lookahead=n.lookahead, lookahead_time=n.lookahead_time, estimate_size=3))
        b.Connect(pose_sel.get_output_port(), ctl.GetInputPort("estimate"))
        b.Connect(sensors.ports["wheel_speed"], ctl.GetInputPort("wheel_speed"))
        if "control_error" in in_names:
            b.Connect(ctl.GetOutputPort("control_error"), est.GetInputPort("control_error"))
    w.systems["control"] = ctl
    w.ports.update(pose=pose_sel.get_output_port(), velocity_W=vel_sel.get_output_port(),
                   pose_covariance=est.GetOutputPort("pose_covariance"),
                   pwm=ctl.GetOutputPort("pwm"))
    for fn in w.outputs:
        fn(w)

    loggers = {
        "estimate": LogVectorOutput(est.GetOutputPort("pose_velocity"), b, lp),
        "pose_covariance": LogVectorOutput(est.GetOutputPort("pose_covariance"), b, lp),
        "stats": LogVectorOutput(est.GetOutputPort("stats"), b, lp),
        "request": LogVectorOutput(est.GetOutputPort("request"), b, lp),
        "z_v": LogVectorOutput(sensors.ports["z_v"], b, lp),
        "pwm": LogVectorOutput(ctl.GetOutputPort("pwm"), b, lp),
    }
    for name, port in w.logged.items():
        loggers[name] = LogVectorOutput(port, b, lp)
    d = b.Build()
    d.set_name("hil_station")
    w.systems.update(filter=filt)
    return HilStation(d, est, interfaces, loggers, w.systems)


START_POSE_SIGMAS = 3.0
"""A start pose off the assumed one by more than this many sigmas of the initial covariance warns."""


def wait_boot_pose(can_if, robot_id: int, timeout: float) -> dict | None:
    """The first NXT_BOOT_POSE of ``robot_id`` within ``timeout`` s (``x``, ``y``, ``theta``,
    ``boot_count``), or None."""
    msg = can_if.dbc.get_message_by_name("NXT_BOOT_POSE")
    f = can_if.wait_frame(msg.frame_id + robot_id, timeout)
    if f is None or len(f.data) != msg.length:
        return None
    try:
        d = msg.decode(bytes(f.data), decode_choices=False)
    except Exception:
        return None
    pose = [float(d["X"]), float(d["Y"]), float(d["THETA"])]
    if not all(math.isfinite(v) for v in pose):
        return None
    return {"x": pose[0], "y": pose[1], "theta": pose[2], "boot_count": int(d["BOOT_COUNT"])}


def _pose_text(p) -> str:
    return f"({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f})"


def choose_start_pose(diagram_x0, x0, boot: dict | None, sigmas) -> dict:
    """The filter's start pose: ``x0`` (``--x0``) when given, else the brick's boot pose ``boot``
    (:func:`wait_boot_pose`), else ``diagram_x0``. ``sigmas`` [m, m, rad]: the initial covariance's
    pose standard deviations; when the boot pose and the assumed pose (``x0`` or the diagram's)
    differ by more than :data:`START_POSE_SIGMAS` of them in x, y or theta (wrapped), a warning names
    both. Returns ``x0``, ``source`` (``x0`` / ``device`` / ``diagram``), ``boot``, ``offset``
    [dx, dy, dtheta] (boot - assumed, or None) and ``warnings``."""
    assumed = [float(v) for v in (x0 if x0 is not None else diagram_x0)]
    src_assumed = "--x0" if x0 is not None else "the diagram's start"
    out = {"x0": assumed, "source": "x0" if x0 is not None else "diagram", "boot": boot,
           "offset": None, "warnings": []}
    if boot is None:
        if x0 is None:
            out["warnings"].append(f"no NXT_BOOT_POSE from the brick: starting at the diagram's start "
                                   f"{_pose_text(assumed)}")
        return out
    b = [boot["x"], boot["y"], boot["theta"]]
    d = [b[0] - assumed[0], b[1] - assumed[1], math.remainder(b[2] - assumed[2], 2.0 * math.pi)]
    out["offset"] = d
    if x0 is None:
        out["x0"], out["source"] = b, "device"
    lim = [START_POSE_SIGMAS * float(s) for s in sigmas]
    if any(abs(di) > li for di, li in zip(d, lim)):
        using = "--x0" if x0 is not None else "the brick's pose"
        out["warnings"].append(
            f"start pose mismatch: the brick reports {_pose_text(b)} (NXT_BOOT_POSE, boot {boot['boot_count']}), "
            f"{src_assumed} is {_pose_text(assumed)}: off by {math.hypot(d[0], d[1]):.3f} m and {abs(d[2]):.3f} rad, "
            f"more than {START_POSE_SIGMAS:g} sigma ({lim[0]:.3f} m, {lim[2]:.3f} rad); using {using}")
    return out


def _sigmas_of_cov9(P):
    return [math.sqrt(max(P[0], 0.0)), math.sqrt(max(P[4], 0.0)), math.sqrt(max(P[8], 0.0))]


def _charge_control(update, context, discrete_state):
    """Run ``update`` and charge its time to the active timer's 'control' task."""
    tm = _clock._ACTIVE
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

        def _update_ack(self, context, discrete_state):
            return _charge_control(super()._update_ack, context, discrete_state)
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
    start: dict = field(default_factory=dict)     # HilStation.start
    mode: str = "periodic"
    poll: list | None = None

    def summary(self) -> dict:
        from evloc_drake.bridge.can import LINK_STATUS, SUB_STATUS
        from evloc_drake.bridge.mavlink import GPS_STATUS, MAV_LINK_STATUS, SETPOINT_STATUS
        from evloc_drake.bridge.nxt import GLOBAL_LINK_STATUS, NXT_SENSOR_STATUS
        names = {"can_status": LINK_STATUS, "mavlink_status": MAV_LINK_STATUS,
                 "gps_status": GPS_STATUS, "nxt_sensors_status": NXT_SENSOR_STATUS,
                 "can_global_link_status": GLOBAL_LINK_STATUS,
                 "setpoint_status": SETPOINT_STATUS}
        links = {k: dict(zip(names.get(k, SUB_STATUS), map(float, v)))
                 for k, v in self.links.items()}
        return {"duration": float(self.t[-1]) if len(self.t) else 0.0,
                "final_estimate": self.estimate[-1, :3].tolist() if len(self.t) else None,
                "realtime": self.realtime.as_dict() if self.realtime else None,
                "timing_ms": self.timing, "links": links, "start_pose": _plain_start(self.start),
                "mode": self.mode, "poll": self.poll}


def _plain_start(start: dict) -> dict:
    return {k: (list(map(float, v)) if k in ("x0", "offset") and v is not None else v)
            for k, v in (start or {}).items()}


def _collect(station: HilStation, context, realtime, timing) -> HilResult:
    logs = {}
    t = None
    for name, lg in station.loggers.items():
        log = lg.FindLog(context)
        logs[name] = log.data().T.copy()
        if name == "estimate":
            t = log.sample_times().copy()
    links = {k: v[-1] for k, v in logs.items() if k.endswith("_status") and len(v)}
    return HilResult(t, logs["estimate"], logs["pose_covariance"], logs, realtime, timing, links,
                     dict(station.start), station.mode, station.poll)


def run_hil(scenario, *, can=None, mavlink=None, links: dict | None = None,
            duration: float | None = None, robot_id: int = 0, record_dir=None,
            setpoints: bool = False, realtime_rate: float = 1.0, datum=None,
            gps_delay: float = 0.0, on_cycle=None, x0=None, boot_timeout: float = 0.0,
            mode: str = "periodic") -> HilResult:
    """Run the estimator diagram against the wire in wall-clock mode (``realtime_rate`` x real time),
    or, with ``mode="on-arrival"``, stepped when the robot's sensor frames arrive.

    With ``record_dir`` every link is recorded and ``estimates.npz`` / ``summary.json`` written
    there, ready for :func:`replay_hil`. ``x0`` / ``boot_timeout``: the start pose (:func:`build_hil`)."""
    from pydrake.systems.analysis import Simulator
    duration = float(duration if duration is not None else scenario.duration)
    with build_hil(scenario, can=can, mavlink=mavlink, links=links, robot_id=robot_id,
                   datum=datum, setpoints=setpoints, record_dir=record_dir,
                   gps_delay=gps_delay, x0=x0, boot_timeout=boot_timeout, mode=mode) as station:
        sim = Simulator(station.diagram)
        sim.Initialize()
        with TaskTimer(scenario.Ts) as tm:
            rt = station.advance(sim, duration, realtime_rate=realtime_rate, on_cycle=on_cycle)
        res = _collect(station, sim.get_context(), rt, tm.report())
    if record_dir:
        _save(Path(record_dir), res)
    return res


def replay_hil(scenario, record_dir=None, *, duration: float | None = None, robot_id: int = 0,
               setpoints: bool = False, datum=None, gps_delay: float = 0.0,
               replay_logs: dict | None = None, links: dict | None = None,
               realtime_rate: float = 0.0) -> HilResult:
    """Replay a recorded run into the same diagram, unpaced: the logs in ``record_dir``
    (``can.asc``, ``mavlink.tlog``) or the files named in ``replay_logs`` (transport name ->
    file). Lines of a log that cannot be read are dropped and counted in
    ``res.timing["replay_drops"]``. The start pose is the recorded one (``start_pose.json``).
    Compare the result with ``load_recorded(record_dir)``. ``links``: live views (``{"meshcat":
    LiveView}``), which read the replay and change none of its values; ``realtime_rate`` > 0 paces it."""
    from pydrake.systems.analysis import Simulator
    rec = Path(record_dir) if record_dir else None
    if rec is None and not replay_logs:
        raise ValueError("replay needs a recording folder or the log files")
    summ = rec / "summary.json" if rec else None
    meta = json.loads(summ.read_text()) if summ is not None and summ.exists() else {}
    if duration is None:
        duration = meta.get("duration", scenario.duration)
    x0 = None
    if rec is not None and (rec / START_POSE_FILE).exists():
        x0 = json.loads((rec / START_POSE_FILE).read_text()).get("x0")
    with build_hil(scenario, robot_id=robot_id, datum=datum, setpoints=setpoints,
                   replay_dir=rec, replay_logs=replay_logs, gps_delay=gps_delay, x0=x0,
                   poll=meta.get("poll"), links=links) as station:
        sim = Simulator(station.diagram)
        if realtime_rate > 0:
            sim.set_target_realtime_rate(realtime_rate)
        sim.Initialize()
        w0 = time.perf_counter()
        with TaskTimer(scenario.Ts) as tm:
            sim.AdvanceTo(float(duration))
        wall = time.perf_counter() - w0
        res = _collect(station, sim.get_context(), None, tm.report())
        res.timing["replay_wall_s"] = wall
        res.timing["replay_drops"] = {name: dict(getattr(i, "replay_drops", {}) or {})
                                      for name, i in station.interfaces.items()}
    return res


START_POSE_FILE = "start_pose.json"


def _save(rec: Path, res: HilResult) -> None:
    np.savez(rec / "estimates.npz", t=res.t, estimate=res.estimate, pose_cov=res.pose_cov,
             stats=res.logs.get("stats", np.zeros((len(res.t), 0))))
    (rec / START_POSE_FILE).write_text(json.dumps(_plain_start(res.start), indent=1))
    (rec / "summary.json").write_text(json.dumps(res.summary(), indent=1))


def load_recorded(record_dir) -> dict:
    """The estimates a recorded live run produced (``t``, ``estimate``, ``pose_cov``)."""
    with np.load(Path(record_dir) / "estimates.npz") as z:
        return {k: z[k] for k in z.files}
