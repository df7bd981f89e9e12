"""The causal link (systems/timed_link.py): the sensor sees the true pose at its capture instant."""
import math

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

from evloc_drake.models import sensors as S
from evloc_drake.models.request_timing import age_at_reception, capture_after_request
from evloc_drake.systems.link import LinkTiming
from evloc_drake.systems.timed_link import TRI, CameraSampler, GpsSampler, TimedGlobalLink

TS, V = 0.05, 0.2


class MovingPose(LeafSystem):
    """Plant stand-in: discrete state = pose at t (x = V t), like the plant's state output."""

    def __init__(self):
        super().__init__()
        g = self.DeclareDiscreteState(3)
        self.DeclarePeriodicDiscreteUpdateEvent(TS, 0.0, self._upd)
        self.DeclareStateOutputPort("pose", g)

    def _upd(self, context, xd):
        t = context.get_time()
        xd.get_mutable_vector(0).SetFromVector([V * (t + TS), 0.1, 0.0])   # after the update at t: pose at t + Ts


class RequestOnce(LeafSystem):
    def __init__(self, t_on):
        super().__init__()
        self.t_on = t_on
        self.DeclareVectorOutputPort("request", 1, lambda c, o: o.SetAtIndex(0, 1.0 if abs(c.get_time() - self.t_on) < 1e-6 else 0.0))


def _run(latency, protocol="latest", t_req_tick=1.0, jitter=0.0, sampler=None, T_end=3.0):
    cam = S.CameraConfig(sigma_xy=0.0, sigma_theta=0.0, t_cam_jitter=0.0)
    sampler = sampler or CameraSampler(cam, 3, protocol)
    timing = LinkTiming(latency=latency, jitter=jitter, bitrate=1e12)
    b = DiagramBuilder()
    plant = b.AddSystem(MovingPose())
    req = b.AddSystem(RequestOnce(t_req_tick))
    pv = b.AddSystem(ConstantVectorSource([0.5, 0.6, 0.0, 0.2, 0.0]))
    link = b.AddSystem(TimedGlobalLink(timing, sampler, seed=5, Ts=TS))
    b.Connect(req.get_output_port(), link.GetInputPort("request"))
    b.Connect(plant.get_output_port(), link.GetInputPort("true_pose"))
    b.Connect(pv.get_output_port(), link.GetInputPort("pose_velocity"))
    log = LogVectorOutput(link.GetOutputPort("global_reply"), b, TS)
    stats = LogVectorOutput(link.GetOutputPort("link_stats"), b, TS)
    d = b.Build()
    sim = Simulator(d)
    sim.AdvanceTo(T_end)
    ctx = sim.get_context()
    return log.FindLog(ctx).data().T, log.FindLog(ctx).sample_times(), stats.FindLog(ctx).data().T


@pytest.mark.parametrize("latency", [0.0, 0.1, 0.3, 0.5])
@pytest.mark.parametrize("protocol", ["latest", "on_request"])
def test_measurement_is_the_pose_at_capture_and_times_are_consistent(latency, protocol):
    R, t, st = _run(latency, protocol)
    seqs = R[:, TRI["seq"]]
    i = int(np.argmax(seqs > 0.5))
    assert seqs[-1] == 1.0 and st[-1, 2] == 1.0
    r = R[i]
    t_req = 1.0 - 2 * TS                                  # the estimate the request is based on
    t_cap = r[TRI["t_capture"]]
    assert r[TRI["x"]] == pytest.approx(V * t_cap, abs=1e-12)    # truth at t_cap, not at the request tick
    assert r[TRI["T_ss"]] == pytest.approx(r[TRI["t_reply"]] - t_req, abs=1e-12)
    # the robot can recover the capture instant from what it measures
    age = age_at_reception(r[TRI["T_ss"]], r[TRI["T_age"]], r[TRI["T_hold"]])
    assert r[TRI["t_reply"]] - age == pytest.approx(t_cap, abs=1e-9)
    assert t_req + capture_after_request(r[TRI["T_ss"]], r[TRI["T_age"]], r[TRI["T_hold"]]) == pytest.approx(t_cap, abs=1e-9)
    # delivered at the first tick whose estimate is at or after t_rx (and after the request tick)
    assert t[i] >= r[TRI["t_reply"]] + TS - 1e-9
    assert t[i] < max(r[TRI["t_reply"]] + 2 * TS, 1.0 + 2 * TS) + 1e-9
    assert r[TRI["x_ev"]] == 0.5 and r[TRI["vx_e"]] == 0.2
    if protocol == "latest":
        assert r[TRI["T_hold"]] == 0.0 and t_cap <= t_req + latency + 1e-9 - 0.05 + 1e-9
        assert r[TRI["T_ss"]] == pytest.approx(2 * latency, abs=1e-9)
    else:
        assert r[TRI["T_ss"]] == pytest.approx(2 * latency + r[TRI["T_hold"]], abs=1e-9)
        assert t_cap >= t_req + latency - 1e-9


def test_gps_reply_uses_the_fix_epoch():
    gps = S.GpsConfig(sigma_xy_ref=1e-9, sigma_theta_ref=1e-9, bias_amp=0.0, outage_every=0.0)
    R, t, _ = _run(0.2, sampler=GpsSampler(gps, 4))
    r = R[-1]
    assert r[TRI["t_capture"]] == pytest.approx(math.floor((0.9 + 0.2) * 4) / 4)
    assert r[TRI["x"]] == pytest.approx(V * r[TRI["t_capture"]], abs=1e-6)
    assert r[TRI["valid"]] == 1.0 and r[TRI["R_xx"]] > 0
