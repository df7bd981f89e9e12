"""One robot of a cooperative group over the bridge: its CAN brick, its ECLA/TCLA agent, UDP to its peers.

``python -m evloc_drake.bridge.coop_bridge DIAGRAM --robot I --can remote:ws://127.0.0.1:P/ --port Q
--peers 0=Q0,1=Q1,.. --arena-port A --go FILE --duration S --out DIR``

Every Ts (wall clock, from the shared start time in ``--go``; a late cycle is run at once and counted as
a missed deadline, so the filter never skips a step):

1. the brick's ENCODERS frames (robot I's CAN ids, ``hil/nxt.dbc``) give the measured body velocities
   [v, w] (§8.1.3, count differences over the frames' T_MS; an implausible jump is refused and
   counted); with no new frame the last ones are used and the cycle is counted as stale. The emulated
   brick's encoders are exact (no wheel slip), so by default (``--odometry-noise diagram``) the diagram's
   odometry noise, the one the filter models (``a_v |v| + b_v``, ``a_w |w| + b_w`` per sqrt(s),
   ``models.group.velocity_noise_std``), is added to them from ``GroupPlant``'s noise stream and indices:
   the bridge's filter then sees the errors of the paired simulation (``none``: the encoders alone);
2. the arena frame (:mod:`evloc_drake.bridge.coop_world`) gives this robot's detections of the others
   (7.1), its true state (the advanced robot's global pose; the error) and the behaviour's PWM, which
   goes to the brick as MOTOR_CMD, in whole percent by error feedback
   (:class:`~evloc_drake.bridge.nxt.PwmQuantiser`: the PWM applied averages to the asked one);
3. the messages that came over UDP (:class:`~evloc_drake.bridge.coop_link.CoopUdpLink`) and the inputs
   above step the simulation's own ``CooperativeEstimators`` (:mod:`evloc_drake.systems.group`) with this
   robot's rows only: the other robots' rows see no detections and no messages, so they never act;
   robot I's agent (:class:`~evloc_drake.estimation.coop_agent.CoopAgent`) receives, fuses, answers,
   requests and predicts exactly as in simulation;
4. the messages it sent (79 bytes each) go to their receivers' ports (the peer table).

``DIR`` gets ``coop_bridge.npz`` (t, estimate, covariance, and the agent's inputs: true state, odometry,
detections per cycle, for the paired simulation of :mod:`evloc_drake.bridge.coop_paired`, and every message
given to the agent and sent by it with its cycle, for ``evloc hil replay``: :mod:`evloc_drake.bridge.coop_replay`) and
``coop_bridge.json`` (messages, stats, deadlines, CAN silences), and ``status.json`` every second while
running (time, error, corrections, messages, deadlines, whether the brick's link is silent: no ENCODERS
frame for :data:`SILENT_AFTER` s).
SIGTERM / SIGINT end the loop and write them. "ready" on stderr once the links are open.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import select
import sys
import time

import numpy as np

from evloc_drake.bridge import coop_link as cl
from evloc_drake.validation import ConfigError  # noqa: E402


class RobotAgent:
    """Robot ``robot``'s agent and filter: the simulation's ``CooperativeEstimators`` with this robot's
    rows fed and the others left without detections or messages (they only predict, never act).

    :meth:`step` runs the event at t_k = k Ts with the robot's true state (used for the advanced robot's
    pose, as in simulation), measured [v, w], detections (rho, phi per robot, NaN = none) and the messages
    due (``[(sender, receiver, raw)]``), and returns the messages it sent, ``[(receiver, kind, raw)]``."""

    def __init__(self, spec, robot: int):
        from pydrake.systems.analysis import Simulator

        from evloc_drake.systems.group import CooperativeEstimators
        self.N, self.r, self.Ts = spec.N, int(robot), float(spec.Ts)
        self.system = CooperativeEstimators(spec)
        self.sim = Simulator(self.system)
        self.ctx = self.sim.get_context()
        self._in = {n: self.system.GetInputPort(n) for n in ("true_state", "odometry", "detections", "inbox")}
        self._out = {n: self.system.GetOutputPort(n) for n in ("estimate", "covariance", "outbox", "stats")}
        self.sim.Initialize()

    def estimate(self):
        """(x (3,), P (3, 3)) of this robot now."""
        r = self.r
        return (self._out["estimate"].Eval(self.ctx)[3 * r:3 * r + 3].copy(),
                self._out["covariance"].Eval(self.ctx)[9 * r:9 * r + 9].reshape(3, 3).copy())

    def stats(self):
        from evloc_drake.systems.group import STAT_FIELDS
        return self._out["stats"].Eval(self.ctx).reshape(self.N, len(STAT_FIELDS))[self.r]

    def step(self, k: int, true_state, vw, rho, phi, inbox) -> list:
        from pydrake.common.value import Value
        N, r = self.N, self.r
        Xt = np.zeros(5 * N)
        Xt[5 * r:5 * r + 5] = true_state
        odo = np.zeros(2 * N)
        odo[2 * r:2 * r + 2] = vw
        det = np.full(2 * N * N, np.nan)
        det[r * N:(r + 1) * N] = rho
        det[N * N + r * N:N * N + (r + 1) * N] = phi
        self._in["true_state"].FixValue(self.ctx, Xt)
        self._in["odometry"].FixValue(self.ctx, odo)
        self._in["detections"].FixValue(self.ctx, det)
        self._in["inbox"].FixValue(self.ctx, Value[object](list(inbox)))
        self.sim.AdvanceTo((k + 1) * self.Ts)
        return [(rcv, kind, raw) for (_, snd, rcv, kind, raw) in self._out["outbox"].Eval(self.ctx) if snd == r]


SILENT_AFTER = 0.3
"""The brick's link is silent when no ENCODERS frame came for this long [s] (CanInterface's watchdog)."""


class LinkSilence:
    """The brick's link watchdog: :meth:`update` with the wall time and whether a sensor frame came; it
    is silent after :data:`SILENT_AFTER` s without one (the start counts as a frame), and ``silences``
    counts the times it went silent."""

    def __init__(self, after: float = SILENT_AFTER):
        self.after = float(after)
        self.last = None
        self.silent = False
        self.silences = 0

    def update(self, now: float, got_frame: bool) -> bool:
        if got_frame or self.last is None:
            self.last = now
        silent = now - self.last > self.after
        self.silences += int(silent and not self.silent)
        self.silent = silent
        return silent


class EncoderOdometry:
    """Body velocities [v, w] from the brick's cumulative encoder counts (§8.1.3, (3.13))."""

    def __init__(self, params, dt_nominal: float):
        from evloc_drake.bridge.nxt import max_encoder_step
        self.r, self.track = params.wheel_radius, params.wheel_track
        self.max_step = max_encoder_step
        self.prev = None                  # (ENC_L, ENC_R, T_MS) of the last frame used
        self.vw = np.zeros(2)
        self.refused = 0
        self.frames = 0

    def frame(self, enc_l, enc_r, t_ms) -> None:
        from evloc_drake.bridge.nxt import encoder_wheel_speeds
        self.frames += 1
        if self.prev is not None:
            dt = ((t_ms - self.prev[2]) % 65536) / 1000.0
            if dt <= 0:
                self.refused += 1
                return
            sp = encoder_wheel_speeds(enc_l - self.prev[0], enc_r - self.prev[1], dt, self.r, self.max_step(dt))
            if sp is None:
                self.refused += 1
            else:
                vl, vr = sp
                self.vw = np.array([0.5 * (vl + vr), (vr - vl) / self.track])
        self.prev = (enc_l, enc_r, t_ms)


