"""MAVLink bridge over real loopback sockets (no mocks): GPS -> global_reply, bad bytes and CRCs,
no fix, duplicates, set-points, ODOMETRY round trip, watchdog, tlog record and exact replay."""
import math
import socket
import time

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

from evloc_drake.bridge.mavlink import (GLOBAL_REPLY, GPS_FIX, GPS_STATUS, MAV_LINK_STATUS,
                                        SETPOINT, GeoDatum, MavlinkGpsSubscriber,
                                        MavlinkHeartbeatPublisher, MavlinkInterface,
                                        MavlinkLocalPositionPublisher, MavlinkOdometryPublisher,
                                        MavlinkSetpointSubscriber, geodetic_to_local,
                                        local_to_geodetic, mavutil, pose_covariance_to_ned21)

DATUM = GeoDatum(41.38, 2.11, 10.0)
G = {k: i for i, k in enumerate(GLOBAL_REPLY)}
F = {k: i for i, k in enumerate(GPS_FIX)}
S = {k: i for i, k in enumerate(GPS_STATUS)}
L = {k: i for i, k in enumerate(MAV_LINK_STATUS)}
mav = mavutil.mavlink


def free_udp_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_geodesy_round_trip_and_scale():
    lat, lon, alt = local_to_geodetic(12.5, -30.25, 0.0, DATUM)
    x, y, z = geodetic_to_local(lat, lon, alt, DATUM)
    assert (x, y, z) == pytest.approx((12.5, -30.25, 0.0), abs=1e-6)
    x, _, _ = geodetic_to_local(41.38, 2.11 + 1e-5, 10.0, DATUM)   # 1e-5 deg of longitude
    assert x == pytest.approx(0.8357, abs=2e-3)
    rot = GeoDatum(41.38, 2.11, 10.0, yaw=math.pi / 2)
    x, y, _ = geodetic_to_local(*local_to_geodetic(1.0, 0.0, 0.0, DATUM), rot)  # 1 m east
    assert (x, y) == pytest.approx((0.0, -1.0), abs=1e-6)


def test_covariance_to_ned_layout():
    P = np.array([[0.04, 0.01, 0.002], [0.01, 0.09, 0.003], [0.002, 0.003, 0.01]])
    c = pose_covariance_to_ned21(P, GeoDatum(0, 0))
    assert len(c) == 21
    assert c[0] == pytest.approx(0.09) and c[6] == pytest.approx(0.04)  # var north, var east
    assert c[1] == pytest.approx(0.01) and c[20] == pytest.approx(0.01)  # cov(n,e), var yaw
    assert c[5] == pytest.approx(-0.003)                                 # cov(north, yaw)


class Rig:
    def __init__(self, request=None, record=None, replay=None, types=None, **kw):
        self.port = free_udp_port()
        b = DiagramBuilder()
        url = None if replay else f"udpin:127.0.0.1:{self.port}"
        self.iface = b.AddNamedSystem("mav", MavlinkInterface(url, record=record, replay=replay,
                                                              **kw))
        kw_gps = {"message_types": types} if types else {}
        self.gps = b.AddNamedSystem("gps", MavlinkGpsSubscriber(self.iface, DATUM, gps_delay=0.1,
                                                                **kw_gps))
        self.sp = b.AddNamedSystem("sp", MavlinkSetpointSubscriber(self.iface, DATUM))
        if request is not None:
            src = b.AddSystem(ConstantVectorSource([request]))
            b.Connect(src.get_output_port(), self.gps.GetInputPort("request"))
        self.builder = b
        self.peer = None if replay else mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{self.port}", source_system=42)

    def build(self):
        self.diagram = self.builder.Build()
        self.sim = Simulator(self.diagram)
        self.sim.Initialize()
        return self

    def out(self, sys, port):
        return sys.GetOutputPort(port).Eval(sys.GetMyContextFromRoot(self.sim.get_context()))

    def close(self):
        self.iface.close()
        if self.peer is not None:
            self.peer.close()


def lat_lon(x, y):
    lat, lon, _ = local_to_geodetic(x, y, 0.0, DATUM)
    return int(round(lat * 1e7)), int(round(lon * 1e7))


