"""``evloc hil demo COOP.yaml``: several robots over the bridge, compared with the simulation of the same seed.

For a ``kind: coop`` diagram with N robots it starts, all on 127.0.0.1 with free ports:

* N ``python -m can_remote`` servers, one CAN bus per robot (robot i uses the DBC's ids base + i);
* N NXT emulators (``evloc_drake.hil.devices.nxt --kind group --robot-id i --x0`` the robot's start: the
  simulation's ``GroupPlant`` robot model, in lock-step with the bridges' cycles, see
  :data:`~evloc_drake.bridge.coop_world.BRICK_LEAD`), each sending its true pose (``--truth``) to
* the arena (:mod:`evloc_drake.bridge.coop_world`): detections (7.1) and the behaviour's PWM per robot;
* N bridge processes (:mod:`evloc_drake.bridge.coop_bridge`), one per robot, each with the robot's
  ECLA/TCLA agent, exchanging the 79-byte messages with the others over UDP through a peer table
  (one port per robot, no multicast). The emulated encoders are exact; the bridges add the diagram's
  odometry noise from the simulation's stream (``odometry_noise="diagram"``), so the comparison is paired.

Every process says "ready"; the demo then writes the shared start time, and all clocks run from it.
On a terminal a live line shows the group's time, real-time rate, messages, mean error, corrections, CAN
link (the silent robots by name), silences and missed deadlines (nothing when stdout is not a terminal);
at the end a table gives
each robot's messages (sent + received, the thesis's count), time-averaged P_x, mean error and NEES
beside two simulations of the same diagram, overrides, seed and duration:

* the *paired* simulation (:mod:`evloc_drake.bridge.coop_paired`): the simulation's estimators and
  network on the inputs the bridges really had (true states, odometry, detections per cycle). The message
  count is compared with it: :data:`MESSAGE_TOLERANCE` (10 %) is the goal (``messages_within_10pct``);
* the pure simulation (``scenarios.coop.run_coop``, ``GroupPlant``'s trajectories), reported beside it
  (``pure_sim_messages``, ``messages_within_10pct_of_pure_sim``), with the distance of the emulated paths
  from its paths (``path_vs_pure_sim``) and the lock-step's misses (``late_commands``: brick steps without
  their cycle's command; ``stale_truth``: arena ticks without the brick's sample). An event-based exchange
  count is as sensitive to the trajectories as to the bridge (the pure simulation's own count moves by
  +-6.5 % when the start poses move by 1 cm), so the paths are what makes the pure comparison fair.

``DIR/hil_summary.json`` holds it all. Ctrl-C or SIGTERM stops every process (the bridges first, which
write their results); the table is then made from what ran.
"""
from __future__ import annotations

import copy
import json
import socket
import sys
import time
from pathlib import Path

import numpy as np

from evloc_drake.analysis.metrics import json_text
from evloc_drake.bridge.coop_world import BRICK_LEAD, LOCKSTEP_WAIT
from evloc_drake.bridge.demo import Children, Status, _Signals, free_port, wait_for_port, wait_ready
from evloc_drake.validation import ConfigError

DEVICES = "evloc_drake.hil.devices"
MESSAGE_TOLERANCE = 0.10          # |HIL - simulation| / simulation, total messages (issue 12)
GO_DELAY = 0.5                    # s between "all ready" and the shared start


def _ports(n: int, kind) -> list[int]:
    """``n`` distinct free ports (a port freed by one call may come back from the next)."""
    out: list[int] = []
    while len(out) < n:
        p = free_port(kind)
        if p not in out:
            out.append(p)
    return out


def load_coop(path, overrides=()):
    from evloc_drake.scenarios.coop import apply_coop_overrides, load_coop_experiment, validate_coop
    sc = load_coop_experiment(path).scenario
    return apply_coop_overrides(sc, list(overrides)) if overrides else validate_coop(sc)


