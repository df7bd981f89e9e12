"""Bridge latency and throughput (not part of the test run).

1. Frame-in -> estimate-out latency with N emulated NXT robots at 20 Hz: every 50 ms each robot
   sends ENCODERS, GYRO, COMPASS, ACCEL_1, ACCEL_2; one diagram runs a CAN sensor adapter, the
   core's estimator (KF2s4m) and an ESTIMATE_POSE publisher per robot. Latency = wall time from an
   ENCODERS frame's send to the first ESTIMATE_POSE frame of that robot that shows it: each robot's
   wheels alternate between rest and 10 counts per period (0.1 m/s) every 6 periods, the publisher
   carries the estimate's world velocity (vx_W, vy_W in X, Y), and a sample is the time from the send of
   the first frame after a change to the first estimate whose speed moved from the last one before the
   send by a tenth of the step, in the step's direction (so an estimate computed before the frame
   reached the filter never counts, and the filter's own convergence does not).
   As over the bridge, every robot has its own station (diagram, simulator, ``CanInterface`` with the
   bridge's poll, ``station.poll_period_for``), all on one bus with one reader that routes robot k's
   frames to station k.
   * ``periodic``: each station runs the bridge's own periodic clock, ``HilStation.advance``, in a
     thread of its own (each robot's bridge is its own process): ``station.lock_phase`` starts its
     50 ms tick half a period after its robot's frames, then ``clock.advance_wall_clock`` paces it. So
     the latency is that half period plus the publisher's 1 ms (``station.WRITE_OFFSET``), ~26 ms,
     whatever the robot's send phase; the goal is p99 <= 60 ms. (One tick for all robots, as this
     benchmark ran before, waits uniformly in [0, 50) ms for the tick: p99 ~ 50 ms + the step's cost.)
   * ``on-arrival``: message-clocked (``clock.advance_stations_on_arrival``, one loop for the
     stations): a station is stepped when its robot's cycle's frames are in, so the latency is the
     step's cost (goal p99 <= 10 ms).
   ``--load`` starts a CPU hog (``--load-procs`` busy processes, pinned to the last CPU when the
   machine allows it) for the run, as the test suite on the other core would be.
2. Sustained frame rate: ENCODERS frames of 10 robots are blasted at a rate R for ``--burst`` s
   into a CanInterface with one subscriber per robot (wall clock). R is sustained when every frame
   sent was accepted by its subscriber (none lost, none rejected) by 0.3 s after the burst.

    python benchmarks/bridge_latency.py [--robots 10] [--duration 10] [--remote]
        [--mode periodic|on-arrival|both] [--load] [--skip-throughput] [--json FILE|-]

``--remote`` runs the bus through a python-can-remote server on 127.0.0.1 (as the HIL test does)
instead of python-can's in-process virtual bus.
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pydrake.systems.analysis import Simulator  # noqa: E402
from pydrake.systems.framework import DiagramBuilder  # noqa: E402

from evloc_drake.bridge.can import CanInterface, CanSubscriber, load_dbc  # noqa: E402
from evloc_drake.bridge.nxt import add_velocity_probe  # noqa: E402
from evloc_drake.bridge.station import WRITE_OFFSET, HilStation, poll_period_for  # noqa: E402
from evloc_drake.bridge.clock import TaskTimer, advance_stations_on_arrival, advance_wall_clock  # noqa: E402
from evloc_drake.scenarios.builder import make_estimator  # noqa: E402
from evloc_drake.scenarios.config import Scenario  # noqa: E402

DB = load_dbc()
#: [vx_W, vy_W, theta] of pose_velocity [x, y, theta, vx_W, vy_W] -> ESTIMATE_POSE X, Y, THETA
ON_COUNTS = 10          # counts per 50 ms while moving (0.1 m/s at r = 28 mm)
TOGGLE = 6              # periods at rest, then periods moving
SWITCH_INTERVAL = 0.0005  # s: the GIL's switch interval while measuring (see latency())


def _bus_factory(remote: bool):
    if not remote:
        ch = f"bench{time.monotonic_ns()}"
        return (lambda: can.Bus(interface="virtual", channel=ch)), None
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    srv = subprocess.Popen([sys.executable, "-m", "can_remote", "-i", "virtual", "-c", "bench",
                            "-H", "127.0.0.1", "-p", str(port)], stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    for _ in range(200):
        try:
            socket.create_connection(("127.0.0.1", port), 0.2).close()
            break
        except OSError:
            time.sleep(0.05)
    return (lambda: can.Bus(interface="remote", channel=f"ws://127.0.0.1:{port}/")), srv


def _enc(name, rid, **sig):
    m = DB.get_message_by_name(name)
    return can.Message(arbitration_id=m.frame_id + rid, is_extended_id=False,
                       data=m.encode(sig, strict=False))


SENSOR_FRAMES = ("ENCODERS", "GYRO", "COMPASS", "ACCEL_1", "ACCEL_2")


def set_rt_priority(prio: int) -> bool:
    """SCHED_FIFO at ``prio`` for this process (as a HIL station runs on a shared machine); False when
    the system refuses it. The CPU hog of ``--load`` is reset to SCHED_OTHER."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        return True
    except (AttributeError, PermissionError, OSError):
        return False


