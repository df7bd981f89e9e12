"""Several robots over the bridge (issue 12 item 9): the UDP link, the arena frames, the encoder odometry,
and across processes: N NXT emulators, the arena and N bridge processes exchanging the 79-byte messages
over UDP on 127.0.0.1, compared with the simulation of the same diagram and seed."""
import math
import socket
import textwrap

import numpy as np
import pytest

from evloc_drake.bridge import coop_link as cl
from evloc_drake.bridge.coop_bridge import EncoderOdometry
from evloc_drake.bridge.demo import free_port
from evloc_drake.estimation import messages as mg
from evloc_drake.models.params import DIFFERENTIAL_NXT
from evloc_drake.validation import ConfigError


def _msg(sender, receiver, seq=1):
    return mg.encode(mg.CoopMessage(mg.REQUEST, sender, receiver, seq, 1.0, np.array([1.0, 2.0, 0.1]),
                                    np.eye(3) * 1e-2, np.zeros(3), math.nan, math.nan, 0.0))


def test_peer_table_parse_and_errors():
    t = cl.PeerTable.parse("0=40001,1=40002,2=40003")
    assert t.address(1) == ("127.0.0.1", 40002) and t.by_port[40003] == 2
    assert cl.PeerTable.parse(t.text()).ports == t.ports
    for bad in ("0:40001", "a=1", "0=0", "0=70000"):
        with pytest.raises(ConfigError, match="--peers"):
            cl.PeerTable.parse(bad)


def test_udp_link_carries_messages_and_counts_refusals():
    p0, p1 = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    while p1 == p0:
        p1 = free_port(socket.SOCK_DGRAM)
    peers = cl.PeerTable({0: p0, 1: p1})
    a, b = cl.CoopUdpLink(0, p0, peers), cl.CoopUdpLink(1, p1, peers)
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        raw = _msg(0, 1)
        assert len(raw) == 79
        a.send(1, mg.REQUEST, raw)
        a.send(1, mg.REQUEST, _msg(0, 1, 2))
        stranger.sendto(raw, ("127.0.0.1", p1))              # not in the peer table
        a.sock.sendto(b"\x00" * 10, ("127.0.0.1", p1))      # wrong size
        inbox = []
        for _ in range(100):
            inbox += b.receive()
            if len(inbox) == 2 and sum(b.counts.refused.values()) == 2:
                break
            import time
            time.sleep(0.01)
        assert [(s, r) for s, r, _ in inbox] == [(0, 1), (0, 1)]
        assert inbox[0][2] == raw
        assert b.counts.received == 2 and b.counts.bytes_received == 158
        assert b.counts.refused == {"size": 1, "unknown_peer": 1}
        assert a.counts.sent == 2 and a.counts.sent_by_kind["request"] == 2 and a.counts.bytes_sent == 158
        assert a.counts.as_dict()["messages"] == 2
        assert [e[2] for e in b.entries] == [1, 1] and b.entries[0][3:] == (0, mg.REQUEST, 79)
        assert [e[2] for e in a.entries] == [0, 0] and a.entries[1][3] == 1
    finally:
        a.close(), b.close(), stranger.close()


def test_udp_link_keeps_the_diagrams_latency():
    """A message stamped 1.0 s with latency 0.02 s is given at the receiver's first cycle at or after
    1.02 s (the 1.05-s one), as the simulation's Network delivers it; before that it is held, not lost."""
    import time
    p0, p1 = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    while p1 == p0:
        p1 = free_port(socket.SOCK_DGRAM)
    peers = cl.PeerTable({0: p0, 1: p1})
    a, b = cl.CoopUdpLink(0, p0, peers), cl.CoopUdpLink(1, p1, peers, latency=0.02)
    try:
        a.send(1, mg.REQUEST, _msg(0, 1), 1.0)            # _msg stamps 1.0 s
        time.sleep(0.05)
        assert b.receive(1.0) == [] and len(b.held) == 1 and b.counts.received == 0
        got = b.receive(1.05)
        assert len(got) == 1 and b.held == [] and b.counts.received == 1
        assert b.entries == [(1.05, 1, 1, 0, mg.REQUEST, 79)]
    finally:
        a.close(), b.close()