def _mean_nees(e, P) -> float:
    """Mean 2-D position NEES over the samples with a positive-definite P_xy (nan if none)."""
    det = P[:, 0, 0] * P[:, 1, 1] - P[:, 0, 1] ** 2
    ok = det > 1e-12
    if not ok.any():
        return float("nan")
    q = P[ok, 1, 1] * e[ok, 0] ** 2 - 2 * P[ok, 0, 1] * e[ok, 0] * e[ok, 1] + P[ok, 0, 0] * e[ok, 1] ** 2
    return float(np.mean(q / det[ok]))


def robot_row(label, e, P, messages, sent, received, corrections) -> dict:
    err = np.hypot(e[:, 0], e[:, 1])
    return dict(robot=label, messages=int(messages), sent=int(sent), received=int(received),
                mean_error_m=float(err.mean()) if len(err) else float("nan"),
                Px_mean=float(P[:, 0, 0].mean()) if len(P) else float("nan"),
                mean_sigma_m=float(np.mean(np.sqrt(np.maximum(P[:, 0, 0] + P[:, 1, 1], 0.0)))) if len(P) else float("nan"),
                nees=_mean_nees(e, P), corrections=int(corrections))


def hil_rows(out: Path, N: int):
    rows, raw = [], []
    for i in range(N):
        d = out / f"robot_{i}"
        js = json.loads((d / "coop_bridge.json").read_text())
        z = np.load(d / "coop_bridge.npz")
        e = z["est"][:, :2] - z["truth"][:, :2]
        lk = js["link"]
        rows.append(robot_row(i + 1, e, z["P"], lk["sent"] + lk["received"], lk["sent"], lk["received"],
                              js["stats"]["updates"]))
        raw.append(js)
    return rows, raw


def sim_rows(res):
    rows = []
    for i in range(res.N):
        e = res.est[:, i, :2] - res.truth[:, i, :2]
        rows.append(robot_row(i + 1, e, res.P[:, i], res.messages[i], res.sent[i], res.received[i],
                              res.stats["updates"][i]))
    return rows


def totals(rows, advanced) -> dict:
    lim = [r for r, a in zip(rows, advanced) if not a] or rows
    return dict(messages=int(sum(r["messages"] for r in rows)), sent=int(sum(r["sent"] for r in rows)),
                received=int(sum(r["received"] for r in rows)),
                corrections=int(sum(r["corrections"] for r in rows)),
                mean_error_m=float(np.mean([r["mean_error_m"] for r in lim])),
                Px_mean=float(np.mean([r["Px_mean"] for r in lim])),
                mean_sigma_m=float(np.mean([r["mean_sigma_m"] for r in lim])),
                nees=float(np.nanmean([r["nees"] for r in lim])))


def path_deviation(state, Ts: float, res) -> dict:
    """How far the emulated robots went from the pure simulation's: the distance between each robot's true
    position over the bridge (the arena frame of cycle k, at k Ts; ``state`` (K, N, 5)) and ``GroupPlant``'s
    at the simulation's logged instants, over every robot: mean, 95th percentile and max [m]."""
    k = np.rint(np.asarray(res.t) / Ts).astype(int)
    ok = k < len(state)
    d = np.hypot(*(state[k[ok], :, :2] - res.truth[ok, :, :2]).transpose(2, 0, 1))
    if not d.size:
        return dict(mean_m=float("nan"), p95_m=float("nan"), max_m=float("nan"))
    return dict(mean_m=float(d.mean()), p95_m=float(np.percentile(d, 95)), max_m=float(d.max()))


def _lockstep_counts(logs: Path, N: int) -> dict:
    """The lock-step's misses from the emulators' and the arena's summaries (None where one is missing):
    steps a brick made without its cycle's command, arena ticks without the brick's sample."""
    late = []
    for i in range(N):
        try:
            late.append(int(json.loads((logs / f"nxt_{i}.json").read_text())["late_commands"]))
        except (OSError, ValueError, KeyError):
            late.append(None)
    try:
        stale = int(json.loads((logs / "arena.json").read_text())["stale_truth"])
    except (OSError, ValueError, KeyError):
        stale = None
    known = [v for v in late if v is not None]
    return dict(late_commands=sum(known) if known else None, late_commands_per_robot=late, stale_truth=stale)


