"""CAN bridge on real python-can virtual buses (no mocks): decode, every rejection reason,
reader errors, watchdog, publishers, NXT adapters, record and exact replay."""
import itertools
import math
import time

import can
import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

from evloc_drake.bridge.can import (LINK_STATUS, SUB_STATUS, CanInterface, CanPublisher,
                                    CanSubscriber, load_dbc)
from evloc_drake.bridge.nxt import (GLOBAL_REPLY, CanGlobalPoseLink, NxtDifferentialSensors,
                                    add_nxt_can_sources)

DBC = load_dbc()
_chan = itertools.count()
S = {k: i for i, k in enumerate(SUB_STATUS)}
L = {k: i for i, k in enumerate(LINK_STATUS)}


def channel():
    return f"evloc_test_{next(_chan)}_{time.monotonic_ns()}"


def frame(name, robot_id=0, **sig):
    m = DBC.get_message_by_name(name)
    return can.Message(arbitration_id=m.frame_id + robot_id, is_extended_id=False,
                       data=m.encode(sig, strict=False))


def settle():
    time.sleep(0.05)   # let the Notifier thread sort the frames


class Rig:
    """Interface + subscribers on a fresh virtual channel, and a peer bus to inject frames."""

    def __init__(self, names, record=None, replay=None, **kw):
        self.ch = channel()
        self.peer = None if replay else can.Bus(interface="virtual", channel=self.ch)
        b = DiagramBuilder()
        bus = None if replay else can.Bus(interface="virtual", channel=self.ch)
        self.iface = b.AddNamedSystem("can", CanInterface(bus, record=record, replay=replay, **kw))
        self.subs = {n: b.AddNamedSystem(n, CanSubscriber(self.iface, n)) for n in names}
        self.builder = b
        self.diagram = None

    def build(self):
        self.diagram = self.builder.Build()
        self.sim = Simulator(self.diagram)
        self.sim.Initialize()
        return self

    def ctx(self, sys):
        return sys.GetMyContextFromRoot(self.sim.get_context())

    def status(self, name):
        return self.subs[name].GetOutputPort("status").Eval(self.ctx(self.subs[name]))

    def value(self, name):
        return self.subs[name].GetOutputPort("value").Eval(self.ctx(self.subs[name]))

    def link(self):
        return self.iface.GetOutputPort("status").Eval(self.ctx(self.iface))

    def send(self, *msgs):
        for m in msgs:
            self.peer.send(m)
        settle()

    def close(self):
        self.iface.close()
        if self.peer is not None:
            self.peer.shutdown()


def test_decode_roundtrip_count_and_age():
    r = Rig(["ENCODERS", "COMPASS"]).build()
    try:
        r.send(frame("ENCODERS", ENC_L=1234, ENC_R=-77, T_MS=50))
        r.sim.AdvanceTo(0.1)
        np.testing.assert_array_equal(r.value("ENCODERS"), [1234, -77])
        st = r.status("ENCODERS")
        assert st[S["count"]] == 1 and st[S["last_stamp"]] == 50
        assert 0.09 <= st[S["age"]] <= 0.1
        assert math.isinf(r.status("COMPASS")[S["age"]])
        msg = r.subs["ENCODERS"].GetOutputPort("message").Eval(r.ctx(r.subs["ENCODERS"]))
        assert msg["ENC_L"] == 1234
    finally:
        r.close()


def test_every_rejection_reason_is_counted_and_value_kept():
    r = Rig(["ENCODERS", "COMPASS", "GYRO"]).build()
    try:
        good = frame("COMPASS", HEADING=90.0, T_MS=30000)
        r.send(good)
        r.sim.AdvanceTo(0.02)
        bad_dlc = can.Message(arbitration_id=0x130, is_extended_id=False, data=b"\x01\x02\x03")
        unknown = can.Message(arbitration_id=0x555, is_extended_id=False, data=b"\x00" * 8)
        out_of_range = can.Message(arbitration_id=0x130, is_extended_id=False,
                                   data=bytes([0xFF, 0xFF, 0x10, 0x04]))  # 655.35 deg
        dup = frame("COMPASS", HEADING=91.0, T_MS=30000)
        late = frame("COMPASS", HEADING=92.0, T_MS=29950)
        gyro_nan_range = frame("GYRO", RATE=20.0, T_MS=5)  # beyond +-6.3 rad/s
        r.send(bad_dlc, unknown, out_of_range, dup, late, gyro_nan_range)
        r.sim.AdvanceTo(0.05)
        st = r.status("COMPASS")
        assert st[S["count"]] == 1
        assert st[S["wrong_dlc"]] == 1
        assert st[S["out_of_range"]] == 1
        assert st[S["duplicate"]] == 1
        assert st[S["out_of_order"]] == 1
        assert r.status("GYRO")[S["out_of_range"]] == 1
        assert r.value("COMPASS")[0] == pytest.approx(90.0)
        assert r.link()[L["unknown_id"]] == 1
        # a sender restart (stamp jumps back > 2 s) is counted and accepted; a long gap too
        r.send(frame("COMPASS", HEADING=10.0, T_MS=3))
        r.sim.AdvanceTo(0.07)
        r.send(frame("COMPASS", HEADING=11.0, T_MS=10000))
        r.sim.AdvanceTo(0.09)
        st = r.status("COMPASS")
        assert st[S["restarts"]] == 1 and st[S["gaps"]] == 1 and st[S["count"]] == 3
        assert r.value("COMPASS")[0] == pytest.approx(11.0)
        # the stamp wraps at 65536 ms without a false out-of-order
        r.send(frame("GYRO", RATE=0.1, T_MS=65500), frame("GYRO", RATE=0.2, T_MS=14))
        r.sim.AdvanceTo(0.11)
        st = r.status("GYRO")
        assert st[S["count"]] == 2 and st[S["out_of_order"]] == 0
    finally:
        r.close()


