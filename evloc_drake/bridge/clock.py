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
import threading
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
    mode: str = "periodic"       # MODES
    arrival: dict | None = None  # on-arrival mode: ArrivalReport.as_dict()

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["n_missed"] = len(self.missed_deadlines)
        d["missed_deadlines"] = self.missed_deadlines[:50]
        return d


def advance_wall_clock(simulator, duration: float, Ts: float = 0.05, rate: float = 1.0,
                       on_cycle=None, start_at: float | None = None) -> RealtimeReport:
    """Advance ``simulator`` to ``duration`` one period at a time, paced at ``rate`` x real time.

    A cycle k is late when it completes more than Ts after its wall-clock deadline
    t0 + k Ts / rate. ``on_cycle(k, t)`` is called after each period (e.g. to stop early by
    raising StopIteration). ``start_at``: the ``time.perf_counter()`` instant of t0 (a phase lock's,
    ``station.phase_lock_start``; a past one is moved on by whole periods, and so is one the thread wakes
    late for, :func:`_sleep_to_phase`), reached after the collection below; None: now."""
    simulator.set_target_realtime_rate(rate)
    t_start = simulator.get_context().get_time()
    gc.collect()
    gc.freeze()       # full collections of the (large, long-lived) pydrake heap cost ~90 ms
    if start_at is not None:
        _sleep_to_phase(start_at, Ts / rate)
    try:
        return _advance(simulator, duration, Ts, rate, on_cycle, t_start)
    finally:
        gc.unfreeze()


START_TOLERANCE = 0.1
"""A paced clock starts at most this fraction of a period after its locked instant (:func:`_sleep_to_phase`)."""


def _sleep_to_phase(start_at: float, period: float, tries: int = 20) -> None:
    """Sleep to ``start_at`` or a whole number of periods after it.
    A thread that wakes late (a loaded machine: 25-35 ms were seen) aims at the next period instead of
    starting its clock that late, up to ``tries`` periods; then it starts where it woke."""
    if not period > 0.0:
        raise ValueError(f"a paced clock's period must be > 0, got {period!r}")
    for _ in range(max(1, int(tries))):
        while start_at < time.perf_counter():
            start_at += period
        time.sleep(max(0.0, start_at - time.perf_counter()))
        if time.perf_counter() - start_at <= START_TOLERANCE * period:
            return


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


# ---------------------------------------------------------------------------------------------
# on-arrival mode: the simulator is stepped when the robot's sensor frames arrive
# ---------------------------------------------------------------------------------------------

MODES = ("periodic", "on-arrival")
"""Station clock modes: ``periodic`` (the filter steps on a 50 ms wall-clock tick,
:func:`advance_wall_clock`) or ``on-arrival`` (message-clocked, :func:`advance_on_arrival`)."""