def send_gps(peer, kind, x, y, t_us, fix=3, nsat=9, hdop=1.2, yaw_cd=0):
    la, lo = lat_lon(x, y)
    if kind == "GPS_RAW_INT":
        peer.mav.gps_raw_int_send(t_us, fix, la, lo, 10000, int(hdop * 100), 65535, 0, 65535, nsat,
                                  yaw=yaw_cd)
    elif kind == "GPS_INPUT":
        peer.mav.gps_input_send(t_us, 0, mav.GPS_INPUT_IGNORE_FLAG_HORIZONTAL_ACCURACY, 0, 0, fix,
                                la, lo, 10.0, hdop, 1.0, 0, 0, 0, 0, 0, 0, nsat, yaw=yaw_cd)
    else:
        peer.mav.hil_gps_send(t_us, fix, la, lo, 10000, int(hdop * 100), 65535, 0, 0, 0, 0, 65535,
                              nsat, yaw=yaw_cd)


@pytest.mark.parametrize("kind", ["GPS_RAW_INT", "GPS_INPUT", "HIL_GPS"])
def test_gps_fix_to_global_reply(kind):
    r = Rig().build()
    try:
        send_gps(r.peer, kind, 3.0, -2.0, 1_000_000, nsat=7, hdop=2.0, yaw_cd=9000)  # facing east
        time.sleep(0.05)
        r.sim.AdvanceTo(0.05)
        g = r.out(r.gps, "global_reply")
        assert g[G["seq"]] == 1
        assert (g[G["x"]], g[G["y"]]) == pytest.approx((3.0, -2.0), abs=0.01)
        assert g[G["theta"]] == pytest.approx(0.0, abs=1e-6)
        assert g[G["n_sat"]] == 7 and g[G["T_cam"]] == pytest.approx(0.1)
        assert g[G["R_xx"]] == pytest.approx((2.0 * 1.5) ** 2)
        assert g[G["R_tt"]] == pytest.approx(0.05 ** 2)
        assert r.out(r.gps, "fix")[F["valid"]] == 1
    finally:
        r.close()


def test_gps_bad_inputs_counted_none_delivered():
    r = Rig().build()
    try:
        p = r.peer
        send_gps(p, "GPS_RAW_INT", 1.0, 1.0, 2_000_000)                      # good
        send_gps(p, "GPS_RAW_INT", 1.0, 1.0, 2_000_000)                      # duplicate time
        send_gps(p, "GPS_RAW_INT", 1.0, 1.0, 1_900_000)                      # out of order
        send_gps(p, "GPS_RAW_INT", 5.0, 5.0, 2_200_000, fix=1, nsat=0)       # no fix
        p.mav.gps_raw_int_send(2_300_000, 3, 1_000_000_000, 0, 0, 100, 100, 0, 0, 9)  # lat 100 deg
        m = p.mav.gps_raw_int_encode(2_400_000, 3, 0, 0, 0, 100, 100, 0, 0, 9)
        buf = bytearray(m.pack(p.mav))
        buf[-2] ^= 0x5A                                                       # bad CRC
        p.write(bytes(buf))
        p.write(b"\x00garbage-bytes\x13\x37")                                 # garbage
        time.sleep(0.1)
        r.sim.AdvanceTo(0.05)
        st = r.out(r.gps, "status")
        g = r.out(r.gps, "global_reply")
        link = r.out(r.iface, "status")
        assert g[G["seq"]] == 1 and g[G["x"]] == pytest.approx(1.0, abs=0.01)
        assert st[S["duplicate"]] == 1 and st[S["out_of_order"]] == 1
        assert st[S["no_fix"]] == 1 and st[S["out_of_range"]] == 1
        assert r.out(r.gps, "fix")[F["valid"]] == 0
        assert link[L["bad_crc"]] == 1 and link[L["garbage_bytes"]] >= 10
        # receiver restart: its clock jumps back by more than 2 s
        send_gps(p, "GPS_RAW_INT", 2.0, 2.0, 10_000)
        time.sleep(0.05)
        r.sim.AdvanceTo(0.1)
        st = r.out(r.gps, "status")
        assert st[S["restarts"]] == 1 and r.out(r.gps, "global_reply")[G["seq"]] == 2
    finally:
        r.close()