def test_udp_link_loss_fault_drops_but_counts_sent():
    p = free_port(socket.SOCK_DGRAM)
    link = cl.CoopUdpLink(0, p, cl.PeerTable({0: p, 1: free_port(socket.SOCK_DGRAM)}), loss=1.0)
    try:
        for k in range(5):
            link.send(1, mg.REPLY, _msg(0, 1, k + 1))
        assert link.counts.sent == 5 and link.counts.dropped_fault == 5
    finally:
        link.close()


def test_bind_in_use_is_one_line_error():
    p = free_port(socket.SOCK_DGRAM)
    s = cl.bind_udp(p, "first")
    try:
        with pytest.raises(ConfigError, match=f"udp 127.0.0.1:{p}: already in use"):
            cl.bind_udp(p, "second")
    finally:
        s.close()


def test_arena_frame_round_trip():
    st = cl.arena_struct(3)
    raw = cl.pack_arena(st, 2, 7, 0.35, [1, 2, 0.5, 0.15, -0.1], [0.8, math.nan, math.nan],
                        [0.1, math.nan, math.nan], [30.0, 31.0])
    f = cl.unpack_arena(st, 3, 2, raw)
    assert f.k == 7 and f.t == 0.35
    np.testing.assert_array_equal(f.state, [1, 2, 0.5, 0.15, -0.1])
    assert f.rho[0] == 0.8 and np.isnan(f.rho[1]) and f.phi[0] == 0.1
    np.testing.assert_array_equal(f.pwm, [30, 31])
    assert cl.unpack_arena(st, 3, 1, raw) is None          # another robot's frame
    assert cl.unpack_arena(st, 3, 2, raw[:-1]) is None


def test_truth_datagram_is_exact():
    """The bricks' truth reaches the arena bit for bit: a heading of exactly 0 stays 0 (MAVLink's float32
    ATTITUDE gave -4.4e-8 rad, and LinearBehaviour turned such a robot the other way at a goal straight
    behind it: e = pi wraps to -pi)."""
    from evloc_drake.models import group as gm
    state = [10.365, 6.0, 0.0, 0.15000000000000002, 0.0]
    r, k, t, x = cl.unpack_truth(cl.pack_truth(3, 1184, 59.2, state))
    assert (r, k, t) == (3, 1184, 59.2) and x.tolist() == state
    assert cl.unpack_truth(cl.pack_truth(3, 1, 0.0, state)[:-1]) is None
    assert cl.unpack_truth(b"\0" * cl.TRUTH.size) is None                   # wrong magic
    beh = gm.LinearBehaviour(np.array([[1.5, 6.0]]), np.array([[10.5, 6.0]]), np.array([0.15]))
    X = np.array([[10.40, 6.0, 0.0, 0.15, 0.0]])                            # at the goal: turn round
    w_exact = beh.command(X, np.array([True]))[1][0]
    X32 = X.copy()
    X32[0, 2] = math.atan2(math.cos(np.float32(math.pi / 2)), math.sin(np.float32(math.pi / 2)))
    assert X32[0, 2] == pytest.approx(-4.37e-8, rel=1e-2)
    assert w_exact == pytest.approx(1.2) and beh.command(X32, np.array([True]))[1][0] == pytest.approx(-1.2)


def test_link_silence_hand_computed():
    """Silent 0.3 s after the last ENCODERS frame (the start counts as one), once per silence."""
    from evloc_drake.bridge.coop_bridge import LinkSilence
    w = LinkSilence(0.3)
    assert [w.update(t, got) for t, got in [(10.0, False), (10.25, False), (10.35, False), (10.4, False),
                                             (10.45, True), (10.7, False), (10.8, False), (10.9, True)]] == \
        [False, False, True, True, False, False, True, False]
    assert w.silences == 2 and not w.silent


