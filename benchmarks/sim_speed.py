"""Real-time factor of the single-robot diagrams, one process on one core.

    python benchmarks/sim_speed.py                 # the 30-min differential KF EBGC run
    python benchmarks/sim_speed.py --hours 24      # a 24-h run: covariance SPD check on every logged step

Prints simulated time, wall time and the real-time factor, and for every logged pose covariance
the worst asymmetry and the smallest eigenvalue.
"""
import argparse

import numpy as np

from evloc_drake.cli import diagram_path
from evloc_drake.scenarios.builder import run_scenario
from evloc_drake.scenarios.config import load_experiment, variant_scenarios
from evloc_drake.systems.ports import FILTER_STATS


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("file", nargs="?", default="differential_square_30min.yaml")
    ap.add_argument("--variant", default="KF EBGC")
    ap.add_argument("--hours", type=float, default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ns = ap.parse_args(argv)
    exp = load_experiment(diagram_path(ns.file))
    extra = [f"duration={ns.hours * 3600.0}", "log_period=1.0"] if ns.hours else []
    runs = dict(variant_scenarios(exp, extra))
    sc = runs[ns.variant]
    best = None
    for _ in range(1 if ns.hours else ns.repeats):
        r = run_scenario(sc, label=ns.variant, progress=bool(ns.hours))
        best = r if best is None or r.wall_time < best.wall_time else best
    P = best.pose_cov
    asym = float(np.max(np.abs(P - np.transpose(P, (0, 2, 1)))))
    min_eig = float(np.min(np.linalg.eigvalsh(0.5 * (P + np.transpose(P, (0, 2, 1))))))
    print(f"{ns.file} [{ns.variant}]: {sc.duration:.0f} s simulated in {best.wall_time:.2f} s wall "
          f"-> {best.realtime_factor:.0f}x real time (best of {1 if ns.hours else ns.repeats})")
    print(f"pose covariance over {len(P)} logged steps: max |P - P^T| = {asym:.2e}, min eigenvalue = {min_eig:.3e}")
    print(f"error % {best.metrics.error_pct:.3f}, RMSE {best.metrics.rmse:.4f} m, "
          f"global corrections {int(best.stats[-1, FILTER_STATS.global_corrections])}, "
          f"rejected z_v {int(best.stats[-1, FILTER_STATS.rejected_z_v])}")


if __name__ == "__main__":
    main()