def test_request_gating_and_round_trip_time():
    r = Rig(request=0.0).build()
    try:
        send_gps(r.peer, "GPS_INPUT", 1.0, 2.0, 1_000_000)
        time.sleep(0.05)
        r.sim.AdvanceTo(0.05)
        assert r.out(r.gps, "global_reply")[G["seq"]] == 0
        assert r.out(r.gps, "status")[S["not_requested"]] == 1
    finally:
        r.close()


def test_a_streamed_fix_is_aged_by_the_receiver_latency_not_by_the_wait_for_it():
    """The request stays up for 4 s without a fix (an outage): the fix that then comes is gps_delay (0.1 s)
    old, so T_cam = T_ss = 0.1 and (8.1)'s / the history's age is 0.1 s. With T_ss = the time since the
    request rose (the old stamp) the age would be ~2 s: beyond the default history's horizon, every later
    fix was refused as too old while the request stayed up (10 s without a correction in a 60-s demo)."""
    from evloc_drake.estimation.global_fusion import GlobalReply
    from evloc_drake.systems.ports import REPLY
    r = Rig(request=1.0).build()
    try:
        r.sim.AdvanceTo(4.0)
        send_gps(r.peer, "GPS_INPUT", 1.0, 2.0, 5_000_000)
        time.sleep(0.05)
        r.sim.AdvanceTo(4.05)
        g = r.out(r.gps, "global_reply")
        assert g[G["seq"]] == 1
        assert g[G["T_cam"]] == pytest.approx(0.1) and g[G["T_ss"]] == pytest.approx(0.1)
        assert g[G["t_capture"]] == pytest.approx(g[G["t_reply"]] - 0.1)
        z = g[[REPLY.x, REPLY.y, REPLY.theta]]
        rep = GlobalReply(z, g[[REPLY.R_xx, REPLY.R_yy, REPLY.R_tt]], (g[REPLY.vx_e], g[REPLY.vy_e]),
                          (g[REPLY.x_ev], g[REPLY.y_ev]), g[REPLY.T_cam], g[REPLY.T_ss], g[REPLY.t_reply],
                          g[REPLY.t_capture], g[REPLY.T_age], g[REPLY.T_hold])
        assert rep.age_estimate() == pytest.approx(0.1)
    finally:
        r.close()


def test_setpoints_position_and_body_velocity():
    r = Rig().build()
    try:
        p = r.peer
        p.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED,
                                                 0b110111111000, 2.0, 1.0, 0, 0, 0, 0, 0, 0, 0,
                                                 0, 0)          # north 2, east 1
        p.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_BODY_NED,
                                                 0b010111000111, 0, 0, 0, 0.15, 0, 0, 0, 0, 0,
                                                 0, 0.3)        # 0.15 m/s, 0.3 rad/s clockwise
        p.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_GLOBAL, 0, 0, 0, 0, 0, 0,
                                                 0, 0, 0, 0, 0, 0)  # unsupported frame
        time.sleep(0.05)
        r.sim.AdvanceTo(0.05)
        sp = dict(zip(SETPOINT, r.out(r.sp, "setpoint")))
        assert sp["count"] == 2 and sp["rejected"] == 1
        assert (sp["x"], sp["y"]) == pytest.approx((1.0, 2.0))
        assert (sp["v"], sp["w"]) == pytest.approx((0.15, -0.3))
    finally:
        r.close()


