"""``evloc hil run|replay``: the estimator diagram of a diagram file against the bridge.

    evloc hil run FILE --can remote:ws://127.0.0.1:54701/ --mavlink udpin:127.0.0.1:14550 \\
        [--duration 60] [--record DIR]
    evloc hil replay FILE --record DIR          (or --can-log DIR/can.asc --mavlink-log DIR/mavlink.tlog)

The scenario is the file's base scenario (variants are not run over hardware). ``run`` prints
the summary (real-time rate, missed deadlines, per-cycle timing, link counters) as JSON and
writes it to ``--out/hil_summary.json``; ``replay`` also reports the largest difference from the
recorded estimates.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from evloc_drake.bridge.station import load_recorded, replay_hil, run_hil


def _scenario(path):
    from evloc_drake.scenarios.config import Scenario, load_experiment
    return load_experiment(path).scenario if path else Scenario()


def main(ns) -> int:
    sc = _scenario(ns.file)
    out = Path(getattr(ns, "out", "out") or "out")
    out.mkdir(parents=True, exist_ok=True)
    if ns.action == "run":
        if not ns.can:
            raise SystemExit("evloc hil run needs --can INTERFACE:CHANNEL")
        res = run_hil(sc, can=ns.can, mavlink=ns.mavlink, duration=ns.duration,
                      record_dir=ns.record, robot_id=getattr(ns, "robot_id", 0),
                      setpoints=getattr(ns, "setpoints", False))
        summary = res.summary()
    else:
        rec = ns.record or (str(Path(ns.can_log).parent) if ns.can_log else None)
        if rec is None:
            raise SystemExit("evloc hil replay needs --record DIR (or --can-log DIR/can.asc)")
        res = replay_hil(sc, rec, robot_id=getattr(ns, "robot_id", 0), setpoints=getattr(ns, "setpoints", False))
        summary = res.summary()
        try:
            live = load_recorded(rec)
            n = min(len(live["estimate"]), len(res.estimate))
            summary["max_abs_diff_vs_recorded"] = float(
                np.max(np.abs(res.estimate[:n] - live["estimate"][:n])))
        except FileNotFoundError:
            summary["max_abs_diff_vs_recorded"] = None
    text = json.dumps(summary, indent=1)
    (out / f"hil_{ns.action}_summary.json").write_text(text)
    print(text)
    return 0