def _normal_priority():
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass


def start_load(n_procs=1):
    """``n_procs`` busy-looping processes (pinned to the last CPU where affinity can be set), at normal
    priority whatever this process runs at."""
    procs = []
    for _ in range(n_procs):
        pr = subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=_normal_priority)
        try:
            os.sched_setaffinity(pr.pid, {max(os.sched_getaffinity(0))})
        except (AttributeError, OSError):
            pass
        procs.append(pr)
    return procs


def stop_load(procs):
    for pr in procs:
        pr.terminate()
    for pr in procs:
        try:
            pr.wait(5)
        except subprocess.TimeoutExpired:
            pr.kill()


def _add_robot(b, iface, r, sc):
    """One robot's CAN sources, KF2s4m and an ESTIMATE_POSE publisher (of [vx_W, vy_W, theta])."""
    add_velocity_probe(b, iface, make_estimator(sc)[0], robot_id=r, publish_offset=WRITE_OFFSET)


class _Route(can.Listener):
    """One reader for the per-robot stations: robot k's frames (base id + k) to station k."""

    def __init__(self, ifaces):
        self.ifaces = ifaces

    def on_message_received(self, msg):
        i = msg.arbitration_id & 0xF
        if i < len(self.ifaces):
            self.ifaces[i].dispatch(msg)