def _status(out: Path, N: int):
    """The group's status from the bridges' status files (None if none yet): the slowest robot's time,
    messages, mean error, corrections, missed deadlines and CAN silences summed, the robots (0-based)
    whose brick is silent now."""
    sts = {}
    for i in range(N):
        try:
            sts[i] = json.loads((out / f"robot_{i}" / "status.json").read_text())
        except (OSError, ValueError):
            pass
    if not sts:
        return None
    v = list(sts.values())
    return dict(t=min(s["t"] for s in v), messages=sum(s["messages"] for s in v),
                error=float(np.mean([s["error"] for s in v])), updates=sum(s["updates"] for s in v),
                missed=sum(s["missed"] for s in v), silences=sum(s.get("silences", 0) for s in v),
                silent=[i for i, s in sts.items() if s.get("silent")])


def status_line(st: dict, duration: float, rate: float) -> str:
    """The coop demo's live line (as the single-robot demo's): time, real-time rate, messages, mean error,
    corrections, CAN link (the silent robots by name), silences and missed deadlines of the group."""
    can = "CAN SILENT " + ",".join(f"R{i + 1}" for i in st["silent"]) if st["silent"] else "CAN ok"
    return (f"t {st['t']:6.1f}/{duration:g} s  rate {rate:4.2f}x  messages {st['messages']:5d}  "
            f"mean error {st['error']:.3f} m  corrections {st['updates']:4d}  {can}  silences {st['silences']}  "
            f"missed deadlines {st['missed']}")


