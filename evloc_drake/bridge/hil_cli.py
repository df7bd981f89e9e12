"""``evloc hil run|replay``: the estimator diagram of a diagram file against the bridge.

    evloc hil run FILE --can remote:ws://127.0.0.1:54701/ --mavlink udpin:127.0.0.1:14550 \\
        [--duration 60] [--record DIR]
    evloc hil replay [FILE] --record DIR        (or --can-log FILE.asc [--mavlink-log FILE.tlog])
    evloc hil demo [FILE] [--duration S] [--out DIR] [--set k=v ...]     (bridge.demo)

The scenario is the file's base scenario (variants are not run over hardware). ``run`` prints
the summary (real-time rate, missed deadlines, per-cycle timing, link counters with every
rejection by reason) as JSON and writes it to ``--out/hil_run_summary.json``; ``replay`` also
reports the largest difference from the recorded estimates and the log lines it dropped; with a
``manifest.json`` in DIR (:mod:`evloc_drake.bridge.manifest`) FILE may be left out, and a FILE,
``--set`` or flag that does not match the recording is refused. A bad ``--robot-id``, a missing
``--can`` or a bad endpoint is a user error (one line, exit code 2).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from evloc_drake.bridge.station import load_recorded, replay_hil
from evloc_drake.validation import ConfigError


def _scenario(path, overrides=()):
    """The diagram file's base scenario (or the default one) with the ``--set`` overrides applied."""
    from evloc_drake.scenarios.config import Scenario, apply_overrides, load_experiment
    if path:
        from evloc_drake.cli import diagram_path
        sc = load_experiment(diagram_path(path)).scenario
    else:
        sc = Scenario()
    sc = apply_overrides(sc, list(overrides)) if overrides else sc
    if sc.robot.steer_offset != 0.0:      # a simulated robot's error: the bridge's robot has its own
        raise ConfigError(f"robot.steer_offset = {sc.robot.steer_offset!r}: the bridge and its emulated NXT do not "
                          "model a steering zero error (a simulation field); leave it 0 over the bridge")
    return sc


def _robot_id(ns) -> int:
    from evloc_drake.bridge.can import check_robot_id
    try:
        return check_robot_id(getattr(ns, "robot_id", 0))
    except ValueError as e:
        raise ConfigError(f"--robot-id: {e}") from None


def run_checked(sc, *, can, mavlink, **kw):
    """The station in wall-clock mode (:func:`evloc_drake.bridge.demo.run_bridge`: ``run_hil`` with a
    status line and a clean stop on Ctrl-C / SIGTERM), its endpoints checked first and a link error
    made one line (:mod:`evloc_drake.bridge.endpoints`)."""
    from evloc_drake.bridge.demo import Status, _Signals, run_bridge
    from evloc_drake.bridge.endpoints import check_endpoints, explain
    check_endpoints(can, mavlink)
    try:
        with _Signals() as signals:
            res = run_bridge(sc, can=can, mavlink=mavlink, status=Status(kw["duration"]),
                             signals=signals, **kw)
        res.stopped_by = signals.flag
        return res
    except Exception as e:
        err = explain(e, can, mavlink)
        if err is None:
            raise
        raise err from None


