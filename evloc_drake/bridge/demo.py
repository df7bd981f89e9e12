"""``evloc hil demo [FILE] [--duration S] [--out DIR] [--set k=v ...]``: the HIL bridge in one command.

It starts, all on 127.0.0.1 with free ports:

* a ``python -m can_remote`` server (a virtual CAN bus shared across processes);
* the NXT emulator (``evloc_drake.hil.devices.nxt --kind`` the diagram's ``robot.kind``), answering
  the camera's GLOBAL_POSE_REQUEST itself (``--camera``) when the diagram's ``global_sensor`` is
  ``camera``, and sending its true pose to the GPS emulator when it is ``gps``;
* the GPS emulator (``evloc_drake.hil.devices.gps --heading``, the simulated GPS's rate, sigma,
  bias, outages and N_sat) for ``global_sensor: gps``; on the differential robot its fixes go to the
  bridge over MAVLink, on the Ackermann robot (as outdoors, §8.2) to
* the IGEPv2 relay (``evloc_drake.hil.devices.igep``), which answers the bridge's CAN
  GLOBAL_POSE_REQUEST with the latest fix, its sigma (SIGMA_XY, SIGMA_THETA from the fix's accuracies)
  and its age, and drops fixes with N_sat <= ``trigger.n_sat_min``;
* the bridge (the station of :mod:`evloc_drake.bridge.station`) in this process, recording into
  ``DIR/rec``. It takes its start pose from the brick's NXT_BOOT_POSE (``--x0`` places the emulated
  robot; the default is the diagram's start) and warns when it is off the diagram's start.

Each emulator says "ready" on its log once its links are open; the bridge starts after all of them did
(at most ``--startup`` s).

It runs them for ``--duration`` s of wall clock, prints a status line, stops every process (their
own process groups; SIGTERM, then SIGKILL) whatever happens, including Ctrl-C and SIGTERM, and
prints the bridge's mean position error (against the NXT emulator's true pose) beside a pure
simulation of the same diagram, overrides and seed (``scenarios.builder.run_scenario``, as
``evloc run``). ``DIR/hil_summary.json`` holds the numbers.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import math

from evloc_drake.analysis.metrics import json_text
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from evloc_drake.validation import ConfigError

DEVICES = "evloc_drake.hil.devices"
STATUS_EVERY_TTY = 1.0      # s between status-line updates on a terminal
STATUS_EVERY_LOG = 10.0     # s between status lines otherwise
BOOT_TIMEOUT = 2.5          # s the bridge waits for the brick's NXT_BOOT_POSE (sent every second while idle)


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop_process(p: subprocess.Popen, timeout: float = 5.0, group: bool = False) -> None:
    """Stop a child within bounded time: SIGTERM, then SIGKILL after ``timeout`` s; to its whole process
    group when ``group`` (a child started with ``start_new_session``)."""
    if p.poll() is not None:
        return

    def send(sig):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, sig) if group else p.send_signal(sig)
    send(signal.SIGTERM)
    try:
        p.wait(timeout)
    except subprocess.TimeoutExpired:
        send(signal.SIGKILL)
        p.wait(timeout)


class Children:
    """Child processes, each in its own process group (so a Ctrl-C reaches only this process, and
    a child's own children go with it). :meth:`close` stops all of them within bounded time."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *args) -> subprocess.Popen:
        log = open(self.log_dir / f"{name}.log", "w")
        try:
            # cwd = the log folder: from a source checkout's root, ``python -m`` would find the checkout's
            # evloc_drake/ (without the hil/ package the wheel maps into it) before the installed one
            p = subprocess.Popen([sys.executable, *map(str, args)], stdout=log, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL, start_new_session=True, cwd=str(self.log_dir))
        finally:
            log.close()
        self.procs[name] = p
        return p

    def check_alive(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is not None:
                tail = (self.log_dir / f"{name}.log").read_text(errors="replace").strip().splitlines()[-1:]
                raise ConfigError(f"the {name} emulator exited early (code {p.returncode}): "
                                  f"{tail[0] if tail else 'no output'} (log: {self.log_dir / name}.log)")

    def stop(self, name: str, timeout: float = 5.0) -> None:
        p = self.procs.get(name)
        if p is not None:
            stop_process(p, timeout, group=True)

    def close(self) -> None:
        for name in reversed(list(self.procs)):
            self.stop(name)


def wait_for_port(port: int, children: Children, timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        children.check_alive()
        try:
            socket.create_connection(("127.0.0.1", port), 0.2).close()
            return
        except OSError:
            time.sleep(0.05)
    raise ConfigError(f"the can_remote server on 127.0.0.1:{port} did not start within {timeout:g} s "
                      f"(is python-can-remote installed? pip install 'evloc-drake[hil]')")


def wait_ready(children: Children, names, timeout: float) -> None:
    """Until every emulator in ``names`` wrote "ready" to its log (bounded; an early exit is an error)."""
    deadline = time.monotonic() + timeout
    left = list(names)
    while left:
        children.check_alive()
        left = [n for n in left if "ready" not in (children.log_dir / f"{n}.log").read_text(errors="replace")]
        if not left:
            return
        if time.monotonic() > deadline:
            raise ConfigError(f"the {', '.join(left)} emulator{'s' if len(left) > 1 else ''} did not start "
                              f"within {timeout:g} s (--startup; logs in {children.log_dir})")
        time.sleep(0.05)


def start_pose(sc) -> list[float]:
    """Where the bridge assumes the robot starts (``build_hil``: the path's start for the default x0)."""
    from evloc_drake.models import navigation as nav
    if list(sc.robot.x0) != [0.25, 0.25, 0.0]:
        return [float(v) for v in sc.robot.x0]
    n = sc.navigation
    centre = None if not n.origin else (n.origin[0] + 0.5 * n.size, n.origin[1] + 0.5 * n.size)
    return [float(v) for v in nav.path_start_pose(nav.make_path(n.path, size=n.size, centre=centre))]


def nxt_sensor_args(sc) -> list:
    """The NXT emulator's gyro, compass and accelerometer errors set to the simulated suite's
    (``scenarios.world.sensor_configs``), so that the bridge and the paired simulation see the same
    error processes."""
    from evloc_drake.scenarios.world import sensor_configs
    _, gyro, comp, acc, _, _ = sensor_configs(sc)
    return ["--gyro", gyro.sigma, gyro.bias, "--compass", comp.sigma_deg, *comp.distortion_deg,
            "--accel", acc.sigma, acc.bias[0]]


def gps_args(sc) -> list:
    """The GPS emulator configured as the simulated receiver (``sensors.gps_*``; seed as the simulation's
    Gps). GPS_RAW_INT carries the horizontal and the heading accuracy (h_acc, hdg_acc), so the bridge (or
    the relay) uses both sigmas of each fix, which grow as N_sat falls, as the simulated GPS's do."""
    s = sc.sensors
    args = ["--rate", s.gps_rate, "--sigma", s.gps_noise, "--bias", s.gps_bias,
            "--n-sat-mean", s.gps_nsat_mean, "--seed", int(sc.seed) * 7919 + 13, "--heading",
            "--msg", "GPS_RAW_INT"]
    if s.gps_outage_rate > 0:
        args += ["--outage-every", 1.0 / s.gps_outage_rate]
    return args


class _Signals:
    """SIGINT / SIGTERM set a flag that ends the bridge's loop cleanly (logs closed, summary
    written); a second one interrupts at once."""

    def __init__(self):
        self.flag = None
        self._old = {}

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            self._old[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum, _frame):
        if self.flag is not None:
            raise KeyboardInterrupt
        self.flag = signal.Signals(signum).name

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


class Status:
    """The live status line: time, real-time rate, corrections, CAN silence (stderr)."""

    def __init__(self, duration: float, stream=None, every: float | None = None):
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.every = every or (STATUS_EVERY_TTY if self.tty else STATUS_EVERY_LOG)
        self.duration = duration
        self.next = self.every
        self.w0 = time.perf_counter()

    def due(self, t: float) -> bool:
        return t + 1e-9 >= self.next

    def show(self, t: float, corrections: int, silent: bool, silences: int, missed: int) -> None:
        self.next += self.every
        rate = t / max(time.perf_counter() - self.w0, 1e-9)
        line = (f"t {t:6.1f}/{self.duration:g} s  rate {rate:4.2f}x  corrections {corrections:4d}  "
                f"CAN {'SILENT' if silent else 'ok'}  silences {silences}  missed deadlines {missed}")
        if self.tty:
            self.stream.write("\r" + line + "  ")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def end(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def run_bridge(sc, *, can, mavlink, duration, record_dir, status: Status, signals: _Signals,
               robot_id: int = 0, setpoints: bool = False, x0=None, boot_timeout: float = 0.0,
               links: dict | None = None, mode: str = "periodic"):
    """``station.run_hil`` with a live status line and a clean stop on a signal (the loop ends,
    the logs are closed and the estimates and summary written as after a full run). The start pose
    (``x0``, or the brick's boot pose within ``boot_timeout`` s) and its warnings are printed first.
    ``links``: more transports (``--meshcat``: bridge/meshcat_link.py)."""
    from pydrake.systems.analysis import Simulator

    from evloc_drake.bridge.can import LINK_STATUS
    from evloc_drake.bridge.clock import TaskTimer
    from evloc_drake.bridge.station import _collect, _save, build_hil
    from evloc_drake.systems.ports import FILTER_STATS
    i_corr = FILTER_STATS.global_corrections
    i_silent, i_silences = LINK_STATUS.index("silent"), LINK_STATUS.index("silences")
    with build_hil(sc, can=can, mavlink=mavlink, record_dir=record_dir, robot_id=robot_id,
                   setpoints=setpoints, x0=x0, boot_timeout=boot_timeout, links=links,
                   mode=mode) as station:
        st0 = station.start
        print(f"start pose ({', '.join(f'{v:.3f}' for v in st0['x0'])}) from "
              f"{ {'x0': '--x0', 'device': 'the brick (NXT_BOOT_POSE)', 'diagram': 'the diagram'}[st0['source']] }",
              file=status.stream, flush=True)
        for w in st0["warnings"]:
            print(f"warning: {w}", file=status.stream, flush=True)
        sim = Simulator(station.diagram)
        sim.Initialize()
        ctx = sim.get_context()
        est, can_if = station.estimator, station.can
        missed = [0]

        def on_cycle(k, t):
            if signals.flag is not None:
                raise StopIteration
            now = time.perf_counter()
            if k == 1:
                status.w0 = now - sc.Ts
            missed[0] += int((now - status.w0) - k * sc.Ts > sc.Ts)     # as advance_wall_clock counts
            if status.due(t):
                stats = est.GetOutputPort("stats").Eval(station.diagram.GetSubsystemContext(est, ctx))
                st = can_if.GetOutputPort("status").Eval(station.diagram.GetSubsystemContext(can_if, ctx))
                status.show(t, int(stats[i_corr]), st[i_silent] > 0, int(st[i_silences]), missed[0])
        with TaskTimer(sc.Ts) as tm:
            rt = station.advance(sim, duration, on_cycle=on_cycle)     # periodic or on-arrival
        status.end()
        res = _collect(station, ctx, rt, tm.report())
    if record_dir:
        _save(Path(record_dir), res)
    return res


def main(ns) -> int:
    from evloc_drake.bridge.hil_cli import _scenario
    from evloc_drake.cli import diagram_path
    path = diagram_path(ns.file)
    from evloc_drake.cli import _is_coop
    if _is_coop(path):      # several robots: bridge/coop_demo.py
        from evloc_drake.bridge.coop_demo import main as coop_main
        return coop_main(ns, path)
    sc = _scenario(str(path), getattr(ns, "set", ()))
    if sc.global_sensor not in ("gps", "camera", "none"):
        raise ConfigError(f"{path.name}: global_sensor = {sc.global_sensor!r} has no emulator; "
                          "use gps, camera or none")
    if getattr(ns, "setpoints", False):
        raise ConfigError("evloc hil demo starts no external controller; use evloc hil run --setpoints "
                          "with python -m evloc_drake.hil.devices.controller")
    robot_id = int(getattr(ns, "robot_id", 0))
    duration = float(ns.duration)
    if not duration > 0:
        raise ConfigError(f"--duration {ns.duration}: must be > 0 s")
    out = Path(ns.out).resolve()     # absolute: the children run in out/logs
    rec = out / "rec"
    logs = out / "logs"
    for d in (rec, logs):
        d.mkdir(parents=True, exist_ok=True)
    x0 = [float(v) for v in ns.x0] if getattr(ns, "x0", None) else start_pose(sc)
    relay = sc.global_sensor == "gps" and sc.robot.kind == "ackermann"     # GPS -> IGEPv2 -> CAN
    p_can = free_port()
    p_gps, p_truth = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    can_url = f"remote:ws://127.0.0.1:{p_can}/"
    mav_url = f"udpin:127.0.0.1:{p_gps}" if sc.global_sensor == "gps" and not relay else None
    truth_npy = out / "truth.npy"
    children = Children(logs)
    via = f", GPS over the IGEPv2 relay (udp 127.0.0.1:{p_gps} -> CAN)" if relay else \
        (f", MAVLink {mav_url}" if mav_url else "")
    print(f"{path.name}: {sc.name}, {sc.robot.kind} robot, global sensor {sc.global_sensor}, {duration:g} s "
          f"over the bridge (CAN {can_url}{via})", file=sys.stderr, flush=True)
    with _Signals() as signals:
        try:
            children.start("can_remote", "-m", "can_remote", "-i", "virtual", "-c", f"demo{p_can}",
                           "-H", "127.0.0.1", "-p", p_can)
            nxt = ["-m", f"{DEVICES}.nxt", "--can", can_url, "--kind", sc.robot.kind, "--x0", *x0,
                   "--seed", int(sc.seed), "--rate", 1.0 / sc.Ts, "--robot-id", robot_id,
                   "--truth-log", truth_npy, "--summary", logs / "nxt.json", *nxt_sensor_args(sc)]
            if sc.global_sensor == "camera":
                nxt.append("--camera")
            ready = ["nxt"]
            if sc.global_sensor == "gps":
                nxt += ["--truth", f"udpout:127.0.0.1:{p_truth}"]
                children.start("gps", "-m", f"{DEVICES}.gps", "--mavlink", f"udpout:127.0.0.1:{p_gps}",
                               "--truth", f"udpin:127.0.0.1:{p_truth}", "--x0", *x0[:2],
                               "--summary", logs / "gps.json", *gps_args(sc))
                ready.append("gps")
            wait_for_port(p_can, children)
            if relay:
                children.start("igep", "-m", f"{DEVICES}.igep", "--mavlink", f"udpin:127.0.0.1:{p_gps}",
                               "--can", can_url, "--robot-id", robot_id,
                               "--n-sat-min", int(sc.trigger.n_sat_min), "--summary", logs / "igep.json")
                ready.append("igep")
            children.start("nxt", *nxt)
            from evloc_drake.bridge.manifest import write_manifest
            write_manifest(rec, diagram=path, overrides=getattr(ns, "set", ()), scenario=sc,
                           flags={"robot_id": robot_id, "setpoints": False, "can": can_url, "mavlink": mav_url,
                                  "duration": duration, "demo": True, "relay": relay,
                                  "mode": getattr(ns, "mode", "periodic")})
            wait_ready(children, ready, float(ns.startup))   # the emulators import numpy / cantools / pymavlink
            from evloc_drake.bridge.meshcat_link import meshcat_links
            res = run_bridge(sc, can=can_url, mavlink=mav_url, duration=duration, record_dir=rec,
                             status=Status(duration), signals=signals, robot_id=robot_id,
                             boot_timeout=BOOT_TIMEOUT, links=meshcat_links(ns),
                             mode=getattr(ns, "mode", "periodic"))
        finally:
            children.close()
        stopped_by = signals.flag
    return report(sc, path, res, out, rec, logs, truth_npy, duration, stopped_by,
                  list(getattr(ns, "set", ())), {n: p.pid for n, p in children.procs.items()})


def bridge_errors(res, truth_npy: Path, with_cov: bool = False, shift: float = 0.0):
    """Position error of the bridge's estimate against the NXT emulator's true pose (wall-clock
    aligned; the truth taken ``shift`` s earlier); with ``with_cov`` also the (N, 2) error vectors and
    (N, 2, 2) position covariances."""
    tr = np.load(truth_npy)
    tw = res.realtime.wall_start + res.t - shift
    truth = np.stack([np.interp(tw, tr[:, 0], tr[:, i]) for i in (1, 2)], axis=1)
    ok = (tw >= tr[0, 0]) & (tw <= tr[-1, 0])
    e = res.estimate[ok, :2] - truth[ok]
    if not with_cov:
        return np.hypot(*e.T)
    return np.hypot(*e.T), e, res.pose_cov[ok].reshape(-1, 3, 3)[:, :2, :2]


def truth_alignment(res, truth_npy: Path, Ts: float):
    """``(shift, rmse)``: the shift of the truth log, in Ts/4 steps over [-Ts, 6 Ts], at which the estimate's
    RMSE is least (a diagnostic of the pipeline's delay: the estimate at a tick describes the pose some
    frames earlier; the table itself aligns by wall clock, shift 0)."""
    shifts = np.arange(-4, 25) * (Ts / 4.0)
    rmse = [float(np.sqrt(np.mean(bridge_errors(res, truth_npy, shift=s) ** 2))) for s in shifts]
    i = int(np.nanargmin(rmse))
    return float(shifts[i]), rmse[i]


def consistency(e: np.ndarray, P: np.ndarray) -> dict:
    """``within_3sigma``: the share of samples whose position error lies inside the 3-sigma ellipse of
    the reported covariance (Mahalanobis distance <= 3; 98.9 % for a consistent 2-D estimate), and
    ``mean_sigma_m``, the mean of sqrt((P_xx + P_yy) / 2)."""
    if len(e) == 0:
        return {"within_3sigma": float("nan"), "mean_sigma_m": float("nan")}
    d2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(P + 1e-12 * np.eye(2)), e)
    return {"within_3sigma": float(np.mean(d2 <= 9.0)),
            "mean_sigma_m": float(np.mean(np.sqrt(0.5 * (P[:, 0, 0] + P[:, 1, 1]))))}


def report(sc, path, res, out, rec, logs, truth_npy, duration, stopped_by, overrides=(),
           pids=None) -> int:
    from evloc_drake.bridge.can import LINK_STATUS
    from evloc_drake.scenarios.builder import run_scenario
    from evloc_drake.systems.ports import FILTER_STATS
    if truth_npy.exists():
        err, e_vec, P_xy = bridge_errors(res, truth_npy, with_cov=True)
        cons = consistency(e_vec, P_xy)
        shift, rmse_shifted = truth_alignment(res, truth_npy, sc.Ts) if len(err) else (math.nan, math.nan)
    else:
        err, cons = np.array([np.nan]), consistency(np.zeros((0, 2)), np.zeros((0, 2, 2)))
        shift = rmse_shifted = math.nan
    ran = float(res.t[-1]) if len(res.t) else 0.0
    print(f"simulating the same diagram and seed for {ran:g} s ...", file=sys.stderr, flush=True)
    sim_sc = dataclasses.replace(sc, duration=max(ran, sc.Ts), robot=dataclasses.replace(sc.robot))
    if res.start.get("x0") is not None:       # the paired simulation starts where the bridge did
        sim_sc.robot.x0 = [float(v) for v in res.start["x0"]]
    sim = run_scenario(sim_sc, label="simulation")
    e_sim = sim.estimate[:, :2] - sim.truth[:, :2]
    err_sim = np.hypot(*e_sim.T)
    cons_sim = consistency(e_sim, sim.pose_cov[:, :2, :2])
    i_corr = FILTER_STATS.global_corrections
    corr = int(res.logs["stats"][-1][i_corr]) if len(res.t) else 0
    can_st = res.logs["can_status"][-1] if len(res.t) else np.zeros(len(LINK_STATUS))
    silences = int(can_st[LINK_STATUS.index("silences")])
    missed = len(res.realtime.missed_deadlines)
    cycles = int(round(ran / sc.Ts))
    rows = [{"label": "HIL bridge", "mean_error": float(np.mean(err)), "rmse": float(np.sqrt(np.mean(err ** 2))),
             "max_error": float(np.max(err)), "corrections": corr, **cons},
            {"label": "simulation", "mean_error": float(err_sim.mean()),
             "rmse": float(np.sqrt(np.mean(err_sim ** 2))), "max_error": float(err_sim.max()),
             "corrections": int(sim.stats[-1, i_corr]), **cons_sim}]
    print(f"{sc.name}: {ran:g} s over the bridge vs pure simulation (seed {sc.seed})"
          + (f", stopped by {stopped_by}" if stopped_by else ""))
    print(f"{'':12s}{'mean [m]':>10s}{'RMSE [m]':>10s}{'max [m]':>10s}{'corrections':>13s}"
          f"{'sigma [m]':>11s}{'in 3sigma':>11s}")
    for r in rows:
        print(f"{r['label']:12s}{r['mean_error']:10.4f}{r['rmse']:10.4f}{r['max_error']:10.4f}"
              f"{r['corrections']:13d}{r['mean_sigma_m']:11.4f}{100 * r['within_3sigma']:10.1f}%")
    print(f"real-time rate {res.realtime.achieved_rate:.3f}, missed deadlines {missed} of {cycles} cycles, "
          f"CAN silences {silences}")
    if math.isfinite(shift):
        print(f"estimate against the truth log: least RMSE {rmse_shifted:.4f} m with the truth {1e3 * shift:+.0f} ms "
              f"earlier (the pipeline's delay; the table aligns by wall clock)")
    dev = {}
    for name in ("nxt", "gps", "igep"):
        f = logs / f"{name}.json"
        if f.exists():
            with contextlib.suppress(ValueError):
                dev[name] = json.loads(f.read_text())
    summary = {"diagram": str(path), "scenario": sc.name, "seed": int(sc.seed), "duration_s": ran,
               "stopped_by": stopped_by,
               "mean_error_m": rows[0]["mean_error"], "rmse_m": rows[0]["rmse"], "max_error_m": rows[0]["max_error"],
               "sim_mean_error_m": rows[1]["mean_error"], "sim_rmse_m": rows[1]["rmse"],
               "truth_alignment_s": shift, "rmse_at_alignment_m": rmse_shifted,
               "global_corrections": corr, "sim_global_corrections": rows[1]["corrections"],
               "mean_sigma_m": rows[0]["mean_sigma_m"], "within_3sigma": rows[0]["within_3sigma"],
               "sim_mean_sigma_m": rows[1]["mean_sigma_m"], "sim_within_3sigma": rows[1]["within_3sigma"],
               "robot": sc.robot.kind, "start_pose": res.summary()["start_pose"],
               "missed_deadlines": missed, "cycles": cycles, "silences": silences,
               "achieved_rate": res.realtime.achieved_rate, "record_dir": str(rec), "logs_dir": str(logs),
               "overrides": list(overrides), "devices": dev, "pids": dict(pids or {}), "bridge": res.summary()}
    (out / "hil_summary.json").write_text(json_text(summary))
    files = ", ".join(p.name for p in sorted(rec.iterdir()) if p.is_file())
    print(f"recordings ({files}) in {rec}/; emulator logs in {logs}/; "
          f"summary {out / 'hil_summary.json'}")
    print(f"replay: evloc hil replay --record {rec}   (manifest.json holds the diagram, overrides and flags)")
    return 0