class ArrivalWatch:
    """Counts arrivals of a set of frame keys, set by a reader thread, waited on by the station loop.

    ``hit(key)`` (reader thread) counts a frame. A cycle is *ready* once every key has a frame newer
    than the last :meth:`consume` (``"complete"``), or ``grace`` s after the first of them came
    (``"partial"``: a lost frame must not stall the cycle), or at its fallback deadline
    (``"timeout"``: a silent link). Watches of several stations may share one ``cond``, so one loop
    waits for whichever robot's frames come first (:func:`advance_stations_on_arrival`)."""

    def __init__(self, keys, cond: threading.Condition | None = None):
        self.keys = tuple(keys)
        if not self.keys:
            raise ValueError("an arrival watch needs at least one frame key")
        self.cond = cond or threading.Condition()
        self._count = dict.fromkeys(self.keys, 0)
        self._seen = dict.fromkeys(self.keys, 0)
        self.first = None          # perf_counter of the first new frame since the last consume

    def hit(self, key) -> None:
        with self.cond:
            if key not in self._count:
                return
            self._count[key] += 1
            if self.first is None:
                self.first = time.perf_counter()
            if self.complete():
                self.cond.notify_all()

    def complete(self) -> bool:
        return all(self._count[k] > self._seen[k] for k in self.keys)

    def outcome(self, now: float, deadline: float, grace: float) -> str | None:
        """``complete`` / ``partial`` / ``timeout`` when the cycle is ready at ``now``, else None (call
        with ``cond`` held)."""
        if self.complete():
            return "complete"
        if self.first is not None and now >= self.first + grace:
            return "partial"
        if now >= deadline:
            return "partial" if self.first is not None else "timeout"
        return None

    def wake_time(self, deadline: float, grace: float) -> float:
        return deadline if self.first is None else min(deadline, self.first + grace)

    def wait(self, deadline: float, grace: float) -> tuple[str, float | None]:
        """Block until the cycle is ready; its outcome and the perf_counter of its first frame."""
        with self.cond:
            while True:
                now = time.perf_counter()
                out = self.outcome(now, deadline, grace)
                if out is not None:
                    return out, self.first
                self.cond.wait(self.wake_time(deadline, grace) - now)

    def consume(self) -> int:
        """The frames counted so far belong to the step(s) about to be taken: returns how many cycles
        came (at least 1; more when the loop was late and several cycles' frames are in)."""
        with self.cond:
            # min: a late frame of cycle k arriving with cycle k+1 is one cycle, not two; a loop that
            # really fell behind has every key at >= 2
            n = min(self._count[k] - self._seen[k] for k in self.keys)
            self._seen = dict(self._count)
            self.first = None
            return max(1, n)


@dataclass
class ArrivalReport:
    """What the on-arrival loop saw: cycles stepped on a complete frame set, on a partial one (after
    the grace time), on the wall-clock fallback of a silent link; and the wall time from the cycle's
    first frame to the end of its step (the frame-to-estimate latency inside the station) [ms]."""
    complete: int = 0
    partial: int = 0
    timeout: int = 0
    merged: int = 0                 # cycles whose frames came with the next one's (stepped twice)
    latency_p50_ms: float = float("nan")
    latency_p99_ms: float = float("nan")
    latency_max_ms: float = float("nan")

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


_STEP_EPS = 1e-7
"""Margin past k Ts + write_offset of each on-arrival step, so that Drake's periodic event at
offset + k period (rounded differently from this sum) is handled in this step, not the next."""


def advance_on_arrival(simulator, duration: float, Ts: float, watch: ArrivalWatch, *,
                       grace: float | None = None, on_cycle=None,
                       write_offset: float = 0.0) -> RealtimeReport:
    """Message-clocked mode: advance ``simulator`` one period ``Ts`` each time the robot's frames of a
    cycle arrive (``watch``), unpaced, so the filter's step at k Ts runs right when its inputs are in,
    not on the next wall-clock tick.

    The links should poll once per period, half a period before the filter's step
    (``station.poll_period_for``): the frames that arrived are drained at k Ts - Ts/2 and fused at
    k Ts within the same call. While nothing arrives, the step is taken on a wall-clock schedule,
    half a period after the expected frame (the filter predicts only, the watchdog counts the
    silence as in periodic mode). ``grace`` (default Ts / 5) bounds the wait for the rest of a cycle
    after its first frame. A cycle is a missed deadline when its step ends more than Ts after its first
    frame (or its fallback time). Each step advances to k Ts + ``write_offset``, the publishers'
    offset after the filter's step (a publish at k Ts itself sees the state before that step). The
    report's ``arrival`` holds the counts and the latencies. ``on_cycle(k, t)`` as in
    :func:`advance_wall_clock`."""
    return advance_stations_on_arrival([(simulator, watch)], duration, Ts, grace=grace,
                                       on_cycle=on_cycle, write_offset=write_offset)[0]


