"""Triggers and the request/reply link as Drake systems, against hand-computed cases."""
import math

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

from evloc_drake.systems import triggers
from evloc_drake.systems.link import REPLY_BYTES, REQUEST_BYTES, GlobalSensorLink, LinkTiming
from evloc_drake.systems.ports import LINK_STATS, MEASUREMENT, REPLY


def _eval(system, inputs, t=0.0, port="request"):
    ctx = system.CreateDefaultContext()
    ctx.SetTime(t)
    for name, v in inputs.items():
        system.GetInputPort(name).FixValue(ctx, np.asarray(v, float))
    return system.GetOutputPort(port).Eval(ctx)[0]


def test_ellipse_trigger_hand_computed():
    # P_xy = diag(1e-4, 4e-4): A = 9 pi sqrt(4e-8) = 9 pi 2e-4
    area = 0.148 * 0.220
    P = np.diag([1e-4, 4e-4, 1e-3]).reshape(-1)
    ra = 9 * math.pi * 2e-4 / area
    trig = triggers.EllipseAreaTrigger(area, ra_lim=ra * 0.99)
    assert _eval(trig, {"pose_covariance": P}, port="ra") == pytest.approx(ra)
    assert _eval(trig, {"pose_covariance": P}) == 1.0
    assert _eval(triggers.EllipseAreaTrigger(area, ra_lim=ra * 1.01), {"pose_covariance": P}) == 0.0


def test_trace_gps_and_logic():
    P = np.diag([1e-3, 2e-3, 5.0]).reshape(-1)
    assert _eval(triggers.TraceTrigger(2.9e-3), {"pose_covariance": P}) == 1.0
    assert _eval(triggers.TraceTrigger(3.1e-3), {"pose_covariance": P}) == 0.0
    g = triggers.GpsGate(6)
    assert _eval(g, {"request": [1], "n_sat": [7]}) == 1.0
    assert _eval(g, {"request": [1], "n_sat": [6]}) == 0.0   # strict >
    assert _eval(g, {"request": [0], "n_sat": [9]}) == 0.0
    assert _eval(triggers.AndTrigger(2), {"request_0": [1], "request_1": [0]}) == 0.0
    assert _eval(triggers.OrTrigger(2), {"request_0": [1], "request_1": [0]}) == 1.0


def test_periodic_trigger_fires_once_per_period():
    trig = triggers.PeriodicTrigger(0.5, Ts=0.05)
    fires = [_eval(trig, {}, t=k * 0.05) for k in range(40)]
    assert sum(fires) == 4 and fires[0] == 1.0 and fires[10] == 1.0


def test_abrupt_motion_holdoff_like_fig_9_8():
    """Error above 2 until 6.25 s, then below: the request passes only from 7.25 s on (1 s hold-off)."""
    b = DiagramBuilder()
    gate = b.AddSystem(triggers.AbruptMotionInhibit(2.0, 1.0, 0.05))
    req = b.AddSystem(ConstantVectorSource([1.0]))
    b.Connect(req.get_output_port(), gate.GetInputPort("request"))
    b.ExportInput(gate.GetInputPort("control_error"), "err")
    log = LogVectorOutput(gate.GetOutputPort("request"), b, 0.05)
    d = b.Build()
    sim = Simulator(d)
    ctx = sim.get_mutable_context()
    port = d.GetInputPort("err")
    port.FixValue(ctx, [3.0])
    sim.AdvanceTo(6.25)
    port.FixValue(ctx, [0.5])
    sim.AdvanceTo(9.0)
    lg = log.FindLog(ctx)
    t, r = lg.sample_times(), lg.data()[0]
    first = t[np.argmax(r > 0.5)]
    assert first == pytest.approx(7.25, abs=0.051)
    assert np.all(r[t < 7.2] == 0.0)