def test_coop_status_line_names_the_silent_robots(tmp_path):
    """The live line of the group from the bridges' status files: the slowest robot's time, sums, the
    mean error, and the robots whose brick is silent by name."""
    import json
    from evloc_drake.bridge.coop_demo import _status, status_line
    files = [dict(t=12.0, messages=10, error=0.1, updates=2, missed=0, silent=False, silences=0),
             dict(t=11.9, messages=4, error=0.3, updates=1, missed=1, silent=True, silences=1),
             dict(t=12.0, messages=6, error=0.2, updates=0, missed=0, silent=True, silences=2)]
    for i, d in enumerate(files):
        (tmp_path / f"robot_{i}").mkdir()
        (tmp_path / f"robot_{i}" / "status.json").write_text(json.dumps(d))
    st = _status(tmp_path, 3)
    assert st == dict(t=11.9, messages=20, error=pytest.approx(0.2), updates=3, missed=1, silences=3,
                      silent=[1, 2])
    line = status_line(st, 120.0, 0.99)
    assert line.startswith("t   11.9/120 s  rate 0.99x  messages    20  mean error 0.200 m  corrections    3")
    assert "CAN SILENT R2,R3  silences 3  missed deadlines 1" in line
    st["silent"] = []
    assert "CAN ok" in status_line(st, 120.0, 1.0)


def test_encoder_odometry_hand_computed():
    """10 counts left, 20 right over 50 ms: v_L = 10 * 2pi/360 * 0.028 / 0.05 = 0.09774 m/s,
    v_R = 0.19548, v = 0.14661, w = 0.09774 / 0.148 = 0.66041 rad/s."""
    o = EncoderOdometry(DIFFERENTIAL_NXT, 0.05)
    o.frame(100, 200, 65530)
    np.testing.assert_array_equal(o.vw, [0.0, 0.0])        # the first frame only sets the reference
    o.frame(110, 220, 44)                                   # T_MS wraps at 65536
    vl = 10 * 2 * math.pi / 360 * 0.028 / 0.05
    assert o.vw[0] == pytest.approx(1.5 * vl, rel=1e-12)
    assert o.vw[1] == pytest.approx(vl / 0.148, rel=1e-12)
    o.frame(110 + 500, 220, 94)                             # 500 counts in 50 ms: refused, speeds kept
    assert o.refused == 1 and o.vw[0] == pytest.approx(1.5 * vl)


def test_pwm_quantiser_keeps_the_mean_hand_computed():
    """33.3 % asked three times: 33, 34, 33 sent (carried error 0.3, -0.4, -0.1), sum 100 = 99.9 + 0.1;
    over 1000 steps the sums differ by the carried error only (at most half a percent)."""
    from evloc_drake.bridge.nxt import PwmQuantiser
    q = PwmQuantiser(2)
    sent = [q([33.3, -33.3]) for _ in range(3)]
    np.testing.assert_array_equal(np.array(sent)[:, 0], [33, 34, 33])
    np.testing.assert_array_equal(np.array(sent)[:, 1], [-33, -34, -33])
    assert q.error == pytest.approx([-0.1, 0.1])
    asked = 20.0 + 60.0 * np.random.default_rng(3).random((1000, 2))
    q = PwmQuantiser(2)
    total = np.sum([q(v) for v in asked], axis=0)
    np.testing.assert_allclose(total, asked.sum(axis=0) - q.error, atol=1e-9)    # sent = asked - carried
    assert np.all(np.abs(q.error) <= 0.5)
    assert np.abs(np.round(asked).sum(axis=0) - asked.sum(axis=0)).max() > 5.0   # what rounding loses
    assert np.all(q([150.0, -150.0]) == [100, -100])               # saturated, as the DBC's range


def _group_plant_states(spec, K):
    """The simulation's ``GroupPlant`` alone: true states (K, N, 5) at t_k = k Ts."""
    from pydrake.systems.analysis import Simulator

    from evloc_drake.systems.group import GroupPlant
    plant = GroupPlant(spec)
    sim = Simulator(plant)
    port, ctx = plant.GetOutputPort("state"), sim.get_context()
    out = []
    for k in range(K):
        sim.AdvanceTo(k * spec.Ts)
        out.append(port.Eval(ctx).reshape(spec.N, 5).copy())
    return np.array(out)