def main(ns) -> int:
    robot_id = _robot_id(ns)
    if ns.action == "demo":
        from evloc_drake.bridge.demo import main as demo_main
        return demo_main(ns)
    sc = _scenario(ns.file, getattr(ns, "set", ()))
    flags = {"robot_id": robot_id, "setpoints": bool(getattr(ns, "setpoints", False))}
    out = Path(getattr(ns, "out", "out") or "out")
    out.mkdir(parents=True, exist_ok=True)
    if ns.action == "run":
        if not ns.can:
            raise ConfigError("evloc hil run needs --can INTERFACE:CHANNEL")
        if ns.record:
            from evloc_drake.bridge.manifest import write_manifest
            from evloc_drake.cli import diagram_path
            write_manifest(ns.record, diagram=diagram_path(ns.file) if ns.file else None,
                           overrides=getattr(ns, "set", ()), scenario=sc,
                           flags=dict(flags, can=ns.can, mavlink=ns.mavlink, duration=ns.duration,
                                      mode=getattr(ns, "mode", "periodic")))
        from evloc_drake.bridge.meshcat_link import meshcat_links
        res = run_checked(sc, can=ns.can, mavlink=ns.mavlink, duration=ns.duration,
                          record_dir=ns.record, x0=ns.x0, boot_timeout=ns.boot_timeout,
                          links=meshcat_links(ns), mode=getattr(ns, "mode", "periodic"), **flags)
        summary = res.summary()
        summary["stopped_by"] = getattr(res, "stopped_by", None)
    else:
        logs = {}
        if getattr(ns, "can_log", None):
            logs["can"] = Path(ns.can_log)
        if getattr(ns, "mavlink_log", None):
            logs["mavlink"] = Path(ns.mavlink_log)
        for name, p in logs.items():
            if not p.is_file():
                raise ConfigError(f"--{name}-log {p}: no such file")
        rec = ns.record or (str(Path(ns.can_log).parent) if getattr(ns, "can_log", None) else None)
        if rec is None:
            raise ConfigError("evloc hil replay needs --record DIR (or --can-log FILE)")
        if not Path(rec).is_dir():
            raise ConfigError(f"--record {rec}: no such folder (give the folder a run recorded into, e.g. hil_demo/rec)")
        from evloc_drake.bridge.coop_replay import is_coop_recording
        from evloc_drake.bridge.manifest import load_manifest
        if not logs and is_coop_recording(load_manifest(rec)):
            return _replay_coop(ns, rec, out)
        if not logs and not any((Path(rec) / f).is_file() for f in ("can.asc", "mavlink.tlog")):
            raise ConfigError(f"--record {rec}: holds no recording (no can.asc or mavlink.tlog)")
        from evloc_drake.bridge.manifest import load_manifest, replay_scenario
        manifest = load_manifest(rec)
        if manifest is not None:
            sc, flags = replay_scenario(rec, manifest, sc, ns.file, getattr(ns, "set", ()), flags)
            robot_id = flags["robot_id"]
            ns.setpoints = flags["setpoints"]
        from evloc_drake.bridge.meshcat_link import meshcat_links
        rate = float(getattr(ns, "realtime", 0.0) or 0.0)
        res = replay_hil(sc, rec, robot_id=robot_id,
                         setpoints=getattr(ns, "setpoints", False), replay_logs=logs or None,
                         duration=getattr(ns, "duration", None), links=meshcat_links(ns, rate),
                         realtime_rate=rate)
        summary = res.summary()
        summary["replay_drops"] = res.timing.get("replay_drops", {})
        try:
            live = load_recorded(rec)
            n = min(len(live["estimate"]), len(res.estimate))
            summary["max_abs_diff_vs_recorded"] = float(
                np.max(np.abs(res.estimate[:n] - live["estimate"][:n])))
        except FileNotFoundError:
            summary["max_abs_diff_vs_recorded"] = None
    text = json.dumps(summary, indent=1)
    path = out / f"hil_{ns.action}_summary.json"
    path.write_text(text)
    if ns.action == "replay":
        print(_replay_verdict(summary, path))
    else:
        print(text)
    return 0


def _replay_coop(ns, rec, out: Path) -> int:
    """``evloc hil replay --record DIR`` of ``evloc hil demo COOP``: every robot's agent replayed."""
    from evloc_drake.bridge.coop_replay import replay_coop
    from evloc_drake.bridge.manifest import load_manifest
    if getattr(ns, "meshcat", False):
        raise ConfigError("evloc hil replay --meshcat draws one robot; a coop recording replays without it")
    if ns.file:
        from evloc_drake.cli import diagram_path
        given = diagram_path(ns.file)
    else:
        given = None
    summary = replay_coop(rec, load_manifest(rec), given, getattr(ns, "set", ()))
    path = out / "hil_replay_summary.json"
    path.write_text(json.dumps(summary, indent=1))
    print(_replay_verdict(summary, path))
    if summary["messages_differ"]:
        print(f"warning: the replayed agents sent other messages than recorded in {summary['messages_differ']} "
              "robot-cycles")
    print(f"{summary['robots']} robots replayed from {rec}/robot_*/coop_bridge.npz")
    return 0


def _replay_verdict(summary: dict, path) -> str:
    """One line on whether the replay reproduced the recording, and a warning for what it dropped."""
    diff = summary.get("max_abs_diff_vs_recorded")
    drops = {f"{log} {k}": v for log, d in (summary.get("replay_drops") or {}).items()
             for k, v in (d.items() if isinstance(d, dict) else [("", d)]) if v}
    if diff is None:
        head = "replayed (the recording has no estimates.npz to compare with)"
    elif diff <= 1e-9:
        head = "replay reproduces the recorded estimates exactly (max |difference| 0)"
    else:
        head = f"warning: the replay differs from the recorded estimates (max |difference| {diff:.3g})"
    lines = [head + f" over {summary.get('duration', 0):.1f} s; summary {path}"]
    if drops:
        lines.append("warning: lines dropped from the recording (damaged or not in its poll index): "
                     + ", ".join(f"{k} {v}" for k, v in sorted(drops.items())))
    return "\n".join(lines)
