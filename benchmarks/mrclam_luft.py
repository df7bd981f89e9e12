"""MRCLAM 6 with the decentralized fusion of Luft et al. (estimation/fusion_luft.py, estimation/luft_replay.py).

    python benchmarks/mrclam_luft.py [--data DIR] [--quick] [--grid] [--iterations N]

Rows: dead reckoning, TCLA and ECLA with the Luft fusion (robot 1 advanced), then the landmark mode (every
robot fuses landmark range/bearing, no advanced robot, full pose).  Columns: team position RMSE of the
evaluated robots (pooled at the ground-truth stamps), mean 2-D position NEES (2 = consistent), heading
RMSE, messages (thesis count: sent + received), bytes on the medium, wall time.  Parameters are the
replay's priors; R_A,lim = 9 pi sigma_rho^2 / A_R.
"""
import sys
import time
from dataclasses import replace

from evloc_drake.data import mrclam as mc
from evloc_drake.estimation import luft_replay as lr


def rows(quick=False, grid=False, iterations=5):
    base = lr.LuftReplayConfig(duration=300.0 if quick else float("inf"), iterations=iterations)
    lm = replace(base, landmarks=True, advanced=())
    out = [replace(base, method="dr"), replace(base, method="tcla"), replace(base, method="ecla")]
    if grid:     # information only: the default R_A,lim comes from the priors, not from this grid
        out += [replace(base, method="ecla", ra_lim=v) for v in (2.0, 3.0, 6.0, 8.0)]
    return out + [replace(lm, method="dr"), replace(lm, method="tcla"), replace(lm, method="ecla")]


def main(argv=None):
    from evloc_drake.validation import OneLineArgumentParser
    ap = OneLineArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="an MRCLAM_DatasetN folder (default: shared/data/mrclam/MRCLAM_Dataset6)")
    ap.add_argument("--quick", action="store_true", help="first 300 s only")
    ap.add_argument("--grid", action="store_true", help="also ECLA at R_A,lim 2, 3, 6, 8 (information only)")
    ap.add_argument("--iterations", type=int, default=5, help="iterated EKF steps per pairwise update (1 = EKF)")
    a = ap.parse_args(argv)
    path = a.data or mc.find_data_dir()
    if path is None:
        print("error: MRCLAM_Dataset6 not found (set EVLOC_DATA or pass --data)", file=sys.stderr)
        return 2
    try:
        data = mc.load_mrclam(path)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{'row':34s} {'RMSE m':>7s} {'NEES':>6s} {'head rad':>8s} {'msgs':>6s} {'bytes':>8s} {'wall s':>6s}")
    tcla_msgs = {}
    for cfg in rows(a.quick, a.grid, a.iterations):
        t0 = time.perf_counter()
        r = lr.replay(data, cfg)
        wall = time.perf_counter() - t0
        msgs = r.messages()
        if cfg.method == "tcla":
            tcla_msgs[cfg.landmarks] = msgs
        frac = f"  ({100.0 * msgs / tcla_msgs[cfg.landmarks]:.1f} % of TCLA)" if cfg.method == "ecla" and tcla_msgs.get(cfg.landmarks) else ""
        print(f"{cfg.label():34s} {r.group_rmse():7.3f} {r.nees_position():6.2f} {r.heading_rmse():8.3f} "
              f"{msgs:6d} {r.log.total_bytes:8d} {wall:6.1f}{frac}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