def advance_stations_periodic(stations, sims, duration: float):
    """Each station's ``HilStation.advance`` (phase lock, then the paced wall clock) in a thread of its
    own, as each robot's bridge process runs it; the reports in station order."""
    reports = [None] * len(stations)
    errors = []

    def run(i):
        try:
            reports[i] = stations[i].advance(sims[i], duration)
        except BaseException as e:          # noqa: BLE001 -- re-raised in the caller's thread
            errors.append(e)
    threads = [threading.Thread(target=run, args=(i,), daemon=True) for i in range(len(stations))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    return reports


def latency(n_robots=10, duration=10.0, remote=False, mode="periodic", phase="spread", periodic_poll=None):
    """One station (diagram, simulator) per robot, as over the bridge, all on one bus and one reader.
    Periodic: each station phase-locked and paced in its own thread (``HilStation.advance``). On
    arrival: stepped by one loop when that robot's frames are in. ``phase``: ``spread`` (robot r sends
    r Ts / N after robot 0, as independent clocks would) or ``in-phase`` (all at once: on arrival the
    worst case, the steps queue). ``periodic_poll`` = (period, offset) [s]: an experiment, another poll
    than the bridge's in periodic mode."""
    if mode not in ("periodic", "on-arrival"):
        raise ValueError(f"mode {mode!r}: use periodic or on-arrival")
    make_bus, srv = _bus_factory(remote)
    notifier = None
    try:
        sc = Scenario(name="bench", duration=duration, global_sensor="none")
        sc.trigger.kind = "none"
        poll = poll_period_for(mode, 0.05)        # the bridge's: once per period, Ts/4 (periodic) or Ts/2 before the step
        if mode == "periodic" and periodic_poll is not None:
            poll = tuple(periodic_poll)
        kw = {"poll_period": poll[0], "poll_offset": poll[1]} if poll else {}
        bus = make_bus()
        sims, ifaces, watches, stations = [], [], [], []
        cond = threading.Condition()
        for r in range(n_robots):
            b = DiagramBuilder()
            iface = b.AddSystem(CanInterface(bus, shared_bus=True, **kw))
            _add_robot(b, iface, r, sc)
            sims.append(Simulator(b.Build()))
            ifaces.append(iface)
            ids = [DB.get_message_by_name(m).frame_id + r for m in SENSOR_FRAMES]
            if mode == "on-arrival":
                watches.append(iface.watch_arrivals(ids, cond=cond))
            stations.append(HilStation(diagram=sims[-1].get_system(), estimator=None, interfaces={"can": iface},
                                       mode=mode, Ts=0.05, sensor_frames=tuple(ids)))
        poll = ifaces[0].poll_period
        notifier = can.Notifier(bus, [_Route(ifaces)], timeout=0.1)
        for sim in sims:
            sim.Initialize()
        n_systems = sum(len(sim.get_system().GetSystems()) for sim in sims)
        listener, gen_bus = make_bus(), make_bus()
        stop = threading.Event()
        est_rx = {r: [] for r in range(n_robots)}      # (time.time() sent, speed of the estimate)
        gen_epoch = []                                 # time.time() of the robots' schedule's t = 0
        sent = {r: [] for r in range(n_robots)}        # (time.time() sent, moving) of each cycle
        est_msg = DB.get_message_by_name("ESTIMATE_POSE")

        def listen():
            while not stop.is_set():
                m = listener.recv(0.05)
                if m is not None and 0x180 <= m.arbitration_id < 0x180 + n_robots:
                    # the frame's own stamp: python-can's virtual bus sets it when the station sends
                    # (time.time()), so the listener thread's scheduling delay does not count
                    d = est_msg.decode(bytes(m.data), decode_choices=False)
                    est_rx[m.arbitration_id - 0x180].append((m.timestamp, float(np.hypot(d["X"], d["Y"]))))

        def generate():
            k = 0
            counts = 0
            t0 = time.perf_counter()
            gen_epoch.append(time.time() - (time.perf_counter() - t0))
            while not stop.is_set():
                ms = (50 * k) % 65536
                moving = (k // TOGGLE) % 2 == 1
                counts += ON_COUNTS if moving else 0
                for r in range(n_robots):
                    if phase == "spread":
                        delay = t0 + 0.05 * (k + r / n_robots) - time.perf_counter()
                        if delay > 0:
                            time.sleep(delay)
                    frames = [_enc("ENCODERS", r, ENC_L=counts, ENC_R=counts, T_MS=ms),
                              _enc("GYRO", r, RATE=0.01, T_MS=ms),
                              _enc("COMPASS", r, HEADING=90.0, T_MS=ms),
                              _enc("ACCEL_1", r, AX=0.0, AY=0.0, AZ=9.8, T_MS=ms),
                              _enc("ACCEL_2", r, AX=0.0, AY=0.0, AZ=9.8, T_MS=ms)]
                    t_send = time.time()
                    for f in frames:
                        gen_bus.send(f)
                    sent[r].append((t_send, moving))
                k += 1
                delay = t0 + 0.05 * k - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)

        # periodic: the emulated robots, the listener and the stations' threads share this process's GIL;
        # over the bridge each is a process of its own. At the default 5 ms switch interval a station's
        # step delayed the next robot's frames by 5-15 ms (a robot is not slowed by another robot's
        # bridge): hand the GIL over every 0.5 ms instead (on arrival one loop steps the stations)
        switch = sys.getswitchinterval()
        if mode == "periodic":
            sys.setswitchinterval(SWITCH_INTERVAL)
        th = [threading.Thread(target=listen, daemon=True),
              threading.Thread(target=generate, daemon=True)]
        for t in th:
            t.start()
        with TaskTimer(0.05) as tm:
            if mode == "on-arrival":
                rts = advance_stations_on_arrival(list(zip(sims, watches)), duration, 0.05,
                                                  write_offset=WRITE_OFFSET)
            else:
                rts = advance_stations_periodic(stations, sims, duration)
        stop.set()
        for t in th:
            t.join(2.0)
        sys.setswitchinterval(switch)
        lat, unseen, per_robot = [], 0, []
        tenth = 0.1 * ON_COUNTS / 360.0 * 2 * np.pi * 0.028 / 0.05
        for r in range(n_robots):
            n_before = len(lat)
            rx = np.asarray(est_rx[r]).reshape(-1, 2)
            cyc = sent[r]
            for j in range(20, len(cyc) - 5):
                if cyc[j][1] == cyc[j - 1][1]:
                    continue                       # not a change of speed
                ts, moving = cyc[j]
                i = np.searchsorted(rx[:, 0], ts)
                if i == 0:
                    continue
                before = rx[i - 1, 1]
                hit = np.nonzero((rx[i:, 1] > before + tenth) if moving else (rx[i:, 1] < before - tenth))[0]
                if len(hit) and rx[i + hit[0], 0] < cyc[j + 1][0] + 0.2:
                    lat.append(rx[i + hit[0], 0] - ts)
                else:
                    unseen += 1
            per_robot.append(float(np.median(lat[n_before:]) * 1e3) if len(lat) > n_before else float("nan"))
        lat = np.asarray(lat) * 1e3
        # periodic: each station's tick phase after its robot's scheduled sends (from the clocks' own
        # references, so without the wake-up jitter of single samples): Ts/2 when locked
        tick_phase = ([float(1e3 * ((rt.wall_start - gen_epoch[0] - 0.05 * r / n_robots) % 0.05))
                       for r, rt in enumerate(rts)] if mode == "periodic" and phase == "spread" and gen_epoch
                      else None)
        rx_frames = sum(float(i.GetOutputPort("status").Eval(i.GetMyContextFromRoot(sim.get_context()))[0])
                        for i, sim in zip(ifaces, sims))
        if notifier is not None:
            notifier.stop(1.0)
        for i in ifaces:
            i.close()
        bus.shutdown()
        listener.shutdown()
        gen_bus.shutdown()
        arr = [r.arrival for r in rts if r.arrival]
        return {"mode": mode, "robots": n_robots, "stations": len(sims), "phase": phase,
                "duration_s": duration, "poll_s": poll,
                "load_avg_1min": os.getloadavg()[0],
                "arrival": {"complete": sum(a["complete"] for a in arr), "partial": sum(a["partial"] for a in arr),
                            "timeout": sum(a["timeout"] for a in arr),
                            "station_p99_ms_max": max((a["latency_p99_ms"] for a in arr), default=None)}
                if arr else None,
                "phase_locked": sum(st.phase is not None for st in stations) if mode == "periodic" else None,
                "bus": "remote" if remote else "virtual",
                "frames_per_s_in": 5 * 20 * n_robots, "latency_p50_ms": float(np.percentile(lat, 50)),
                "latency_p99_ms": float(np.percentile(lat, 99)), "latency_max_ms": float(lat.max()),
                "latency_p50_ms_per_robot": per_robot, "tick_phase_ms_per_robot": tick_phase,
                "samples": int(len(lat)), "changes_not_seen": unseen,
                "missed_deadlines": sum(len(r.missed_deadlines) for r in rts),
                "achieved_rate": float(np.mean([r.achieved_rate for r in rts])), "cycle_timing_ms": tm.report(),
                "bridge_rx_frames": rx_frames, "n_systems": n_systems}
    finally:
        if srv is not None:
            srv.terminate()
            srv.wait(5)


def sustained_rate(rates=(1000, 2000, 4000, 8000, 16000, 32000), burst=2.0, remote=False,
                   n_ids=10, poll=0.005):
    make_bus, srv = _bus_factory(remote)
    results = []
    try:
        for R in rates:
            b = DiagramBuilder()
            iface = b.AddSystem(CanInterface(make_bus(), poll_period=poll))
            subs = [b.AddSystem(CanSubscriber(iface, "ENCODERS", robot_id=r)) for r in range(n_ids)]
            sim = Simulator(b.Build())
            sim.Initialize()
            gen = make_bus()
            n_sent = [0]

            def blast():
                t0 = time.perf_counter()
                k = 0
                total = int(R * burst)
                while k < total:
                    due = int((time.perf_counter() - t0) * R) + 1
                    while k < min(due, total):
                        r = k % n_ids
                        gen.send(_enc("ENCODERS", r, ENC_L=k, ENC_R=k, T_MS=(k // n_ids) % 65536))
                        k += 1
                    time.sleep(0.0005)
                n_sent[0] = k

            th = threading.Thread(target=blast, daemon=True)
            t_start = time.perf_counter()
            th.start()
            rt = advance_wall_clock(sim, burst + 0.3, 0.05, 1.0)
            th.join(10.0)
            t_send = time.perf_counter() - t_start
            ctx = sim.get_context()
            got = sum(s.GetOutputPort("status").Eval(s.GetMyContextFromRoot(ctx))[0] for s in subs)
            rej = sum(s.GetOutputPort("status").Eval(s.GetMyContextFromRoot(ctx))[2:9].sum()
                      for s in subs)
            iface.close()
            gen.shutdown()
            ok = got == n_sent[0] and rej == 0 and not th.is_alive()
            results.append({"rate": R, "sent": n_sent[0], "accepted": int(got),
                            "rejected": int(rej), "send_wall_s": round(t_send, 3),
                            "missed_deadlines": len(rt.missed_deadlines), "no_loss": bool(ok)})
            if not ok:
                break
        best = max([r["rate"] for r in results if r["no_loss"]], default=0)
        return {"bus": "remote" if remote else "virtual", "max_sustained_frames_per_s": best,
                "steps": results}
    finally:
        if srv is not None:
            srv.terminate()
            srv.wait(5)


def main(argv=None):
    from evloc_drake.validation import OneLineArgumentParser
    p = OneLineArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=10, help="emulated robots")
    p.add_argument("--duration", type=float, default=10.0, help="seconds per latency run")
    p.add_argument("--burst", type=float, default=2.0, help="seconds per throughput step")
    p.add_argument("--remote", action="store_true", help="through a can_remote server on 127.0.0.1")
    p.add_argument("--poll", type=float, default=0.01,
                   help="poll period of the throughput measurement [s] (the latency uses the bridge's)")
    p.add_argument("--mode", choices=("periodic", "on-arrival", "both"), default="both",
                   help="station clock mode(s) to measure")
    p.add_argument("--phase", choices=("spread", "in-phase"), default="spread",
                   help="robots' send times: spread over the period (independent clocks) or all at once")
    p.add_argument("--periodic-poll", type=float, nargs=2, default=None, metavar=("PERIOD", "OFFSET"),
                   help="experiment: poll the CAN link at this period and offset [s] in periodic mode instead "
                        "of the bridge's once per period, Ts/4 before the step (None: the bridge's)")
    p.add_argument("--load", action="store_true", help="also measure with a CPU hog running")
    p.add_argument("--load-procs", type=int, default=1, help="busy processes of --load")
    p.add_argument("--rt-priority", type=int, default=0,
                   help="run under SCHED_FIFO at this priority (1-99; 0: normal scheduling)")
    p.add_argument("--skip-latency", action="store_true")
    p.add_argument("--skip-throughput", action="store_true")
    p.add_argument("--json", metavar="FILE", default=None,
                   help="also write every measured field as JSON to FILE (- for standard output, after the summary)")
    a = p.parse_args(argv)
    out = {"latency": [], "rt_priority": a.rt_priority if a.rt_priority and set_rt_priority(a.rt_priority) else 0}
    modes = ("periodic", "on-arrival") if a.mode == "both" else (a.mode,)
    if not a.skip_latency:
        for loaded in ((False, True) if a.load else (False,)):
            hog = start_load(a.load_procs) if loaded else []
            try:
                for m in modes:
                    r = latency(a.robots, a.duration, a.remote, m, a.phase, a.periodic_poll)
                    r["cpu_hog_procs"] = len(hog)
                    r["rt_priority"] = out["rt_priority"]
                    out["latency"].append(r)
            finally:
                stop_load(hog)
    if not a.skip_throughput:
        out["throughput"] = sustained_rate(burst=a.burst, remote=a.remote, poll=a.poll)
    for lat in out["latency"]:
        goal = 10.0 if lat["mode"] == "on-arrival" else 60.0
        print(f"{lat['mode']:>10s} {'loaded' if lat['cpu_hog_procs'] else 'idle':>6s}: {lat['robots']} robots x 20 Hz "
              f"({lat['frames_per_s_in']} frames/s, {lat['phase']}, {lat['stations']} station(s), {lat['bus']} bus, "
              f"poll {lat['poll_s'] * 1e3:.0f} ms, "
              f"{'SCHED_FIFO ' + str(lat['rt_priority']) if lat['rt_priority'] else 'normal priority'}, "
              f"{'' if lat['phase_locked'] is None else str(lat['phase_locked']) + ' phase-locked, '}"
              f"load avg {lat['load_avg_1min']:.1f}): p50 {lat['latency_p50_ms']:.1f} ms, "
              f"p99 {lat['latency_p99_ms']:.1f} ms (goal {goal:.0f}), max {lat['latency_max_ms']:.1f} ms; "
              f"missed 50 ms deadlines {lat['missed_deadlines']}")
    th = out.get("throughput")
    if th:
        print(f"max sustained rate without loss ({th['bus']}): {th['max_sustained_frames_per_s']} frames/s")
    if a.json == "-":
        print(json.dumps(out, indent=1))
    elif a.json:
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
