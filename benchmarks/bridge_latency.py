"""Bridge latency and throughput (not part of the test run).

1. Frame-in -> estimate-out latency with N emulated NXT robots at 20 Hz: every 50 ms each robot
   sends ENCODERS, GYRO, COMPASS, ACCEL_1, ACCEL_2; one diagram runs, in wall-clock mode, a CAN
   sensor adapter, the core's estimator (KF2s4m) and an ESTIMATE_POSE publisher per robot.
   Latency = wall time from an ENCODERS frame's send to the next ESTIMATE_POSE frame of that robot
   on the bus. It includes the wait for the next 50 ms filter tick (uniform in [0, 50) ms), so
   ~25 ms is the floor of the median.
2. Sustained frame rate: ENCODERS frames of 10 robots are blasted at a rate R for ``--burst`` s
   into a CanInterface with one subscriber per robot (wall clock). R is sustained when every frame
   sent was accepted by its subscriber (none lost, none rejected) by 0.3 s after the burst.

    python benchmarks/bridge_latency.py [--robots 10] [--duration 10] [--remote]

``--remote`` runs the bus through a python-can-remote server on 127.0.0.1 (as the HIL test does)
instead of python-can's in-process virtual bus.
"""
from __future__ import annotations

import argparse
import json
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
from pydrake.systems.primitives import ConstantVectorSource, MatrixGain  # noqa: E402

from evloc_drake.bridge.can import CanInterface, CanPublisher, CanSubscriber, load_dbc  # noqa: E402
from evloc_drake.bridge.nxt import add_nxt_can_sources  # noqa: E402
from evloc_drake.bridge.clock import TaskTimer, advance_wall_clock  # noqa: E402
from evloc_drake.scenarios.builder import make_estimator  # noqa: E402
from evloc_drake.scenarios.config import Scenario  # noqa: E402

DB = load_dbc()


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


def latency(n_robots=10, duration=10.0, remote=False, poll=0.005):
    make_bus, srv = _bus_factory(remote)
    try:
        sc = Scenario(name="bench", duration=duration, global_sensor="none")
        sc.trigger.kind = "none"
        b = DiagramBuilder()
        iface = b.AddSystem(CanInterface(make_bus(), poll_period=poll))
        for r in range(n_robots):
            src = add_nxt_can_sources(b, iface, robot_id=r)
            est, _ = make_estimator(sc)
            est = b.AddNamedSystem(f"estimator{r}", est)
            names = {est.get_input_port(i).get_name() for i in range(est.num_input_ports())}
            b.Connect(src["z_v"], est.GetInputPort("z_v"))
            if "u" in names:
                b.Connect(src["u"], est.GetInputPort("u"))
            b.Connect(src["global_reply"], est.GetInputPort("global_reply"))
            zero = b.AddSystem(ConstantVectorSource([0.0]))
            b.Connect(zero.get_output_port(), src["request"])
            for extra in ("control_error", "n_sat"):
                if extra in names:
                    b.Connect(zero.get_output_port(), est.GetInputPort(extra))
            sel = b.AddSystem(MatrixGain(np.eye(3, 5)))
            b.Connect(est.GetOutputPort("pose_velocity"), sel.get_input_port())
            pub = b.AddSystem(CanPublisher(iface, "ESTIMATE_POSE", robot_id=r,
                                           signals=["X", "Y", "THETA"], counter_signal="SEQ"))
            b.Connect(sel.get_output_port(), pub.GetInputPort("value"))
        sim = Simulator(b.Build())
        sim.Initialize()
        n_systems = len(sim.get_system().GetSystems())
        listener, gen_bus = make_bus(), make_bus()
        stop = threading.Event()
        est_rx = {r: [] for r in range(n_robots)}
        sent = {r: [] for r in range(n_robots)}

        def listen():
            while not stop.is_set():
                m = listener.recv(0.05)
                if m is not None and 0x180 <= m.arbitration_id < 0x180 + n_robots:
                    est_rx[m.arbitration_id - 0x180].append(time.perf_counter())

        def generate():
            k = 0
            t0 = time.perf_counter()
            while not stop.is_set():
                ms = (50 * k) % 65536
                for r in range(n_robots):
                    frames = [_enc("ENCODERS", r, ENC_L=3 * k, ENC_R=3 * k + r, T_MS=ms),
                              _enc("GYRO", r, RATE=0.01, T_MS=ms),
                              _enc("COMPASS", r, HEADING=90.0, T_MS=ms),
                              _enc("ACCEL_1", r, AX=0.0, AY=0.0, AZ=9.8, T_MS=ms),
                              _enc("ACCEL_2", r, AX=0.0, AY=0.0, AZ=9.8, T_MS=ms)]
                    sent[r].append(time.perf_counter())
                    for f in frames:
                        gen_bus.send(f)
                k += 1
                delay = t0 + 0.05 * k - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)

        th = [threading.Thread(target=listen, daemon=True),
              threading.Thread(target=generate, daemon=True)]
        for t in th:
            t.start()
        with TaskTimer(0.05) as tm:
            rt = advance_wall_clock(sim, duration, 0.05, 1.0)
        stop.set()
        for t in th:
            t.join(2.0)
        lat = []
        for r in range(n_robots):
            rx = np.asarray(est_rx[r])
            for ts in sent[r][20:-5]:
                i = np.searchsorted(rx, ts)
                if i < len(rx):
                    lat.append(rx[i] - ts)
        lat = np.asarray(lat) * 1e3
        st = iface.GetOutputPort("status").Eval(iface.GetMyContextFromRoot(sim.get_context()))
        iface.close()
        listener.shutdown()
        gen_bus.shutdown()
        return {"robots": n_robots, "duration_s": duration, "poll_s": poll,
                "bus": "remote" if remote else "virtual",
                "frames_per_s_in": 5 * 20 * n_robots, "latency_p50_ms": float(np.percentile(lat, 50)),
                "latency_p99_ms": float(np.percentile(lat, 99)), "latency_max_ms": float(lat.max()),
                "samples": int(len(lat)), "missed_deadlines": len(rt.missed_deadlines),
                "achieved_rate": rt.achieved_rate, "cycle_timing_ms": tm.report(),
                "bridge_rx_frames": float(st[0]), "n_systems": n_systems}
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
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=10)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--burst", type=float, default=2.0)
    p.add_argument("--remote", action="store_true")
    p.add_argument("--poll", type=float, default=0.01, help="bridge poll period [s]")
    p.add_argument("--skip-latency", action="store_true")
    a = p.parse_args(argv)
    out = {}
    if not a.skip_latency:
        out["latency"] = latency(a.robots, a.duration, a.remote, a.poll)
    out["throughput"] = sustained_rate(burst=a.burst, remote=a.remote, poll=a.poll)
    print(json.dumps(out, indent=1))
    lat = out.get("latency")
    if lat:
        print(f"\n{lat['robots']} robots x 20 Hz ({lat['frames_per_s_in']} frames/s, {lat['bus']} bus): "
              f"frame-in -> estimate-out p50 {lat['latency_p50_ms']:.1f} ms, "
              f"p99 {lat['latency_p99_ms']:.1f} ms; missed 50 ms deadlines {lat['missed_deadlines']}")
    th = out["throughput"]
    print(f"max sustained rate without loss ({th['bus']}): {th['max_sustained_frames_per_s']} frames/s")


if __name__ == "__main__":
    main()
