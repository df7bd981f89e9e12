"""Per-step cost of every filter variant: the kernel alone, with the history, inside a Drake diagram.

    python benchmarks/filter_cost.py [--steps 4000] [--every 20] [--age 0.1]

Both columns do the same work. A time-based variant (Algs 1-3, ``time_based_global``) corrects with
z_p at every step; an event-based one every ``--every`` steps (an event-based filter at most). The
replies are real: a valid pose near the estimate (the local-only trajectory at the capture instant plus
1 cm), delivered with a growing ``seq``, and the diagram's ``stats`` must count every one applied.

* ``local``: ``kernel.local_step`` alone, in a bare Python loop;
* ``kernel``: local step + ``kernel.global_correct`` on the schedule above;
* ``joint``: a time-based variant's literal form, ``kernel.step`` with z_p (one stacked z_v + z_p
  correction, the thesis's Algs 1 and 3; the sequential ``kernel`` column is the same estimate);
* ``k+hist``: the same through :class:`~evloc_drake.estimation.history.DelayedFusionHistory` (push every
  step, each fix fused ``--age`` s in the past and the steps since re-predicted);
* ``hist/loc``: ``(k+hist - kernel) / local``, the history's cost in local steps;
* ``diagram``: :class:`~evloc_drake.systems.filters.LocalizationFilter` (Kalman correction, no delay
  compensation) advanced by Drake's Simulator, inputs from C++ sources (the replies from a
  zero-order-hold ``TrajectorySource``);
* ``d+hist``: the same filter with ``delay_compensation="history"``, replies ``--age`` s old;
* ``dh/loc``: ``(d+hist - diagram) / local``, the history's cost in the diagram in local steps (push,
  the ring in the filter's state, replay);
* ``ratio``: diagram / kernel (the LeafSystem overhead).

The goal (issue 9) is a history costing at most 2 local steps. A fix already in the history is fused
before the step's own local step (as :class:`LocalizationFilter` does), so the replay re-runs
``age / Ts - 1`` stored steps and the local step is its last one: a time-based variant, which fuses a fix
``--age`` old at every step, replays 1 step per step at 0.1 s; an event-based one once per fix.

The last row, ``KF2s4m default``, is the filter the default profile builds (motion process noise,
chi-square gate) in the ``diagram`` and, with its history, the ``d+hist`` column. Times are microseconds per step. Every loop is timed in chunks
that do the same work in every repeat (``--every`` steps, one fix; 4 steps for a time-based variant, whose
diagram column then includes a Simulator.AdvanceTo call per 4 steps); each chunk counts at its fastest of
``--repeats`` (a loaded machine preempts some chunks of some repeats). Compare ratios within one run.
"""
import argparse
import math
import time

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, TrajectorySource
from pydrake.trajectories import PiecewisePolynomial

from evloc_drake.estimation.history import DelayedFusionHistory
from evloc_drake.estimation.variants import VARIANTS, make_filter
from evloc_drake.models import params as robot_models
from evloc_drake.systems.filters import LocalizationFilter
from evloc_drake.systems.ports import FILTER_STATS, REPLY

TS = 0.05
TIME_BASED_CHUNK = 4           # steps per timed chunk of a time-based variant (a fix in each step)
REPEATS = 5
HISTORY_HORIZON = 2.0          # s, the LocalizationFilter default
FIX_OFFSET = np.array([0.01, 0.0, 0.0])
LINK_ONE_WAY = 0.025           # s, the Bluetooth preset (only shapes T_ss; the age is --age)


def inputs(kernel, rng):
    u = 0.05 * rng.standard_normal(kernel.u_dim)
    if kernel.uses_encoders_only:
        z = 0.1 + 0.01 * rng.standard_normal(kernel.zv_dim)
    else:
        z = np.r_[0.1, 0.2 * np.ones(kernel.zv_dim - 1)] + 0.01 * rng.standard_normal(kernel.zv_dim)
    return u, z