def test_reader_errors_are_surfaced_not_lost():
    r = Rig(["ENCODERS"]).build()
    try:
        r.iface.bus.shutdown()          # the Notifier now reads a closed bus
        time.sleep(0.3)
        r.sim.AdvanceTo(0.02)
        n = r.link()[L["reader_errors"]]
        errs = r.iface.GetOutputPort("errors").Eval(r.ctx(r.iface))
        assert n >= 1 and len(errs) >= 1
        assert any("closed" in e.lower() or "error" in e.lower() for e in errs)
        r.sim.AdvanceTo(0.1)            # the diagram keeps running
    finally:
        r.close()


def test_watchdog_flags_silence_within_one_second_and_clears():
    r = Rig(["GYRO"], watchdog_timeout=0.5).build()
    try:
        t = 0.0
        for k in range(1, 5):            # 20 Hz traffic up to t = 0.2
            r.send(frame("GYRO", RATE=0.0, T_MS=50 * k))
            t += 0.05
            r.sim.AdvanceTo(t)
        assert r.link()[L["silent"]] == 0
        t_last = t
        flagged = None
        while t < t_last + 1.0:
            t += 0.005
            r.sim.AdvanceTo(t)
            if r.link()[L["silent"]] == 1:
                flagged = t
                break
        assert flagged is not None and flagged - t_last <= 1.0
        wd = r.iface.GetOutputPort("watchdog").Eval(r.ctx(r.iface))
        assert wd[0] == 1.0
        r.send(frame("GYRO", RATE=0.0, T_MS=5000))   # the link comes back
        r.sim.AdvanceTo(t + 0.02)
        st = r.link()
        assert st[L["silent"]] == 0 and st[L["silences"]] == 1
    finally:
        r.close()


@pytest.mark.parametrize("trigger", ["periodic", "per_step", "on_change", "forced"])
def test_publisher_triggers_and_clipping(trigger):
    ch = channel()
    rx = can.Bus(interface="virtual", channel=ch)
    b = DiagramBuilder()
    iface = b.AddSystem(CanInterface(can.Bus(interface="virtual", channel=ch)))
    pub = b.AddSystem(CanPublisher(iface, "MOTOR_CMD", signals=["PWM_L", "PWM_R"],
                                   constants={"PWM_AUX": 0, "MODE": 1}, trigger=trigger))
    src = b.AddSystem(ConstantVectorSource([150.0, -20.0]))   # 150 % is clipped to 100
    b.Connect(src.get_output_port(), pub.GetInputPort("value"))
    d = b.Build()
    sim = Simulator(d)
    sim.Initialize()
    try:
        sim.AdvanceTo(0.2)
        if trigger == "forced":
            d.ForcedPublish(sim.get_context())
        frames = []
        while (m := rx.recv(0.05)) is not None:
            frames.append(m)
        msg = DBC.get_message_by_name("MOTOR_CMD")
        dec = msg.decode(frames[-1].data, decode_choices=False)
        assert dec["PWM_L"] == 100 and dec["PWM_R"] == -20 and dec["MODE"] == 1
        n = len(frames)
        expected = {"periodic": (5, 5), "on_change": (1, 1), "forced": (1, 1)}
        if trigger in expected:
            assert expected[trigger][0] <= n <= expected[trigger][1]
        else:
            assert n >= 5
        assert pub.stats()["clipped"] == n
        assert iface.GetOutputPort("status").Eval(
            iface.GetMyContextFromRoot(sim.get_context()))[L["tx_frames"]] >= n - 1
    finally:
        iface.close()
        rx.shutdown()


