"""Does any robot's covariance diverge?  coop10 (10 robots, Braitenberg, ECLA) run for hours.

In one 46-min run a robot's quarter mean of trace(P_xy) is set by the few longest no-contact gaps that
fall into it, so a single run's last/second-quarter ratio scatters widely even for a covariance that is
bounded.  A diverging covariance grows with time; a bounded one is stationary, and over quarters of
1.5 h each the ratio of a stationary process tends to 1.  This script runs the coop10 diagram for
``--hours`` at several R_A,lim and prints, per robot of G_RL: the mean trace(P_xy) in each quarter, the
last/second-quarter ratio, the largest trace in each quarter, and the position RMSE and NEES; then
whether every robot's ratio is <= 1.5 (the coop5 criterion of issue 3) and the largest trace seen.

    python benchmarks/coop_long_run.py                       # 6 h, R_A,lim 0.2 1 3.73 7, seed 1
    python benchmarks/coop_long_run.py --hours 3 --ra-lims 0.2,7 --seed 2 --jobs 2
"""
import argparse
import shlex
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _run(item):
    from evloc_drake.scenarios import coop
    lim, sc = item
    r = coop.run_coop(sc, label=f"ECLA {lim:g}")
    seed = sc.seed
    L = r.limited
    qmax = r.quarter_trace(np.max)[:, L]
    return dict(lim=lim, robots=[i + 1 for i in range(r.N) if L[i]], qm=r.quarter_means()[:, L],
                qmax=qmax, rmse=r.position_rmse()[L], nees=r.nees()[L], messages=r.total_messages,
                TPy=r.group()["TPy"], wall=r.wall_time, hours=sc.duration / 3600.0, seed=seed)


def main(argv=None):
    from evloc_drake.validation import OneLineArgumentParser
    ap = OneLineArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--file", default=str(ROOT / "diagrams" / "coop10_braitenberg.yaml"))
    ap.add_argument("--hours", type=float, default=6.0)
    ap.add_argument("--ra-lims", default="0.2,1,3.73,7")
    ap.add_argument("--seeds", default="1", help="comma-separated seeds; with several, also the ensemble ratio")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--jobs", type=int, default=0, help="processes (0 = one per core)")
    ap.add_argument("--limit", type=float, default=1.5, help="largest allowed last/second-quarter ratio")
    ns = ap.parse_args(argv)
    from evloc_drake.scenarios import coop
    from evloc_drake.scenarios.parallel import run_all
    exp = coop.load_coop_experiment(ns.file)
    lims = [float(v) for v in ns.ra_lims.split(",")]
    seeds = [int(v) for v in ns.seeds.split(",")]
    items = []
    for lim in lims:
        for seed in seeds:
            sc = coop.apply_coop_overrides(exp.scenario, list(ns.set) + [
                f"duration={ns.hours * 3600.0}", f"coop.ra_lim={lim}", f"seed={seed}",
                "snapshot_times=[]"])
            items.append((lim, sc))
    rows = run_all(_run, items, ns.jobs, label=lambda it: f"R_A,lim={it[0]:g} seed {it[1].seed}")
    ok_all = True
    for row in rows:
        qh = row["hours"] / 4
        print(f"\n{exp.scenario.name}, ECLA R_A,lim = {row['lim']:g}, {row['hours']:g} h (quarters of {qh:g} h), "
              f"seed {row['seed']}: T.M. {row['messages']}, TP_y {row['TPy']:.4f} m^2, wall {row['wall']:.0f} s")
        print(f"{'robot':>5} | {'mean trace P_xy per quarter [m^2]':^35} | {'q4/q2':>5} | "
              f"{'max trace per quarter [m^2]':^31} | {'RMSE m':>6} {'NEES':>5}")
        worst = 0.0
        for j, rid in enumerate(row["robots"]):
            qm, qx = row["qm"][:, j], row["qmax"][:, j]
            ratio = qm[3] / qm[1]
            worst = max(worst, ratio)
            print(f"{rid:>5} | " + " ".join(f"{v:8.4f}" for v in qm) + f" | {ratio:5.2f} | "
                  + " ".join(f"{v:7.3f}" for v in qx) + f" | {row['rmse'][j]:6.3f} {row['nees'][j]:5.2f}")
        ok = worst <= ns.limit
        ok_all &= ok
        print(f"worst q4/q2 {worst:.2f} (limit {ns.limit:g}): {'bounded' if ok else 'NOT shown bounded'}; "
              f"largest trace {row['qmax'].max():.3f} m^2")
    if len(seeds) > 1:
        print(f"\nensemble over seeds {ns.seeds}: per robot E[q4 mean] / E[q2 mean]")
        for lim in lims:
            rs = [row for row in rows if row["lim"] == lim]
            e = coop.ensemble_quarter_ratio([row["qm"] for row in rs])
            print(f"R_A,lim {lim:>5g}: " + " ".join(f"R{rid}:{v:.2f}" for rid, v in zip(rs[0]["robots"], e))
                  + f"  worst {e.max():.2f}: {'bounded' if e.max() <= ns.limit else 'NOT shown bounded'}")
    print(f"\nevery run, every robot q4/q2 <= {ns.limit:g}: {ok_all}")
    print("command: " + " ".join(shlex.quote(a) for a in [sys.executable, __file__] + list(argv or sys.argv[1:])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