class Case:
    """One variant's kernel, constant inputs and schedule of fixes (step index -> fix pose)."""

    def __init__(self, name, steps, every, age_steps, kernel=None):
        spec = VARIANTS[name.split()[0]]
        params = robot_models.ACKERMANN_NXT if spec.robots == ("ackermann",) else robot_models.DIFFERENTIAL_NXT
        self.name = name
        self.spec = spec
        self.k = kernel if kernel is not None else make_filter(spec.name, params)
        self.age_steps = age_steps
        # timed in chunks of equal work: one fix each (event-based), or a few steps (time-based)
        self.chunk = TIME_BASED_CHUNK if spec.time_based_global else every
        self.steps = steps = max(5, steps // self.chunk) * self.chunk
        self.u, self.z = inputs(self.k, np.random.default_rng(0))
        k = self.k
        # the local-only trajectory gives each fix: the pose at its capture step plus 1 cm
        x, P = k.initial_state(np.zeros(k.n))
        ref = []
        for _ in range(steps):
            x, P = k.local_step(x, P, self.u, self.z)
            ref.append(np.array(x[list(k.pose_index)], dtype=float))
        period = 1 if spec.time_based_global else every
        self.fix_steps = [i for i in range(steps) if i % period == period - 1 and i >= age_steps]
        self.fixes = {i: ref[i - age_steps] + FIX_OFFSET for i in self.fix_steps}
        self._reset_wrapper()

    def _reset_wrapper(self):
        if hasattr(self.k, "reset"):         # a MotionNoiseKernel: start each repeat from S = 0
            self.k.reset()


def chunked_cost(run, steps, repeats):
    """us per step: ``run()`` returns the wall time of each chunk of steps; every chunk does the
    same work in every repeat, so its fastest repeat is its cost on an idle core (a loaded machine
    preempts some chunks of some repeats, not all of them)."""
    times = np.array([run() for _ in range(repeats)])
    return float(times.min(axis=0).sum()) / steps * 1e6


def _loop(c, repeats, step, reset=None):
    """Times ``step(i, state) -> state`` over the case's steps in chunks."""
    def run():
        c._reset_wrapper()
        state = reset() if reset else c.k.initial_state(np.zeros(c.k.n))
        out = []
        for j in range(0, c.steps, c.chunk):
            t0 = time.perf_counter()
            for i in range(j, j + c.chunk):
                state = step(i, state)
            out.append(time.perf_counter() - t0)
        return out
    return chunked_cost(run, c.steps, repeats)


def _local(c, repeats):
    k, u, z = c.k, c.u, c.z
    return _loop(c, repeats, lambda i, s: k.local_step(s[0], s[1], u, z))


def _kernel(c, repeats):
    k, u, z, fixes = c.k, c.u, c.z, c.fixes

    def step(i, s):
        x, P = k.local_step(s[0], s[1], u, z)
        return k.global_correct(x, P, fixes[i]) if i in fixes else (x, P)
    return _loop(c, repeats, step)


def _joint(c, repeats):
    """The literal joint update of a time-based variant (``kernel.step`` with z_p: one stacked
    correction, Algs 1 and 3), or nan when the kernel has no such form."""
    k, u, z, fixes = c.k, c.u, c.z, c.fixes
    if not c.spec.time_based_global or not hasattr(k, "step"):
        return math.nan
    return _loop(c, repeats, lambda i, s: k.step(s[0], s[1], u, z, fixes.get(i)))


def _kernel_history(c, repeats):
    k, u, z, fixes = c.k, c.u, c.z, c.fixes
    age = c.age_steps * TS
    capacity = int(math.ceil(HISTORY_HORIZON / TS)) + 1
    hist = []

    def reset():
        hist.append(DelayedFusionHistory(k, capacity, TS))
        return k.initial_state(np.zeros(k.n))

    def step(i, s):                   # as LocalizationFilter does: a fix already in the history first
        h, t = hist[-1], (i + 1) * TS
        x, P = s
        if i in fixes and h.fuses_before_step(t - age, t):
            res, _ = h.fuse(fixes[i], t, delay=age)
            if res is not None:
                x, P = res
            return h.step(t, x, P, u, z)
        x, P = h.step(t, x, P, u, z)
        if i in fixes:
            res, _ = h.fuse(fixes[i], t, delay=age)
            if res is not None:
                return res
        return x, P
    cost = _loop(c, repeats, step, reset)
    return cost, hist[-1].fused


def reply_source(c, history):
    """Zero-order-hold source of the replies the filter sees at each tick (new ``seq`` at a fix).

    Tick i (t_i = i Ts) runs the filter's step i; its estimate is of tau_i = t_i - Ts (the sensor
    latch), so a reply applied at tick i arrived at t_rx = tau_i and was captured ``age`` before."""
    age = c.age_steps * TS
    rows = np.zeros((REPLY.size, c.steps + 1))
    seq = 0
    last = REPLY.zeros()
    for i in range(c.steps):
        if i in c.fixes:
            seq += 1
            r = REPLY.zeros()
            t_rx = i * TS - TS
            r[REPLY.seq] = seq
            r[REPLY.x:REPLY.theta + 1] = c.fixes[i]
            r[REPLY.T_ss] = 2 * LINK_ONE_WAY
            r[REPLY.T_cam] = max(age - LINK_ONE_WAY, 0.0)
            r[REPLY.t_reply] = t_rx
            r[REPLY.valid] = 1.0
            r[REPLY.t_capture] = t_rx - age
            if history:          # the server's stamps: age at reception = T_age + (T_ss - T_hold)/2
                r[REPLY.T_age] = age - LINK_ONE_WAY
                r[REPLY.T_hold] = 0.0
            last = r
        rows[:, i] = last
    rows[:, c.steps] = last
    breaks = (np.arange(c.steps + 1) - 0.5) * TS       # value i holds on [t_i - Ts/2, t_i + Ts/2)
    breaks[0] = -TS
    return TrajectorySource(PiecewisePolynomial.ZeroOrderHold(breaks, rows))


def _diagram(c, history, repeats, kernel=None, gate=None):
    k = kernel if kernel is not None else c.k
    b = DiagramBuilder()
    f = b.AddSystem(LocalizationFilter(k, TS, np.zeros(k.n), k.P0, correction="kalman",
                                       delay_compensation="history" if history else "none", gate=gate,
                                       history_horizon=HISTORY_HORIZON))
    if k.u_dim:
        b.Connect(b.AddSystem(ConstantVectorSource(c.u)).get_output_port(), f.GetInputPort("u"))
    b.Connect(b.AddSystem(ConstantVectorSource(c.z)).get_output_port(), f.GetInputPort("z_v"))
    b.Connect(b.AddSystem(reply_source(c, history)).get_output_port(), f.GetInputPort("global_reply"))
    d = b.Build()
    applied = []

    def run():
        c._reset_wrapper()
        sim = Simulator(d)
        sim.Initialize()
        out = []
        for j in range(0, c.steps, c.chunk):        # the updates at ticks j .. j + chunk - 1
            t0 = time.perf_counter()
            sim.AdvanceTo((j + c.chunk - 0.5) * TS)
            out.append(time.perf_counter() - t0)
        st = f.GetOutputPort("stats").Eval(f.GetMyContextFromRoot(sim.get_context()))
        applied.append((int(st[FILTER_STATS.global_corrections]), int(st[FILTER_STATS.local_steps]),
                        int(st[FILTER_STATS.rejected_global] + st[FILTER_STATS.gated])))
        return out
    return chunked_cost(run, c.steps, repeats), applied[-1]


# the per-variant timings benchmarks/c_cost.py reuses (event-based schedule: a fix every ``every`` steps)
def kernel_cost(name, steps, every=20):
    """(us per step of local step + global correction on the variant's schedule, the kernel)."""
    c = Case(name, steps, every, 0)
    return _kernel(c, REPEATS), c.k


def diagram_cost(name, steps, every=20):
    """us per step of the same work in :class:`LocalizationFilter` (real replies, no delay compensation)."""
    return _diagram(Case(name, steps, every, 0), False, REPEATS)[0]


def default_profile_case(steps, every, age_steps):
    """KF2s4m as the default profile builds it (motion process noise, history, chi-square gate)."""
    from evloc_drake.estimation.gating import InnovationGate
    from evloc_drake.scenarios.builder import make_kernel
    from evloc_drake.scenarios.config import Scenario
    from evloc_drake.scenarios.profiles import resolve_profile
    sc = Scenario()
    sc.filter.name = "KF2s4m"
    sc.profile = "default"
    sc = resolve_profile(sc)
    kernel, _ = make_kernel(sc)
    gate = InnovationGate(prob=sc.filter.gate_prob, recover_after=sc.filter.gate_recover_after, warn=False)
    return Case("KF2s4m default", steps, every, age_steps, kernel=kernel), gate


def main(argv=None):
    from evloc_drake.validation import OneLineArgumentParser
    ap = OneLineArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--every", type=int, default=20, help="steps between fixes of an event-based filter")
    ap.add_argument("--age", type=float, default=0.1, help="fix age at reception [s] (default-run mean)")
    ap.add_argument("--only", default=None, help="comma-separated variant names")
    ap.add_argument("--repeats", type=int, default=REPEATS)
    ns = ap.parse_args(argv)
    if ns.steps < 100 or ns.every < 1 or ns.repeats < 1 or not (0.0 <= ns.age < HISTORY_HORIZON):
        ap.error("need --steps >= 100, --every >= 1, --repeats >= 1 and 0 <= --age < 2 s")
    names = list(VARIANTS) if not ns.only else ns.only.split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        ap.error(f"unknown variant(s) {', '.join(unknown)}; allowed: {', '.join(VARIANTS)}")
    R = ns.repeats
    age_steps = int(round(ns.age / TS))
    rows, problems, notes = [], [], []
    for name in names:
        c = Case(name, ns.steps, ns.every, age_steps)
        loc = _local(c, R)
        kc = _kernel(c, R)
        jc = _joint(c, R)
        hc, fused = _kernel_history(c, R)
        dc, (ap_, st, rej) = _diagram(c, False, R)
        dh, (aph, _, rejh) = _diagram(c, True, R)
        if ap_ != len(c.fix_steps) or aph != len(c.fix_steps) or fused != len(c.fix_steps) or st != c.steps:
            problems.append(f"{name}: {ap_} / {aph} replies applied in {st} diagram steps, {fused} fused by "
                            f"the history, {len(c.fix_steps)} expected (rejected {rej} / {rejh})")
        rows.append((name, VARIANTS[name].algorithm, "step" if c.spec.time_based_global else f"{ns.every}",
                     loc, kc, jc, hc, (hc - kc) / loc, dc, dh, (dh - dc) / loc, dc / kc))
    rows.sort(key=lambda r: r[4])
    if not ns.only:
        c, gate = default_profile_case(ns.steps, ns.every, age_steps)
        loc = _local(c, R)
        kc = _kernel(c, R)
        hc, _ = _kernel_history(c, R)
        dc, (ap_, _, rej) = _diagram(c, False, R, gate=gate)
        dh, (aph, _, rejh) = _diagram(c, True, R, gate=gate)
        # the gate may refuse a fix (the fixes follow the local-only trajectory): counted, not an error
        notes.append(f"{c.name}: {ap_} / {aph} of {len(c.fix_steps)} replies applied (diagram / d+hist), "
                     f"{rej} / {rejh} gated or rejected")
        rows.append((c.name, 12, f"{ns.every}", loc, kc, math.nan, hc, (hc - kc) / loc, dc, dh, (dh - dc) / loc,
                     dc / kc))
    print(f"us per step, {ns.steps} steps (each chunk at its fastest of {R} repeats); z_p every step "
          f"(time-based) or every {ns.every}th, {ns.age:.2f} s old in the history columns")
    print(f"{'filter':<15} {'alg':>3} {'fix':>4} {'local':>7} {'kernel':>7} {'joint':>7} {'k+hist':>7} "
          f"{'hist/loc':>8} {'diagram':>8} {'d+hist':>7} {'dh/loc':>6} {'ratio':>6}")
    for r in rows:
        cells = " ".join("      -" if math.isnan(v) else f"{v:7.1f}" for v in r[3:6])
        print(f"{r[0]:<15} {r[1]:>3} {r[2]:>4} {cells} {r[6]:7.1f} {r[7]:8.2f} {r[8]:8.1f} {r[9]:7.1f} "
              f"{r[10]:6.2f} {r[11]:6.2f}")
    ev = [r for r in rows if r[2] != "step"]
    tb = [r for r in rows if r[2] == "step"]
    if ev:
        print(f"history cost, event-based rows: hist/loc <= {max(r[7] for r in ev):.2f}, dh/loc <= "
              f"{max(r[10] for r in ev):.2f} local steps (goal <= 2)")
    if tb:
        print(f"history cost, time-based rows (a fix every step, {age_steps - 1} stored steps replayed per fix): hist/loc "
              f"{min(r[7] for r in tb):.2f}-{max(r[7] for r in tb):.2f}, dh/loc "
              f"{min(r[10] for r in tb):.2f}-{max(r[10] for r in tb):.2f}")
    for line in notes + problems:
        print(line)
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