def _lockstep_chain(spec, K, *, brick="group", rounding="feedback", late=0):
    """The coop demo's chain in one process, in its lock-step order: the arena's law (coop_world.ArenaLaw)
    on the bricks' states of sample k, the bridge's whole-percent MOTOR_CMD, the bricks' step to k + 1.
    The injected bugs: ``brick="zoh"`` the free-running emulator's motor ((3.54) ZOH, 5 sub-steps, its gain
    scaled to GroupPlant's as the arena used to), ``rounding="round"`` plain rounding, ``late=1`` the
    command of cycle k - 1 applied on the step from k."""
    from evloc_drake.bridge.coop_world import ArenaLaw
    from evloc_drake.bridge.nxt import PwmQuantiser
    from evloc_drake.hil.devices.nxt import Differential, GroupRobot
    from evloc_drake.models import group as gm
    from evloc_drake.models.params import NXT_MOTOR
    N, Ts = spec.N, float(spec.Ts)
    walls = (spec.arena, spec.braitenberg.get("body_radius", 0.15))
    bricks = [GroupRobot(spec.x0[i], walls) if brick == "group" else Differential(spec.x0[i]) for i in range(N)]
    law = ArenaLaw(spec)
    q = [PwmQuantiser(2) for _ in range(N)]
    gain = 1.0 if brick == "group" else gm.wheel_speed_gain(Ts, NXT_MOTOR) / NXT_MOTOR.K
    held = [np.zeros((N, 2))] * late
    out = []
    for k in range(K):
        X = np.array([np.r_[b.pose, b.v, b.w] for b in bricks])
        out.append(X)
        _, _, V = law.tick(k, X)
        V = np.clip(V * gain, -100.0, 100.0)
        sent = np.array([q[i](V[i]) if rounding == "feedback" else np.round(V[i]) for i in range(N)], float)
        held.append(sent)
        cmd = held.pop(0)
        for i, b in enumerate(bricks):
            if brick == "group":
                b.step(cmd[i, 0], cmd[i, 1], 0.0, Ts)
            else:
                for _ in range(5):
                    b.step(cmd[i, 0], cmd[i, 1], 0.0, Ts / 5)
    return np.array(out)


def test_lockstep_bricks_follow_the_group_plant(coop5_spec):
    """The cause of the coop demo's paths being 1-10 cm off the simulation's (and its messages 109-119 % of
    the pure simulation's): the emulated motor was the (3.54) ZOH where GroupPlant steps (3.57) / (3.24),
    a command acted 1-3 periods after the state it came from, and MOTOR_CMD's whole percent was rounded (a
    bias of up to 1 % of the wheel speed). The chain as the demo now runs it (GroupRobot bricks, the
    command of sample k on the step from k, whole percent by error feedback) stays within 0.5 mm of
    GroupPlant over 30 s of coop5_linear; each old behaviour, injected alone, is 4 mm or more off (and grows
    with time: 2-10 cm in 120 s)."""
    K = 600
    ref = _group_plant_states(coop5_spec, K)

    def dev(**kw):
        X = _lockstep_chain(coop5_spec, K, **kw)
        return np.hypot(*(X[:, :, :2] - ref[:, :, :2]).transpose(2, 0, 1))
    d = dev()
    assert d.max() < 5e-4, d.max()
    for bug in (dict(rounding="round"), dict(late=1), dict(brick="zoh")):
        assert dev(**bug).max() > 3e-3, bug


COOP3 = textwrap.dedent("""\
    kind: coop
    title: "3 robots crossing within D_r (test)"
    scenario:
      name: coop3_test
      duration: 20.0
      Ts: 0.05
      seed: 1
      arena: 6.0
      detection_range: 1.5
      log_period: 0.1
      behaviour: {kind: linear, speed: 0.15}
      noise: {a_v: 0.2, b_v: 0.01, a_w: 0.1, b_w: 0.035, sigma_rho: 0.05, sigma_phi: 0.02}
      network: {comm_range: 3.0, latency: 0.02, loss: 0.0, reply_timeout: 0.5, max_age: 1.0}
      coop: {method: tcla, fusion: kf, ra_lim: 3.73, robot_area: 0.9136}
      robots:
        - {x0: [1.0, 3.0, 0.0], goal: [5.0, 3.0], speed: 0.15, advanced: true}
        - {x0: [4.0, 2.0, 3.14159], goal: [1.0, 2.0], speed: 0.15}
        - {x0: [1.5, 4.0, 0.0], goal: [5.0, 4.0], speed: 0.15}
    """)


