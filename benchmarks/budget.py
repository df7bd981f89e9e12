"""The budget trigger against fixed R_A,lim (issue 13, part 1): queries, RMSE and NEES on the 10-min
differential square and on other paths / speeds, with the Pareto plot (RMSE against queries).

    python benchmarks/budget.py [--budgets 0.5,1,2,4,8] [--limits 0.03125,...,32] [--duration 600]
        [--conditions square,circle,double_square,fast,q4] [--out out/budget] [--reuse]

For each condition it runs the base scenario of ``diagrams/differential_square_30min.yaml`` (KF EBGC,
KF2s4m with the simplified correction) with ``trigger.kind=budget`` at each budget B, and with the fixed
ellipse trigger at each R_A,lim. "best fixed" is the fixed-limit RMSE interpolated at the budget run's
number of queries (linear in log queries / log RMSE between the two neighbouring fixed runs); the ratio
is budget RMSE / that (issue target <= 1.1). "max 60 s" is the most queries in any closed 60 s window
(request times from the replies: t_reply - T_ss). The last table runs, on every other condition, the
fixed R_A,lim that meets 10 B queries on the square (interpolated from the square's sweep): one fixed
limit does not meet the budget elsewhere. About 100 runs of 600 s: 15-25 min on one core. Results are cached in OUT/results.json (``--reuse`` re-plots).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from evloc_drake.scenarios.builder import run_scenario
from evloc_drake.scenarios.config import apply_overrides, load_experiment
from evloc_drake.systems.ports import REPLY

DIAGRAM = Path(__file__).resolve().parents[1] / "diagrams" / "differential_square_30min.yaml"
CONDITIONS = {
    "square": [],
    "circle": ["navigation.path=circle"],
    "double_square": ["navigation.path=double_square"],
    # the square at 0.28 m/s: the PID error stays above the abrupt-motion threshold, so that gate would
    # block every request (of any trigger); it is off here, for the fixed and the budget runs alike
    "fast": ["navigation.speed=0.28", "trigger.abrupt_motion=false"],
    # the square with the filter's process noise Q x 4 (a differently tuned filter): R_A grows faster
    "q4": ["filter.q_scale=4"],
}
BUDGETS = [0.5, 1.0, 2.0, 4.0, 8.0]
LIMITS = [2.0 ** k for k in range(-5, 6)]


def request_times(r):
    """Times of the link's requests: t_reply - T_ss at the first sample of each delivered reply."""
    seq = r.replies[:, REPLY.seq]
    first = np.r_[0, np.nonzero(np.diff(seq) > 0)[0] + 1]
    first = first[seq[first] > 0]
    return r.replies[first, REPLY.t_reply] - r.replies[first, REPLY.T_ss]


def max_in_window(times, window=60.0):
    times = np.sort(np.asarray(times))
    return int(max((np.count_nonzero((times >= t) & (times <= t + window + 1e-9)) for t in times), default=0))


def run(base, overrides):
    sc = apply_overrides(base, overrides)
    r = run_scenario(sc)
    m = r.metrics
    return {"set": overrides, "queries": m.global_queries, "rmse": m.rmse, "nees": m.mean_nees,
            "max60": max_in_window(request_times(r)), "wall": r.wall_time}


def interp_loglog(x, xs, ys):
    """Linear interpolation of log y against log x between neighbours (NaN outside the range)."""
    pts = sorted((a, b) for a, b in zip(xs, ys) if a > 0 and b > 0)
    if not pts or x <= 0 or not pts[0][0] <= x <= pts[-1][0]:
        return float("nan")
    lx, ly = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    # equal query counts at different limits: keep the lowest RMSE at each count
    ux = np.unique(lx)
    uy = np.array([ly[lx == u].min() for u in ux])
    return float(np.exp(np.interp(math.log(x), ux, uy)))