def _gate_run(gate, inputs, steps):
    """Run ``gate`` with its inputs (``request`` among them) fixed piecewise: name -> [(t_until, value)],
    for ``steps`` of 0.05 s; (log of its output ``request``, its context)."""
    b = DiagramBuilder()
    b.AddSystem(gate)
    for name in inputs:
        b.ExportInput(gate.GetInputPort(name), name)
    log = LogVectorOutput(gate.GetOutputPort("request"), b, 0.05)
    d = b.Build()
    sim = Simulator(d)
    ctx = sim.get_mutable_context()
    segments = sorted({t for pieces in inputs.values() for t, _ in pieces} | {steps * 0.05})
    for t_end in segments:
        for name, pieces in inputs.items():
            value = next(v for t, v in pieces if t >= t_end)
            d.GetInputPort(name).FixValue(ctx, [value])
        sim.AdvanceTo(t_end)
    return log.FindLog(ctx), gate.GetMyContextFromRoot(ctx)


def test_gates_count_the_time_they_held_a_request():
    """The abrupt-motion gate of Fig. 9.8 closed from 0 to 7.25 s (error above 2 until 6.25 s, then the
    1-s hold-off): it reports 7.2 s closed out of 10 s (updates each 0.05 s), all of it holding the constant request, and holds
    nothing when nothing is asked; the GPS gate with 3 satellites until 4 s (N_sat,min 4) reports 4 s."""
    gate = triggers.AbruptMotionInhibit(2.0, 1.0, 0.05)
    lg, gctx = _gate_run(gate, {"request": [(10.0, 1.0)], "control_error": [(6.25, 3.0), (10.0, 0.5)]}, 200)
    closed, held = gate.held_seconds(gctx)
    # updates at 0, 0.05, ... 9.95 s: closed at 0 ... 7.15 s (144 steps, the last one less than the 1-s
    # hold-off after the error's last high sample at 6.2 s)
    assert closed == pytest.approx(7.2, abs=1e-9) and held == pytest.approx(closed)
    t, r = lg.sample_times(), lg.data()[0]
    assert np.all(r[t < 7.2] == 0.0) and np.all(r[t > 7.3] == 1.0)
    gate = triggers.AbruptMotionInhibit(2.0, 1.0, 0.05)
    _, gctx = _gate_run(gate, {"request": [(10.0, 0.0)], "control_error": [(6.25, 3.0), (10.0, 0.5)]}, 200)
    assert gate.held_seconds(gctx) == (pytest.approx(7.2, abs=1e-9), 0.0)
    gps = triggers.GpsGate(4, 0.05)
    _, gctx = _gate_run(gps, {"request": [(10.0, 1.0)], "n_sat": [(4.0, 3.0), (10.0, 6.0)]}, 200)
    assert gps.held_seconds(gctx) == (pytest.approx(4.0, abs=1e-9), pytest.approx(4.0, abs=1e-9))


def test_a_request_in_flight_is_not_held():
    """A request passes the GPS gate at 0-1 s and stays high (in flight at the link) while the gate is
    closed at 1-3 s: nothing is held. The next request, from 4 s, meets the gate closed until 5 s: 1 s
    held, then it passes, and closing again at 6-7 s while it is in flight holds nothing more."""
    gps = triggers.GpsGate(4, 0.05)
    _, gctx = _gate_run(gps, {"request": [(3.0, 1.0), (4.0, 0.0), (8.0, 1.0)],
                              "n_sat": [(1.0, 6.0), (3.0, 3.0), (4.0, 6.0), (5.0, 3.0), (6.0, 6.0),
                                        (7.0, 3.0), (8.0, 6.0)]}, 160)
    closed, held = gps.held_seconds(gctx)
    assert closed == pytest.approx(4.0, abs=1e-9) and held == pytest.approx(1.0, abs=1e-9)