@pytest.fixture(scope="module")
def coop3(tmp_path_factory):
    d = tmp_path_factory.mktemp("coop3")
    path = d / "coop3.yaml"
    path.write_text(COOP3)
    return path


@pytest.fixture(scope="module")
def coop5_spec():
    from evloc_drake.bridge.coop_world import load_spec
    from evloc_drake.cli import diagram_path
    return load_spec(diagram_path("coop5_linear.yaml"), [])[1]


def _demo(path, out, **kw):
    from evloc_drake.bridge.coop_demo import run_coop_demo
    return run_coop_demo(path, duration=12.0, out=out, startup=90.0, **kw)


def test_three_robots_over_udp_match_the_simulation(coop3, tmp_path, capsys):
    """Across processes: every robot's messages cross UDP; the total (sent + received) is within 10 % of
    the paired simulation's (the simulation's estimators and network on the bridges' realised inputs) and
    of the pure simulation's (TCLA: every step, every neighbour in D_r, so the count is the encounters'
    length); the limited robots' mean error stays within 3x the simulation's + 2 cm."""
    s = _demo(coop3, tmp_path / "ok")
    assert s["robots"] == 3 and s["duration_s"] == pytest.approx(12.0)
    err = capsys.readouterr().err
    assert "rate" not in err and "CAN ok" not in err        # no live line: stdout is not a terminal
    assert all(b["can_silences"] == 0 for b in s["bridges"])
    assert s["sim_messages"] > 500
    assert all(r["received"] > 0 and r["sent"] > 0 for r in s["per_robot"])
    assert s["udp_messages_received"] == sum(r["received"] for r in s["per_robot"])
    assert abs(s["message_ratio"] - 1.0) <= 0.10 and s["messages_within_10pct"]
    assert abs(s["pure_message_ratio"] - 1.0) <= 0.10 and s["messages_within_10pct_of_pure_sim"]
    assert s["mean_error_m"] <= 3 * s["sim_mean_error_m"] + 0.02
    assert s["mean_error_m"] <= 3 * s["pure_sim_mean_error_m"] + 0.02
    assert s["global_corrections"] > 0
    # the bricks run GroupPlant's robot in lock-step with the bridges: the paths are the simulation's (before:
    # a command acted 1-3 periods late on the ZOH motor, rounded to whole percent, and every robot was
    # 1.5-2.5 cm behind its simulated self from 0.5 s on)
    assert s["late_commands"] is not None and s["late_commands"] <= 0.02 * s["cycles"]
    assert s["stale_truth"] is not None and s["stale_truth"] <= 0.02 * s["cycles"]
    assert s["path_vs_pure_sim"]["p95_m"] < 3e-3, s["path_vs_pure_sim"]
    assert (tmp_path / "ok" / "hil_summary.json").exists()
    _replays_exactly(tmp_path / "ok", coop3, tmp_path, capsys)


def _replays_exactly(out, coop3, tmp_path, capsys):
    """``evloc hil replay --record DIR`` of the coop run: every robot's agent, stepped on its recorded
    inputs and messages, gives the recorded estimates and covariances exactly and sends the recorded
    messages byte for byte; another diagram setting is refused (exit 2, one line); the recorded messages
    altered by one byte each (the injected bug) make the replay differ."""
    import json
    import shutil

    from evloc_drake.cli import main
    capsys.readouterr()
    assert main(["hil", "replay", "--record", str(out), "--out", str(tmp_path / "rp")]) == 0
    so = capsys.readouterr().out
    assert "exactly" in so, so
    r = json.loads((tmp_path / "rp" / "hil_replay_summary.json").read_text())
    assert r["robots"] == 3 and r["max_abs_diff_vs_recorded"] == 0.0 and r["messages_differ"] == 0
    assert all(x["sent"] == x["recorded_sent"] > 0 and x["received"] > 0 for x in r["per_robot"])
    assert main(["hil", "replay", "--record", str(out), "--set", "coop.ra_lim=1.0", "--out", str(tmp_path / "rp")]) == 2
    err = capsys.readouterr().err
    assert "coop.ra_lim" in err and len(err.strip().splitlines()) == 1
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    f = bad / "robot_1" / "coop_bridge.npz"
    z = dict(np.load(f))
    z["inbox_raw"][:, 24] ^= 0x40                          # a high mantissa byte of each message's pose x
    np.savez(f, **z)
    assert main(["hil", "replay", "--record", str(bad), "--out", str(tmp_path / "rpb")]) == 0
    r = json.loads((tmp_path / "rpb" / "hil_replay_summary.json").read_text())
    assert r["max_abs_diff_vs_recorded"] > 1e-6 or r["messages_differ"] > 0


