"""Clocks and per-cycle timing of the HIL station (:mod:`evloc_drake.bridge.station`).

* Wall-clock mode: the simulator is paced with ``set_target_realtime_rate(1)`` and advanced one
  period at a time; after each period the lag behind the wall clock is measured, and every cycle
  that finishes more than one period late is a missed 50 ms deadline (:class:`RealtimeReport`).
* Per-cycle timing like the thesis's NXT test (Fig. 9.13): :class:`TaskTimer` sums, per period,
  the time spent reading (bridge subscribers and adapters), in the filter kernel, in control
  (navigation / set-point follower) and writing (publishers, recording), and reports the mean, the
  worst cycle and the sum of the per-task maxima (the bound the thesis compares with Ts).

The station, its transports, run and replay are in :mod:`evloc_drake.bridge.station`.
"""
from __future__ import annotations

import dataclasses
import gc
import math
import time
from collections import defaultdict
from dataclasses import dataclass, field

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
    # Drake paces against the wall time of Initialize(); restart that reference here, or the time
    # spent since (gc, a loaded machine) is run off unpaced in a burst at the start
    simulator.ResetStatistics()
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