def _link_diagram(timing, request_value=1.0, meas=None, T_end=3.0, seed=3):
    b = DiagramBuilder()
    link = b.AddSystem(GlobalSensorLink(timing, seed=seed))
    m = MEASUREMENT.zeros() if meas is None else np.asarray(meas, float)
    if meas is None:
        m[:4] = [1.0, 2.0, 0.3, 1.0]
        m[5] = 0.05
    b.Connect(b.AddSystem(ConstantVectorSource([request_value])).get_output_port(), link.GetInputPort("request"))
    b.Connect(b.AddSystem(ConstantVectorSource(m)).get_output_port(), link.GetInputPort("measurement"))
    b.Connect(b.AddSystem(ConstantVectorSource([1.0, 2.0, 0.3, 0.1, 0.0])).get_output_port(),
              link.GetInputPort("pose_velocity"))
    reply = LogVectorOutput(link.GetOutputPort("global_reply"), b, 0.05)
    stats = LogVectorOutput(link.GetOutputPort("link_stats"), b, 0.05)
    d = b.Build()
    sim = Simulator(d)
    sim.AdvanceTo(T_end)
    ctx = sim.get_context()
    return reply.FindLog(ctx), stats.FindLog(ctx)


def test_link_round_trip_one_outstanding():
    timing = LinkTiming(latency=0.06, jitter=0.0, loss=0.0, bitrate=1e12, timeout=1.0)
    reply, stats = _link_diagram(timing, T_end=3.0)
    t, r = reply.sample_times(), reply.data().T
    seq = r[:, REPLY.seq]
    # request at 0, reply at 0.12 -> applied at the 0.15 tick; the next request waits one tick (0.20)
    first = t[np.argmax(seq > 0)]
    assert first == pytest.approx(0.15, abs=1e-9)
    assert r[-1, REPLY.T_ss] == pytest.approx(0.12)
    assert r[-1, REPLY.x] == 1.0 and r[-1, REPLY.vx_e] == 0.1 and r[-1, REPLY.valid] == 1.0
    # one outstanding, no new request in the tick a reply is applied: a reply every 4 ticks (0.2 s)
    assert seq[-1] == pytest.approx(math.floor(3.0 / 0.2), abs=1)
    s = stats.data().T[-1]
    assert s[0] - s[2] <= 1  # requests - delivered <= 1 outstanding
    assert s[3] == pytest.approx(s[0] * REQUEST_BYTES + s[2] * REPLY_BYTES)


def test_link_loss_times_out_and_counts():
    timing = LinkTiming(latency=0.01, jitter=0.0, loss=1.0, bitrate=1e12, timeout=0.5)
    reply, stats = _link_diagram(timing, T_end=2.02)
    s = stats.data().T[-1]
    assert s[2] == 0 and s[1] >= 3      # nothing delivered, requests given up after the timeout
    assert np.all(reply.data()[REPLY.seq] == 0)


def test_link_invalid_measurement_is_flagged():
    m = MEASUREMENT.zeros()
    m[:4] = [np.nan, 0.0, 0.0, 1.0]
    timing = LinkTiming(latency=0.01, jitter=0.0, bitrate=1e12)
    reply, stats = _link_diagram(timing, meas=m, T_end=0.5)
    assert reply.data().T[-1, REPLY.valid] == 0.0
    assert stats.data().T[-1, LINK_STATS.invalid] >= 1


def test_link_presets_and_jitter_determinism():
    assert LinkTiming.preset("usb").latency < LinkTiming.preset("bluetooth").latency
    with pytest.raises(ValueError, match="bluetooth"):
        LinkTiming.preset("wifi")
    timing = LinkTiming(latency=0.02, jitter=0.02, bitrate=115200.0)
    a, _ = _link_diagram(timing, T_end=2.0, seed=5)
    b, _ = _link_diagram(timing, T_end=2.0, seed=5)
    assert np.array_equal(a.data(), b.data())
    # payload time: 8 + 24 bytes at 115200 bit/s = 2.2 ms on top of latency
    assert a.data().T[-1, REPLY.T_ss] >= 0.04 + (REQUEST_BYTES + REPLY_BYTES) * 8 / 115200 - 1e-12
