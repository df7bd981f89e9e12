"""The arena of several robots over the bridge: true poses in, detections and behaviour out.

``python -m evloc_drake.bridge.coop_world DIAGRAM --truth-ports P0,P1,.. --arena-ports Q0,Q1,.. --go FILE``

It stands for what the simulation's ``GroupPlant`` (:mod:`evloc_drake.systems.group`) computes besides
the robots' physics, which the NXT emulators do:

* it reads each emulated brick's true pose (``--truth`` of ``evloc_drake.hil.devices.nxt --kind group``,
  which steps ``GroupPlant``'s robot model: LOCAL_POSITION_NED and ATTITUDE over MAVLink on 127.0.0.1:P_i);
  a tick whose sample has not come is counted (``stale_truth``) and uses the last one;
* every Ts it computes each robot's omnidirectional range/bearing detections of the others within its
  D_r (7.1) with the simulation's noise stream (``GroupPlant``'s seed and indices, so the pairing with
  the simulation is as close as the emulators allow), and the behaviour's wheel PWM from the true states
  (linear cyclic or Braitenberg, as ``GroupPlant``: the diagram's trajectories, not the estimates);
* it sends robot i one arena frame (:mod:`evloc_drake.bridge.coop_link`) on 127.0.0.1:Q_i; robot i's
  bridge forwards the PWM to its brick as MOTOR_CMD.

The clock starts at the wall time written to ``--go`` (the bricks and bridges share it, see
:data:`BRICK_LEAD`); ``--out`` gets
``arena.npz`` (t, true states) and a JSON summary. "ready" on stderr once its sockets are open.
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402

from evloc_drake.bridge import coop_link as cl
from evloc_drake.validation import ConfigError  # noqa: E402

#: The clocks of one cycle k, in periods before the bridges' cycle k (all from the shared start time): the
#: bricks (``--kind group --go``) step to sample k and send it at k - BRICK_LEAD, the arena reads it and
#: sends its frame at k - ARENA_LEAD, and the bridges forward the behaviour's PWM of sample k as MOTOR_CMD at
#: k, which the bricks apply on their step to sample k + 1 (at k + 1 - BRICK_LEAD). So, as in ``GroupPlant``,
#: the command computed from the state of sample k drives the step from k to k + 1, with a third of a
#: period for each hop. (With the bricks free-running and the frame read at the bridges' own instant, a
#: command acted 1-3 periods after the state it came from and the paths were 2-10 cm off the simulation's.)
BRICK_LEAD = 2.0 / 3.0
ARENA_LEAD = 1.0 / 3.0


def wait_go(path: str, stop) -> float:
    """The shared start time (wall clock, ``time.time()``) once the demo wrote it to ``path``."""
    while not stop.flag:
        try:
            with open(path) as f:
                text = f.read().strip()
            if text:
                return float(text)
        except (OSError, ValueError):
            pass
        time.sleep(0.02)
    return math.inf


def load_spec(diagram: str, overrides):
    from evloc_drake.scenarios.coop import apply_coop_overrides, load_coop_experiment, make_spec
    sc = load_coop_experiment(diagram).scenario
    sc = apply_coop_overrides(sc, list(overrides)) if overrides else sc
    return sc, make_spec(sc)


def true_states(conns, X, stamp_ms=None):
    """Update X (N, 5) in place from the latest LOCAL_POSITION_NED / ATTITUDE of each brick (and
    ``stamp_ms`` (N,) from their time_boot_ms: the brick's sample instant)."""
    n = 0
    for i, c in enumerate(conns):
        while (m := c.recv_match(blocking=False)) is not None:
            t = m.get_type()
            if t == "LOCAL_POSITION_NED":
                X[i, 0], X[i, 1] = m.y, m.x                    # NED north = world y
                if stamp_ms is not None:
                    stamp_ms[i] = m.time_boot_ms
                vx_w, vy_w = m.vy, m.vx
                X[i, 3] = vx_w * math.cos(X[i, 2]) + vy_w * math.sin(X[i, 2])
                n += 1
            elif t == "ATTITUDE":
                X[i, 2] = math.atan2(math.cos(m.yaw), math.sin(m.yaw))     # theta = pi/2 - yaw
                X[i, 4] = -m.yawspeed
    return n


class ArenaLaw:
    """What ``GroupPlant`` computes at step k besides the robots' physics, from the true states X (N, 5):
    :meth:`tick` gives the detections (7.1) with its noise stream and the behaviour's wheel PWM (N, 2),
    in its order (the behaviour, then the wander state for the next step)."""

    def __init__(self, spec):
        from evloc_drake.models import group as gm
        self.spec, self.N, self.Ts = spec, spec.N, float(spec.Ts)
        N = self.N
        self.noise = gm.group_noise_stream(spec.seed, N)      # GroupPlant's stream
        if spec.behaviour == "linear":
            self.behaviour = gm.LinearBehaviour(spec.x0[:, :2].copy(), np.asarray(spec.goals, float).reshape(N, 2),
                                                spec.speed)
        else:
            self.behaviour = gm.BraitenbergBehaviour(arena=spec.arena, speed=spec.speed, **spec.braitenberg)
        self.to_goal = np.ones(N, dtype=bool)
        self.wander, self.turn = np.zeros(N), np.zeros(N)

    def tick(self, k: int, X):
        """(rho (N, N), phi (N, N), PWM (N, 2)) at step k."""
        from evloc_drake.models import group as gm
        from evloc_drake.models.params import DIFFERENTIAL_NXT, NXT_MOTOR
        sp, N, Ts, beh = self.spec, self.N, self.Ts, self.behaviour
        n = self.noise.normal(k)
        nz = n[2 * N:2 * N + 2 * N * N].reshape(2, N, N)
        rho, phi = gm.relative_detections(X[:, :3], sp.detection_range, sp.sigma_rho, sp.sigma_phi, nz)
        if isinstance(beh, gm.LinearBehaviour):
            v, w, self.to_goal = beh.command(X, self.to_goal)
        else:
            v, w, self.turn = beh.command(X, self.wander, self.turn)
            if beh.wander_sigma > 0:
                c = math.exp(-Ts / beh.wander_tau)
                self.wander = c * self.wander + beh.wander_sigma * math.sqrt(1 - c * c) * n[2 * N + 2 * N * N:]
        # GroupPlant's wheel-speed law; the bricks (--kind group) step GroupPlant's motor (3.57)
        return rho, phi, gm.pwm_for(v, w, X, Ts, DIFFERENTIAL_NXT, NXT_MOTOR)


def main(argv=None) -> int:
    from pymavlink import mavutil

    from evloc_drake.hil.devices._common import Stop

    p = argparse.ArgumentParser(prog="python -m evloc_drake.bridge.coop_world", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("diagram", help="the coop diagram file")
    p.add_argument("--set", action="append", default=[], help="override, as evloc run --set (repeatable)")
    p.add_argument("--truth-ports", required=True, help="UDP ports where each brick's true pose arrives")
    p.add_argument("--arena-ports", required=True, help="UDP ports of each robot's bridge for arena frames")
    p.add_argument("--go", required=True, help="file where the demo writes the shared start time")
    p.add_argument("--duration", type=float, default=60.0, help="seconds to run after the start")
    p.add_argument("--out", default=".", help="folder for arena.npz and arena.json")
    a = p.parse_args(argv)
    stop = Stop()
    sc, spec = load_spec(a.diagram, a.set)
    N, Ts = spec.N, float(spec.Ts)
    truth_ports = [int(v) for v in a.truth_ports.split(",")]
    arena_ports = [int(v) for v in a.arena_ports.split(",")]
    if len(truth_ports) != N or len(arena_ports) != N:
        print(f"coop_world: {N} robots but {len(truth_ports)} truth and {len(arena_ports)} arena ports",
              file=sys.stderr)
        return 2
    conns = [mavutil.mavlink_connection(f"udpin:{cl.HOST}:{q}", source_system=251) for q in truth_ports]
    out_sock = cl.bind_udp(0, "the arena's")
    st = cl.arena_struct(N)
    X = np.zeros((N, 5))
    X[:, :3] = spec.x0
    law = ArenaLaw(spec)
    stamp_ms = np.full(N, -1, dtype=np.int64)
    # the first draw builds the stream's block (tens of ms) and the first calls are slow: done on a copy
    # before the start, so that tick 0's frame is not late
    copy.deepcopy(law).tick(0, X)
    law.noise.normal(0)
    print(f"coop_world: ready ({N} robots, truth on {truth_ports}, arena frames to {arena_ports})",
          file=sys.stderr, flush=True)
    t0 = wait_go(a.go, stop)
    log_t, log_x = [], []
    truth_msgs = missed = k = stale_truth = 0
    try:
        while not stop.flag and k * Ts < a.duration + 1e-9:
            target = t0 + (k - ARENA_LEAD) * Ts
            now = time.time()
            if now < target:
                time.sleep(target - now)
            elif now - target > Ts:
                missed += 1
            truth_msgs += true_states(conns, X, stamp_ms)
            stale_truth += int(np.sum(stamp_ms < (k - 0.5) * Ts * 1000))   # sample k not in: the last one used
            rho, phi, V = law.tick(k, X)
            t = k * Ts
            for i in range(N):
                raw = cl.pack_arena(st, i, k, t, X[i], rho[i], phi[i], V[i])
                try:
                    out_sock.sendto(raw, (cl.HOST, arena_ports[i]))
                except OSError:
                    pass
            log_t.append(t)
            log_x.append(X.copy())
            k += 1
    finally:
        for c in conns:
            c.close()
        out_sock.close()
        os.makedirs(a.out, exist_ok=True)
        np.savez(os.path.join(a.out, "arena.npz"), t=np.asarray(log_t), state=np.asarray(log_x).reshape(-1, N, 5))
        summary = {"device": "coop_world", "robots": N, "ticks": k, "missed_ticks": missed,
                   "truth_messages": truth_msgs, "stale_truth": stale_truth}
        with open(os.path.join(a.out, "arena.json"), "w") as f:
            json.dump(summary, f, indent=1)
        print(json.dumps(summary), file=sys.stderr, flush=True)
    return 0


def _cli(argv=None) -> int:
    """``main`` with a bad setting as one line and exit code 2."""
    try:
        return main(argv)
    except (ConfigError, ValueError) as e:
        print(f"coop_world: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(_cli())