def test_dropped_udp_fails_the_comparison(coop3, tmp_path):
    """The injected bug: every outgoing datagram dropped. Nothing is received, no request is answered,
    and the message count falls far outside the band (so the test above can fail)."""
    s = _demo(coop3, tmp_path / "lost", udp_loss=1.0)
    assert s["udp_messages_received"] == 0
    assert s["global_corrections"] == 0
    assert not s["messages_within_10pct"] and s["message_ratio"] < 0.6
    assert s["sim_messages"] > 500            # the paired simulation, on the same inputs, exchanged


def test_coop_demo_refuses_single_robot_flags(coop3):
    import argparse
    from evloc_drake.bridge.coop_demo import main
    with pytest.raises(ConfigError, match="--x0 and --setpoints"):
        main(argparse.Namespace(set=[], duration=1.0, out="x", x0=[0, 0, 0], setpoints=False), coop3)


def test_sigint_stops_every_process_and_writes_the_summary(coop3, tmp_path, interrupt_demo):
    """Ctrl-C on ``evloc hil demo COOP``: the bridges write their results, every child process is gone, the
    table and hil_summary.json are made from what ran."""
    import json
    import os
    out = tmp_path / "demo"
    rc, so, se = interrupt_demo([coop3, "--duration", "120", "--out", out], out / "robot_2" / "status.json",
                                settle=3.0, stop_timeout=120)
    assert rc == 0, se[-3000:]
    s = json.loads((out / "hil_summary.json").read_text())
    assert s["stopped_by"] == "SIGINT"
    assert 2.0 < s["duration_s"] < 60.0
    assert len(s["pids"]) == 3 * 3 + 1          # 3 CAN servers, 3 NXT, 3 bridges, the arena
    for pid in s["pids"].values():
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert all(b["stopped_by_signal"] for b in s["bridges"])
    assert "G_R" in so and "messages:" in so


