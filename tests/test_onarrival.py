"""On-arrival station mode (bridge/clock.py, bridge/station.py): the filter steps when a cycle's frames
arrive, and the estimate published by that step already contains them."""
from __future__ import annotations

import threading
import time

import can
import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from evloc_drake.bridge.can import CanInterface, load_dbc
from evloc_drake.bridge.clock import ArrivalWatch, advance_on_arrival
from evloc_drake.bridge.nxt import add_velocity_probe
from evloc_drake.bridge.station import WRITE_OFFSET, poll_period_for
from evloc_drake.scenarios.builder import make_estimator
from evloc_drake.scenarios.config import Scenario

DB = load_dbc()
TS = 0.05
STEP = 10          # encoder counts per period while moving: 0.098 m/s at r = 28 mm
SENSORS = ("ENCODERS", "GYRO", "COMPASS", "ACCEL_1", "ACCEL_2")


def frames(k, counts):
    ms = 50 * k

    def f(name, **sig):
        m = DB.get_message_by_name(name)
        return can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=m.encode(sig, strict=False))
    return [f("ENCODERS", ENC_L=counts, ENC_R=counts, T_MS=ms), f("GYRO", RATE=0.0, T_MS=ms),
            f("COMPASS", HEADING=90.0, T_MS=ms), f("ACCEL_1", AX=0.0, AY=0.0, AZ=9.8, T_MS=ms),
            f("ACCEL_2", AX=0.0, AY=0.0, AZ=9.8, T_MS=ms)]


def robot_diagram(ch, poll):
    """One NXT's CAN sources, KF2s4m and an ESTIMATE_POSE publisher of [vx_W, vy_W, theta]."""
    sc = Scenario(name="oa", duration=10, global_sensor="none")
    sc.trigger.kind = "none"
    b = DiagramBuilder()
    iface = b.AddSystem(CanInterface(can.Bus(interface="virtual", channel=ch), poll_period=poll[0],
                                     poll_offset=poll[1]))
    add_velocity_probe(b, iface, make_estimator(sc)[0], robot_id=0, publish_offset=WRITE_OFFSET)
    sim = Simulator(b.Build())
    sim.Initialize()
    return sim, iface


def estimate_speeds(bus):
    m = DB.get_message_by_name("ESTIMATE_POSE")
    out = []
    while (f := bus.recv(0.0)) is not None:
        if f.arbitration_id == m.frame_id:
            d = m.decode(bytes(f.data), decode_choices=False)
            out.append(float(np.hypot(d["X"], d["Y"])))
    return out


def speeds_by_step(poll, n=9, start_moving=6):
    """The speed of the estimate each step k publishes, frames of cycle k sent before the step (robot at
    rest, then moving from cycle ``start_moving``)."""
    ch = f"oa_{time.monotonic_ns()}"
    sim, iface = robot_diagram(ch, poll)
    gen, lis = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    counts, out = 0, []
    try:
        for k in range(1, n + 1):
            counts += STEP if k >= start_moving else 0
            for f in frames(k, counts):
                gen.send(f)
            time.sleep(0.01)                        # the reader thread sorts them into the inboxes
            sim.AdvanceTo(k * TS + WRITE_OFFSET + 1e-7)
            out.append(estimate_speeds(lis))
    finally:
        iface.close()
        gen.shutdown()
        lis.shutdown()
    return out


def test_the_step_that_a_frame_triggers_publishes_an_estimate_that_contains_it():
    """With the on-arrival polls (one drain Ts/2 before the filter's step) the estimate published by step 6
    already moves (KF2s4m's velocity gain: 0.0257 of the 0.098 m/s step); before cycle 6 it is at rest.
    Polling at the filter's own instant (offset 0, the plausible bug) delays it by one period: the sensor
    adapter is a discrete update like the filter, so at the same instant the filter reads its old state."""
    good = speeds_by_step(poll_period_for("on-arrival", TS))
    assert all(len(s) == 1 for s in good[1:])             # one estimate per step, from that step
    assert good[4][0] == 0.0 and good[5][0] == pytest.approx(0.0257, abs=0.002)
    late = speeds_by_step((TS, 0.0))
    assert late[5][0] == 0.0 and late[6][0] == pytest.approx(0.0257, abs=0.002)


def test_poll_period_for_modes():
    assert poll_period_for("periodic", TS) == (TS, 0.75 * TS)   # a quarter period before the step
    assert poll_period_for("on-arrival", TS) == (TS, TS / 2)
    from evloc_drake.validation import ConfigError
    with pytest.raises(ConfigError, match="on-arrival"):
        poll_period_for("sometimes", TS)


def test_arrival_watch_outcomes():
    """complete once every key has a new frame; partial ``grace`` after the first when one is missing;
    timeout at the deadline when none came."""
    w = ArrivalWatch(["a", "b"])
    now = time.perf_counter()
    assert w.outcome(now, now + 1.0, 0.01) is None
    w.hit("a")
    assert w.outcome(time.perf_counter(), now + 1.0, 10.0) is None
    assert w.outcome(w.first + 0.011, now + 1.0, 0.01) == "partial"
    w.hit("b")
    w.hit("zz")                                 # not watched: ignored
    assert w.outcome(time.perf_counter(), now + 1.0, 0.01) == "complete"
    w.consume()
    assert w.first is None and w.outcome(now + 0.5, now + 1.0, 0.01) is None
    assert w.outcome(now + 1.0, now + 1.0, 0.01) == "timeout"
    # wait() returns on the second frame from another thread, long before the deadline
    threading.Timer(0.02, lambda: (w.hit("a"), w.hit("b"))).start()
    t0 = time.perf_counter()
    out, first = w.wait(t0 + 2.0, 1.0)
    assert out == "complete" and first is not None and time.perf_counter() - t0 < 1.0


