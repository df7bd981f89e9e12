"""Per-step cost of the generated C filters (``evloc export-c``) against the numpy kernel and the Drake
diagram, with the arithmetic they do, and their code and state size against the LEGO NXT.

    python benchmarks/c_cost.py [--steps 4000] [--c-steps 1000000] [--variants KF2s4m KF2e4m EKF5s4m]

Same protocol for every column (``benchmarks/filter_cost.py``'s, whose functions are reused): constant
inputs, a local step every Ts, a global correction every 20th step; best of 3 repeats.

* "C f64" / "C f32": the generated C compiled with ``cc -std=c99 -Wall -Wextra -Werror -O2``, timed in
  a C loop (``clock_gettime``) over ``--c-steps`` steps; "+event" adds the R_A check every step.
* "numpy" / "diagram": ``filter_cost.kernel_cost`` / ``filter_cost.diagram_cost``.
* "flops": floating-point operations per step of that protocol, counted on the CSE'd expressions the
  C evaluates (add, sub, mul, div, compare), plus the libm calls (sqrt/sin/cos/atan2);
  "1 flop/cycle": flops / clock (``cpu MHz`` of /proc/cpuinfo), the time of a core retiring one
  flop per cycle, a reference, not a bound (a superscalar core retires more, a libm call costs tens).
* "text/data/bss": ``size`` of the -O2 object file (x86-64 code; ARM Thumb-2 for the NXT's ARM7 is
  smaller, but the NXT has no FPU, so soft-float adds a few KB of libgcc); "state": sizeof the state
  struct; "stack": the deepest frame of GCC's ``-fstack-usage`` (x86-64). "% RAM" counts data + bss +
  state + stack. The NXT has 64 KB RAM and 256 KB flash.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import filter_cost  # noqa: E402  (the numpy-kernel and diagram timings, not copied)

from evloc_drake.codegen import export_c, kernel_for  # noqa: E402
from evloc_drake.codegen.harness import compile_c, find_cc  # noqa: E402

NXT_RAM, NXT_FLASH = 64 * 1024, 256 * 1024
GLOBAL_EVERY = 20


def clock_mhz():
    """The core clock from /proc/cpuinfo (first ``cpu MHz``), or None."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("cpu mhz"):
                return float(line.split(":")[1])
    except OSError:
        pass
    return None


def _c_array(values):
    return "{" + ", ".join(repr(float(v)) for v in values) + "}"


def bench_source(gen, u, z, zp, area, ra_lim):
    """A C main that times ``steps`` steps (argv[1]) of the protocol, with the event check if argv[2]."""
    p, ident = gen.prefix, gen.prefix[len("evloc_"):]
    r = f"{p}_real"
    return f"""#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "{ident}.h"

int main(int argc, char **argv)
{{
    const long steps = argc > 1 ? atol(argv[1]) : 1000000L;
    const int with_event = argc > 2 ? atoi(argv[2]) : 0;
    const {r} u[{gen.u_dim}] = {_c_array(u)};
    const {r} z[{gen.zv_dim}] = {_c_array(z)};
    const {r} zp[3] = {_c_array(zp)};
    {p}_state s;
    double best = 1e300;
    long sink = 0, i;
    int rep;
    for (rep = 0; rep < 3; ++rep) {{
        struct timespec t0, t1;
        double dt;
        {p}_init(&s, NULL, NULL);
        clock_gettime(CLOCK_MONOTONIC, &t0);
        for (i = 0; i < steps; ++i) {{
            sink += {p}_local_step(&s, u, z);
            if (with_event) sink += {p}_event(&s, ({r}){area!r}, ({r}){ra_lim!r});
            if (i % {GLOBAL_EVERY} == {GLOBAL_EVERY - 1}) sink += {p}_global_correct(&s, zp, NULL);
        }}
        clock_gettime(CLOCK_MONOTONIC, &t1);
        dt = (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec);
        if (dt < best) best = dt;
    }}
    printf("%.3f %ld %.17g\\n", 1e9 * best / (double)steps, sink, (double)s.x[0]);
    return 0;
}}
"""


