"""Real-time factor of the single-robot diagrams, one process on one core.

    python benchmarks/sim_speed.py                 # the 30-min differential KF EBGC run, default and thesis profiles
    python benchmarks/sim_speed.py --profiles default --set link.latency=0.1
    python benchmarks/sim_speed.py --hours 24      # a 24-h run: covariance SPD check on every logged step

Each profile's run is repeated ``--repeats`` times, interleaved (default, thesis, default, ...) so both
see the same machine load; the best wall time of each is reported with its real-time factor, and the
cost ratio of the first profile to the second (on a shared machine, compare that ratio, not the
absolute factors). The runs advance in 1-s chunks that do the same work in every repeat; "idle core"
sums each chunk's fastest repeat, an estimate of the speed on an unloaded core (a loaded machine
preempts some chunks of some repeats). For every logged pose covariance of one more run through
``run_scenario`` (which gives the metrics): the worst asymmetry and the smallest eigenvalue.
"""
import argparse
import sys
import time

import numpy as np
from pydrake.systems.analysis import Simulator

from evloc_drake.cli import diagram_path
from evloc_drake.scenarios.builder import build_simulation, run_scenario
from evloc_drake.scenarios.config import load_experiment, variant_scenarios
from evloc_drake.scenarios.profiles import PROFILES, resolve_profile
from evloc_drake.systems.ports import FILTER_STATS


CHUNK = 1.0     # s of simulated time per timed chunk


def chunk_times(handles, duration):
    """Wall time of each CHUNK of a fresh run of a built diagram."""
    sim = Simulator(handles.diagram)
    sim.Initialize()
    out = []
    n = int(np.ceil(duration / CHUNK - 1e-9))
    for i in range(1, n + 1):
        t0 = time.perf_counter()
        sim.AdvanceTo(min(i * CHUNK, duration))
        out.append(time.perf_counter() - t0)
    return np.array(out)


def main(argv=None):
    from evloc_drake.validation import OneLineArgumentParser
    ap = OneLineArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("file", nargs="?", default="differential_square_30min.yaml")
    ap.add_argument("--variant", default="KF EBGC")
    ap.add_argument("--profiles", default="default,thesis",
                    help=f"comma-separated, from {', '.join(PROFILES)} (the first is compared to the second)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a field")
    ap.add_argument("--hours", type=float, default=None)
    ap.add_argument("--repeats", type=int, default=3, help="chunk-timed runs per profile (plus one for the metrics)")
    ns = ap.parse_args(argv)
    profiles = [p for p in ns.profiles.split(",") if p]
    bad = [p for p in profiles if p not in PROFILES]
    if bad or not profiles or ns.repeats < 0:
        print(f"error: --profiles takes {', '.join(PROFILES)} (got {ns.profiles!r}); --repeats >= 0",
              file=sys.stderr)
        return 2
    exp = load_experiment(diagram_path(ns.file))
    extra = [f"duration={ns.hours * 3600.0}", "log_period=1.0"] if ns.hours else []
    scenarios = {}
    for p in profiles:
        runs = dict(variant_scenarios(exp, [f"profile={p}"] + list(ns.set) + extra))
        if ns.variant not in runs:
            print(f"error: no variant {ns.variant!r} in {ns.file}; it has {', '.join(runs)}", file=sys.stderr)
            return 2
        scenarios[p] = runs[ns.variant]
    repeats = 0 if ns.hours else ns.repeats
    chunks = {p: [] for p in scenarios}
    handles = {p: build_simulation(resolve_profile(sc)) for p, sc in scenarios.items()} if repeats else {}
    for _ in range(repeats):
        for p, sc in scenarios.items():
            chunks[p].append(chunk_times(handles[p], sc.duration))
    best, idle = {}, {}
    for p, sc in scenarios.items():
        best[p] = run_scenario(sc, label=f"{ns.variant} [{p}]", progress=bool(ns.hours))
        walls = [c.sum() for c in chunks[p]] + [best[p].wall_time]
        best[p].wall_time = min(walls)
        idle[p] = float(np.min(chunks[p], axis=0).sum()) if repeats else best[p].wall_time
    for p, r in best.items():
        P = r.pose_cov
        asym = float(np.max(np.abs(P - np.transpose(P, (0, 2, 1)))))
        min_eig = float(np.min(np.linalg.eigvalsh(0.5 * (P + np.transpose(P, (0, 2, 1))))))
        d = r.scenario.duration
        print(f"{ns.file} [{ns.variant}, profile {p}]: {d:.0f} s simulated in {r.wall_time:.2f} s wall "
              f"-> {r.realtime_factor:.0f}x real time (best of {repeats + 1}); idle core {idle[p]:.2f} s "
              f"-> {d / idle[p]:.0f}x")
        print(f"  pose covariance over {len(P)} logged steps: max |P - P^T| = {asym:.2e}, "
              f"min eigenvalue = {min_eig:.3e}")
        print(f"  error % {r.metrics.error_pct:.3f}, RMSE {r.metrics.rmse:.4f} m, "
              f"global corrections {int(r.stats[-1, FILTER_STATS.global_corrections])}, "
              f"rejected z_v {int(r.stats[-1, FILTER_STATS.rejected_z_v])}")
    if len(best) > 1:
        a, b = profiles[0], profiles[1]
        print(f"cost ratio {a}/{b}: wall {best[a].wall_time / best[b].wall_time:.3f}, idle core "
              f"{idle[a] / idle[b]:.3f} (in-run reference: {b})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