def fmt_table(header, rows):
    widths = [max(len(str(h)), *(len(str(r[i])) for r in rows)) for i, h in enumerate(header)]
    line = lambda cells: "  ".join(str(c).rjust(w) for c, w in zip(cells, widths))
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--budgets", default=",".join(f"{b:g}" for b in BUDGETS))
    ap.add_argument("--limits", default=",".join(f"{v:g}" for v in LIMITS))
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--conditions", default=",".join(CONDITIONS))
    ap.add_argument("--out", default="out/budget")
    ap.add_argument("--reuse", action="store_true", help="reuse OUT/results.json instead of simulating")
    ns = ap.parse_args(argv)
    budgets = [float(v) for v in ns.budgets.split(",")]
    limits = [float(v) for v in ns.limits.split(",")]
    conds = ns.conditions.split(",")
    out = Path(ns.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = out / "results.json"
    base = apply_overrides(load_experiment(DIAGRAM).scenario, [f"duration={ns.duration:g}"])
    res = json.loads(cache.read_text()) if ns.reuse and cache.exists() else {}

    def get(key, overrides):
        if key not in res:
            t0 = time.perf_counter()
            res[key] = run(base, overrides)
            print(f"  {key}: {res[key]['queries']} queries, RMSE {res[key]['rmse']:.4f} m "
                  f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
            cache.write_text(json.dumps(res, indent=1))
        return res[key]

    for c in conds:
        for lim in limits:
            get(f"{c}|fixed|{lim:g}", CONDITIONS[c] + [f"trigger.ra_lim={lim:g}"])
        for b in budgets:
            get(f"{c}|budget|{b:g}", CONDITIONS[c] + ["trigger.kind=budget", f"trigger.budget_per_min={b:g}"])

    print(f"Budget trigger vs fixed R_A,lim, KF2s4m EBGC, {ns.duration:g} s "
          f"(python benchmarks/budget.py --duration {ns.duration:g})")
    for c in conds:
        fq = [res[f"{c}|fixed|{v:g}"]["queries"] for v in limits]
        fr = [res[f"{c}|fixed|{v:g}"]["rmse"] for v in limits]
        rows = []
        for b in budgets:
            r = res[f"{c}|budget|{b:g}"]
            target = ns.duration / 60.0 * b
            best = interp_loglog(r["queries"], fq, fr)
            rows.append([f"{b:g}", f"{target:g}", r["queries"], f"{100 * (r['queries'] / target - 1):+.0f}",
                         r["max60"], math.ceil(b - 1e-9), f"{r['rmse']:.4f}", f"{best:.4f}",
                         f"{r['rmse'] / best:.2f}", f"{r['nees']:.2f}"])
        print(f"\n{c} ({' '.join(CONDITIONS[c]) or 'navigation.path=square, speed 0.14 m/s'}):")
        print(fmt_table(["B /min", "10B", "queries", "dev %", "max 60 s", "cap", "RMSE [m]", "best fixed",
                         "ratio", "NEES xy"], rows))
        rows = [[f"{v:g}", res[f"{c}|fixed|{v:g}"]["queries"], f"{res[f'{c}|fixed|{v:g}']['rmse']:.4f}",
                 f"{res[f'{c}|fixed|{v:g}']['nees']:.2f}"] for v in limits]
        print(f"fixed R_A,lim on {c}:")
        print(fmt_table(["R_A,lim", "queries", "RMSE [m]", "NEES xy"], rows))

    # one fixed limit, tuned on the square, elsewhere
    if "square" in conds and len(conds) > 1:
        sq = [res[f"square|fixed|{v:g}"] for v in limits]
        rows = []
        for b in budgets:
            target = ns.duration / 60.0 * b
            # queries fall with the limit: interpolate log lim against log queries
            lim = interp_loglog(target, [s["queries"] for s in sq], limits)
            if not math.isfinite(lim):
                continue
            row = [f"{b:g}", f"{target:g}", f"{lim:.3g}"]
            for c in conds:
                if c == "square":
                    continue
                r = get(f"{c}|fixed_from_square|{b:g}", CONDITIONS[c] + [f"trigger.ra_lim={lim:.6g}"])
                rb = res[f"{c}|budget|{b:g}"]["queries"]
                row.append(f"{r['queries']} ({100 * (r['queries'] / target - 1):+.0f} %) / {rb}")
            rows.append(row)
        print("\nOne fixed R_A,lim (meets 10 B on the square) elsewhere: queries (deviation) / budget trigger's queries")
        print(fmt_table(["B /min", "10B", "R_A,lim"] + [c for c in conds if c != "square"], rows))

    _plot(res, conds, budgets, limits, out / "budget_pareto.png")
    print(f"\nPareto plot: {out / 'budget_pareto.png'}; results: {cache}")
    return 0


def _plot(res, conds, budgets, limits, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(conds), figsize=(4.2 * len(conds), 3.8), squeeze=False)
    for ax, c in zip(axes[0], conds):
        f = sorted((res[f"{c}|fixed|{v:g}"]["queries"], res[f"{c}|fixed|{v:g}"]["rmse"]) for v in limits)
        ax.plot(*zip(*f), "o-", color="tab:gray", label="fixed R_A,lim")
        bq = [res[f"{c}|budget|{b:g}"]["queries"] for b in budgets]
        br = [res[f"{c}|budget|{b:g}"]["rmse"] for b in budgets]
        ax.plot(bq, br, "s", color="tab:red", label="budget B /min")
        for b, q, r in zip(budgets, bq, br):
            ax.annotate(f"{b:g}", (q, r), textcoords="offset points", xytext=(4, 4), fontsize=8, color="tab:red")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("queries")
        ax.set_title(c)
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("position RMSE [m]")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