def advance_stations_on_arrival(stations, duration: float, Ts: float, *, grace: float | None = None,
                                on_cycle=None, write_offset: float = 0.0) -> list[RealtimeReport]:
    """:func:`advance_on_arrival` for several stations ``[(simulator, watch), ...]`` in one thread (one
    robot each, e.g. 10 robots on one bus with independent clocks): whichever robot's cycle is ready
    first is stepped first. The watches must share one ``cond``. ``on_cycle(k, t)`` is called for the
    first station only. One report per station."""
    grace = Ts / 5.0 if grace is None else float(grace)
    cond = stations[0][1].cond
    if any(w.cond is not cond for _, w in stations):
        raise ValueError("the stations' arrival watches must share one condition")
    n_st = len(stations)
    t0 = [sim.get_context().get_time() for sim, _ in stations]
    t = list(t0)
    n = [int(round((duration - ti) / Ts)) for ti in t0]
    k = [0] * n_st
    for sim, _ in stations:
        sim.set_target_realtime_rate(0.0)
        sim.ResetStatistics()
    gc.collect()
    gc.freeze()
    w0 = time.perf_counter()
    epoch0 = time.time()
    w_next = [w0 + 1.5 * Ts] * n_st          # fallback time of each station's next step
    missed = [[] for _ in stations]
    lags = [[] for _ in stations]
    lat = [[] for _ in stations]
    reps = [ArrivalReport() for _ in stations]
    stop = False
    try:
        while not stop and any(k[i] < n[i] for i in range(n_st)):
            with cond:
                while True:
                    now = time.perf_counter()
                    ready = [(i, o) for i in range(n_st) if k[i] < n[i]
                             for o in [stations[i][1].outcome(now, w_next[i], grace)] if o is not None]
                    if ready:
                        break
                    cond.wait(min(stations[i][1].wake_time(w_next[i], grace)
                                  for i in range(n_st) if k[i] < n[i]) - now)
                firsts = {i: stations[i][1].first for i, _ in ready}
            for i, outcome in sorted(ready, key=lambda io: firsts[io[0]] or w_next[io[0]]):
                sim, watch = stations[i]
                first = firsts[i]
                # one step per cycle that came: when two cycles' frames are in (the loop was late), the
                # first step fuses the newer frame (speed over both periods) and the second holds it, so
                # the simulated clock keeps the robot's and no period's distance is lost
                cycles = min(watch.consume(), n[i] - k[i])
                for _ in range(cycles):
                    k[i] += 1
                    t[i] = t0[i] + k[i] * Ts      # not a running sum: events at k Ts + offset must not be missed
                    sim.AdvanceTo(t[i] + write_offset + _STEP_EPS)
                if cycles > 1:
                    reps[i].merged += cycles - 1
                done = time.perf_counter()
                ref = first if first is not None else w_next[i]
                setattr(reps[i], outcome, getattr(reps[i], outcome) + 1)
                lag = done - ref
                lags[i].append(lag)
                if first is not None:
                    lat[i].append(lag)
                    w_next[i] = first + 1.5 * Ts
                else:
                    w_next[i] = w_next[i] + Ts
                if lag > Ts:
                    missed[i].append((k[i], round(lag, 4)))
                if on_cycle is not None and i == 0:
                    try:
                        on_cycle(k[i], t[i])
                    except StopIteration:
                        stop = True
                        break
    finally:
        gc.unfreeze()
    wall = time.perf_counter() - w0
    out = []
    for i in range(n_st):
        if lat[i]:
            a = np.asarray(lat[i]) * 1e3
            reps[i].latency_p50_ms = float(np.percentile(a, 50))
            reps[i].latency_p99_ms = float(np.percentile(a, 99))
            reps[i].latency_max_ms = float(a.max())
        sim_span = t[i] - t0[i]
        out.append(RealtimeReport(0.0, sim_span / wall if wall > 0 else 0.0, sim_span, wall, missed[i],
                                  float(max(lags[i], default=0.0)),
                                  float(np.mean(lags[i]) if lags[i] else 0.0),
                                  epoch0 - (t[i] - sim_span), mode="on-arrival", arrival=reps[i].as_dict()))
    return out