def test_nxt_sensor_adapter_counts_to_velocities():
    r = Rig([])
    ports = add_nxt_can_sources(r.builder, r.iface)
    log_z = LogVectorOutput(ports["z_v"], r.builder)
    log_u = LogVectorOutput(ports["u"], r.builder)
    r.subs = ports["subs"]
    src = r.builder.AddSystem(ConstantVectorSource([0.0]))
    r.builder.Connect(src.get_output_port(), ports["request"])
    r.build()
    try:
        k = 2 * math.pi * 0.028 / 360
        for i in range(4):   # v_L = 0.1, v_R = 0.12 m/s; compass turns 2 deg per 50 ms clockwise
            cl = round(i * 0.1 * 0.05 / k)
            cr = round(i * 0.12 * 0.05 / k)
            r.send(frame("ENCODERS", ENC_L=cl, ENC_R=cr, T_MS=50 * i),
                   frame("COMPASS", HEADING=(359.0 + 2 * i) % 360, T_MS=50 * i),
                   frame("GYRO", RATE=0.4, T_MS=50 * i),
                   frame("ACCEL_1", AX=0.2, AY=0, AZ=9.8, T_MS=50 * i),
                   frame("ACCEL_2", AX=0.4, AY=0, AZ=9.8, T_MS=50 * i))
            r.sim.AdvanceTo(0.05 * i + 0.01)
        z = ports["sensors"].GetOutputPort("z_v").Eval(r.ctx(ports["sensors"]))
        v, w = 0.11, 0.02 / 0.148
        assert z[0] == pytest.approx(v, abs=0.01)
        assert z[1] == pytest.approx(w, abs=0.07)
        assert z[2] == pytest.approx(0.4)
        assert z[3] == pytest.approx(-math.radians(2) / 0.05, rel=1e-6)   # across 0/360
        u = ports["sensors"].GetOutputPort("u").Eval(r.ctx(ports["sensors"]))
        assert u[0] == pytest.approx(0.5 * 0.6)
        assert log_z.FindLog(r.sim.get_context()).data().shape[0] == 4
        assert log_u is not None
    finally:
        r.close()


def test_global_pose_link_request_and_reply():
    r = Rig([])
    ports = add_nxt_can_sources(r.builder, r.iface, robot_id=3)
    src = r.builder.AddSystem(ConstantVectorSource([1.0]))
    r.builder.Connect(src.get_output_port(), ports["request"])
    r.build()
    try:
        r.sim.AdvanceTo(0.03)
        req = r.peer.recv(0.5)
        assert req.arbitration_id == 0xC0 + 3
        seq = DBC.decode_message(0xC0, req.data)["REQ_SEQ"]
        r.send(frame("GLOBAL_POSE_REPLY", 3, X=1.25, Y=-0.5, THETA=0.3, REPLY_SEQ=seq),
               frame("GLOBAL_POSE_REPLY_META", 3, REPLY_SEQ=seq, N_SAT=9, T_CAM=0.05,
                     SIGMA_XY=0.1, SIGMA_THETA=0.01))
        r.sim.AdvanceTo(0.2)
        g = ports["global_reply"].Eval(ports["link"].GetMyContextFromRoot(r.sim.get_context()))
        G = dict(zip(GLOBAL_REPLY, g))
        assert G["seq"] == 1 and G["x"] == pytest.approx(1.25) and G["n_sat"] == 9
        assert G["T_cam"] == pytest.approx(0.05) and 0.03 <= G["T_ss"] <= 0.2
        assert G["R_xx"] == pytest.approx(0.01) and G["R_tt"] == pytest.approx(1e-4)
    finally:
        r.close()


@pytest.mark.parametrize("ext", ["asc", "blf"])
def test_record_then_replay_is_exact(tmp_path, ext):
    path = tmp_path / f"run.{ext}"
    names = ["ENCODERS", "GYRO"]

    def run(rig):
        logs = {n: LogVectorOutput(rig.subs[n].GetOutputPort("value"), rig.builder, 0.01)
                for n in names}
        st = LogVectorOutput(rig.subs["GYRO"].GetOutputPort("status"), rig.builder, 0.01)
        rig.build()
        return logs, st

    live = Rig(names, record=path)
    logs, st = run(live)
    try:
        rng = np.random.default_rng(1)
        for k in range(30):
            live.peer.send(frame("ENCODERS", ENC_L=3 * k, ENC_R=4 * k, T_MS=50 * k))
            live.peer.send(frame("GYRO", RATE=float(rng.normal(0, 0.5)), T_MS=50 * k))
            if k % 7 == 3:
                live.peer.send(frame("GYRO", RATE=0.0, T_MS=50 * k))  # duplicate
            time.sleep(0.004)
            live.sim.AdvanceTo(0.01 * (k + 1))
        live.sim.AdvanceTo(0.35)
        live_data = {n: logs[n].FindLog(live.sim.get_context()).data() for n in names}
        live_st = st.FindLog(live.sim.get_context()).data()
    finally:
        live.close()
    rep = Rig(names, replay=path)
    logs2, st2 = run(rep)
    rep.sim.AdvanceTo(0.35)
    for n in names:
        np.testing.assert_allclose(logs2[n].FindLog(rep.sim.get_context()).data(), live_data[n],
                                   rtol=0, atol=1e-12)
    rep_st = st2.FindLog(rep.sim.get_context()).data()
    np.testing.assert_array_equal(rep_st[[0, 2, 3, 4, 5]], live_st[[0, 2, 3, 4, 5]])
    assert live_st[S["duplicate"], -1] >= 1
    rep.close()