def test_publishers_reach_a_peer_over_tcp():
    port = free_tcp_port()
    server = mavutil.mavlink_connection(f"tcpin:127.0.0.1:{port}", source_system=200)
    b = DiagramBuilder()
    iface = b.AddSystem(MavlinkInterface(f"tcp:127.0.0.1:{port}"))
    odo = b.AddSystem(MavlinkOdometryPublisher(iface, DATUM, period=0.05))
    lp = b.AddSystem(MavlinkLocalPositionPublisher(iface, DATUM, period=0.05))
    b.AddSystem(MavlinkHeartbeatPublisher(iface, period=0.5))
    pose = b.AddSystem(ConstantVectorSource([1.0, 2.0, 0.5]))
    cov = b.AddSystem(ConstantVectorSource(np.diag([0.04, 0.09, 0.01]).ravel()))
    b.Connect(pose.get_output_port(), odo.GetInputPort("pose"))
    b.Connect(cov.get_output_port(), odo.GetInputPort("pose_covariance"))
    b.Connect(pose.get_output_port(), lp.GetInputPort("pose"))
    sim = Simulator(b.Build())
    try:
        sim.Initialize()
        sim.set_target_realtime_rate(1.0)
        sim.AdvanceTo(0.5)
        seen = {}
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and len(seen) < 3:
            m = server.recv_match(type=["ODOMETRY", "LOCAL_POSITION_NED", "HEARTBEAT"],
                                  blocking=True, timeout=0.2)
            if m is not None:
                seen[m.get_type()] = m
        o = seen["ODOMETRY"]
        assert (o.x, o.y) == pytest.approx((2.0, 1.0), abs=1e-5)   # north = y_W, east = x_W
        assert o.pose_covariance[0] == pytest.approx(0.09) and o.pose_covariance[6] == pytest.approx(0.04)
        assert 2 * math.atan2(o.q[3], o.q[0]) == pytest.approx(math.pi / 2 - 0.5, abs=1e-6)
        assert seen["LOCAL_POSITION_NED"].x == pytest.approx(2.0)
        assert seen["HEARTBEAT"].type == mav.MAV_TYPE_GROUND_ROVER
        assert odo.counts["sent"] >= 9
    finally:
        iface.close()
        server.close()


def test_watchdog_and_link_back():
    r = Rig(watchdog_timeout=0.5).build()
    try:
        for k in range(4):
            r.peer.mav.heartbeat_send(mav.MAV_TYPE_GPS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            time.sleep(0.02)
            r.sim.AdvanceTo(0.05 * (k + 1))
        t_last = 0.2
        t = t_last
        while r.out(r.iface, "watchdog")[0] == 0 and t < 2.0:
            t += 0.01
            r.sim.AdvanceTo(t)
        assert t - t_last <= 1.0
        r.peer.mav.heartbeat_send(mav.MAV_TYPE_GPS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        time.sleep(0.05)
        r.sim.AdvanceTo(t + 0.02)
        st = r.out(r.iface, "status")
        assert st[L["silent"]] == 0 and st[L["silences"]] == 1
    finally:
        r.close()


def test_tlog_record_and_exact_replay(tmp_path):
    path = tmp_path / "gps.tlog"
    live = Rig(record=path)
    log = LogVectorOutput(live.gps.GetOutputPort("global_reply"), live.builder, 0.01)
    live.build()
    rng = np.random.default_rng(3)
    try:
        for k in range(25):
            x, y = rng.normal(size=2)
            send_gps(live.peer, ["GPS_RAW_INT", "GPS_INPUT", "HIL_GPS"][k % 3], x, y,
                     1_000_000 + 100_000 * k, nsat=int(rng.integers(4, 12)))
            time.sleep(0.003)
            live.sim.AdvanceTo(0.01 * (k + 1))
        live.sim.AdvanceTo(0.3)
        live_data = log.FindLog(live.sim.get_context()).data()
    finally:
        live.close()
    assert live_data[G["seq"], -1] >= 20
    rep = Rig(replay=path)
    log2 = LogVectorOutput(rep.gps.GetOutputPort("global_reply"), rep.builder, 0.01)
    rep.build()
    rep.sim.AdvanceTo(0.3)
    np.testing.assert_allclose(log2.FindLog(rep.sim.get_context()).data(), live_data, rtol=0,
                               atol=1e-9)
    rep.close()


def test_only_network_endpoints():
    with pytest.raises(ValueError):
        MavlinkInterface("/dev/ttyACM0")
    with pytest.raises(ValueError):
        MavlinkInterface("mcast:")