def test_a_late_frame_with_the_next_cycle_is_one_cycle_and_a_late_loop_is_two():
    """Cycle k stepped on a partial set (b late); b of k then arrives with cycle k+1's a and b: one
    cycle to step, not two. Two complete cycles in before the loop looks: two."""
    w = ArrivalWatch(["a", "b"])
    w.hit("a")
    assert w.consume() == 1                     # cycle k, partial
    w.hit("b")                                  # k's late b
    w.hit("a")
    w.hit("b")                                  # cycle k+1
    assert w.consume() == 1
    for _ in range(2):
        w.hit("a")
        w.hit("b")
    assert w.consume() == 2


def test_on_arrival_loop_steps_on_frames_and_predicts_through_a_silence():
    """advance_on_arrival against a sender thread: 20 cycles of frames, a 0.3 s silence, 10 more. Every cycle
    with frames is stepped as complete, the silence by the wall-clock fallback (timeout steps, so the
    filter predicts only), every step publishes its own estimate, and the median step ends well within a
    period of its first frame."""
    ch = f"oa_loop_{time.monotonic_ns()}"
    sim, iface = robot_diagram(ch, poll_period_for("on-arrival", TS))
    gen, lis = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    watch = iface.watch_arrivals([DB.get_message_by_name(m).frame_id for m in SENSORS])
    stop = threading.Event()

    def send():
        t0 = time.perf_counter()
        for k in range(1, 37):
            if stop.is_set():
                return
            if not 20 < k <= 26:                    # 6 periods of silence
                for f in frames(k, 0):
                    gen.send(f)
            d = t0 + k * TS - time.perf_counter()
            if d > 0:
                time.sleep(d)
    th = threading.Thread(target=send, daemon=True)
    th.start()
    try:
        rt = advance_on_arrival(sim, 35 * TS, TS, watch, write_offset=WRITE_OFFSET)
    finally:
        stop.set()
        th.join(3.0)
        iface.close()
        gen.shutdown()
        published = estimate_speeds(lis)
        lis.shutdown()
    a = rt.arrival
    # every step's estimate left within its own step (the first step also sends the t = 0 one): a running
    # sum of Ts rounds below Drake's k Ts + offset now and then and defers that step's publish to the next
    assert len(published) == 35 + 1
    assert rt.mode == "on-arrival"
    assert a["complete"] + a["partial"] + a["timeout"] + a["merged"] == 35    # every cycle stepped once
    # the silence (6 periods) is stepped on the wall clock; on a loaded machine the sender thread may also
    # be late (a fallback step, then a merged cycle), so only bounds that hold under load are pinned
    assert a["timeout"] >= 3 and a["complete"] + a["partial"] >= 8
    assert a["latency_p50_ms"] < TS * 1e3


class _AlwaysReady:
    """An arrival watch whose cycle is always complete (the loop's timing alone under test)."""

    def __init__(self, every=0):
        self.cond = threading.Condition()
        self.first = None
        self.every, self.calls = every, 0

    def outcome(self, now, deadline, grace):
        self.first = now
        return "complete"

    def wake_time(self, deadline, grace):
        return deadline

    def consume(self):
        """Two cycles' frames at every ``every``-th call (the loop was late), else one."""
        self.first = None
        self.calls += 1
        return 2 if self.every and self.calls % self.every == 0 else 1


def _publish_stamps():
    """A simulator of one system that records the times of its publish at k Ts + WRITE_OFFSET."""
    from pydrake.systems.framework import LeafSystem

    class Stamps(LeafSystem):
        def __init__(self):
            super().__init__()
            self.times = []
            self.DeclarePeriodicPublishEvent(TS, WRITE_OFFSET, lambda c: self.times.append(c.get_time()))

    b = DiagramBuilder()
    st = b.AddSystem(Stamps())
    sim = Simulator(b.Build())
    sim.Initialize()
    return sim, st


def test_each_on_arrival_step_runs_its_own_publish():
    """After step k the publisher at k Ts + WRITE_OFFSET has run (on_cycle sees it), for 60 steps: with the
    step times as a running sum of Ts (0.05 * 6 summed is below Drake's 6 * 0.05) steps 6-12 and 46-
    would leave their publish to the next step, one period late."""
    sim, st = _publish_stamps()
    seen = []
    advance_on_arrival(sim, 60 * TS, TS, _AlwaysReady(), write_offset=WRITE_OFFSET,
                       on_cycle=lambda k, t: seen.append((k, st.times[-1] if st.times else None)))
    assert len(seen) == 60
    for k, last in seen:
        assert last == pytest.approx(k * TS + WRITE_OFFSET, abs=1e-9), k


def test_two_cycles_that_come_together_are_two_steps():
    """When the loop was late and two cycles' frames are in, it takes two steps: the simulated clock keeps
    the robot's (60 cycles = 60 steps = 3 s; one step for both lost a period each time: the on-arrival demo
    ran at 0.972x and its along-track distance fell behind) and every step still publishes."""
    sim, st = _publish_stamps()
    ks = []
    rt = advance_on_arrival(sim, 60 * TS, TS, _AlwaysReady(every=5), write_offset=WRITE_OFFSET,
                            on_cycle=lambda k, t: ks.append(k))
    assert ks[-1] == 60 and len(ks) < 60
    assert sim.get_context().get_time() == pytest.approx(60 * TS + WRITE_OFFSET, abs=1e-6)
    assert len(st.times) == 60 + 1 and rt.arrival["merged"] >= 9
    assert rt.duration == pytest.approx(60 * TS)