def run_coop_demo(path, overrides=(), *, duration: float, out, startup: float = 60.0, udp_loss: float = 0.0,
                  odometry_noise: str = "diagram", stream=None) -> dict:
    """Start everything, run ``duration`` s, stop everything, compare with the simulation; the summary.
    ``odometry_noise``: the bridges add the diagram's odometry noise to the exact emulated encoders
    (``diagram``, paired with the simulation) or not (``none``); ``udp_loss``: fault injection."""
    from evloc_drake.scenarios.coop import make_spec, run_coop
    stream = stream or sys.stderr
    path = Path(path)
    sc = load_coop(path, overrides)
    spec = make_spec(sc)
    N, Ts = spec.N, float(spec.Ts)
    if not duration > 0:
        raise ConfigError(f"--duration {duration}: must be > 0 s")
    from evloc_drake.bridge.can import check_robot_id
    try:
        check_robot_id(N - 1)
    except ValueError as e:
        raise ConfigError(f"{path.name}: {N} robots over the bridge: {e}") from None
    out = Path(out).resolve()
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    go = logs / "start_time"   # the shared start instant the processes wait for
    go.unlink(missing_ok=True)
    for i in range(N):
        (out / f"robot_{i}").mkdir(exist_ok=True)
        for f in ("status.json", "coop_bridge.json", "coop_bridge.npz"):
            (out / f"robot_{i}" / f).unlink(missing_ok=True)
    p_can = _ports(N, socket.SOCK_STREAM)
    udp = _ports(3 * N, socket.SOCK_DGRAM)
    p_truth, p_coop, p_arena = udp[:N], udp[N:2 * N], udp[2 * N:]
    peers = ",".join(f"{i}={p}" for i, p in enumerate(p_coop))
    sets = [x for o in overrides for x in ("--set", o)]
    print(f"{path.name}: {sc.name}, {N} robots, {sc.coop.method.upper()} over the bridge for {duration:g} s: "
          f"{N} CAN servers (127.0.0.1:{p_can[0]}..), {N} NXT emulators, the arena, {N} bridges "
          f"(UDP peer table {peers})", file=stream, flush=True)
    from evloc_drake.bridge.coop_replay import KIND
    from evloc_drake.bridge.manifest import write_manifest
    write_manifest(out, diagram=path, overrides=overrides, scenario=sc,
                   flags=dict(kind=KIND, robots=N, duration=duration, udp_loss=udp_loss,
                              odometry_noise=odometry_noise))
    children = Children(logs)
    stopped_by = None
    t_go = None
    with _Signals() as signals:
        try:
            for i in range(N):
                children.start(f"can_remote_{i}", "-m", "can_remote", "-i", "virtual", "-c", f"coop{p_can[i]}",
                               "-H", "127.0.0.1", "-p", p_can[i])
            for i in range(N):
                wait_for_port(p_can[i], children, startup)
            urls = [f"remote:ws://127.0.0.1:{p}/" for p in p_can]
            for i in range(N):
                children.start(f"nxt_{i}", "-m", f"{DEVICES}.nxt", "--can", urls[i], "--robot-id", i,
                               "--kind", "group", "--walls", spec.arena, spec.braitenberg.get("body_radius", 0.15),
                               "--go", go, "--go-lead", BRICK_LEAD, "--go-wait", LOCKSTEP_WAIT,
                               "--x0", *spec.x0[i], "--seed", int(sc.seed) * 100 + i + 1, "--rate", 1.0 / Ts,
                               "--truth-udp", p_truth[i], "--summary", logs / f"nxt_{i}.json")
            children.start("arena", "-m", "evloc_drake.bridge.coop_world", path.resolve(), *sets,
                           "--truth-ports", ",".join(map(str, p_truth)),
                           "--arena-ports", ",".join(map(str, p_arena)), "--go", go,
                           "--duration", duration, "--out", logs)
            for i in range(N):
                children.start(f"bridge_{i}", "-m", "evloc_drake.bridge.coop_bridge", path.resolve(), *sets,
                               "--robot", i, "--can", urls[i], "--port", p_coop[i], "--peers", peers,
                               "--arena-port", p_arena[i], "--go", go, "--duration", duration,
                               "--out", out / f"robot_{i}", "--udp-loss", udp_loss,
                               "--odometry-noise", odometry_noise)
            wait_ready(children, [n for n in children.procs if not n.startswith("can_remote")], startup)
            t_go = time.time() + GO_DELAY
            go.write_text(repr(t_go))
            status = Status(duration, stream)
            live = sys.stdout.isatty()       # the live line only on a terminal (a log gets the table)
            bridges = [f"bridge_{i}" for i in range(N)]
            deadline = t_go + duration + 30.0 + 2.0 * N
            while time.time() < deadline and signals.flag is None:
                if all(children.procs[b].poll() is not None for b in bridges):
                    break
                st = _status(out, N) if live else None
                if st is not None and status.due(st["t"]):
                    status.next += status.every
                    line = status_line(st, duration, st["t"] / max(time.time() - t_go, 1e-9))
                    stream.write(("\r" + line + "  ") if status.tty else line + "\n")
                    stream.flush()
                time.sleep(0.1)
            if live:
                status.end()
            stopped_by = signals.flag
        finally:
            pids = {name: q.pid for name, q in children.procs.items()}
            for i in range(N):           # the bridges first: they write their results on SIGTERM
                children.stop(f"bridge_{i}", 10.0)
            children.close()
    missing = [i for i in range(N) if not (out / f"robot_{i}" / "coop_bridge.json").exists()]
    if missing:
        raise ConfigError(f"the bridge{'s' if len(missing) > 1 else ''} of robot "
                          f"{', '.join(str(i + 1) for i in missing)} wrote no result (logs in {logs})")
    rows, raw = hil_rows(out, N)
    cycles = min(js["cycles"] for js in raw)
    ran = cycles * Ts
    if ran <= 0:
        raise ConfigError(f"the bridges ran no cycle (logs in {logs})")
    sim_sc = copy.deepcopy(sc)
    sim_sc.duration = ran
    from evloc_drake.bridge.coop_paired import bridge_inputs, paired_simulation
    inputs = bridge_inputs(out, N)
    paired = paired_simulation(sim_sc, *inputs)
    pure = run_coop(sim_sc, label="simulation")
    paths = path_deviation(inputs[0], Ts, pure)
    lock = _lockstep_counts(logs, N)
    srows, prows = sim_rows(paired), sim_rows(pure)
    adv = list(spec.advanced)
    tot, stot, ptot = totals(rows, adv), totals(srows, adv), totals(prows, adv)
    ratio = tot["messages"] / stot["messages"] if stot["messages"] else float("nan")
    within = abs(tot["messages"] - stot["messages"]) <= MESSAGE_TOLERANCE * stot["messages"]
    pure_ratio = tot["messages"] / ptot["messages"] if ptot["messages"] else float("nan")
    pure_within = abs(tot["messages"] - ptot["messages"]) <= MESSAGE_TOLERANCE * ptot["messages"]
    missed = sum(js["missed_deadlines"] for js in raw)
    udp_in = sum(js["link"]["received"] for js in raw)
    summary = dict(diagram=str(path), scenario=sc.name, seed=int(sc.seed), method=sc.coop.method, robots=N,
                   duration_s=ran, stopped_by=stopped_by, overrides=list(overrides),
                   messages=tot["messages"], sim_messages=stot["messages"], message_ratio=ratio,
                   messages_within_10pct=bool(within), sim_kind="paired (the bridges' realised inputs)",
                   pure_sim_messages=ptot["messages"], pure_message_ratio=pure_ratio,
                   messages_within_10pct_of_pure_sim=bool(pure_within),
                   pure_sim_mean_error_m=ptot["mean_error_m"], pure_sim_Px_mean=ptot["Px_mean"],
                   pure_sim_nees=ptot["nees"], pure_sim_total=ptot, pure_sim_per_robot=prows,
                   udp_messages_received=udp_in,
                   mean_error_m=tot["mean_error_m"], sim_mean_error_m=stot["mean_error_m"],
                   Px_mean=tot["Px_mean"], sim_Px_mean=stot["Px_mean"], Px_ratio=tot["Px_mean"] / stot["Px_mean"],
                   mean_sigma_m=tot["mean_sigma_m"], sim_mean_sigma_m=stot["mean_sigma_m"],
                   nees=tot["nees"], sim_nees=stot["nees"],
                   global_corrections=tot["corrections"], sim_corrections=stot["corrections"],
                   missed_deadlines=missed, cycles=cycles * N, udp_loss_injected=udp_loss,
                   path_vs_pure_sim=paths, **lock,
                   odometry_noise=odometry_noise,
                   total=tot, sim_total=stot, per_robot=rows, sim_per_robot=srows, bridges=raw,
                   logs_dir=str(logs), results_dir=str(out), pids=pids)
    (out / "hil_summary.json").write_text(json_text(summary))
    _print_table(summary, sc, adv)
    print(f"per-robot results and recordings in {out}/robot_*/ (coop_bridge.npz: inputs, messages, estimates; "
          f"coop_bridge.json); arena and emulator logs in {logs}/; summary {out / 'hil_summary.json'}")
    print(f"replay: evloc hil replay --record {out}   (manifest.json holds the diagram, overrides and flags)")
    return summary