def main(argv=None) -> int:
    import can

    from evloc_drake.bridge.can import load_dbc
    from evloc_drake.bridge.nxt import PwmQuantiser
    from evloc_drake.bridge.coop_world import LOCKSTEP_WAIT, load_spec, wait_go
    from evloc_drake.hil.devices._common import Stop, open_can
    from evloc_drake.models import group as gm
    from evloc_drake.models.params import DIFFERENTIAL_NXT
    from evloc_drake.systems.group import STAT_FIELDS

    from evloc_drake.validation import OneLineArgumentParser
    p = OneLineArgumentParser(prog="python -m evloc_drake.bridge.coop_bridge", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("diagram", help="the coop diagram file")
    p.add_argument("--set", action="append", default=[], help="override, as evloc run --set (repeatable)")
    p.add_argument("--robot", type=int, required=True, help="this robot's index (0-based) and CAN id offset")
    p.add_argument("--can", required=True, help="INTERFACE:CHANNEL of this robot's brick")
    p.add_argument("--port", type=int, required=True, help="UDP port of this robot's cooperative messages")
    p.add_argument("--peers", required=True, help="peer table ID=PORT,ID=PORT (every robot, this one included)")
    p.add_argument("--arena-port", type=int, required=True, help="UDP port where the arena frames arrive")
    p.add_argument("--go", required=True, help="file where the demo writes the shared start time")
    p.add_argument("--duration", type=float, default=60.0, help="seconds to run after the start")
    p.add_argument("--out", default=".", help="folder for coop_bridge.npz / .json and status.json")
    p.add_argument("--odometry-noise", choices=("diagram", "none"), default="diagram",
                   help="add the diagram's odometry noise (GroupPlant's stream) to the encoder speeds, or not")
    p.add_argument("--udp-loss", type=float, default=0.0,
                   help="fault injection: drop this fraction of the outgoing messages (seeded)")
    a = p.parse_args(argv)
    stop = Stop()
    sc, spec = load_spec(a.diagram, a.set)
    N, Ts, r = spec.N, float(spec.Ts), int(a.robot)
    if not 0 <= r < N:
        print(f"coop_bridge: --robot {r} is outside 0..{N - 1}", file=sys.stderr)
        return 2
    os.makedirs(a.out, exist_ok=True)
    agent = RobotAgent(spec, r)
    peers = cl.PeerTable.parse(a.peers)
    if set(peers.ports) != set(range(N)):
        raise ConfigError(f"--peers {a.peers!r}: needs a port for each robot 0..{N - 1}")
    link = cl.CoopUdpLink(r, a.port, peers, loss=a.udp_loss, seed=int(spec.seed) * 101 + r,
                          latency=spec.latency)
    arena_sock = cl.bind_udp(a.arena_port, f"robot {r}'s arena")
    ast = cl.arena_struct(N)
    bus = open_can(a.can)
    db = load_dbc()
    enc_msg, cmd_msg = db.get_message_by_name("ENCODERS"), db.get_message_by_name("MOTOR_CMD")
    enc_id = enc_msg.frame_id + r
    odo = EncoderOdometry(DIFFERENTIAL_NXT, Ts)
    noise = gm.group_noise_stream(spec.seed, N) if a.odometry_noise == "diagram" else None
    if noise is not None:
        noise.normal(0)            # builds the stream's first block (tens of ms) before the start
    state, rho, phi = np.r_[spec.x0[r], 0.0, 0.0], np.full(N, np.nan), np.full(N, np.nan)
    pwm = np.zeros(2)
    to_brick = PwmQuantiser(2)
    arena = None
    print(f"coop_bridge: ready (robot {r} of {N}, CAN {a.can}, udp {cl.HOST}:{a.port}, peers {peers.text()})",
          file=sys.stderr, flush=True)
    t0 = wait_go(a.go, stop)
    log_t, log_x, log_P, log_true = [], [], [], []
    log_vw, log_rho, log_phi = [], [], []          # the agent's other inputs (the paired simulation's)
    log_in, log_out = [], []                       # (cycle, peer, raw 79 bytes): messages given / sent
    k = missed = stale = no_arena = arena_frames = off_cycle = 0
    link_watch = LinkSilence()
    last_status = -math.inf
    K = int(round(a.duration / Ts))
    try:
        while not stop.flag and k < K:
            target = t0 + k * Ts
            now = time.time()
            if now < target:
                time.sleep(target - now)
            elif now - target > Ts:
                missed += 1
            # the arena frame of this cycle (lock-step: waited for up to LOCKSTEP_WAIT periods), then the
            # brick's frames of the sample it was made from
            got = False
            wait_until = max(target, now) + LOCKSTEP_WAIT * Ts
            while True:
                for raw, _ in cl.drain(arena_sock):
                    f = cl.unpack_arena(ast, N, r, raw)
                    if f is not None and (arena is None or f.k >= arena.k):
                        arena, got = f, True
                left = wait_until - time.time()
                if (arena is not None and arena.k >= k) or left <= 0 or stop.flag:
                    break
                select.select([arena_sock], [], [], min(left, 0.01))
            n_frames = odo.frames
            while (m := bus.recv(0.0)) is not None:
                if m.arbitration_id == enc_id and len(m.data) == enc_msg.length:
                    d = enc_msg.decode(m.data, decode_choices=False)
                    odo.frame(int(d["ENC_L"]), int(d["ENC_R"]), int(d["T_MS"]))
            stale += int(odo.frames == n_frames)
            link_watch.update(time.time(), odo.frames != n_frames)
            arena_frames += int(got)
            no_arena += int(not got)
            if arena is not None:
                state, rho, phi, pwm = arena.state, arena.rho, arena.phi, arena.pwm
            off_cycle += int(arena is None or arena.k != k)    # a stale (or early) arena frame, counted
            t = k * Ts
            mode = 1 if arena is not None else 0
            pwm_sent = to_brick(pwm)
            t_cmd = arena.k * Ts if arena is not None else t     # the command's own cycle: the brick counts a
            bus.send(can.Message(arbitration_id=cmd_msg.frame_id + r, is_extended_id=False, data=cmd_msg.encode(
                {"PWM_L": int(pwm_sent[0]), "PWM_R": int(pwm_sent[1]), "PWM_AUX": 0, "MODE": mode,   # stale one late
                 "T_MS": int(round(t_cmd * 1000)) % 65536})))
            vw = odo.vw.copy()
            if noise is not None:          # GroupPlant._calc_odometry's noise for robot r at step k
                n = noise.normal(k)
                sv, sw = gm.velocity_noise_std(odo.vw[0], odo.vw[1], spec.a_v, spec.b_v, spec.a_w, spec.b_w, Ts)
                vw += (sv * n[r], sw * n[N + r])
            x_k, P_k = agent.estimate()     # at t_k before this step's event (as the simulation's loggers)
            log_t.append(t)
            log_x.append(x_k)
            log_P.append(P_k)
            log_true.append(np.array(state, float))
            log_vw.append(vw)
            log_rho.append(np.array(rho, float))
            log_phi.append(np.array(phi, float))
            inbox = link.receive(t)
            log_in += [(k, snd, raw) for (snd, _, raw) in inbox]
            for (rcv, kind, raw) in agent.step(k, state, vw, rho, phi, inbox):
                log_out.append((k, rcv, raw))
                link.send(rcv, kind, raw, t)
            k += 1
            if time.time() - last_status >= 1.0:
                last_status = time.time()
                e = np.hypot(*(log_x[-1][:2] - log_true[-1][:2]))
                stats = agent.stats()
                _write_json(os.path.join(a.out, "status.json"),
                            dict(t=t, error=float(e), updates=int(stats[STAT_FIELDS.index("updates")]),
                                 missed=missed, silent=bool(link_watch.silent), silences=link_watch.silences,
                                 **link.counts.as_dict()))
    finally:
        stats = agent.stats()
        bus.shutdown()
        link.close()
        arena_sock.close()
        np.savez(os.path.join(a.out, "coop_bridge.npz"), t=np.asarray(log_t), est=np.asarray(log_x).reshape(-1, 3),
                 P=np.asarray(log_P).reshape(-1, 3, 3), truth=np.asarray(log_true).reshape(-1, 5),
                 odometry=np.asarray(log_vw).reshape(-1, 2), rho=np.asarray(log_rho).reshape(-1, N),
                 phi=np.asarray(log_phi).reshape(-1, N),
                 messages=np.asarray(link.entries, dtype=float).reshape(-1, 6),
                 **_messages("inbox", log_in), **_messages("outbox", log_out))
        _write_json(os.path.join(a.out, "coop_bridge.json"), dict(
            robot=r, cycles=k, missed_deadlines=missed, stale_odometry_cycles=stale, refused_encoder=odo.refused,
            encoder_frames=odo.frames, arena_frames=arena_frames, cycles_without_arena_frame=no_arena, cycles_off_arena_cycle=off_cycle,
            can_silences=link_watch.silences,
            link=link.counts.as_dict(), odometry_noise=a.odometry_noise, stats={n: int(v) for n, v in zip(STAT_FIELDS, stats)},
            stopped_by_signal=bool(stop.flag)))
        print(f"coop_bridge {r}: {k} cycles, {link.counts.sent} sent, {link.counts.received} received",
              file=sys.stderr, flush=True)
    return 0


def _messages(name: str, log) -> dict:
    """``{name}_k``, ``{name}_peer`` and ``{name}_raw`` (M, 79) uint8 arrays of [(cycle, peer, raw)]."""
    from evloc_drake.estimation.messages import WIRE_SIZE
    return {f"{name}_k": np.array([m[0] for m in log], dtype=np.int64),
            f"{name}_peer": np.array([m[1] for m in log], dtype=np.int64),
            f"{name}_raw": np.frombuffer(b"".join(m[2] for m in log), dtype=np.uint8).reshape(-1, WIRE_SIZE).copy()}


def _write_json(path, d) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(d, f, indent=1)
    os.replace(tmp, path)


def _cli(argv=None) -> int:
    """``main`` with a bad setting as one line and exit code 2."""
    try:
        return main(argv)
    except ConfigError as e:
        print(f"coop_bridge: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(_cli())
