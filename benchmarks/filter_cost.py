"""Per-step cost of every filter variant: the kernel alone, inside a Drake diagram, and their ratio.

    python benchmarks/filter_cost.py [--steps 4000]

"kernel" is the numpy kernel called in a bare Python loop (local step every Ts, a global correction
every 20th step, as an event-based filter does at most); "diagram" is the same kernel inside
:class:`~evloc_drake.systems.filters.LocalizationFilter` advanced by Drake's Simulator with constant
inputs, per 50 ms step; "ratio" = diagram / kernel (the LeafSystem overhead). Times are the best
of 3 repeats; compare ratios within one run (this is a shared 2-core machine).
"""
import argparse
import time

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from evloc_drake.estimation.variants import VARIANTS, make_filter
from evloc_drake.models import params as robot_models
from evloc_drake.systems.filters import LocalizationFilter
from evloc_drake.systems.link import REPLY_SIZE


def inputs(kernel, rng):
    u = 0.05 * rng.standard_normal(kernel.u_dim)
    if kernel.uses_encoders_only:
        z = 0.1 + 0.01 * rng.standard_normal(kernel.zv_dim)
    else:
        z = np.r_[0.1, 0.2 * np.ones(kernel.zv_dim - 1)] + 0.01 * rng.standard_normal(kernel.zv_dim)
    return u, z


def kernel_cost(name, steps):
    params = robot_models.ACKERMANN_NXT if VARIANTS[name].robots == ("ackermann",) else robot_models.DIFFERENTIAL_NXT
    k = make_filter(name, params)
    rng = np.random.default_rng(0)
    u, z = inputs(k, rng)
    zp = np.array([0.01, 0.0, 0.0])
    best = np.inf
    for _ in range(3):
        x, Pm = k.initial_state(np.zeros(k.n))
        t0 = time.perf_counter()
        for i in range(steps):
            x, Pm = k.local_step(x, Pm, u, z)
            if i % 20 == 19:
                x, Pm = k.global_correct(x, Pm, zp)
        best = min(best, (time.perf_counter() - t0) / steps)
    return best * 1e6, k


def diagram_cost(name, steps):
    params = robot_models.ACKERMANN_NXT if VARIANTS[name].robots == ("ackermann",) else robot_models.DIFFERENTIAL_NXT
    k = make_filter(name, params)
    rng = np.random.default_rng(0)
    u, z = inputs(k, rng)
    b = DiagramBuilder()
    f = b.AddSystem(LocalizationFilter(k, 0.05, np.zeros(k.n), k.P0))
    if k.u_dim:
        b.Connect(b.AddSystem(ConstantVectorSource(u)).get_output_port(), f.GetInputPort("u"))
    b.Connect(b.AddSystem(ConstantVectorSource(z)).get_output_port(), f.GetInputPort("z_v"))
    b.Connect(b.AddSystem(ConstantVectorSource(np.zeros(REPLY_SIZE))).get_output_port(),
              f.GetInputPort("global_reply"))
    d = b.Build()
    best = np.inf
    for _ in range(3):
        sim = Simulator(d)
        sim.Initialize()
        t0 = time.perf_counter()
        sim.AdvanceTo(steps * 0.05)
        best = min(best, (time.perf_counter() - t0) / steps)
    return best * 1e6


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=4000)
    ns = ap.parse_args(argv)
    rows = []
    for name in VARIANTS:
        kc, k = kernel_cost(name, ns.steps)
        dc = diagram_cost(name, ns.steps)
        rows.append((name, VARIANTS[name].algorithm, k.n, k.zv_dim, kc, dc, dc / kc))
    rows.sort(key=lambda r: r[4])
    print(f"per-step cost, {ns.steps} steps, best of 3 (us)")
    print(f"{'filter':<11} {'alg':>3} {'n':>2} {'m':>2} {'kernel':>8} {'diagram':>8} {'ratio':>6}")
    for r in rows:
        print(f"{r[0]:<11} {r[1]:>3} {r[2]:>2} {r[3]:>2} {r[4]:8.1f} {r[5]:8.1f} {r[6]:6.2f}")


if __name__ == "__main__":
    main()
