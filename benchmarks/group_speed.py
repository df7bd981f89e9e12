"""Wall time of the group diagrams on one core (issue 3: the 10-robot 46-min diagram in <= 60 s).

    python benchmarks/group_speed.py            # coop10 (46 min) and coop5 ECLA + TCLA (20 min)
    python benchmarks/group_speed.py --quick    # 10 % of the durations

Runs in this process (one core); prints simulated time, wall time, us per 50-ms step and messages.
"""
import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main(argv=None):
    from evloc_drake.validation import OneLineArgumentParser
    ap = OneLineArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="simulate 10 %% of each duration")
    ns = ap.parse_args(argv)
    from evloc_drake.scenarios import coop
    cases = [("coop10_braitenberg ECLA 3.73", "coop10_braitenberg.yaml", ["coop.method=ecla", "coop.ra_lim=3.73"]),
             ("coop5_linear ECLA 3.73", "coop5_linear.yaml", ["coop.method=ecla", "coop.ra_lim=3.73"]),
             ("coop5_linear TCLA", "coop5_linear.yaml", ["coop.method=tcla"])]
    print(f"{'diagram':<30} {'sim s':>7} {'wall s':>8} {'us/step':>8} {'x real time':>11} {'T.M.':>8}")
    worst = {}
    for label, f, over in cases:
        exp = coop.load_coop_experiment(ROOT / "diagrams" / f)
        sc = coop.apply_coop_overrides(exp.scenario, over)
        if ns.quick:
            sc = coop.apply_coop_overrides(sc, [f"duration={sc.duration * 0.1}"])
        t0 = time.perf_counter()
        r = coop.run_coop(sc, label=label)
        wall = time.perf_counter() - t0
        worst[label] = wall
        print(f"{label:<30} {sc.duration:7.0f} {wall:8.2f} {1e6 * r.wall_time / r.steps:8.0f} "
              f"{sc.duration / wall:11.0f} {r.total_messages:8d}")
    w10 = worst["coop10_braitenberg ECLA 3.73"]
    target = 6.0 if ns.quick else 60.0
    print(f"10-robot 46-min diagram: {w10:.1f} s wall (target <= {target:g} s): {'OK' if w10 <= target else 'OVER'}"
          f"; load average {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