def _print_table(s, sc, adv) -> None:
    print(f"{sc.name}: {s['robots']} robots, {s['duration_s']:g} s over the bridge (UDP between the robots) vs "
          f"the paired simulation (seed {s['seed']}, the bridges' realised inputs)"
          + (f", stopped by {s['stopped_by']}" if s["stopped_by"] else ""))
    head = f"{'R_i':>5} {'msgs':>7}{'sim':>7} {'P_x':>9}{'sim':>9} {'error':>8}{'sim':>8} {'NEES':>7}{'sim':>7} " \
           f"{'corr':>6}{'sim':>6}"
    print(head)
    print("-" * len(head))

    def f(v, w, p):
        return f"{v:{w}.{p}f}" if np.isfinite(v) else f"{'-':>{w}}"
    for h, m, a in zip(s["per_robot"], s["sim_per_robot"], adv):
        print(f"{h['robot']:>4}{'*' if a else ' '} {h['messages']:7d}{m['messages']:7d} {f(h['Px_mean'], 9, 4)}"
              f"{f(m['Px_mean'], 9, 4)} {f(h['mean_error_m'], 8, 3)}{f(m['mean_error_m'], 8, 3)} "
              f"{f(h['nees'], 7, 2)}{f(m['nees'], 7, 2)} {h['corrections']:6d}{m['corrections']:6d}")
    t, m = s["total"], s["sim_total"]
    print("-" * len(head))
    print(f"{'G_R':>5} {t['messages']:7d}{m['messages']:7d} {f(t['Px_mean'], 9, 4)}{f(m['Px_mean'], 9, 4)} "
          f"{f(t['mean_error_m'], 8, 3)}{f(m['mean_error_m'], 8, 3)} {f(t['nees'], 7, 2)}{f(m['nees'], 7, 2)} "
          f"{t['corrections']:6d}{m['corrections']:6d}")
    print("(* = advanced robot; messages = sent + received; P_x [m^2], error [m] and NEES averaged over time, "
          "G_R row over the limited robots, messages summed over all)")
    p = s["pure_sim_total"]
    print(f"{'pure':>5} {p['messages']:14d} {f(p['Px_mean'], 18, 4)} {f(p['mean_error_m'], 16, 3)} "
          f"{f(p['nees'], 14, 2)} {p['corrections']:12d}   (pure simulation: GroupPlant's trajectories)")

    def pct(v):
        return f"{100 * v:.1f} %" if np.isfinite(v) else "none in simulation"
    print(f"messages: {s['messages']} over the bridge vs {s['sim_messages']} in the paired simulation "
          f"({pct(s['message_ratio'])}, {'within' if s['messages_within_10pct'] else 'NOT within'} "
          f"{100 * MESSAGE_TOLERANCE:.0f} %), {s['pure_sim_messages']} in the pure simulation "
          f"({pct(s['pure_message_ratio'])}); "
          f"group P_x x{s['Px_ratio']:.2f} of the simulation's; "
          f"{s['udp_messages_received']} crossed UDP; missed deadlines {s['missed_deadlines']} of {s['cycles']} "
          f"robot-cycles")
    pv = s["path_vs_pure_sim"]
    late = s["late_commands"]
    print(f"paths: the emulated robots {1e3 * pv['mean_m']:.2f} mm from the pure simulation's on average "
          f"(95 % within {1e3 * pv['p95_m']:.2f} mm, max {1e3 * pv['max_m']:.2f} mm); lock-step misses: "
          f"{'?' if late is None else late} brick steps without their cycle's command, "
          f"{'?' if s['stale_truth'] is None else s['stale_truth']} arena ticks without the brick's sample")


def main(ns, path) -> int:
    if getattr(ns, "setpoints", False) or getattr(ns, "x0", None):
        raise ConfigError("a coop diagram over the bridge starts each robot at its diagram pose and drives it "
                          "by the diagram's behaviour; --x0 and --setpoints are for one robot")
    if int(getattr(ns, "robot_id", 0) or 0) != 0:
        raise ConfigError("a coop diagram over the bridge gives robot i the CAN ids base + i (i = 0..N-1); "
                          "--robot-id is for one robot")
    if getattr(ns, "meshcat", False):
        print("warning: --meshcat draws one robot over the bridge; the coop demo runs without it "
              "(evloc run --meshcat draws the simulated group)", file=sys.stderr)
    run_coop_demo(path, getattr(ns, "set", ()), duration=float(ns.duration), out=ns.out,
                  startup=max(float(getattr(ns, "startup", 30.0)), 60.0))
    return 0
