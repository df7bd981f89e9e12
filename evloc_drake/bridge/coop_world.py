"""The arena of several robots over the bridge: true poses in, detections and behaviour out.

``python -m evloc_drake.bridge.coop_world DIAGRAM --truth-ports P0,P1,.. --arena-ports Q0,Q1,.. --go FILE``

It stands for what the simulation's ``GroupPlant`` (:mod:`evloc_drake.systems.group`) computes besides
the robots' physics, which the NXT emulators do:

* it reads each emulated brick's true state (``--truth-udp`` of ``evloc_drake.hil.devices.nxt --kind
  group``, which steps ``GroupPlant``'s robot model: the exact float64 state of each sample,
  :data:`~evloc_drake.bridge.coop_link.TRUTH`, on 127.0.0.1:P_i);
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
#: The bricks wait up to this many periods for a command not in at their tick, the arena for a sample and
#: the bridges for the arena frame of their cycle: a stall of the machine shorter than this delays the
#: chain (each stage catches up on its wall-clock ticks after it) instead of breaking the pairing.
LOCKSTEP_WAIT = 2.0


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


def true_states(socks, X, sample):
    """Update X (N, 5) and ``sample`` (N,) in place from the newest truth datagram of each brick
    (:data:`~evloc_drake.bridge.coop_link.TRUTH` on its socket; another robot's or a foreign datagram is
    ignored); the number of datagrams taken."""
    n = 0
    for i, s in enumerate(socks):
        for raw, _ in cl.drain(s):
            d = cl.unpack_truth(raw)
            if d is None or d[0] != i:
                continue
            n += 1
            if d[1] >= sample[i]:
                sample[i] = d[1]
                X[i] = d[3]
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
    from evloc_drake.hil.devices._common import Stop

    from evloc_drake.validation import OneLineArgumentParser
    p = OneLineArgumentParser(prog="python -m evloc_drake.bridge.coop_world", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("diagram", help="the coop diagram file")
    p.add_argument("--set", action="append", default=[], help="override, as evloc run --set (repeatable)")
    p.add_argument("--truth-ports", required=True, help="UDP ports where each brick's true state arrives")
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
    socks = [cl.bind_udp(q, f"robot {i}'s truth") for i, q in enumerate(truth_ports)]
    out_sock = cl.bind_udp(0, "the arena's")
    st = cl.arena_struct(N)
    X = np.zeros((N, 5))
    X[:, :3] = spec.x0
    law = ArenaLaw(spec)
    sample = np.full(N, -1, dtype=np.int64)       # the brick's sample in X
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
            truth_msgs += true_states(socks, X, sample)
            wait_until = max(target, time.time()) + LOCKSTEP_WAIT * Ts
            while np.any(sample < k) and time.time() < wait_until and not stop.flag:
                time.sleep(0.001)
                truth_msgs += true_states(socks, X, sample)
            stale_truth += int(np.sum(sample < k))        # sample k not in: the last one is used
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
        for s in socks:
            s.close()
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