@pytest.mark.parametrize("method", ["ecla", "tcla"])
def test_robot_agents_reproduce_the_group_simulation(coop3, method):
    """The decomposition the bridges rely on: N RobotAgents (one robot's rows of CooperativeEstimators
    each), fed the simulation's own inputs and passing each other the messages with the Network's delivery
    rule (due at stamp + latency), give the group simulation's estimates and covariances to 1e-9, and the
    same messages."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import LogVectorOutput

    from evloc_drake.bridge.coop_bridge import RobotAgent
    from evloc_drake.bridge.coop_demo import load_coop
    from evloc_drake.scenarios.coop import make_spec
    from evloc_drake.scenarios.coop.diagram import add_group_estimation
    from evloc_drake.systems.group import GroupPlant
    sc = load_coop(coop3, [f"coop.method={method}", "coop.ra_lim=0.2"])
    spec = make_spec(sc)
    N, Ts, K = spec.N, spec.Ts, 600
    b = DiagramBuilder()
    plant = b.AddSystem(GroupPlant(spec))
    est, net = add_group_estimation(b, spec, plant)
    logs = {n: LogVectorOutput(plant.GetOutputPort(n), b, Ts) for n in ("state", "odometry", "detections")}
    logs["estimate"] = LogVectorOutput(est.GetOutputPort("estimate"), b, Ts)
    logs["covariance"] = LogVectorOutput(est.GetOutputPort("covariance"), b, Ts)
    d = b.Build()
    sim = Simulator(d)
    sim.Initialize()
    sim.AdvanceTo((K - 0.5) * Ts)
    ctx = sim.get_context()
    L = {n: lg.FindLog(ctx).data().T for n, lg in logs.items()}
    sim_log = net.message_log(net.GetMyContextFromRoot(ctx))
    agents = [RobotAgent(spec, r) for r in range(N)]
    queue, sent = [], 0
    for k in range(K):
        t = k * Ts
        X, odo = L["state"][k].reshape(N, 5), L["odometry"][k].reshape(N, 2)
        det = L["detections"][k]
        rho, phi = det[:N * N].reshape(N, N), det[N * N:].reshape(N, N)
        due = sorted((q for q in queue if q[0] <= t + 1e-9), key=lambda q: q[0])
        queue = [q for q in queue if q[0] > t + 1e-9]
        out = []
        for r, ag in enumerate(agents):
            x, P = ag.estimate()
            np.testing.assert_allclose(x, L["estimate"][k][3 * r:3 * r + 3], atol=1e-9, err_msg=f"k {k} r {r}")
            np.testing.assert_allclose(P.ravel(), L["covariance"][k][9 * r:9 * r + 9], atol=1e-12)
            inbox = [(s, rcv, raw) for (_, s, rcv, raw) in due if rcv == r]
            out += [(t + spec.latency, r, rcv, raw) for (rcv, _, raw) in ag.step(k, X[r], odo[r], rho[r], phi[r], inbox)]
        sent += len(out) if k < K - 1 else 0      # the Network logs a message at the step after it was sent
        queue += out
    assert sent == sum(sim_log.sent.values()) > 10


@pytest.mark.parametrize("method", ["ecla", "tcla"])
def test_paired_simulation_replays_a_simulation_exactly(coop3, method):
    """The known answer of the paired simulation: fed a pure simulation's own inputs (GroupPlant's state,
    odometry and detections logged every Ts), it gives back that simulation's messages per robot, its
    corrections and its estimates and covariances (run_coop, logged every log_period), exactly. Fed the
    same inputs one cycle late, it does not (so the check can fail)."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import LogVectorOutput

    from evloc_drake.bridge.coop_demo import load_coop
    from evloc_drake.bridge.coop_paired import paired_simulation
    from evloc_drake.scenarios.coop import make_spec, run_coop
    from evloc_drake.scenarios.coop.diagram import add_group_estimation
    from evloc_drake.systems.group import GroupPlant
    sc = load_coop(coop3, [f"coop.method={method}", "coop.ra_lim=0.2", "duration=15.0"])
    spec = make_spec(sc)
    N, Ts, K = spec.N, spec.Ts, 300
    b = DiagramBuilder()
    plant = b.AddSystem(GroupPlant(spec))
    est, net = add_group_estimation(b, spec, plant)
    logs = {n: LogVectorOutput(plant.GetOutputPort(n), b, Ts) for n in ("state", "odometry", "detections")}
    sim = Simulator(b.Build())
    sim.Initialize()
    sim.AdvanceTo(K * Ts)
    L = {n: lg.FindLog(sim.get_context()).data().T[:K + 1] for n, lg in logs.items()}
    det = L["detections"]
    inputs = (L["state"].reshape(-1, N, 5), L["odometry"].reshape(-1, N, 2),
              det[:, :N * N].reshape(-1, N, N), det[:, N * N:].reshape(-1, N, N))
    pure = run_coop(sc)
    paired = paired_simulation(sc, *inputs)
    assert pure.total_messages > 10
    np.testing.assert_array_equal(paired.sent, pure.sent)
    np.testing.assert_array_equal(paired.received, pure.received)
    np.testing.assert_array_equal(paired.stats["updates"], pure.stats["updates"])
    assert paired.est.shape == pure.est.shape
    np.testing.assert_allclose(paired.est, pure.est, atol=1e-12)
    np.testing.assert_allclose(paired.P, pure.P, atol=1e-12)
    np.testing.assert_allclose(paired.truth, pure.truth, atol=1e-12)
    late = paired_simulation(sc, *(np.concatenate([x[:1], x[:-1]]) for x in inputs))
    assert not np.allclose(late.est, pure.est, atol=1e-6)