def c_cost(name, single, work, c_steps):
    """(ns per step, ns per step with the event check, size dict, GeneratedC)."""
    kernel = kernel_for(name)
    out = Path(work) / f"{name}_{'f32' if single else 'f64'}"
    gen = export_c(name, out, single, kernel)
    ident = gen.prefix[len("evloc_"):]
    u, z = filter_cost.inputs(kernel, np.random.default_rng(0))      # the numpy protocol's inputs
    area = kernel.model.params.area
    (out / "bench.c").write_text(bench_source(gen, u, z, [0.01, 0.0, 0.0], area, 1.0))
    exe = compile_c([out / "bench.c", out / f"{ident}.c"], out / "bench", shared=False, extra=[f"-I{out}"])
    obj = compile_c([out / f"{ident}.c"], out / f"{ident}.o", shared=False, extra=["-c", "-fstack-usage"])
    su = out / f"{ident}.su"     # GCC: one line per function, "file:line:col:name  bytes  static"
    stack = max((int(line.split()[-2]) for line in su.read_text().splitlines()), default=0) if su.exists() else -1
    ns = [float(subprocess.run([str(exe), str(c_steps), str(ev)], capture_output=True, text=True,
                               check=True).stdout.split()[0]) for ev in (0, 1)]
    fields = subprocess.run(["size", str(obj)], capture_output=True, text=True, check=True).stdout.split("\n")[1].split()
    size = dict(text=int(fields[0]), data=int(fields[1]), bss=int(fields[2]),
                state=gen.state_reals * (4 if single else 8), stack=stack)
    return ns[0], ns[1], size, gen


def flops_per_step(gen, with_event=False):
    o = gen.ops
    per = {k: o[k]["flops"] for k in o}
    calls = {k: o[k]["libm"] for k in o}
    f = per["local_correct"] + per["global"] / GLOBAL_EVERY + (per["ra"] if with_event else 0)
    c = calls["local_correct"] + calls["global"] / GLOBAL_EVERY + (calls["ra"] if with_event else 0)
    return f, c


def main(argv=None):
    from evloc_drake.validation import OneLineArgumentParser
    ap = OneLineArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=4000, help="steps of the numpy and diagram timings")
    ap.add_argument("--c-steps", type=int, default=1_000_000, help="steps of the C timing")
    ap.add_argument("--variants", nargs="+", default=["KF2s4m", "KF2e4m", "EKF5s4m"])
    ns = ap.parse_args(argv)
    if find_cc() is None:
        print("no C compiler (cc, gcc or clang) on PATH: nothing to measure", file=sys.stderr)
        return 1
    mhz = clock_mhz()
    rows, sizes = [], []
    with tempfile.TemporaryDirectory() as work:
        for name in ns.variants:
            c64, c64e, s64, gen = c_cost(name, False, work, ns.c_steps)
            c32, c32e, s32, _ = c_cost(name, True, work, ns.c_steps)
            kc, _ = filter_cost.kernel_cost(name, ns.steps)
            dc = filter_cost.diagram_cost(name, ns.steps)
            fl, calls = flops_per_step(gen)
            limit = fl / (mhz * 1e-3) if mhz else float("nan")
            rows.append((name, c64, c64e, c32, c32e, kc, dc, fl, calls, limit))
            sizes.append((name, s64, s32))
    print(f"per-step cost (local step every Ts, global correction every {GLOBAL_EVERY}th), best of 3; "
          f"clock {mhz:.0f} MHz (/proc/cpuinfo)" if mhz else "clock unknown")
    head = (f"{'filter':<8} {'C f64 ns':>9} {'+event':>7} {'C f32 ns':>9} {'+event':>7} {'numpy us':>9} "
            f"{'diagram us':>10} {'numpy/C':>8} {'flops':>6} {'libm':>5} {'1 flop/cycle ns':>15}")
    print(head)
    print("-" * len(head))
    for n, c64, c64e, c32, c32e, kc, dc, fl, calls, limit in rows:
        print(f"{n:<8} {c64:9.0f} {c64e:7.0f} {c32:9.0f} {c32e:7.0f} {kc:9.1f} {dc:10.1f} {1e3 * kc / c64:7.0f}x "
              f"{fl:6.0f} {calls:5.1f} {limit:15.0f}")
    print()
    print(f"code and state bytes (size of the -O2 object, x86-64) against the NXT: {NXT_FLASH // 1024} KB flash, "
          f"{NXT_RAM // 1024} KB RAM")
    head = (f"{'filter':<8} {'prec':>4} {'text':>6} {'data':>5} {'bss':>4} {'state':>6} {'stack':>6} "
            f"{'% flash':>8} {'% RAM':>7}")
    print(head)
    print("-" * len(head))
    for n, s64, s32 in sizes:
        for prec, s in (("f64", s64), ("f32", s32)):
            ram = s["data"] + s["bss"] + s["state"] + max(s["stack"], 0)
            print(f"{n:<8} {prec:>4} {s['text']:6d} {s['data']:5d} {s['bss']:4d} {s['state']:6d} {s['stack']:6d} "
                  f"{100 * (s['text'] + s['data']) / NXT_FLASH:7.2f}% {100 * ram / NXT_RAM:6.2f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
