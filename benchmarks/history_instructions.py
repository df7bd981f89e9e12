"""The history's cost in local steps, counted in instructions (callgrind), so load cannot move it.

    python benchmarks/history_instructions.py [--variants EKF5s7m KF2s4m] [--steps 400] [--age 0.1]

For each variant it runs ``benchmarks/filter_cost.py``'s work under ``valgrind --tool=callgrind`` once per
mode and prints ``(history - plain) / local step`` in the kernel and in the Drake diagram, for the
order the filter uses (a fix already in the history fused before the step's local step) and for the
step-then-fuse order. Each mode is a separate process doing the same setup, so the setup cancels in
the differences. Needs ``valgrind``; a run takes a few minutes per variant.
"""
import argparse
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tempfile

import numpy as np

KERNEL_MODES = ("none", "local", "plain", "hist", "late")
DIAGRAM_MODES = ("dplain", "dhist", "dlate")


def _filter_cost():
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "filter_cost.py")
    spec = importlib.util.spec_from_file_location("filter_cost", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def worker(mode, steps, name, age):
    """One mode's work (run under callgrind): the same Case setup in every mode."""
    from evloc_drake.estimation.history import DelayedFusionHistory
    fc = _filter_cost()
    age_steps = int(round(age / fc.TS))
    c = fc.Case(name, steps, 20, age_steps)
    if mode.startswith("d"):
        if mode == "dlate":
            from evloc_drake.systems import filters
            init = filters.LocalizationFilter.__init__

            def late_init(self, *a, **kw):
                init(self, *a, **kw)
                self._fuse_before_step = False
            filters.LocalizationFilter.__init__ = late_init
        fc._diagram(c, mode != "dplain", 1)
        return
    k, u, z, fixes, ts = c.k, c.u, c.z, c.fixes, fc.TS
    h = DelayedFusionHistory(k, int(np.ceil(fc.HISTORY_HORIZON / ts)) + 1, ts)
    x, P = k.initial_state(np.zeros(k.n))
    for i in range(c.steps):
        t = (i + 1) * ts
        if mode == "none":
            continue
        if mode in ("local", "plain"):
            x, P = k.local_step(x, P, u, z)
            if mode == "plain" and i in fixes:
                x, P = k.global_correct(x, P, fixes[i], None)
            continue
        early = mode == "hist" and i in fixes and h.fuses_before_step(t - age, t)
        if early:
            res, _ = h.fuse(fixes[i], t, delay=age)
            x, P = res if res is not None else (x, P)
        x, P = h.step(t, x, P, u, z)
        if i in fixes and not early:
            res, _ = h.fuse(fixes[i], t, delay=age)
            x, P = res if res is not None else (x, P)


def instructions(mode, steps, name, age, tmp):
    out = os.path.join(tmp, f"{name}.{mode}.out")
    cmd = ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", sys.executable, os.path.abspath(__file__),
           "--worker", mode, "--steps", str(steps), "--age", str(age), "--variants", name]
    r = subprocess.run(cmd, capture_output=True, text=True)
    m = re.search(r"Collected : (\d+)", r.stderr)
    if r.returncode != 0 or m is None:
        raise SystemExit(f"valgrind failed for {name} {mode}: {r.stderr.strip().splitlines()[-1:]}")
    return int(m.group(1))


def main():
    from evloc_drake.validation import OneLineArgumentParser
    ap = OneLineArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="+", default=["EKF5s7m", "KF2s4m"])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--age", type=float, default=0.1, help="age of every fix [s]")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ns = ap.parse_args()
    if ns.worker:
        return worker(ns.worker, ns.steps, ns.variants[0], ns.age)
    if shutil.which("valgrind") is None:
        print("valgrind is not installed (apt-get install valgrind)", file=sys.stderr)
        return 2
    print(f"instructions, {ns.steps} steps, fixes {ns.age:.2f} s old; history cost in local steps")
    print(f"{'filter':<10} {'local Ir':>9} {'kernel':>7} {'k late':>7} {'diagram':>8} {'d late':>7}")
    with tempfile.TemporaryDirectory() as tmp:
        for name in ns.variants:
            ir = {m: instructions(m, ns.steps, name, ns.age, tmp) for m in KERNEL_MODES + DIAGRAM_MODES}
            local = ir["local"] - ir["none"]
            cost = {m: (ir[m] - ir[base]) / local for m, base in
                    (("hist", "plain"), ("late", "plain"), ("dhist", "dplain"), ("dlate", "dplain"))}
            print(f"{name:<10} {local / ns.steps / 1e3:>8.0f}k {cost['hist']:>7.2f} {cost['late']:>7.2f} "
                  f"{cost['dhist']:>8.2f} {cost['dlate']:>7.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
